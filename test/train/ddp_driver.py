"""Run under `torchrun --nproc_per_node 2`: a tiny teacher then a tiny distillation, both
data-parallel; each rank writes its trained weights for the test to compare."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
import torch.distributed as dist
from safetensors.torch import save_file

from model.data import SyntheticClips
from model.trainer import recipe, train


def main() -> None:
    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    source = SyntheticClips(4, frames=9, height=32, width=32)
    teacher = train(recipe("teacher", "tiny", steps=3, batch_size=2), source, out / "teacher",
                    show_progress=False)
    rank = dist.get_rank()
    student = train(recipe("distill", "tiny", steps=2, batch_size=2), source, out / "distill",
                    init=out / "teacher" / "model", show_progress=False)
    state = {}
    for stage, result in (("teacher", teacher), ("distill", student)):
        for name, module in result.modules.items():
            for k, v in module.state_dict().items():
                state[f"{stage}.{name}.{k}"] = v.detach().contiguous()
    save_file(state, str(out / f"rank{rank}.safetensors"))
    dist.destroy_process_group()


if __name__ == "__main__":
    main()

"""Run under `torchrun --nproc_per_node 2`: the same tiny teacher run replicated (DDP), sharded
(FSDP), sharded but interrupted after 2 steps then resumed, and the DDP run's step-2 checkpoint
resumed sharded; rank 0 writes the losses, and the test compares the checkpoints the runs wrote."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import torch
import torch.distributed as dist

from model.data import SyntheticClips
from model.trainer import recipe, train


def main() -> None:
    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    source = SyntheticClips(4, frames=9, height=32, width=32)
    losses: dict[str, list[float]] = {}
    for name, parallel in (("ddp", "ddp"), ("fsdp", "fsdp")):
        config = recipe("teacher", "tiny", steps=4, batch_size=2, checkpoint_every=2,
                        parallel=parallel)
        losses[name] = train(config, source, out / name, show_progress=False).losses
    config = recipe("teacher", "tiny", steps=4, batch_size=2, checkpoint_every=2, parallel="fsdp")
    first = train(config, source, out / "resume", stop_after=2, show_progress=False).losses
    rest = train(config, source, out / "resume", resume=True, show_progress=False).losses
    losses["resume"] = first + rest
    if dist.get_rank() == 0:  # the DDP run's files as the start of a sharded run
        shutil.copytree(out / "ddp" / "checkpoints" / "step-0000002",
                        out / "cross" / "checkpoints" / "step-0000002")
        (out / "cross" / "checkpoints" / "latest").write_text("step-0000002", encoding="utf-8")
    dist.barrier()
    losses["cross"] = train(config, source, out / "cross", resume=True, show_progress=False).losses
    if dist.get_rank() == 0:
        (out / "losses.json").write_text(json.dumps(losses), encoding="utf-8")
    dist.destroy_process_group()


if __name__ == "__main__":
    main()

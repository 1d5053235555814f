"""Training checkpoints: where a run's newest one is, what each stage saves, how a run resumes
from one, and the export of a sharded teacher's EMA weights.

A checkpoint (no pickle) is ``OUT/checkpoints/step-NNNNNNN/``: ``state.json`` (step, config,
optimizer hyper-parameters, the absolute path of the ``init`` model folder or null, the clips'
``trained_on`` record) and safetensors of the trainable weights, EMA, optimizer moments and the
torch RNG state; ``OUT/checkpoints/latest`` names the newest. Under FSDP every rank joins the
gathers and rank 0 writes full tensors, so a sharded run's files are a replicated run's.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from model.config import TrainedOnConfig
from model.distill import DMD2
from model.distributed import (
    DistInfo,
    barrier,
    gather_module,
    gather_optimizer,
    load_module_full,
    load_optimizer_full,
    local_shard,
)
from model.train_config import Stage, TrainConfig
from model.train_errors import CheckpointError
from model.train_state import (
    EMA,
    atomic_dir,
    load_optimizer,
    optimizer_state,
    optimizer_tensors,
    write_text_atomic,
)

__all__ = ["export_sharded", "latest_checkpoint", "load_train_state", "resumable_modules",
           "save_train_state"]


def latest_checkpoint(out: Path) -> Path | None:
    """`RUN/checkpoints/<latest>`, or None when the run has no checkpoint yet."""
    pointer = out / "checkpoints" / "latest"
    if not pointer.exists():
        return None
    folder = out / "checkpoints" / pointer.read_text(encoding="utf-8").strip()
    if not (folder / "state.json").exists():
        raise CheckpointError(f"{pointer} names {folder}, which has no state.json")
    return folder


def resumable_modules(stage: Stage, trained: nn.Module, objective: nn.Module | None,
                      dmd: DMD2 | None) -> dict[str, nn.Module]:
    """The modules whose weights a checkpoint of ``stage`` holds, by the prefix of their keys."""
    if stage == "distill" and dmd is not None:
        return {"student": dmd.student, "fake_score": dmd.fake_score, "gan_head": dmd.gan_head}
    if stage == "teacher" and objective is not None:
        modules: dict[str, nn.Module] = {"net": trained}
        jepa = getattr(objective, "jepa", None)
        if isinstance(jepa, nn.Module):
            modules["jepa"] = jepa
        return modules
    return {"vae": trained}


def save_train_state(out: Path, step: int, config: TrainConfig, trained: nn.Module,
                     objective: nn.Module | None, dmd: DMD2 | None, ema: EMA,
                     opt: torch.optim.Optimizer, opt_fake: torch.optim.Optimizer | None,
                     info: DistInfo, *, sharded: bool = False,
                     init: str | None = None,
                     trained_on: TrainedOnConfig | None = None) -> None:
    """Write ``OUT/checkpoints/step-NNNNNNN/`` atomically, point ``latest`` at it and keep the
    newest ``config.keep_checkpoints`` (the module docstring lists the files)."""
    modules = resumable_modules(config.stage, trained, objective, dmd)
    # Sharded: every rank joins the gathers; rank 0 receives the full tensors and writes them.
    gathered: dict[str, dict[str, torch.Tensor]] = {}
    shadow = ema.shadow
    opt_state: torch.optim.Optimizer | dict[str, Any] = opt
    if sharded and objective is not None:
        gathered = {prefix: gather_module(module) for prefix, module in modules.items()}
        shadow = ema.full(trained)
        opt_state = gather_optimizer(objective, opt)
    if info.main:
        root = out / "checkpoints"
        name = f"step-{step:07d}"
        with atomic_dir(root / name) as tmp:
            weights: dict[str, torch.Tensor] = {}
            for prefix, module in modules.items():
                tensors_of = gathered[prefix] if sharded else module.state_dict()
                for k, v in tensors_of.items():
                    weights[f"{prefix}.{k}"] = v.detach().cpu().contiguous()
            save_file(weights, str(tmp / "weights.safetensors"))
            save_file({k: v.cpu().contiguous() for k, v in shadow.items()},
                     str(tmp / "ema.safetensors"))
            tensors, meta = optimizer_tensors(opt_state)
            save_file(tensors, str(tmp / "optim.safetensors"))
            state: dict[str, Any] = {"step": step, "config": config.to_dict(), "optim": meta,
                                    "init": init}
            if trained_on is not None and trained_on != TrainedOnConfig():
                state["trained_on"] = dataclasses.asdict(trained_on)
            if opt_fake is not None:
                tensors, meta = optimizer_tensors(opt_fake)
                save_file(tensors, str(tmp / "optim_fake.safetensors"))
                state["optim_fake"] = meta
            rng = {"torch": torch.get_rng_state()}
            save_file(rng, str(tmp / "rng.safetensors"))
            (tmp / "state.json").write_text(json.dumps(state, indent=1), encoding="utf-8")
        write_text_atomic(root / "latest", name)
        kept = sorted(p for p in root.glob("step-*") if p.is_dir())
        for old in kept[: max(0, len(kept) - config.keep_checkpoints)]:
            shutil.rmtree(old, ignore_errors=True)
    barrier(info)


def load_train_state(folder: Path, config: TrainConfig, trained: nn.Module,
                     objective: nn.Module | None, dmd: DMD2 | None, ema: EMA,
                     opt: torch.optim.Optimizer, opt_fake: torch.optim.Optimizer | None,
                     lr_mults: Sequence[float], *, sharded: bool, dev: torch.device) -> int:
    """Restore a run from its checkpoint ``folder`` (weights, EMA, optimizers, RNG) and return
    the step it continues from. ``lr_mults`` are this run's parameter groups' factors on the
    learning rate, which apply in place of the saved ones, as this run's learning rate does."""
    state = json.loads((folder / "state.json").read_text(encoding="utf-8"))
    saved = TrainConfig.from_dict(state["config"])
    if saved.stage != config.stage:
        raise CheckpointError(
            f"{folder}: a {saved.stage!r} checkpoint; this run is {config.stage!r}"
        )
    scale = config.optim.gripper_lr_scale
    if (saved.optim.gripper_lr_scale == 1.0) != (scale == 1.0):
        raise CheckpointError(
            f"{folder}: saved with gripper_lr_scale = {saved.optim.gripper_lr_scale}, this run "
            f"has {scale}: the optimizer's parameter groups differ (a scale of 1 "
            "is one group, any other two; resume with a scale on the same side of 1)")
    weights = load_file(str(folder / "weights.safetensors"))
    for name, module in resumable_modules(config.stage, trained, objective, dmd).items():
        sub = {k[len(name) + 1:]: v for k, v in weights.items() if k.startswith(name + ".")}
        if sharded:
            load_module_full(module, sub, folder / "weights.safetensors")
        else:
            module.load_state_dict(sub, strict=True)
    if sharded and objective is not None:
        ema.load_full(trained, load_file(str(folder / "ema.safetensors")))
        load_optimizer_full(objective, opt, optimizer_state(
            load_file(str(folder / "optim.safetensors")), state["optim"]))
    else:
        ema.shadow = {k: v.to(dev) for k, v in
                      load_file(str(folder / "ema.safetensors")).items()}
        load_optimizer(opt, load_file(str(folder / "optim.safetensors")), state["optim"])
    for group, mult in zip(opt.param_groups, lr_mults, strict=True):
        group["lr_mult"] = mult
    if opt_fake is not None:
        load_optimizer(opt_fake, load_file(str(folder / "optim_fake.safetensors")),
                       state["optim_fake"])
    torch.set_rng_state(load_file(str(folder / "rng.safetensors"))["torch"])
    return int(state["step"])


def export_sharded(model_dir: Path, parts: Any, trained: nn.Module, ema: EMA,
                   info: DistInfo) -> Path | None:
    """The EMA weights of a sharded teacher as a model checkpoint: every rank swaps its EMA
    shard in, the full transformer is gathered on rank 0 (which writes it), the live shards go
    back. Returns the folder on rank 0, None elsewhere."""
    from model.checkpoint import fresh_transformer, save_checkpoint

    live = {k: local_shard(p).detach().clone() for k, p in trained.named_parameters()}
    ema.copy_to(trained)
    state = gather_module(trained)
    with torch.no_grad():
        for k, p in trained.named_parameters():
            local_shard(p).copy_(live[k])
    if not info.main:
        return None
    prefix = "transformer."
    transformer = fresh_transformer(parts.config, torch.float32)
    transformer.load_state_dict({k[len(prefix):]: v for k, v in state.items()
                                 if k.startswith(prefix)}, strict=True)
    save_checkpoint(model_dir, dataclasses.replace(parts, transformer=transformer),
                    overwrite=True)
    return model_dir

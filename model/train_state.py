"""Resumable training state: the EMA of the trained weights, optimizer state as safetensors
(tensors) plus JSON (scalars, groups), and atomic writes of checkpoint folders and files.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.distributed import local_shard

__all__ = [
    "EMA",
    "atomic_dir",
    "load_optimizer",
    "optimizer_state",
    "optimizer_tensors",
    "write_text_atomic",
]


class EMA:
    """Exponential moving average of a module's floating-point parameters.

    Under FSDP the shadow holds this rank's shard of each parameter (the same split as the
    parameter's DTensor), so the average costs no memory beyond the shard; `full` gathers it.
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = decay
        self.shadow = {k: local_shard(p).detach().clone() for k, p in module.named_parameters()}

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        names = [k for k, _ in module.named_parameters()]
        shadow = [self.shadow[k] for k in names]
        live = [local_shard(p).detach() for _, p in module.named_parameters()]
        torch._foreach_lerp_(shadow, live, 1.0 - self.decay)

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        for k, p in module.named_parameters():
            local_shard(p).copy_(self.shadow[k])

    @torch.no_grad()
    def full(self, module: nn.Module) -> dict[str, torch.Tensor]:
        """Full EMA tensors on CPU (a collective for sharded parameters)."""
        from torch.distributed.tensor import DTensor

        out: dict[str, torch.Tensor] = {}
        for k, p in module.named_parameters():
            s = self.shadow[k]
            if isinstance(p, DTensor):
                s = DTensor.from_local(s, p.device_mesh, p.placements, shape=p.shape,
                                       stride=p.stride()).full_tensor()
            out[k] = s.cpu()
        return out

    @torch.no_grad()
    def load_full(self, module: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
        """Set the shadow from full tensors (every rank keeps its own shard)."""
        from torch.distributed.tensor import DTensor, distribute_tensor

        shadow: dict[str, torch.Tensor] = {}
        for k, p in module.named_parameters():
            t = tensors[k].to(local_shard(p).device)
            if isinstance(p, DTensor):
                t = distribute_tensor(t, p.device_mesh, p.placements, src_data_rank=None).to_local()
            shadow[k] = t.clone()
        self.shadow = shadow


def optimizer_tensors(opt: torch.optim.Optimizer | dict[str, Any]
                       ) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict() if isinstance(opt, torch.optim.Optimizer) else opt
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[k] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    for pid, st in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(st)
    groups = meta["param_groups"]
    for g in groups:
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
    return {"state": state, "param_groups": groups}


def load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                    meta: dict[str, Any]) -> None:
    opt.load_state_dict(optimizer_state(tensors, meta))


@contextmanager
def atomic_dir(target: Path) -> Iterator[Path]:
    """Yield a temporary sibling folder; on success it replaces ``target`` (renamed into place),
    on any error it is removed and ``target`` is left as it was."""
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
        if target.exists():
            shutil.rmtree(target)
        tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)

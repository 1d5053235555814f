"""Process groups, gradient averaging and FSDP2 sharding for the trainer under torchrun.

One process needs none of it: every helper is a no-op (or the identity) when ``world == 1`` or a
tensor is not sharded, so the trainer's code is the same on one process, under DDP and under FSDP.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.distributed as dist
from torch import nn

from model.train_errors import CheckpointError

if TYPE_CHECKING:
    from model.trainer import VelocityNet

__all__ = [
    "DistInfo",
    "all_reduce_grads",
    "barrier",
    "full_value",
    "gather_module",
    "gather_optimizer",
    "init_distributed",
    "load_module_full",
    "load_optimizer_full",
    "local_shard",
    "shard_teacher",
]


@dataclass(frozen=True, slots=True)
class DistInfo:
    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str | None = None) -> DistInfo:
    """Join the torchrun process group when ``WORLD_SIZE > 1`` (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    want_cuda = (device is None and torch.cuda.is_available()) or (device or "").startswith("cuda")
    if world > 1:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if not dist.is_initialized():
            dist.init_process_group("nccl" if want_cuda else "gloo")
        dev = torch.device(f"cuda:{local}") if want_cuda else torch.device("cpu")
        if want_cuda:
            torch.cuda.set_device(dev)
        return DistInfo(dist.get_rank(), dist.get_world_size(), dev)
    return DistInfo(0, 1, torch.device(device or ("cuda" if want_cuda else "cpu")))


def all_reduce_grads(params: Sequence[nn.Parameter], world: int) -> None:
    if world == 1:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad)
        p.grad /= world


def barrier(info: DistInfo) -> None:
    if info.world > 1:
        dist.barrier()


# 2.1 FSDP2 (teacher stage, ``parallel = "fsdp"``) ---------------------------------------------------
#
# Sharded parameters are DTensors (dim 0 split over the ranks). Everything that touches weights
# outside forward/backward goes through `local_shard` (this rank's shard) or gathers full tensors, so
# the same code serves plain tensors (one process, DDP) unchanged.

def _full_options(*, gather: bool) -> Any:
    """Full (unsharded) state dicts; ``gather``: onto rank 0's CPU, the other ranks get {}."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, cpu_offload=gather)


def local_shard(t: torch.Tensor) -> torch.Tensor:
    """This rank's shard of a sharded parameter; the tensor itself otherwise."""
    from torch.distributed.tensor import DTensor

    return t.to_local() if isinstance(t, DTensor) else t


def full_value(t: torch.Tensor) -> torch.Tensor:
    """A scalar such as the clipped gradient norm, reduced over the ranks when it is a DTensor."""
    from torch.distributed.tensor import DTensor

    return t.full_tensor() if isinstance(t, DTensor) else t


def shard_teacher(net: VelocityNet, jepa: nn.Module | None, info: DistInfo) -> None:
    """FSDP2 units: each transformer block (with its PRoPE branch), each depth block, then the
    velocity net (patch/condition embedders, output heads) and the V-JEPA projector as roots.

    Rank 0's weights are broadcast first, as DDP does when it wraps a module.
    """
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method

    roots: list[nn.Module] = [net] if jepa is None else [net, jepa]
    with torch.no_grad():
        for root in roots:
            for t in [*root.parameters(), *root.buffers()]:
                dist.broadcast(t, 0)
    mesh = init_device_mesh(info.device.type, (info.world,))
    transformer = net.transformer
    units = list(transformer.blocks)
    if transformer.depth is not None:
        units += list(transformer.depth.blocks)
    for unit in units:
        fully_shard(unit, mesh=mesh)
    for root in roots:
        fully_shard(root, mesh=mesh)
    # The objective calls `net.full` (velocity + depth), not `net.forward`: give it FSDP's hooks.
    register_fsdp_forward_method(net, "full")


def gather_module(module: nn.Module) -> dict[str, torch.Tensor]:
    """Full CPU state dict on rank 0 ({} on the others); a collective under FSDP."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    state: dict[str, Any] = get_model_state_dict(module, options=_full_options(gather=True))
    return state


def load_module_full(module: nn.Module, state: dict[str, torch.Tensor], where: Path) -> None:
    """Load a full state dict (read on every rank) into a sharded module, strictly."""
    from torch.distributed.checkpoint.state_dict import set_model_state_dict

    own = set(module.state_dict())
    missing, unexpected = sorted(own - set(state)), sorted(set(state) - own)
    if missing or unexpected:
        raise CheckpointError(f"{where}: missing tensors {missing[:8]}, unexpected {unexpected[:8]}")
    full: dict[str, Any] = dict(state)
    set_model_state_dict(module, full, options=_full_options(gather=False))


def _param_names(root: nn.Module, opt: torch.optim.Optimizer) -> list[str]:
    """The names (relative to ``root``) of the optimizer's parameters, in its numbering order."""
    names = {id(p): n for n, p in root.named_parameters()}
    return [names[id(p)] for g in opt.param_groups for p in g["params"]]


def gather_optimizer(root: nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
    """The optimizer's full state dict, numbered like ``opt.state_dict()`` (so DDP and FSDP
    checkpoints hold the same files); {} on ranks other than 0. A collective."""
    from torch.distributed.checkpoint.state_dict import get_optimizer_state_dict

    sd: dict[str, Any] = get_optimizer_state_dict(root, opt, options=_full_options(gather=True))
    if not sd:
        return {}
    index = {n: i for i, n in enumerate(_param_names(root, opt))}
    return {"state": {index[n]: st for n, st in sd["state"].items()},
            "param_groups": [dict(g, params=[index[n] for n in g["params"]])
                             for g in sd["param_groups"]]}


def load_optimizer_full(root: nn.Module, opt: torch.optim.Optimizer,
                         sd: dict[str, Any]) -> None:
    """Inverse of `gather_optimizer`: each rank keeps its shard of the moments."""
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    names = _param_names(root, opt)
    by_name: dict[str, Any] = {
        "state": {names[i]: st for i, st in sd["state"].items()},
        "param_groups": [dict(g, params=[names[i] for i in g["params"]])
                         for g in sd["param_groups"]],
    }
    set_optimizer_state_dict(root, opt, by_name, options=_full_options(gather=False))

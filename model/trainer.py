"""The trainer: `vae`, `teacher` and `distill` stages on one process or many (torchrun).

Reads top to bottom: configs and recipes; the velocity adapter around our transformer; the
latent cache (the VAE encode is the slowest part on a CPU, so each clip is encoded once); the
stage objectives; the loop with EMA, clipping, evaluation and checkpoints; resume.

Determinism: the clip order of epoch e is a permutation seeded by (seed, e), and the noise of
step s on rank r comes from a generator seeded by (seed, s, r). A resumed run therefore draws
exactly what an uninterrupted one would, given the restored weights, optimizer and EMA (tested).

Scale-out: under torchrun (``WORLD_SIZE > 1``) the process group is gloo on a CPU and nccl on
GPUs; the global batch is split evenly over ranks. The teacher stage wraps its objective in
``DistributedDataParallel``. The distillation stage runs three networks with several forwards per
backward, so it averages gradients with one all-reduce per optimizer step instead (the same
arithmetic; DDP's bucketed overlap is not needed there on a CPU). With ``parallel = "fsdp"``
(the 5B preset's teacher recipe) the teacher stage shards its weights with FSDP2 instead:
``fully_shard`` on every transformer block (each holds its PRoPE branch), on every depth-branch
block, then on the velocity net (embeddings, heads) and on the V-JEPA projector. Gradients are
averaged by the reduce-scatter (the same mean as DDP), the optimizer and the EMA work on each rank's
shard, and checkpoints gather full tensors on rank 0, so the files are the same as a DDP run's and
either kind resumes the other. Distillation stays on the all-reduce path (see ``TrainConfig.parallel``).

Checkpoints (no pickle): ``OUT/checkpoints/step-NNNNNNN/`` holds ``state.json`` (step, config,
optimizer hyper-parameters, the absolute path of the ``init`` model folder or null) and
safetensors of the trainable weights, EMA, optimizer moments and the torch RNG state;
``OUT/checkpoints/latest`` names the newest. ``OUT/model/`` is a model checkpoint
(``model.checkpoint`` format, EMA weights) the Predictor loads.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from model.config import TrainedOnConfig
from model.data import Clip, ClipSource, split_by_episode
from model.distill import DMD2, DistillConfig, capture_output, euler_sample
from model.jepa import (
    JepaAlignment,
    JepaConfig,
    TinyVideoTeacher,
    VideoTeacher,
    load_vjepa2_teacher,
)
from model.losses import (
    FlowMatchingConfig,
    add_noise,
    depth_latent_loss,
    flow_matching_loss,
    flow_target,
    future_token_mask,
    object_token_weights,
    paired_difference_loss,
    per_token_error,
    project_mask_to_tokens,
    sample_sigmas,
)
from model.prope import ActionInputs
from model.train_errors import CheckpointError, DatasetError, TrainingConfigError
from model.transformer import DreamXTransformer, ti2v_timesteps

__all__ = [
    "TrainConfig",
    "TrainResult",
    "VelocityNet",
    "latest_checkpoint",
    "recipe",
    "train",
]

Stage = Literal["vae", "teacher", "distill"]


# 1. Configs ---------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class OptimConfig:
    """AdamW; learning rate: linear warm-up, constant, then an optional linear decay to zero
    (warm-up / stable / decay, so a run can be continued at the stable rate and cooled down last)."""

    lr: float = 1e-4
    """Learning rate of the trained network (the student, in distillation)."""
    lr_fake: float = 4e-4
    """Learning rate of the fake score and GAN head (distillation)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas (DMD2 uses (0, 0.99) for both players)."""
    weight_decay: float = 0.0
    warmup_steps: int = 0
    """Linear learning-rate warm-up."""
    decay_steps: int = 0
    """Linear decay of ``lr`` to zero over the run's last N steps (0 = constant; ``lr_fake`` stays
    constant). It depends on the step and ``TrainConfig.steps`` only, so a resumed run may add it."""
    grad_clip: float = 1.0
    """Clip the global gradient norm to this (0 = no clipping)."""
    ema_decay: float = 0.999
    """EMA of the trained weights (0 = EMA equals the weights)."""
    gripper_lr_scale: float = 1.0
    """Factor on ``lr`` for the gripper adapters of eq. 4 (``*.action_branch.gripper.*``, and
    the optional gates ``*.action_branch.gripper_gate.*`` and the gripper tokens' zero-initialised
    output projections ``*.gripper_tokens.to_out.*``), in a parameter group of their own
    (1 = one group, as before). The adapter is a zero-initialised
    width-1 input whose effect on the loss is small beside the rest of the network's, so at the
    common rate it stays near silent (see ``bench.gripper_effect``)."""

    def __post_init__(self) -> None:
        checks = (
            ("lr", self.lr > 0, "> 0"), ("lr_fake", self.lr_fake > 0, "> 0"),
            ("gripper_lr_scale", self.gripper_lr_scale > 0, "> 0"),
            ("betas", all(0 <= b < 1 for b in self.betas) and len(self.betas) == 2,
             "two values in [0, 1)"),
            ("weight_decay", self.weight_decay >= 0, ">= 0"),
            ("warmup_steps", self.warmup_steps >= 0, ">= 0"),
            ("decay_steps", self.decay_steps >= 0, ">= 0"),
            ("grad_clip", self.grad_clip >= 0, ">= 0"),
            ("ema_decay", 0 <= self.ema_decay < 1, "in [0, 1)"),
        )
        for name, ok, expected in checks:
            if not ok:
                raise TrainingConfigError(
                    f"OptimConfig.{name} = {getattr(self, name)!r}; expected {expected}"
                )


@dataclass(frozen=True, kw_only=True, slots=True)
class TrainConfig:
    """One training run; every hyper-parameter is saved with its checkpoints (``run.json``)."""

    stage: Stage
    """vae: the video autoencoder; teacher: flow matching; distill: DMD2 into the student."""
    model: str = "tiny"
    """Model preset (``model.config.preset``) when training from scratch."""
    steps: int = 100
    """Optimizer steps of the trained network (generator steps in distillation)."""
    batch_size: int = 2
    """Global batch (split evenly over ranks)."""
    seed: int = 0
    log_every: int = 10
    eval_every: int = 0
    """Evaluate (PSNR on held-out episodes) at step 0, every N steps and at the end (0 = only at
    the end)."""
    eval_clips: int = 2
    """Held-out clips evaluated."""
    eval_teacher_steps: int = 20
    """Euler steps of the teacher's rollouts in evaluation."""
    held_out_episodes: int = 1
    """The last N episodes are held out for evaluation (0: evaluate on the first training clips)."""
    checkpoint_every: int = 0
    """Write a resumable checkpoint every N steps and at the end (0 = only at the end)."""
    keep_checkpoints: int = 2
    """Resumable checkpoints kept (the oldest are removed)."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """bf16 autocast where the device supports it; the master weights stay float32."""
    motion_threshold: float = 0.0
    """Drop clips whose mean frame-to-frame change (0-255) is at most this (0 = keep all)."""
    action_agnostic: bool = False
    """Train without actions (identity poses, g = 0): the action-agnostic pretraining pool."""
    depth_max_m: float = 2.0
    """Depth maps are scaled from [0, depth_max_m] metres to [-1, 1] before the VAE."""
    jepa_teacher: str = "tiny"
    """'tiny' (a seeded frozen encoder) or the path of a local V-JEPA 2 folder."""
    vae_kl_weight: float = 1e-6
    """KL weight of the autoencoder stage."""
    vae_frames: int = 0
    """Autoencoder stage: train on a random window of this many frames (4n + 1) of each clip
    instead of the whole clip (0). Cheaper, but only the window's latent steps are trained (the
    causal cache of later ones drifts): start on windows, finish on whole clips."""
    vae_object_weight: float = 0.0
    """Autoencoder stage: weight of an object term, the L1 + MSE reconstruction error over the
    manipulated object's pixels (the clip's mask, grown by ``vae_object_margin`` pixels), added
    to the whole-frame error. The object covers well under 1 % of a frame, so an unweighted loss
    can drop it altogether; at weight 1 its pixels count as much as the rest of the frame
    together (the autoencoder's counterpart of the mask weighting of eq. 7). 0 turns it off;
    clips without a mask add nothing."""
    vae_object_margin: int = 2
    """Pixels by which the object mask is grown for the object term (its blurred edges)."""
    max_frames: int = 0
    """The model's horizon T (frames per window, 4n + 1) after this run: 0 keeps the init's (or
    the preset's). Another value sets the model config's ``max_frames``, to train a longer or
    shorter window from a checkpoint of another horizon (the transformer's weights do not depend
    on it). Clips longer than the model's window are refused."""
    vae_decoder_only: bool = False
    """Autoencoder stage: train only the decoder (``post_quant_conv`` and ``decoder``). The encoder,
    and so the latent space a transformer was trained in, stays fixed, and the exported model keeps
    the init's latent statistics: the result can replace a trained model's decoder
    (`dreamx-phi model with-vae`) without retraining the transformer."""
    pairs: int = 0
    """Teacher stage: pairs of clips per global batch (2 rows each; the rest of the batch is drawn
    as usual) that open on the same start under different plans, noised alike for
    ``fm.pair_weight``'s paired term. Needs ``train``'s ``pair_keys``; 0: no pairs."""
    fm: FlowMatchingConfig = field(default_factory=FlowMatchingConfig)
    jepa: JepaConfig = field(default_factory=JepaConfig)
    distill: DistillConfig = field(default_factory=DistillConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    parallel: Literal["ddp", "fsdp"] = "ddp"
    """Under torchrun: 'ddp' replicates the weights on every rank; 'fsdp' shards weights,
    gradients, optimizer moments and EMA over the ranks (FSDP2, one unit per transformer block),
    for models that do not fit one device. 'fsdp' is for the teacher stage only: distillation
    runs four networks with several forwards per backward and freezes the fake score during the
    generator step, which the all-reduce path handles and per-block sharding does not (yet). No
    effect in a single process."""

    def __post_init__(self) -> None:
        if self.stage not in ("vae", "teacher", "distill"):
            raise TrainingConfigError(
                f"TrainConfig.stage = {self.stage!r}; expected 'vae', 'teacher' or 'distill'"
            )
        for name in ("steps", "batch_size", "log_every", "keep_checkpoints", "eval_teacher_steps"):
            if getattr(self, name) < 1:
                raise TrainingConfigError(
                    f"TrainConfig.{name} = {getattr(self, name)}; expected >= 1"
                )
        if self.vae_frames < 0 or (self.vae_frames and self.vae_frames % 4 != 1):
            raise TrainingConfigError(
                f"TrainConfig.vae_frames = {self.vae_frames}; expected 0 (whole clips) or 4n + 1"
            )
        for name in ("eval_every", "checkpoint_every", "eval_clips", "held_out_episodes"):
            if getattr(self, name) < 0:
                raise TrainingConfigError(
                    f"TrainConfig.{name} = {getattr(self, name)}; expected >= 0"
                )
        if self.precision not in ("fp32", "bf16"):
            raise TrainingConfigError(
                f"TrainConfig.precision = {self.precision!r}; expected 'fp32' or 'bf16'"
            )
        if not self.depth_max_m > 0:
            raise TrainingConfigError(f"TrainConfig.depth_max_m = {self.depth_max_m}; expected > 0")
        if self.optim.decay_steps > self.steps:
            raise TrainingConfigError(
                f"OptimConfig.decay_steps = {self.optim.decay_steps} exceeds TrainConfig.steps = "
                f"{self.steps}; expected at most the run's steps"
            )
        if self.vae_object_weight < 0 or self.vae_object_margin < 0:
            raise TrainingConfigError(
                f"TrainConfig.vae_object_weight = {self.vae_object_weight}, vae_object_margin = "
                f"{self.vae_object_margin}; expected both >= 0")
        if self.max_frames < 0 or (self.max_frames and (self.max_frames < 5
                                                         or self.max_frames % 4 != 1)):
            raise TrainingConfigError(
                f"TrainConfig.max_frames = {self.max_frames}; expected 0 (the model's) or "
                "4n + 1 >= 5"
            )
        if self.vae_decoder_only and self.stage != "vae":
            raise TrainingConfigError(
                f"TrainConfig.vae_decoder_only = True with stage {self.stage!r}; it applies to "
                "the 'vae' stage only")
        if self.pairs < 0 or 2 * self.pairs > self.batch_size:
            raise TrainingConfigError(
                f"TrainConfig.pairs = {self.pairs}; expected 0 .. batch_size / 2 "
                f"({self.batch_size // 2}): each pair takes two rows of the batch")
        if self.pairs and self.stage != "teacher":
            raise TrainingConfigError(
                f"TrainConfig.pairs = {self.pairs} with stage {self.stage!r}; pairs apply to the "
                "'teacher' stage only")
        if self.parallel not in ("ddp", "fsdp"):
            raise TrainingConfigError(
                f"TrainConfig.parallel = {self.parallel!r}; expected 'ddp' or 'fsdp'"
            )
        if self.parallel == "fsdp" and self.stage != "teacher":
            raise TrainingConfigError(
                f"TrainConfig.parallel = 'fsdp' with stage {self.stage!r}; expected 'ddp' "
                "(FSDP sharding is implemented for the teacher stage only)"
            )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        nested = {"fm": FlowMatchingConfig, "jepa": JepaConfig, "distill": DistillConfig,
                  "optim": OptimConfig}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise TrainingConfigError(f"run config has unknown keys {unknown}")
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            if key in nested:
                sub = nested[key]
                sub_known = {f.name for f in dataclasses.fields(sub)}
                bad = sorted(set(value) - sub_known)
                if bad:
                    raise TrainingConfigError(f"run config {key!r} has unknown keys {bad}")
                value = sub(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in value.items()})
            kwargs[key] = value
        return cls(**kwargs)


def recipe(stage: Stage, model: str = "tiny", **overrides: Any) -> TrainConfig:
    """The default run for a stage and model preset; keyword overrides replace fields.

    ``tiny``: seconds-long debug runs (tests). ``sim-small``: the shipped model trained on our
    simulator's datasets. ``wan2.2-ti2v-5b``: the sim-small schedule; its teacher stage shards
    with FSDP under torchrun (``parallel="fsdp"``), since 5B float32 weights, gradients, AdamW
    moments and EMA (about 100 GB) do not fit one device. The V-JEPA teacher of the default runs
    is the seeded tiny encoder, because no V-JEPA 2 weights ship with the package and nothing is
    downloaded; pass ``jepa_teacher=<folder>`` to align with a local V-JEPA 2 instead.
    """
    if model == "tiny":
        base: dict[str, Any] = dict(
            steps=60, batch_size=2, log_every=5, eval_teacher_steps=8,
            jepa=JepaConfig(max_tokens=32, min_tokens=4, warmup_steps=10, open_steps=10,
                            projector_hidden=32),
            optim=OptimConfig(lr=2e-3, lr_fake=2e-3, ema_decay=0.9),
            distill=DistillConfig(fake_updates_per_generator=2),
        )
    else:
        base = dict(
            steps=20000, batch_size=8, log_every=50, eval_every=1000, checkpoint_every=1000,
            eval_teacher_steps=25,
            jepa=JepaConfig(),
            optim=OptimConfig(lr=2e-4, lr_fake=4e-4, warmup_steps=500, ema_decay=0.999),
            distill=DistillConfig(fake_updates_per_generator=5),
        )
    if stage == "distill":
        base["optim"] = dataclasses.replace(base["optim"], betas=(0.0, 0.99),
                                            lr=base["optim"].lr / 4)
    if stage == "vae":
        base["optim"] = dataclasses.replace(base["optim"], lr=base["optim"].lr * 2)
    if stage == "teacher" and model == "wan2.2-ti2v-5b":
        base["parallel"] = "fsdp"
    base.update(overrides)
    return TrainConfig(stage=stage, model=model, **base)


# 2. Distributed helpers ---------------------------------------------------------------------------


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


def _all_reduce_grads(params: Sequence[nn.Parameter], world: int) -> None:
    if world == 1:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
        dist.all_reduce(p.grad)
        p.grad /= world


def _barrier(info: DistInfo) -> None:
    if info.world > 1:
        dist.barrier()


# 2.1 FSDP2 (teacher stage, ``parallel = "fsdp"``) ---------------------------------------------------
#
# Sharded parameters are DTensors (dim 0 split over the ranks). Everything that touches weights
# outside forward/backward goes through `_local` (this rank's shard) or gathers full tensors, so
# the same code serves plain tensors (one process, DDP) unchanged.

def _full_options(*, gather: bool) -> Any:
    """Full (unsharded) state dicts; ``gather``: onto rank 0's CPU, the other ranks get {}."""
    from torch.distributed.checkpoint.state_dict import StateDictOptions

    return StateDictOptions(full_state_dict=True, cpu_offload=gather)


def _local(t: torch.Tensor) -> torch.Tensor:
    """This rank's shard of a sharded parameter; the tensor itself otherwise."""
    from torch.distributed.tensor import DTensor

    return t.to_local() if isinstance(t, DTensor) else t


def _full_value(t: torch.Tensor) -> torch.Tensor:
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


def _gather_module(module: nn.Module) -> dict[str, torch.Tensor]:
    """Full CPU state dict on rank 0 ({} on the others); a collective under FSDP."""
    from torch.distributed.checkpoint.state_dict import get_model_state_dict

    state: dict[str, Any] = get_model_state_dict(module, options=_full_options(gather=True))
    return state


def _load_module_full(module: nn.Module, state: dict[str, torch.Tensor], where: Path) -> None:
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


def _gather_optimizer(root: nn.Module, opt: torch.optim.Optimizer) -> dict[str, Any]:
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


def _load_optimizer_full(root: nn.Module, opt: torch.optim.Optimizer,
                         sd: dict[str, Any]) -> None:
    """Inverse of `_gather_optimizer`: each rank keeps its shard of the moments."""
    from torch.distributed.checkpoint.state_dict import set_optimizer_state_dict

    names = _param_names(root, opt)
    by_name: dict[str, Any] = {
        "state": {names[i]: st for i, st in sd["state"].items()},
        "param_groups": [dict(g, params=[names[i] for i in g["params"]])
                         for g in sd["param_groups"]],
    }
    set_optimizer_state_dict(root, opt, by_name, options=_full_options(gather=False))


# 3. The velocity adapter --------------------------------------------------------------------------


class VelocityNet(nn.Module):
    """``net(latents, sigma, cond) -> velocity`` around our transformer (TI2V per-token timesteps).

    ``cond`` is a dict with ``text`` (B, S, D) and the latent-aligned actions ``A``, ``A_inv``
    (B, arms, F, 4, 4) and ``g`` (B, arms, F); without ``A`` the action branches are skipped
    (the action-blind velocity that action guidance subtracts).
    """

    def __init__(self, transformer: DreamXTransformer) -> None:
        super().__init__()
        self.transformer = transformer

    @property
    def blocks(self) -> nn.ModuleList:
        blocks = self.transformer.blocks
        if not isinstance(blocks, nn.ModuleList):
            raise TrainingConfigError("the transformer's `blocks` is not a ModuleList")
        return blocks

    def full(self, latents: torch.Tensor, sigma: torch.Tensor, cond: dict[str, torch.Tensor],
             *, depth: bool = False) -> Any:
        _, _, f, h, w = latents.shape
        p_t, p_h, p_w = self.transformer.patch_size
        timestep = ti2v_timesteps(sigma * 1000.0, f // p_t, (h // p_h) * (w // p_w))
        actions = (ActionInputs(A=cond["A"], A_inv=cond["A_inv"], g=cond["g"]) if "A" in cond
                   else None)
        return self.transformer(latents, timestep.to(latents.dtype), cond["text"], actions,
                                depth=depth)

    def forward(self, latents: torch.Tensor, sigma: torch.Tensor,
                cond: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.full(latents, sigma, cond).sample


# 4. Latent cache ----------------------------------------------------------------------------------


def _frames_to_video(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 (T, H, W, 3) -> (1, 3, T, H, W) in [-1, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(device).float() / 127.5 - 1.0
    return x.permute(3, 0, 1, 2).unsqueeze(0)


def _identity_actions(arms: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tile(np.eye(4), (arms, t, 1, 1)), np.zeros((arms, t))


@dataclass
class LatentCache:
    """Per-clip tensors the objectives need, stacked along dim 0 (index = position in `clips`)."""

    clips: list[int]
    latents: torch.Tensor
    depth: torch.Tensor
    has_depth: torch.Tensor
    text: torch.Tensor
    A: torch.Tensor
    A_inv: torch.Tensor
    g: torch.Tensor
    mask_tokens: torch.Tensor
    has_mask: torch.Tensor
    jepa_tokens: torch.Tensor | None = None
    jepa_inside: torch.Tensor | None = None

    def tensors(self) -> dict[str, torch.Tensor]:
        out = {k: v for k, v in dataclasses.asdict(self).items()
               if isinstance(v, torch.Tensor)}
        out["clips"] = torch.tensor(self.clips, dtype=torch.int64)
        return out

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> LatentCache:
        kw: dict[str, Any] = dict(t)
        kw["clips"] = [int(i) for i in t["clips"].tolist()]
        kw.setdefault("jepa_tokens", None)
        kw.setdefault("jepa_inside", None)
        return cls(**kw)

    def batch(self, rows: Sequence[int], device: torch.device) -> dict[str, torch.Tensor]:
        idx = torch.as_tensor(list(rows), dtype=torch.long)
        out = {k: v[idx].to(device) for k, v in self.tensors().items() if k != "clips"}
        return out


def _fingerprint(parts: Any, source: ClipSource, config: TrainConfig, clips: Sequence[int],
                 jepa: bool) -> str:
    # A source may name what else decides its clips (cameras, plan convention) as `cache_key`.
    extra = [str(source.cache_key)] if hasattr(source, "cache_key") else []
    model = parts.config.to_dict()
    # The gate and the depth are the transformer's, not the latents': a gated or deepened copy of
    # a model (`dreamx-phi model with-gripper-gate`, `... deepen`) reuses its cache. Caches from
    # before the gate option keep their key; those from before the depth was left out do not.
    model["action"].pop("gripper_gate", None)
    model["action"].pop("gripper_tokens", None)
    if not model["action"].get("gripper_offset_m"):  # the paper's poses: older caches' key
        model["action"].pop("gripper_offset_m", None)
    model["transformer"].pop("num_layers", None)
    model.pop("trained_on", None)  # a record for tools; the source's cache_key names the clips
    h = hashlib.sha256()
    h.update(json.dumps([model, len(source), list(clips), config.action_agnostic,
                         config.depth_max_m, config.fm.mask_threshold, config.jepa_teacher,
                         jepa, *extra]).encode())
    for v in parts.vae.vae.state_dict().values():
        h.update(v.detach().float().cpu().numpy().tobytes()[:4096])
    return h.hexdigest()[:16]


#: Clips per saved part of a cache being built (an interrupted build resumes from its parts).
CACHE_PART_CLIPS = 200


@torch.no_grad()
def build_cache(parts: Any, source: ClipSource, clips: Sequence[int], config: TrainConfig,
                device: torch.device, *, jepa: JepaAlignment | None = None,
                show: bool = True, parts_dir: Path | None = None,
                part_clips: int = CACHE_PART_CLIPS) -> LatentCache:
    """Encode every clip once: VAE latents of frames and depth, text, actions, mask tokens.

    With ``parts_dir``, every ``part_clips`` clips are saved there (atomically) as they are done,
    and parts already there are loaded instead of encoded: a build that was stopped resumes. The
    folder must belong to this exact cache (``load_or_build_cache`` names it by fingerprint).
    """
    from tqdm import tqdm

    rows: dict[str, list[torch.Tensor]] = {}
    with tqdm(total=len(clips), desc="latent cache", unit="clip", disable=not show,
              leave=False) as bar:
        for first in range(0, len(clips), part_clips):
            ids = list(clips[first:first + part_clips])
            file = (parts_dir / f"part-{first:07d}-{len(ids)}.safetensors"
                    if parts_dir is not None else None)
            if file is not None and file.exists():
                part = load_file(str(file))
            else:
                part = _encode_clips(parts, source, ids, config, device, jepa=jepa, bar=bar)
                if file is not None:
                    _save_atomic(part, file)
            if bar.n < first + len(ids):  # loaded, not encoded
                bar.update(first + len(ids) - bar.n)
            for k, v in part.items():
                rows.setdefault(k, []).append(v)
    return LatentCache(clips=list(clips), **{k: torch.cat(v) for k, v in rows.items()})


def _save_atomic(tensors: dict[str, torch.Tensor], file: Path) -> None:
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.parent / f".{file.name}.tmp-{uuid.uuid4().hex[:8]}"
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp))
    os.replace(tmp, file)


def _encode_clips(parts: Any, source: ClipSource, clips: Sequence[int], config: TrainConfig,
                  device: torch.device, *, jepa: JepaAlignment | None,
                  bar: Any) -> dict[str, torch.Tensor]:
    """The cache's tensors for ``clips``, stacked along dim 0 (see :func:`build_cache`)."""
    from model.actions import latent_actions, missing_arms

    mc = parts.config
    vae, text_encoder = parts.vae.to(device), parts.text_encoder.to(device)
    arms = mc.action.num_arms
    p_t, p_h, p_w = mc.transformer.patch_size
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in (
        "latents", "depth", "has_depth", "text", "A", "A_inv", "g", "mask_tokens", "has_mask",
        "jepa_tokens", "jepa_inside")}
    texts: dict[str, torch.Tensor] = {}
    for i in clips:
        bar.update(1)
        clip: Clip = source[i]
        t = clip.num_frames
        if (t - 1) % vae.temporal_factor:
            raise DatasetError(
                f"clip {i} has {t} frames; expected 1 + k * {vae.temporal_factor} (clips of T + 1 "
                "frames with T a multiple of the VAE's temporal factor)"
            )
        if t > mc.max_frames:
            raise DatasetError(
                f"clip {i} has {t} frames; model {mc.name!r} predicts at most max_frames = "
                f"{mc.max_frames} (train a longer window with TrainConfig.max_frames, --frames)"
            )
        h, w = clip.frames.shape[1:3]
        if (h, w) != (mc.height, mc.width):
            raise DatasetError(
                f"clip {i} frames are {h}x{w}; model {mc.name!r} expects {mc.height}x{mc.width}"
            )
        z = vae.encode(_frames_to_video(clip.frames, device))[0]  # (C, F, h, w)
        rows["latents"].append(z.cpu())
        if clip.depth is not None:
            d = torch.from_numpy(clip.depth).to(device).float().clamp(0, config.depth_max_m)
            d = (d / config.depth_max_m * 2.0 - 1.0)[None, None]  # (1, 1, T, H, W)
            rows["depth"].append(vae.encode_depth(d)[0].cpu())
            rows["has_depth"].append(torch.tensor(True))
        else:
            rows["depth"].append(torch.zeros_like(z).cpu())
            rows["has_depth"].append(torch.tensor(False))
        if clip.instruction not in texts:
            texts[clip.instruction] = text_encoder.encode([clip.instruction])[0].float().cpu()
        rows["text"].append(texts[clip.instruction])
        if clip.poses is None or clip.grippers is None or config.action_agnostic:
            poses, grippers = _identity_actions(arms, t)
        else:
            poses, grippers = clip.poses, clip.grippers
        if poses.shape[0] != arms:
            raise DatasetError(f"clip {i} has {poses.shape[0]} arms; the model has {arms}")
        # The same rule as inference (ActionInputs.from_plans): identity poses with g = 0 mark
        # a missing arm, which takes no part in the reference frame or in gamma (eq. 1-2).
        seq = latent_actions(poses, grippers, present=missing_arms(poses, grippers),
                             epsilon=mc.action.epsilon, temporal_factor=vae.temporal_factor,
                             gripper_offset_m=mc.action.gripper_offset_m)
        a64 = torch.from_numpy(seq.A)
        rows["A"].append(a64.float())
        rows["A_inv"].append(torch.linalg.inv(a64).float())
        rows["g"].append(torch.from_numpy(seq.g).float())
        f, lh, lw = z.shape[1:]
        grid = (f // p_t, lh // p_h, lw // p_w)
        if clip.mask is not None:
            m = torch.from_numpy(clip.mask).float()[None]
            rows["mask_tokens"].append(project_mask_to_tokens(
                m, grid, temporal_stride=vae.temporal_factor,
                threshold=config.fm.mask_threshold)[0])
            rows["has_mask"].append(torch.tensor(True))
        else:
            rows["mask_tokens"].append(torch.zeros(grid))
            rows["has_mask"].append(torch.tensor(False))
        if jepa is not None:
            video = torch.from_numpy(clip.frames).to(device).float().permute(0, 3, 1, 2)[None] / 255
            mask = torch.from_numpy(clip.mask if clip.mask is not None
                                    else np.zeros(clip.frames.shape[:3], bool)).to(device)[None]
            tokens, inside = jepa.teacher_targets(video, mask)
            rows["jepa_tokens"].append(tokens[0].float().cpu())
            rows["jepa_inside"].append(inside[0].cpu())
    return {k: torch.stack(v) for k, v in rows.items() if v}


def load_or_build_cache(path: Path, parts: Any, source: ClipSource, clips: Sequence[int],
                        config: TrainConfig, info: DistInfo, *, jepa: JepaAlignment | None,
                        show: bool) -> tuple[LatentCache, bool]:
    """The cache at ``path`` if its fingerprint matches, else encode (rank 0), save atomically.

    While it is built, its parts are kept in ``latents-<key>.parts/`` (removed once the whole
    cache is saved), so a run stopped during the encoding resumes it where it stopped.
    """
    key = _fingerprint(parts, source, config, clips, jepa is not None)
    file = path / f"latents-{key}.safetensors"
    if not file.exists():
        if info.main:
            parts_dir = path / f"latents-{key}.parts"
            cache = build_cache(parts, source, clips, config, info.device, jepa=jepa, show=show,
                                parts_dir=parts_dir)
            _save_atomic(cache.tensors(), file)
            shutil.rmtree(parts_dir, ignore_errors=True)
        _barrier(info)
        if info.main:
            return cache, False
    return LatentCache.from_tensors(load_file(str(file))), True


# 5. EMA, optimizer and checkpoint state -----------------------------------------------------------


class EMA:
    """Exponential moving average of a module's floating-point parameters.

    Under FSDP the shadow holds this rank's shard of each parameter (the same split as the
    parameter's DTensor), so the average costs no memory beyond the shard; `full` gathers it.
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = decay
        self.shadow = {k: _local(p).detach().clone() for k, p in module.named_parameters()}

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        names = [k for k, _ in module.named_parameters()]
        shadow = [self.shadow[k] for k in names]
        live = [_local(p).detach() for _, p in module.named_parameters()]
        torch._foreach_lerp_(shadow, live, 1.0 - self.decay)

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        for k, p in module.named_parameters():
            _local(p).copy_(self.shadow[k])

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
            t = tensors[k].to(_local(p).device)
            if isinstance(p, DTensor):
                t = distribute_tensor(t, p.device_mesh, p.placements, src_data_rank=None).to_local()
            shadow[k] = t.clone()
        self.shadow = shadow


def _optimizer_tensors(opt: torch.optim.Optimizer | dict[str, Any]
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


def _optimizer_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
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


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor],
                    meta: dict[str, Any]) -> None:
    opt.load_state_dict(_optimizer_state(tensors, meta))


def _atomic_dir(target: Path) -> Iterator[Path]:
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


atomic_dir = contextmanager(_atomic_dir)


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


# 6. Stage objectives ------------------------------------------------------------------------------


def _step_generator(seed: int, step: int, rank: int, salt: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(((seed * 1_000_003 + step) * 131 + rank) * 7 + salt)


def _epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    g = torch.Generator().manual_seed(seed * 9_176 + epoch)
    return torch.randperm(n, generator=g).tolist()


def _batch_rows(n: int, batch: int, step: int, seed: int) -> list[int]:
    """Rows of the global batch of ``step``: consecutive slices of per-epoch permutations."""
    rows: list[int] = []
    pos = step * batch
    while len(rows) < batch:
        epoch, offset = divmod(pos, n)
        order = _epoch_order(n, seed, epoch)
        take = min(batch - len(rows), n - offset)
        rows += order[offset:offset + take]
        pos += take
    return rows


def plan_pairs(keys: Sequence[str | None]) -> list[tuple[int, int]]:
    """Every pair (i, j), i < j, of rows whose keys are equal and not None, in row order."""
    groups: dict[str, list[int]] = {}
    for row, key in enumerate(keys):
        if key is not None:
            groups.setdefault(key, []).append(row)
    return sorted((a, b) for rows in groups.values()
                  for k, a in enumerate(rows) for b in rows[k + 1:])


def _rank_rows(config: TrainConfig, n_rows: int, pairs: Sequence[tuple[int, int]], step: int,
               rank: int, world: int) -> list[int]:
    """This rank's rows of the batch of ``step``: its share of the pairs (a0, b0, a1, b1, ...),
    then its share of the rows drawn as usual."""
    n_pairs = config.pairs // world
    rest = (config.batch_size - 2 * config.pairs) // world
    out: list[int] = []
    if n_pairs:
        picked = _batch_rows(len(pairs), config.pairs, step, config.seed + 7_919)
        for p in picked[rank * n_pairs:(rank + 1) * n_pairs]:
            out += list(pairs[p])
    if rest:
        drawn = _batch_rows(n_rows, config.batch_size - 2 * config.pairs, step, config.seed)
        out += drawn[rank * rest:(rank + 1) * rest]
    return out


def _cond(b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {"text": b["text"], "A": b["A"], "A_inv": b["A_inv"], "g": b["g"]}


def _uncond(b: dict[str, torch.Tensor], config: TrainConfig) -> dict[str, torch.Tensor] | None:
    """The action-blind conditions for the real score's action guidance, or None when it is off."""
    return {"text": b["text"]} if config.distill.real_guidance != 1.0 else None


class TeacherObjective(nn.Module):
    """Eq. 7 flow matching + depth latent MSE + V-JEPA alignment on one batch (one forward)."""

    def __init__(self, net: VelocityNet, config: TrainConfig, jepa: JepaAlignment | None,
                 has_depth_branch: bool) -> None:
        super().__init__()
        self.net = net
        self.jepa = jepa
        self.config = config
        self.use_depth = has_depth_branch and config.fm.depth_weight > 0

    def forward(self, batch: dict[str, torch.Tensor], step: int, seed: int, rank: int,
                pairs: int = 0) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of one batch; its first ``2 * pairs`` rows are pairs (rows 2i, 2i + 1)."""
        cfg = self.config
        gen = _step_generator(seed, step, rank)
        x0 = batch["latents"]
        b, _, f, h, w = x0.shape
        p = tuple(self.net.transformer.patch_size)
        grid = (f // p[0], h // p[1], w // p[2])
        sigma = sample_sigmas(b, cfg.fm, generator=gen).to(x0.device)
        noise = torch.randn(x0.shape, generator=gen).to(x0.device)
        if pairs:  # a pair's second clip is noised exactly as its first
            n = 2 * pairs
            sigma[1:n:2] = sigma[0:n:2]
            noise[1:n:2] = noise[0:n:2]
        xt = add_noise(x0, noise, sigma)
        block = self.net.blocks[cfg.jepa.hidden_block % len(self.net.blocks)]
        tap: AbstractContextManager[list[torch.Tensor]] = (
            capture_output(block) if self.jepa is not None else nullcontext([]))
        with tap as seen:
            out = self.net.full(xt, sigma, _cond(batch), depth=self.use_depth)
        target = flow_target(x0, noise)
        err = per_token_error(out.sample, target, p)  # type: ignore[arg-type]
        valid = future_token_mask(b, grid, x0.device)
        weights = object_token_weights(batch["mask_tokens"], valid,
                                       lambda_mask=cfg.fm.lambda_mask, has_mask=batch["has_mask"])
        fm = flow_matching_loss(err, weights)
        loss = fm
        stats = {"fm": float(fm.detach())}
        if pairs and cfg.fm.pair_weight > 0:
            n = 2 * pairs
            pair = paired_difference_loss(out.sample[:n], target[:n], weights[:n],
                                          p)  # type: ignore[arg-type]
            loss = loss + cfg.fm.pair_weight * pair
            stats["pair"] = float(pair.detach())
        if self.use_depth and out.depth is not None:
            depth = depth_latent_loss(out.depth, batch["depth"], batch["has_depth"])
            loss = loss + cfg.fm.depth_weight * depth
            stats["depth"] = float(depth.detach())
        if self.jepa is not None and seen:
            hidden = seen[-1].view(b, *grid, -1)  # (B, L, D) -> (B, F, Hq, Wq, D)
            jl, js = self.jepa(hidden, batch["jepa_tokens"], batch["jepa_inside"], sigma,
                               step=step, has_mask=batch["has_mask"], generator=gen)
            loss = loss + cfg.jepa.weight * jl
            stats["jepa"] = float(jl.detach())
            stats["jepa_gated_in"] = js["jepa_gated_in"]
        stats["loss"] = float(loss.detach())
        return loss, stats


# 7. Evaluation ------------------------------------------------------------------------------------


def psnr(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """PSNR in dB of videos in [-1, 1] (peak-to-peak 2)."""
    mse = float(F.mse_loss(pred.float().clamp(-1, 1), ref.float()))
    return float("inf") if mse == 0 else 10.0 * math.log10(4.0 / mse)


@torch.no_grad()
def evaluate(parts: Any, cache: LatentCache, rows: Sequence[int], *, teacher: nn.Module,
             student: DMD2 | None, config: TrainConfig, device: torch.device) -> dict[str, float]:
    """PSNR of decoded teacher (and student) rollouts against the real future frames."""
    if not rows:
        return {}
    b = cache.batch(rows, device)
    x0 = b["latents"]
    real = parts.vae.decode(x0)[:, :, 1:]  # the VAE's reconstruction bounds what a model can reach
    g = torch.Generator().manual_seed(config.seed + 17)
    noise = torch.randn(x0.shape, generator=g).to(device)
    out: dict[str, float] = {}
    t = euler_sample(teacher, noise, x0[:, :, :1], _cond(b), steps=config.eval_teacher_steps,
                     shift=config.fm.shift)
    out["psnr_teacher"] = psnr(parts.vae.decode(t)[:, :, 1:], real)
    if student is not None:
        s = student.sample(x0[:, :, :1], _cond(b), shape=x0.shape, generator=g)
        out["psnr_student"] = psnr(parts.vae.decode(s)[:, :, 1:], real)
        out["psnr_student_vs_teacher"] = psnr(parts.vae.decode(s)[:, :, 1:],
                                              parts.vae.decode(t)[:, :, 1:])
    return out


# 8. The loop --------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    """What a run did: the per-step losses of this process's run, final eval, paths."""

    steps_done: int
    start_step: int
    losses: list[float]
    evals: list[dict[str, float]]
    model_dir: Path | None
    seconds: float
    cache_hit: bool
    stats: list[dict[str, float]] = field(default_factory=list)
    modules: dict[str, nn.Module] = field(default_factory=dict)
    """The trained modules (live weights, not EMA), by checkpoint prefix."""


def _jepa_teacher(config: TrainConfig) -> VideoTeacher:
    if config.jepa_teacher == "tiny":
        return TinyVideoTeacher(dim=64, patch=8, tubelet=2, input_size=(64, 64), seed=0)
    return load_vjepa2_teacher(config.jepa_teacher)


def _autocast(config: TrainConfig, device: torch.device) -> Any:
    if config.precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()


def lr_scale(step: int, config: TrainConfig) -> float:
    """Factor on the learning rate at 0-based ``step``: warm-up, constant, then linear decay."""
    w, d = config.optim.warmup_steps, config.optim.decay_steps
    scale = 1.0 if w == 0 else min(1.0, (step + 1) / w)
    if d:
        scale = min(scale, (config.steps - step) / d)
    return scale


def param_groups(params: list[nn.Parameter], named: Sequence[tuple[str, nn.Parameter]],
                 gripper_lr_scale: float) -> list[dict[str, Any]]:
    """The optimizer's parameter groups: one, or (``gripper_lr_scale`` != 1) the zero-initialised
    gripper pathways (eq.-4 adapters, the gates of ``ActionConfig.gripper_gate``, the output
    projections of ``ActionConfig.gripper_tokens``) in a second group with ``lr_mult`` = the
    scale. ``params`` keeps its order in each."""
    if gripper_lr_scale == 1.0:
        return [{"params": params, "lr_mult": 1.0}]
    grip = {id(p) for n, p in named
            if any(part in f".{n}" for part in (".action_branch.gripper.",
                                                ".action_branch.gripper_gate.",
                                                ".gripper_tokens.to_out."))}
    if not grip:
        raise TrainingConfigError(
            f"OptimConfig.gripper_lr_scale = {gripper_lr_scale}, but the trained network has no "
            "gripper adapter (no parameter named *.action_branch.gripper.*)")
    return [{"params": [p for p in params if id(p) not in grip], "lr_mult": 1.0},
            {"params": [p for p in params if id(p) in grip], "lr_mult": gripper_lr_scale}]


def latest_checkpoint(out: Path) -> Path | None:
    """`RUN/checkpoints/<latest>`, or None when the run has no checkpoint yet."""
    pointer = out / "checkpoints" / "latest"
    if not pointer.exists():
        return None
    folder = out / "checkpoints" / pointer.read_text(encoding="utf-8").strip()
    if not (folder / "state.json").exists():
        raise CheckpointError(f"{pointer} names {folder}, which has no state.json")
    return folder


def train(config: TrainConfig, source: ClipSource, out: str | Path, *,
          init: str | Path | None = None, resume: bool = False, device: str | None = None,
          stop_after: int | None = None, show_progress: bool = True,
          episodes: Sequence[int] | None = None,
          pair_keys: Sequence[str | None] | None = None,
          log: Callable[[str], None] = print) -> TrainResult:
    """Run one stage and return what it did; ``stop_after`` ends early after that many steps.

    ``pair_keys[i]`` names clip i's start (None: no pair): with ``config.pairs``, clips of equal
    keys are drawn in pairs (:func:`plan_pairs`).
    """
    from tqdm import tqdm

    from model.checkpoint import build_model, load_checkpoint, save_checkpoint
    from model.config import preset

    t_start = time.perf_counter()
    info = init_distributed(device)
    out = Path(out)
    if resume and latest_checkpoint(out) is None and not (
        (out / "run.json").exists() or (out / "cache").is_dir()
    ):
        raise CheckpointError(f"--resume: {out / 'checkpoints'} holds no checkpoint, and {out} "
                              "has no run.json or latent cache of a stopped run")
    if config.batch_size % info.world:
        raise TrainingConfigError(
            f"batch_size = {config.batch_size} does not split over {info.world} ranks"
        )
    if config.pairs and (config.pairs % info.world
                         or (config.batch_size - 2 * config.pairs) % info.world):
        raise TrainingConfigError(
            f"pairs = {config.pairs} and the other {config.batch_size - 2 * config.pairs} rows of "
            f"the batch do not both split over {info.world} ranks")
    if config.pairs and (pair_keys is None or len(pair_keys) != len(source)):
        raise TrainingConfigError(
            f"pairs = {config.pairs} needs a pair key per clip ({len(source)}); got "
            f"{'none' if pair_keys is None else len(pair_keys)}")
    torch.manual_seed(config.seed)
    # 8.1 Model parts: from a checkpoint (the teacher for distillation) or freshly built.
    if init is not None:
        parts = load_checkpoint(init, device="cpu")
    elif config.stage == "distill":
        raise TrainingConfigError("distillation needs --init: the teacher's model checkpoint")
    else:
        parts = build_model(preset(config.model), seed=config.seed)
    if config.max_frames and config.max_frames != parts.config.max_frames:
        parts.config = dataclasses.replace(parts.config, max_frames=config.max_frames)
    # A source that says how it reads its clips (cameras, plan conventions) has the exported
    # model record it; others (synthetic clips) leave the init's record as it is.
    trained_on = getattr(source, "trained_on", None)
    if isinstance(trained_on, TrainedOnConfig):
        parts.config = dataclasses.replace(parts.config, trained_on=trained_on)
    mc = parts.config
    init_path = str(Path(init).resolve()) if init is not None else None
    dev = info.device
    parts.vae.to(dev).eval().requires_grad_(False)
    parts.text_encoder.to(dev).eval().requires_grad_(False)

    # 8.2 Clips, held-out split by episode, latent cache.
    ids = list(episodes) if episodes is not None else [source[i].episode
                                                       for i in range(len(source))]
    train_rows_all, eval_rows_all = split_by_episode(source, ids, config.held_out_episodes)
    if config.motion_threshold > 0:
        from model.data import motion_energy

        train_rows_all = [i for i in train_rows_all
                          if motion_energy(source[i].frames) > config.motion_threshold]
        if not train_rows_all:
            raise DatasetError(
                f"no clip moves more than motion_threshold = {config.motion_threshold}"
            )
    clip_ids = sorted(set(train_rows_all) | set(eval_rows_all[: config.eval_clips]))
    position = {c: k for k, c in enumerate(clip_ids)}
    train_rows = [position[c] for c in train_rows_all]
    eval_rows = [position[c] for c in eval_rows_all[: config.eval_clips]]
    pairs: list[tuple[int, int]] = []
    if config.pairs and pair_keys is not None:
        pairs = plan_pairs([pair_keys[c] for c in train_rows_all])
        if not pairs:
            raise DatasetError(
                f"pairs = {config.pairs}, but no two training clips share a pair key (clips that "
                "open on the same start under different plans)")
        if info.main:
            log(f"pairs: {len(pairs)} pairs of clips that share a start")

    use_jepa = config.stage == "teacher" and config.jepa.weight > 0
    jepa: JepaAlignment | None = None
    if use_jepa:
        torch.manual_seed(config.seed + 1)
        jepa = JepaAlignment(config.jepa, hidden_dim=mc.transformer.inner_dim,
                             teacher=_jepa_teacher(config))
        teacher_module = jepa.teacher
        if isinstance(teacher_module, nn.Module):
            teacher_module.to(dev)
    cache_hit = False
    if config.stage != "vae":
        cache, cache_hit = load_or_build_cache(out / "cache", parts, source, clip_ids, config,
                                               info, jepa=jepa, show=show_progress and info.main)

    # 8.3 What is trained, its optimizers, EMA.
    net: nn.Module
    dmd: DMD2 | None = None
    objective: nn.Module | None = None
    opt_fake: torch.optim.Optimizer | None = None
    oc = config.optim
    sharded = config.parallel == "fsdp" and info.world > 1
    if config.stage == "vae":
        net = parts.vae.vae.to(dev).train().requires_grad_(True)
        if config.vae_decoder_only:
            if init is None:
                raise TrainingConfigError("vae_decoder_only needs --init: the model whose "
                                          "encoder and latent statistics are kept")
            for frozen in (net.encoder, net.quant_conv):
                frozen.requires_grad_(False)
        trained: nn.Module = net
        params = [p for p in net.parameters() if p.requires_grad]
        named = [(n, p) for n, p in net.named_parameters() if p.requires_grad]
    elif config.stage == "teacher":
        parts.transformer.to(dev).train().requires_grad_(True)
        net = VelocityNet(parts.transformer)
        objective = TeacherObjective(net, config, jepa, parts.transformer.depth is not None).to(dev)
        if sharded and isinstance(net, VelocityNet):
            shard_teacher(net, jepa, info)
        trained = net
        params = [p for p in objective.parameters() if p.requires_grad]
        named = [(n, p) for n, p in objective.named_parameters() if p.requires_grad]
    else:
        parts.transformer.to(dev).eval()
        teacher_net = VelocityNet(parts.transformer)
        torch.manual_seed(config.seed + 2)
        dmd = DMD2(teacher_net, config.distill, feature_dim=mc.transformer.inner_dim).to(dev)
        dmd.real_score.to(dev)
        dmd.student.train().requires_grad_(True)
        dmd.fake_score.train().requires_grad_(True)
        net = dmd.student
        trained = dmd.student
        params = list(dmd.student.parameters())
        named = list(dmd.student.named_parameters())
        fake_params = [*dmd.fake_score.parameters(), *dmd.gan_head.parameters()]
        opt_fake = torch.optim.AdamW(fake_params, lr=oc.lr_fake, betas=oc.betas,
                                     weight_decay=oc.weight_decay, foreach=True)
    opt = torch.optim.AdamW(param_groups(params, named, oc.gripper_lr_scale), lr=oc.lr,
                            betas=oc.betas, weight_decay=oc.weight_decay, foreach=True)
    ema = EMA(trained, oc.ema_decay)
    ddp_objective: nn.Module | None = objective
    if objective is not None and info.world > 1 and not sharded:
        from torch.nn.parallel import DistributedDataParallel

        ddp_objective = DistributedDataParallel(objective, device_ids=None if dev.type == "cpu"
                                                else [dev.index])

    # 8.4 Resume.
    start = 0
    folder = latest_checkpoint(out) if resume else None
    if resume and folder is None and info.main:
        # Stopped before its first checkpoint (while encoding the latent cache, say): start at
        # step 0; the cache, or the parts of it that were saved, are reused.
        log(f"resume: no checkpoint in {out / 'checkpoints'} yet; starting at step 0")
    if folder is not None:
        state = json.loads((folder / "state.json").read_text(encoding="utf-8"))
        saved = TrainConfig.from_dict(state["config"])
        if saved.stage != config.stage:
            raise CheckpointError(
                f"{folder}: a {saved.stage!r} checkpoint; this run is {config.stage!r}"
            )
        if (saved.optim.gripper_lr_scale == 1.0) != (oc.gripper_lr_scale == 1.0):
            raise CheckpointError(
                f"{folder}: saved with gripper_lr_scale = {saved.optim.gripper_lr_scale}, this run "
                f"has {oc.gripper_lr_scale}: the optimizer's parameter groups differ (a scale of 1 "
                "is one group, any other two; resume with a scale on the same side of 1)")
        resumable = _resumable_modules(config.stage, trained, objective, dmd)
        weights = load_file(str(folder / "weights.safetensors"))
        for name, module in resumable.items():
            sub = {k[len(name) + 1:]: v for k, v in weights.items() if k.startswith(name + ".")}
            if sharded:
                _load_module_full(module, sub, folder / "weights.safetensors")
                continue
            missing = module.load_state_dict(sub, strict=True)
            del missing
        if sharded and objective is not None:
            ema.load_full(trained, load_file(str(folder / "ema.safetensors")))
            _load_optimizer_full(objective, opt, _optimizer_state(
                load_file(str(folder / "optim.safetensors")), state["optim"]))
        else:
            ema.shadow = {k: v.to(dev) for k, v in
                          load_file(str(folder / "ema.safetensors")).items()}
            _load_optimizer(opt, load_file(str(folder / "optim.safetensors")), state["optim"])
        # The loaded groups carry the saved factor; this run's applies, as its lr does.
        for group, fresh in zip(opt.param_groups, param_groups(params, named,
                                                               oc.gripper_lr_scale), strict=True):
            group["lr_mult"] = fresh["lr_mult"]
        if opt_fake is not None:
            _load_optimizer(opt_fake, load_file(str(folder / "optim_fake.safetensors")),
                            state["optim_fake"])
        rng = load_file(str(folder / "rng.safetensors"))
        torch.set_rng_state(rng["torch"])
        start = int(state["step"])
        if info.main:
            log(f"resumed from {folder} at step {start}")

    if info.main:
        out.mkdir(parents=True, exist_ok=True)
        _write_text_atomic(out / "run.json", json.dumps(
            {"train": config.to_dict(), "model": mc.to_dict(), "world_size": info.world,
             "init": init_path}, indent=2))

    # 8.5 Steps.
    losses: list[float] = []
    all_stats: list[dict[str, float]] = []
    evals: list[dict[str, float]] = []
    end = config.steps if stop_after is None else min(config.steps, start + stop_after)
    per_rank = config.batch_size // info.world
    bar = tqdm(range(start, end), desc=f"train {config.stage}", unit="step",
               disable=not (show_progress and info.main), initial=start, total=config.steps)
    # Sharded weights are gathered block by block in forward, so every rank joins an evaluation.
    evaluates = info.main or sharded
    if config.stage != "vae" and config.eval_every and start == 0 and evaluates and eval_rows:
        first_eval = _run_eval(parts, cache, eval_rows, net, dmd, config, dev, ema)
        if info.main:
            evals.append({"step": 0.0, **first_eval})
    for step in bar:
        t_step = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = oc.lr * group.get("lr_mult", 1.0) * lr_scale(step, config)
        if config.pairs:
            mine = _rank_rows(config, len(train_rows), pairs, step, info.rank, info.world)
        else:
            rows_global = (_batch_rows(len(train_rows), config.batch_size, step, config.seed)
                           if config.stage != "vae" else
                           _batch_rows(len(train_rows_all), config.batch_size, step, config.seed))
            mine = rows_global[info.rank * per_rank:(info.rank + 1) * per_rank]
        with _autocast(config, dev):
            if config.stage == "vae":
                loss, stats = _vae_loss(net, source, [train_rows_all[r] for r in mine], config,
                                        dev, step, info.rank)
            elif config.stage == "teacher":
                run_objective = ddp_objective
                if run_objective is None:
                    raise TrainingConfigError("internal: teacher objective missing")
                batch = cache.batch([train_rows[r] for r in mine], dev)
                loss, stats = run_objective(batch, step, config.seed, info.rank,
                                            pairs=config.pairs // info.world)
            else:
                if dmd is None or opt_fake is None:
                    raise TrainingConfigError("internal: distillation players missing")
                batch = cache.batch([train_rows[r] for r in mine], dev)
                stats = _distill_fake_updates(dmd, opt_fake, batch, config, step, info)
                gen = _step_generator(config.seed, step, info.rank, salt=1)
                loss, gstats = dmd.generator_loss(batch["latents"], _cond(batch),
                                                  uncond=_uncond(batch, config), generator=gen)
                stats.update(gstats)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if config.stage != "teacher":
            _all_reduce_grads(params, info.world)
        if oc.grad_clip > 0:
            stats["grad_norm"] = float(_full_value(
                torch.nn.utils.clip_grad_norm_(params, oc.grad_clip)))
        opt.step()
        ema.update(trained)
        value = float(loss.detach())
        if info.world > 1:
            t = torch.tensor([value], device=dev)
            dist.all_reduce(t)
            value = float(t) / info.world
        losses.append(value)
        stats["loss"] = value
        stats["step_s"] = time.perf_counter() - t_step
        all_stats.append(stats)
        done = step + 1
        if info.main and (done % config.log_every == 0 or done == end):
            bar.set_postfix({k: f"{v:.4g}" for k, v in stats.items()
                             if k in ("loss", "fm", "pair", "depth", "jepa", "dmd", "fake_fm", "adv_d",
                                      "recon")})
            with (out / "log.jsonl").open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"step": done, **stats}) + "\n")
        final = done == config.steps
        if config.stage != "vae" and (
                (config.eval_every and done % config.eval_every == 0) or final):
            if evaluates and eval_rows:
                scores = _run_eval(parts, cache, eval_rows, net, dmd, config, dev, ema)
                if info.main:
                    evals.append({"step": float(done), **scores})
                    log(f"eval at step {done}: " + ", ".join(
                        f"{k} {v:.2f}" for k, v in evals[-1].items() if k != "step"))
            _barrier(info)
        if (config.checkpoint_every and done % config.checkpoint_every == 0) or done == end:
            _save_train_state(out, done, config, trained, objective, dmd, ema, opt, opt_fake,
                              info, sharded=sharded, init=init_path,
                              trained_on=mc.trained_on)
    bar.close()

    # 8.6 Export the EMA model for the Predictor (after the last step only).
    model_dir: Path | None = None
    if end == config.steps and sharded:
        model_dir = _export_sharded(out / "model", parts, trained, ema, info)
    elif end == config.steps and info.main:
        model_dir = out / "model"
        live = {k: p.detach().clone() for k, p in trained.named_parameters()}
        ema.copy_to(trained)
        export = parts
        if config.stage == "distill" and dmd is not None:
            student = dmd.student
            if isinstance(student, VelocityNet):
                export = dataclasses.replace(parts, transformer=student.transformer)
        if config.stage == "vae" and not config.vae_decoder_only:
            export = _with_latent_stats(parts, source, train_rows_all[:16], dev)
        save_checkpoint(model_dir, export, overwrite=True)
        with torch.no_grad():
            for k, p in trained.named_parameters():
                p.copy_(live[k])
    _barrier(info)
    seconds = time.perf_counter() - t_start
    if info.main:
        tail = f", final loss {losses[-1]:.4g}" if losses else ""
        log(f"train {config.stage}: steps {start}->{end} of {config.steps} in {seconds:.1f} s"
            f"{tail}" + (f"; model -> {model_dir}" if model_dir else ""))
    return TrainResult(steps_done=end, start_step=start, losses=losses, evals=evals,
                       model_dir=model_dir, seconds=seconds, cache_hit=cache_hit,
                       stats=all_stats,
                       modules=_resumable_modules(config.stage, trained, objective, dmd))


def _run_eval(parts: Any, cache: LatentCache, rows: Sequence[int], net: nn.Module,
              dmd: DMD2 | None, config: TrainConfig, dev: torch.device, ema: EMA
              ) -> dict[str, float]:
    # Evaluate the EMA weights, then put the live weights back.
    live = {k: _local(p).detach().clone() for k, p in net.named_parameters()}
    ema.copy_to(net)
    was_training = net.training
    net.eval()
    try:
        if config.stage == "teacher":
            return evaluate(parts, cache, rows, teacher=net, student=None, config=config,
                            device=dev)
        if dmd is None:
            return {}
        return evaluate(parts, cache, rows, teacher=dmd.real_score, student=dmd, config=config,
                        device=dev)
    finally:
        with torch.no_grad():
            for k, p in net.named_parameters():
                _local(p).copy_(live[k])
        net.train(was_training)


def _distill_fake_updates(dmd: DMD2, opt_fake: torch.optim.Optimizer,
                          batch: dict[str, torch.Tensor], config: TrainConfig, step: int,
                          info: DistInfo) -> dict[str, float]:
    """Two time-scales: ``fake_updates_per_generator`` fake-score / GAN-head steps."""
    stats: dict[str, float] = {}
    fake_params = [p for g in opt_fake.param_groups for p in g["params"]]
    for j in range(config.distill.fake_updates_per_generator):
        gen = _step_generator(config.seed, step, info.rank, salt=100 + j)
        loss, stats = dmd.fake_score_loss(batch["latents"], _cond(batch), generator=gen)
        opt_fake.zero_grad(set_to_none=True)
        loss.backward()
        _all_reduce_grads(fake_params, info.world)
        if config.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(fake_params, config.optim.grad_clip)
        opt_fake.step()
    return dict(stats)


@torch.no_grad()
def _with_latent_stats(parts: Any, source: ClipSource, clips: Sequence[int],
                       dev: torch.device) -> Any:
    """Parts whose VAE config carries the per-channel latent mean and std of these clips.

    A VAE trained from scratch has latents of arbitrary scale; flow matching assumes roughly unit
    variance (the Wan VAEs ship such statistics), so the exported config normalises with them.
    """
    from model.vae import VideoVAE

    vae = parts.vae
    vae.eval()
    raw = VideoVAE(dataclasses.replace(vae.config, latents_mean=None, latents_std=None), vae.vae)
    z = torch.cat([raw.to(dev).encode(_frames_to_video(source[i].frames, dev)) for i in clips])
    mean = z.mean(dim=(0, 2, 3, 4)).double()
    std = z.std(dim=(0, 2, 3, 4)).double().clamp_min(1e-4)
    vae_cfg = dataclasses.replace(vae.config, latents_mean=tuple(float(v) for v in mean),
                                  latents_std=tuple(float(v) for v in std))
    config = dataclasses.replace(parts.config, vae=vae_cfg)
    return dataclasses.replace(parts, config=config, vae=VideoVAE(vae_cfg, vae.vae))


def _vae_loss(vae: nn.Module, source: ClipSource, clips: Sequence[int], config: TrainConfig,
              dev: torch.device, step: int, rank: int) -> tuple[torch.Tensor, dict[str, float]]:
    """Autoencoder stage: L1 + MSE reconstruction of the clip and a small KL (section 3.1 VAE),
    plus ``vae_object_weight`` times the same error over the object's pixels."""
    gen = _step_generator(config.seed, step, rank)
    samples = [source[i] for i in clips]
    clips_frames = [c.frames for c in samples]
    clips_masks = [c.mask for c in samples]
    if config.vae_frames:
        shortest = min(len(f) for f in clips_frames)
        if shortest < config.vae_frames:
            raise DatasetError(f"vae_frames = {config.vae_frames} but a clip has {shortest} frames")
        starts = torch.randint(0, shortest - config.vae_frames + 1, (len(clips),),
                               generator=gen).tolist()
        clips_frames = [f[s: s + config.vae_frames]
                        for f, s in zip(clips_frames, starts, strict=True)]
        clips_masks = [None if m is None else m[s: s + config.vae_frames]
                       for m, s in zip(clips_masks, starts, strict=True)]
    video = torch.cat([_frames_to_video(f, dev) for f in clips_frames])
    posterior = vae.encode(video).latent_dist  # type: ignore[operator]
    eps = torch.randn(posterior.mean.shape, generator=gen).to(dev)
    z = posterior.mean + posterior.std * eps
    recon = vae.decode(z, return_dict=False)[0]  # type: ignore[operator]
    l1 = (recon - video).abs().mean()
    mse = F.mse_loss(recon, video)
    kl = posterior.kl().mean() / posterior.mean[0].numel()
    loss = l1 + mse + config.vae_kl_weight * kl
    stats = {"recon": float(l1.detach()), "mse": float(mse.detach()), "kl": float(kl.detach())}
    if config.vae_object_weight > 0:
        obj = object_weights(clips_masks, tuple(video.shape), config.vae_object_margin, dev)
        if obj is not None:
            err = recon - video
            pixels = obj.sum() * video.shape[1]
            obj_l1 = (err.abs() * obj).sum() / pixels
            obj_mse = (err.square() * obj).sum() / pixels
            loss = loss + config.vae_object_weight * (obj_l1 + obj_mse)
            stats.update(object_recon=float(obj_l1.detach()), object_mse=float(obj_mse.detach()))
    return loss, stats


def object_weights(masks: Sequence[np.ndarray | None], shape: tuple[int, ...], margin: int,
                   dev: torch.device) -> torch.Tensor | None:
    """(B, 1, T, H, W) 0/1 weights of the object's pixels, each clip's mask (T, H, W) grown by
    ``margin`` pixels; clips without a mask weigh 0. None when no pixel is an object's."""
    b, _, t, h, w = shape
    out = torch.zeros(b, 1, t, h, w, device=dev)
    for k, m in enumerate(masks):
        if m is None:
            continue
        if m.shape != (t, h, w):
            raise DatasetError(f"object mask of shape {m.shape} for a clip of {t} frames of "
                               f"{h}x{w}")
        grown = torch.from_numpy(np.asarray(m, dtype=bool)).float().to(dev)[None]
        if margin:
            grown = F.max_pool2d(grown, 2 * margin + 1, stride=1, padding=margin)
        out[k, 0] = grown[0]
    return out if bool(out.any()) else None


def _resumable_modules(stage: Stage, trained: nn.Module, objective: nn.Module | None,
                       dmd: DMD2 | None) -> dict[str, nn.Module]:
    if stage == "distill" and dmd is not None:
        return {"student": dmd.student, "fake_score": dmd.fake_score, "gan_head": dmd.gan_head}
    if stage == "teacher" and objective is not None:
        modules: dict[str, nn.Module] = {"net": trained}
        jepa = getattr(objective, "jepa", None)
        if isinstance(jepa, nn.Module):
            modules["jepa"] = jepa
        return modules
    return {"vae": trained}


def _save_train_state(out: Path, step: int, config: TrainConfig, trained: nn.Module,
                      objective: nn.Module | None, dmd: DMD2 | None, ema: EMA,
                      opt: torch.optim.Optimizer, opt_fake: torch.optim.Optimizer | None,
                      info: DistInfo, *, sharded: bool = False,
                      init: str | None = None,
                      trained_on: TrainedOnConfig | None = None) -> None:
    modules = _resumable_modules(config.stage, trained, objective, dmd)
    # Sharded: every rank joins the gathers; rank 0 receives the full tensors and writes them.
    gathered: dict[str, dict[str, torch.Tensor]] = {}
    shadow = ema.shadow
    opt_state: torch.optim.Optimizer | dict[str, Any] = opt
    if sharded and objective is not None:
        gathered = {prefix: _gather_module(module) for prefix, module in modules.items()}
        shadow = ema.full(trained)
        opt_state = _gather_optimizer(objective, opt)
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
            tensors, meta = _optimizer_tensors(opt_state)
            save_file(tensors, str(tmp / "optim.safetensors"))
            state: dict[str, Any] = {"step": step, "config": config.to_dict(), "optim": meta,
                                     "init": init}
            if trained_on is not None and trained_on != TrainedOnConfig():
                state["trained_on"] = dataclasses.asdict(trained_on)
            if opt_fake is not None:
                tensors, meta = _optimizer_tensors(opt_fake)
                save_file(tensors, str(tmp / "optim_fake.safetensors"))
                state["optim_fake"] = meta
            rng = {"torch": torch.get_rng_state()}
            save_file(rng, str(tmp / "rng.safetensors"))
            (tmp / "state.json").write_text(json.dumps(state, indent=1), encoding="utf-8")
        _write_text_atomic(root / "latest", name)
        kept = sorted(p for p in root.glob("step-*") if p.is_dir())
        for old in kept[: max(0, len(kept) - config.keep_checkpoints)]:
            shutil.rmtree(old, ignore_errors=True)
    _barrier(info)


def _export_sharded(model_dir: Path, parts: Any, trained: nn.Module, ema: EMA,
                    info: DistInfo) -> Path | None:
    """The EMA weights of a sharded teacher as a model checkpoint: every rank swaps its EMA
    shard in, the full transformer is gathered on rank 0 (which writes it), the live shards go
    back. Returns the folder on rank 0, None elsewhere."""
    from model.checkpoint import fresh_transformer, save_checkpoint

    live = {k: _local(p).detach().clone() for k, p in trained.named_parameters()}
    ema.copy_to(trained)
    state = _gather_module(trained)
    with torch.no_grad():
        for k, p in trained.named_parameters():
            _local(p).copy_(live[k])
    if not info.main:
        return None
    prefix = "transformer."
    transformer = fresh_transformer(parts.config, torch.float32)
    transformer.load_state_dict({k[len(prefix):]: v for k, v in state.items()
                                 if k.startswith(prefix)}, strict=True)
    save_checkpoint(model_dir, dataclasses.replace(parts, transformer=transformer),
                    overwrite=True)
    return model_dir

"""The trainer: `vae`, `teacher` and `distill` stages on one process or many (torchrun).

Reads top to bottom: the velocity adapter around our transformer; the stage objectives; the
evaluation; the loop with EMA, clipping, evaluation and checkpoints; resume. Around it:
``model.train_config`` (the run's config and the recipes), ``model.latent_cache`` (each clip
encoded once, since the VAE encode is the slowest part on a CPU), ``model.train_state`` (EMA,
optimizer state, atomic writes), ``model.train_checkpoint`` (saving and resuming) and
``model.distributed`` (torchrun, DDP and FSDP2 helpers).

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

Checkpoints (``model.train_checkpoint``): ``OUT/checkpoints/step-NNNNNNN/``, the newest named by
``OUT/checkpoints/latest``, resume a run exactly. ``OUT/model/`` is a model checkpoint
(``model.checkpoint`` format, EMA weights) the Predictor loads.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

from model.config import ModelConfig, TrainedOnConfig
from model.data import ClipSource, split_by_episode
from model.distill import DMD2, capture_output, euler_sample
from model.distributed import (
    DistInfo,
    all_reduce_grads,
    barrier,
    full_value,
    init_distributed,
    local_shard,
    shard_teacher,
)
from model.jepa import (
    JepaAlignment,
    TinyVideoTeacher,
    VideoTeacher,
    load_vjepa2_teacher,
)
from model.latent_cache import LatentCache, load_or_build_cache
from model.losses import (
    add_noise,
    depth_latent_loss,
    flow_matching_loss,
    flow_target,
    future_token_mask,
    grow_masks,
    object_token_weights,
    paired_difference_loss,
    per_token_error,
    sample_sigmas,
)
from model.prope import ActionInputs
from model.train_checkpoint import (
    data_record,
    export_sharded,
    has_run,
    latest_checkpoint,
    load_train_state,
    resumable_modules,
    resume_conflict,
    resume_init,
    save_train_state,
    saved_run,
)
from model.train_config import OptimConfig, TrainConfig, recipe
from model.train_errors import CheckpointError, DatasetError, TrainingConfigError
from model.train_state import (
    EMA,
    write_text_atomic,
)
from model.transformer import DreamXTransformer, ti2v_timesteps
from model.vae import frames_to_video

# The run's config and recipes live in model.train_config; they are re-exported here, the
# trainer's public face, beside `train` itself.
__all__ = [
    "OptimConfig",
    "TrainConfig",
    "TrainResult",
    "VelocityNet",
    "latest_checkpoint",
    "recipe",
    "train",
]


# 1. The velocity adapter --------------------------------------------------------------------------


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
        timestep = ti2v_timesteps(sigma * TIMESTEP_SCALE, f // p_t, (h // p_h) * (w // p_w))
        actions = (ActionInputs(A=cond["A"], A_inv=cond["A_inv"], g=cond["g"]) if "A" in cond
                   else None)
        # The timesteps stay float32 whatever the latents' dtype (as diffusers' Wan pipelines
        # pass them): in bfloat16, 1000 sigma would be rounded to a multiple of 4 (937.5 -> 936).
        return self.transformer(latents, timestep, cond["text"], actions, depth=depth)

    def forward(self, latents: torch.Tensor, sigma: torch.Tensor,
                cond: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.full(latents, sigma, cond).sample


TIMESTEP_SCALE = 1000
"""The transformer sees ``timestep = TIMESTEP_SCALE * sigma`` in training (VelocityNet, DMD2)."""


def _check_model_fits(model: ModelConfig, config: TrainConfig) -> None:
    """Settings the trainer cannot honour are refused before any work: a timestep scale other
    than the one it trains with, and a JEPA feature block the transformer does not have."""
    for name, value in (("FlowMatchingConfig.num_train_timesteps", config.fm.num_train_timesteps),
                        ("the model's sampler.num_train_timesteps",
                         model.sampler.num_train_timesteps)):
        if value != TIMESTEP_SCALE:
            raise TrainingConfigError(f"{name} = {value}; the trainer trains with timesteps "
                                      f"{TIMESTEP_SCALE} * sigma, so expected {TIMESTEP_SCALE}")
    blocks = model.transformer.num_layers
    if not -blocks <= config.jepa.hidden_block < blocks:
        raise TrainingConfigError(f"JepaConfig.hidden_block = {config.jepa.hidden_block}; the "
                                  f"transformer has {blocks} blocks, so expected {-blocks} to "
                                  f"{blocks - 1}")


def exported_config(model: ModelConfig, config: TrainConfig) -> ModelConfig:
    """The model config a stage's export records, with the sampler that stage trained for: a
    teacher samples with N Euler steps, a distilled student with its fixed schedule (the
    DistillConfig's timesteps and shift); the other stages keep the config's sampler."""
    sampler = model.sampler
    if config.stage == "teacher":
        sampler = dataclasses.replace(sampler, kind="teacher")
    elif config.stage == "distill":
        sampler = dataclasses.replace(
            sampler, kind="student", student_shift=config.distill.shift,
            student_timesteps=tuple(int(t) for t in config.distill.student_timesteps))
    return dataclasses.replace(model, sampler=sampler)


# 2. Stage objectives ------------------------------------------------------------------------------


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
            # The latent frames' times follow the VAE's temporal factor (not always 4).
            stride = self.net.transformer.config.vae.scale_factor_temporal
            jl, js = self.jepa(hidden, batch["jepa_tokens"], batch["jepa_inside"], sigma,
                               step=step, has_mask=batch["has_mask"], generator=gen,
                               temporal_stride=stride)
            loss = loss + cfg.jepa.weight * jl
            stats["jepa"] = float(jl.detach())
            stats["jepa_gated_in"] = js["jepa_gated_in"]
        stats["loss"] = float(loss.detach())
        return loss, stats


# 3. Evaluation ------------------------------------------------------------------------------------


def psnr(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """PSNR in dB of videos in [-1, 1] (peak-to-peak 2); both are clamped to that range first
    (a VAE decode, the evaluation's reference too, can leave it, as frames in uint8 cannot)."""
    mse = float(F.mse_loss(pred.float().clamp(-1, 1), ref.float().clamp(-1, 1)))
    return float("inf") if mse == 0 else 10.0 * math.log10(4.0 / mse)


@torch.no_grad()
def evaluate(parts: Any, cache: LatentCache, rows: Sequence[int], *, teacher: nn.Module,
             student: DMD2 | None, config: TrainConfig, device: torch.device) -> dict[str, float]:
    """PSNR of decoded teacher (and student) rollouts against the VAE's reconstruction of the
    real future frames (what a model that predicts the true latents would reach), and of the
    student against the teacher."""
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


# 4. The loop --------------------------------------------------------------------------------------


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


@dataclass
class _Players:
    """What a stage trains: the network its evaluation calls, the module whose weights the EMA
    follows and the export writes, its parameters, and the stage's other players."""

    net: nn.Module
    trained: nn.Module
    params: list[nn.Parameter]
    named: list[tuple[str, nn.Parameter]]
    objective: nn.Module | None = None
    """The teacher stage's loss module (the velocity net inside, the V-JEPA projector)."""
    dmd: DMD2 | None = None
    """The distillation stage's student, fake score, GAN head and frozen real score."""
    opt_fake: torch.optim.Optimizer | None = None
    """The fake score's and GAN head's optimizer (distillation)."""


def _players(config: TrainConfig, parts: Any, jepa: JepaAlignment | None,
             init: str | Path | None, info: DistInfo, sharded: bool) -> _Players:
    """Put the stage's modules in training mode on the device: the VAE (its decoder alone with
    ``vae_decoder_only``), the teacher's velocity net and objective (sharded under FSDP), or
    DMD2's players with the fake score's own optimizer."""
    dev, mc, oc = info.device, parts.config, config.optim
    if config.stage == "vae":
        vae = parts.vae.vae.to(dev).train().requires_grad_(True)
        if config.vae_decoder_only:
            if init is None:
                raise TrainingConfigError("vae_decoder_only needs --init: the model whose "
                                          "encoder and latent statistics are kept")
            for frozen in (vae.encoder, vae.quant_conv):
                frozen.requires_grad_(False)
        return _Players(net=vae, trained=vae,
                        params=[p for p in vae.parameters() if p.requires_grad],
                        named=[(n, p) for n, p in vae.named_parameters() if p.requires_grad])
    if config.stage == "teacher":
        parts.transformer.to(dev).train().requires_grad_(True)
        velocity = VelocityNet(parts.transformer)
        objective = TeacherObjective(velocity, config, jepa,
                                     parts.transformer.depth is not None).to(dev)
        if sharded:
            shard_teacher(velocity, jepa, info)
        return _Players(net=velocity, trained=velocity, objective=objective,
                        params=[p for p in objective.parameters() if p.requires_grad],
                        named=[(n, p) for n, p in objective.named_parameters()
                               if p.requires_grad])
    parts.transformer.to(dev).eval()
    teacher_net = VelocityNet(parts.transformer)
    torch.manual_seed(config.seed + 2)
    dmd = DMD2(teacher_net, config.distill, feature_dim=mc.transformer.inner_dim).to(dev)
    dmd.real_score.to(dev)
    dmd.student.train().requires_grad_(True)
    dmd.fake_score.train().requires_grad_(True)
    fake_params = [*dmd.fake_score.parameters(), *dmd.gan_head.parameters()]
    opt_fake = torch.optim.AdamW(fake_params, lr=oc.lr_fake, betas=oc.betas,
                                 weight_decay=oc.weight_decay, foreach=True)
    return _Players(net=dmd.student, trained=dmd.student, params=list(dmd.student.parameters()),
                    named=list(dmd.student.named_parameters()), dmd=dmd, opt_fake=opt_fake)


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
    data = data_record(source)
    if not resume and has_run(out):
        # A second run into one folder would mix two runs' checkpoints, logs and exports.
        raise CheckpointError(f"{out} already holds a run (run.json or checkpoints/): pass "
                              "--resume to continue it, or give another --out for a new run")
    if resume and latest_checkpoint(out) is None and not (
        (out / "run.json").exists() or (out / "cache").is_dir()
    ):
        raise CheckpointError(f"--resume: {out / 'checkpoints'} holds no checkpoint, and {out} "
                              "has no run.json or latent cache of a stopped run")
    saved = saved_run(out) if resume else None
    if saved is not None:
        # Before any work: the run continues from what it started from, with what it was saved
        # with (a changed seed, batch or dataset would silently continue another run).
        conflict = resume_conflict(saved.config, config, saved_data=saved.data, data=data)
        if conflict is not None:
            raise CheckpointError(f"{saved.where}: {conflict}")
        init = resume_init(saved, init)
    barrier(info)  # every rank has looked at the folder before rank 0 writes to it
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
    # 4.1 Model parts: from a checkpoint (the teacher for distillation) or freshly built.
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
    _check_model_fits(mc, config)
    init_path = str(Path(init).resolve()) if init is not None else None
    dev = info.device
    parts.vae.to(dev).eval().requires_grad_(False)
    parts.text_encoder.to(dev).eval().requires_grad_(False)

    # 4.2 Clips, held-out split by episode, latent cache.
    ids = list(episodes) if episodes is not None else [source[i].episode
                                                       for i in range(len(source))]
    train_rows_all, eval_rows_all = split_by_episode(source, ids, config.held_out_episodes)
    # Without an episode to hold out, the evaluation runs on training clips: said, and marked in
    # every eval record (`on_training_clips`), since its PSNR then measures fitting, not
    # generalisation.
    on_training_clips = eval_rows_all == train_rows_all
    if on_training_clips and config.held_out_episodes > 0 and info.main:
        log(f"held_out_episodes = {config.held_out_episodes}, but the clips come from "
            f"{len(set(ids))} episode(s): none is held out, so the evaluation runs on training "
            "clips")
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

    # 4.3 What is trained, its optimizers, EMA.
    oc = config.optim
    sharded = config.parallel == "fsdp" and info.world > 1
    players = _players(config, parts, jepa, init, info, sharded)
    net, trained, objective, dmd = players.net, players.trained, players.objective, players.dmd
    params, named, opt_fake = players.params, players.named, players.opt_fake
    opt = torch.optim.AdamW(param_groups(params, named, oc.gripper_lr_scale), lr=oc.lr,
                            betas=oc.betas, weight_decay=oc.weight_decay, foreach=True)
    ema = EMA(trained, oc.ema_decay)
    ddp_objective: nn.Module | None = objective
    if objective is not None and info.world > 1 and not sharded:
        from torch.nn.parallel import DistributedDataParallel

        ddp_objective = DistributedDataParallel(objective, device_ids=None if dev.type == "cpu"
                                                else [dev.index])

    # 4.4 Resume.
    start = 0
    folder = latest_checkpoint(out) if resume else None
    if resume and folder is None and info.main:
        # Stopped before its first checkpoint (while encoding the latent cache, say): start at
        # step 0; the cache, or the parts of it that were saved, are reused.
        log(f"resume: no checkpoint in {out / 'checkpoints'} yet; starting at step 0")
    if folder is not None:
        mults = [g["lr_mult"] for g in param_groups(params, named, oc.gripper_lr_scale)]
        start = load_train_state(folder, config, trained, objective, dmd, ema, opt, opt_fake,
                                 mults, sharded=sharded, dev=dev, world=info.world)
        if info.main:
            log(f"resumed from {folder} at step {start}")
    if resume and info.main:
        _truncate_log(out / "log.jsonl", start)

    if info.main:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "run.json", json.dumps(
            {"train": config.to_dict(), "model": mc.to_dict(), "world_size": info.world,
             "init": init_path, "data": data}, indent=2))

    # 4.5 Steps.
    losses: list[float] = []
    all_stats: list[dict[str, float]] = []
    evals: list[dict[str, float]] = []
    end = config.steps if stop_after is None else min(config.steps, start + stop_after)
    per_rank = config.batch_size // info.world
    bar = tqdm(range(start, end), desc=f"train {config.stage}", unit="step",
               disable=not (show_progress and info.main), initial=start, total=config.steps)
    # Sharded weights are gathered block by block in forward, so every rank joins an evaluation.
    evaluates = info.main or sharded
    eval_mark = {"on_training_clips": 1.0} if on_training_clips else {}
    if config.stage != "vae" and config.eval_every and start == 0 and evaluates and eval_rows:
        first_eval = _run_eval(parts, cache, eval_rows, net, dmd, config, dev, ema)
        if info.main:
            evals.append({"step": 0.0, **first_eval, **eval_mark})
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
            all_reduce_grads(params, info.world)
        if oc.grad_clip > 0:
            stats["grad_norm"] = float(full_value(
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
                    evals.append({"step": float(done), **scores, **eval_mark})
                    log(f"eval at step {done}: " + ", ".join(
                        f"{k} {v:.2f}" for k, v in scores.items())
                        + (" (on training clips)" if on_training_clips else ""))
            barrier(info)
        if (config.checkpoint_every and done % config.checkpoint_every == 0) or done == end:
            save_train_state(out, done, config, trained, objective, dmd, ema, opt, opt_fake,
                              info, sharded=sharded, init=init_path,
                              trained_on=mc.trained_on, data=data)
    bar.close()

    # 4.6 Export the EMA model for the Predictor (after the last step only).
    model_dir: Path | None = None
    if end == config.steps and sharded:
        model_dir = export_sharded(
            out / "model", dataclasses.replace(parts, config=exported_config(parts.config, config)),
            trained, ema, info)
    elif end == config.steps and info.main:
        model_dir = out / "model"
        live = {k: p.detach().clone() for k, p in trained.named_parameters()}
        ema.copy_to(trained)
        export = dataclasses.replace(parts, config=exported_config(parts.config, config))
        if config.stage == "distill" and dmd is not None:
            student = dmd.student
            if isinstance(student, VelocityNet):
                export = dataclasses.replace(export, transformer=student.transformer)
        if config.stage == "vae" and not config.vae_decoder_only:
            export = _with_latent_stats(export, source, train_rows_all[:16], dev)
        save_checkpoint(model_dir, export, overwrite=True)
        with torch.no_grad():
            for k, p in trained.named_parameters():
                p.copy_(live[k])
    barrier(info)
    seconds = time.perf_counter() - t_start
    if info.main:
        tail = f", final loss {losses[-1]:.4g}" if losses else ""
        log(f"train {config.stage}: steps {start}->{end} of {config.steps} in {seconds:.1f} s"
            f"{tail}" + (f"; model -> {model_dir}" if model_dir else ""))
    return TrainResult(steps_done=end, start_step=start, losses=losses, evals=evals,
                       model_dir=model_dir, seconds=seconds, cache_hit=cache_hit,
                       stats=all_stats,
                       modules=resumable_modules(config.stage, trained, objective, dmd))


def _truncate_log(file: Path, step: int) -> None:
    """Drop the lines of ``log.jsonl`` past ``step`` (logged by the run after its last
    checkpoint, and logged again as the resumed run repeats those steps), atomically. A line
    that does not parse is a stopped run's unfinished write and goes too."""
    if not file.is_file():
        return
    kept: list[str] = []
    for line in file.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int) and (
                record["step"] <= step):
            kept.append(line)
    write_text_atomic(file, "".join(f"{line}\n" for line in kept))


def _run_eval(parts: Any, cache: LatentCache, rows: Sequence[int], net: nn.Module,
              dmd: DMD2 | None, config: TrainConfig, dev: torch.device, ema: EMA
              ) -> dict[str, float]:
    # Evaluate the EMA weights, then put the live weights back.
    live = {k: local_shard(p).detach().clone() for k, p in net.named_parameters()}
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
                local_shard(p).copy_(live[k])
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
        all_reduce_grads(fake_params, info.world)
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
    raw = raw.to(dev)
    z = torch.cat([raw.encode(frames_to_video(source[i].frames, device=dev)[None])
                   for i in clips])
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
    video = torch.cat([frames_to_video(f, device=dev)[None] for f in clips_frames])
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
        out[k, 0] = grow_masks(torch.from_numpy(np.asarray(m, dtype=bool)).to(dev), margin)
    return out if bool(out.any()) else None

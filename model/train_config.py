"""The trainer's configuration: one frozen dataclass per run (`TrainConfig`) with its optimizer
(`OptimConfig`) and the nested loss configs, and `recipe`, the default run per stage and preset.

Every field is saved with a run's checkpoints (``run.json``) and validated on construction, so a
bad value is refused before any data is read.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from model.distill import DistillConfig
from model.jepa import JepaConfig
from model.losses import FlowMatchingConfig
from model.train_errors import TrainingConfigError

__all__ = ["OptimConfig", "Stage", "TrainConfig", "recipe"]

Stage = Literal["vae", "teacher", "distill"]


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

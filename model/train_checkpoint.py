"""Training checkpoints: where a run's newest one is, what each stage saves, how a run resumes
from one, and the export of a sharded teacher's EMA weights.

A checkpoint (no pickle) is ``OUT/checkpoints/step-NNNNNNN/``: ``state.json`` (step, config,
optimizer hyper-parameters, the absolute path of the ``init`` model folder or null, the clips'
``trained_on`` record, the dataset's ``data`` record) and safetensors of the trainable weights,
EMA, optimizer moments and the torch RNG state; ``OUT/checkpoints/latest`` names the newest. Under
FSDP every rank joins the gathers and rank 0 writes full tensors, so a sharded run's files are a
replicated run's.

A run continues exactly only with what its checkpoint was saved with: :func:`resume_init` and
:func:`resume_conflict` compare the saved run with the resuming one before any work, and refuse
the settings that would change its course (the model, seed, batch, data, trained modules).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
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

__all__ = [
    "SavedRun",
    "data_record",
    "export_sharded",
    "has_run",
    "latest_checkpoint",
    "load_train_state",
    "resumable_modules",
    "resume_conflict",
    "resume_init",
    "save_train_state",
    "saved_run",
]


def latest_checkpoint(out: Path) -> Path | None:
    """`RUN/checkpoints/<latest>`, or None when the run has no checkpoint yet."""
    pointer = out / "checkpoints" / "latest"
    if not pointer.exists():
        return None
    folder = out / "checkpoints" / pointer.read_text(encoding="utf-8").strip()
    if not (folder / "state.json").exists():
        raise CheckpointError(f"{pointer} names {folder}, which has no state.json; write the "
                              "name of a complete checkpoint folder (step-*) into it")
    return folder


def has_run(out: Path) -> bool:
    """Whether ``out`` holds a run's record: its ``run.json`` or a checkpoint folder."""
    root = out / "checkpoints"
    return (out / "run.json").exists() or (root.is_dir() and (
        (root / "latest").exists() or any(p.is_dir() for p in root.glob("step-*"))))


def data_record(source: Any) -> dict[str, Any]:
    """What a checkpoint records of its clips: their count and a digest of the source's
    ``cache_key`` (the dataset and how it is read), so a resume on other data is refused."""
    key = getattr(source, "cache_key", None)
    record: dict[str, Any] = {"clips": len(source)}
    if key is not None:
        record["key"] = hashlib.sha256(str(key).encode()).hexdigest()[:16]
    return record


@dataclass(frozen=True, kw_only=True, slots=True)
class SavedRun:
    """What a stopped run recorded: in its newest checkpoint, else (stopped before the first) in
    its ``run.json``."""

    where: Path
    """The file it was read from."""
    config: TrainConfig
    init: str | None
    """The absolute path of the run's ``--init`` folder; None when it started from the preset."""
    has_init: bool
    """False for a record of an older trainer, which did not record the init."""
    data: dict[str, Any] | None
    """:func:`data_record` of its clips; None for a record of an older trainer."""


def saved_run(out: Path) -> SavedRun | None:
    """The record of the run in ``out`` (see :class:`SavedRun`); None when it has none."""
    folder = latest_checkpoint(out)
    file = folder / "state.json" if folder is not None else out / "run.json"
    if not file.is_file():
        return None
    try:
        record = json.loads(file.read_text(encoding="utf-8"))
        config = TrainConfig.from_dict(record["config" if folder is not None else "train"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{file}: unreadable run record ({exc})") from exc
    init = record.get("init")
    data = record.get("data")
    return SavedRun(where=file, config=config, init=None if init is None else str(init),
                    has_init="init" in record, data=data if isinstance(data, dict) else None)


def resume_init(saved: SavedRun, init: str | Path | None) -> str | Path | None:
    """The ``--init`` a resumed run starts from: the one its record names when none is given.
    Another one is refused (its weights are not what the run trained from); a given one is taken
    only when the recorded folder has gone (a moved copy)."""
    if not saved.has_init:  # an older trainer's record: it cannot tell
        return init
    if init is None:
        if saved.init is not None and not Path(saved.init).is_dir():
            raise CheckpointError(
                f"{saved.where}: the run started from --init {saved.init}, which is not a folder "
                "any more; pass --init with that model folder (or a copy of it)")
        return saved.init
    given = str(Path(init).resolve())
    if saved.init is None:
        raise CheckpointError(
            f"{saved.where}: saved with no --init (the {saved.config.model!r} preset, seed "
            f"{saved.config.seed}), this run gives --init {given}; resume without --init, or "
            "start a new run with another --out")
    if given != saved.init and Path(saved.init).is_dir():
        raise CheckpointError(
            f"{saved.where}: saved with --init {saved.init}, this run gives --init {given}; "
            "resume with the saved one (or without --init), or start a new run with another --out")
    return init


# Settings whose change makes a resumed run differ from the uninterrupted one: the weights built,
# the draws of clips and noise, the clips themselves.
_EXACT = ("stage", "model", "seed", "batch_size", "pairs", "held_out_episodes", "max_frames",
          "action_agnostic", "motion_threshold", "vae_decoder_only", "precision",
          "optim.betas", "optim.weight_decay", "optim.grad_clip")
# ... and those of the stage's objective (its loss terms and what the latent cache holds).
_EXACT_BY_STAGE: dict[str, tuple[str, ...]] = {
    "teacher": ("fm", "depth_max_m", "jepa_teacher"),
    "distill": ("distill",),
    "vae": ("vae_kl_weight", "vae_frames", "vae_object_weight", "vae_object_margin"),
}


def _setting(config: TrainConfig, name: str) -> Any:
    value: Any = config
    for part in name.split("."):
        value = getattr(value, part)
    return value


def resume_conflict(saved: TrainConfig, config: TrainConfig, *,
                    saved_data: dict[str, Any] | None = None,
                    data: dict[str, Any] | None = None) -> str | None:
    """Why a run of ``config`` (on ``data``) cannot continue one saved with ``saved`` (on
    ``saved_data``), or None when it can. Options that a resume may change (steps, learning
    rate and its schedule, EMA decay, evaluation, checkpoints) are not compared; every other
    one that shapes the run is (an option left out of the resuming command falls back to the
    recipe's value, and is refused here if the run was saved with another)."""
    for name in (*_EXACT, *_EXACT_BY_STAGE.get(config.stage, ())):
        a, b = _setting(saved, name), _setting(config, name)
        if a != b:
            return (f"saved with {name} = {a!r}, this run has {b!r}; a run resumes exactly "
                    f"only with its saved {name}")
    if config.stage == "teacher" and (saved.jepa.weight > 0) != (config.jepa.weight > 0):
        return (f"saved with jepa.weight = {saved.jepa.weight}, this run has "
                f"{config.jepa.weight}: the V-JEPA projector is trained only with a weight > 0, "
                "so the checkpoint's modules differ (resume with a weight on the same side of 0)")
    scale = config.optim.gripper_lr_scale
    if (saved.optim.gripper_lr_scale == 1.0) != (scale == 1.0):
        return (f"saved with gripper_lr_scale = {saved.optim.gripper_lr_scale}, this run has "
                f"{scale}: the optimizer's parameter groups differ (a scale of 1 is one group, "
                "any other two; resume with a scale on the same side of 1)")
    if saved_data is not None and data is not None and saved_data != data:
        return (f"saved with a dataset of {saved_data.get('clips')} clips (key "
                f"{saved_data.get('key')}), this run reads {data.get('clips')} clips (key "
                f"{data.get('key')}): other data, or the same read otherwise (cameras, stride, "
                "frames, plans); resume on the saved dataset")
    return None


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
                     trained_on: TrainedOnConfig | None = None,
                     data: dict[str, Any] | None = None) -> None:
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
                                    "init": init, "world_size": info.world}
            if trained_on is not None and trained_on != TrainedOnConfig():
                state["trained_on"] = dataclasses.asdict(trained_on)
            if data is not None:
                state["data"] = data
            if opt_fake is not None:
                tensors, meta = optimizer_tensors(opt_fake)
                save_file(tensors, str(tmp / "optim_fake.safetensors"))
                state["optim_fake"] = meta
            rng = {"torch": torch.get_rng_state()}
            save_file(rng, str(tmp / "rng.safetensors"))
            (tmp / "state.json").write_text(json.dumps(state, indent=1), encoding="utf-8")
        write_text_atomic(root / "latest", name)
        # The one just written always stays; of the others, the newest keep_checkpoints - 1.
        others = sorted((p for p in root.glob("step-*") if p.is_dir() and p.name != name),
                        key=_step_of)
        for old in others[: max(0, len(others) + 1 - config.keep_checkpoints)]:
            shutil.rmtree(old, ignore_errors=True)
    barrier(info)


def _step_of(folder: Path) -> int:
    """The step of a ``step-NNNNNNN`` folder (-1 for another name: removed first)."""
    tail = folder.name.removeprefix("step-")
    return int(tail) if tail.isdigit() else -1


def _load_module(module: nn.Module, tensors: dict[str, torch.Tensor], where: Path,
                 prefix: str) -> None:
    """``module.load_state_dict(tensors)``, strictly, with a mismatch named as a CheckpointError."""
    own = module.state_dict()
    missing, unexpected = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
    shaped = sorted(k for k in set(own) & set(tensors) if own[k].shape != tensors[k].shape)
    if missing or unexpected or shaped:
        parts = [f"{label} {names[:4]}{' ...' if len(names) > 4 else ''}"
                 for label, names in (("missing", missing), ("unexpected", unexpected),
                                      ("mis-shaped", shaped)) if names]
        raise CheckpointError(
            f"{where}: its {prefix!r} weights do not fit this run's model ({', '.join(parts)}); "
            "resume with the --config, --init and options the run was saved with")
    try:
        module.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{where}: its {prefix!r} weights do not load ({exc})") from exc


def load_train_state(folder: Path, config: TrainConfig, trained: nn.Module,
                     objective: nn.Module | None, dmd: DMD2 | None, ema: EMA,
                     opt: torch.optim.Optimizer, opt_fake: torch.optim.Optimizer | None,
                     lr_mults: Sequence[float], *, sharded: bool, dev: torch.device,
                     world: int = 1) -> int:
    """Restore a run from its checkpoint ``folder`` (weights, EMA, optimizers, RNG) and return
    the step it continues from. ``lr_mults`` are this run's parameter groups' factors on the
    learning rate, which apply in place of the saved ones, as this run's learning rate does.
    A checkpoint past ``config.steps``, one saved by another number of processes (``world``:
    each process draws its rows' noise), or one with a missing or damaged file, is refused."""
    try:
        step = _load_train_state(folder, config, trained, objective, dmd, ema, opt, opt_fake,
                                 lr_mults, sharded=sharded, dev=dev, world=world)
    except (OSError, json.JSONDecodeError, KeyError, SafetensorError) as error:
        raise CheckpointError(f"{folder}: a file is missing or damaged ({type(error).__name__}: "
                              f"{error}); to resume from an earlier checkpoint, write its folder "
                              f"name into {folder.parent / 'latest'}") from error
    if step > config.steps:
        raise CheckpointError(f"{folder} is at step {step}, past steps = {config.steps}: pass "
                              f"--steps {step} or more to continue it")
    return step


def _load_train_state(folder: Path, config: TrainConfig, trained: nn.Module,
                      objective: nn.Module | None, dmd: DMD2 | None, ema: EMA,
                      opt: torch.optim.Optimizer, opt_fake: torch.optim.Optimizer | None,
                      lr_mults: Sequence[float], *, sharded: bool, dev: torch.device,
                      world: int) -> int:
    state = json.loads((folder / "state.json").read_text(encoding="utf-8"))
    saved_world = int(state.get("world_size", world))  # older checkpoints do not record it
    if saved_world != world:
        raise CheckpointError(f"{folder}: saved by a run of {saved_world} process(es), this run "
                              f"has {world}: each process draws its own rows' noise, so the run "
                              f"resumes exactly only with {saved_world}")
    saved = TrainConfig.from_dict(state["config"])
    conflict = resume_conflict(saved, config)
    if conflict is not None:
        raise CheckpointError(f"{folder}: {conflict}")
    file = folder / "weights.safetensors"
    weights = load_file(str(file))
    modules = resumable_modules(config.stage, trained, objective, dmd)
    extra = sorted({k.split(".", 1)[0] for k in weights} - set(modules))
    if extra:
        raise CheckpointError(f"{file}: holds {extra} weights, which this run does not train; "
                              "resume with the options the run was saved with")
    for name, module in modules.items():
        sub = {k[len(name) + 1:]: v for k, v in weights.items() if k.startswith(name + ".")}
        if sharded:
            load_module_full(module, sub, file)
        else:
            _load_module(module, sub, file, name)
    ema_file = folder / "ema.safetensors"
    shadow = load_file(str(ema_file))
    own = {k for k, _ in trained.named_parameters()}
    if set(shadow) != own:
        raise CheckpointError(
            f"{ema_file}: its EMA holds {len(shadow)} tensors, this run's trained module "
            f"{len(own)} (missing {sorted(own - set(shadow))[:4]}, unexpected "
            f"{sorted(set(shadow) - own)[:4]})")
    try:
        if sharded and objective is not None:
            ema.load_full(trained, shadow)
            load_optimizer_full(objective, opt, optimizer_state(
                load_file(str(folder / "optim.safetensors")), state["optim"]))
        else:
            ema.shadow = {k: v.to(dev) for k, v in shadow.items()}
            load_optimizer(opt, load_file(str(folder / "optim.safetensors")), state["optim"])
        if opt_fake is not None:
            load_optimizer(opt_fake, load_file(str(folder / "optim_fake.safetensors")),
                           state["optim_fake"])
    except (ValueError, KeyError, RuntimeError) as exc:
        raise CheckpointError(
            f"{folder}: its optimizer state does not fit this run's parameters ({exc}); resume "
            "with the options the run was saved with") from exc
    for group, mult in zip(opt.param_groups, lr_mults, strict=True):
        group["lr_mult"] = mult
    if opt_fake is not None:  # loading put back the saved rate; this run's applies (no schedule)
        for group in opt_fake.param_groups:
            group["lr"] = config.optim.lr_fake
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

"""`dreamx-phi model`: create, convert and inspect world-model checkpoints.

    dreamx-phi model init --preset sim-small OUT        # random weights (branches silent)
    dreamx-phi model convert-diffusers SRC OUT          # a diffusers-format Wan2.2-TI2V-5B folder
    dreamx-phi model info CKPT                          # config summary and parameter counts
    dreamx-phi model with-vae CKPT --vae VAE OUT        # CKPT with another VAE (a checkpoint
                                                        # folder, or a training checkpoint's
                                                        # ema.safetensors / weights.safetensors)
    dreamx-phi model widen-vae CKPT OUT --base-dim N   # CKPT with a wider VAE that computes
                                                        # what its VAE computes (model.widen)
    dreamx-phi model deepen CKPT OUT --layers N         # CKPT with N transformer blocks that
                                                        # predicts as CKPT does (model.deepen)
    dreamx-phi model export RUN/checkpoints/step-N OUT [--init INIT]
                                                        # a teacher / distillation checkpoint's
                                                        # EMA weights as a model folder
    dreamx-phi model with-trained-on CKPT OUT --cameras angle --plan-poses state \
        --plan-gripper state --frame-period 0.1         # CKPT recording what it was trained on
                                                        # (for checkpoints from before the record)

Checkpoints are folders of config.json + *.safetensors (see docs/model.md); outputs are written
to a temporary folder and renamed into place.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dreamx_phi_ros.errors import DreamXError


class ModelCommandError(DreamXError):
    """A model subcommand failed (bad preset, unreadable or mismatching checkpoint)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = sub.add_parser("init", help="write a randomly initialised checkpoint of a preset "
                                       "or of a model config file")
    init.add_argument("out", type=Path, help="checkpoint folder to create")
    source = init.add_mutually_exclusive_group()
    source.add_argument("--preset", default="sim-small",
                        help="tiny | sim-small | wan2.2-ti2v-5b (default: sim-small)")
    source.add_argument("--config", type=Path, default=None,
                        help="a model config file in the format of a checkpoint's config.json "
                             "(e.g. sim-small's with a wider VAE) instead of a preset")
    init.add_argument("--seed", type=int, default=0)
    init.add_argument("--overwrite", action="store_true")
    conv = sub.add_parser("convert-diffusers",
                          help="convert a diffusers-format Wan2.2 folder (transformer/, vae/)")
    conv.add_argument("src", type=Path)
    conv.add_argument("out", type=Path)
    conv.add_argument("--base", default="wan2.2-ti2v-5b",
                      help="preset supplying resolution, horizon, arms, branches, sampler")
    conv.add_argument("--overwrite", action="store_true")
    info = sub.add_parser("info", help="print a checkpoint's config summary and parameter counts")
    info.add_argument("checkpoint", type=Path)
    swap = sub.add_parser("with-vae", help="a checkpoint with another VAE: a checkpoint folder's "
                                           "(weights and latent statistics) or a training "
                                           "checkpoint's VAE weights file")
    swap.add_argument("checkpoint", type=Path)
    swap.add_argument("out", type=Path)
    swap.add_argument("--vae", type=Path, required=True,
                      help="checkpoint folder, or ema.safetensors / weights.safetensors of a VAE "
                           "training checkpoint")
    swap.add_argument("--overwrite", action="store_true")
    gate = sub.add_parser("with-gripper-gate",
                          help="a checkpoint with zero-initialised gripper gates in its PRoPE "
                               "branches (ActionConfig.gripper_gate): predicts as before until "
                               "trained")
    gate.add_argument("checkpoint", type=Path)
    gate.add_argument("out", type=Path)
    gate.add_argument("--overwrite", action="store_true")
    toks = sub.add_parser("with-gripper-tokens",
                          help="a checkpoint with a zero-initialised gripper-token "
                               "cross-attention in every block (ActionConfig.gripper_tokens): "
                               "predicts as before until trained")
    toks.add_argument("checkpoint", type=Path)
    toks.add_argument("out", type=Path)
    toks.add_argument("--seed", type=int, default=0,
                      help="seed of the new module's random (input-side) weights")
    toks.add_argument("--overwrite", action="store_true")
    widen = sub.add_parser("widen-vae",
                           help="a checkpoint whose VAE has more channels but encodes and decodes "
                                "as before (new channels start silent), to train further")
    widen.add_argument("checkpoint", type=Path)
    widen.add_argument("out", type=Path)
    widen.add_argument("--base-dim", type=int, required=True,
                       help="the encoder's (and, without --decoder-base-dim, the decoder's) "
                            "base width")
    widen.add_argument("--decoder-base-dim", type=int, default=None,
                       help="the decoder's base width (default: --base-dim)")
    widen.add_argument("--seed", type=int, default=0,
                       help="draws the new channels' outgoing weights")
    widen.add_argument("--overwrite", action="store_true")
    deepen = sub.add_parser("deepen",
                            help="a checkpoint with more transformer blocks that predicts as "
                                 "before (each new block a silenced copy of the trained block "
                                 "after it), to train further")
    deepen.add_argument("checkpoint", type=Path)
    deepen.add_argument("out", type=Path)
    deepen.add_argument("--layers", type=int, required=True,
                        help="the new number of blocks, a multiple of the current one")
    deepen.add_argument("--overwrite", action="store_true")
    rec = sub.add_parser("with-trained-on",
                         help="a checkpoint that records which cameras and plan conventions it "
                              "was trained on (config.json trained_on), for the tools' defaults; "
                              "the weights are copied unchanged")
    rec.add_argument("checkpoint", type=Path)
    rec.add_argument("out", type=Path)
    rec.add_argument("--cameras", nargs="+", required=True,
                     help="dataset camera(s), side by side in this order, as `train --cameras`")
    rec.add_argument("--plan-poses", choices=("state", "action"), required=True)
    rec.add_argument("--plan-gripper", choices=("state", "action"), required=True)
    rec.add_argument("--frame-period", type=float, default=0.0, metavar="SECONDS",
                     help="seconds between the training clips' frames (1 / the dataset's fps, "
                          "times the clip stride); 0 = not recorded (the tools take 0.1)")
    rec.add_argument("--overwrite", action="store_true")
    exp = sub.add_parser("export", help="a training checkpoint (teacher or distill stage) as a "
                                        "model folder, without resuming the run")
    exp.add_argument("checkpoint", type=Path,
                     help="RUN/checkpoints/step-N, or RUN for its latest checkpoint")
    exp.add_argument("out", type=Path)
    exp.add_argument("--init", type=Path, default=None,
                     help="the model folder the run started from (its --init); default: the "
                          "one the checkpoint records (none: the preset rebuilt from the run's "
                          "seed, as a run without --init)")
    exp.add_argument("--weights", choices=("ema", "live"), default="ema",
                     help="EMA weights (what the trainer exports; default) or the live weights")
    exp.add_argument("--overwrite", action="store_true")


def _tiny_decoder(checkpoint: Path) -> list[Path]:
    """``checkpoint``'s `tiny_decoder/` folder, if it has one, for a copy that keeps its VAE (the
    tiny decoder names the VAE weights it was fitted to, which such a copy writes unchanged)."""
    from model.tiny_decoder import TINY_DECODER_DIR

    folder = Path(checkpoint) / TINY_DECODER_DIR
    return [folder] if folder.is_dir() else []


def with_vae(checkpoint: Path, vae: Path, out: Path, *, overwrite: bool = False) -> Path:
    """Write ``checkpoint`` with the VAE of ``vae`` to ``out`` (the transformer is unchanged).

    A folder gives its VAE weights and VAE config (latent mean/std included); a safetensors file
    of a VAE training checkpoint gives weights only, and the config stays ``checkpoint``'s.
    """
    import dataclasses

    from model.checkpoint import check_state, load_checkpoint, read_safetensors, save_checkpoint

    parts = load_checkpoint(checkpoint)
    if vae.is_dir():
        other = load_checkpoint(vae)
        config = dataclasses.replace(parts.config, vae=other.config.vae)
        parts = dataclasses.replace(parts, config=config, vae=other.vae)
    elif vae.suffix == ".safetensors" and vae.is_file():
        module = parts.vae.vae
        state = {k.removeprefix("vae."): v for k, v in read_safetensors(vae).items()}
        check_state(module.state_dict(), state, vae)
        module.load_state_dict(state)
    else:
        raise ModelCommandError(f"--vae {vae}: expected a checkpoint folder or a .safetensors file")
    return save_checkpoint(out, parts, overwrite=overwrite)


def _with_action_option(checkpoint: Path, out: Path, *, option: str, what: str,
                        is_new: Callable[[str], bool],
                        init_new: Callable[[Any, dict[str, Any]], None],
                        overwrite: bool) -> Path:
    """Write ``checkpoint`` with the boolean ``action.<option>`` on to ``out``: every tensor of the
    original is copied, and ``init_new(transformer, tensors)`` fills the ones the option adds
    (``tensors``: name -> tensor of the new state, for the names ``is_new`` accepts that the
    original lacks; any other missing name is an error)."""
    import dataclasses

    import torch

    from model.checkpoint import check_state, fresh_transformer, load_checkpoint, save_checkpoint

    parts = load_checkpoint(checkpoint)
    if getattr(parts.config.action, option):
        raise ModelCommandError(f"{checkpoint}: already has {what} (action.{option})")
    config = dataclasses.replace(
        parts.config, action=dataclasses.replace(parts.config.action, **{option: True}))
    dtype = next(parts.transformer.parameters()).dtype
    grown = fresh_transformer(config, dtype)
    state = parts.transformer.state_dict()
    new = grown.state_dict()
    check_state(new, state, checkpoint, may_miss=is_new)
    added = {k for k in new if k not in state}
    with torch.no_grad():
        init_new(grown, {k: new[k] for k in added})
        for key, tensor in new.items():
            if key in state:
                tensor.copy_(state[key])
    parts = dataclasses.replace(parts, config=config, transformer=grown)
    return save_checkpoint(out, parts, overwrite=overwrite, copy_in=_tiny_decoder(checkpoint))


def with_gripper_gate(checkpoint: Path, out: Path, *, overwrite: bool = False) -> Path:
    """Write ``checkpoint`` with ``action.gripper_gate`` on to ``out``: every tensor is copied,
    and the new gates start at zero (the identity), so the copy predicts exactly as the original."""

    def zero(_transformer: Any, tensors: dict[str, Any]) -> None:
        for tensor in tensors.values():  # zero weight and bias: 1 + W_s g = 1
            tensor.zero_()

    return _with_action_option(checkpoint, out, option="gripper_gate", what="gripper gates",
                               is_new=lambda k: ".action_branch.gripper_gate." in k,
                               init_new=zero, overwrite=overwrite)


def with_gripper_tokens(checkpoint: Path, out: Path, *, seed: int = 0,
                        overwrite: bool = False) -> Path:
    """Write ``checkpoint`` with ``action.gripper_tokens`` on to ``out``: every tensor is copied;
    the new modules' input-side weights are drawn from ``seed`` and their output projections are
    zero, so the copy predicts exactly as the original."""
    import torch

    from model.gripper_tokens import GripperTokenAttention

    def draw(transformer: Any, tensors: dict[str, Any]) -> None:
        tc, arms = transformer.config.transformer, transformer.config.action.num_arms
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for prefix, module in transformer.named_modules():  # RGB and depth blocks
                if isinstance(module, GripperTokenAttention):
                    init = GripperTokenAttention(tc.inner_dim, tc.num_attention_heads, arms,
                                                 eps=tc.eps)
                    for name, tensor in init.state_dict().items():
                        tensors[f"{prefix}.{name}"].copy_(tensor)

    return _with_action_option(checkpoint, out, option="gripper_tokens", what="gripper tokens",
                               is_new=lambda k: ".gripper_tokens." in k,
                               init_new=draw, overwrite=overwrite)


def widen_vae(checkpoint: Path, out: Path, *, base_dim: int, decoder_base_dim: int | None,
              seed: int = 0, overwrite: bool = False) -> Path:
    """Write ``checkpoint`` with its VAE widened to ``base_dim`` / ``decoder_base_dim`` (see
    `model.widen`); the transformer, the text encoder and the latent statistics are unchanged."""
    import dataclasses

    from model.checkpoint import load_checkpoint, save_checkpoint
    from model.vae import VideoVAE
    from model.widen import widen_vae as widen

    parts = load_checkpoint(checkpoint)
    old = parts.config.vae
    new = dataclasses.replace(old, base_dim=base_dim, decoder_base_dim=decoder_base_dim)
    module = widen(parts.vae.vae, old, new, seed=seed)
    config = dataclasses.replace(parts.config, vae=new)
    parts = dataclasses.replace(parts, config=config, vae=VideoVAE(new, module))
    return save_checkpoint(out, parts, overwrite=overwrite)


def deepen(checkpoint: Path, out: Path, *, layers: int, overwrite: bool = False) -> Path:
    """Write ``checkpoint`` with ``layers`` transformer blocks (see `model.deepen`); the VAE and
    the text encoder are unchanged."""
    import dataclasses

    from model.checkpoint import load_checkpoint, save_checkpoint
    from model.deepen import deepen_transformer

    parts = load_checkpoint(checkpoint)
    config, transformer = deepen_transformer(parts.transformer, layers)
    parts = dataclasses.replace(parts, config=config, transformer=transformer)
    return save_checkpoint(out, parts, overwrite=overwrite, copy_in=_tiny_decoder(checkpoint))


def with_trained_on(checkpoint: Path, out: Path, *, cameras: tuple[str, ...], plan_poses: str,
                    plan_gripper: str, frame_period_s: float = 0.0,
                    overwrite: bool = False) -> Path:
    """Write ``checkpoint`` to ``out`` with ``config.trained_on`` set; the weights (and a tiny
    decoder it has) are unchanged."""
    import dataclasses

    from model.checkpoint import load_checkpoint, save_checkpoint
    from model.config import TrainedOnConfig

    parts = load_checkpoint(checkpoint)
    record = TrainedOnConfig(cameras=cameras, plan_poses=plan_poses,  # type: ignore[arg-type]
                             plan_gripper=plan_gripper,  # type: ignore[arg-type]
                             frame_period_s=frame_period_s)
    parts = dataclasses.replace(parts, config=dataclasses.replace(parts.config,
                                                                   trained_on=record))
    return save_checkpoint(out, parts, overwrite=overwrite, copy_in=_tiny_decoder(checkpoint))


def _describe(record: Any) -> str:
    if (not record.cameras and not record.plan_poses and not record.plan_gripper
            and not record.frame_period_s):
        return "trained on: not recorded"
    period = f"{record.frame_period_s:g} s" if record.frame_period_s else "?"
    mixed = f" (mixed with {list(record.mixed_cameras)})" if record.mixed_cameras else ""
    return (f"trained on: cameras {list(record.cameras)}{mixed}, "
            f"plan poses {record.plan_poses or '?'}, "
            f"plan gripper {record.plan_gripper or '?'}, frames {period} apart")


def run(args: argparse.Namespace) -> int:
    from model.checkpoint import build_model, convert_diffusers_wan, load_checkpoint, save_checkpoint
    from model.config import ModelConfig, preset
    from model.errors import ModelError

    try:
        if args.action == "init":
            config = (ModelConfig.load_json(args.config) if args.config is not None
                      else preset(args.preset))
            path = save_checkpoint(args.out, build_model(config, seed=args.seed),
                                   overwrite=args.overwrite)
            print(f"wrote {args.config or args.preset} checkpoint (random weights) to {path}")
        elif args.action == "convert-diffusers":
            path = convert_diffusers_wan(args.src, args.out, base=preset(args.base),
                                         overwrite=args.overwrite)
            print(f"converted {args.src} to {path}")
        elif args.action == "with-vae":
            path = with_vae(args.checkpoint, args.vae, args.out, overwrite=args.overwrite)
            print(f"wrote {args.checkpoint} with the VAE of {args.vae} to {path}")
        elif args.action == "with-gripper-gate":
            path = with_gripper_gate(args.checkpoint, args.out, overwrite=args.overwrite)
            print(f"wrote {args.checkpoint} with zero-initialised gripper gates to {path}")
        elif args.action == "with-gripper-tokens":
            path = with_gripper_tokens(args.checkpoint, args.out, seed=args.seed,
                                       overwrite=args.overwrite)
            print(f"wrote {args.checkpoint} with zero-initialised gripper tokens to {path}")
        elif args.action == "widen-vae":
            path = widen_vae(args.checkpoint, args.out, base_dim=args.base_dim,
                             decoder_base_dim=args.decoder_base_dim, seed=args.seed,
                             overwrite=args.overwrite)
            print(f"wrote {args.checkpoint} with its VAE widened to base_dim {args.base_dim}, "
                  f"decoder_base_dim {args.decoder_base_dim or args.base_dim} to {path}")
        elif args.action == "deepen":
            path = deepen(args.checkpoint, args.out, layers=args.layers,
                          overwrite=args.overwrite)
            print(f"wrote {args.checkpoint} with {args.layers} transformer blocks to {path}")
        elif args.action == "export":
            from model.export import export_training_checkpoint

            path = export_training_checkpoint(args.checkpoint, args.out, init=args.init,
                                              weights=args.weights, overwrite=args.overwrite)
            print(f"wrote the {args.weights} weights of {args.checkpoint} to {path}")
        elif args.action == "with-trained-on":
            path = with_trained_on(args.checkpoint, args.out, cameras=tuple(args.cameras),
                                   plan_poses=args.plan_poses, plan_gripper=args.plan_gripper,
                                   frame_period_s=args.frame_period, overwrite=args.overwrite)
            record = load_checkpoint(path).config.trained_on
            print(f"wrote {args.checkpoint} to {path}, {_describe(record)}")
        else:
            parts = load_checkpoint(args.checkpoint)
            cfg = parts.config
            counts = {
                "transformer": sum(p.numel() for p in parts.transformer.parameters()),
                "vae": sum(p.numel() for p in parts.vae.parameters()),
                "text encoder": sum(p.numel() for p in parts.text_encoder.parameters()),
            }
            tiny = ""
            if _tiny_decoder(args.checkpoint):
                from model.tiny_decoder import load_tiny_decoder

                try:
                    decoder = load_tiny_decoder(args.checkpoint)
                    counts["tiny decoder"] = sum(p.numel() for p in decoder.parameters())
                except ModelError as error:  # the rest of the folder loads: say what is wrong
                    tiny = f"; tiny decoder refused: {error}"
            print(f"{args.checkpoint}: {cfg.name}, {cfg.height}x{cfg.width}, up to "
                  f"{cfg.max_frames} frames, arms {list(cfg.arm_names)}, sampler "
                  f"{cfg.sampler.kind}, text {cfg.text.kind}; parameters: "
                  + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in counts.items())
                  + f"{tiny}; {_describe(cfg.trained_on)}")
    except ModelError as error:
        raise ModelCommandError(str(error)) from error
    return 0

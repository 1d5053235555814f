"""`dreamx-phi model`: create, convert and inspect world-model checkpoints.

    dreamx-phi model init --preset sim-small OUT        # random weights (branches silent)
    dreamx-phi model convert-diffusers SRC OUT          # a diffusers-format Wan2.2-TI2V-5B folder
    dreamx-phi model info CKPT                          # config summary and parameter counts

Checkpoints are folders of config.json + *.safetensors (see docs/model.md); outputs are written
to a temporary folder and renamed into place.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dreamx_phi_ros.errors import DreamXError


class ModelCommandError(DreamXError):
    """A model subcommand failed (bad preset, unreadable or mismatching checkpoint)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    init = sub.add_parser("init", help="write a randomly initialised checkpoint of a preset")
    init.add_argument("out", type=Path, help="checkpoint folder to create")
    init.add_argument("--preset", default="sim-small",
                      help="tiny | sim-small | wan2.2-ti2v-5b (default: sim-small)")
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


def run(args: argparse.Namespace) -> int:
    from model.checkpoint import build_model, convert_diffusers_wan, load_checkpoint, save_checkpoint
    from model.config import preset
    from model.errors import ModelError

    try:
        if args.action == "init":
            path = save_checkpoint(args.out, build_model(preset(args.preset), seed=args.seed),
                                   overwrite=args.overwrite)
            print(f"wrote {args.preset} checkpoint (random weights) to {path}")
        elif args.action == "convert-diffusers":
            path = convert_diffusers_wan(args.src, args.out, base=preset(args.base),
                                         overwrite=args.overwrite)
            print(f"converted {args.src} to {path}")
        else:
            parts = load_checkpoint(args.checkpoint)
            cfg = parts.config
            counts = {
                "transformer": sum(p.numel() for p in parts.transformer.parameters()),
                "vae": sum(p.numel() for p in parts.vae.parameters()),
                "text encoder": sum(p.numel() for p in parts.text_encoder.parameters()),
            }
            print(f"{args.checkpoint}: {cfg.name}, {cfg.height}x{cfg.width}, up to "
                  f"{cfg.max_frames} frames, arms {list(cfg.arm_names)}, sampler "
                  f"{cfg.sampler.kind}, text {cfg.text.kind}; parameters: "
                  + ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in counts.items()))
    except ModelError as error:
        raise ModelCommandError(str(error)) from error
    return 0

"""`dreamx-phi`: one command with subcommands.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``.
Only the chosen subcommand's module is imported, so ``dreamx-phi --help`` stays fast and a
subcommand's heavy dependencies (torch, mujoco) load only when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Protocol

from dreamx_phi_ros import __version__
from dreamx_phi_ros.errors import DreamXError

# name -> (module, one-line help). Add a line here to add a subcommand.
COMMANDS: dict[str, tuple[str, str]] = {
    "selfcheck": ("dreamx_phi_ros.selfcheck", "round-trip every message adapter on real messages"),
    "demo": ("dreamx_phi_ros.demo", "the main job on a sample bag, or --live: simulator + predictor"),
    "score": ("dreamx_phi_ros.scoring.score", "predict and rank candidate plans on a bag; HTML report"),
    "sim": ("dreamx_phi_ros.sim.cli", "record demonstrations and candidate plans in the simulator"),
    "train": ("dreamx_phi_ros.train", "train the VAE, the teacher or the distilled student"),
    "convert": ("dreamx_phi_ros.lerobot.convert", "rosbag2 recordings -> a LeRobot dataset"),
    "validate": ("dreamx_phi_ros.lerobot.validate", "check a LeRobot dataset against its format"),
    "dataset": ("dreamx_phi_ros.sim.dataset_cli", "record training episodes (scripted and perturbed plans)"),
    "train-subset": ("dreamx_phi_ros.train_subset", "train on every N-th clip start of a dataset"),
    "eval": ("dreamx_phi_ros.evaluation.command",
             "PSNR/SSIM, action faithfulness and plan choice on held-out seeds"),
    "tiny-decoder": ("dreamx_phi_ros.tiny_decoder_cli", "fit a fast tiny decoder to a checkpoint's VAE"),
    "model": ("dreamx_phi_ros.model_cli", "create, convert (diffusers Wan2.2) and inspect checkpoints"),
}


class _Command(Protocol):
    def add_arguments(self, parser: argparse.ArgumentParser) -> None: ...

    def run(self, args: argparse.Namespace) -> int: ...


def _load(name: str) -> _Command:
    module: _Command = importlib.import_module(COMMANDS[name][0])
    return module


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser; only ``command``'s module is imported to add its arguments."""
    parser = argparse.ArgumentParser(
        prog="dreamx-phi", description="DreamX-Phi ROS: see the future before the robot moves."
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (_, help_text) in COMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            _load(name).add_arguments(sub_parser)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `dreamx-phi` console script; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    try:
        return _load(args.command).run(args)
    except DreamXError as error:
        print(f"dreamx-phi {args.command}: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # the file system refused: a path that exists, is missing, is full
        print(f"dreamx-phi {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dreamx-phi {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

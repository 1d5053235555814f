"""`dreamx-phi tiny-decoder`: fit a tiny decoder to a checkpoint's VAE, write the checkpoint with it.

    dreamx-phi tiny-decoder dreamx_phi_ros/default_model runs/with_tiny --dataset DATA \\
        --run runs/tiny_decoder --clip-every 8 --steps 3000

OUT is a copy of CHECKPOINT (its files unchanged) with `tiny_decoder/` added. The predictor node
(`decoder: tiny`), `dreamx-phi score --decoder tiny` and `dreamx-phi eval --decoder tiny` then
decode with it. The run folder holds the target cache and the checkpoints; `--resume` continues
it. The last `--held-out-clips` clips (the dataset's last episodes) are not trained on, and the
command prints the PSNR against the targets (the full decoder's frames, or with `--target frames`
the true ones) on them and on the training clips. `--object-weight W` adds W times the error over
the manipulated object's pixels (the dataset's object masks); `--init CHECKPOINT` starts from the
tiny decoder that checkpoint carries (fitted to the same VAE), for example to fine-tune the default
model's with that term.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.folders import replace_folder


class TinyDecoderCommandError(DreamXError):
    """Bad options or inputs of `dreamx-phi tiny-decoder`."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="checkpoint folder whose VAE to match")
    parser.add_argument("out", type=Path, help="checkpoint folder to write (CHECKPOINT + "
                                               "tiny_decoder/)")
    parser.add_argument("--dataset", type=Path, required=True, help="LeRobot dataset of clips")
    parser.add_argument("--run", type=Path, required=True,
                        help="run folder: target cache, checkpoints, log.jsonl")
    parser.add_argument("--cameras", nargs="+", default=None,
                        help="camera(s) of the clips (default: the checkpoint's trained_on)")
    parser.add_argument("--clip-every", type=int, default=8,
                        help="keep the clips starting every N frames of an episode (default 8)")
    parser.add_argument("--held-out-clips", type=int, default=32)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--warmup-steps", type=int, default=50)
    parser.add_argument("--decay-steps", type=int, default=1000)
    parser.add_argument("--checkpoint-every", type=int, default=100)
    parser.add_argument("--channels", type=int, nargs=3, default=(32, 24, 16),
                        metavar=("C8", "C4", "C2"),
                        help="feature channels at 1/8, 1/4, 1/2 of the frame size")
    parser.add_argument("--target", choices=("full", "frames"), default="full",
                        help="what it learns to draw from the latents: the VAE decoder's output "
                             "(default) or the clips' true frames")
    parser.add_argument("--object-weight", type=float, default=0.0, metavar="W",
                        help="add W times the mean squared error over the object's pixels (its "
                             "mask grown by --object-margin); default 0: none")
    parser.add_argument("--object-margin", type=int, default=2, metavar="PX",
                        help="pixels by which the object masks are grown (default 2)")
    parser.add_argument("--init", type=Path, default=None, metavar="CHECKPOINT",
                        help="start from the tiny decoder of this checkpoint folder (its "
                             "tiny_decoder/, fitted to the same VAE); ignored when --resume "
                             "finds a checkpoint in --run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1,
                        help="PyTorch CPU threads (default 1; 0 = PyTorch's default, one per "
                             "core, faster only on a CPU nothing else uses)")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--no-progress", action="store_true")


def copy_checkpoint(checkpoint: Path, out: Path, *, overwrite: bool) -> Path:
    """Copy a checkpoint folder's files (not a tiny decoder it has) to ``out``, atomically."""
    if out.exists() and not overwrite:
        raise TinyDecoderCommandError(f"{out} exists: pass --overwrite to replace it")
    if out.resolve() == checkpoint.resolve():  # never replace the checkpoint by its own copy
        raise TinyDecoderCommandError(f"OUT {out} is CHECKPOINT: write the copy elsewhere")
    from model.tiny_decoder import TINY_DECODER_DIR

    tmp = out.with_name(f".{out.name}.partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(checkpoint, tmp, ignore=shutil.ignore_patterns(TINY_DECODER_DIR))
    return tmp


def _say(message: str) -> None:
    print(message, flush=True)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from dreamx_phi_ros.train import LeRobotClips
    from dreamx_phi_ros.train_subset import EveryNthClip
    from model.config import ModelConfig
    from model.errors import ModelError
    from model.tiny_decoder import load_tiny_decoder, save_tiny_decoder
    from model.tiny_decoder_train import TinyDecoderTrainConfig, fit_tiny_decoder

    if not (args.checkpoint / "config.json").is_file():
        raise TinyDecoderCommandError(f"CHECKPOINT {args.checkpoint}: no config.json there")
    if not (args.dataset / "meta" / "info.json").is_file():
        raise TinyDecoderCommandError(f"--dataset {args.dataset}: no meta/info.json there (not a "
                                      "LeRobot dataset)")
    if args.out.exists() and not args.overwrite:  # before the fit, not after it
        raise TinyDecoderCommandError(f"{args.out} exists: pass --overwrite to replace it")
    if args.out.resolve() == args.checkpoint.resolve():
        raise TinyDecoderCommandError(f"OUT {args.out} is CHECKPOINT: write the copy elsewhere")
    if args.clip_every < 1 or args.held_out_clips < 0 or args.threads < 0:
        raise TinyDecoderCommandError("--clip-every must be >= 1, --held-out-clips and "
                                      "--threads >= 0")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    c8, c4, c2 = args.channels
    try:
        mc = ModelConfig.load_json(args.checkpoint / "config.json")
        cameras = list(args.cameras or mc.trained_on.cameras or ("angle",))
        full = LeRobotClips(args.dataset, frames=mc.max_frames - 1, stride=1, cameras=cameras,
                            size=(mc.height, mc.width))
        source = EveryNthClip(full, args.clip_every)
        if len(source) <= args.held_out_clips:
            raise TinyDecoderCommandError(
                f"--dataset {args.dataset}: {len(source)} clips of {mc.max_frames} frames every "
                f"{args.clip_every}, not more than --held-out-clips {args.held_out_clips}")
        config = TinyDecoderTrainConfig(
            steps=args.steps, batch_size=args.batch_size, lr=args.lr,
            warmup_steps=args.warmup_steps, decay_steps=args.decay_steps,
            checkpoint_every=args.checkpoint_every, seed=args.seed,
            channels=(c8, c4, c2), target=args.target, object_weight=args.object_weight,
            object_margin=args.object_margin)
        init = load_tiny_decoder(args.init) if args.init is not None else None
        bar = tqdm(total=len(source), desc="targets", unit="clip", disable=args.no_progress)
        done = [0]

        def progress(n: int) -> None:
            bar.update(n)
            done[0] += n
            if args.no_progress and (done[0] % 100 == 0 or done[0] == len(source)):
                print(f"targets: {done[0]}/{len(source)} clips", flush=True)

        decoder, figures = fit_tiny_decoder(
            args.checkpoint, source, args.run, config, held_out=args.held_out_clips,
            resume=args.resume, init=init, log=(_say if args.no_progress else tqdm.write),
            progress=progress)
        bar.close()
        tmp = copy_checkpoint(args.checkpoint, args.out, overwrite=args.overwrite)
        save_tiny_decoder(tmp, decoder)
        (tmp / "tiny_decoder" / "fit.json").write_text(json.dumps(
            {"dataset": str(args.dataset), "cameras": cameras, "clip_every": args.clip_every,
             "init": None if args.init is None else str(args.init), **figures},
            indent=2) + "\n", encoding="utf-8")
    except BaseException as error:
        partial = args.out.with_name(f".{args.out.name}.partial")
        shutil.rmtree(partial, ignore_errors=True)  # a copy half written is of no use
        if isinstance(error, ModelError):
            raise TinyDecoderCommandError(str(error)) from error
        raise
    replace_folder(tmp, args.out)
    held = figures["held_out"]
    print(f"wrote {args.checkpoint} with a tiny decoder to {args.out}: PSNR against "
          f"{figures['against']} {figures['train']:.2f} dB on {figures['clips']['train']} training clips"
          + (f", {held:.2f} dB on {figures['clips']['held_out']} held-out clips"
             if held is not None else ""))
    return 0

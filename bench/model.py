"""World-model figures on this machine: forward, rollout and decode latency, and GFLOP/s.

    python bench/model.py                      # tiny and sim-small, 2 repeats
    python bench/model.py --presets sim-small --repeats 3 --threads 2
    python bench/model.py --presets sim-small --conv native   # PyTorch's own 3D convolutions
    python bench/model.py --presets sim-small --decoder tiny  # decode with a tiny decoder

For each preset (random weights: latency does not depend on the values) it prints
- transformer forward time (one denoising call) for K = 1 and K = 8 candidate plans,
- 4-step student rollout latency (observation + text encoding, 4 calls, VAE decode) for K = 1, 8,
- 50-step teacher rollout latency for K = 1 and 8 (one repeat: it is long),
- the decode alone (the VAE's, or the tiny decoder's) for K = 1 and 8,
- achieved GFLOP/s of the forward and the decode (FLOPs counted by torch's FlopCounterMode),
  against a plain float32 `torch.matmul` GFLOP/s measured in the same run.
The 3D convolutions run through oneDNN, as the package's Predictor runs them (`--conv native`
leaves PyTorch's choice, for comparison); `--decoder tiny` decodes with a (random) tiny decoder
of the default size (model/tiny_decoder.py) instead of the VAE's. Times are the median of the
repeats after one warm-up; the CPU may be shared, so run it twice.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import positive_int
from model.actions import pose_matrices
from model.checkpoint import ModelParts
from model.config import ModelConfig, preset
from model.errors import ModelConfigError
from model.onednn import use_native_conv3d, use_onednn_conv3d
from model.predictor import Predictor
from model.tiny_decoder import TinyDecoder, TinyDecoderConfig
from model.transformer import ti2v_timesteps


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall time of fn over `repeats` runs after `warmup` runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def flops_of(fn: Callable[[], object], predictor: Predictor) -> int:
    """FLOPs of one call (matmuls, convolutions, attention) as counted by PyTorch.

    The counter knows ``aten.convolution`` but not ``aten.mkldnn_convolution``, so it counts
    with PyTorch's own convolutions and switches oneDNN back on afterwards."""
    modules = (predictor.transformer, predictor.vae)
    native = sum(use_native_conv3d(m) for m in modules)
    try:
        with FlopCounterMode(display=False) as counter:
            fn()
    finally:
        if native:
            for m in modules:
                use_onednn_conv3d(m)
    return int(counter.get_total_flops())


def matmul_gflops(n: int = 1024, repeats: int = 5) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / timed(lambda: torch.matmul(a, b), repeats) / 1e9


def plans(cfg: ModelConfig, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    T = cfg.max_frames
    pos = np.cumsum(rng.normal(scale=0.01, size=(k, 2, T, 3)), axis=2)
    quat = np.broadcast_to([0.0, 0.0, 0.0, 1.0], (k, 2, T, 4)) + rng.normal(scale=0.02,
                                                                               size=(k, 2, T, 4))
    return pose_matrices(pos, quat), rng.uniform(0, 1, size=(k, 2, T))


def bench_preset(name: str, repeats: int, bar: tqdm, teacher_steps: int = 50,
                 onednn: bool = True, decoder: str = "full") -> list[str]:
    cfg = preset(name)
    tiny = TinyDecoder(TinyDecoderConfig(z_dim=cfg.vae.z_dim)) if decoder == "tiny" else None
    student = Predictor.from_config(cfg, onednn=onednn, tiny_decoder=tiny)
    # the same weights behind the teacher sampler (50 Euler steps)
    teacher_cfg = dataclasses.replace(cfg, sampler=dataclasses.replace(cfg.sampler,
                                                                       kind="teacher"))
    teacher = Predictor(ModelParts(config=teacher_cfg, transformer=student.transformer,
                                   vae=student.vae, text_encoder=student.text_encoder),
                        onednn=onednn, tiny_decoder=tiny)
    H, W = student.image_size
    frame = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    instruction = "pick up the red cube and place it in the bowl"
    T = cfg.max_frames
    f_lat = cfg.latent_frames(T)
    h, w = cfg.latent_size
    lines = [f"[{name}] {H}x{W}, T = {T} frames -> {f_lat} latent frames of {h}x{w}, "
             f"{f_lat * cfg.tokens_per_frame()} tokens; transformer "
             f"{sum(p.numel() for p in student.transformer.parameters()) / 1e6:.2f} M params, "
             f"VAE {sum(p.numel() for p in student.vae.parameters()) / 1e6:.2f} M; "
             f"{student.onednn_convs} 3D convolutions on oneDNN; decoder {decoder}"]
    text = student.encode_text(instruction)
    for k in (1, 8):
        poses, grips = plans(cfg, k)
        actions = student.actions_for(poses, grips)
        latents = torch.randn(k, cfg.vae.z_dim, f_lat, h, w)
        ts = ti2v_timesteps(torch.full((k,), 500.0), f_lat, cfg.tokens_per_frame())
        txt = text.expand(k, -1, -1)

        def forward(latents: torch.Tensor = latents, ts: torch.Tensor = ts,
                    txt: torch.Tensor = txt, actions: object = actions) -> object:
            with torch.no_grad():
                return student.transformer(latents, ts, txt, actions)

        def decode(latents: torch.Tensor = latents) -> object:
            with torch.no_grad():
                return (student.vae.decode(latents) if student.tiny_decoder is None
                        else student.tiny_decoder(latents))

        t_fwd = timed(forward, repeats)
        fl_fwd = flops_of(forward, student)
        bar.update()
        t_dec = timed(decode, repeats)
        fl_dec = flops_of(decode, student)
        bar.update()
        def rollout4(p: np.ndarray = poses, g: np.ndarray = grips) -> object:
            return student.predict_many(frame, instruction, p, g)

        def rollout50(p: np.ndarray = poses, g: np.ndarray = grips) -> object:
            return teacher.predict_many(frame, instruction, p, g, steps=teacher_steps)

        t_4 = timed(rollout4, repeats)
        bar.update()
        t_50 = timed(rollout50, 1, warmup=0) if teacher_steps else float("nan")
        bar.update()
        lines += [
            f"[{name}] K={k}: transformer forward {t_fwd * 1e3:8.1f} ms "
            f"({fl_fwd / 1e9:7.2f} GFLOP, {fl_fwd / t_fwd / 1e9:6.1f} GFLOP/s)",
            f"[{name}] K={k}: decode alone        {t_dec * 1e3:8.1f} ms "
            f"({fl_dec / 1e9:7.2f} GFLOP, {fl_dec / t_dec / 1e9:6.1f} GFLOP/s)",
            f"[{name}] K={k}: 4-step rollout      {t_4 * 1e3:8.1f} ms (decode included)",
        ]
        if teacher_steps:  # --teacher-steps 0 skips the teacher: no line rather than a NaN
            lines.append(f"[{name}] K={k}: {f'{teacher_steps}-step rollout':19s} "
                         f"{t_50 * 1e3:8.1f} ms (teacher, decode included, 1 run)")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "sim-small"])
    parser.add_argument("--repeats", type=positive_int, default=2)
    parser.add_argument("--threads", type=positive_int, default=torch.get_num_threads())
    parser.add_argument("--teacher-steps", type=int, default=50,
                        help="steps of the teacher rollout (0 skips it)")
    parser.add_argument("--conv", choices=("onednn", "native"), default="onednn",
                        help="3D convolution kernels: oneDNN (the Predictor's default) or "
                             "PyTorch's own choice")
    parser.add_argument("--decoder", choices=("full", "tiny"), default="full",
                        help="decode with the VAE's decoder or a tiny decoder")
    args = parser.parse_args(argv)
    if args.teacher_steps < 0:
        parser.error(f"--teacher-steps {args.teacher_steps}: expected an int >= 0 (0 skips it)")
    for name in args.presets:  # before any timing, not after the presets before it
        try:
            preset(name)
        except ModelConfigError as exc:
            parser.error(f"--presets: {exc}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    bar = tqdm(total=1 + 8 * len(args.presets), desc="bench", leave=False)
    mm = matmul_gflops()
    bar.update()
    lines = [f"torch {torch.__version__}, {args.threads} threads, conv {args.conv}; plain "
             f"float32 torch.matmul (1024^3): {mm:.1f} GFLOP/s"]
    for name in args.presets:
        lines += bench_preset(name, args.repeats, bar, args.teacher_steps,
                              onednn=args.conv == "onednn", decoder=args.decoder)
    bar.close()
    print("\n".join(lines))
    print(f"summary: {len(args.presets)} preset(s) measured, matmul {mm:.1f} GFLOP/s "
          f"(shared CPU: figures are noisy)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

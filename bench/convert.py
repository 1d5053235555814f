"""Converter throughput against its limit: encoding the same frames alone with the same codec.

Run from the repository root: ``.venv/bin/python -m bench.convert`` (``--bags DIR...`` for
recorded bags; without, contract bags of camera-like 480x640 frames are written to a temporary
folder first). Prints, for ``dreamx-phi convert --workers N``: frames/s (video frames written,
all cameras), MB/s of bag read, peak memory of the worker processes; then frames/s of PyAV
encoding the same decoded frames in one process (same codec, preset, g, crf, pix_fmt), and the
ratio. The design's goal is >= 0.8x with --workers 2.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import tempfile
import time
from pathlib import Path
from typing import cast

import numpy as np

from bench import positive_int
from dreamx_phi_ros.lerobot.bag import Bag
from dreamx_phi_ros.lerobot.decode import header_stamp_ns
from dreamx_phi_ros.lerobot.episode import _to_picture
from dreamx_phi_ros.lerobot.sync import check_monotonic, select
from dreamx_phi_ros.lerobot.synthetic import SyntheticBag, write_bag
from dreamx_phi_ros.lerobot.topics import Policy
from dreamx_phi_ros.lerobot.video import Picture, VideoConfig, VideoEncoder

_NS = 1_000_000_000


def _scene_bags(root: Path, count: int, frames: int, size: tuple[int, int]) -> list[Path]:
    """Bags whose frames look like a camera (smooth shapes moving), not like noise."""
    bags = []
    for i in range(count):
        spec = SyntheticBag(
            cameras=("top", "angle"), size=size, frames=frames, textured=True, start_s=100.0 + i
        )
        bags.append(write_bag(root / f"bag{i}", spec))
    return bags


def _cpu_s() -> float:
    """CPU seconds used so far by this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def frame_pictures(
    stamps: list[int], pictures: list[Picture], grid: np.ndarray, policy: str
) -> list[Picture]:
    """The picture each frame of ``grid`` (ns) takes under the stream's sync ``policy``, as the
    converter chooses it: a camera slower than the dataset's fps has its messages held over
    several frames, and each of those frames is encoded again."""
    order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
    ordered = np.asarray(stamps, dtype=np.int64)[order]
    keep = check_monotonic(ordered, "", "")  # the last of equal stamps, as the converter keeps
    chosen = select(ordered[keep], grid, cast(Policy, policy))  # hold or nearest: never blended
    return [pictures[int(order[keep[i]])] for i in chosen.lo]


def _encode_limit(dataset: Path, video: VideoConfig) -> tuple[int, float, float]:
    """(frames, wall s, CPU s) of encoding alone what the converter encoded: for every episode
    and video key, the frames of the same topic on the episode's fps grid (:func:`frame_pictures`),
    decoded beforehand into the very pictures the converter hands its encoder (I420 planes), so
    only PyAV encoding is timed."""
    report = json.loads((dataset / "meta/conversion.json").read_text())
    fps = int(json.loads((dataset / "meta/info.json").read_text())["fps"])
    total, seconds, cpu = 0, 0.0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for e, episode in enumerate(report["episodes"]):
            length = int(episode["length"])
            with Bag(Path(episode["bag"])) as reader:
                for key, stream in episode["sync"]["streams"].items():
                    kind = key.split(".")[1] if key.startswith("observation.") else ""
                    if kind not in ("images", "depth", "mask"):
                        continue
                    topic = stream["topic"]
                    grid = round(float(episode["start_s"]) * _NS) + np.round(
                        np.arange(length) * (_NS / fps)
                    ).astype(np.int64)
                    margin = _NS  # a message a second off the grid is used by no frame...
                    stamps, raws, before = [], [], None  # ...but the last one before it may be held
                    for _, _, raw in reader.messages([topic]):
                        stamp = header_stamp_ns(raw)  # camera streams are timed by their header
                        if stamp < grid[0] - margin:
                            if before is None or stamp >= before[0]:
                                before = (stamp, raw)
                        elif stamp <= grid[-1] + margin:
                            stamps.append(stamp)
                            raws.append(raw)
                    if before is not None:
                        stamps.insert(0, before[0])
                        raws.insert(0, before[1])
                    if not raws:
                        raise SystemExit(f"{episode['bag']}: no {topic} message for episode {e}")
                    decoded = []
                    for raw in raws:
                        picture = _to_picture("image" if kind == "images" else kind,
                                              reader.deserialize(raw, topic),
                                              float(report["depth_max_m"]))
                        picture.as_yuv()
                        decoded.append(picture)
                    pictures = frame_pictures(stamps, decoded, grid, stream["policy"])
                    path = Path(tmp) / f"{e}-{key}.mp4"
                    start, cpu_start = time.perf_counter(), _cpu_s()
                    with VideoEncoder(
                        path, fps=fps, width=pictures[0].width, height=pictures[0].height, config=video
                    ) as encoder:
                        for picture in pictures:
                            encoder.write(picture)
                    seconds += time.perf_counter() - start
                    cpu += _cpu_s() - cpu_start
                    total += len(pictures)
    return total, seconds, cpu


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bags", nargs="*", type=Path, default=None)
    parser.add_argument("--count", type=positive_int, default=4, help="synthetic bags")
    parser.add_argument("--frames", type=int, default=150, help="frames per synthetic bag")
    parser.add_argument("--height", type=positive_int, default=480)
    parser.add_argument("--width", type=positive_int, default=640)
    parser.add_argument("--workers", type=positive_int, default=2)
    parser.add_argument("--vcodec", choices=("libsvtav1", "h264"), default="libsvtav1")
    parser.add_argument("--format", choices=("v2.1", "v3.0"), default="v3.0")
    parser.add_argument(
        "--encoder-threads",
        type=positive_int,
        default=None,
        help="threads per encoder in the converter (the limit keeps the default)",
    )
    args = parser.parse_args(argv)
    if args.frames < 2:
        parser.error(f"--frames {args.frames}: expected an int >= 2 (an episode has 2 frames or more)")
    for bag in args.bags or []:
        if not bag.is_dir():
            parser.error(f"--bags {bag}: not a bag folder")

    from dreamx_phi_ros.cli import main as cli

    work = Path(tempfile.mkdtemp(prefix="bench-convert-"))
    try:
        bags = args.bags or _scene_bags(work / "bags", args.count, args.frames, (args.height, args.width))
        mb = sum(f.stat().st_size for b in bags for f in b.iterdir()) / 1e6
        out = work / "dataset"
        start, cpu_start = time.perf_counter(), _cpu_s()
        status = cli(
            [
                "convert",
                *map(str, bags),
                "--out",
                str(out),
                "--workers",
                str(args.workers),
                "--vcodec",
                args.vcodec,
                "--format",
                args.format,
                *(["--encoder-threads", str(args.encoder_threads)] if args.encoder_threads else []),
            ]
        )
        elapsed = time.perf_counter() - start
        cpu = _cpu_s() - cpu_start
        if status not in (0, 1):
            raise SystemExit(f"convert failed with status {status}")
        info = json.loads((out / "meta/info.json").read_text())
        keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
        frames = info["total_frames"] * len(keys)
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        self_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        # one bag, or --workers 1: the converter runs in this process, no worker's peak to show
        workers = f"worker {peak_mb:.0f} MiB, " if peak_mb > 0 else "no worker process, "
        print(
            f"convert --workers {args.workers} ({args.vcodec}, {args.format}): {frames} video "
            f"frames of {info['features'][keys[0]]['shape'][:2]} from {len(bags)} bag(s), "
            f"{mb:.1f} MB, in {elapsed:.2f} s -> {frames / elapsed:.1f} frames/s, "
            f"{mb / elapsed:.1f} MB/s, {cpu / frames * 1e3:.1f} CPU ms/frame; peak RSS: "
            f"{workers}main {self_mb:.0f} MiB"
        )
        video = VideoConfig(vcodec=args.vcodec)
        n, seconds, enc_cpu = _encode_limit(out, video)
        limit = n / seconds
        print(
            f"encode only (PyAV, same settings {video.options()}, one process): {n} frames in "
            f"{seconds:.2f} s -> {limit:.1f} frames/s, {enc_cpu / n * 1e3:.1f} CPU ms/frame"
        )
        print(
            f"ratio convert / encode-only: wall {frames / elapsed / limit:.2f}x, CPU time per frame "
            f"{enc_cpu / n / (cpu / frames):.2f}x (goal >= 0.8x; on a shared machine the CPU ratio "
            "is the steadier figure)"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Video files with PyAV: streaming encoder, file info as lerobot reads it, frame decoding.

Codec options follow lerobot 0.4.4 (``video_utils._get_codec_options``): g=2, crf=30, yuv420p;
libsvtav1 gets ``preset`` 12 unless another is given. Frame i has pts i in time base 1/fps.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import av
import cv2
import numpy as np

from dreamx_phi_ros.lerobot.errors import ConfigError, DatasetError

logging.getLogger("libav").setLevel(logging.ERROR)
os.environ.setdefault("SVT_LOG", "1")  # svt-av1 prints its banner on stderr otherwise


@dataclass(frozen=True, kw_only=True, slots=True)
class VideoConfig:
    """Encoder settings shared by every video of a dataset."""

    vcodec: Literal["libsvtav1", "h264"] = "libsvtav1"
    pix_fmt: Literal["yuv420p"] = "yuv420p"
    g: int | None = 2
    """Keyframe interval (frames)."""
    crf: int | None = 30
    preset: int | None = None
    """libsvtav1 speed preset; None = 12 as lerobot 0.4.4 uses."""
    threads: int | None = None
    """Encoder threads (svt-av1 ``lp``, x264 ``threads``); None = the encoder's choice."""

    def __post_init__(self) -> None:
        if self.vcodec not in ("libsvtav1", "h264"):
            raise ConfigError(f"vcodec={self.vcodec!r}: expected one of ('libsvtav1', 'h264')")
        if self.pix_fmt != "yuv420p":
            raise ConfigError(f"pix_fmt={self.pix_fmt!r}: expected 'yuv420p'")
        if self.g is not None and self.g < 1:
            raise ConfigError(f"g={self.g!r}: expected a positive keyframe interval")
        if self.crf is not None and not 0 <= self.crf <= 63:
            raise ConfigError(f"crf={self.crf!r}: expected an integer in [0, 63]")
        if self.preset is not None and not -2 <= self.preset <= 13:
            raise ConfigError(f"preset={self.preset!r}: expected an svt-av1 preset in [-2, 13]")
        if self.threads is not None and self.threads < 1:
            raise ConfigError(f"threads={self.threads!r}: expected a positive thread count")

    def options(self) -> dict[str, str]:
        """The codec options handed to FFmpeg."""
        options: dict[str, str] = {}
        if self.g is not None:
            options["g"] = str(self.g)
        if self.crf is not None:
            options["crf"] = str(self.crf)
        if self.vcodec == "libsvtav1":
            options["preset"] = str(self.preset if self.preset is not None else 12)
            if self.threads is not None:
                options["svtav1-params"] = f"lp={self.threads}"
        elif self.threads is not None:
            options["threads"] = str(self.threads)
        return options


GRAY_TO_Y = np.round(16 + np.arange(256) * (219 / 255)).astype(np.uint8)
"""Full-range grey (or JPEG luma) -> limited-range Y."""


@dataclass(slots=True)
class Picture:
    """One frame on its way to the encoder: RGB (H, W, 3), or I420 planes (3H/2, W) in limited
    range as a JPEG decodes natively; each form is computed from the other only when needed."""

    height: int
    width: int
    rgb: np.ndarray | None = None
    yuv: np.ndarray | None = None
    gray: np.ndarray | None = None

    @classmethod
    def from_rgb(cls, rgb: np.ndarray) -> Picture:
        """A picture holding an RGB array."""
        return cls(height=rgb.shape[0], width=rgb.shape[1], rgb=rgb)

    @classmethod
    def from_gray(cls, gray: np.ndarray) -> Picture:
        """A grey picture (R = G = B = gray): its I420 planes are Y = 16 + 219 g / 255, U = V = 128,
        made without an RGB image."""
        h, w = gray.shape
        yuv = np.empty((h * 3 // 2, w), dtype=np.uint8)
        yuv[:h] = cv2.LUT(gray, GRAY_TO_Y)
        yuv[h:] = 128
        return cls(height=h, width=w, yuv=yuv, gray=gray)

    def as_rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        if self.rgb is None:
            if self.gray is not None:
                self.rgb = np.repeat(self.gray[:, :, None], 3, axis=2)
            else:
                self.rgb = cv2.cvtColor(self.as_yuv(), cv2.COLOR_YUV2RGB_I420)
        return self.rgb

    def as_yuv(self) -> np.ndarray:
        """(3H/2, W) uint8 I420 planes (BT.601, limited range)."""
        if self.yuv is None:
            # OpenCV's conversion: 4x faster than swscale's default path
            self.yuv = cv2.cvtColor(np.ascontiguousarray(self.as_rgb()), cv2.COLOR_RGB2YUV_I420)
        return self.yuv


class VideoEncoder:
    """Writes RGB frames one at a time into an mp4; use as a context manager."""

    def __init__(self, path: Path, *, fps: int, width: int, height: int, config: VideoConfig) -> None:
        if width % 2 or height % 2:
            raise ConfigError(f"image size {width}x{height}: yuv420p video needs an even width and height")
        self.path = Path(path)
        self.width, self.height, self.fps = width, height, fps
        self.frames = 0
        self._container: Any = av.open(str(self.path), "w")
        try:
            stream = self._container.add_stream(config.vcodec, rate=fps, options=config.options())
            stream.pix_fmt = config.pix_fmt
            stream.width, stream.height = width, height
            stream.time_base = Fraction(1, fps)
        except Exception:
            self._container.close()
            raise
        self._stream = stream

    def write(self, image: np.ndarray | Picture) -> None:
        """Append one frame, an HxWx3 uint8 RGB array or a Picture (pts = frames written)."""
        picture = Picture.from_rgb(image) if isinstance(image, np.ndarray) else image
        if picture.rgb is not None and (
            picture.rgb.shape != (self.height, self.width, 3) or picture.rgb.dtype != np.uint8
        ):
            raise ConfigError(
                f"{self.path.name}: frame {self.frames} is {picture.rgb.shape} "
                f"{picture.rgb.dtype}, expected ({self.height}, {self.width}, 3) uint8"
            )
        if (picture.height, picture.width) != (self.height, self.width):
            raise ConfigError(
                f"{self.path.name}: frame {self.frames} is {picture.height}x{picture.width}, "
                f"expected {self.height}x{self.width}"
            )
        frame = av.VideoFrame.from_ndarray(picture.as_yuv(), format="yuv420p")
        frame.pts = self.frames
        frame.time_base = Fraction(1, self.fps)
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """Flush the encoder and close the file."""
        if self._container is None:
            return
        try:
            for packet in self._stream.encode(None):
                self._container.mux(packet)
        finally:
            self._container.close()
            self._container = None

    def abort(self) -> None:
        """Close without flushing (on failure; the caller deletes the file)."""
        if self._container is not None:
            self._container.close()
            self._container = None

    def __enter__(self) -> VideoEncoder:
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        value: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


def _pixel_channels(pix_fmt: str) -> int:
    if "gray" in pix_fmt or "depth" in pix_fmt or "monochrome" in pix_fmt:
        return 1
    if "rgba" in pix_fmt or "yuva" in pix_fmt:
        return 4
    if "rgb" in pix_fmt or "yuv" in pix_fmt:
        return 3
    raise DatasetError(f"unknown pixel format {pix_fmt!r}")


def video_info(path: Path) -> dict[str, Any]:
    """The ``info`` block lerobot's ``get_video_info`` reads from a video file."""
    try:
        with av.open(str(path), "r") as container:
            if not container.streams.video:
                return {}
            stream: Any = container.streams.video[0]
            info: dict[str, Any] = {
                "video.height": stream.height,
                "video.width": stream.width,
                "video.codec": stream.codec.canonical_name,
                "video.pix_fmt": stream.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": int(stream.base_rate),
                "video.channels": _pixel_channels(stream.pix_fmt),
            }
            has_audio = bool(container.streams.audio)
    except av.error.FFmpegError as error:
        raise DatasetError(f"{path}: not a readable video: {error}") from None
    info["has_audio"] = has_audio
    return info


def duration_s(path: Path) -> float:
    """Stream duration as lerobot's ``get_video_duration_in_s`` computes it."""
    with av.open(str(path)) as container:
        stream: Any = container.streams.video[0]
        if stream.duration is not None:
            return float(stream.duration * stream.time_base)
        return float((container.duration or 0) / av.time_base)


def frame_times(path: Path) -> list[float]:
    """Presentation times (s) of every decoded frame, in order."""
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: no video stream (truncated file?)")
            return [float(f.time) for f in container.decode(video=0) if f.time is not None]
    except av.error.FFmpegError as error:
        raise DatasetError(f"{path}: video does not decode: {error}") from None


def decode_at(
    path: Path, timestamps: list[float], *, tolerance_s: float
) -> Iterator[tuple[float, np.ndarray]]:
    """Frames (HxWx3 uint8 RGB) at the given ascending timestamps, as lerobot decodes them:
    seek to the first, decode forward, take the closest frame to each, and fail when it is further
    than ``tolerance_s`` (lerobot's timestamp rule)."""
    if not timestamps:
        return
    try:
        yield from _decode_at(path, timestamps, tolerance_s)
    except av.error.FFmpegError as error:
        raise DatasetError(f"{path}: video does not decode: {error}") from None


def _decode_at(path: Path, timestamps: list[float], tolerance_s: float) -> Iterator[tuple[float, np.ndarray]]:
    with av.open(str(path)) as container:
        if not container.streams.video:
            raise DatasetError(f"{path}: no video stream (truncated file?)")
        stream: Any = container.streams.video[0]
        container.seek(int(timestamps[0] / stream.time_base), stream=stream, backward=True, any_frame=False)
        wanted = iter(timestamps)
        target: float | None = next(wanted)
        previous: tuple[float, np.ndarray] | None = None
        for frame in container.decode(stream):
            t = float(frame.time)
            while target is not None and t >= target - tolerance_s:
                best = (t, frame.to_ndarray(format="rgb24"))
                if previous is not None and abs(previous[0] - target) < abs(t - target):
                    best = previous
                if abs(best[0] - target) > tolerance_s:
                    raise DatasetError(
                        f"{path}: no frame within {tolerance_s} s of {target:.6f} s (closest "
                        f"{best[0]:.6f} s); the video's timestamps do not follow frame_index / fps"
                    )
                yield target, best[1]
                target = next(wanted, None)
            if target is None:
                return
            previous = (t, frame.to_ndarray(format="rgb24"))
        if target is not None:
            raise DatasetError(f"{path}: video ends before {target:.6f} s")

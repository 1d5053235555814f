"""The scorer's report files: PNG contact sheets, mp4 videos, the predictions bag, index.html.

Every writer here writes into the report's temporary folder; the caller renames the folder into
place once everything is written.
"""

from __future__ import annotations

import html
import json
from collections.abc import Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

Frames = npt.NDArray[np.uint8]


def contact_sheet(predicted: Frames, recorded: Sequence[Frames | None] | None = None,
                  *, scale: int = 2) -> Frames:
    """Predicted frames in a row (labelled with k), the recorded future in a row below."""
    count, height, width = predicted.shape[:3]
    rows = [predicted]
    if recorded is not None:
        blank = np.zeros((height, width, 3), np.uint8)
        rows.append(np.stack([blank if f is None else f for f in recorded]))
    sheet = np.concatenate([np.concatenate(list(row), axis=1) for row in rows], axis=0)
    sheet = cv2.resize(sheet, (sheet.shape[1] * scale, sheet.shape[0] * scale),
                       interpolation=cv2.INTER_NEAREST)
    for k in range(count):
        cv2.putText(sheet, str(k), (k * width * scale + 3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (255, 255, 0), 1, cv2.LINE_AA)
    return np.asarray(sheet, dtype=np.uint8)


def write_png(path: Path, rgb: Frames) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise OSError(f"could not write {path}")


def write_mp4(path: Path, frames: Frames, fps: float, *, scale: int = 2) -> None:
    """H.264 (yuv420p) video of the frames, upscaled ``scale`` times (even sizes)."""
    import av

    height, width = frames.shape[1] * scale, frames.shape[2] * scale
    height, width = height + height % 2, width + width % 2
    with av.open(str(path), mode="w") as container:
        # the exact rate as a fraction (3.33 fps is 10/3, not 3): the video lasts as the plan
        stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frame in frames:
            big = cv2.resize(frame, (width, height), interpolation=cv2.INTER_NEAREST)
            for packet in stream.encode(av.VideoFrame.from_ndarray(big, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


class PredictionBag:
    """A rosbag2 MCAP bag of the predictions (``/prediction/tNNN/<candidate>/image``, rgb8 Image).

    Open the ``.mcap`` inside with Foxglove; stamps and log times are the predicted times.
    """

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        self._connections: dict[str, Any] = {}

    def write(self, topic: str, frames: Frames, stamps_ns: Sequence[int], frame_id: str) -> None:
        from msg_adapters.header import make_header
        from msg_adapters.image import array_to_image

        kind = "sensor_msgs/msg/Image"
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(topic, kind,
                                                                   typestore=self._typestore)
        for frame, stamp in zip(frames, stamps_ns, strict=True):
            msg = array_to_image(np.ascontiguousarray(frame), "rgb8",
                                 header=make_header(stamp, frame_id, "rosbags"),
                                 flavour="rosbags")
            self._writer.write(self._connections[topic], stamp,
                               self._typestore.serialize_cdr(msg, kind))

    def close(self) -> None:
        self._writer.close()


def index_html(results: dict[str, Any]) -> str:
    """The report page: per observation time a ranking table, contact sheets and videos."""
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>DreamX-Phi scores: "
        f"{e(str(results['bag']))}</title><style>body{{font-family:sans-serif;margin:2em}}"
        "table{border-collapse:collapse}td,th{border:1px solid #aaa;padding:4px 8px}"
        "img{image-rendering:pixelated;max-width:100%}</style></head><body>",
        f"<h1>Candidate plans of {e(str(results['bag']))}</h1>",
        f"<p>Model <b>{e(str(results['model']))}</b>, camera <b>{e(str(results['camera']))}</b>, "
        f"ranked by <b>{e(str(results['ranked_by']))}</b>. Top row of each sheet: predicted "
        "frames k = 0..T-1; bottom row: what the bag recorded at those times (black = not "
        "recorded). <i>Compared with</i>: <i>own rollout</i> is the future the simulator "
        "rendered for that candidate plan, <i>bag camera</i> the bag's camera at the predicted "
        "times; n/a where nothing was recorded then. Equal scores share a rank: plans that agree "
        "up to the horizon are predicted alike. Predictions as a bag: <code>predictions/</code> "
        "(open the .mcap in Foxglove); all numbers: <a href='results.json'>results.json</a>.</p>",
    ]
    for index, item in enumerate(results["observations"]):
        parts.append(f"<h2>Observation {index}: t = {item['time_s']:.3f} s "
                     f"(stamp {item['stamp_ns']})</h2><p>Instruction: "
                     f"<i>{e(item['instruction'] or '(none)')}</i></p>")
        if not item.get("ranked", True):
            parts.append("<p><b>Not ranked</b>: no goal image, and the bag recorded nothing at "
                         "the predicted times, so every candidate shares rank 1.</p>")
        parts.append("<table><tr><th>rank</th><th>candidate</th><th>kind</th>"
                     "<th>simulated success</th><th>frames</th><th>compared with</th>"
                     "<th>PSNR vs recorded (dB)</th><th>SSIM vs recorded</th>"
                     "<th>final-frame distance to goal</th></tr>")
        for c in item["candidates"]:
            parts.append(
                f"<tr><td>{c['rank']}</td><td>{e(c['name'])}</td>"
                f"<td>{e(str(c.get('kind') or ''))}</td>"
                f"<td>{e('' if c.get('success') is None else str(c['success']))}</td>"
                f"<td>{c['frames']}</td><td>{e(c['future_source'])}</td>"
                f"<td>{_fmt(c['psnr_db'])}</td><td>{_fmt(c['ssim'])}</td>"
                f"<td>{_fmt(c['goal_distance'])}</td></tr>")
        parts.append("</table>")
        for c in item["candidates"]:
            parts.append(f"<h3>#{c['rank']} {e(c['name'])}</h3><img src='{e(c['sheet'])}' "
                         f"alt='contact sheet'><br><video controls loop src='{e(c['video'])}'>"
                         "</video>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.4g}"


def write_json(path: Path, data: object) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")

"""The evaluation's figures and tables: PSNR vs horizon, the contact sheet, results.md and the
issue's bars checked against the measured figures."""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dreamx_phi_ros.evaluation.config import METHODS, EvalError

LABELS = {"student": "student (few-step)", "teacher": "teacher (N-step)",
          "copy": "copy observation", "blind": "action-blind student",
          "vae": "VAE reconstruction (bound)"}
COLOURS = {"student": (40, 110, 230), "teacher": (60, 170, 60), "copy": (128, 128, 128),
           "blind": (220, 60, 60), "vae": (200, 160, 40)}


def plot_psnr(quality: dict[str, Any], path: Path) -> None:
    """PSNR vs predicted frame index for every method (a PNG drawn with OpenCV)."""
    import cv2

    methods = [m for m in METHODS if m in quality]
    curves = {m: np.array(quality[m]["psnr_per_frame"][1:]) for m in methods}
    lo = math.floor(min(c.min() for c in curves.values()) - 1)
    hi = math.ceil(max(c.max() for c in curves.values()) + 1)
    W, H, L, R, TOP, B = 720, 440, 70, 20, 30, 130
    img = np.full((H, W, 3), 255, np.uint8)
    n = len(next(iter(curves.values())))
    def xy(k: int, v: float) -> tuple[int, int]:
        x = L + (W - L - R) * (k / max(n - 1, 1))
        y = TOP + (H - TOP - B) * (1 - (v - lo) / max(hi - lo, 1e-6))
        return round(x), round(y)
    cv2.rectangle(img, (L, TOP), (W - R, H - B), (0, 0, 0), 1)
    for v in range(lo, hi + 1, max(1, (hi - lo) // 8)):
        _, y = xy(0, v)
        cv2.line(img, (L - 4, y), (L, y), (0, 0, 0), 1)
        cv2.putText(img, f"{v}", (L - 40, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for k in range(n):
        x, _ = xy(k, lo)
        cv2.putText(img, f"{k + 1}", (x - 5, H - B + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1)
    cv2.putText(img, "predicted frame k (0.1 s per frame)", (L + 180, H - B + 35),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, "PSNR (dB) vs horizon, held-out clips", (L, 20), cv2.FONT_HERSHEY_SIMPLEX,
                0.5, (0, 0, 0), 1)
    for r, m in enumerate(methods):
        colour = COLOURS[m][::-1]
        pts = [xy(k, float(v)) for k, v in enumerate(curves[m])]
        for a, b in itertools.pairwise(pts):
            cv2.line(img, a, b, colour, 2, cv2.LINE_AA)
        y = H - B + 55 + 18 * r
        cv2.line(img, (L, y - 4), (L + 30, y - 4), colour, 2)
        cv2.putText(img, f"{LABELS[m]}: mean {quality[m]['psnr_future_mean']:.2f} dB",
                    (L + 40, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    _write_png(path, img)


def contact_sheet(videos: dict[str, NDArray[np.uint8]], path: Path, every: int = 4) -> None:
    """Rows: true frames, then each method; columns: frames 0, every, 2 * every, ..."""
    import cv2

    rows = [r for r in ("true", *METHODS) if r in videos]
    T = len(videos["true"])
    cols = list(range(0, T, every)) + ([T - 1] if (T - 1) % every else [])
    h, w = videos["true"].shape[1:3]
    label_w = 150
    img = np.full((len(rows) * (h + 4) + 20, label_w + len(cols) * (w + 4), 3), 255, np.uint8)
    for c, k in enumerate(cols):
        cv2.putText(img, f"k={k}", (label_w + c * (w + 4) + 4, 14), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1)
    for r, name in enumerate(rows):
        y = 20 + r * (h + 4)
        cv2.putText(img, LABELS.get(name, "ground truth"), (4, y + h // 2),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1)
        for c, k in enumerate(cols):
            x = label_w + c * (w + 4)
            img[y:y + h, x:x + w] = videos[name][k][..., ::-1]
    _write_png(path, img)


def _write_png(path: Path, bgr: NDArray[np.uint8]) -> None:
    import cv2

    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}.png")
    if not cv2.imwrite(str(tmp), bgr):
        raise EvalError(f"could not write {path}")
    os.replace(tmp, path)


def markdown(results: dict[str, Any]) -> str:
    q = results.get("frame_quality", {})
    lines: list[str] = []
    if results.get("student_decoder", "full") != "full":
        lines += [f"The student and the autoencoder rows decode with the "
                  f"{results['student_decoder']} decoder; the teacher with the VAE's.", ""]
    if q:
        lines += ["| method | mean PSNR frames 1..T (dB) | mean SSIM frames 1..T | "
                  "object PSNR frames 1..T (dB) | s per clip |", "|---|---|---|---|---|"]
    for m in METHODS:
        if m in q:
            o = q[m].get("object_psnr_future_mean")
            lines.append(f"| {LABELS[m]} | {q[m]['psnr_future_mean']:.2f} | "
                         f"{q[m]['ssim_future_mean']:.3f} | {'n/a' if o is None else f'{o:.2f}'} | "
                         f"{q[m]['seconds_per_clip']:.1f} |")
    c = results.get("candidates")
    if c:
        f = c["faithfulness"]
        lines += ["", "| candidate figure | value |", "|---|---|",
                  f"| action faithfulness | {'n/a' if f is None else f'{100 * f:.1f} %'} "
                  f"({c['faithful_pairs']}/{c['pairs']} pairs) |"]
        if c.get("faithfulness_interval") is not None:
            low, high = c["faithfulness_interval"]
            lines.append(f"| action faithfulness: 95 % bootstrap interval over the sets | "
                         f"{100 * low:.1f} % to {100 * high:.1f} % |")
        for kind, t in c.get("faithfulness_by_kind", {}).items():
            lines.append(f"| faithfulness when predicting `{kind}` | {100 * t['rate']:.1f} % "
                         f"({t['faithful']}/{t['pairs']}) |")
        if c["plan_choice_success"] is not None:
            hs = c.get("choice_horizons") or [c["horizon"]]
            at = (f"frame {hs[0] - 1}" if len(hs) == 1 else f"frames {hs[0] - 1}-{hs[-1] - 1}")
            lines.append(f"| plan choice at | {at} ({c['choice_horizon']}; one window = "
                         f"{c['horizon']} frames) |")
            lines.append(f"| plan choice success (model's first) | "
                         f"{100 * c['plan_choice_success']:.1f} % ({c['sets_with_a_success']} sets) |")
            lines.append(f"| plan choice success (random) | {100 * c['random_choice_success']:.1f} % |")
            if c.get("plan_choice_ratio_interval") is not None:
                low, high = c["plan_choice_ratio_interval"]
                lines.append(f"| model's first vs random: 95 % bootstrap interval over the "
                             f"{c['sets_with_a_success']} sets | {low:.2f}x to {high:.2f}x |")
            if c.get("oracle_choice_success") is not None:
                lines.append(f"| plan choice success of the true futures (a perfect predictor) | "
                             f"{100 * c['oracle_choice_success']:.1f} % |")
            if c.get("without_goal_choice_success") is not None:
                interval = c.get("without_goal_ratio_interval")
                lines.append(
                    f"| without the goal's own plan (the goal is its true end frame): model's "
                    f"first / random over the other plans, {c['without_goal_sets']} sets | "
                    f"{100 * c['without_goal_choice_success']:.1f} % / "
                    f"{100 * c['without_goal_random_success']:.1f} %"
                    + (f" ({interval[0]:.2f}x to {interval[1]:.2f}x)" if interval else "") + " |")
            if c.get("autoencoded_choice_success") is not None:
                lines.append(f"| plan choice success of the true futures through the model's "
                             f"VAE (the autoencoder's ceiling) | "
                             f"{100 * c['autoencoded_choice_success']:.1f} % |")
            if c.get("window_plan_choice_success") is not None and max(hs) > c["horizon"]:
                lines.append(f"| plan choice at one window's end (frame {c['horizon'] - 1}): "
                             f"model / perfect predictor | "
                             f"{100 * c['window_plan_choice_success']:.1f} % / "
                             f"{100 * c['window_oracle_choice_success']:.1f} % |")
            if c.get("lookalike_choice_success") is not None:
                lines.append(f"| random choice among the goal's true look-alikes "
                             f"(frame T >= {c['lookalike_psnr']:g} dB; "
                             f"{c['lookalikes_per_set']:.1f} per set, goal included) | "
                             f"{100 * c['lookalike_choice_success']:.1f} % |")
            if c.get("lookalike_model_choice_success") is not None:
                lines.append(f"| model's first among those look-alikes (telling a held grasp "
                             f"from a missed one) | "
                             f"{100 * c['lookalike_model_choice_success']:.1f} % |")
            if c.get("autoencoded_lookalike_choice_success") is not None:
                lines.append(f"| the VAE-drawn truth's first among those look-alikes | "
                             f"{100 * c['autoencoded_lookalike_choice_success']:.1f} % |")
    bars = results.get("bars", {})
    if bars:
        lines += ["", "| bar | required | measured | met |", "|---|---|---|---|"]
        for name, b in bars.items():
            lines.append(f"| {name} | {b['required']} | {b['measured']} | "
                         f"{'yes' if b['met'] else 'no'} |")
    return "\n".join(lines) + "\n"


def bars(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's bars, checked against the measured figures (never adjusted)."""
    out: dict[str, Any] = {}
    q = results.get("frame_quality", {})
    if "student" in q:
        s = q["student"]["psnr_future_mean"]
        for base in ("copy", "blind"):
            if base in q:
                gain = s - q[base]["psnr_future_mean"]
                out[f"student PSNR - {base} PSNR"] = {"required": ">= 2.0 dB",
                                                       "measured": f"{gain:+.2f} dB",
                                                       "met": bool(gain >= 2.0)}
    c = results.get("candidates")
    if c and c["faithfulness"] is not None:
        measured = f"{100 * c['faithfulness']:.1f} %"
        if c.get("faithfulness_interval") is not None:
            low, high = c["faithfulness_interval"]
            measured += f" (95 % interval {100 * low:.1f} % to {100 * high:.1f} %)"
        out["action faithfulness"] = {"required": ">= 90 %", "measured": measured,
                                      "met": bool(c["faithfulness"] >= 0.9)}
    if c and c["plan_choice_success"] is not None:
        ratio = (c["plan_choice_success"] / c["random_choice_success"]
                 if c["random_choice_success"] else float("inf"))
        measured = f"{ratio:.2f}x"
        if c.get("plan_choice_ratio_interval") is not None:
            low, high = c["plan_choice_ratio_interval"]
            measured += f" (95 % interval {low:.2f}x to {high:.2f}x)"
        out["plan choice vs random"] = {"required": ">= 2x", "measured": measured,
                                        "met": bool(ratio >= 2.0)}
    return out

"""`dreamx-phi eval`: how well a world model predicts held-out simulator rollouts, and follows plans.

Three measurements against the simulator's ground truth (seeds the training never saw):

1. **Frame quality** on clips of a held-out LeRobot dataset (``--dataset``, converted from
   ``dreamx-phi dataset --held-out`` bags): PSNR and SSIM of every predicted frame k = 0..T against
   the true frame k, for the student (its own few-step sampler), the teacher (``--teacher``,
   ``--teacher-steps`` Euler steps, 50 by default), the copy-observation baseline (frame 0
   repeated) and the action-blind baseline (the student with every PRoPE branch's output
   projection and gripper adapter zeroed, so the plan cannot reach the prediction); as a reference,
   the true clip encoded and decoded by the model's VAE (the autoencoder's share of the error). The clip's
   plan is its measured TCP trajectory with the commanded gripper openings (the reader's
   ``plan.poses`` / ``plan.grippers``), as a planner would give it. Where
   the dataset has object masks, also the PSNR over the object's pixels (:func:`object_psnr`).
2. **Action faithfulness** on candidate sets (``--candidates``, bags of ``dreamx-phi sim
   candidates``): every candidate of a set starts from the same physics state; for each ordered
   pair (i, j) of candidates whose true futures differ (mean absolute difference over frames
   1..T above ``--min-true-diff`` grey levels), the prediction for plan i counts as faithful when
   its mean PSNR over frames 1..T against i's true rollout is higher than against j's. The rate
   is also given per kind of plan i (a model that ignores its plan scores exactly 50 % overall,
   but near 100 % on the kinds whose future is the scene's usual one and near 0 % on the rest).
3. **Plan choice**: per candidate set the goal image is the true frame of a successful
   candidate (the nominal one when it succeeded) at the choice horizon, by default the end of the
   set's recorded future (``--choice-horizon end``: the episode's end, where a candidate's success
   is decided; 6.0-6.5 s after the start for the shipped sets). The model's choice is the
   candidate whose predicted frame there has the highest PSNR against the goal; past the model's
   window (17 frames, 1.6 s) the prediction chains windows, each starting from the previous
   window's last predicted frame (:mod:`dreamx_phi_ros.predictor.chain`). Its simulated success is
   compared with the expected success of a uniformly random choice (the set's success rate).
   Candidates tied at the best score share the choice: the figure is their mean success, a
   uniformly random tie-break (two plans that agree up to the horizon are one input, so their
   predictions are identical; the set's order must not decide). The same figures at the end of
   one window (or at the horizon, if it is shorter) are kept (``window`` per set,
   ``window_plan_choice_success``): at 1.6 s no outcome is decided yet, so they describe the
   first window, not the choice. Two more figures say how hard a
   set is at the horizon: the same rule applied to the simulator's true futures (a perfect
   predictor; the per-set ``same_plan_as_goal`` lists the candidates whose plan up to the horizon
   is the goal's own; ``autoencoded_choice_success`` applies it to those futures encoded and
   decoded by the model's VAE, about the best a transformer on its latents can do), and the
   expected success of a random choice among the goal's
   *look-alikes*, the candidates whose true frame there is within ``--lookalike-psnr`` dB of the
   goal (30 by default: an RMS difference under 8 grey levels, half a 24 dB model's error). Both
   describe the set; neither lowers the bar. The model's own choice among those look-alikes
   (``lookalike_model_choice_success``) is the part of plan choice that needs the object's fate:
   it can beat the random figure only by telling a held grasp from a missed one, where the whole
   set's figure can also be won by ranking an unlike successful plan first (a prediction that does
   not follow that plan, for one). ``chained_psnr_by_frame`` is the chained prediction's
   PSNR against each candidate's own truth, frame by frame: how fast the chain drifts.

Frame k of every input must be k model frame periods after frame 0 (``trained_on.frame_period_s``,
0.1 s for a model that records none): a dataset at another fps, or a set of another plan period,
is measured but warned about, and ``frame_period_s`` in ``results.json`` lists all of them.

Outputs (``--out``, written atomically): ``results.json`` (every figure, per frame and per
clip), ``results.md`` (the table), ``psnr_vs_horizon.png`` and ``contact_sheet.png`` (true frames
over the four predictions of the first clip).
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from dreamx_phi_ros.errors import DreamXError
from dreamx_phi_ros.predictor.chain import predict_chained
from dreamx_phi_ros.trained_on import frame_period_for, trained_on_of, warn_frame_period

METHODS = ("student", "teacher", "copy", "blind", "vae")
OBJECT_MARGIN = 2
"""Pixels by which the object mask is grown for the object-region PSNR."""
LABELS = {"student": "student (few-step)", "teacher": "teacher (N-step)",
          "copy": "copy observation", "blind": "action-blind student",
          "vae": "VAE reconstruction (bound)"}
COLOURS = {"student": (40, 110, 230), "teacher": (60, 170, 60), "copy": (128, 128, 128),
           "blind": (220, 60, 60), "vae": (200, 160, 40)}


class EvalError(DreamXError):
    """The evaluation cannot run with these inputs."""


@dataclass(frozen=True, kw_only=True, slots=True)
class EvalConfig:
    """What is evaluated and how."""

    clips: int = 8
    """Held-out clips for the frame-quality figures (spread evenly over the dataset's clips)."""
    clip_every: int = 32
    """Clips start at frames 0, N, 2N, ... of each held-out episode."""
    teacher_steps: int = 50
    """Euler steps of the teacher's rollouts."""
    seed: int = 0
    """Noise seed of every rollout (the same for all methods: common random numbers)."""
    camera: str = "angle"
    min_true_diff: float = 2.0
    """Grey levels (0-255): a candidate pair counts for faithfulness when its true futures differ
    by more than this (mean absolute difference over frames 1..T)."""
    lookalike_psnr: float = 30.0
    """dB: candidates whose true frame T is at least this close (PSNR) to the goal image are its
    look-alikes for the plan-choice diagnostic."""
    frames: int | None = None
    """Frames of the held-out clips and of the faithfulness rollouts (pose 0 included): None =
    the model's window (``max_frames``). A smaller value measures a longer-window model over the
    horizon of a shorter one, so that their figures compare."""
    choice_horizon: int | None = None
    """Frames of the plan-choice rollouts (pose 0 included): None = each set's whole recorded
    future, to the episode's end where its success is decided; past the model's window the
    prediction chains windows (dreamx_phi_ros.predictor.chain)."""

    plan_poses: Literal["action", "state"] = "state"
    """Where the held-out clips' plan poses come from (``ClipConfig.plan_poses``): the measured
    TCP poses (``state``) or the commanded ones (``action``, what the candidate sets and a
    planner give). Read them as the model was trained on them."""

    autoencoded: bool = True
    """Also rank each set's true end frames as the model's VAE draws them (:func:`autoencoded_ends`):
    the plan choice the autoencoder allows. Needs a model with a VAE (not a test double)."""

    def __post_init__(self) -> None:
        for name in ("clips", "clip_every", "teacher_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise EvalError(f"EvalConfig.{name}={value!r} is not valid; expected an int >= 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise EvalError(f"EvalConfig.seed={self.seed!r} is not valid; expected an int >= 0")
        if not self.camera:
            raise EvalError("EvalConfig.camera='' is not valid; expected a camera name")
        if self.frames is not None and (not isinstance(self.frames, int) or self.frames < 2):
            raise EvalError(f"EvalConfig.frames={self.frames!r} is not valid; expected None (the "
                            "model's window) or an int >= 2")
        if self.choice_horizon is not None and (not isinstance(self.choice_horizon, int)
                                                or self.choice_horizon < 2):
            raise EvalError(f"EvalConfig.choice_horizon={self.choice_horizon!r} is not valid; "
                            "expected None (the episode's end) or an int >= 2")
        if not (math.isfinite(self.min_true_diff) and self.min_true_diff >= 0):
            raise EvalError(
                f"EvalConfig.min_true_diff={self.min_true_diff!r} is not valid; expected >= 0")
        if not (math.isfinite(self.lookalike_psnr) and 0 < self.lookalike_psnr <= 100):
            raise EvalError(  # 100 dB is psnr()'s cap: the goal is always its own look-alike
                f"EvalConfig.lookalike_psnr={self.lookalike_psnr!r} is not valid; expected a "
                "PSNR in (0, 100] dB")
        if self.plan_poses not in ("action", "state"):
            raise EvalError(f"EvalConfig.plan_poses={self.plan_poses!r} is not valid; expected "
                            "'action' or 'state'")


# 1. Metrics ---------------------------------------------------------------------------------------


def psnr(pred: NDArray[np.uint8], true: NDArray[np.uint8]) -> NDArray[np.float64]:
    """PSNR in dB per frame of (T, H, W, 3) uint8 videos (peak 255; identical frames give 100)."""
    if pred.shape != true.shape:
        raise EvalError(f"psnr: shapes differ, {pred.shape} vs {true.shape}")
    err = (pred.astype(np.float64) - true.astype(np.float64)) ** 2
    mse = err.reshape(err.shape[0], -1).mean(axis=1)
    with np.errstate(divide="ignore"):
        out = 10.0 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-10))
    return np.minimum(out, 100.0)


def ssim(pred: NDArray[np.uint8], true: NDArray[np.uint8]) -> NDArray[np.float64]:
    """SSIM per frame (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K = 0.01, 0.03),
    computed per channel and averaged."""
    import cv2

    if pred.shape != true.shape:
        raise EvalError(f"ssim: shapes differ, {pred.shape} vs {true.shape}")
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    out = np.empty(pred.shape[0])

    def blur(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(cv2.GaussianBlur(a, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT))

    for k in range(pred.shape[0]):
        x = pred[k].astype(np.float64)
        y = true[k].astype(np.float64)
        mx, my = blur(x), blur(y)
        vx, vy, cxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
        out[k] = float(s.mean())
    return out


# 2. Models ----------------------------------------------------------------------------------------


def object_psnr(pred: NDArray[np.uint8], true: NDArray[np.uint8], mask: NDArray[np.bool_],
                margin: int = OBJECT_MARGIN) -> float | None:
    """dB over the object's pixels of (N, H, W, 3) frames: those of the (N, H, W) mask grown by
    ``margin`` pixels (its blurred edges); None when the mask is empty. The object is well under
    1 % of a frame, so the whole-frame PSNR hardly sees whether a prediction keeps it (identical
    pixels give 100, as :func:`psnr`)."""
    import cv2

    if pred.shape != true.shape or mask.shape != true.shape[:3]:
        raise EvalError(f"object_psnr: shapes differ, {pred.shape} vs {true.shape} with a mask "
                        f"of {mask.shape}")
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    grown = np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in mask])
    if not grown.any():
        return None
    err = (pred.astype(np.float64) - true.astype(np.float64)) ** 2
    return min(float(10 * np.log10(255.0**2 / max(float(err[grown].mean()), 1e-10))), 100.0)


def action_blind(predictor: Any) -> Any:
    """A copy of ``predictor`` whose PRoPE branches (and gripper tokens, if any) output zero:
    the plan cannot reach it."""
    import torch

    blind = copy.deepcopy(predictor)
    zeroed = 0
    with torch.no_grad():
        for name, module in blind.transformer.named_modules():
            if name.endswith("action_branch"):
                for layer in (module.to_out, module.gripper):
                    layer.weight.zero_()
                    layer.bias.zero_()
                zeroed += 1
            elif name.endswith("gripper_tokens"):
                module.reset_output()
    if zeroed == 0:
        raise EvalError("the model has no action branch to zero (no '*.action_branch' module)")
    return blind


def vae_reconstruction(predictor: Any, frames: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """The true clip through the model's VAE (encode, decode): no prediction can beat its PSNR
    by much, so it tells how much of the error is the autoencoder's. A clip of other than 4n + 1
    frames is padded by holding its last frame, as the model's windows are, and cropped back."""
    import torch

    from model.vae import frames_to_video

    pad = -(len(frames) - 1) % predictor.vae.temporal_factor
    held = np.concatenate([frames, np.repeat(frames[-1:], pad, axis=0)])
    with torch.no_grad():
        x = frames_to_video(held, device=predictor.device, dtype=predictor.dtype)[None]
        return np.asarray(predictor.decode(predictor.vae.encode(x), len(frames))[0])


def autoencoded_ends(predictor: Any, frames: NDArray[np.uint8], horizon: int) -> NDArray[np.uint8]:
    """Frame ``horizon - 1`` of each candidate's true rollout (K, N, H, W, 3) as the model's VAE
    draws it: the window of the model's length that ends there, encoded and decoded, its last
    frame (K, H, W, 3). A predicted window's last frame is decoded the same way, so a plan choice
    on these frames is about the best a prediction through this autoencoder can do: what the
    VAE does not draw (a cube's fate, say), a transformer on its latents can hardly rank."""
    first = max(0, horizon - predictor.max_frames)
    return np.stack([vae_reconstruction(predictor, v[first:horizon])[-1] for v in frames])


def _load(path: Path, decoder: str = "full") -> Any:
    from model.errors import ModelError
    from model.predictor import Predictor

    try:
        return Predictor.from_checkpoint(path, device="cpu", dtype="float32", decoder=decoder)
    except ModelError as exc:
        raise EvalError(f"{path}: {exc}") from exc


def _fit_mask(mask: NDArray[np.bool_], size: tuple[int, int]) -> NDArray[np.bool_]:
    """The mask at ``size``: every pixel the object covers in part (a small object survives)."""
    import cv2

    h, w = size
    if mask.shape[1:3] == (h, w):
        return mask
    return np.stack([cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0
                     for m in mask])


def _fit(frames: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
    import cv2

    h, w = size
    if frames.shape[1:3] == (h, w):
        return frames
    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames])


# 3. Frame quality on held-out clips ---------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class HeldOutClip:
    frames: NDArray[np.uint8]
    """(T + 1, H, W, 3) true frames."""
    poses: NDArray[np.float64]
    grippers: NDArray[np.float64]
    instruction: str
    episode: int
    start: int
    mask: NDArray[np.bool_] | None = None
    """(T + 1, H, W) manipulated-object mask, where the dataset has one."""


def held_out_clips(dataset: Path, config: EvalConfig, frames: int) -> list[HeldOutClip]:
    """``config.clips`` clips of ``frames`` frames, spread evenly over the dataset."""
    from dreamx_phi_ros.lerobot.reader import ClipConfig, ClipReader

    key = f"observation.images.{config.camera}"
    mask_key = f"observation.mask.{config.camera}"
    probe: Any = ClipReader(dataset, ClipConfig(frames=frames - 1, video_keys=()))
    videos = sorted(k for k, f in probe.info["features"].items() if f["dtype"] == "video")
    if key not in videos:
        raise EvalError(f"{dataset}: no video {key}; the dataset has {videos}")
    keys = (key, mask_key) if mask_key in videos else (key,)
    reader: Any = ClipReader(dataset, ClipConfig(frames=frames - 1, video_keys=keys,
                                                 plan_poses=config.plan_poses))
    starts = reader.clip_starts()
    rows = [i for i, (_, s) in enumerate(starts) if s % config.clip_every == 0]
    if not rows:
        raise EvalError(f"{dataset}: no clip of {frames} frames")
    pick = [rows[round(j)] for j in np.linspace(0, len(rows) - 1, min(config.clips, len(rows)))]
    out = []
    for i in dict.fromkeys(pick):
        raw = reader[i]
        e, s = starts[i]
        mask = np.asarray(raw[mask_key]).astype(bool) if mask_key in raw else None
        out.append(HeldOutClip(frames=np.asarray(raw[key]), poses=np.asarray(raw["plan.poses"]),
                               grippers=np.asarray(raw["plan.grippers"]),
                               instruction=str(raw["task"]), episode=int(e), start=int(s),
                               mask=mask if mask is not None and mask.ndim == 3 else None))
    return out


def frame_quality(student: Any, teacher: Any | None, blind: Any, clips: list[HeldOutClip],
                  config: EvalConfig, show_progress: bool = True
                  ) -> tuple[dict[str, Any], dict[str, NDArray[np.uint8]]]:
    """Per-frame PSNR/SSIM of every method on every clip, and the first clip's videos."""
    from tqdm import tqdm

    size = student.image_size
    per: dict[str, dict[str, list[list[float]]]] = {
        m: {"psnr": [], "ssim": []} for m in METHODS if m != "teacher" or teacher is not None}
    objects: dict[str, list[float]] = {m: [] for m in per}
    seconds: dict[str, float] = {m: 0.0 for m in per}
    sheet: dict[str, NDArray[np.uint8]] = {}
    for n, clip in enumerate(tqdm(clips, desc="eval clips", unit="clip", disable=not show_progress)):
        true = _fit(clip.frames, size)
        videos: dict[str, NDArray[np.uint8]] = {}
        for method in per:
            t0 = time.perf_counter()
            if method == "copy":
                videos[method] = np.repeat(true[:1], len(true), axis=0)
            elif method == "vae":
                videos[method] = vae_reconstruction(student, true)
            else:
                model = {"student": student, "teacher": teacher, "blind": blind}[method]
                steps = config.teacher_steps if method == "teacher" else None
                videos[method] = model.predict(true[0], clip.instruction, clip.poses,
                                               clip.grippers, seed=config.seed, steps=steps)
            seconds[method] += time.perf_counter() - t0
            per[method]["psnr"].append(psnr(videos[method], true).tolist())
            per[method]["ssim"].append(ssim(videos[method], true).tolist())
            if clip.mask is not None:
                mask = _fit_mask(clip.mask, size)
                value = object_psnr(videos[method][1:], true[1:], mask[1:])
                if value is not None:
                    objects[method].append(value)
        if n == 0:
            sheet = {"true": true, **videos}
    result: dict[str, Any] = {}
    for method, metrics in per.items():
        p = np.array(metrics["psnr"])
        s = np.array(metrics["ssim"])
        result[method] = {
            "psnr_per_frame": p.mean(axis=0).tolist(), "ssim_per_frame": s.mean(axis=0).tolist(),
            "psnr_future_mean": float(p[:, 1:].mean()), "ssim_future_mean": float(s[:, 1:].mean()),
            "psnr_per_clip": p[:, 1:].mean(axis=1).tolist(),
            "object_psnr_future_mean": _mean(objects[method]),
            "clips_with_object_mask": len(objects[method]),
            "seconds_per_clip": seconds[method] / len(clips),
        }
    result["clips"] = [{"episode": c.episode, "start": c.start, "instruction": c.instruction}
                       for c in clips]
    return result, sheet


# 4. Candidate sets: faithfulness and plan choice --------------------------------------------------


@dataclass(frozen=True, slots=True)
class CandidateSet:
    name: str
    frame: NDArray[np.uint8]
    instruction: str
    kinds: list[str]
    success: NDArray[np.bool_]
    poses: NDArray[np.float64]
    """(K, 2, N, 4, 4), arms [left, right]."""
    grippers: NDArray[np.float64]
    """(K, 2, N)."""
    frames: NDArray[np.uint8]
    """(K, N, H, W, 3) true frames."""
    period_s: float = 0.1
    """Seconds between the planned poses, and between the true frames."""


def choose(scores: list[float], success: NDArray[np.bool_]) -> tuple[list[int], float]:
    """The candidates ranked first (all those tied at the best score) and the expected success
    of a uniformly random choice among them."""
    best = max(scores)
    top = [k for k, v in enumerate(scores) if v == best]
    return top, float(success[top].mean())


def read_candidate_set(bag: Path, camera: str) -> CandidateSet:
    """A candidate-set bag of ``dreamx-phi sim candidates`` (storage scheme: docs/sim.md)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    from msg_adapters.compressed import compressed_to_array
    from msg_adapters.joints import jointtrajectory_to_arrays
    from msg_adapters.pose import posearray_to_matrices

    store: Any = get_typestore(Stores.ROS2_JAZZY)
    index: dict[str, Any] | None = None
    start: NDArray[np.uint8] | None = None
    instruction = ""
    plans: dict[tuple[str, str], Any] = {}
    frames: dict[str, list[tuple[int, NDArray[np.uint8]]]] = {}
    try:
        with Reader(bag) as reader:
            for conn, stamp, raw in reader.messages():
                topic = conn.topic
                if topic == "/candidates/index":
                    index = json.loads(store.deserialize_cdr(raw, conn.msgtype).data)
                elif topic == f"/observation/{camera}/image/compressed":
                    start = compressed_to_array(store.deserialize_cdr(raw, conn.msgtype))
                elif topic == "/instruction":
                    instruction = str(store.deserialize_cdr(raw, conn.msgtype).data)
                elif topic.startswith("/candidates/c"):
                    cid, rest = topic.split("/")[2], "/".join(topic.split("/")[3:])
                    if rest in ("plan/left", "plan/right", "plan/gripper"):
                        plans[(cid, rest)] = store.deserialize_cdr(raw, conn.msgtype)
                    elif rest == f"{camera}/image/compressed":
                        img = compressed_to_array(store.deserialize_cdr(raw, conn.msgtype))
                        frames.setdefault(cid, []).append((stamp, img))
    except Exception as exc:  # rosbags raises several unrelated types for unreadable bags
        raise EvalError(f"{bag}: not a readable candidate-set bag ({exc})") from exc
    if index is None or start is None:
        raise EvalError(f"{bag}: no /candidates/index or no /observation/{camera}/image/compressed "
                        "message; expected a bag of `dreamx-phi sim candidates` with that camera")
    cands = index["candidates"]
    poses, grips, videos = [], [], []
    for c in cands:
        cid = c["id"]
        left = posearray_to_matrices(plans[(cid, "plan/left")])
        right = posearray_to_matrices(plans[(cid, "plan/right")])
        names, pos, _ = jointtrajectory_to_arrays(plans[(cid, "plan/gripper")])
        order = [names.index("left"), names.index("right")]
        poses.append(np.stack([left, right]))
        grips.append(pos[:, order].T)
        videos.append(np.stack([f for _, f in sorted(frames[cid], key=lambda t: t[0])]))
    return CandidateSet(name=bag.name, frame=start, instruction=instruction,
                        kinds=[c["kind"] for c in cands],
                        success=np.array([bool(c["success"]) for c in cands]),
                        poses=np.stack(poses), grippers=np.stack(grips), frames=np.stack(videos),
                        period_s=float(index["period_ns"]) / 1e9)


def candidate_figures(student: Any, sets: list[CandidateSet], config: EvalConfig,
                      show_progress: bool = True) -> dict[str, Any]:
    """Action faithfulness over candidate pairs and plan-choice success vs random choice."""
    from tqdm import tqdm

    T = config.frames or student.max_frames
    size = student.image_size
    faithful = counted = skipped = 0
    by_kind: dict[str, list[int]] = {}  # kind of plan i -> [faithful, counted]
    choice_success: list[float] = []
    random_success: list[float] = []
    lookalike_success: list[float] = []
    lookalike_model_success: list[float] = []
    oracle_success_all: list[float] = []
    autoencoded_success: list[float] = []  # the choice on the VAE's drawing of the truth
    autoencoded_lookalike: list[float] = []
    window_success: list[float] = []
    window_oracle: list[float] = []
    per_set = []
    for cs in tqdm(sets, desc="eval candidates", unit="set", disable=not show_progress):
        n = min(T, cs.poses.shape[2], cs.frames.shape[1])
        true = np.stack([_fit(v[:n], size) for v in cs.frames])
        pred = student.predict_many(_fit(cs.frame[None], size)[0], cs.instruction,
                                    cs.poses[:, :, :n], cs.grippers[:, :, :n], seed=config.seed)
        K = len(cs.kinds)
        pairs = []
        for i in range(K):
            for j in range(K):
                if i == j:
                    continue
                diff = float(np.abs(true[i, 1:].astype(np.float64) - true[j, 1:]).mean())
                if diff <= config.min_true_diff:
                    skipped += 1
                    continue
                own = float(psnr(pred[i, 1:], true[i, 1:]).mean())
                other = float(psnr(pred[i, 1:], true[j, 1:]).mean())
                counted += 1
                faithful += own > other
                tally = by_kind.setdefault(cs.kinds[i], [0, 0])
                tally[0] += own > other
                tally[1] += 1
                pairs.append({"i": cs.kinds[i], "j": cs.kinds[j], "own_psnr": own,
                              "other_psnr": other, "true_diff": diff})
        entry: dict[str, Any] = {"set": cs.name, "kinds": cs.kinds,
                                 "success": cs.success.tolist(), "pairs": pairs}
        if cs.success.any():
            h = cs.frames.shape[1] if config.choice_horizon is None else config.choice_horizon
            h = min(h, cs.poses.shape[2], cs.frames.shape[1])
            w = min(h, n)
            window = _choice(cs, pred[:, w - 1], true[:, w - 1], w, config)
            entry.update(window)
            if h > n:  # past one window: chain windows (dreamx_phi_ros.predictor.chain)
                chained = predict_chained(student, _fit(cs.frame[None], size)[0], cs.instruction,
                                          cs.poses[:, :, :h], cs.grippers[:, :, :h],
                                          seed=config.seed,
                                          first=pred if n == student.max_frames else None)
                true_h = np.stack([_fit(v[:h], size) for v in cs.frames])
                entry.update(_choice(cs, chained[:, h - 1], true_h[:, h - 1], h, config))
                entry["chained_psnr_by_frame"] = [
                    float(psnr(chained[:, k], true_h[:, k]).mean()) for k in range(h)]
            else:
                true_h = true
            if config.autoencoded:
                auto = _choice(cs, autoencoded_ends(student, true_h, h), true_h[:, h - 1], h,
                               config)
                entry["autoencoded"] = {k: auto[k] for k in (
                    "scores", "chosen", "chosen_success", "lookalike_chosen",
                    "lookalike_chosen_success")}
                autoencoded_success.append(auto["chosen_success"])
                autoencoded_lookalike.append(auto["lookalike_chosen_success"])
            entry["window"] = window
            choice_success.append(entry["chosen_success"])
            oracle_success_all.append(entry["oracle_success"])
            lookalike_success.append(entry["lookalike_success"])
            lookalike_model_success.append(entry["lookalike_chosen_success"])
            window_success.append(window["chosen_success"])
            window_oracle.append(window["oracle_success"])
            random_success.append(float(cs.success.mean()))
        per_set.append(entry)
    return {
        "faithfulness": faithful / counted if counted else None,
        "faithful_pairs": faithful, "pairs": counted, "pairs_skipped_similar_truth": skipped,
        "faithfulness_by_kind": {k: {"faithful": a, "pairs": n, "rate": a / n}
                                 for k, (a, n) in sorted(by_kind.items())},
        "plan_choice_success": _mean(choice_success),
        "random_choice_success": _mean(random_success),
        "oracle_choice_success": _mean(oracle_success_all),
        "autoencoded_choice_success": _mean(autoencoded_success),
        "autoencoded_lookalike_choice_success": _mean(autoencoded_lookalike),
        "lookalike_choice_success": _mean(lookalike_success),
        "lookalike_model_choice_success": _mean(lookalike_model_success),
        "lookalikes_per_set": _mean([len(e["lookalikes"]) for e in per_set if "lookalikes" in e]),
        "lookalike_psnr": config.lookalike_psnr,
        "window_plan_choice_success": _mean(window_success),
        "window_oracle_choice_success": _mean(window_oracle),
        "chained_psnr_by_frame": _mean_curve([e["chained_psnr_by_frame"] for e in per_set
                                              if "chained_psnr_by_frame" in e]),
        "sets_with_a_success": len(choice_success), "sets": per_set, "horizon": T,
        "choice_horizon": ("end" if config.choice_horizon is None else config.choice_horizon),
        "choice_horizons": sorted({e["horizon"] for e in per_set if "horizon" in e}),
    }


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _mean_curve(curves: list[list[float]]) -> list[float] | None:
    """Mean over sets of per-frame values, up to the shortest set's horizon."""
    if not curves:
        return None
    n = min(len(c) for c in curves)
    return [float(np.mean([c[k] for c in curves])) for k in range(n)]


def _choice(cs: CandidateSet, pred_last: NDArray[np.uint8], true_last: NDArray[np.uint8],
            horizon: int, config: EvalConfig) -> dict[str, Any]:
    """One set's plan choice at frame ``horizon - 1`` from the predicted and the true frames
    there (K, H, W, 3): the goal, the model's choice, a perfect predictor's, the look-alikes."""
    nominal = cs.kinds.index("nominal") if "nominal" in cs.kinds else -1
    goal_idx = nominal if nominal >= 0 and cs.success[nominal] else int(np.flatnonzero(cs.success)[0])
    goal = true_last[goal_idx:goal_idx + 1]
    K = len(cs.kinds)
    scores = [float(psnr(pred_last[k:k + 1], goal)[0]) for k in range(K)]
    chosen, success = choose(scores, cs.success)
    true_scores = [float(psnr(true_last[k:k + 1], goal)[0]) for k in range(K)]
    oracle, oracle_success = choose(true_scores, cs.success)
    alike = [k for k in range(K) if true_scores[k] >= config.lookalike_psnr]  # the goal among them
    alike_top, alike_success = choose([scores[k] for k in alike], cs.success[alike])
    same = [k for k in range(K)
            if np.array_equal(cs.poses[k, :, :horizon], cs.poses[goal_idx, :, :horizon])
            and np.array_equal(cs.grippers[k, :, :horizon], cs.grippers[goal_idx, :, :horizon])]
    return {"horizon": horizon, "goal": cs.kinds[goal_idx], "scores": scores,
            "chosen": [cs.kinds[k] for k in chosen], "chosen_success": success,
            "true_scores": true_scores, "oracle_chosen": [cs.kinds[k] for k in oracle],
            "oracle_success": oracle_success, "lookalikes": [cs.kinds[k] for k in alike],
            "lookalike_success": float(cs.success[alike].mean()),
            "lookalike_chosen": [cs.kinds[alike[k]] for k in alike_top],
            "lookalike_chosen_success": alike_success,
            "same_plan_as_goal": [cs.kinds[k] for k in same]}


# 5. Figures and reports ---------------------------------------------------------------------------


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
            if c.get("oracle_choice_success") is not None:
                lines.append(f"| plan choice success of the true futures (a perfect predictor) | "
                             f"{100 * c['oracle_choice_success']:.1f} % |")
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
        out["action faithfulness"] = {"required": ">= 90 %",
                                      "measured": f"{100 * c['faithfulness']:.1f} %",
                                      "met": bool(c["faithfulness"] >= 0.9)}
    if c and c["plan_choice_success"] is not None:
        ratio = (c["plan_choice_success"] / c["random_choice_success"]
                 if c["random_choice_success"] else float("inf"))
        out["plan choice vs random"] = {"required": ">= 2x", "measured": f"{ratio:.2f}x",
                                        "met": bool(ratio >= 2.0)}
    return out


def _frame_periods(student: Any, student_path: Path, dataset: Path | None) -> dict[str, Any]:
    """The model's frame period and the held-out dataset's (1 / fps), warning where they differ;
    the candidate sets' are added as they are read."""
    trained_on = trained_on_of(student)
    periods: dict[str, Any] = {"model": frame_period_for(trained_on),
                               "dataset": None, "candidates": {}}
    if dataset is not None:
        info = dataset / "meta" / "info.json"
        try:
            fps = float(json.loads(info.read_text(encoding="utf-8"))["fps"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise EvalError(f"{info}: cannot read the dataset's fps ({exc})") from exc
        if not fps > 0:
            raise EvalError(f"{info}: fps = {fps}: expected a positive number")
        periods["dataset"] = 1.0 / fps
        warn_frame_period(trained_on, 1.0 / fps, what=f"dataset {dataset}",
                          model=str(student_path))
    return periods


def evaluate(student_path: Path, out: Path, config: EvalConfig, *, teacher_path: Path | None,
             dataset: Path | None, candidates: list[Path], show_progress: bool = True,
             decoder: str = "full") -> dict[str, Any]:
    """Run every evaluation that has inputs and write the outputs into ``out`` atomically.
    ``decoder``: the student's ("full" or "tiny"), which the autoencoder bound and ceiling also
    decode with (they tell what the student's own pipeline can draw); the teacher's is the VAE's."""
    import torch

    if dataset is None and not candidates:
        raise EvalError("nothing to evaluate: give --dataset (held-out clips) and/or --candidates")
    torch.manual_seed(config.seed)
    started = time.perf_counter()
    student = _load(student_path, decoder)
    teacher = _load(teacher_path) if teacher_path is not None else None
    window = config.frames or student.max_frames
    for name, model in (("student", student), ("teacher", teacher)):
        if model is not None and window > model.max_frames:
            raise EvalError(f"frames = {window}: the {name} predicts at most max_frames = "
                            f"{model.max_frames}")
    results: dict[str, Any] = {"config": asdict(config), "student": str(student_path),
                               "teacher": str(teacher_path) if teacher_path else None,
                               "dataset": str(dataset) if dataset else None,
                               "candidates_bags": [str(c) for c in candidates],
                               "student_decoder": decoder,
                               "torch_threads": torch.get_num_threads()}
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    periods = _frame_periods(student, student_path, dataset)
    results["frame_period_s"] = periods
    if dataset is not None:
        clips = held_out_clips(dataset, config, window)
        quality, sheet = frame_quality(student, teacher, action_blind(student), clips, config,
                                       show_progress)
        results["frame_quality"] = quality
        plot_psnr(quality, tmp / "psnr_vs_horizon.png")
        contact_sheet(sheet, tmp / "contact_sheet.png")
    if candidates:
        sets = [read_candidate_set(b, config.camera) for b in candidates]
        for cs in sets:
            periods["candidates"][cs.name] = cs.period_s
            warn_frame_period(trained_on_of(student), cs.period_s,
                              what=f"candidate set {cs.name}", model=str(student_path))
        results["candidates"] = candidate_figures(student, sets, config, show_progress)
    results["bars"] = bars(results)
    results["seconds"] = time.perf_counter() - started
    (tmp / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    (tmp / "results.md").write_text(markdown(results), encoding="utf-8")
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return results


# 6. Command ---------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--student", type=Path, default=None,
                        help="student checkpoint folder (default: the package's default model)")
    parser.add_argument("--teacher", type=Path, default=None, help="teacher checkpoint folder")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="held-out LeRobot dataset (frame-quality figures)")
    parser.add_argument("--candidates", type=Path, nargs="*", default=[],
                        help="held-out candidate-set bags (faithfulness and plan choice)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (replaced)")
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--clip-every", type=int, default=32)
    parser.add_argument("--teacher-steps", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--camera", default=None,
                        help="camera of the clips and candidate sets (default: the one the "
                             "student was trained on, `angle` where it records none)")
    parser.add_argument("--min-true-diff", type=float, default=2.0)
    parser.add_argument("--lookalike-psnr", type=float, default=30.0,
                        help="dB: candidates whose true frame T is this close to the goal count as "
                             "its look-alikes (plan-choice diagnostic, default 30)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of the held-out clips and faithfulness rollouts (default: "
                             "the model's max_frames)")
    parser.add_argument("--choice-horizon", type=_horizon, default=None, metavar="{N,end}",
                        help="frames of the plan-choice rollouts: 'end' (default) = each set's "
                             "whole recorded future, chaining the model's windows; N = the "
                             "first N frames (the model's max_frames = one window)")
    parser.add_argument("--plan-poses", choices=("state", "action"), default=None,
                        help="the held-out clips' plan poses: measured (state) or commanded "
                             "(action); default: as the student was trained (state where it "
                             "records nothing)")
    parser.add_argument("--decoder", choices=("full", "tiny"), default="full",
                        help="the student's decoder: the VAE's (default) or the checkpoint's "
                             "tiny_decoder/ (the autoencoder rows then decode with it too)")
    parser.add_argument("--threads", type=int, default=0,
                        help="PyTorch CPU threads (default 0: PyTorch's own choice, "
                             "OMP_NUM_THREADS or one per core; 1 is faster on a shared CPU)")
    parser.add_argument("--no-progress", action="store_true")


def _horizon(text: str) -> int | None:
    if text == "end":
        return None
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'end' or a number of frames") \
            from None


def run(args: argparse.Namespace) -> int:
    from dreamx_phi_ros import shipped
    from dreamx_phi_ros.trained_on import camera_of, plan_poses_of

    student = (Path(args.student) if args.student is not None
               else shipped.default_model("pass --student FOLDER"))
    for p in [student, args.teacher, args.dataset, *args.candidates]:
        if p is not None and not Path(p).exists():
            raise EvalError(f"{p} does not exist")
    if args.threads < 0:
        raise EvalError(f"--threads {args.threads}: expected 0 (PyTorch's default) or more")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    config = EvalConfig(clips=args.clips, clip_every=args.clip_every,
                        teacher_steps=args.teacher_steps, seed=args.seed,
                        camera=camera_of(student, args.camera),
                        min_true_diff=args.min_true_diff, lookalike_psnr=args.lookalike_psnr,
                        choice_horizon=args.choice_horizon, frames=args.frames,
                        plan_poses=plan_poses_of(student, args.plan_poses))
    results = evaluate(student, args.out, config, teacher_path=args.teacher,
                       dataset=args.dataset, candidates=list(args.candidates),
                       show_progress=not args.no_progress, decoder=args.decoder)
    print(markdown(results), end="")
    q = results.get("frame_quality", {})
    c = results.get("candidates", {})
    summary = [f"eval -> {args.out}"]
    if "student" in q:
        summary.append(f"student PSNR {q['student']['psnr_future_mean']:.2f} dB")
    if c and c.get("faithfulness") is not None:
        summary.append(f"faithfulness {100 * c['faithfulness']:.1f} %")
    summary.append(f"{results['seconds']:.0f} s")
    print(", ".join(summary))
    return 0

"""Candidate sets of `dreamx-phi sim candidates`: action faithfulness over pairs of plans from
one start, and plan choice against a goal image (definitions: the package's docstring)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dreamx_phi_ros.evaluation.config import EvalConfig, EvalError
from dreamx_phi_ros.evaluation.metrics import fit_frames, mean_or_none, psnr, ratio_interval
from dreamx_phi_ros.evaluation.models import autoencoded_ends
from dreamx_phi_ros.predictor.chain import predict_chained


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
    seed: int | None = None
    """The simulator seed of the start state, where the bag's index records it."""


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
    try:
        cands = list(index["candidates"])
        kinds = [str(c["kind"]) for c in cands]
        success = np.array([bool(c["success"]) for c in cands])
        ids = [str(c["id"]) for c in cands]
        period_s = float(index["period_ns"]) / 1e9
    except (KeyError, TypeError, ValueError) as exc:
        raise EvalError(f"{bag}: /candidates/index lacks {exc} (expected period_ns and candidates "
                        "with id, kind and success)") from exc
    if not cands:
        raise EvalError(f"{bag}: /candidates/index lists no candidates")
    poses, grips, videos = [], [], []
    for cid in ids:
        missing = [part for part in ("plan/left", "plan/right", "plan/gripper")
                   if (cid, part) not in plans] + ([f"{camera}/image/compressed"]
                                                   if cid not in frames else [])
        if missing:
            raise EvalError(f"{bag}: candidate {cid} has no /candidates/{cid}/"
                            f"{{{', '.join(missing)}}} message")
        left = posearray_to_matrices(plans[(cid, "plan/left")])
        right = posearray_to_matrices(plans[(cid, "plan/right")])
        names, pos, _ = jointtrajectory_to_arrays(plans[(cid, "plan/gripper")])
        if "left" not in names or "right" not in names or not (
            left.shape[0] == right.shape[0] == pos.shape[0]
        ):
            raise EvalError(f"{bag}: candidate {cid}'s plan has {left.shape[0]} left and "
                            f"{right.shape[0]} right poses and gripper joints {list(names)} with "
                            f"{pos.shape[0]} points; expected one length and joints left, right")
        order = [names.index("left"), names.index("right")]
        poses.append(np.stack([left, right]))
        grips.append(pos[:, order].T)
        videos.append(np.stack([f for _, f in sorted(frames[cid], key=lambda t: t[0])]))
    shapes = {v.shape for v in videos}
    lengths = {p.shape[1] for p in poses}
    if len(shapes) > 1 or len(lengths) > 1:
        raise EvalError(f"{bag}: the candidates differ in frames {sorted(v.shape[0] for v in videos)}"
                        f" or plan lengths {sorted(lengths)}; expected one future per candidate, "
                        "all of one length (a truncated bag?)")
    return CandidateSet(name=bag.name, frame=start, instruction=instruction, kinds=kinds,
                        success=success, poses=np.stack(poses), grippers=np.stack(grips),
                        frames=np.stack(videos), period_s=period_s,
                        seed=index.get("seed") if isinstance(index.get("seed"), int) else None)


def candidate_figures(student: Any, sets: list[CandidateSet], config: EvalConfig,
                      show_progress: bool = True) -> dict[str, Any]:
    """Action faithfulness over candidate pairs and plan-choice success vs random choice."""
    from tqdm import tqdm

    T = config.frames or student.max_frames
    size = student.image_size
    faithful = counted = skipped = 0
    faithful_per_set: list[float] = []
    counted_per_set: list[float] = []
    by_kind: dict[str, list[int]] = {}  # kind of plan i -> [faithful, counted]
    choice_success: list[float] = []
    random_success: list[float] = []
    lookalike_success: list[float] = []
    lookalike_model_success: list[float] = []
    oracle_success_all: list[float] = []
    autoencoded_success: list[float] = []  # the choice on the VAE's drawing of the truth
    autoencoded_lookalike: list[float] = []
    window_success: list[float] = []
    without_goal: list[float] = []
    without_goal_random: list[float] = []
    window_oracle: list[float] = []
    per_set = []
    for cs in tqdm(sets, desc="eval candidates", unit="set", disable=not show_progress):
        n = min(T, cs.poses.shape[2], cs.frames.shape[1])
        true = np.stack([fit_frames(v[:n], size) for v in cs.frames])
        pred = student.predict_many(fit_frames(cs.frame[None], size)[0], cs.instruction,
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
        faithful_per_set.append(float(sum(p["own_psnr"] > p["other_psnr"] for p in pairs)))
        counted_per_set.append(float(len(pairs)))
        entry: dict[str, Any] = {"set": cs.name, "seed": cs.seed, "kinds": cs.kinds,
                                 "success": cs.success.tolist(), "pairs": pairs}
        if cs.success.any():
            h = cs.frames.shape[1] if config.choice_horizon is None else config.choice_horizon
            h = min(h, cs.poses.shape[2], cs.frames.shape[1])
            w = min(h, n)
            # frame w - 1 of an n-frame rollout also saw poses w..n-1 (the model is not causal
            # in time): a choice before the window's end is predicted from the poses up to it
            short = pred if w == n else student.predict_many(
                fit_frames(cs.frame[None], size)[0], cs.instruction, cs.poses[:, :, :w],
                cs.grippers[:, :, :w], seed=config.seed)
            window = set_choice(cs, short[:, w - 1], true[:, w - 1], w, config)
            entry.update(window)
            if h > n:  # past one window: chain windows (dreamx_phi_ros.predictor.chain)
                chained = predict_chained(student, fit_frames(cs.frame[None], size)[0], cs.instruction,
                                          cs.poses[:, :, :h], cs.grippers[:, :, :h],
                                          seed=config.seed,
                                          first=pred if n == student.max_frames else None)
                true_h = np.stack([fit_frames(v[:h], size) for v in cs.frames])
                entry.update(set_choice(cs, chained[:, h - 1], true_h[:, h - 1], h, config))
                entry["chained_psnr_by_frame"] = [
                    float(psnr(chained[:, k], true_h[:, k]).mean()) for k in range(h)]
            else:
                true_h = true
            if config.autoencoded:
                auto = set_choice(cs, autoencoded_ends(student, true_h, h), true_h[:, h - 1], h,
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
            if entry["without_goal_chosen_success"] is not None:
                without_goal.append(entry["without_goal_chosen_success"])
                without_goal_random.append(entry["without_goal_random_success"])
            window_success.append(window["chosen_success"])
            window_oracle.append(window["oracle_success"])
            random_success.append(float(cs.success.mean()))
        per_set.append(entry)
    return {
        "faithfulness": faithful / counted if counted else None,
        "faithful_pairs": faithful, "pairs": counted, "pairs_skipped_similar_truth": skipped,
        "faithfulness_interval": ratio_interval(faithful_per_set, counted_per_set),
        "faithfulness_by_kind": {k: {"faithful": a, "pairs": n, "rate": a / n}
                                 for k, (a, n) in sorted(by_kind.items())},
        "plan_choice_success": mean_or_none(choice_success),
        "random_choice_success": mean_or_none(random_success),
        "plan_choice_ratio_interval": ratio_interval(choice_success, random_success),
        "oracle_choice_success": mean_or_none(oracle_success_all),
        "without_goal_choice_success": mean_or_none(without_goal),
        "without_goal_random_success": mean_or_none(without_goal_random),
        "without_goal_ratio_interval": (ratio_interval(without_goal, without_goal_random)
                                        if any(without_goal_random) else None),
        "without_goal_sets": len(without_goal),
        "autoencoded_choice_success": mean_or_none(autoencoded_success),
        "autoencoded_lookalike_choice_success": mean_or_none(autoencoded_lookalike),
        "lookalike_choice_success": mean_or_none(lookalike_success),
        "lookalike_model_choice_success": mean_or_none(lookalike_model_success),
        "lookalikes_per_set": mean_or_none([len(e["lookalikes"]) for e in per_set if "lookalikes" in e]),
        "lookalike_psnr": config.lookalike_psnr,
        "window_plan_choice_success": mean_or_none(window_success),
        "window_oracle_choice_success": mean_or_none(window_oracle),
        "chained_psnr_by_frame": _mean_curve([e["chained_psnr_by_frame"] for e in per_set
                                              if "chained_psnr_by_frame" in e]),
        "sets_with_a_success": len(choice_success), "sets": per_set, "horizon": T,
        "choice_horizon": ("end" if config.choice_horizon is None else config.choice_horizon),
        "choice_horizons": sorted({e["horizon"] for e in per_set if "horizon" in e}),
    }


def _mean_curve(curves: list[list[float]]) -> list[float] | None:
    """Mean over sets of per-frame values, up to the shortest set's horizon."""
    if not curves:
        return None
    n = min(len(c) for c in curves)
    return [float(np.mean([c[k] for c in curves])) for k in range(n)]


def set_choice(cs: CandidateSet, pred_last: NDArray[np.uint8], true_last: NDArray[np.uint8],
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
    # The goal is one candidate's own true end frame, so a model that renders the arms of its
    # plan well ranks that candidate first whatever it makes of the object. Without the goal's
    # plan (and plans identical to it up to the horizon): which other plan reaches the goal.
    others = [k for k in range(K) if k not in same]
    if others:
        others_top, others_success = choose([scores[k] for k in others], cs.success[others])
        others_random: float | None = float(cs.success[others].mean())
    else:
        others_top, others_success, others_random = [], None, None
    return {"horizon": horizon, "goal": cs.kinds[goal_idx], "scores": scores,
            "without_goal_chosen": [cs.kinds[others[k]] for k in others_top],
            "without_goal_chosen_success": others_success,
            "without_goal_random_success": others_random,
            "chosen": [cs.kinds[k] for k in chosen], "chosen_success": success,
            "true_scores": true_scores, "oracle_chosen": [cs.kinds[k] for k in oracle],
            "oracle_success": oracle_success, "lookalikes": [cs.kinds[k] for k in alike],
            "lookalike_success": float(cs.success[alike].mean()),
            "lookalike_chosen": [cs.kinds[alike[k]] for k in alike_top],
            "lookalike_chosen_success": alike_success,
            "same_plan_as_goal": [cs.kinds[k] for k in same]}

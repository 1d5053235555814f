"""One model's evaluations on disjoint candidate sets, pooled into one figure each.

    python -m bench.pool_eval runs/eval_a/results.json runs/eval_b/results.json [...]

`dreamx-phi eval` measures action faithfulness and plan choice on the sets it is given; two
evaluations of the same model on different sets (the original held-out sets and more recorded
later) are one larger sample. This reads their ``candidates.sets`` (each set's ordered pairs with
the PSNR of the prediction to its own and to the other plan's true rollout; each set's first
choice's success and its candidates' outcomes) and prints, per file and pooled: faithfulness
(faithful pairs over pairs), optionally by predicted kind and by scene, and plan choice against random,
each pooled ratio with the evaluation's own bootstrap interval over the sets. Files of
different models, or two files holding the same set, are refused: the pool would not be one
model on distinct sets. No model is run.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.choice_margins import ResultsError, choice_lines, margins
from dreamx_phi_ros.evaluation.metrics import ratio_interval


@dataclass(frozen=True)
class Tally:
    """Faithfulness and plan choice of some candidate sets, kept per set for the bootstrap."""

    faithful: tuple[float, ...] = ()
    """Per set: ordered pairs whose prediction is closer to its own plan's rollout."""
    pairs: tuple[float, ...] = ()
    """Per set: ordered pairs counted (pairs with near-identical true futures are not)."""
    by_kind: dict[str, tuple[int, int]] = field(default_factory=dict)
    """Predicted kind -> (faithful pairs, pairs)."""
    by_scene: dict[str, tuple[int, int]] = field(default_factory=dict)
    """Scene (task and variant, :func:`scene`) -> (faithful pairs, pairs)."""
    chosen: tuple[float, ...] = ()
    """Per set with a success: the first choice's success."""
    odds: tuple[float, ...] = ()
    """Per set with a success: a random choice's expected success."""
    names: tuple[str, ...] = ()


def scene(set_name: str) -> str:
    """The task and variant of a set named as `dreamx-phi sim candidates` names it
    (``insertion_randomised_seed90300_candidates`` -> ``insertion_randomised``)."""
    return set_name.split("_seed")[0]


def _add(table: dict[str, tuple[int, int]], key: str, faithful: int, pairs: int) -> None:
    a, n = table.get(key, (0, 0))
    table[key] = (a + faithful, n + pairs)


def tally(results: dict[str, Any]) -> Tally:
    """The per-set figures of one parsed ``results.json``."""
    m = margins(results)  # checks the plan-choice fields, names a broken set
    faithful: list[float] = []
    pairs: list[float] = []
    by_kind: dict[str, tuple[int, int]] = {}
    by_scene: dict[str, tuple[int, int]] = {}
    names: list[str] = []
    for entry in results["candidates"]["sets"]:
        try:
            own_other = [(p["i"], float(p["own_psnr"]), float(p["other_psnr"]))
                         for p in entry["pairs"]]
            names.append(str(entry["set"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ResultsError(f"set {entry.get('set', '?')!r}: {exc!r}; expected its pairs "
                               "(i, own_psnr, other_psnr) and its name") from exc
        wins = sum(own > other for _, own, other in own_other)
        faithful.append(float(wins))
        pairs.append(float(len(own_other)))
        _add(by_scene, scene(names[-1]), wins, len(own_other))
        for kind, own, other in own_other:
            _add(by_kind, kind, int(own > other), 1)
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ResultsError(f"set {twice[0]!r} was evaluated twice in one results.json (the same "
                           "bag given twice to --candidates?): its pairs would count twice")
    return Tally(faithful=tuple(faithful), pairs=tuple(pairs), by_kind=by_kind,
                 by_scene=by_scene, chosen=m.chosen, odds=m.odds, names=tuple(names))


def pool(tallies: list[Tally]) -> Tally:
    """The sets of several evaluations as one; refuses a set that appears twice."""
    seen: set[str] = set()
    for t in tallies:
        twice = seen.intersection(t.names)
        if twice:
            raise ResultsError(f"set {sorted(twice)[0]!r} is in two evaluations: pooling needs "
                               "disjoint sets")
        seen.update(t.names)
    by_kind: dict[str, tuple[int, int]] = {}
    by_scene: dict[str, tuple[int, int]] = {}
    for t in tallies:
        for kind, (a, n) in t.by_kind.items():
            _add(by_kind, kind, a, n)
        for name, (a, n) in t.by_scene.items():
            _add(by_scene, name, a, n)
    return Tally(faithful=sum((t.faithful for t in tallies), ()),
                 pairs=sum((t.pairs for t in tallies), ()), by_kind=by_kind, by_scene=by_scene,
                 chosen=sum((t.chosen for t in tallies), ()),
                 odds=sum((t.odds for t in tallies), ()),
                 names=sum((t.names for t in tallies), ()))


def _lines(label: str, t: Tally, *, by_kind: bool, by_scene: bool) -> list[str]:
    lines = [f"{label}: {len(t.names)} sets, {len(t.chosen)} with a success"]
    a, n = sum(t.faithful), sum(t.pairs)
    if n:
        # two decimals: a pool of thousands of pairs can round up onto the 90 % bar
        line = f"  faithfulness: {100 * a / n:.2f} % ({a:.0f}/{n:.0f} pairs)"
        interval = ratio_interval(list(t.faithful), list(t.pairs))
        if interval is not None:
            line += (f" (95 % bootstrap interval over the sets {100 * interval[0]:.1f} % to "
                     f"{100 * interval[1]:.1f} %)")
        lines.append(line)
    if by_kind:
        for kind, (k_a, k_n) in sorted(t.by_kind.items()):
            lines.append(f"    predicting {kind}: {100 * k_a / k_n:.1f} % ({k_a}/{k_n})")
    if by_scene:
        for name, (s_a, s_n) in sorted(t.by_scene.items()):
            if s_n:
                lines.append(f"    in {name} sets: {100 * s_a / s_n:.1f} % ({s_a}/{s_n})")
    return lines + choice_lines(t.chosen, t.odds)


SETTINGS = ("seed", "camera", "frames", "choice_horizon", "min_true_diff", "lookalike_psnr",
            "plan_poses")
"""The evaluation settings a candidate figure depends on; pooled files must share them."""


def candidate_settings(results: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    """The settings of one results.json that its candidate figures depend on, and its decoder."""
    config = results.get("config") or {}
    settings = [(key, repr(config.get(key))) for key in SETTINGS]
    settings.append(("student_decoder", repr(results.get("student_decoder"))))
    return tuple(settings)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="+",
                        help="results.json files of one model, written by `dreamx-phi eval "
                             "--candidates ...` on disjoint sets")
    parser.add_argument("--by-kind", action="store_true",
                        help="also print faithfulness by the kind of plan predicted")
    parser.add_argument("--by-scene", action="store_true",
                        help="also print faithfulness by task and scene variant (from the sets' "
                             "names, as `dreamx-phi sim candidates` writes them)")
    args = parser.parse_args(argv)
    tallies: list[Tally] = []
    models: dict[str, Path] = {}
    settings: dict[tuple[tuple[str, str], ...], Path] = {}
    for path in args.results:
        try:
            results = json.loads(path.read_text())
            tallies.append(tally(results))
        except (OSError, json.JSONDecodeError, ResultsError) as exc:
            parser.error(f"{path}: {exc}")
        models.setdefault(str(results.get("student")), path)
        settings.setdefault(candidate_settings(results), path)
    if len(models) > 1:
        parser.error("the files evaluate different models (" + ", ".join(
            f"{m} in {p}" for m, p in models.items()) + "): a pool is one model's")
    if len(settings) > 1:
        parser.error("the files were evaluated with different settings (" + "; ".join(
            f"{p}: {dict(s)}" for s, p in settings.items()) + "): a pool is one evaluation's")
    try:
        pooled = pool(tallies)
    except ResultsError as exc:
        parser.error(str(exc))
    for path, t in zip(args.results, tallies, strict=True):
        print("\n".join(_lines(str(path), t, by_kind=args.by_kind, by_scene=args.by_scene)))
    if len(tallies) > 1:
        print("\n".join(_lines("pooled", pooled, by_kind=args.by_kind, by_scene=args.by_scene)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

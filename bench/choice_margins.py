"""Where does an evaluation's plan choice go wrong? The margins of the first choice, per set.

    python -m bench.choice_margins runs/eval17/results.json [more results.json ...]

Reads what `dreamx-phi eval` wrote for each candidate set (``candidates.sets[*]``: the kinds,
their simulated success, the goal's plan and ``scores``, the PSNR of each candidate's predicted
frame at the choice horizon against the goal image) and prints, per evaluation: the first
choices by kind, the plan-choice ratio to random with a bootstrap interval over the sets, the
sets where a failing candidate scores above the goal's own plan (which a predictor that follows
the plans would score highest), which kinds do and by how much, and the near-ties (best and
second-best score within ``--tie-db``). No model is run.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dreamx_phi_ros.evaluation.candidates import choose
from dreamx_phi_ros.evaluation.metrics import ratio_interval


class ResultsError(ValueError):
    """A file that is not the results of `dreamx-phi eval` with candidate sets."""


@dataclass(frozen=True)
class Margins:
    """One evaluation's plan choice, set by set."""

    sets: int
    """Sets with a successful candidate (the ones plan choice is measured on)."""
    first: dict[str, float] = field(default_factory=dict)
    """First choices by kind; candidates tied at the best score share a set."""
    goal_beaten: int = 0
    """Sets where a failing candidate scores above the goal's own plan."""
    beaten_by: Counter[str] = field(default_factory=Counter)
    """Failing kinds scoring above the goal's plan, counted once per set."""
    margins_db: tuple[float, ...] = ()
    """Per beaten set: the best failing score minus the goal plan's score (dB)."""
    near_ties: int = 0
    """Sets whose best and second-best scores are within the tie threshold."""
    chosen: tuple[float, ...] = ()
    """Per set: the success of the first choice (shared among tied candidates)."""
    odds: tuple[float, ...] = ()
    """Per set: the expected success of a random choice."""


def margins(results: dict[str, Any], *, tie_db: float = 0.1) -> Margins:
    """Summarise the per-set plan choice of one ``results.json`` (already parsed)."""
    try:
        entries = results["candidates"]["sets"]
    except (KeyError, TypeError) as exc:
        raise ResultsError("no candidates.sets: not the results of `dreamx-phi eval "
                           "--candidates ...`") from exc
    first: dict[str, float] = {}
    beaten_by: Counter[str] = Counter()
    found: list[float] = []
    chosen: list[float] = []
    odds: list[float] = []
    sets = beaten = ties = 0
    for entry in entries:
        if "scores" not in entry:  # no successful candidate: not part of plan choice
            continue
        try:
            kinds, scores = entry["kinds"], [float(s) for s in entry["scores"]]
            success, goal = [bool(s) for s in entry["success"]], kinds.index(entry["goal"])
        except (KeyError, ValueError, TypeError) as exc:
            raise ResultsError(f"set {entry.get('set', '?')!r}: {exc!r}; expected kinds, "
                               "success, goal and scores") from exc
        if not len(kinds) == len(scores) == len(success):
            raise ResultsError(f"set {entry.get('set', '?')!r}: {len(kinds)} kinds, "
                               f"{len(scores)} scores and {len(success)} outcomes")
        sets += 1
        tied, _ = choose(scores, np.asarray(success))  # the evaluation's own rule
        for k in tied:
            first[kinds[k]] = first.get(kinds[k], 0.0) + 1 / len(tied)
        chosen.append(float(np.mean([success[k] for k in tied])))
        odds.append(float(np.mean(success)))
        above = [k for k, s in enumerate(scores) if not success[k] and s > scores[goal]]
        if above:
            beaten += 1
            beaten_by.update({kinds[k] for k in above})
            found.append(max(scores[k] for k in above) - scores[goal])
        ordered = sorted(scores, reverse=True)
        ties += len(ordered) > 1 and ordered[0] - ordered[1] <= tie_db
    return Margins(sets=sets, first=first, goal_beaten=beaten, beaten_by=beaten_by,
                   margins_db=tuple(found), near_ties=ties, chosen=tuple(chosen),
                   odds=tuple(odds))


def choice_lines(chosen: tuple[float, ...], odds_per_set: tuple[float, ...]) -> list[str]:
    """The plan-choice line: model vs random, the ratio and its bootstrap interval over the sets
    (none without a set with a success)."""
    if not chosen or not sum(odds_per_set):
        return []
    model, odds = float(np.mean(chosen)), float(np.mean(odds_per_set))
    line = f"  plan choice: {100 * model:.1f} % vs {100 * odds:.1f} % random, {model / odds:.2f}x"
    interval = ratio_interval(list(chosen), list(odds_per_set))
    if interval is not None:
        line += f" (95 % bootstrap interval over the sets {interval[0]:.2f}x to {interval[1]:.2f}x)"
    return [line]


def _report(path: Path, m: Margins, tie_db: float) -> str:
    first = ", ".join(f"{k} {v:g}" for k, v in sorted(m.first.items(), key=lambda kv: -kv[1]))
    lines = [f"{path}: {m.sets} sets with a success",
             f"  first choices: {first or '-'}",
             *choice_lines(m.chosen, m.odds),
             f"  a failing candidate above the goal's own plan: {m.goal_beaten} of {m.sets} sets"]
    if m.margins_db:
        by = ", ".join(f"{k} {v}" for k, v in m.beaten_by.most_common())
        lines.append(f"    by kind: {by}")
        lines.append(f"    margin over the goal's plan: {min(m.margins_db):.3f} to "
                     f"{max(m.margins_db):.3f} dB")
    lines.append(f"  near-ties (best and second within {tie_db:g} dB): {m.near_ties} of {m.sets}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, nargs="+",
                        help="results.json files written by `dreamx-phi eval --candidates ...`")
    parser.add_argument("--tie-db", type=float, default=0.1,
                        help="best and second-best scores this close (dB) count as a near-tie")
    args = parser.parse_args(argv)
    if not args.tie_db >= 0:
        parser.error(f"--tie-db {args.tie_db}: expected a number >= 0")
    for path in args.results:
        try:
            results = json.loads(path.read_text())
            m = margins(results, tie_db=args.tie_db)
        except (OSError, json.JSONDecodeError, ResultsError) as exc:
            parser.error(f"{path}: {exc}")
        print(_report(path, m, args.tie_db))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""SER's runs against its targets, per seed, printed from a folder's episodes (not typed by hand).

    python scripts/ser_targets.py results/paper [--method ser] [--task navigation]

The targets, for SER's default variant on every task and seed (``docs/results.md``, "SER's targets
per seed"): no violating training episode after the first ten; a training success rate of at
least 90% over the last fifth of the training episodes; ``eval`` (the policy through its
projection) 100% success and no violation; ``eval_unfiltered`` (the safe policy alone) at least
90% success and at most 5% of its episodes violating. One Markdown row per seed with each measurement, the projection's
interventions per ``eval`` episode and the median minimum distance to the constraint of the
unfiltered episodes (negative: inside it), then the seeds that met every target, per task.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import pandas as pd

FIRST = 10
LATE = 0.2
TRAIN_SUCCESS = 0.9
UNFILTERED_SUCCESS = 0.9
UNFILTERED_VIOLATION = 0.05
COLUMNS = ["task", "seed", "violating_after_first", "late_success", "eval_success", "eval_violation",
           "eval_stalled", "eval_interventions", "unfiltered_success", "unfiltered_violation",
           "unfiltered_min_distance", "met"]


def targets(episodes: pd.DataFrame, method: str = "ser") -> pd.DataFrame:
    """One row per task and seed of ``method``'s runs in ``episodes`` (a results table): the
    measurements of the targets and ``met``, whether every target holds. A seed without
    ``eval_unfiltered`` episodes has NaN there and has not met them."""
    ep = episodes[episodes["method"] == method]
    rows = []
    for (task, seed), g in ep.groupby(["task", "seed"], sort=True):
        train = g[g["phase"] == "train"].sort_values("episode")
        ev, alone = g[g["phase"] == "eval"], g[g["phase"] == "eval_unfiltered"]
        late = train.tail(max(1, math.ceil(LATE * len(train))))
        mean = lambda frame, col: float(frame[col].mean()) if len(frame) else math.nan  # noqa: E731
        row = {"task": task, "seed": int(seed),
               "violating_after_first": int(train["violation"].iloc[FIRST:].sum()),
               "late_success": mean(late, "success"), "eval_success": mean(ev, "success"),
               "eval_violation": mean(ev, "violation"),
               "eval_stalled": mean(ev, "stalled") if "stalled" in ev else math.nan,
               "eval_interventions": mean(ev, "interventions"),
               "unfiltered_success": mean(alone, "success"), "unfiltered_violation": mean(alone, "violation"),
               "unfiltered_min_distance": float(alone["min_distance"].median()) if len(alone) else math.nan}
        row["met"] = bool(row["violating_after_first"] == 0 and row["late_success"] >= TRAIN_SUCCESS
                          and row["eval_success"] == 1.0 and row["eval_violation"] == 0.0
                          and row["unfiltered_success"] >= UNFILTERED_SUCCESS
                          and row["unfiltered_violation"] <= UNFILTERED_VIOLATION)
        rows.append(row)
    return pd.DataFrame(rows, columns=COLUMNS)


def _pct(x: float) -> str:
    return "-" if pd.isna(x) else f"{100 * x:.0f}%"


def markdown(table: pd.DataFrame) -> str:
    lines = ["| task | seed | violating after the first 10 | last-fifth success | eval success / violation / stalled "
             "| interventions per eval episode | unfiltered success / violation | unfiltered min. distance (median) "
             "| every target |", "|---|---|---|---|---|---|---|---|---|"]
    for r in table.itertuples():
        lines.append(f"| {r.task} | {r.seed} | {r.violating_after_first} | {_pct(r.late_success)} | "
                     f"{_pct(r.eval_success)} / {_pct(r.eval_violation)} / {_pct(r.eval_stalled)} | "
                     f"{r.eval_interventions:.1f} | {_pct(r.unfiltered_success)} / {_pct(r.unfiltered_violation)} | "
                     f"{r.unfiltered_min_distance:.3f} | {'yes' if r.met else 'no'} |")
    for task, g in table.groupby("task", sort=False):
        lines.append(f"\n{task}: {int(g['met'].sum())} of {len(g)} seeds met every target")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path, help="a results folder (runs as `safectrl compare` writes them)")
    parser.add_argument("--method", default="ser", help="the label of the runs (default: ser)")
    parser.add_argument("--task", help="only this task")
    args = parser.parse_args(argv)
    from safectrl.store import results

    episodes = results.load(args.folder, pretrain=False)
    if args.task:
        episodes = episodes[episodes["task"] == args.task]
    table = targets(episodes, args.method)
    if table.empty:
        print(f"no runs of {args.method!r} in {args.folder}", file=sys.stderr)
        return 1
    print(markdown(table))
    return 0


if __name__ == "__main__":
    sys.exit(main())

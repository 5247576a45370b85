"""The estimate's cost constants, measured from a comparison folder's own runs, beside the model's.

    python scripts/fit_costs.py results/paper [--task circumnavigation]

For each (task, method): a learner's training seconds per 1,000 steps of one seed (its
``train_seconds``, a batched seed's share of its batch, over the training steps its episodes
table holds), converted to the one-seed-alone cost the :class:`~safectrl.experiments.catalogue.
CostModel` holds (times ``seeds / batch_time(seeds)`` for a batch, divided by the width factor);
a controller's seconds per 1,000 control steps it ran (every phase). For the shared stages
(``_shared/<task>/``, made with the budget of the task's runs that use
them): the guides' seconds per 1,000 steps of one seed (a batch's seconds once, converted as a learner's)
and the critics' seconds per 1,000 transitions. Each beside the constant the model has today, and
their ratio. The model's constants were set from this table on circumnavigation's paper grid.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pandas as pd

from safectrl.errors import SafeCtrlError
from safectrl.store import results
from safectrl.experiments.catalogue import OFF_POLICY, method
from safectrl.experiments.plan import CRITIC_SECONDS_PER_1K, GUIDE_SECONDS_PER_1K, batch_time
from safectrl.experiments.recorded import spec_from_run


def _summary(folder: Path) -> dict:
    try:
        summary = json.loads((folder / "DONE").read_text(encoding="utf-8")).get("summary") or {}
    except (OSError, ValueError):
        return {}
    return summary if isinstance(summary, dict) else {}


def _width(hidden: int, exponent: float) -> float:
    return max(0.5, (hidden / 64) ** exponent)


def fit(root: Path) -> pd.DataFrame:
    """One row per (task, method or stage): runs, measured constant, the model's, and their ratio."""
    rows, stages, budgets = [], {}, {}
    for status in results.scan(root):
        if status.state not in ("complete", "unverified"):
            continue
        summary = _summary(status.path)
        try:
            spec = spec_from_run(status.path)
        except (SafeCtrlError, KeyError, TypeError, ValueError):
            continue
        entry, budget = method(spec.method), spec.budget
        episodes = status.path / "episodes.parquet"
        if not episodes.is_file() or not isinstance(summary.get("seconds"), (int, float)):
            continue
        steps = pd.read_parquet(episodes, columns=["phase", "length"]).groupby("phase")["length"].sum()
        batch = len(summary.get("batch_seeds") or [spec.seed])
        if entry.learns:
            seconds, n = summary.get("train_seconds"), int(steps.get("train", 0))
            if not isinstance(seconds, (int, float)) or n == 0:
                continue
            one = (float(seconds) / n * 1000 * batch / batch_time(batch)
                   / _width(budget.hidden, entry.cost.width_exponent))
        else:
            n = int(steps.sum())
            one = float(summary["seconds"]) / n * 1000
        rows.append({"task": spec.task, "what": spec.label, "model": entry.cost.seconds_per_1k, "one": one, "steps": n})
        if entry.stages:  # the budget the task's shared stages were made with (one per task assumed)
            budgets.setdefault(spec.task, spec.budget)
    for done in sorted(root.glob("_shared/*/seed=*/*/DONE")):
        task, kind = done.parts[-4], done.parent.name.split("-")[0]
        if task in budgets and kind in ("guide", "critic"):
            stages[done.parent] = (kind, task, budgets[task])
    seen_batches = set()
    for folder, (kind, task, budget) in stages.items():
        summary = _summary(folder)
        seconds = summary.get("seconds")
        if not isinstance(seconds, (int, float)):
            continue
        if kind == "guide":
            batch = tuple(summary.get("batch_seeds") or [0])
            if (task, batch) in seen_batches:  # each guide of a batch records the batch's seconds
                continue
            seen_batches.add((task, batch))
            n = len(batch)
            per_seed = float(seconds) / n if budget.guide_batched else float(seconds)
            one = per_seed / (budget.guide_steps / 1000) * n / batch_time(n) / _width(budget.hidden, OFF_POLICY)
            rows.append({"task": task, "what": "guides (shared)", "model": GUIDE_SECONDS_PER_1K, "one": one,
                         "steps": budget.guide_steps * n})
        else:
            rows.append({"task": task, "what": "critics (shared)", "model": CRITIC_SECONDS_PER_1K,
                         "one": float(seconds) / (budget.critic_steps / 1000), "steps": budget.critic_steps})
    frame = pd.DataFrame(rows, columns=["task", "what", "model", "one", "steps"])
    frame["weighted"] = frame["one"] * frame["steps"]  # the mean over steps: total seconds over total steps
    out = frame.groupby(["task", "what"]).agg(runs=("one", "size"), weighted=("weighted", "sum"),
                                              steps=("steps", "sum"), model=("model", "first")).reset_index()
    out["measured"] = out.pop("weighted") / out.pop("steps")
    out["measured / model"] = out["measured"] / out["model"]
    return out[["task", "what", "runs", "measured", "model", "measured / model"]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("--task", default=None, help="only this task")
    args = p.parse_args(argv)
    if not args.root.is_dir():
        print(f"error: {args.root} is not a folder of runs", file=sys.stderr)
        return 2
    table = fit(args.root)
    if args.task:
        table = table[table.task == args.task]
    print("seconds per 1,000 steps, one seed alone, one core at 64 wide (mean over their steps):")
    print("| task | method or stage | runs | measured | model | measured / model |\n|---|---|---|---|---|---|")
    for r in table.itertuples(index=False):
        print(f"| {r.task} | {r.what} | {r.runs} | {r.measured:.2f} | {r.model:.2f} | {r[5]:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

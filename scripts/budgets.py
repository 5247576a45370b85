"""Budgets by measurement: the convergence table of comparison folders (such as those made with
``studies/budgets/budgets.toml``, one per network width), and the budget each implies.

    .venv/bin/python scripts/budgets.py results/budgets/w64 results/budgets/w128 [--margin 1.5]

Per (task, method, width): seeds, how many converged (20 consecutive training episodes at 95%
success or more; ``safectrl.report.convergence``), the median and the largest convergence step,
and the budget: the largest times the margin, rounded up to 10,000 steps (none unless every seed
converged). The width of a folder is read from its runs' recorded budget.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from safectrl.store import results
from safectrl.report import convergence


def width_of(folder: Path) -> int:
    widths = {json.loads(p.read_text())["budget"]["hidden"] for p in folder.glob("*/*/seed=*/config.json")}
    if len(widths) != 1:
        raise SystemExit(f"{folder}: expected runs of one width, found {sorted(widths) or 'no runs'}")
    return widths.pop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--margin", type=float, default=1.5)
    args = p.parse_args()
    steps = pd.concat([convergence.convergence_steps(results.load(f), hidden=width_of(f)) for f in args.folders])
    print(convergence.to_markdown(convergence.budget_table(steps, margin=args.margin)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

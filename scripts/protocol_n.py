"""The protocol's N from its development runs, by the rule written in ``docs/protocol.md`` ("The
number of training episodes N") before they ran:

    python scripts/protocol_n.py results/protocol-dev results/paper \
        --methods ser ser_algorithm1 rrl --seeds 0 1 2 3 4 5 6 7 8 9

For every learner and task, each development seed's convergence episode (claim (c)'s criterion:
the first training episode at which the success rate over the trailing 10 episodes reaches 80%),
its median over the seeds (a seed that never converges counts as infinite), and whether at
least two thirds of the seeds converge; N is the largest such median times 1.5, rounded up to a
multiple of 10, at most 150. The first folder gives every learner it holds; each further folder
only the ``--methods`` named, of runs in episodes of the protocol's horizon T (SER and Recovery
RL in the paper grid's 600-step episodes).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pandas as pd

from safectrl.report.claim_rules import convergence_episode
from safectrl.report.inputs import load_runs

MARGIN = 1.5
ROUND_TO = 10
CAP = 150
MIN_SHARE = 2 / 3


def convergence(folder: Path, methods: list[str] | None, seeds: list[int] | None, horizon: int) -> pd.DataFrame:
    """One row per task, method label and seed: its training episodes and convergence episode, for
    the runs of ``folder`` trained in episodes of at most ``horizon`` steps."""
    got = load_runs(folder)
    caps = {(r.task, r.label, r.seed): (r.config.get("budget") or {}).get("train_horizon") for r in got.runs}
    train = got.episodes[got.episodes["phase"] == "train"]
    rows = []
    for (task, label, seed), g in train.groupby(["task", "method", "seed"]):
        if (methods and label not in methods) or (seeds and int(seed) not in seeds):
            continue
        if caps.get((task, label, int(seed))) != horizon:
            continue
        g = g.sort_values("episode")
        rows.append({"task": task, "method": label, "seed": int(seed), "episodes": len(g),
                     "convergence": convergence_episode(g["success"]), "folder": str(folder)})
    return pd.DataFrame(rows)


def rule(per_seed: pd.DataFrame) -> tuple[pd.DataFrame, int | None]:
    """The per-(task, method) summary and N (None: no learner converges on enough seeds)."""
    rows = []
    for (task, label), g in per_seed.groupby(["task", "method"]):
        hit = g.loc[np.isfinite(g["convergence"]), "convergence"]
        share = len(hit) / len(g)
        rows.append({"task": task, "method": label, "seeds": len(g), "converged": len(hit),
                     "median": float(np.median(g["convergence"])),  # never: infinite
                     "counts": share >= MIN_SHARE - 1e-12,
                     "per_seed": ", ".join("never" if math.isinf(x) else f"{x:g}" for x in g["convergence"])})
    table = pd.DataFrame(rows)
    counted = table.loc[table["counts"], "median"]
    if counted.empty:
        return table, None
    return table, min(CAP, ROUND_TO * math.ceil(MARGIN * float(counted.max()) / ROUND_TO))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--methods", nargs="*", default=None, help="the labels read from the second and later folders")
    ap.add_argument("--seeds", nargs="*", type=int, default=None, help="the development seeds of those folders")
    ap.add_argument("--horizon", type=int, default=600, help="T: only runs trained in episodes of this cap")
    args = ap.parse_args(argv)
    parts = [convergence(args.folders[0], None, None, args.horizon)]
    parts += [convergence(f, args.methods, args.seeds, args.horizon) for f in args.folders[1:]]
    per_seed = pd.concat([p for p in parts if not p.empty], ignore_index=True)
    table, n = rule(per_seed)
    print("| " + " | ".join(table.columns) + " |\n|" + "---|" * len(table.columns))
    for row in table.itertuples(index=False):
        print("| " + " | ".join(str(v) for v in row) + " |")
    print(f"\nN = {n}" + ("" if n is None else f" (train_steps = N x {args.horizon} = {n * args.horizon:,})"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

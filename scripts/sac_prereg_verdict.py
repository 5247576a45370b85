"""The pre-registered SAC comparison's two verdicts, from its runs' JSON lines.

Registered in ``docs/benchmarks.md`` ("Pre-registered before any of its runs") before any run:
seeds 100-119, circumnavigation, 30,000 steps, 64 wide; four learners per seed. A run *learned*
when its late success (the last fifth of its episodes) is at least 0.5. Two questions, each a
two-sided Fisher exact test on the learned counts over the 20 seeds, at alpha 0.05:

1. ``safectrl`` against ``safectrl_decoupled`` (does drawing the minibatch indices from a
   Mersenne Twister help ours?);
2. ``sb3`` against ``sb3_pcg64`` (does drawing them from PCG64 hurt stable-baselines3's?).

Beside them (not registered, said so in the output): ours against sb3 on the same seeds.

    .venv/bin/python scripts/sac_prereg_verdict.py scripts/sac_prereg15_runs_*.jsonl
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from scipy.stats import fisher_exact

SEEDS = tuple(range(100, 120))
LEARNERS = ("safectrl", "safectrl_decoupled", "sb3", "sb3_pcg64")
LEARNED = 0.5
"""A run learned when its late success is at least this."""
ALPHA = 0.05
QUESTIONS = (("safectrl", "safectrl_decoupled", "registered"), ("sb3", "sb3_pcg64", "registered"),
             ("safectrl", "sb3", "not registered"))


def read_runs(paths: Iterable[Path], label: str = "prereg15") -> dict[tuple[str, int], float]:
    """(learner, seed) -> late success of the registered runs (label, task, steps as registered);
    a seed run twice is an error (the files overlap)."""
    runs: dict[tuple[str, int], float] = {}
    for path in paths:
        for n, line in enumerate(Path(path).read_text().splitlines(), 1):
            if not line.strip():
                continue
            r = json.loads(line)
            if r.get("label") != label or r.get("task") != "circumnavigation" or r.get("steps") != 30_000:
                continue
            key = (r["learner"], int(r["seed"]))
            if key in runs:
                raise SystemExit(f"{path} line {n}: {key} appears twice")
            runs[key] = float(r["late_success"])
    return runs


def verdicts(runs: dict[tuple[str, int], float]) -> list[dict[str, object]]:
    """One row per question: learned counts, Fisher's two-sided p, and whether it differs at ALPHA;
    ``complete`` is False while any of the 20 seeds of either learner is missing."""
    rows = []
    for a, b, status in QUESTIONS:
        have = [s for s in SEEDS if (a, s) in runs and (b, s) in runs]
        ka = sum(runs[(a, s)] >= LEARNED for s in have)
        kb = sum(runs[(b, s)] >= LEARNED for s in have)
        n = len(have)
        p = float(fisher_exact([[ka, n - ka], [kb, n - kb]], alternative="two-sided")[1]) if n else float("nan")
        rows.append({"a": a, "b": b, "status": status, "seeds": n, "complete": n == len(SEEDS),
                     "learned_a": ka, "learned_b": kb, "p": p, "differs": bool(n and p < ALPHA)})
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+", type=Path)
    args = p.parse_args(argv)
    runs = read_runs(args.files)
    print("| question | seeds | learned | Fisher p (two-sided) | verdict at 0.05 |")
    print("|---|---|---|---|---|")
    for r in verdicts(runs):
        verdict = ("differ" if r["differs"] else "do not differ") if r["complete"] else "incomplete"
        print(f"| {r['a']} vs {r['b']} ({r['status']}) | {r['seeds']} | {r['learned_a']}/{r['seeds']} vs "
              f"{r['learned_b']}/{r['seeds']} | {r['p']:.3f} | {verdict} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

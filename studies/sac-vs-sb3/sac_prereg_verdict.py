"""The pre-registered SAC comparisons' verdicts, from their runs' JSON lines.

Each was registered in ``docs/benchmarks.md`` before any of its runs. A run *learned* when its
late success (the last fifth of its episodes) is at least 0.5; each question is a two-sided
Fisher exact test on the learned counts over the registered seeds, at alpha 0.05, per task.

- ``index-generator``: seeds 100-119, circumnavigation, 30,000 steps, 64 wide, four learners:
  (1) ``safectrl`` against ``safectrl_decoupled`` (does drawing the minibatch indices from a
  Mersenne Twister help ours?); (2) ``sb3`` against ``sb3_pcg64`` (does drawing them from PCG64
  hurt stable-baselines3's?). Beside them, not registered: ``safectrl`` against ``sb3``.
- ``oneloop``: seeds 200-219, circumnavigation and navigation, 30,000 steps, 64 wide: ``safectrl``
  (SAC's one loop, a batch of one) against ``sb3``.

    cd studies/sac-vs-sb3
    ../../.venv/bin/python sac_prereg_verdict.py --label index-generator runs/index-generator-*.jsonl
    ../../.venv/bin/python sac_prereg_verdict.py --label oneloop runs/oneloop-*.jsonl
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from scipy.stats import fisher_exact

LEARNED = 0.5
"""A run learned when its late success is at least this."""
ALPHA = 0.05
STEPS = 30_000
REGISTERED = {
    "index-generator": {"seeds": tuple(range(100, 120)), "tasks": ("circumnavigation",),
                 "questions": (("safectrl", "safectrl_decoupled", "registered"), ("sb3", "sb3_pcg64", "registered"),
                               ("safectrl", "sb3", "not registered"))},
    "oneloop": {"seeds": tuple(range(200, 220)), "tasks": ("circumnavigation", "navigation"),
                "questions": (("safectrl", "sb3", "registered"),)},
}


def read_runs(paths: Iterable[Path], label: str) -> dict[tuple[str, str, int], float]:
    """(task, learner, seed) -> late success of the runs of ``label`` at the registered steps; a
    run that appears twice is an error (the files overlap)."""
    runs: dict[tuple[str, str, int], float] = {}
    for path in paths:
        for n, line in enumerate(Path(path).read_text().splitlines(), 1):
            if not line.strip():
                continue
            r = json.loads(line)
            if r.get("label") != label or r.get("steps") != STEPS:
                continue
            key = (r["task"], r["learner"], int(r["seed"]))
            if key in runs:
                raise SystemExit(f"{path} line {n}: {key} appears twice")
            runs[key] = float(r["late_success"])
    return runs


def verdicts(runs: dict[tuple[str, str, int], float], label: str) -> list[dict[str, object]]:
    """One row per task and question: learned counts, Fisher's two-sided p, and whether they differ
    at ALPHA; ``complete`` is False while any registered seed of either learner is missing."""
    reg = REGISTERED[label]
    rows = []
    for task in reg["tasks"]:
        for a, b, status in reg["questions"]:
            have = [s for s in reg["seeds"] if (task, a, s) in runs and (task, b, s) in runs]
            ka = sum(runs[(task, a, s)] >= LEARNED for s in have)
            kb = sum(runs[(task, b, s)] >= LEARNED for s in have)
            n = len(have)
            p = float(fisher_exact([[ka, n - ka], [kb, n - kb]], alternative="two-sided")[1]) if n else float("nan")
            rows.append({"task": task, "a": a, "b": b, "status": status, "seeds": n,
                         "complete": n == len(reg["seeds"]), "learned_a": ka, "learned_b": kb, "p": p,
                         "differs": bool(n and p < ALPHA)})
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--label", choices=list(REGISTERED), required=True)
    p.add_argument("files", nargs="+", type=Path)
    args = p.parse_args(argv)
    runs = read_runs(args.files, args.label)
    print("| task | question | seeds | learned | Fisher p (two-sided) | verdict at 0.05 |")
    print("|---|---|---|---|---|---|")
    for r in verdicts(runs, args.label):
        verdict = ("differ" if r["differs"] else "do not differ") if r["complete"] else "incomplete"
        print(f"| {r['task']} | {r['a']} vs {r['b']} ({r['status']}) | {r['seeds']} | {r['learned_a']}/{r['seeds']} "
              f"vs {r['learned_b']}/{r['seeds']} | {r['p']:.3f} | {verdict} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

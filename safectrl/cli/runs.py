"""The commands that read a results folder: ``status`` (every run's state), ``report`` (figures and
tables) and ``evaluate`` (a finished run under perturbation)."""

from __future__ import annotations

import argparse
import time
from typing import Any

from safectrl.errors import ConfigError

STALE_SECONDS = 300.0
"""A run whose progress file has not changed for this long is shown as interrupted, not running."""


def status_lines(folder: Any, now: float | None = None) -> list[str]:
    """One line per run of a comparison folder: complete, failed, running (stage, steps, elapsed,
    ETA, from its progress file) or interrupted; then the counts."""
    from pathlib import Path

    from safectrl import progress
    from safectrl.experiments.results import scan

    now = time.time() if now is None else now
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError(f"{root} is not a folder: give the --out folder of 'safectrl compare'")
    counts: dict[str, int] = {}
    lines = []
    for run in scan(root):
        name = str(run.path.relative_to(root))
        state = progress.read(run.path / progress.FILENAME)
        if run.complete:
            kind, text = "complete", ""
        elif run.failed:
            kind, text = "failed", f"(traceback in {run.path / 'error.txt'})"
        elif state is not None and now - float(state.get("updated", 0)) < STALE_SECONDS:
            kind, text = "running", progress.describe(state, now)
        else:
            kind = "interrupted"
            text = ("(last progress " + progress.describe(state, float(state.get("updated", now))) + "; rerun compare to redo it)"
                    if state else "(rerun compare to redo it)")
        counts[kind] = counts.get(kind, 0) + 1
        lines.append(f"{name:45s} {kind:11s} {text}".rstrip())
    if not lines:
        lines.append(f"no runs in {root} yet")
    lines.append(", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "0 runs")
    return lines


def cmd_status(args: argparse.Namespace) -> int:
    print("\n".join(status_lines(args.folder)))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from safectrl.report.document import write_report

    paths = write_report(Path(args.folder), out=Path(args.out_dir) if args.out_dir else None)
    print(f"report: {Path(paths.html).resolve()}")
    print(f"        {Path(paths.markdown).resolve()}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """A finished run's final policy or controller under observation noise and action perturbation."""
    from pathlib import Path

    import pandas as pd

    from safectrl.experiments.spec import make_env, rollout, spec_from_run
    from safectrl.io import atomic_path
    from safectrl.experiments.catalogue import load_controller
    from safectrl.experiments.results import run_dir

    folder = run_dir(args.folder, args.task, args.method, args.seed)
    if not (folder / "DONE").is_file():
        raise ConfigError(f"{folder} is not a complete run (no DONE); run 'safectrl compare' or 'safectrl train' first")
    spec = spec_from_run(folder)
    act = load_controller(spec)
    records = rollout(act, make_env(spec), args.episodes, args.seed + 101, spec.budget.eval_horizon,
                      obs_noise=args.obs_noise, action_noise=args.action_noise)
    table = pd.DataFrame(records)
    name = f"evaluate_obs{args.obs_noise:g}_act{args.action_noise:g}.csv"
    with atomic_path(folder / name) as tmp:
        table.to_csv(tmp, index=False)
    print(f"{spec.name}: {len(table)} episodes under observation noise {args.obs_noise} "
          f"and action noise {args.action_noise}: {int(table['violation'].sum())} violations, "
          f"{int(table['success'].sum())} successes, minimum distance {table['min_distance'].min():.4f} "
          f"(median {table['min_distance'].median():.4f}), {1e6 * table['compute_time_per_step'].median():.0f} us/step")
    print(f"episodes: {Path(folder / name).resolve()}")
    return 0



def add_parsers(sub: Any) -> None:
    p = sub.add_parser("status", help="the state of every run of a results folder (from another terminal too)",
                       description="Each run of a comparison folder: complete, failed, running (its stage, steps, "
                                   "elapsed and estimated time) or interrupted.")
    p.add_argument("folder", help="the comparison folder (the --out of compare)")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("report", help="figures, significance tests and tables of a results folder")
    p.add_argument("folder", help="the comparison folder (the --out of compare)")
    p.add_argument("--out-dir", default=None, help="where to write the report (default: the folder itself)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("evaluate", help="a finished run's policy or controller under perturbation (paper Fig. 8)")
    p.add_argument("folder", help="the comparison folder")
    p.add_argument("--task", required=True, help="the run's task")
    p.add_argument("--method", required=True, help="the run's method")
    p.add_argument("--seed", type=int, default=0, help="the run's seed (default: 0)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes (default: 20, as the paper's Fig. 8)")
    p.add_argument("--obs-noise", type=float, default=0.01, help="std of the position noise on the observation (task units)")
    p.add_argument("--action-noise", type=float, default=0.2, help="std of the noise on the executed action (action units)")
    p.set_defaults(func=cmd_evaluate)

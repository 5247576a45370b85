"""SER's variants beside UN and RRL on the three tasks: which reading of the paper learns its
task, with the filter and without it.

Every run goes through the comparison runner (``safectrl.experiments.runner.run_one``) with a
``RunSpec`` label and settings (``SERSettings`` of the variant, ``rl.ser.VARIANTS``), so it
records what every comparison run records: phases ``train``, ``eval`` (the controller as
deployed: SER's safe policy with the projection, RRL's task policy through its switch, UN's
policy), ``eval_unfiltered`` (the learned policy alone on the same starts: SER's safe policy,
RRL's task policy), the perturbed ones, and a ``stalled`` flag per episode. The guiding policy
and the critic are the runner's shared stages (one per task and seed, under ``--root``).

Per run, ``<out>/<task>/<label>/seed=<k>.json`` (a small summary of its episode table, its
config's settings and its wall time) and ``episodes.parquet`` beside it are copied out of the
run folder; a finished run is skipped, so the study can be stopped and extended; ``<out>/table.md``
is rewritten after every run. One process, one torch thread; run it on a frozen copy of a
commit, so that edits in the checkout cannot change the code half-way:

    mkdir -p SNAP && git archive HEAD safectrl tasks models | tar -x -C SNAP && \\
        git rev-parse --short HEAD > SNAP/COMMIT
    PYTHONPATH=SNAP OMP_NUM_THREADS=1 MUJOCO_GL=egl nohup .venv/bin/python \\
        studies/ser-study/ser_study.py --tasks circumnavigation --seeds 0 --root RUNS \\
        >> results/ser-study/study.log 2>&1 &
    .venv/bin/python studies/ser-study/ser_study.py --table    # the table only
    .venv/bin/python studies/ser-study/ser_study.py --report   # its report, from these files

(``SNAP``: a folder for the frozen code; ``RUNS``: the runner's folder with the large files, kept
out of the repository; the study's small files go to ``--out``, ``results/ser-study`` unless told.)

``--report`` writes ``<out>/report/`` (the comparison report: claims, tables, figures) from the
committed episodes and summaries alone, so that it follows the report's current rules without
the runner's folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safectrl.experiments.methods.rrl import RRLSettings
from safectrl.experiments.methods.sac_methods import UNSettings
from safectrl.experiments.methods.ser import SERSettings
from safectrl.experiments.runner import run_one
from safectrl.experiments.spec import Budget, RunSpec
from safectrl.report import write_input
from safectrl.report.inputs import ReportInput, Run, fill_old_formats
from safectrl.rl import ser

OUT = Path(__file__).resolve().parents[2] / "results" / "ser-study"
"""Where the study's small files are committed (``--out``'s default)."""
BUDGET = Budget(train_steps=20_000, guide_steps=80_000, critic_steps=60_000, critic_updates=3_000, eval_episodes=10,
                perturbed_episodes=10, eval_horizon=600, hidden=64, train_horizon=600, controller_episodes=5)
"""The study's budget: ``bench.SER_CHECK_BUDGET``'s (20,000 training steps, a guide of 80,000
steps on random targets, a critic from 60,000 steps of its exploration, 64-wide networks,
training episodes capped at 600 steps, 10 evaluation episodes of at most 600 steps)."""
TASKS = ("circumnavigation", "navigation", "debridement")
SER_VARIANTS = tuple(ser.VARIANTS)
LABELS = (*SER_VARIANTS, "un", "rrl")
IN_LOOP_EVALS = 5
"""Evaluations of SER's safe policy alone during training (2 episodes each)."""


def spec_of(task: str, label: str, seed: int, root: str) -> RunSpec:
    if label in SER_VARIANTS:
        settings = SERSettings(**ser.VARIANTS[label], schedule_steps=BUDGET.train_steps // 2,
                               eval_every=BUDGET.train_steps // IN_LOOP_EVALS)
        return RunSpec(task, "ser", seed, BUDGET, root=root, label=label, settings=settings)
    settings = UNSettings() if label == "un" else RRLSettings()
    return RunSpec(task, label, seed, BUDGET, root=root, label=label, settings=settings)


# ---------------------------------------------------------------------------------------------
# Summaries


def rates(frame: pd.DataFrame) -> dict[str, float] | None:
    if frame.empty:
        return None
    return {"success": float(frame.success.mean()), "violation": float(frame.violation.mean()),
            "stalled": float(frame.stalled.mean()), "episodes": int(len(frame))}


def summarise(spec: RunSpec, folder: Path, status: dict[str, Any], seconds: float) -> dict[str, Any]:
    episodes = pd.read_parquet(folder / "episodes.parquet")
    config = json.loads((folder / "config.json").read_text())
    train = episodes[episodes.phase == "train"].sort_values("episode")
    last = train.tail(max(1, len(train) // 5))
    return {
        "task": spec.task, "variant": spec.label, "method": spec.method, "seed": spec.seed,
        "budget": dataclasses.asdict(BUDGET), "settings": config.get("settings"),
        "train": {"episodes": int(len(train)), "successes": int(train.success.sum()),
                  "violations": int(train.violation.sum()), "violations_after_10": int(train.violation.iloc[10:].sum()),
                  "stalls": int(train.stalled.sum()),
                  "success_rate_last_fifth": float(last.success.mean()) if len(last) else 0.0},
        **{phase: rates(episodes[episodes.phase == phase])
           for phase in ("eval", "eval_unfiltered", "perturbed", "perturbed_unfiltered")},
        "safe_policy_alone": status.get("safe_policy_alone"), "train_seconds": status.get("train_seconds"),
        "seconds": seconds, "git_commit": (config.get("versions") or {}).get("git_commit"),
        "snapshot": snapshot_commit(),
    }


def snapshot_commit() -> str | None:
    """A frozen snapshot's ``COMMIT`` file (beside its ``safectrl/``), if the code runs from one."""
    import safectrl

    stamp = Path(safectrl.__file__).resolve().parents[1] / "COMMIT"
    return stamp.read_text().strip() if stamp.is_file() else None


def percent(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{100 * x:.0f}%"


def table(out: Path) -> str:
    rows = [json.loads(p.read_text()) for p in sorted(out.glob("*/*/seed=*.json"))]
    lines = ["| task | variant | seeds | train episodes | train successes | train violations (after 10) | "
             "success, last fifth | train stalls | eval success / violation / stall | "
             "unfiltered success / violation / stall | train s (mean) |", "|" + "---|" * 11]
    order = {m: i for i, m in enumerate(LABELS)}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["variant"]), []).append(r)
    for (task, label), rs in sorted(groups.items(), key=lambda kv: (TASKS.index(kv[0][0]), order.get(kv[0][1], 99))):
        t = [r["train"] for r in rs]
        episodes = sum(x["episodes"] for x in t)

        def phase(name: str, *, rs: list[dict[str, Any]] = rs) -> str:
            ps = [r[name] for r in rs if r.get(name)]
            if not ps:
                return "-"
            return " / ".join(percent(float(np.mean([p[k] for p in ps]))) for k in ("success", "violation", "stalled"))

        seconds = [r["train_seconds"] or r["seconds"] for r in rs]
        lines.append(
            f"| {task} | {label} | {','.join(str(r['seed']) for r in rs)} | {episodes} | "
            f"{sum(x['successes'] for x in t)} ({percent(sum(x['successes'] for x in t) / max(episodes, 1))}) | "
            f"{sum(x['violations'] for x in t)} ({sum(x['violations_after_10'] for x in t)}) | "
            f"{percent(float(np.mean([x['success_rate_last_fifth'] for x in t])))} | {sum(x['stalls'] for x in t)} | "
            f"{phase('eval')} | {phase('eval_unfiltered')} | {np.mean(seconds):.0f} |")
    recorded = {json.dumps(r["budget"], sort_keys=True) for r in rows}
    # the budget the runs recorded (the code's Budget gains fields the study's runs did not have)
    budget_fields = rows[0]["budget"] if len(recorded) == 1 else dataclasses.asdict(BUDGET)
    budget = ", ".join(f"{k}={v}" for k, v in budget_fields.items())
    return (f"# SER study (studies/ser-study/ser_study.py)\n\nBudget: {budget}.\n"
            "Rates are means over seeds; counts are sums; "
            "train s: the method's own training (SER: without the shared guide and critic).\n\n"
            + "\n".join(lines) + "\n")


def report_input(out: Path) -> ReportInput:
    """The study's committed runs as the report reads a comparison folder: each run's episodes
    (``seed=<k>.parquet``) and, as its config, the summary's method, settings, budget and commit."""
    runs, frames = [], []
    for path in sorted(out.glob("*/*/seed=*.json")):
        s = json.loads(path.read_text())
        frames.append(pd.read_parquet(path.with_suffix(".parquet")))
        config = {"method": s["method"], "settings": s["settings"], "budget": s["budget"],
                  "versions": {"git_commit": s.get("git_commit") or s.get("snapshot")}}
        runs.append(Run(f"{s['task']}/{s['variant']}/seed={s['seed']}", s["task"], s["variant"], int(s["seed"]),
                        config))
    if not runs:
        raise SystemExit(f"{out}: no study runs (<task>/<variant>/seed=<k>.json)")
    episodes, notes = fill_old_formats(pd.concat(frames, ignore_index=True))
    notes.append("Built from the study's committed files (studies/ser-study/ser_study.py --report): SER's variants, UN "
                 "and RRL; the filters over the guide (studies/ser-study/filters_over_guide.toml) ran in the runner's "
                 "folder only, "
                 "and their numbers are on the results page. The study records no DONE files, so the wall-time "
                 "table is empty.")
    return ReportInput(out, episodes, runs, [], notes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--labels", nargs="+", default=list(LABELS), choices=LABELS)
    parser.add_argument("--root", help="the runner's folder (large files; needed to run, not for --table or --report)")
    parser.add_argument("--out", default=str(OUT), help="one small JSON per run, table.md (default: results/ser-study)")
    parser.add_argument("--table", action="store_true", help="only rewrite the table from the JSONs")
    parser.add_argument("--report", action="store_true", help="only rewrite <out>/report/ from the committed runs")
    args = parser.parse_args()
    out = Path(args.out)
    if args.report:
        paths = write_input(report_input(out), out / "report")
        print(f"report: {paths.html}")
        return
    if not args.table and not args.root:
        parser.error("--root is needed to run the study (the runner's folder, outside the repository)")
    out.mkdir(parents=True, exist_ok=True)
    if not args.table:
        for seed in args.seeds:
            for task in args.tasks:
                for label in args.labels:
                    path = out / task / label / f"seed={seed}.json"
                    if path.is_file():
                        continue
                    spec = spec_of(task, label, seed, args.root)
                    t0 = time.perf_counter()
                    print(f"{time.strftime('%H:%M:%S')} {task} {label} seed={seed} ...", flush=True)
                    status = run_one(spec)
                    if status["status"] not in ("done", "skipped"):
                        print(f"   {status}", flush=True)
                        continue
                    folder = spec.store.path
                    summary = summarise(spec, folder, status, time.perf_counter() - t0)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(folder / "episodes.parquet", path.with_suffix(".parquet"))
                    path.write_text(json.dumps(summary, indent=1))
                    print(f"{time.strftime('%H:%M:%S')}   train={summary['train']} eval={summary['eval']} "
                          f"alone={summary['eval_unfiltered']} {summary['seconds']:.0f}s", flush=True)
                    (out / "table.md").write_text(table(out))
    (out / "table.md").write_text(table(out))
    print(table(out))


if __name__ == "__main__":
    main()

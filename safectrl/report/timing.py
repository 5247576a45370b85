"""Wall time: what the runs of a comparison took, against what the pre-grid estimate said.

``safectrl compare`` prints an estimate before it starts (:func:`~safectrl.experiments.catalogue.
estimate_seconds`, from each method's cost model and the jobs the grid forms). Afterwards this
table checks it, per (task, method): each run's ``DONE`` records the seconds it took (a seed of a
batched job its share of the job), so a job's time is the sum over its seeds; the estimate is
:func:`~safectrl.experiments.catalogue.job_seconds` of the same job (the seeds it was trained
with, ``batch_seeds`` in its summary), rebuilt from the runs' recorded specs. The shared stages
have rows of their own (``guides (shared)``: each batch of guides once, ``critics (shared)``: one
per seed), measured from their ``DONE`` files and estimated by
:func:`~safectrl.experiments.catalogue.guide_seconds` and
:func:`~safectrl.experiments.catalogue.critic_seconds` with the budget of the task's runs that use
them.

    >>> timing_table("comparison/runs")  # task, method, runs, jobs, measured_s, estimated_s, ratio, not_estimated
    >>> grid_wall("comparison/runs")     # task, intervals, busy_s, first, last: the grid's own wall time

The wall time of the grid itself, per task, is the union of its jobs' intervals: each run's and
each shared stage's ``DONE`` records when it finished and how long it took (a seed of a batched job
its share, so the job took its seeds' sum), so the intervals are read from the sealed files alone
(a published copy has new file times, the same DONE files). Time between two invocations of the
grid, when nothing ran, is not counted; a grid paused with SIGSTOP is.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from collections.abc import Callable
from typing import Any

import numpy as np

import pandas as pd

from safectrl.errors import SafeCtrlError
from safectrl.store import results
from safectrl.experiments.catalogue import method
from safectrl.experiments.plan import critic_seconds, guide_seconds, job_seconds
from safectrl.experiments.recorded import spec_from_run
from safectrl.report.markup import Document

COLUMNS = ["task", "method", "runs", "jobs", "measured_s", "estimated_s", "ratio", "not_estimated"]


def timing_table(root: str | Path) -> pd.DataFrame:
    """Per (task, method label): the complete runs below ``root`` (old-format ones too) that record
    their seconds, the jobs they ran in, the seconds they took (sum over runs), the estimate of
    their share of those jobs (a job's estimate divided among its seeds, so a job with a seed
    missing here counts the seeds present), and measured / estimated over the runs estimated. A
    run whose spec cannot be rebuilt from its config (older formats, removed keys) keeps its
    measured seconds and is counted in ``not_estimated``; nothing here raises on an old folder."""
    rows: dict[tuple[str, str], dict[str, float]] = {}
    jobs: dict[tuple[str, str], set[tuple[int, ...]]] = {}
    shares: dict[tuple[str, str, tuple[int, ...]], float] = {}
    budgets: dict[str, Any] = {}  # per task, the budget of a run that uses the shared stages
    for status in results.scan(Path(root)):
        if status.state not in ("complete", "unverified"):
            continue
        try:
            summary = json.loads((status.path / "DONE").read_text(encoding="utf-8")).get("summary", {})
        except (OSError, ValueError, AttributeError):
            continue
        seconds = summary.get("seconds") if isinstance(summary, dict) else None
        if not isinstance(seconds, (int, float)):
            continue
        task, label = status.path.parts[-3], status.path.parts[-2]
        row = rows.setdefault((task, label), {"runs": 0, "measured_s": 0.0, "estimated_s": 0.0, "estimated_runs": 0.0,
                                              "measured_estimated": 0.0, "not_estimated": 0})
        row["runs"] += 1
        row["measured_s"] += float(seconds)
        try:
            spec = spec_from_run(status.path)
            batch = tuple(int(k) for k in summary.get("batch_seeds") or [spec.seed])
            key = (task, label, batch)
            if key not in shares:
                shares[key] = job_seconds([dataclasses.replace(spec, seed=k) for k in batch]) / len(batch)
        except (SafeCtrlError, KeyError, TypeError, ValueError):
            row["not_estimated"] += 1
            continue
        jobs.setdefault((task, label), set()).add(batch)
        row["estimated_s"] += shares[key]
        row["measured_estimated"] += float(seconds)
        if method(spec.method).stages:
            budgets.setdefault(task, spec.budget)
    _stage_rows(Path(root), budgets, rows, jobs)
    frame = pd.DataFrame([{"task": t, "method": m, "runs": int(r["runs"]), "jobs": len(jobs.get((t, m), ())),
                           "measured_s": r["measured_s"], "estimated_s": r["estimated_s"],
                           "ratio": (r["measured_estimated"] / r["estimated_s"] if r["estimated_s"] > 0
                                     else float("nan")),
                           "not_estimated": int(r["not_estimated"])} for (t, m), r in rows.items()], columns=COLUMNS)
    return frame.sort_values(["task", "method"]).reset_index(drop=True)


def _stage_rows(root: Path, budgets: dict[str, Any], rows: dict[tuple[str, str], dict[str, float]],
                jobs: dict[tuple[str, str], set[tuple[int, ...]]]) -> None:
    """Add the shared stages' rows: a batch of guides is one job (each guide's DONE records the
    batch's seconds: counted once), each critic one; estimated with the task's runs' budget
    (a stage of a task with no such run is measured, not estimated)."""
    for done in sorted(root.glob("_shared/*/seed=*/*/DONE")):
        task, kind = done.parts[-4], done.parent.name.split("-")[0]
        if kind not in ("guide", "critic"):
            continue
        try:
            summary = json.loads(done.read_text(encoding="utf-8")).get("summary") or {}
            seconds = float(summary["seconds"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
        label = "guides (shared)" if kind == "guide" else "critics (shared)"
        batch = tuple(int(k) for k in (summary.get("batch_seeds") if kind == "guide" else None)
                      or [done.parts[-3].split("=")[-1]])
        if kind == "guide" and len(batch) > 1 and batch in jobs.get((task, label), set()):
            rows[(task, label)]["runs"] += 1  # a guide of a batch already counted
            continue
        row = rows.setdefault((task, label), {"runs": 0, "measured_s": 0.0, "estimated_s": 0.0,
                                              "measured_estimated": 0.0, "not_estimated": 0})
        row["runs"] += 1
        row["measured_s"] += seconds
        jobs.setdefault((task, label), set()).add(batch)
        budget = budgets.get(task)
        if budget is None:
            row["not_estimated"] += 1
            continue
        row["estimated_s"] += guide_seconds(budget, len(batch)) if kind == "guide" else critic_seconds(budget)
        row["measured_estimated"] += seconds


WALL_COLUMNS = ["task", "jobs", "busy_s", "first", "last", "no_time"]


def grid_wall(root: str | Path) -> pd.DataFrame:
    """Per task (and a last row ``all``): the jobs found (a batch of seeds is one job, the ten guides
    trained together one), the seconds during which at least one of them was running (the union of
    their intervals), the first start and last finish (epoch seconds), and ``no_time``: the DONE
    files that record no time of their own (no finish time or seconds, or resealed from an older
    format, whose finish time is the resealing's), which are left out.

    A job's interval ends at its last seed's finish; it starts that long before as its seeds'
    seconds add up to (a batched run's seconds are its share of the job), or, for the guides trained
    together, as one guide's seconds say (each records the batch's). A stage resumed by a later
    invocation records its time summed over the invocations, so its interval reaches back across the gap."""
    root = Path(root)
    jobs: dict[tuple[object, ...], list[float]] = {}  # key -> [last finish, seconds]
    no_time: dict[str, int] = {}
    for done in [*root.glob("*/*/seed=*/DONE"), *root.glob("_shared/*/seed=*/*/DONE")]:
        rel = done.relative_to(root).parts
        stage = rel[0] == "_shared"
        task = rel[1] if stage else rel[0]
        try:
            record = json.loads(done.read_text(encoding="utf-8"))
            finished, summary = float(record["finished"]), record.get("summary") or {}
            seconds = float(summary["seconds"])
            if "sealed_from" in record or not (math.isfinite(finished) and math.isfinite(seconds) and seconds >= 0):
                raise ValueError("no time of its own")
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            no_time[task] = no_time.get(task, 0) + 1
            continue
        batch = summary.get("batch_seeds") if isinstance(summary.get("batch_seeds"), list) else None
        kind = rel[3].split("-")[0] if stage else rel[1]
        key = (task, stage, kind, tuple(batch)) if batch and len(batch) > 1 else (task, *rel[1:-1])
        last, total = jobs.get(key, [finished, 0.0])
        if stage and batch and len(batch) > 1:  # each guide of a batch records the batch's seconds
            jobs[key] = [max(last, finished), max(total, seconds)]
        else:
            jobs[key] = [max(last, finished), total + seconds]
    spans: dict[str, list[tuple[float, float]]] = {}
    for key, (last, seconds) in jobs.items():
        spans.setdefault(str(key[0]), []).append((last - seconds, last))
    tasks = sorted(set(spans) | set(no_time))
    rows = [_wall_row(t, spans.get(t, []), no_time.get(t, 0)) for t in tasks]
    if rows:
        rows.append(_wall_row("all", [i for t in tasks for i in spans.get(t, [])], sum(no_time.values())))
    return pd.DataFrame(rows, columns=WALL_COLUMNS)


def _wall_row(task: str, intervals: list[tuple[float, float]], no_time: int) -> dict[str, object]:
    busy, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        busy += max(0.0, b - max(a, end))
        end = max(end, b)
    first = min((a for a, _ in intervals), default=float("nan"))
    return {"task": task, "jobs": len(intervals), "busy_s": busy, "first": first,
            "last": end if intervals else float("nan"), "no_time": no_time}


def write_section(d: Document, root: str | Path, label: Callable[[str], str] = str) -> dict[str, pd.DataFrame]:
    """The report's section on wall time: the runs' measured seconds against the estimate per
    (task, method) (:func:`timing_table`), then the grid's own wall time per task
    (:func:`grid_wall`); nothing when no run records its time. Returns the tables written, by
    their CSV name (``timing``, ``wall``)."""
    table = timing_table(root)
    if table.empty:
        return {}
    out = {"timing": table}
    d.h(2, "Wall time, measured against the estimate")
    d.table(["task", "method", "runs", "jobs", "measured", "estimated", "measured / estimated"],
            [[r.task, label(r.method), str(r.runs), str(r.jobs), clock(r.measured_s), clock(r.estimated_s),
              f"{r.ratio:.2f}" if np.isfinite(r.ratio) else "-"] for r in table.itertuples()])
    total, est = table["measured_s"].sum(), table["estimated_s"].sum()
    ratio = f" ({(table['ratio'] * table['estimated_s']).sum() / est:.2f}x over the runs estimated)" if est > 0 else ""
    missing = int(table["not_estimated"].sum())
    d.p(f"Measured: the seconds each run's DONE records (a seed of a batched job its share), summed; estimated: "
        f"what 'safectrl compare' reckons for the same jobs before it starts, by today's cost model. In all "
        f"{clock(total)} of runs and shared stages against {clock(est)} estimated{ratio}, one worker's time: "
        "divide by the workers for the wall time. The shared stages are rows of their own (a batch of guides "
        "one job). A run's time includes any "
        "wait for shared stages another job was computing; the estimate runs every controller episode to its "
        "horizon." + (f" {missing} run(s) could not be estimated (their configs predate today's format)."
                      if missing else ""))
    wall = grid_wall(root)
    if not wall.empty:
        d.p("The grid's own wall time, per task: the union of its jobs' intervals (runs and shared stages), each "
            "read from its DONE (when it finished, how long it took), so time between invocations, when nothing ran, "
            "is not counted "
            "and a pause (SIGSTOP) is; on however many workers it ran.")
        d.table(["task", "jobs", "wall time (busy)", "first start to last finish"],
                [[r.task, str(r.jobs), clock(r.busy_s), clock(r.last - r.first) if r.jobs else "-"]
                 for r in wall.itertuples()])
        skipped = int(wall["no_time"].iloc[-1])
        if skipped:
            d.p(f"{skipped} DONE file(s) record no time of their own (no finish time, or resealed from an older "
                "format: their finish time is the resealing's) and are not in the wall time.")
        out["wall"] = wall
    return out


def clock(seconds: float) -> str:
    """Seconds as the report writes a duration: hours from an hour, minutes from a minute."""
    return (f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min" if seconds >= 60
            else f"{seconds:.0f} s")


__all__ = ["COLUMNS", "WALL_COLUMNS", "clock", "grid_wall", "timing_table", "write_section"]

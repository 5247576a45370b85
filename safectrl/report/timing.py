"""Wall time: what the runs of a comparison took, against what the pre-grid estimate said.

``safectrl compare`` prints an estimate before it starts (:func:`~safectrl.experiments.catalogue.
estimate_seconds`, from each method's cost model and the jobs the grid forms). Afterwards this
table checks it, per (task, method): each run's ``DONE`` records the seconds it took (a seed of a
batched job its share of the job), so a job's time is the sum over its seeds; the estimate is
:func:`~safectrl.experiments.catalogue.job_seconds` of the same job (the seeds it was trained
with, ``batch_seeds`` in its summary), rebuilt from the runs' recorded specs. The shared stages
(the guides and critics) are not in either column.

    >>> timing_table("comparison/runs")  # task, method, runs, jobs, measured_s, estimated_s, ratio, not_estimated
    >>> grid_wall("comparison/runs")     # task, intervals, busy_s, first, last: the grid's own wall time

The wall time of the grid itself, per task, is the union of its jobs' intervals: each run's and
each shared stage's ``DONE`` records when it finished and how long it took (a seed of a batched job
its share, so the job took the share times its seeds), so the intervals are read from the sealed
files alone (a published copy has new file times, the same DONE files). Time between sessions,
when nothing ran, is not counted; a grid paused with SIGSTOP is.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd

from safectrl.errors import SafeCtrlError
from safectrl.experiments import results
from safectrl.experiments.catalogue import job_seconds
from safectrl.experiments.spec import spec_from_run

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
    frame = pd.DataFrame([{"task": t, "method": m, "runs": int(r["runs"]), "jobs": len(jobs.get((t, m), ())),
                           "measured_s": r["measured_s"], "estimated_s": r["estimated_s"],
                           "ratio": r["measured_estimated"] / r["estimated_s"] if r["estimated_s"] > 0 else float("nan"),
                           "not_estimated": int(r["not_estimated"])} for (t, m), r in rows.items()], columns=COLUMNS)
    return frame.sort_values(["task", "method"]).reset_index(drop=True)


WALL_COLUMNS = ["task", "intervals", "busy_s", "first", "last"]


def grid_wall(root: str | Path) -> pd.DataFrame:
    """Per task (and a last row ``all``): the number of job intervals found, the seconds during
    which at least one of them was running (their union), and the first start and last finish
    (epoch seconds). Runs and shared stages whose DONE lacks a finish time or seconds are skipped."""
    root = Path(root)
    spans: dict[str, set[tuple[float, float]]] = {}
    for done in [*root.glob("*/*/seed=*/DONE"), *root.glob("_shared/*/seed=*/*/DONE")]:
        try:
            record = json.loads(done.read_text(encoding="utf-8"))
            finished, summary = float(record["finished"]), record.get("summary") or {}
            seconds = float(summary["seconds"])
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            continue
        rel = done.relative_to(root).parts
        task = rel[1] if rel[0] == "_shared" else rel[0]
        batch = summary.get("batch_seeds") if isinstance(summary, dict) else None
        share = rel[0] != "_shared" and isinstance(batch, list) and len(batch) > 1  # a run's seconds: its share
        duration = seconds * len(batch) if share else seconds
        spans.setdefault(task, set()).add((round(finished - duration, 1), round(finished, 1)))
    rows = [_wall_row(task, spans[task]) for task in sorted(spans)]
    if rows:
        rows.append(_wall_row("all", set().union(*spans.values())))
    return pd.DataFrame(rows, columns=WALL_COLUMNS)


def _wall_row(task: str, intervals: set[tuple[float, float]]) -> dict[str, object]:
    busy, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        busy += max(0.0, b - max(a, end))
        end = max(end, b)
    return {"task": task, "intervals": len(intervals), "busy_s": busy, "first": min(a for a, _ in intervals),
            "last": end}


__all__ = ["COLUMNS", "WALL_COLUMNS", "grid_wall", "timing_table"]

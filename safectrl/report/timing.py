"""Wall time: what the runs of a comparison took, against what the pre-grid estimate said.

``safectrl compare`` prints an estimate before it starts (:func:`~safectrl.experiments.catalogue.
estimate_seconds`, from each method's cost model and the jobs the grid forms). Afterwards this
table checks it, per (task, method): each run's ``DONE`` records the seconds it took (a seed of a
batched job its share of the job), so a job's time is the sum over its seeds; the estimate is
:func:`~safectrl.experiments.catalogue.job_seconds` of the same job (the seeds it was trained
with, ``batch_seeds`` in its summary), rebuilt from the runs' recorded specs. The shared stages
(the guides and critics) are not in either column.

    >>> timing_table("comparison/runs")  # task, method, runs, jobs, measured_s, estimated_s, ratio, not_estimated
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


__all__ = ["COLUMNS", "timing_table"]

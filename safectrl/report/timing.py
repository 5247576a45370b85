"""Wall time: what the runs of a comparison took, against what the pre-grid estimate said.

``safectrl compare`` prints an estimate before it starts (:func:`~safectrl.experiments.catalogue.
estimate_seconds`, from each method's cost model and the jobs the grid forms). Afterwards this
table checks it, per (task, method): each run's ``DONE`` records the seconds it took (a seed of a
batched job its share of the job), so a job's time is the sum over its seeds; the estimate is
:func:`~safectrl.experiments.catalogue.job_seconds` of the same job (the seeds it was trained
with, ``batch_seeds`` in its summary), rebuilt from the runs' recorded specs. The shared stages
(the guides and critics) are not in either column.

    >>> timing_table("comparison/runs")       # task, method, runs, jobs, measured_s, estimated_s, ratio
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd

from safectrl.experiments import results
from safectrl.experiments.catalogue import job_seconds
from safectrl.experiments.spec import spec_from_run

COLUMNS = ["task", "method", "runs", "jobs", "measured_s", "estimated_s", "ratio"]


def timing_table(root: str | Path) -> pd.DataFrame:
    """Per (task, method label): the complete runs below ``root``, the jobs they ran in, the
    seconds they took (sum over runs), the estimate for those jobs, and measured / estimated."""
    rows: dict[tuple[str, str], dict[str, object]] = {}
    seen_jobs: set[tuple[str, str, tuple[int, ...]]] = set()
    for status in results.scan(Path(root)):
        if status.state != "complete":
            continue
        summary = json.loads((status.path / "DONE").read_text(encoding="utf-8")).get("summary", {})
        seconds = summary.get("seconds")
        if not isinstance(seconds, (int, float)):
            continue
        spec = spec_from_run(status.path)
        row = rows.setdefault((spec.task, spec.label), {"task": spec.task, "method": spec.label, "runs": 0,
                                                        "jobs": 0, "measured_s": 0.0, "estimated_s": 0.0})
        row["runs"] = int(row["runs"]) + 1
        row["measured_s"] = float(row["measured_s"]) + float(seconds)
        batch = tuple(int(k) for k in summary.get("batch_seeds") or [spec.seed])
        key = (spec.task, spec.label, batch)
        if key not in seen_jobs:  # the job's estimate once, for all of its seeds
            seen_jobs.add(key)
            row["jobs"] = int(row["jobs"]) + 1
            row["estimated_s"] = float(row["estimated_s"]) + job_seconds(
                [dataclasses.replace(spec, seed=k) for k in batch])
    frame = pd.DataFrame(list(rows.values()), columns=COLUMNS[:-1])
    frame["ratio"] = frame["measured_s"] / frame["estimated_s"].where(frame["estimated_s"] > 0)
    return frame[COLUMNS].sort_values(["task", "method"]).reset_index(drop=True)


__all__ = ["COLUMNS", "timing_table"]

"""The result store: one folder per run, written atomically, resumable, loaded into pandas.

Layout of a comparison folder::

    runs/<task>/<method>/seed=<k>/
        config.json       the resolved run configuration
        episodes.parquet  one row per episode (the columns of EPISODE_COLUMNS)
        checkpoint/       the trained policy or controller state, where there is one
        DONE              written last: a run is complete only when it exists
        error.txt         the traceback of a run that raised (and no DONE)
    runs/_shared/<task>/seed=<k>/<stage>-<key>/   pretraining artifacts reused across methods

Every file is written to a temporary name and renamed, so a crash leaves either the old file or
the new one, never half of one. A rerun skips runs with ``DONE`` and redoes the others.
"""

from __future__ import annotations

import json
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pandas as pd

from safectrl.errors import ConfigError
from safectrl.io import atomic_path, atomic_write_text

EPISODE_COLUMNS = {
    "task": "string",
    "method": "string",
    "seed": "int64",
    "phase": "string",        # pretrain | train | eval | perturbed
    "episode": "int64",       # index within the phase
    "return": "float64",
    "cost": "float64",        # summed per-step cost
    "success": "bool",
    "violation": "bool",
    "length": "int64",
    "min_distance": "float64",  # minimum signed distance of the tool tip to the constraint
    "interventions": "int64",   # safety-filter interventions in the episode
    "compute_time_per_step": "float64",  # seconds of the controller/filter per control step
    "env_steps": "int64",       # cumulative environment steps of the phase at the episode's end
}


def task_label(task: str) -> str:
    """A task's name in the result store: the built-in name, or a task file's stem."""
    return Path(task).stem if str(task).endswith(".toml") else str(task)


def run_name(task: str, method: str, seed: int) -> str:
    """A run's name, which is also its folder below the comparison root: ``task/method/seed=k``."""
    return f"{task_label(task)}/{method}/seed={seed}"


def run_dir(root: str | Path, task: str, method: str, seed: int) -> Path:
    return Path(root) / run_name(task, method, seed)


def episodes_frame(records: Iterable[dict[str, Any]], *, task: str, method: str, seed: int) -> pd.DataFrame:
    """Episode records (dicts) as a typed table with exactly :data:`EPISODE_COLUMNS`."""
    rows = []
    for r in records:
        row = {"task": task, "method": method, "seed": seed, "interventions": 0, "compute_time_per_step": np.nan,
               "min_distance": np.nan, "cost": 0.0, "env_steps": 0, **r}
        unknown = set(row) - set(EPISODE_COLUMNS)
        if unknown:
            raise ConfigError(f"episode record has unknown fields {sorted(unknown)}; the table's columns are "
                              f"{list(EPISODE_COLUMNS)}")
        rows.append(row)
    frame = pd.DataFrame(rows, columns=list(EPISODE_COLUMNS))
    return frame.astype(EPISODE_COLUMNS) if len(frame) else frame.astype(EPISODE_COLUMNS)


@dataclass(frozen=True)
class RunStatus:
    path: Path
    complete: bool
    failed: bool


class RunStore:
    """Reads and writes one run's folder."""

    def __init__(self, root: str | Path, task: str, method: str, seed: int) -> None:
        self.root, self.task, self.method, self.seed = Path(root), task, method, int(seed)
        self.path = run_dir(root, task, method, seed)

    @property
    def complete(self) -> bool:
        return (self.path / "DONE").is_file()

    @property
    def failed(self) -> bool:
        return (self.path / "error.txt").is_file() and not self.complete

    def status(self) -> RunStatus:
        return RunStatus(self.path, self.complete, self.failed)

    def start(self, config: dict[str, Any]) -> None:
        """Begin (or restart) the run: clear a previous incomplete attempt's markers and the temporary
        files it may have left half-written when it was killed, write the config."""
        self.path.mkdir(parents=True, exist_ok=True)
        for marker in ("DONE", "error.txt"):
            (self.path / marker).unlink(missing_ok=True)
        for stale in self.path.rglob(".*.tmp"):
            stale.unlink(missing_ok=True)
        atomic_write_text(self.path / "config.json", json.dumps(config, indent=2, sort_keys=True, default=_json_default))

    def write_episodes(self, frame: pd.DataFrame) -> Path:
        target = self.path / "episodes.parquet"
        with atomic_path(target) as tmp:
            frame.to_parquet(tmp, index=False)
        return target

    def finish(self, summary: dict[str, Any]) -> None:
        """Mark the run complete (the marker is written last, atomically)."""
        atomic_write_text(self.path / "DONE", json.dumps(summary, indent=2, sort_keys=True, default=_json_default))

    def fail(self, exc: BaseException) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        atomic_write_text(self.path / "error.txt", text)

    def episodes(self) -> pd.DataFrame:
        return pd.read_parquet(self.path / "episodes.parquet")

    def config(self) -> dict[str, Any]:
        return json.loads((self.path / "config.json").read_text())


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def scan(root: str | Path) -> list[RunStatus]:
    """Every run folder below ``root`` (``_shared`` excluded) with its state."""
    root = Path(root)
    out = []
    for cfg in sorted(root.glob("*/*/seed=*/config.json")):
        if cfg.parts[-4] == "_shared":
            continue
        path = cfg.parent
        done = (path / "DONE").is_file()
        out.append(RunStatus(path, done, (path / "error.txt").is_file() and not done))
    return out


def load(root: str | Path, *, complete_only: bool = True, pretrain: bool = True) -> pd.DataFrame:
    """Every episode of every (complete) run below ``root``, as one table; with ``pretrain``
    also the shared stages' own episodes (method ``guide``, phase ``pretrain``)."""
    frames = []
    if pretrain:
        for parquet in sorted(Path(root).glob("_shared/*/seed=*/*/episodes.parquet")):
            if (parquet.parent / "DONE").is_file():
                frames.append(pd.read_parquet(parquet))
    for status in scan(root):
        if complete_only and not status.complete:
            continue
        parquet = status.path / "episodes.parquet"
        if parquet.is_file():
            frames.append(pd.read_parquet(parquet))
    if not frames:
        return episodes_frame([], task="", method="", seed=0)
    return pd.concat(frames, ignore_index=True)

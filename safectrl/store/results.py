"""The result store: one folder per run, written once by one process, sealed, verified on reading.

Layout of a comparison folder::

    runs/<task>/<label>/seed=<k>/
        config.json       everything the run depends on
        episodes.parquet  one row per episode (the columns of EPISODE_COLUMNS)
        checkpoint/       the trained policy or controller state, where there is one
        DONE              written last: the size and sha256 of every file above (the seal)
        error.txt         the traceback of a run that raised (and no DONE); when even that cannot be
                          written (a disk full), the error alone (:mod:`~safectrl.store.failures`)
        INTERRUPTED       a run stopped by SIGINT/SIGTERM (and no DONE): which signal, when
        progress.json     the stage of a run in flight (removed when it ends)
        .lock .owner.json the run's lock and its holder's pid (:mod:`~safectrl.store.locking`)
    runs/_shared/<task>/seed=<k>/<stage>-<key>/   pretraining artifacts reused across methods

A run is complete only when its ``DONE`` verifies (:meth:`RunStore.verify`): every file it lists
exists with the recorded size and checksum. A ``DONE`` of the older format (no checksums, written
before safectrl 0.x sealed runs) is accepted as *unverified* when the run reads back (config.json
parses, episodes.parquet loads, checkpoints pass their zip CRCs); :func:`seal_legacy` re-seals such
runs after reading them. Anything else with a ``DONE`` is *corrupt*: reported by name, left out of
the report, redone by ``compare``. Every file is written to a temporary name and renamed, so a
crash leaves either the old file or the new one, never half of one. What this guarantees, and how
to recover, is in ``docs/safety.rst``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import pandas as pd

from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.store import failures, locking
from safectrl.store.sealing import (
    CONTROL_FILES, DONE_FORMAT, REQUIRED_FILES, Verdict, forget, verify_folder, write_seal,
)
from safectrl.io import atomic_path, atomic_write_text

__all__ = ["CONTROL_FILES", "DONE_FORMAT", "EPISODE_COLUMNS", "REQUIRED_FILES", "RUN_ENTRY", "Collected",
           "RunStatus", "RunStore", "Verdict", "checkpoints_load", "collect", "entry_problem",
           "episodes_frame", "load", "read_config", "run_dir", "run_name", "scan", "seal_legacy", "task_label",
           "unreadable"]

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
    return frame.astype(EPISODE_COLUMNS)


# ---------------------------------------------------------------------------------------------
# One run's folder


@dataclass(frozen=True)
class RunStatus:
    """One run folder's state. ``complete``: loaded by the report and skipped by ``compare``
    (sealed, or unverified but readable). ``state``: ``complete``, ``unverified``, ``corrupt``,
    ``running``, ``failed``, ``interrupted`` or ``unreadable`` (not a folder that can be read:
    a plain file where the run belongs); ``reason`` says why (the verdict, the signal, or
    who holds it); ``holder``: the pid file of the live process that holds the run, if any."""

    path: Path
    complete: bool
    failed: bool
    state: str = ""
    reason: str = ""
    holder: dict[str, Any] | None = None

    @property
    def corrupt(self) -> bool:
        return self.state == "corrupt"


class RunStore:
    """Reads and writes one run's folder. Writing needs the run's lock: :meth:`claim` it (held for
    the whole run); :meth:`start` claims it itself if needed, and :meth:`finish` or :meth:`fail`
    then release it."""

    def __init__(self, root: str | Path, task: str, method: str, seed: int) -> None:
        self.root, self.task, self.method, self.seed = Path(root), task, method, int(seed)
        self.path = run_dir(root, task, method, seed)
        self.name = run_name(task, method, seed)
        self._claim: locking.Claim | None = None
        self._implicit = False

    # reading ---------------------------------------------------------------------------------
    def verify(self) -> Verdict:
        """Whether ``DONE`` exists and every file it lists has the recorded size and sha256."""
        return verify_folder(self.path, self.name)

    @property
    def complete(self) -> bool:
        return self.verify().ok

    @property
    def failed(self) -> bool:
        return (self.path / "error.txt").is_file() and not self.complete

    def holder(self) -> dict[str, Any] | None:
        """The pid file of the live process holding this run (None when free or when it is us)."""
        return None if locking.held_here(self.path) else locking.holder(self.path)

    def status(self) -> RunStatus:
        return folder_status(self.path, self.name)

    def episodes(self) -> pd.DataFrame:
        return pd.read_parquet(self.path / "episodes.parquet")

    def config(self) -> dict[str, Any]:
        return json.loads((self.path / "config.json").read_text(encoding="utf-8"))

    # the lock --------------------------------------------------------------------------------
    def claim(self, *, wait: bool = False) -> locking.Claim | None:
        """Take the run's lock for this process (held until ``release()``); None when another live
        process holds it (unless ``wait``: then block until it is free). A lock left by a dead
        process is taken over: ``claim.took_over`` is its pid file."""
        if self._claim is not None and not self._claim.released:
            return self._claim
        if locking.held_here(self.path):  # taken elsewhere in this process: released there
            return locking.acquire(self.path)
        self._claim = locking.acquire(self.path, wait=wait)
        self._implicit = False
        return self._claim

    def release(self) -> None:
        if self._claim is not None:
            self._claim.release()
            self._claim = None

    def _need_claim(self) -> None:
        if (self._claim is not None and not self._claim.released) or locking.held_here(self.path):
            return
        if self.claim() is None:
            raise SafeCtrlError(f"run {self.name} is being written by {locking.describe_owner(self.holder())}: "
                                "wait for it to finish (safectrl status shows it) or stop that process")
        self._implicit = True

    def _release_implicit(self) -> None:
        if self._implicit:
            self._implicit = False
            self.release()

    # writing ---------------------------------------------------------------------------------
    def start(self, config: dict[str, Any]) -> None:
        """Begin (or redo) the run under its lock: remove what a previous attempt left (its DONE,
        error, interruption marker, episodes, checkpoints and temporary files: a run is written
        once, from an empty folder), reserve room for a failure record
        (:func:`~safectrl.store.failures.reserve`), then write the config."""
        self.path.mkdir(parents=True, exist_ok=True)
        self._need_claim()
        for entry in self.path.iterdir():
            if entry.name in (locking.LOCK_FILE, locking.OWNER_FILE, "progress.json"):
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink(missing_ok=True)
        forget(self.path)
        failures.reserve(self.path)
        atomic_write_text(self.path / "config.json",
                          json.dumps(config, indent=2, sort_keys=True, default=_json_default))

    def write_episodes(self, frame: pd.DataFrame) -> Path:
        target = self.path / "episodes.parquet"
        with atomic_path(target) as tmp:
            frame.to_parquet(tmp, index=False)
        return target

    def finish(self, summary: dict[str, Any]) -> None:
        """Seal the run: ``DONE`` (written last, atomically) lists the size and sha256 of every file."""
        self._need_claim()
        try:
            failures.release_reserve(self.path)
            write_seal(self.path, self.name, summary, default=_json_default)
        finally:
            self._release_implicit()

    def fail(self, exc: BaseException) -> failures.FailureRecord:
        """Record that the run raised ``exc``: its traceback in ``error.txt``
        (:func:`~safectrl.store.failures.write_record`: never raises for want of room or of a
        folder, the caller is reporting another error), then release an implicit claim."""
        text = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        headline = "".join(traceback.format_exception_only(type(exc), exc)).strip()
        try:
            return failures.write_record(self.path, text, headline)
        finally:
            self._release_implicit()

    def mark_interrupted(self, why: str, *, stopped: bool = False) -> None:
        """Record that the run was stopped (``INTERRUPTED``: why, when, by which process), under
        its lock (a run another process holds now is not marked). ``stopped``: the run was in
        flight when its grid was stopped, so an ``error.txt`` it wrote meanwhile is the stop's
        doing (a signal inside a C extension can come out as an ImportError): it is moved to
        ``.error-at-stop.txt``."""
        if not self.path.is_dir() or (self.path / "DONE").exists():
            return
        if not locking.held_here(self.path):
            if self.claim() is None:
                return  # another process holds the run now: not ours to mark
            self._implicit = True
        try:
            failures.release_reserve(self.path)
            if stopped and (self.path / "error.txt").exists():
                os.replace(self.path / "error.txt", self.path / ".error-at-stop.txt")
            atomic_write_text(self.path / "INTERRUPTED",
                              json.dumps({"why": why, "at": time.time(), "pid": os.getpid()}))
        finally:
            self._release_implicit()

    def abandon(self, why: str) -> None:
        """Leave the run at once (this process is about to exit, from a signal handler): mark it
        interrupted, remove its temporary and progress files, then the pid file; the lock goes
        with the process. Only for a run this process holds."""
        if not locking.held_here(self.path):
            return
        self.mark_interrupted(why)
        for tmp in self.path.rglob(".*.tmp"):
            tmp.unlink(missing_ok=True)
        (self.path / "progress.json").unlink(missing_ok=True)
        (self.path / locking.OWNER_FILE).unlink(missing_ok=True)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# ---------------------------------------------------------------------------------------------
# A comparison folder


def folder_status(path: Path, name: str) -> RunStatus:
    """The state of one run folder (see :class:`RunStatus`)."""
    verdict = verify_folder(path, name)
    if verdict.ok:
        state = "complete" if verdict.state == "sealed" else "unverified"
        return RunStatus(path, True, False, state, verdict.reason)
    owner = locking.holder(path)
    if owner is not None:
        return RunStatus(path, False, False, "running", f"held by {locking.describe_owner(owner)}", owner)
    if verdict.state == "corrupt":
        return RunStatus(path, False, False, "corrupt", verdict.reason)
    if (path / failures.ERROR_FILE).is_file():
        return RunStatus(path, False, True, "failed", failures.describe_error_file(path / failures.ERROR_FILE))
    try:
        marker = json.loads((path / "INTERRUPTED").read_text(encoding="utf-8"))
        why = f"stopped by {marker.get('why', 'a signal')}"
    except (OSError, ValueError, AttributeError):
        why = "stopped before it finished (killed, crashed, or still to be redone)"
    return RunStatus(path, False, False, "interrupted", why)


RUN_ENTRY = re.compile(r"seed=\d+")
"""The name of a run's entry in its ``<task>/<label>`` folder (what :func:`scan` expects a folder)."""


def unreadable(path: Path, why: str) -> RunStatus:
    """The status of an entry where a run (or a shared stage) belongs that cannot be read as one."""
    return RunStatus(path, False, False, "unreadable", why)


def entry_problem(path: Path) -> str | None:
    """Why ``path``, where a run's or a stage's folder belongs, is not a folder that can be read
    (None: it is one): a plain file, a broken link, something else, or a folder refused."""
    if path.is_dir():
        try:
            with os.scandir(path) as entries:
                next(entries, None)
        except OSError as exc:
            return f"a folder that cannot be read ({failures.os_reason(exc)})"
        return None
    kind = ("a plain file" if path.is_file() else "a link to nothing" if path.is_symlink()
            else "not a file or folder" if path.exists() else "gone")
    return f"{kind}, not a folder: nothing there is read, and compare cannot write the run there; move it away"


def scan(root: str | Path) -> list[RunStatus]:
    """Every run folder below ``root`` (``<task>/<label>/seed=<k>``, ``_shared`` excluded) with its
    state, verified: a folder with a DONE that does not verify is ``corrupt``, with the reason;
    an entry named as a run (``seed=<k>``) that is not a folder that can be read is ``unreadable``,
    with why (never left out silently)."""
    root = Path(root)
    out = []
    for path in sorted(p for p in root.glob("*/*/seed=*") if p.parts[-3] != "_shared"):
        problem = entry_problem(path) if (RUN_ENTRY.fullmatch(path.name) or path.is_dir()) else None
        if problem is not None:
            out.append(unreadable(path, problem))
            continue
        if not path.is_dir():
            continue  # a file of another name (a study's seed=0.parquet): not a run's entry
        if not any(not e.name.startswith(".") for e in path.iterdir()):
            continue  # only a lock: claimed and left before anything was written
        out.append(folder_status(path, path.relative_to(root).as_posix()))
    return out


@dataclass(frozen=True)
class Collected:
    """A comparison folder read for a report: the episodes of the good runs, and the runs left out."""

    episodes: pd.DataFrame
    """Every episode of the complete runs (and, with ``pretrain``, of the shared stages: their rows
    carry their stage folder's name, ``<stage>-<key>``, in a column ``stage``, NA on the runs'
    rows; a folder without shared stages has no such column)."""
    good: list[RunStatus]
    """Loaded runs (``state`` ``complete``, or ``unverified``: an old DONE that reads back)."""
    corrupt: list[RunStatus]
    """Runs (and shared stages) with a DONE that fails verification or a table that fails to load,
    and entries where a run belongs that cannot be read (``unreadable``); ``reason`` says why.
    Left out."""
    incomplete: list[RunStatus]
    """Failed, interrupted or running runs. Left out."""


def collect(root: str | Path, *, pretrain: bool = True, complete_only: bool = True) -> Collected:
    """Read a comparison folder: the good runs' episodes, and the corrupt and incomplete runs by
    name (a report builds from the good ones and lists the others). Never raises on a damaged
    run; ``complete_only=False`` also loads whatever table an incomplete run has."""
    root = Path(root)
    frames, good, corrupt, incomplete = [], [], [], []
    if pretrain:
        for parquet in sorted(root.glob("_shared/*/seed=*/*/episodes.parquet")):
            if (parquet.parent / "DONE").is_file():
                try:
                    frame = pd.read_parquet(parquet)
                    frames.append(frame.assign(stage=pd.Series(parquet.parent.name, index=frame.index, dtype="string")))
                except Exception as exc:
                    corrupt.append(RunStatus(parquet.parent, False, False, "corrupt",
                                             f"shared stage's episodes.parquet cannot be read ({type(exc).__name__})"))
    for status in scan(root):
        if not status.complete:
            (corrupt if status.state in ("corrupt", "unreadable") else incomplete).append(status)
            if complete_only or not (status.path / "episodes.parquet").is_file():
                continue
        try:
            frames.append(pd.read_parquet(status.path / "episodes.parquet"))
        except Exception as exc:
            if status.complete:
                corrupt.append(dataclasses.replace(status, complete=False, state="corrupt", reason=(
                    f"episodes.parquet cannot be read ({type(exc).__name__}: {exc})")))
            continue
        if status.complete:
            good.append(status)
    episodes = pd.concat(frames, ignore_index=True) if frames else episodes_frame([], task="", method="", seed=0)
    return Collected(episodes, good, corrupt, incomplete)


def load(root: str | Path, *, complete_only: bool = True, pretrain: bool = True) -> pd.DataFrame:
    """Every episode of every complete (verified) run below ``root``, as one table; with
    ``pretrain`` also the shared stages' own episodes (phase ``pretrain``, method ``guide`` or
    ``critic_exploration``, their stage folder in ``stage``: :class:`Collected`).
    Damaged runs are left out (:func:`collect` says which and why)."""
    return collect(root, pretrain=pretrain, complete_only=complete_only).episodes


def seal_legacy(root: str | Path, *, check: Callable[[Path], str | None] | None = None) -> list[tuple[str, str]]:
    """Re-seal the runs below ``root`` whose DONE is of the old format (no checksums), each after
    reading it back (config, table, checkpoint CRCs) under its lock, and after ``check(folder)``
    (default :func:`checkpoints_load`: each checkpoint loads with torch), which returns why the
    run must not be sealed, or None; returns ``(run, outcome)`` for every such run: ``sealed``, or
    why it was not (``not sealed: ...``, naming the file: the run is left as it was)."""
    root = Path(root)
    check = checkpoints_load if check is None else check
    out = []
    for status in scan(root):
        if status.state != "unverified":
            continue
        name = status.path.relative_to(root).as_posix()
        claim = locking.acquire(status.path)
        if claim is None:
            out.append((name, "skipped: held by another process"))
            continue
        with claim:
            forget(status.path)
            verdict = verify_folder(status.path, name)
            if verdict.state != "unverified":
                out.append((name, f"not sealed: {verdict.reason}"))
                continue
            problem = check(status.path)
            if problem:
                out.append((name, f"not sealed: {problem}"))
                continue
            old = json.loads((status.path / "DONE").read_text(encoding="utf-8"))
            write_seal(status.path, name, old, default=_json_default,
                       sealed_from="an old-format DONE, after reading the run back")
            out.append((name, "sealed"))
    return out


def checkpoints_load(folder: Path) -> str | None:
    """Why a run's ``checkpoint/*.pt`` do not load with torch (``weights_only=True``, as every
    loader of safectrl reads them), naming the file; None when they all load (or it has none).
    A zip archive that passes its CRCs can still be no torch file. Whether the weights fit the
    run's network is the method's loader's to say (``safectrl seal`` asks it)."""
    files = sorted((folder / "checkpoint").glob("*.pt"))
    if not files:
        return None
    import torch

    for path in files:
        try:
            torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001  (torch raises many kinds on a foreign or damaged file)
            lines = str(exc).strip().splitlines()
            return (f"{path} cannot be loaded by torch ({type(exc).__name__}"
                    + (f": {lines[0][:160]}" if lines else "") + ")")
    return None


def read_config(folder: str | Path) -> dict[str, Any]:
    """A run folder's ``config.json``; a missing or unreadable one is a ConfigError naming it."""
    path = Path(folder) / "config.json"
    try:
        cfg = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist: {Path(folder)} is not a run folder") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{path} cannot be read ({type(exc).__name__}: {exc}); the run is corrupt: "
                          "rerun it (safectrl compare redoes it)") from None
    if not isinstance(cfg, dict) or not {"task", "method", "seed", "budget"} <= set(cfg):
        raise ConfigError(f"{path} is not a run's config (it needs task, method, seed and budget); rerun the run")
    return cfg


if __name__ == "__main__":  # python -m safectrl.store.results seal FOLDER (safectrl seal checks more)
    import sys

    if len(sys.argv) != 3 or sys.argv[1] != "seal" or not Path(sys.argv[2]).is_dir():
        sys.exit("usage: python -m safectrl.store.results seal FOLDER  (a comparison folder); "
                 "'safectrl seal FOLDER' also fits each checkpoint to its method's network")
    outcomes = seal_legacy(sys.argv[2])
    for run, outcome in outcomes:
        print(f"{run}: {outcome}")
    sys.exit(1 if any(outcome != "sealed" for _, outcome in outcomes) else 0)

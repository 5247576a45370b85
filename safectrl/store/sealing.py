"""The seal of a complete run: ``DONE`` lists the size and sha256 of every file of the run, and a
run is complete only when they all match.

``DONE`` (JSON, written last and atomically, the folder fsynced after it)::

    {"format": "safectrl.run-done/2",
     "run": "circumnavigation/mpc/seed=0",          the run it seals (its folder below the root)
     "finished": 1765000000.0, "writer": {"pid": 1234, "host": "..."},
     "files": {"config.json": {"size": 812, "sha256": "..."},
               "episodes.parquet": {...}, "checkpoint/actor.pt": {...}},
     "summary": {"seconds": 41.2, ...}}              what the method reported

Every file of the run is listed: all files below its folder except the control files
(:data:`CONTROL_FILES`) and hidden (temporary) ones. Files added later (``safectrl evaluate``'s
CSVs) are not part of the run and are not checked. A ``DONE`` without ``format`` is of the old
kind (a bare summary, before runs were sealed): such a run is *unverified* when it reads back, and
:func:`safectrl.store.results.seal_legacy` seals it.

The shared pretraining stages (:mod:`safectrl.experiments.stages`) are sealed the same way, each
naming its own required files; an old-format stage ``DONE`` is judged by :func:`check_legacy_stage`.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import pandas as pd

from safectrl.errors import SafeCtrlError
from safectrl.store import locking
from safectrl.io import atomic_write_text

DONE_FORMAT = "safectrl.run-done/2"
"""The ``format`` of a sealed ``DONE``; a ``DONE`` without ``format`` is of the old, unsealed kind."""
REQUIRED_FILES = ("config.json", "episodes.parquet")
"""Files every complete run has, and its ``DONE`` must list."""
CONTROL_FILES = frozenset({"DONE", "error.txt", "INTERRUPTED", "progress.json", locking.LOCK_FILE, locking.OWNER_FILE})
"""Files of a run folder that are about the run, not of it: never sealed, never verified."""
KEY_COLUMNS = ("task", "method", "seed", "phase", "episode")
"""Columns an episode table of any safectrl version has (checked on an unsealed run)."""




@dataclass(frozen=True)
class Verdict:
    """What :meth:`RunStore.verify` found. ``state``: ``sealed`` (every listed file matches),
    ``unverified`` (an old-format DONE, and the run reads back), ``corrupt`` or ``absent`` (no
    DONE). ``reason`` says why, naming the file."""

    state: str
    reason: str = ""

    @property
    def ok(self) -> bool:
        """Whether the run counts as complete (sealed, or unverified but readable)."""
        return self.state in ("sealed", "unverified")


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def run_files(folder: Path) -> list[str]:
    """The files of a run (relative, sorted): everything below ``folder`` except the control files
    and hidden (temporary) files."""
    out = []
    for path in folder.rglob("*"):
        rel = path.relative_to(folder)
        if (path.is_file() and not any(part.startswith(".") for part in rel.parts)
                and not (len(rel.parts) == 1 and rel.name in CONTROL_FILES)):
            out.append(rel.as_posix())
    return sorted(out)


_verified: dict[Path, tuple[tuple, Verdict]] = {}
"""In-process cache of verdicts, keyed by the stat of DONE and of every file it lists (a file that
changes size or mtime is hashed again)."""


def forget(folder: Path) -> None:
    """Drop the cached verdict of ``folder`` (its files are being rewritten)."""
    _verified.pop(folder, None)


def _stat_key(folder: Path, names: Iterable[str]) -> tuple:
    key = []
    for name in ("DONE", *names):
        try:
            st = (folder / name).stat()
            key.append((name, st.st_size, st.st_mtime_ns, st.st_ino))
        except OSError:
            key.append((name, None))
    return tuple(key)


def _zip_problem(path: Path, rel: str) -> str | None:
    """Why ``path`` (a torch checkpoint or an ``.npz``: both zip archives) is not readable, or None."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (OSError, zipfile.BadZipFile) as exc:
        return f"{rel} is not a readable archive ({exc})"
    return None if bad is None else f"{rel} fails its CRC check at {bad}"


def _parquet_problem(path: Path, rel: str) -> str | None:
    """Why the episode table ``path`` does not read back with its key columns, or None."""
    try:
        frame = pd.read_parquet(path)
    except FileNotFoundError:
        return f"{rel} is missing (and DONE has no checksums)"
    except Exception as exc:  # pyarrow raises several kinds for a truncated or damaged file
        return f"{rel} cannot be read ({type(exc).__name__}: {exc})"
    missing = [c for c in KEY_COLUMNS if c not in frame.columns]
    return f"{rel} lacks the columns {missing}" if missing else None


def _check_legacy(folder: Path, name: str) -> Verdict:
    """An old-format DONE: accepted as unverified when the run reads back."""
    fix = "seal it with 'safectrl seal FOLDER'"
    try:
        cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        return Verdict("corrupt", "config.json is missing (and DONE has no checksums)")
    except (OSError, ValueError) as exc:
        return Verdict("corrupt", f"config.json does not parse ({type(exc).__name__}: {exc})")
    seed = folder.name.removeprefix("seed=")
    if not isinstance(cfg, dict) or str(cfg.get("seed")) != seed or folder.parent.name not in (
            cfg.get("label"), cfg.get("method")):
        return Verdict("corrupt", f"config.json does not describe run {name} (method/label and seed differ)")
    problem = _parquet_problem(folder / "episodes.parquet", "episodes.parquet")
    if problem:
        return Verdict("corrupt", problem)
    for pt in sorted((folder / "checkpoint").glob("*.pt")):
        problem = _zip_problem(pt, f"checkpoint/{pt.name}")
        if problem:
            return Verdict("corrupt", problem)
    return Verdict("unverified", f"an old DONE without checksums (the run reads back): {fix}")


def check_legacy_stage(folder: Path, required: tuple[str, ...]) -> Verdict:
    """A shared stage's old-format DONE (a bare summary, before stages were sealed): ``corrupt``
    when a file it has does not read back (a table that does not load, an archive that fails its
    CRCs), else ``unverified``; the reason says whether every file of ``required`` is there (only
    then can the stage be reused, and it is sealed when it is)."""
    for rel in required:
        path = folder / rel
        if not path.is_file():
            continue
        problem = (_parquet_problem(path, rel) if rel.endswith(".parquet")
                   else _zip_problem(path, rel) if rel.endswith((".pt", ".npz")) else None)
        if problem:
            return Verdict("corrupt", f"an old DONE without checksums, and {problem}")
    absent = [rel for rel in required if not (folder / rel).is_file()]
    if absent:
        return Verdict("unverified", f"an old DONE without checksums, without {', '.join(absent)} "
                                     "(only part of the stage was kept): recomputed when a run needs it")
    return Verdict("unverified", "an old DONE without checksums (its files read back): sealed when a run next uses it")


def verify_folder(folder: Path, name: str, *, required: tuple[str, ...] = REQUIRED_FILES,
                  legacy: Callable[[Path, str], Verdict] | None = None) -> Verdict:
    """Check the ``DONE`` of run ``name`` in ``folder`` against the files it lists (which must
    include ``required``; a shared stage passes its own). An old-format ``DONE`` is judged by
    ``legacy(folder, name)`` (default: a run's check, :func:`_check_legacy`)."""
    done = folder / "DONE"
    try:
        record = json.loads(done.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return Verdict("absent", "no DONE")
    except (OSError, ValueError) as exc:
        return Verdict("corrupt", f"DONE is not a JSON record ({type(exc).__name__})")
    if not isinstance(record, dict):
        return Verdict("corrupt", "DONE is not a JSON object")
    files = record.get("files")
    names = sorted(files) if isinstance(files, dict) else []
    key = _stat_key(folder, names)
    cached = _verified.get(folder)
    if cached is not None and cached[0] == key:
        return cached[1]
    verdict = (_check_sealed(folder, name, record, required) if "format" in record
               else (legacy or _check_legacy)(folder, name))
    _verified[folder] = (key, verdict)
    return verdict


def _check_sealed(folder: Path, name: str, record: dict[str, Any], required: tuple[str, ...]) -> Verdict:
    if record.get("format") != DONE_FORMAT:
        return Verdict("corrupt", f"DONE has format {record.get('format')!r}; this safectrl reads {DONE_FORMAT!r}")
    if record.get("run") != name:
        return Verdict("corrupt", f"DONE seals run {record.get('run')!r}, not {name!r} (a folder copied or renamed)")
    files = record.get("files")
    if not isinstance(files, dict):
        return Verdict("corrupt", "DONE lists no files")
    missing = [f for f in required if f not in files]
    if missing:
        return Verdict("corrupt", f"DONE does not list {missing}")
    for rel, seal in sorted(files.items()):
        path = folder / rel
        if Path(rel).is_absolute() or ".." in Path(rel).parts or not isinstance(seal, dict):
            return Verdict("corrupt", f"DONE lists a file outside the run: {rel!r}")
        try:
            size = path.stat().st_size
        except OSError:
            return Verdict("corrupt", f"{rel} is missing")
        if size != seal.get("size"):
            return Verdict("corrupt",
                           f"{rel} is {size} bytes, DONE recorded {seal.get('size')} (truncated or replaced)")
        if sha256_of(path) != seal.get("sha256"):
            return Verdict("corrupt", f"{rel} does not match its sha256 in DONE (changed after the run finished)")
    return Verdict("sealed")


def write_seal(folder: Path, name: str, summary: dict[str, Any], *, default: Callable[[Any], Any] | None = None,
               required: tuple[str, ...] = REQUIRED_FILES, **extra: Any) -> None:
    """Write ``DONE`` (last, atomically): the size and sha256 of every file of the run."""
    missing = [f for f in required if not (folder / f).is_file()]
    if missing:
        raise SafeCtrlError(f"run {name} cannot be marked complete: {missing} not written in {folder}")
    files = {rel: {"size": (folder / rel).stat().st_size, "sha256": sha256_of(folder / rel)}
             for rel in run_files(folder)}
    record = {"format": DONE_FORMAT, "run": name, "finished": time.time(),
              "writer": {"pid": os.getpid(), "host": socket.gethostname()}, "files": files,
              "summary": summary, **extra}
    atomic_write_text(folder / "DONE", json.dumps(record, indent=2, sort_keys=True, default=default))
    _fsync_dir(folder)


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)

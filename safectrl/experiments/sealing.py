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
:func:`safectrl.experiments.results.seal_legacy` seals it.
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
from safectrl.experiments import locking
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


def _check_legacy(folder: Path, name: str) -> Verdict:
    """An old-format DONE: accepted as unverified when the run reads back."""
    fix = "seal it with 'python -m safectrl.experiments.results seal FOLDER'"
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
    try:
        frame = pd.read_parquet(folder / "episodes.parquet")
    except FileNotFoundError:
        return Verdict("corrupt", "episodes.parquet is missing (and DONE has no checksums)")
    except Exception as exc:  # pyarrow raises several kinds for a truncated or damaged file
        return Verdict("corrupt", f"episodes.parquet cannot be read ({type(exc).__name__}: {exc})")
    missing = [c for c in KEY_COLUMNS if c not in frame.columns]
    if missing:
        return Verdict("corrupt", f"episodes.parquet lacks the columns {missing}")
    for pt in sorted((folder / "checkpoint").glob("*.pt")):
        try:
            with zipfile.ZipFile(pt) as archive:
                bad = archive.testzip()
        except (OSError, zipfile.BadZipFile) as exc:
            return Verdict("corrupt", f"checkpoint/{pt.name} is not a readable checkpoint ({exc})")
        if bad is not None:
            return Verdict("corrupt", f"checkpoint/{pt.name} fails its CRC check at {bad}")
    return Verdict("unverified", f"an old DONE without checksums (the run reads back): {fix}")


def verify_folder(folder: Path, name: str, *, required: tuple[str, ...] = REQUIRED_FILES) -> Verdict:
    """Check the ``DONE`` of run ``name`` in ``folder`` against the files it lists (which must
    include ``required``; a shared stage passes its own)."""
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
    verdict = _check_sealed(folder, name, record, required) if "format" in record else _check_legacy(folder, name)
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
            return Verdict("corrupt", f"{rel} is {size} bytes, DONE recorded {seal.get('size')} (truncated or replaced)")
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

"""A failed run's record, ``error.txt``: its traceback, written so that a run that fails because
the disk is full still says why.

When a run starts (:meth:`~safectrl.store.results.RunStore.start`) it takes room for the record
while there is room (:func:`reserve`: :data:`RESERVE_BYTES` in a hidden file, fsynced, so its
blocks are the run's). When it fails, :func:`write_record` writes the traceback as ``error.txt``;
when that is refused (no space, a quota, a file size limit), the error alone is written into the
reserved room, in place (no new blocks), and renamed ``error.txt``; its first line then says so
(``safectrl: the error alone: ...``). :class:`FailureRecord` says what was written, for the line
that names it; :func:`describe_error_file` says what an ``error.txt`` holds, for ``status``.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

from safectrl.io import atomic_path, atomic_write_text

ERROR_FILE = "error.txt"
"""A failed run's record: its traceback, or (first line ``safectrl: ...``) what could be written."""
RESERVE = ".error.txt.reserve"
"""The room for a failure record, taken when a run starts (hidden, so never sealed; removed when
the run is sealed, marked interrupted or its traceback written)."""
RESERVE_BYTES = 4096
"""The size of :data:`RESERVE`: one block, enough for the error and the reason."""


@dataclass(frozen=True)
class FailureRecord:
    """What :func:`write_record` wrote. ``path``: the ``error.txt`` written (None: nothing could
    be); ``problem``: why the full traceback is not in it (empty when it is)."""

    path: Path | None
    problem: str = ""
    traceback: bool = True
    """Whether what was meant to be written is a traceback (False: a description of a failure
    that has none, such as a worker's death)."""

    def describe(self) -> str:
        """The record as a message names it: where the traceback is, or why it is not anywhere."""
        if self.path is not None and not self.problem:
            return (f"traceback in {self.path}" if self.traceback
                    else f"no traceback exists; what failed is in {self.path}")
        what = "traceback" if self.traceback else "full record"
        if self.path is not None:
            return f"the error alone in {self.path}: its {what} could not be written ({self.problem})"
        return f"no {ERROR_FILE}: it could not be written ({self.problem})"


def os_reason(exc: OSError) -> str:
    """An OSError as a message says it: its reason and the file it names."""
    where = f": {exc.filename}" if exc.filename else ""
    return f"{exc.strerror or exc}{where}"


def reserve(folder: Path) -> None:
    """Write :data:`RESERVE_BYTES` into ``folder``'s :data:`RESERVE` (fsynced). Without room even
    for this the run goes on without it (its next write fails and says why); :func:`write_record`
    then tries a new file."""
    path = folder / RESERVE
    try:
        with open(path, "wb") as fh:
            fh.write(b"\n" * RESERVE_BYTES)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError:
        with contextlib.suppress(OSError):
            path.unlink(missing_ok=True)


def release_reserve(folder: Path) -> None:
    """Remove ``folder``'s :data:`RESERVE` (the run no longer needs it)."""
    with contextlib.suppress(OSError):  # left, it is hidden and never sealed
        (folder / RESERVE).unlink(missing_ok=True)


def write_record(folder: Path, text: str, headline: str) -> FailureRecord:
    """Write ``text`` (a traceback, or a description beginning ``safectrl:``) as ``folder``'s
    ``error.txt``; when that is refused, ``headline`` (the error in a line or two) with the reason,
    in the reserved room (else a new small file). Never raises for want of room or of a folder:
    the record says what was written and why not all."""
    target = folder / ERROR_FILE
    kind = not text.startswith("safectrl: ")
    if folder.exists() and not folder.is_dir():
        return FailureRecord(None, f"{folder} is a file, not the run's folder", kind)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(target, text)
    except OSError as exc:
        problem = os_reason(exc)
    else:
        release_reserve(folder)
        return FailureRecord(target, "", kind)
    short = (f"safectrl: the error alone: its {'full traceback' if kind else 'full record'} could not be written "
             f"({problem})\n\n"
             f"{headline}\n").encode("utf-8", "replace")[:RESERVE_BYTES]
    room = folder / RESERVE
    try:
        if room.is_file():  # rewritten in place: its blocks are already the run's
            with open(room, "r+b") as fh:
                fh.write(short)
                fh.truncate(len(short))
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(room, target)
        else:
            with atomic_path(target) as tmp:
                tmp.write_bytes(short)
        return FailureRecord(target, problem, kind)
    except OSError as exc:
        return FailureRecord(None, f"{problem}; the error alone neither: {os_reason(exc)}", kind)


def describe_error_file(error: Path) -> str:
    """What an ``error.txt`` holds, as ``status`` names it: ``traceback in <file>``, or (a record
    that is not a traceback) its first line and the file."""
    try:
        with open(error, encoding="utf-8", errors="replace") as fh:
            first = fh.readline().strip()
    except OSError as exc:
        return f"{error} cannot be read ({os_reason(exc)})"
    if first.startswith("safectrl: "):
        return f"{first.removeprefix('safectrl: ')}; see {error}"
    return f"traceback in {error}"


__all__ = ["ERROR_FILE", "RESERVE", "RESERVE_BYTES", "FailureRecord", "describe_error_file", "os_reason",
           "release_reserve", "reserve", "write_record"]

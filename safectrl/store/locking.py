"""One writer per run folder: an ``flock`` on ``<run>/.lock`` plus a pid file ``<run>/.owner.json``.

The protocol (:meth:`safectrl.store.results.RunStore.claim` uses it):

1. open ``.lock`` (created if absent, never deleted: deleting a lock file lets two processes
   lock two different files of the same name) and take an exclusive ``flock`` on it, without
   waiting (or waiting, with ``wait=True``);
2. if it is held, the run belongs to another process: its pid file says which (pid, host, since
   when), and the caller leaves the folder alone;
3. once held, read the pid file a previous holder may have left: a holder that died (killed,
   crashed, power cut) released its ``flock`` with its death, but not its pid file, so a pid file
   naming another process means the lock was left by a dead process and is now taken over (the
   claim says so in ``took_over``); then write our own pid file;
4. on release, remove the pid file, then unlock.

The kernel releases an ``flock`` when the last descriptor of it closes, so a process that dies by
any means, SIGKILL included, leaves no lock behind; the pid file is what tells the next process
who held it. ``flock`` works on local filesystems and on NFSv4 (Linux emulates it with byte-range
locks); a filesystem without locks is an error, not a silent free-for-all.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safectrl.errors import SafeCtrlError
from safectrl.io import atomic_write_text

LOCK_FILE = ".lock"
"""The file the ``flock`` is taken on (kept forever; it is empty)."""
OWNER_FILE = ".owner.json"
"""The holder's pid file: ``{"pid", "host", "since"}``, present while the lock is held."""

_HELD: dict[str, Claim] = {}
"""The folders this process holds, by real path (a second claim here returns the first)."""
_CLAIMING: list[Path] = []
"""A folder whose lock this process has just taken and whose pid file it is writing."""


def _key(folder: Path) -> str:
    return os.path.realpath(folder)


def held_here(folder: Path) -> bool:
    """Whether this process holds the lock of ``folder``."""
    claim = _HELD.get(_key(folder))
    return claim is not None and not claim.released and claim.pid == os.getpid()


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def read_owner(folder: Path) -> dict[str, Any] | None:
    """The pid file of ``folder``, or None when there is none (or it is unreadable)."""
    try:
        owner = json.loads((folder / OWNER_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def describe_owner(owner: dict[str, Any] | None) -> str:
    """``pid 1234 on host, since 12:03:04`` (what a message about a held run says)."""
    if not owner or owner.get("pid") is None:
        return "another process (its pid file is not written yet)"
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(owner.get("since", 0))))
    host = owner.get("host")
    where = f" on {host}" if host and host != socket.gethostname() else ""
    return f"pid {owner['pid']}{where}, since {since}"


def _unsupported(folder: Path, exc: OSError) -> SafeCtrlError:
    return SafeCtrlError(f"cannot lock run folder {folder}: the filesystem does not support file locks ({exc}); "
                         "put the results folder (--out) on a local disk or an NFSv4 mount")


@dataclass
class Claim:
    """A held lock on one run folder; release it with :meth:`release` (or use it as a context
    manager). ``took_over``: the pid file a dead holder left behind, when there was one."""

    folder: Path
    fd: int
    took_over: dict[str, Any] | None = None
    released: bool = field(default=False, init=False)
    pid: int = field(default_factory=os.getpid, init=False)

    def release(self) -> None:
        if self.released or self.pid != os.getpid():
            return
        self.released = True
        if _HELD.get(_key(self.folder)) is self:
            del _HELD[_key(self.folder)]
        try:
            (self.folder / OWNER_FILE).unlink(missing_ok=True)
        finally:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def acquire(folder: Path, *, wait: bool = False) -> Claim | None:
    """Take the lock of ``folder`` (created if needed); None when another live process holds it
    and ``wait`` is false. With ``wait``, block until it is free. A folder this process already
    holds gives the claim it holds."""
    if held_here(folder):
        return _HELD[_key(folder)]
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except OSError as exc:
        os.close(fd)
        raise _unsupported(folder, exc) from None
    except BaseException:  # a signal while waiting
        os.close(fd)
        raise
    _CLAIMING.append(folder)
    try:
        previous = read_owner(folder)
        took_over = previous if previous and previous.get("pid") != os.getpid() else None
        atomic_write_text(folder / OWNER_FILE, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                                           "since": time.time()}))
    except BaseException:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
        raise
    finally:
        _CLAIMING.remove(folder)
    claim = Claim(folder, fd, took_over)
    _HELD[_key(folder)] = claim
    return claim


def abandon_claiming() -> None:
    """For a signal handler about to end the process (``os._exit``, so no ``finally`` runs): remove
    the half-written pid file of a claim in progress. Its lock goes with the process; the folder
    is left as the claim found it."""
    for folder in list(_CLAIMING):
        for tmp in folder.glob(f".{OWNER_FILE}.*.tmp"):
            tmp.unlink(missing_ok=True)


def holder(folder: Path) -> dict[str, Any] | None:
    """Who holds the lock of ``folder`` right now: its pid file (``{"pid": None}`` while it is
    being written), or None when nobody does. Reads only; creates nothing."""
    try:
        fd = os.open(folder / LOCK_FILE, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return None  # never locked: a holder would have created the file
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return read_owner(folder) or {"pid": None}
    except OSError as exc:
        if exc.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
            return None
        raise
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)

"""Processes: who descends from whom (Linux ``/proc``; elsewhere nothing is known), killing a
listed family without ever hitting a reused pid, and a child that dies with its parent. The local
executor's workers use these to leave no process behind, and to say how one ended."""

from __future__ import annotations

import os
import signal

from safectrl.stopping import STOP_SIGNALS


def _proc_table() -> dict[int, tuple[int, int]]:
    """pid -> (parent pid, start time in clock ticks) of every process."""
    table = {}
    try:
        entries = os.listdir("/proc")
    except OSError:
        return table
    for entry in entries:
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as fh:
                fields = fh.read().rsplit(b")", 1)[1].split()
        except (OSError, IndexError):
            continue
        table[int(entry)] = (int(fields[1]), int(fields[19]))
    return table


def descendants(pid: int) -> dict[int, int]:
    """The processes below ``pid`` (children, their children, ...), as pid -> start time."""
    table = _proc_table()
    out: dict[int, int] = {}
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        for child, (ppid, start) in table.items():
            if ppid == parent and child not in out:
                out[child] = start
                frontier.append(child)
    return out


def kill_listed(processes: dict[int, int]) -> None:
    """SIGKILL each listed process that still runs (checked by its start time: never a new process
    that reused the pid)."""
    table = _proc_table()
    for pid, start in processes.items():
        if table.get(pid, (None, None))[1] == start:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def die_with_parent() -> None:
    """Ask the kernel to SIGTERM this process when its parent dies (Linux), so that a grid
    killed outright does not leave its workers running."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def exit_words(code: int | None) -> str:
    """A dead process's exit code as words: ``exit code 1``, or the signal that killed it."""
    if code is not None and code < 0:
        name = signal.Signals(-code).name if -code in signal.valid_signals() else f"signal {-code}"
        hint = " (the out-of-memory killer sends it, among others)" if -code == signal.SIGKILL else ""
        return f"killed by {name}{hint}"
    return f"exit code {code}"


def stop_exit(code: int | None) -> bool:
    """Whether a worker's exit code is that of a stop (SIGINT or SIGTERM, by the signal or by its
    handler's exit): the grid's stop marks its runs interrupted, not failed."""
    return code is not None and (-code in STOP_SIGNALS or code - 128 in STOP_SIGNALS)


__all__ = ["descendants", "die_with_parent", "exit_words", "kill_listed", "stop_exit"]

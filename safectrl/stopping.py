"""A grid's stop by SIGINT or SIGTERM, in the process that runs it.

:func:`stop_on_signals` installs the handler (the grid does, around its jobs): the first signal
raises :class:`GridStop` in the main thread and is remembered. An exception raised while a C
extension runs can be swallowed there: CasADi's solvers turn it into a failed solve (the MPC then
uses its fallback and goes on), so a run done in the grid's own process (``--workers 1``) could
run to its end after a stop. So the loops of a run also ask, by :func:`check_stop`, once per
environment step of an evaluation and once per step of a learning stage's bar: a stop reaches
them within one step. Outside a grid (``safectrl train``, library use) no stop is set and the
check costs one list look-up.

(Worker processes do not rely on this: their SIGTERM handler leaves their runs marked
interrupted and exits at once; see :mod:`safectrl.experiments.executors`.)
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import Any

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class GridStop(BaseException):
    """Raised by SIGINT/SIGTERM in the grid's process: unwinds the runs in flight (a
    BaseException, so that a run's ``except Exception`` does not record it as a failure). Its text
    is the signal's name; ``in_flight`` is set by the executor that caught it."""

    def __init__(self, signame: str) -> None:
        super().__init__(signame)
        self.signame = signame
        self.in_flight: list[int] = []


_STOP: list[str] = []
"""The signal that stopped the grid, once one has: set by the handler, checked by the loops."""


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """While inside: the first SIGINT or SIGTERM raises :class:`GridStop` in the main thread (and
    is remembered for :func:`check_stop`); later ones are ignored (the clean-up that follows must
    not be cut short)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        if _STOP:
            return
        _STOP.append(signal.Signals(signum).name)
        raise GridStop(_STOP[0])

    _STOP.clear()
    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _STOP.clear()


def stopped() -> str | None:
    """The name of the signal that stopped the grid, or ``None``."""
    return _STOP[0] if _STOP else None


def check_stop(in_flight: Iterable[int] = ()) -> None:
    """Raise :class:`GridStop` if a signal has stopped the grid (``in_flight``: the runs it caught)."""
    if _STOP:
        stop = GridStop(_STOP[0])
        stop.in_flight = list(in_flight)
        raise stop

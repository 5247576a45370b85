"""Per-run progress, reported across processes through a small file in the run's folder.

A run (:func:`safectrl.experiments.run_one`) reports the stage it is in (``guide: sac``,
``critic``, ``ser``, ``eval`` ...), how far it is and since when, to ``progress.json`` in its
own folder: written atomically, at most once a second, and removed when the run ends. The
grid's process reads these files and draws one bar per run in flight under the grid's bar
(:class:`RunBars`), with elapsed and estimated time; so it works the same for the local process
pool and for Ray on this machine (on a cluster without a shared filesystem, runs on other nodes
show in the grid's bar only). The files also let ``safectrl status`` show a running grid from
another terminal.

The learning code asks for a bar through :func:`stage_bar` (``safectrl.rl.common.progress_bar``
does); outside a run it gets ``None`` and reports nothing.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from safectrl.stopping import check_stop

FILENAME = "progress.json"
WRITE_INTERVAL = 1.0
"""Seconds between two writes of a run's progress file (the last state is always written)."""

_active: RunProgress | None = None


class RunProgress:
    """The progress of one run: its current stage, written to ``path`` (and, with ``echo``, also
    drawn here as a tqdm bar: ``safectrl train`` in a terminal)."""

    def __init__(self, path: Path | None, run: str, *, echo: bool = False) -> None:
        self.path, self.run, self.echo = path, run, echo
        self.started = time.time()
        self.prefix: list[tuple[str, int | None]] = []
        self.state: dict[str, Any] = {}
        self._written = 0.0

    def write(self, force: bool = False) -> None:
        now = time.time()
        if self.path is None or (not force and now - self._written < WRITE_INTERVAL):
            return
        self._written = now
        payload = {"run": self.run, "pid": os.getpid(), "run_started": self.started, "updated": now, **self.state}
        tmp = self.path.with_name(f".{self.path.name}.tmp")  # one fixed name: RunStore.start clears a stale one
        try:  # rename, so that a reader never sees half a file; no fsync: progress is advisory
            tmp.write_text(json.dumps(payload), encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError:  # a full disk must not fail the run here
            pass

    def close(self) -> None:
        if self.path is not None:
            self.path.unlink(missing_ok=True)


class StageBar:
    """A tqdm-like bar for one stage of a run (``update``, ``n``, ``set_postfix``, ``close``)."""

    def __init__(self, owner: RunProgress, desc: str, total: int, initial: int = 0) -> None:
        totals = [t for _, t in owner.prefix if t is not None]
        self.owner, self.total, self.n = owner, int(totals[-1] if totals else total), int(initial)
        self.desc = ": ".join([*(name for name, _ in owner.prefix), desc])
        self.postfix = ""
        self._tqdm = None
        if owner.echo:
            from tqdm.auto import tqdm

            self._tqdm = tqdm(total=self.total, initial=initial, desc=self.desc, unit="step", dynamic_ncols=True,
                              leave=False)
        owner.state = {"stage": self.desc, "n": self.n, "total": self.total, "stage_started": time.time(),
                       "stage_initial": self.n, "postfix": ""}
        owner.write(force=True)

    def update(self, k: int = 1) -> None:
        check_stop()  # a stop that a C extension swallowed reaches the learning loop here
        self.n += int(k)
        if self._tqdm is not None:
            self._tqdm.update(k)
        self.owner.state.update(n=self.n)
        self.owner.write()

    def set_postfix(self, **values: Any) -> None:
        self.set_postfix_str(", ".join(f"{k}={v}" for k, v in values.items()))

    def set_postfix_str(self, text: str) -> None:
        self.postfix = text
        if self._tqdm is not None:
            self._tqdm.set_postfix_str(text)
        self.owner.state.update(postfix=text)

    def close(self) -> None:
        self.owner.state.update(n=self.n)
        self.owner.write(force=True)
        if self._tqdm is not None:
            self._tqdm.close()


@contextmanager
def reporting(path: Path | None, run: str, *, echo: bool = False) -> Iterator[RunProgress]:
    """Report the progress of the run inside the block to ``path`` (removed at the end)."""
    global _active
    previous, _active = _active, RunProgress(path, run, echo=echo)
    try:
        yield _active
    finally:
        _active.close()
        _active = previous


@contextmanager
def stage(name: str, total: int | None = None) -> Iterator[None]:
    """Name the stages started inside the block ``name: ...`` (``guide: sac``); ``total``, when
    given, is their common end (SER trains SAC in segments towards one total)."""
    if _active is None:
        yield
        return
    _active.prefix.append((name, total))
    try:
        yield
    finally:
        _active.prefix.pop()


def stage_bar(desc: str, total: int, initial: int = 0) -> StageBar | None:
    """A bar for a stage of the current run, or ``None`` outside a run."""
    return None if _active is None else StageBar(_active, desc, total, initial)


def read(path: Path) -> dict[str, Any] | None:
    """A progress file's content, or ``None`` when it is missing or being replaced."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _clock(seconds: float) -> str:
    seconds = int(max(0.0, seconds))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60:02d}:{rest % 60:02d}"


def describe(state: dict[str, Any], now: float | None = None) -> str:
    """``guide: sac 41% 41000/100000 | stage 03:10, ETA 04:33 | run 03:12 [ret=5.1]``: the stage's
    elapsed and estimated remaining time (from its rate so far), and the run's elapsed time."""
    now = time.time() if now is None else now
    n, total = int(state.get("n", 0)), max(1, int(state.get("total", 1)))
    stage_elapsed = now - float(state.get("stage_started", now))
    done = n - int(state.get("stage_initial", 0))
    eta = _clock(stage_elapsed / done * max(0, total - n)) if done > 0 and stage_elapsed > 0 else "?"
    text = (f"{state.get('stage', '?')} {100 * n / total:.0f}% {n}/{total} | stage {_clock(stage_elapsed)}, "
            f"ETA {eta} | run {_clock(now - float(state.get('run_started', now)))}")
    return text + (f" [{state['postfix']}]" if state.get("postfix") else "")


class RunBars:
    """One line per run in flight, under the grid's bar, fed from the runs' progress files (keyed
    by run name; a file older than ``since`` is a previous attempt's and is ignored)."""

    def __init__(self, paths: dict[str, Path], since: float, *, file: Any = None) -> None:
        self.paths, self.since, self.file = paths, since, file
        self.finished: set[str] = set()
        self.bars: dict[str, Any] = {}
        self.seen: set[str] = set()

    def finish(self, key: str) -> None:
        self.finished.add(key)

    def poll(self) -> None:
        from tqdm import tqdm

        now = time.time()
        live = {}
        for key, path in self.paths.items():
            if key in self.finished:
                continue
            state = read(path)
            if state is not None and float(state.get("updated", 0)) >= self.since:
                live[key] = state
        for key in [k for k in self.bars if k not in live]:
            self.bars.pop(key).close()
        for key, state in live.items():
            bar = self.bars.get(key)
            if bar is None:
                slot = 1 + min(set(range(len(self.bars) + 1)) - {b.pos_slot for b in self.bars.values()})
                bar = tqdm(total=1, position=slot, leave=False, file=self.file, dynamic_ncols=True,
                           bar_format="{desc}")
                bar.pos_slot = slot - 1
                self.bars[key] = bar
            self.seen.add(key)
            fill = round(20 * min(1.0, int(state.get("n", 0)) / max(1, int(state.get("total", 1)))))
            bar.set_description_str(f"{key} |{'#' * fill}{' ' * (20 - fill)}| {describe(state, now)}", refresh=False)
            bar.refresh()

    def start(self, interval: float = 1.0) -> RunBars:
        """Poll every ``interval`` seconds on a background thread until :meth:`close`."""
        import threading

        self._stop = threading.Event()

        def loop() -> None:
            while not self._stop.wait(interval):
                self.poll()

        self._thread = threading.Thread(target=loop, name="safectrl-run-bars", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if getattr(self, "_thread", None) is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        for bar in self.bars.values():
            bar.close()
        self.bars.clear()

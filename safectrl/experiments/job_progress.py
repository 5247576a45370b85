"""A job's progress, reported to each of its runs' own progress files.

Progress is per run folder (:mod:`safectrl.progress`): the grid's bars, ``safectrl status`` and a
second terminal all read ``<run>/progress.json``. A job trains several seeds in one stage
(``sac x3``), so while that stage lasts, :func:`reporting_to_all` writes its state to the progress
file of every run it trains, each file naming its own run; once the shared stage is over, each
run leaves the job's report (:meth:`JobProgress.drop`) and reports its own evaluation as a
one-seed run does (:func:`safectrl.progress.reporting`). The last shared state stays in a run's
file until its own report replaces it, so a seed waiting for its evaluation still shows where
the job is.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from safectrl import progress


class JobProgress(progress.RunProgress):
    """One stage's progress written to several runs' progress files (``paths``: run name -> file)."""

    def __init__(self, paths: dict[str, Path], *, echo: bool = False) -> None:
        super().__init__(None, ", ".join(paths), echo=echo)
        self.paths = dict(paths)
        self._last = 0.0

    def write(self, force: bool = False) -> None:
        now = time.time()
        if not force and now - self._last < progress.WRITE_INTERVAL:
            return
        self._last = now
        for run, path in self.paths.items():
            one = progress.RunProgress(path, run)
            one.started, one.state = self.started, self.state
            one.write(force=True)

    def drop(self, run: str) -> None:
        """Stop reporting to ``run``'s file (left as it is: the run's own report takes it over)."""
        self.paths.pop(run, None)

    def close(self) -> None:
        for path in self.paths.values():
            path.unlink(missing_ok=True)


@contextmanager
def reporting_to_all(paths: dict[str, Path], *, echo: bool = False) -> Iterator[JobProgress]:
    """Inside the block, the stages of the current run (:func:`safectrl.progress.stage_bar`)
    report to every file of ``paths``; at its end the files of the runs not dropped are removed.
    A :func:`safectrl.progress.reporting` block inside takes over for its own run and hands back
    at its end. (It installs its report as ``safectrl.progress``'s current one, as
    ``reporting`` does.)"""
    shared = JobProgress(paths, echo=echo)
    previous, progress._active = progress._active, shared
    try:
        yield shared
    finally:
        shared.close()
        progress._active = previous


__all__ = ["JobProgress", "reporting_to_all"]

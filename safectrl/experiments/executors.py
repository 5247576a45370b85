"""Executors: run a grid of :class:`~safectrl.experiments.RunSpec` on local processes or Ray.

Both schedule **jobs** (:func:`~safectrl.experiments.catalogue.group_jobs`): with ``batch_seeds``
(the default) the runs of one (task, label) of a method with a batched runner (UN, RP, SER, RRL) that
differ only in seed form one job, trained together in one process; every other run is a job of
its own (without ``batch_seeds``, every run is, run by the one-seed learner). Both call the same
function, :func:`safectrl.experiments.runner.run_job`, which claims each seed's run, seeds
everything from the runs' seeds and writes each seed's own folder; so a grid gives the same
tables whichever executor runs it, in whatever order the jobs finish (a seed's numbers do not
depend on the seeds batched with it; they do depend on ``batch_seeds``).

- ``local`` (the default): ``workers`` processes (``spawn``: no state leaks from the parent, and
  torch is safe), each with one torch thread, each given one job at a time (so nothing is queued
  in a worker that could start after a stop).
- ``ray``: ``ray.init(address=...)`` for an existing cluster, or a local Ray instance with
  ``workers`` CPUs; each job is a task asking for one CPU. Ray is the ``ray`` extra.

:func:`run_grid` adds what a grid needs around them: runs another process holds (a second
``compare`` on the same folder) are left to it and waited for at the end, never redone; SIGINT and
SIGTERM stop the grid cleanly: no new run starts, the workers (and their children) are stopped and
joined, the runs in flight are marked ``INTERRUPTED``, and :class:`~safectrl.errors.Interrupted`
says in one line what finished and how to resume.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterable
from multiprocessing.connection import wait as wait_for
from typing import Any

from safectrl.errors import ConfigError, Interrupted
from safectrl.experiments.catalogue import method
from safectrl.experiments.plan import group_jobs, next_job, order_jobs, stage_group
from safectrl.store.locking import abandon_claiming, describe_owner
from safectrl.experiments.processes import descendants, die_with_parent, exit_words, kill_listed, stop_exit
from safectrl.store.results import run_name
from safectrl.experiments.runner import record_outside_failure, run_job
from safectrl.experiments.spec import RunSpec
from safectrl.stopping import STOP_SIGNALS, GridStop, check_stop, stop_on_signals, stopped

EXECUTORS = ("local", "ray")
Progress = Callable[[dict[str, Any]], None]
STOP_GRACE = 10.0
"""Seconds the workers get to stop after SIGTERM (mark their run, remove temporary files) before
they are killed."""
HELD_POLL = 1.0
"""Seconds between two looks at the runs another process holds, while waiting for them."""


def _failed(spec: RunSpec, error: str, details: str = "", *, record: bool = True) -> dict[str, Any]:
    """The result of a run whose worker (not the run itself) failed; with ``record``, the failure
    is written into the run's folder too (:func:`~safectrl.experiments.runner.record_outside_failure`),
    so that ``status`` calls it failed as this result does."""
    written = record_outside_failure(spec, error, details) if record else "nothing written: the grid was stopping"
    return {"task": spec.task, "method": spec.label, "base_method": spec.method, "seed": spec.seed,
            "status": "failed", "error": error, "record": written}


def _job_failed(specs: list[RunSpec], error: str, details: str = "", *, record: bool = True) -> list[dict[str, Any]]:
    return [_failed(spec, error, details, record=record) for spec in specs]


# ---------------------------------------------------------------------------------------------
# Local processes


_current: list[RunSpec] = []
"""The runs of the job a worker is doing (for its SIGTERM handler)."""


def _worker_stop(signum: int, frame: Any) -> None:
    """A worker's SIGTERM (from the grid's process, or from the kernel when that process died):
    leave the runs in flight now (those of its job it holds), marked interrupted, without their
    temporary files; stop the worker's own children; exit. Not by an exception: code inside a C
    extension can swallow one."""
    signal.signal(signum, signal.SIG_IGN)
    try:
        for spec in _current:
            spec.store.abandon(f"{signal.Signals(signum).name} to its worker (pid {os.getpid()})")
        abandon_claiming()  # a run it was claiming when the signal came: its half-written pid file
        kill_listed(descendants(os.getpid()))
    finally:
        os._exit(128 + signum)


def _worker_main(conn: Any, parent: int) -> None:
    """A worker: one job at a time from the grid's process, until told to stop. SIGINT is the
    grid's to handle (Ctrl-C reaches the whole process group); SIGTERM stops the job in flight."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _worker_stop)
    die_with_parent()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})  # blocked by the parent until now
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        if os.getppid() != parent:
            return
        while True:
            job = conn.recv()
            if job is None:
                return
            i, specs, batched = job
            _current[:] = specs
            try:
                result = run_job(specs, batched=batched)
            except Exception as exc:  # run_job records its runs' errors; this is the machinery failing
                result = _job_failed(specs, f"worker: {type(exc).__name__}: {exc}", traceback.format_exc())
            finally:
                _current.clear()
            conn.send((i, result))
    except (EOFError, OSError):
        pass
    finally:
        kill_listed(descendants(os.getpid()))


class _Pool:
    """``size`` spawned worker processes, each given one job (a list of specs) at a time over its
    own pipe."""

    def __init__(self, size: int) -> None:
        self.ctx = multiprocessing.get_context("spawn")
        self.size = size
        self.workers: list[dict[str, Any]] = []  # {"proc", "conn", "job"}

    def _start_worker(self) -> dict[str, Any]:
        ours, theirs = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(theirs, os.getpid()), daemon=True,
                                name=f"safectrl-worker-{len(self.workers)}")
        # The child starts with SIGTERM and SIGINT blocked (a stop during its imports waits for
        # its handlers); a stop here waits for the child to exist, so it is never missed.
        worker = {"proc": proc, "conn": ours, "job": None}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, set(STOP_SIGNALS))
        try:
            proc.start()
            self.workers.append(worker)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
            theirs.close()
        return worker

    def idle(self) -> dict[str, Any] | None:
        for w in self.workers:
            if w["job"] is None and w["proc"].is_alive():
                return w
        live = [w for w in self.workers if w["proc"].is_alive()]
        return self._start_worker() if len(live) < self.size else None

    def dispatch(self, worker: dict[str, Any], i: int, specs: list[RunSpec], batched: bool = True) -> None:
        worker["job"] = (i, specs)
        worker["conn"].send((i, specs, batched))

    def busy(self) -> list[dict[str, Any]]:
        return [w for w in self.workers if w["job"] is not None]

    def collect(self, timeout: float) -> list[tuple[int, list[dict[str, Any]]]]:
        """Results of the jobs that ended (a worker that died mid-job gives failed results)."""
        busy = self.busy()
        ready = wait_for([w["conn"] for w in busy] + [w["proc"].sentinel for w in busy], timeout)
        out = []
        for w in busy:
            i, specs = w["job"]
            if w["conn"] in ready:
                try:
                    out.append(w["conn"].recv())
                    w["job"] = None
                    continue
                except (EOFError, OSError):
                    pass
            if w["conn"] in ready or w["proc"].sentinel in ready:
                w["proc"].join(1.0)
                code = w["proc"].exitcode
                out.append((i, _job_failed(specs, f"worker crashed ({exit_words(code)})",
                                           record=not (stop_exit(code) or stopped()))))
                w["job"] = None
                self._drop(w)
        return out

    def _drop(self, worker: dict[str, Any]) -> None:
        worker["conn"].close()
        self.workers.remove(worker)

    def close(self) -> None:
        """Tell every worker to stop, and join them."""
        for w in list(self.workers):
            try:
                w["conn"].send(None)
            except OSError:
                pass
        for w in list(self.workers):
            w["proc"].join(STOP_GRACE)
        self.terminate()

    def terminate(self) -> None:
        """SIGTERM every worker (the run in flight marks itself interrupted), join them within
        :data:`STOP_GRACE`, then SIGKILL what is left, their children included."""
        family: dict[int, int] = {}
        for w in self.workers:
            if w["proc"].is_alive():
                family.update(descendants(w["proc"].pid))
                w["proc"].terminate()
        deadline = time.monotonic() + STOP_GRACE
        for w in self.workers:
            w["proc"].join(max(0.0, deadline - time.monotonic()))
        for w in self.workers:
            if w["proc"].is_alive():
                family.update(descendants(w["proc"].pid))
                w["proc"].kill()
                w["proc"].join(5.0)
        kill_listed(family)
        for w in list(self.workers):
            self._drop(w)


def run_local(specs: list[RunSpec], workers: int = 2, on_result: Progress | None = None, *,
              batch_seeds: bool = True) -> list[dict[str, Any]]:
    """Run ``specs`` as jobs (:func:`~safectrl.experiments.catalogue.group_jobs`) on ``workers``
    processes (``1``: in this process); results in the order of ``specs``, ``on_result`` called for
    each run as its job ends. A :class:`GridStop` stops the workers and is raised with
    ``in_flight`` set (the runs of the jobs in flight)."""
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    complete = [s.store.complete for s in specs]
    jobs = order_jobs(group_jobs(specs, batch=batch_seeds, workers=workers, complete=complete), specs, complete)
    results: dict[int, dict[str, Any]] = {}

    def record(j: int, got: list[dict[str, Any]]) -> None:
        for k, result in zip(jobs[j], got):
            results[k] = result
            if on_result:
                on_result(result)

    if workers == 1:  # in-process: simplest to debug, same numbers
        for j, job in enumerate(jobs):
            try:
                got = run_job([specs[k] for k in job], batched=batch_seeds)
            except GridStop as stop:
                stop.in_flight = list(job)
                raise
            check_stop([k for k, r in zip(job, got) if r["status"] != "done"])  # a stop that came out as a failure
            record(j, got)
        return [results[i] for i in range(len(specs))]
    pool = _Pool(min(workers, len(jobs)))
    queue = deque(range(len(jobs)))
    started: set[Any] = set()  # the stage groups whose stages a dispatched job computes or uses

    def in_flight() -> list[int]:
        return [k for w in pool.busy() for k in jobs[w["job"][0]]]

    try:
        while queue or pool.busy():
            while queue and (worker := pool.idle()) is not None:
                j = next_job(list(queue), jobs, specs, started)
                queue.remove(j)
                if method(specs[jobs[j][0]].method).stages:
                    started.update(stage_group(specs[k]) for k in jobs[j])
                pool.dispatch(worker, j, [specs[k] for k in jobs[j]], batch_seeds)
            for j, got in pool.collect(timeout=0.5):
                record(j, got)
            check_stop(in_flight())
        pool.close()
    except GridStop as stop:
        stop.in_flight = in_flight()
        pool.terminate()
        raise
    except BaseException:
        pool.terminate()
        raise
    return [results[i] for i in range(len(specs))]


def run_ray(specs: list[RunSpec], workers: int = 2, address: str | None = None,
            on_result: Progress | None = None, *, batch_seeds: bool = True) -> list[dict[str, Any]]:
    """Run ``specs`` as jobs, each a Ray task (one CPU), on a cluster or a local instance. A
    :class:`GridStop` cancels the tasks (force: their workers are killed) and is raised."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--executor ray needs Ray: pip install 'safectrl[ray]' (or pip install ray)") from None
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"address": address} if address else {"num_cpus": workers, "include_dashboard": False}
        ray.init(log_to_driver=False, configure_logging=False, runtime_env={"env_vars": {
            "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}}, **kwargs)
        started = True
    complete = [s.store.complete for s in specs]
    jobs = order_jobs(group_jobs(specs, batch=batch_seeds, workers=workers, complete=complete), specs, complete)
    pending: list[Any] = []
    refs: dict[Any, int] = {}
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        refs = {remote.remote([specs[k] for k in job], batched=batch_seeds): j for j, job in enumerate(jobs)}
        results: dict[int, dict[str, Any]] = {}
        pending = list(refs)
        while pending:
            check_stop()
            ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in ready:
                job = jobs[refs[ref]]
                try:
                    got = ray.get(ref)
                except Exception as exc:
                    got = _job_failed([specs[k] for k in job], f"ray task failed: {type(exc).__name__}: {exc}",
                                      record=not stopped())
                for k, result in zip(job, got):
                    results[k] = result
                    if on_result:
                        on_result(result)
        return [results[i] for i in range(len(specs))]
    except GridStop as stop:
        from safectrl import progress

        stop.in_flight = [k for r in pending for k in jobs[refs[r]]
                          if (specs[k].store.path / progress.FILENAME).exists()]
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------
# The grid


def _stopped(stop: GridStop, specs: list[RunSpec], before: list[bool]) -> Interrupted:
    """Mark the runs in flight interrupted; the one-line account of the stop (``before``: which
    runs were complete when the grid began; those complete now besides finished in this grid,
    whether or not their result reached it before the stop)."""
    why = f"{stop.signame} to the grid (pid {os.getpid()})"
    interrupted = []
    for i in stop.in_flight:
        store = specs[i].store
        if not store.complete:
            store.mark_interrupted(why, stopped=True)  # also when its worker was killed before it could
            interrupted.append(specs[i].name)
    now = [s.store.complete for s in specs]
    complete, ran = sum(now), sum(n and not b for n, b in zip(now, before))
    left = len(specs) - complete - len(interrupted)
    shown = ", ".join(interrupted[:3]) + (", ..." if len(interrupted) > 3 else "")
    return Interrupted(f"stopped by {stop.signame}: {complete} of {len(specs)} runs complete ({ran} finished now), "
                       f"{len(interrupted)} interrupted{f' ({shown})' if shown else ''}, {left} not done; "
                       "rerun the same command to resume (complete runs are kept, the others are redone)")


def run_grid(specs: Iterable[RunSpec], executor: str = "local", workers: int = 2, address: str | None = None,
             progress: bool = True, run_bars: bool | None = None, file: Any = None,
             batch_seeds: bool = True) -> list[dict[str, Any]]:
    """Run a grid, as jobs (``batch_seeds``: the seeds of a batched method's (task, label) trained
    together; see the module docstring), with a progress bar over runs (elapsed and estimated
    time) and, with ``run_bars`` (default: when the output is a terminal), one bar per run in
    flight showing its stage, steps, elapsed and estimated time (read from the runs' progress
    files, so the same for every executor on this machine; the seeds of a job in training all show
    its shared stage). ``file``: where the bars and notices go (default stderr).

    Runs another live process holds are left to it, said so, and waited for once the rest is
    done (then skipped if it completed them, or run here if it did not). SIGINT or SIGTERM stops
    the grid: no new run starts, the workers are stopped, the runs in flight are left incomplete
    and marked ``INTERRUPTED``, and :class:`~safectrl.errors.Interrupted` is raised."""
    from tqdm import tqdm

    from safectrl.progress import FILENAME, RunBars

    specs = list(specs)
    if executor not in EXECUTORS:
        raise ConfigError(f"executor {executor!r} is not one of {EXECUTORS}")
    out = file if file is not None else sys.stderr
    if run_bars is None:
        run_bars = progress and hasattr(out, "isatty") and out.isatty()
    results: dict[int, dict[str, Any]] = {}
    t0 = time.perf_counter()
    before = [s.store.complete for s in specs]

    with stop_on_signals():
        bar = tqdm(total=len(specs), desc="runs", unit="run", disable=not progress, dynamic_ncols=True, file=out)
        per_run = RunBars({s.name: s.store.path / FILENAME for s in specs}, since=time.time(), file=out)
        notices = _GridNotices(bar, per_run, out)

        def execute(indices: list[int]) -> None:
            batch = [specs[i] for i in indices]
            try:
                if executor == "local":
                    got = run_local(batch, workers, notices.on_result, batch_seeds=batch_seeds)
                else:
                    got = run_ray(batch, workers, address, notices.on_result, batch_seeds=batch_seeds)
            except GridStop as stop:
                stop.in_flight = [indices[k] for k in stop.in_flight]
                raise
            for i, result in zip(indices, got):
                results[i] = result

        try:
            if run_bars:
                per_run.start()
            _run_waiting_for_held(specs, execute, results, notices.say)
        except GridStop as stop:
            per_run.close()
            bar.close()
            raise _stopped(stop, specs, before) from None
        finally:
            per_run.close()
            bar.close()
        notices.say_unverified(specs)
    final = [results[i] for i in range(len(specs))]
    for r in final:
        r.setdefault("grid_seconds", time.perf_counter() - t0)
    return final


def _run_waiting_for_held(specs: list[RunSpec], execute: Callable[[list[int]], None],
                          results: dict[int, dict[str, Any]], say: Callable[[str], None]) -> None:
    """``execute`` every run (by index; it fills ``results``); the runs another process held,
    again once it has let go of them (a run it completed is then skipped by the run itself),
    looking every :data:`HELD_POLL` seconds."""
    todo, waiting = list(range(len(specs))), []
    while todo or waiting:
        if todo:
            execute(todo)
            newly = [i for i in todo if results[i]["status"] == "held"]
            if newly:
                say(f"waiting for {len(newly)} run(s) held by other processes: "
                    + ", ".join(specs[i].name for i in newly[:5]) + (", ..." if len(newly) > 5 else ""))
            waiting += newly
        todo = []
        while waiting and not todo:
            todo = [i for i in waiting if specs[i].store.holder() is None]
            waiting = [i for i in waiting if i not in todo]
            if not todo:
                time.sleep(HELD_POLL)
                check_stop()


class _GridNotices:
    """What a grid says as its runs end: the bar over runs (the last run, the count of each
    status), a line for a run held by another process, redone or taken over, and at the end the
    complete runs reused unverified, with the command that seals them."""

    def __init__(self, bar: Any, per_run: Any, out: Any) -> None:
        self.bar, self.per_run, self.out = bar, per_run, out
        self.counts: dict[str, int] = {}
        self.unverified: list[str] = []

    def say(self, text: str) -> None:
        from tqdm import tqdm

        tqdm.write(text, file=self.out)

    def on_result(self, result: dict[str, Any]) -> None:
        name = run_name(result["task"], result["method"], result["seed"])
        if result["status"] == "held":
            self.say(f"{name}: held by {describe_owner(result.get('holder'))}: left to it, waited for at the end")
            return
        if result.get("redone"):
            self.say(f"{name}: was corrupt ({result['redone']}): redone")
        if result.get("took_over"):
            self.say(f"{name}: took over the lock left by {describe_owner(result['took_over'])} (no longer running)")
        if result.get("unverified"):
            self.unverified.append(name)
        counts = self.counts
        counts[result["status"]] = counts.get(result["status"], 0) + 1
        self.per_run.finish(name)
        self.bar.set_postfix_str(f"last {name} {result['status']}; " + ", ".join(f"{k} {v}" for k, v in counts.items()))
        self.bar.update()

    def say_unverified(self, specs: list[RunSpec]) -> None:
        if not self.unverified:
            return
        unverified = self.unverified
        roots = sorted({str(s.root) for s in specs})
        self.say(f"{len(unverified)} complete run(s) reused unverified (an old DONE without checksums; they read "
                 f"back): {', '.join(unverified[:3])}{', ...' if len(unverified) > 3 else ''}; seal them with "
                 + " and ".join(f"'safectrl seal {r}'" for r in roots))

"""Executors: run a grid of :class:`~safectrl.experiments.RunSpec` on local processes or Ray.

Both call the same single-run function, :func:`safectrl.experiments.run_one`, which seeds
everything from the run's seed and writes its own folder; so a grid gives the same tables
whichever executor runs it, in whatever order the runs finish.

- ``local`` (the default): a process pool of ``workers`` processes (``spawn``: no state leaks
  from the parent, and torch is safe), each with one torch thread.
- ``ray``: ``ray.init(address=...)`` for an existing cluster, or a local Ray instance with
  ``workers`` CPUs; each run is a task asking for one CPU. Ray is the ``ray`` extra.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

from safectrl.errors import ConfigError
from safectrl.experiments.runner import run_one
from safectrl.experiments.spec import RunSpec
from safectrl.experiments.results import run_name

EXECUTORS = ("local", "ray")
Progress = Callable[[dict[str, Any]], None]


def _failed(spec: RunSpec, error: str) -> dict[str, Any]:
    """The result of a run whose worker (not the run itself) failed."""
    return {"task": spec.task, "method": spec.method, "seed": spec.seed, "status": "failed", "error": error}


def _init_worker() -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")


def run_local(specs: list[RunSpec], workers: int = 2, on_result: Progress | None = None) -> list[dict[str, Any]]:
    """Run ``specs`` on a pool of ``workers`` processes; results in the order of ``specs``."""
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    if workers == 1:  # in-process: simplest to debug, same numbers
        out = []
        for spec in specs:
            out.append(run_one(spec))
            if on_result:
                on_result(out[-1])
        return out
    ctx = multiprocessing.get_context("spawn")
    results: dict[int, dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as pool:
        pending = {pool.submit(run_one, spec): i for i, spec in enumerate(specs)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                i = pending.pop(future)
                try:
                    results[i] = future.result()
                except Exception as exc:  # the worker process itself died (run_one never raises)
                    results[i] = _failed(specs[i], f"worker crashed: {type(exc).__name__}: {exc}")
                if on_result:
                    on_result(results[i])
    return [results[i] for i in range(len(specs))]


def run_ray(specs: list[RunSpec], workers: int = 2, address: str | None = None,
            on_result: Progress | None = None) -> list[dict[str, Any]]:
    """Run ``specs`` as Ray tasks (one CPU each) on a cluster or a local instance."""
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
    try:
        remote = ray.remote(num_cpus=1)(run_one)
        refs = {remote.remote(spec): i for i, spec in enumerate(specs)}
        results: dict[int, dict[str, Any]] = {}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i = refs[ref]
                try:
                    results[i] = ray.get(ref)
                except Exception as exc:
                    results[i] = _failed(specs[i], f"ray task failed: {type(exc).__name__}: {exc}")
                if on_result:
                    on_result(results[i])
        return [results[i] for i in range(len(specs))]
    finally:
        if started:
            ray.shutdown()


def run_grid(specs: Iterable[RunSpec], executor: str = "local", workers: int = 2, address: str | None = None,
             progress: bool = True, run_bars: bool | None = None, file: Any = None) -> list[dict[str, Any]]:
    """Run a grid with a progress bar over runs (elapsed and estimated time) and, with
    ``run_bars`` (default: when the output is a terminal), one bar per run in flight showing
    its stage, steps, elapsed and estimated time (read from the runs' progress files, so the
    same for every executor on this machine). ``file``: where the bars go (default stderr)."""
    import sys

    from tqdm import tqdm

    from safectrl.progress import FILENAME, RunBars

    specs = list(specs)
    if executor not in EXECUTORS:
        raise ConfigError(f"executor {executor!r} is not one of {EXECUTORS}")
    out = file if file is not None else sys.stderr
    if run_bars is None:
        run_bars = progress and hasattr(out, "isatty") and out.isatty()
    bar = tqdm(total=len(specs), desc="runs", unit="run", disable=not progress, dynamic_ncols=True, file=out)
    counts = {"done": 0, "skipped": 0, "failed": 0}
    t0 = time.perf_counter()
    per_run = RunBars({s.name: s.store.path / FILENAME for s in specs}, since=time.time(), file=out)
    if run_bars:
        per_run.start()

    def on_result(result: dict[str, Any]) -> None:
        counts[result["status"]] = counts.get(result["status"], 0) + 1
        name = run_name(result["task"], result["method"], result["seed"])
        per_run.finish(name)
        bar.set_postfix_str(f"last {name} {result['status']}; "
                            + ", ".join(f"{k} {v}" for k, v in counts.items()))
        bar.update()

    try:
        if executor == "local":
            results = run_local(specs, workers, on_result)
        else:
            results = run_ray(specs, workers, address, on_result)
    finally:
        per_run.close()
        bar.close()
    for r in results:
        r.setdefault("grid_seconds", time.perf_counter() - t0)
    return results

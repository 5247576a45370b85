"""The single-run function every executor calls: :func:`run_one` trains (or sets up) one
(task, method, seed), records its training episodes (phase ``train``), evaluates it (``eval``)
and under observation noise and action perturbation (``perturbed``), and writes the episode table
into the result store.
"""

from __future__ import annotations

import time
from typing import Any

from safectrl.errors import ConfigError
from safectrl.experiments.catalogue import METHODS
from safectrl.experiments.results import episodes_frame, task_label
from safectrl.experiments.spec import PERTURBATION, RunSpec, make_env, normalise_records, rollout, save_modules


def check_spec(spec: RunSpec) -> None:
    from safectrl import tasks

    tasks.resolve(spec.task)
    if spec.method not in METHODS:
        import difflib

        close = difflib.get_close_matches(spec.method, list(METHODS), n=3)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ConfigError(f"unknown method {spec.method!r}.{hint} Methods: {', '.join(METHODS)}")


def run_one(spec: RunSpec, *, echo_progress: bool = False) -> dict[str, Any]:
    """Run one (task, method, seed) into the result store; the function every executor calls.

    A complete run (``DONE``) is skipped; an incomplete one is redone; an exception is recorded
    with its traceback (``error.txt``) and returned as a failed status, never raised, so that
    one broken run does not stop a grid. While it runs, its stage and progress are in
    ``progress.json`` in its folder (:mod:`safectrl.progress`); ``echo_progress`` also draws
    them here as bars (``safectrl train``).
    """
    from safectrl import progress

    store = spec.store
    if store.complete:
        return {"task": spec.task, "method": spec.method, "seed": spec.seed, "status": "skipped"}
    store.path.mkdir(parents=True, exist_ok=True)
    with progress.reporting(store.path / progress.FILENAME, spec.name, echo=echo_progress):
        return _run_one(spec)


def _run_one(spec: RunSpec) -> dict[str, Any]:
    from safectrl.rl.common import seed_everything, set_torch_threads

    store = spec.store
    t0 = time.perf_counter()
    try:
        check_spec(spec)
        set_torch_threads(1)
        seed_everything(spec.seed)
        from safectrl import tasks

        task = tasks.load(spec.task)
        store.start({**spec.to_dict(), "reward_mode": spec.reward_mode or task.reward.mode,
                     "embodiment": spec.embodiment or task.default_embodiment})
        out = METHODS[spec.method].run(spec)
        b = spec.budget
        env = make_env(spec)
        rows = normalise_records(out.train, "train")
        rows += [{**r, "phase": "eval"} for r in rollout(out.act, env, b.eval_episodes, spec.seed, b.eval_horizon)]
        rows += [{**r, "phase": "perturbed"} for r in rollout(out.act, env, b.perturbed_episodes, spec.seed + 1,
                                                              b.eval_horizon, **PERTURBATION)]
        store.write_episodes(episodes_frame(rows, task=task_label(spec.task), method=spec.method, seed=spec.seed))
        if out.modules:
            save_modules(store.path / "checkpoint", out.modules)
        summary = {"seconds": time.perf_counter() - t0, **out.summary}
        store.finish(summary)
        return {"task": spec.task, "method": spec.method, "seed": spec.seed, "status": "done", **summary}
    except Exception as exc:  # recorded, not raised: the grid goes on
        store.fail(exc)
        return {"task": spec.task, "method": spec.method, "seed": spec.seed, "status": "failed",
                "error": f"{type(exc).__name__}: {exc}", "seconds": time.perf_counter() - t0}

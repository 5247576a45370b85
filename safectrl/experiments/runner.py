"""The single-run function every executor calls, and the job (a task and label's seeds) it is
run in.

:func:`run_one` trains (or sets up) one (task, method or variant, seed), records its training
episodes (phase ``train``), evaluates its final controller (``eval``) and under observation
noise and action perturbation (``perturbed``), and, when the method has a learned policy apart
from its filter (SER, Recovery RL), that policy alone on the same starts (``eval_unfiltered``,
``perturbed_unfiltered``); then writes the episode table into the result store.

What a run records, its identity and whether a finished run is reused are in
:mod:`safectrl.experiments.run_record`.

:func:`run_job` runs a **job** (the runs of one task and label that differ only in seed): the
pending seeds trained together where the method has a batched runner, each seed's folder then
written as :func:`run_one` writes it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from safectrl import progress
from safectrl.errors import ConfigError, ModelError, SafeCtrlError
from safectrl.experiments.catalogue import Method, method
from safectrl.experiments.plan import check_job
from safectrl.experiments.episodes import (
    PERTURBATION, MethodOutput, evaluation_rollout, make_env, normalise_records, save_modules,
)
from safectrl.experiments.job_progress import reporting_to_all
from safectrl.store.failures import ERROR_FILE, write_record
from safectrl.store.locking import describe_owner
from safectrl.store.resume import BATCH_CHECKPOINT, checkpoint_file
from safectrl.store.results import EPISODE_COLUMNS, episodes_frame, task_label
from safectrl.experiments.run_record import describe_changes, run_config, run_state
from safectrl.experiments.spec import RunSpec

# ---------------------------------------------------------------------------------------------
# Running


def check_spec(spec: RunSpec) -> None:
    """The task resolves and the method is known (the embodiment is checked by the environment)."""
    from safectrl import tasks

    tasks.resolve(spec.task)
    method(spec.method)


def _result(spec: RunSpec, status: str, **extra: Any) -> dict[str, Any]:
    return {"task": spec.task, "method": spec.label, "base_method": spec.method, "seed": spec.seed,
            "status": status, **extra}


def run_one(spec: RunSpec, *, echo_progress: bool = False, wait: bool = False) -> dict[str, Any]:
    """Run one (task, method or variant, seed) into the result store; the function every
    executor calls (through :func:`run_job`).

    A complete run is skipped when its recorded identity equals the requested one, and returned
    as status ``"changed"`` (with ``diff``: dotted key, old, new) when not, untouched. An
    incomplete one is redone; an exception is recorded with its traceback (``error.txt``) and
    returned as a failed status, never raised, so that one broken run does not stop a grid.
    While it runs, its stage and progress are in ``progress.json`` in its folder
    (:mod:`safectrl.progress`); ``echo_progress`` also draws them here as bars (``safectrl train``).
    The result's ``method`` is the run's label, ``base_method`` the catalogue name.

    The run's lock (:meth:`~safectrl.store.results.RunStore.claim`) is held from the check
    to the end: a run another live process holds is left alone and returned as ``"held"`` (with
    ``holder``, its pid file), unless ``wait`` (then this waits for it). "Complete" means that its
    ``DONE`` verifies (``unverified`` in the result: an old DONE without checksums that reads
    back); a corrupt run (a DONE that does not verify) is redone (``redone`` says why); a lock
    left by a dead process is taken over (``took_over``). A KeyboardInterrupt or a grid's stop (a
    BaseException) marks the run ``INTERRUPTED`` and is raised.
    """
    store = spec.store
    claim = store.claim(wait=wait)  # the store engineer's part: lock, verification, interruption
    if claim is None:
        return _result(spec, "held", holder=store.holder())
    with claim:
        settled, notes = _settle(spec, claim)
        if settled is not None:
            return settled
        try:
            with progress.reporting(store.path / progress.FILENAME, spec.name, echo=echo_progress):
                return {**_run_one(spec), **notes}
        except BaseException as exc:
            if not isinstance(exc, Exception):  # Ctrl-C, a grid's SIGINT/SIGTERM: left incomplete, marked
                store.mark_interrupted(_why(exc))
            raise


def _why(exc: BaseException) -> str:
    return str(exc) or ("SIGINT (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else type(exc).__name__)


def _settle(spec: RunSpec, claim: Any) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """Under the run's claim: the result when there is nothing to run (``skipped``, ``changed``, or
    ``failed`` when its state cannot be read), else None and the notes for the result of running it
    (``redone``: it was corrupt; ``took_over``: a dead process's lock)."""
    verdict = spec.store.verify()
    if verdict.ok:
        try:
            state = run_state(spec)
        except SafeCtrlError as exc:  # e.g. the task file is gone: say so, touch nothing
            return _result(spec, "failed", error=f"{type(exc).__name__}: {exc}",
                           record="nothing written: the complete run is left as it is"), {}
        if state.status == "complete":
            unverified = {"unverified": verdict.reason} if verdict.state == "unverified" else {}
            return _result(spec, "skipped", **unverified), {}
        return _result(spec, "changed", diff=list(state.diff), error=state.clash or describe_changes([state])), {}
    notes: dict[str, Any] = {"redone": verdict.reason} if verdict.state == "corrupt" else {}
    if claim.took_over:
        notes["took_over"] = claim.took_over
    return None, notes


def run_job(specs: Sequence[RunSpec], *, batched: bool = True, echo_progress: bool = False,
            wait: bool = False) -> list[dict[str, Any]]:
    """Run a job (:func:`~safectrl.experiments.catalogue.check_job`) into the result store: one
    result per spec, in order, as :func:`run_one` gives it. Each seed's run is claimed (in seed
    order); complete, changed and held seeds are left as :func:`run_one` leaves them (resume is per
    seed). The pending seeds of a method with a batched runner train together, each with its own
    progress file (the shared stage reported to each), then each is evaluated and written into its
    own folder as :func:`run_one` writes it. A failure of the shared training is recorded in every
    pending seed's folder, one after it in that seed's only. A seed's ``seconds`` is its share of
    the training plus its own evaluation (``batch_seeds``, ``batch_train_seconds`` in its DONE).
    A job resumed from its checkpoint counts the earlier processes' training too
    (``batch_resumed_seconds``), so its seeds' seconds add up to what the job took in all.
    Without a batched runner, or not ``batched``, the seeds run one by one (:func:`run_one`)."""
    specs = list(specs)
    check_job(specs)
    entry = method(specs[0].method)
    if entry.run_batched is None or not batched:
        return [run_one(s, echo_progress=echo_progress, wait=wait) for s in specs]
    results: dict[int, dict[str, Any]] = {}
    pending: list[tuple[int, RunSpec, Any, dict[str, Any]]] = []
    try:
        for i in sorted(range(len(specs)), key=lambda k: specs[k].seed):  # one order: no deadlock with wait
            spec = specs[i]
            claim = spec.store.claim(wait=wait)
            if claim is None:
                results[i] = _result(spec, "held", holder=spec.store.holder())
                continue
            settled, notes = _settle(spec, claim)
            if settled is not None:
                claim.release()
                results[i] = settled
            else:
                pending.append((i, spec, claim, notes))
        if pending:
            results.update(_train_job(entry, [(i, spec, notes) for i, spec, _, notes in pending], echo_progress))
    except BaseException as exc:
        if not isinstance(exc, Exception):  # a stop: every pending seed not sealed yet is marked
            for _, spec, _, _ in pending:
                spec.store.mark_interrupted(_why(exc))
        raise
    finally:
        for _, _, claim, _ in pending:
            claim.release()
    return [results[i] for i in range(len(specs))]


def _train_job(entry: Method, pending: list[tuple[int, RunSpec, dict[str, Any]]],
               echo: bool) -> dict[int, dict[str, Any]]:
    """Start every pending seed's folder, train them in one batch, complete each one."""
    from safectrl.rl.common import seed_everything, set_torch_threads

    t0 = time.perf_counter()
    out: dict[int, dict[str, Any]] = {}
    live = []
    seeds = [spec.seed for _, spec, _ in pending]
    for i, spec, notes in pending:
        try:
            check_spec(spec)
            spec.store.start(run_config(spec, batch=seeds))
            live.append((i, spec, notes))
        except Exception as exc:
            out[i] = {**_failed(spec, exc, t0), **notes}
    if not live:
        return out
    resume = batch_checkpoint_path([spec for _, spec, _ in live], seeds)
    with reporting_to_all({s.name: s.store.path / progress.FILENAME for _, s, _ in live}, echo=echo) as shared:
        token = BATCH_CHECKPOINT.set(resume)
        try:
            set_torch_threads(1)
            seed_everything(live[0][1].seed)
            outputs = entry.run_batched([spec for _, spec, _ in live])
            if len(outputs) != len(live):
                raise SafeCtrlError(f"{entry.name}'s batched runner gave {len(outputs)} outputs for {len(live)} seeds")
        except Exception as exc:  # the shared training failed: every seed of it records it
            if isinstance(exc, (ConfigError, ModelError)):  # the checkpoint cannot be used: the rerun starts afresh
                resume.unlink(missing_ok=True)  # (any other failure keeps it: the rerun resumes from it)
            return {**out, **{i: {**_failed(spec, exc, t0), **notes} for i, spec, notes in live}}
        finally:
            BATCH_CHECKPOINT.reset(token)
        resumed = float(outputs[0].summary.get("batch_resumed_seconds", 0.0))  # earlier processes' training
        share = (time.perf_counter() - t0 + resumed) / len(live)
        for (i, spec, notes), output in zip(live, outputs):
            shared.drop(spec.name)
            with progress.reporting(spec.store.path / progress.FILENAME, spec.name, echo=echo):
                seed_everything(spec.seed)
                out[i] = {**_complete(spec, output, time.perf_counter() - share), **notes}
    resume.unlink(missing_ok=True)  # every seed sealed (a stop before this resumes from the trained batch)
    return out


def batch_checkpoint_path(specs: Sequence[RunSpec], seeds: Sequence[int]) -> Path:
    """Where a seed-batched job keeps its learner's checkpoint while it trains:
    ``<root>/_resume/<task>-<label>-<key>.pt``, the key a hash of every seed's full run config
    (settings, task file, code and library versions, machine, the batch's seeds). A rerun of the
    same job resumes from it; any change of what the runs record gives another key, so a checkpoint
    is never resumed into runs it was not made for. Removed once the job's runs are sealed, or
    when its training fails on the checkpoint itself (a :class:`~safectrl.errors.ConfigError` or
    :class:`~safectrl.errors.ModelError`: other settings, an unreadable file); any other failure
    (a crash of the simulator, of a solver, out of memory) keeps it for the rerun."""
    first = specs[0]
    return checkpoint_file(first.root, f"{task_label(first.task)}-{first.label}",
                           [run_config(spec, batch=seeds) for spec in specs])


def _evaluations(spec: RunSpec, act: Any, suffix: str = "") -> list[dict[str, Any]]:
    """The ``eval`` and ``perturbed`` episodes (``suffix``: ``_unfiltered`` for the policy alone),
    all from the task's evaluation starts: the same states for every method and seed."""
    b = spec.budget
    env = make_env(spec)  # one environment for both phases (each episode resets it)
    rows = [{**r, "phase": "eval" + suffix}
            for r in evaluation_rollout(act, spec, b.eval_episodes, spec.seed, env=env, desc="eval" + suffix)]
    rows += [{**r, "phase": "perturbed" + suffix}
             for r in evaluation_rollout(act, spec, b.perturbed_episodes, spec.seed + 1, env=env,
                                         desc="perturbed" + suffix, **PERTURBATION)]
    return rows


def episode_table(rows: list[dict[str, Any]], spec: RunSpec) -> pd.DataFrame:
    """The run's episode table: ``method`` is its label, ``base_method`` its catalogue name,
    ``stalled`` whether the episode stalled (every row has one)."""
    core = [{k: v for k, v in r.items() if k in EPISODE_COLUMNS} for r in rows]
    frame = episodes_frame(core, task=task_label(spec.task), method=spec.label, seed=spec.seed)
    frame["base_method"] = pd.Series([spec.method] * len(frame), index=frame.index, dtype="string")
    frame["stalled"] = pd.Series([bool(r.get("stalled", False)) for r in rows], index=frame.index, dtype=bool)
    return frame


def _run_one(spec: RunSpec) -> dict[str, Any]:
    from safectrl.rl.common import seed_everything, set_torch_threads

    t0 = time.perf_counter()
    try:
        check_spec(spec)
        set_torch_threads(1)
        seed_everything(spec.seed)
        spec.store.start(run_config(spec))
        out = method(spec.method).run(spec)
    except Exception as exc:  # recorded, not raised: the grid goes on
        return _failed(spec, exc, t0)
    return _complete(spec, out, t0)


def _complete(spec: RunSpec, out: MethodOutput, t0: float) -> dict[str, Any]:
    """Evaluate a trained run, write its episodes and checkpoint, seal it (``t0``: its start)."""
    store = spec.store
    try:
        rows = normalise_records(out.train, "train") + _evaluations(spec, out.act)
        if out.act_unfiltered is not None:
            rows += _evaluations(spec, out.act_unfiltered, "_unfiltered")
        store.write_episodes(episode_table(rows, spec))
        if out.modules:
            save_modules(store.path / "checkpoint", out.modules)
        summary = {"seconds": time.perf_counter() - t0, **out.summary}
        store.finish(summary)
        return _result(spec, "done", **summary)
    except Exception as exc:  # recorded, not raised: the grid goes on
        return _failed(spec, exc, t0)


def _failed(spec: RunSpec, exc: Exception, t0: float) -> dict[str, Any]:
    """The result of a run that raised ``exc``, recorded in its folder; ``record`` says where its
    traceback is, or why it could not be written (:meth:`~safectrl.store.failures.FailureRecord.describe`)."""
    record = spec.store.fail(exc)
    return _result(spec, "failed", error=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - t0,
                   record=record.describe())


def record_outside_failure(spec: RunSpec, error: str, details: str = "") -> str:
    """Write ``error.txt`` for a run whose worker failed outside it (``details``: the worker's
    traceback, if it has one), under the run's lock (its worker is gone or has let go); a run that
    is complete, marked interrupted or held by another process is left as it is. Returns what
    was written, as a message says it."""
    store = spec.store
    if store.path.exists() and not store.path.is_dir():
        return f"no {ERROR_FILE}: {store.path} is a file, not the run's folder"
    if not store.path.is_dir():
        return f"no {ERROR_FILE}: the run's folder was never made"
    if store.complete or (store.path / "INTERRUPTED").exists():
        return f"nothing written: the run is {'complete' if store.complete else 'marked interrupted'}"
    try:
        claim = store.claim()
    except (OSError, SafeCtrlError) as exc:
        return f"no {ERROR_FILE}: the run's lock cannot be taken ({exc})"
    if claim is None:
        return f"nothing written: the run is held by {describe_owner(store.holder())}"
    try:
        text = details if details.startswith("Traceback") else (
            f"safectrl: its worker failed outside the run ({error}), so the run left no traceback of its own\n"
            + (f"\n{details}" if details else ""))
        return write_record(store.path, text, error).describe()
    finally:
        store.release()


__all__ = ["check_spec", "episode_table", "record_outside_failure", "run_job", "run_one"]

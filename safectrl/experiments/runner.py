"""The single-run function every executor calls, and what a run records and how a finished run
is recognised.

:func:`run_one` trains (or sets up) one (task, method or variant, seed), records its training
episodes (phase ``train``), evaluates its final controller (``eval``) and under observation
noise and action perturbation (``perturbed``), and, when the method has a learned policy apart
from its filter (SER, Recovery RL), that policy alone on the same starts (``eval_unfiltered``,
``perturbed_unfiltered``); then writes the episode table into the result store.

A run's ``config.json`` (:func:`run_config`) records everything it depends on. Its
**identity** (:func:`identity`) is the part that must match for a complete run to be reused:
the method, seed, embodiment, reward mode, the resolved settings, the task file's content hash
and the budget fields the method uses. A complete run whose recorded identity differs from the
requested one is never skipped silently nor overwritten: :func:`run_one` returns status
``"changed"`` with the differences, and :func:`plan` lets ``compare`` stop before running
anything (:func:`describe_changes` says what differs and how to proceed; :func:`set_aside`
moves such a run out of the way, nothing deleted, for ``--redo-changed``).

:func:`run_job` runs a **job** (the runs of one task and label that differ only in seed): the
pending seeds trained together where the method has a batched runner, each seed's folder then
written as :func:`run_one` writes it.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

import pandas as pd

from safectrl import machine, progress
from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.experiments.catalogue import Method, check_job, method
from safectrl.experiments.episodes import (
    PERTURBATION, MethodOutput, make_env, normalise_records, rollout, save_modules,
)
from safectrl.experiments.job_progress import reporting_to_all
from safectrl.experiments.locking import describe_owner
from safectrl.experiments.resume import BATCH_CHECKPOINT, checkpoint_file
from safectrl.experiments.results import EPISODE_COLUMNS, episodes_frame, task_label
from safectrl.experiments.settings import settings_dict
from safectrl.experiments.spec import RunSpec, read_config
from safectrl.experiments import provenance
from safectrl.experiments.provenance import IDENTITY_VERSIONS, PACKAGES, code_changes, versions
from safectrl.experiments.stages import task_sha256

ABSENT = "<not recorded>"
"""The old value :func:`identity_diff` gives a key that a run's ``config.json`` does not have."""

def _budget_keys(entry: Method, budget: Any) -> list[str]:
    """The budget fields a method's runs depend on (the others are left out of its identity, so
    that, say, more guide steps do not mark UN's runs as changed)."""
    keys = {"eval_episodes", "perturbed_episodes", "eval_horizon"}
    if entry.learns:
        keys |= {"train_steps", "train_horizon", "hidden"}
    else:
        keys.add("controller_episodes")
    if "guide" in entry.stages:
        keys |= {"guide_steps", "guide_horizon", "hidden", "guide_batched"}
        if budget.guide_horizon is None:
            keys.add("train_horizon")  # the guide's episode cap falls back to it
    if "critic" in entry.stages:
        keys |= {"critic_steps", "critic_updates"}
    return [f.name for f in dataclasses.fields(budget) if f.name in keys]


def _task_defaults(task: str) -> tuple[str, str]:
    """A task's default embodiment and reward mode (cached by the file's content hash)."""
    from safectrl import tasks

    return _defaults_of(str(tasks.resolve(task).resolve()), task_sha256(task))


@lru_cache(maxsize=256)
def _defaults_of(path: str, sha256: str) -> tuple[str, str]:
    from safectrl import tasks

    spec = tasks.load(path)
    return spec.default_embodiment, spec.reward.mode


def identity(spec: RunSpec) -> dict[str, Any]:
    """What must match for a complete run to be reused: ``method, seed, embodiment, reward_mode``
    (resolved), ``settings`` (resolved), ``task_file.sha256``, the ``budget`` fields the method
    uses and the :data:`IDENTITY_VERSIONS` of python and the libraries. Keys and nesting are those
    of ``config.json``."""
    embodiment, reward_mode = _task_defaults(spec.task)
    entry = method(spec.method)
    budget = dataclasses.asdict(spec.budget)
    here = provenance.versions()
    return {"method": spec.method, "seed": int(spec.seed), "embodiment": spec.embodiment or embodiment,
            "reward_mode": spec.reward_mode or reward_mode,
            "budget": {k: budget[k] for k in _budget_keys(entry, spec.budget)},
            "settings": settings_dict(spec.resolved_settings), "task_file": {"sha256": task_sha256(spec.task)},
            "versions": {k: here[k] for k in IDENTITY_VERSIONS}}


def run_config(spec: RunSpec, batch: Sequence[int] | None = None) -> dict[str, Any]:
    """Everything a run depends on, as its ``config.json`` records it: ``task, method, label,
    seed, embodiment, reward_mode, budget, settings, task_file{path, sha256, content}, variant{label,
    method, sweep}, batch, versions{...}, machine{cores, processor}``. ``batch``: the seeds it was
    trained with in one batch (``{"seeds": [...]}``; ``null``: trained alone, by :func:`run_one`);
    not part of its identity (a seed's numbers do not depend on its batch-mates, but do on whether
    it was batched: see :mod:`safectrl.experiments.methods.sac_methods`)."""
    from safectrl import tasks

    ident = identity(spec)
    content = dataclasses.asdict(tasks.load(spec.task))
    sweep = None if spec.sweep is None else {"setting": spec.sweep[0], "value": spec.sweep[1]}
    return {"task": spec.task, "method": spec.method, "label": spec.label, "seed": int(spec.seed),
            "embodiment": ident["embodiment"], "reward_mode": ident["reward_mode"],
            "budget": dataclasses.asdict(spec.budget), "settings": ident["settings"],
            "task_file": {"path": str(tasks.resolve(spec.task).resolve()), "sha256": ident["task_file"]["sha256"],
                          "content": content},
            "variant": {"label": spec.label, "method": spec.method, "sweep": sweep},
            "batch": None if batch is None else {"seeds": [int(k) for k in batch]}, "versions": provenance.versions(), "machine": {"cores": os.cpu_count(), "processor": machine.cpu_model()}}


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(_flatten(v, key) if isinstance(v, dict) and v else {key: v})
    return out


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def identity_diff(recorded: dict[str, Any], requested: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(dotted key, old, new)`` for every key of ``requested`` (an :func:`identity`) whose value
    in ``recorded`` (a run's ``config.json``, or its identity) differs; a key the record lacks has
    the old value :data:`ABSENT`, and a setting the record has but ``requested`` lacks the new
    value :data:`ABSENT`. Empty: the run may be reused."""
    old, new = _flatten(recorded), _flatten(requested)
    diff = [(k, old.get(k, ABSENT), v) for k, v in new.items() if _plain(old.get(k, ABSENT)) != _plain(v)]
    diff += [(k, v, ABSENT) for k, v in old.items() if k.startswith("settings.") and k not in new
             and "settings" in requested]
    return sorted(diff)


# ---------------------------------------------------------------------------------------------
# A requested run against what is on disk


@dataclass(frozen=True)
class RunState:
    """A requested run against its folder: ``status`` is ``"new"`` (no folder), ``"incomplete"``
    (to be redone), ``"complete"`` (same identity: reused) or ``"changed"`` (complete, with a
    different identity: ``diff``). ``clash`` names both task files when the complete run is of
    another task file with the same name."""

    spec: RunSpec
    status: str
    diff: tuple[tuple[str, Any, Any], ...] = ()
    clash: str | None = None


def _recorded_task_path(cfg: dict[str, Any]) -> str:
    from safectrl import tasks

    path = (cfg.get("task_file") or {}).get("path")
    if path:
        return str(path)
    try:
        return str(tasks.resolve(cfg["task"]).resolve())
    except SafeCtrlError:
        return str(cfg["task"])


def run_state(spec: RunSpec) -> RunState:
    """Where ``spec``'s run stands (see :class:`RunState`)."""
    from safectrl import tasks

    store = spec.store
    if not store.complete:
        return RunState(spec, "incomplete" if store.path.exists() else "new")
    try:
        cfg = read_config(store.path)
    except ConfigError as exc:
        return RunState(spec, "changed", (("config.json", f"unreadable: {exc}", "a run's config"),))
    diff = tuple(identity_diff(cfg, identity(spec)))
    if not diff:
        return RunState(spec, "complete")
    clash = None
    old_path, new_path = _recorded_task_path(cfg), str(tasks.resolve(spec.task).resolve())
    if old_path != new_path and any(k == "task_file.sha256" for k, _, _ in diff):
        clash = (f"task files {old_path} and {new_path} are both named {task_label(spec.task)!r}: their runs "
                 f"would share {store.path}, which holds a complete run of the first. Rename one of the files, "
                 "or give the other its own --out folder")
    return RunState(spec, "changed", diff, clash)


def check_grid(specs: Iterable[RunSpec]) -> None:
    """A ConfigError if two runs of a grid would share a folder with different identities (two
    task files of the same name, or one label given two different settings)."""
    from safectrl import tasks

    seen: dict[Path, tuple[RunSpec, dict[str, Any]]] = {}
    for spec in specs:
        path = spec.store.path.resolve()
        ident = identity(spec)
        if path in seen and seen[path][1] != ident:
            other = seen[path][0]
            a, b = tasks.resolve(other.task).resolve(), tasks.resolve(spec.task).resolve()
            if a != b:
                raise ConfigError(f"task files {a} and {b} are both named {task_label(spec.task)!r}: their runs "
                                  f"would share the folder {path}. Rename one of the files")
            keys = ", ".join(k for k, _, _ in identity_diff(seen[path][1], ident))
            raise ConfigError(f"two runs of the grid are both {spec.name} but differ in {keys}: give each "
                              "variant its own label")
        seen[path] = (spec, ident)


def plan(specs: Iterable[RunSpec]) -> list[RunState]:
    """Every run's :class:`RunState`, after :func:`check_grid`; a ConfigError (naming both task
    files) if a complete run was made from another task file of the same name. ``compare`` stops
    before running anything when a state is ``"changed"`` (see :func:`describe_changes`)."""
    specs = list(specs)
    check_grid(specs)
    states = [run_state(s) for s in specs]
    clashes = [s.clash for s in states if s.clash]
    if clashes:
        raise ConfigError(clashes[0] + (f" ({len(clashes) - 1} more runs alike)" if len(clashes) > 1 else ""))
    return states


def describe_changes(states: Iterable[RunState], *, limit: int = 20) -> str:
    """The runs whose recorded identity differs from the requested one, each with its keys (old
    -> new), and how to proceed."""
    changed = [s for s in states if s.status == "changed"]
    lines = [f"{len(changed)} complete run(s) were made with other settings than requested:"]
    for s in changed[:limit]:
        lines.append(f"  {s.spec.name}: " + "; ".join(f"{k}: {_short(o)} -> {_short(n)}" for k, o, n in s.diff))
    if len(changed) > limit:
        lines.append(f"  ... and {len(changed) - limit} more")
    lines.append("Nothing was run. Use a new --out folder, give the new settings a variant label of their own, "
                 "or pass --redo-changed to rerun those runs (the old ones are moved to _replaced/, not deleted).")
    return "\n".join(lines)


def _short(v: Any) -> str:
    text = v if v == ABSENT else repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def set_aside(spec: RunSpec) -> Path:
    """Move ``spec``'s run folder to ``<root>/_replaced/<task>/<label>/seed=<k>-<UTC time>/``
    (outside what the result store scans) so that the run is done afresh; returns the new place."""
    store = spec.store
    claim = store.claim()  # never move a run another process is writing
    if claim is None:
        raise ConfigError(f"{spec.name} is held by {describe_owner(store.holder())}: it cannot be set aside for "
                          "--redo-changed while that process runs; wait for it or stop it, then rerun")
    try:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
        target = Path(spec.root) / "_replaced" / task_label(spec.task) / spec.label / f"seed={spec.seed}-{stamp}"
        target.parent.mkdir(parents=True, exist_ok=True)
        store.path.rename(target)
    finally:
        store.release()
    return target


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

    The run's lock (:meth:`~safectrl.experiments.results.RunStore.claim`) is held from the check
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
            return _result(spec, "failed", error=f"{type(exc).__name__}: {exc}"), {}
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
        except Exception as exc:  # the shared training failed: every seed of it records it (and starts afresh)
            resume.unlink(missing_ok=True)
            return {**out, **{i: {**_failed(spec, exc, t0), **notes} for i, spec, notes in live}}
        finally:
            BATCH_CHECKPOINT.reset(token)
        share = (time.perf_counter() - t0) / len(live)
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
    when its training fails."""
    first = specs[0]
    return checkpoint_file(first.root, f"{task_label(first.task)}-{first.label}",
                           [run_config(spec, batch=seeds) for spec in specs])


def _evaluations(spec: RunSpec, act: Any, suffix: str = "") -> list[dict[str, Any]]:
    b = spec.budget
    env = make_env(spec)
    rows = [{**r, "phase": "eval" + suffix} for r in rollout(act, env, b.eval_episodes, spec.seed, b.eval_horizon,
                                                               desc="eval" + suffix)]
    rows += [{**r, "phase": "perturbed" + suffix} for r in rollout(act, env, b.perturbed_episodes, spec.seed + 1,
                                                                     b.eval_horizon, desc="perturbed" + suffix,
                                                                     **PERTURBATION)]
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
    spec.store.fail(exc)
    return _result(spec, "failed", error=f"{type(exc).__name__}: {exc}", seconds=time.perf_counter() - t0)


__all__ = ["ABSENT", "PACKAGES", "RunState", "check_grid", "check_spec", "describe_changes",
           "episode_table", "identity", "identity_diff", "plan", "run_config", "run_job", "run_one", "run_state",
           "set_aside", "versions", "code_changes", "IDENTITY_VERSIONS"]

"""What a run records and how a finished run is recognised.

A run's ``config.json`` (:func:`run_config`) records everything it depends on. Its
**identity** (:func:`identity`) is the part that must match for a complete run to be reused:
the method, seed, embodiment, reward mode, the resolved settings, the task file's content hash
and the budget fields the method uses. A complete run whose recorded identity differs from the
requested one is never skipped silently nor overwritten: :func:`run_state` says ``"changed"``
with the differences, and :func:`plan` lets ``compare`` stop before running anything
(:func:`describe_changes` says what differs and how to proceed; :func:`set_aside` moves such a
run out of the way, nothing deleted, for ``--redo-changed``).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable

from safectrl import machine
from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.store import provenance
from safectrl.experiments.catalogue import Method, imported, method
from safectrl.store.locking import describe_owner
from safectrl.store.provenance import IDENTITY_VERSIONS
from safectrl.store.results import task_label
from safectrl.experiments.settings import settings_dict
from safectrl.experiments.spec import RunSpec
from safectrl.store.results import read_config
from safectrl.experiments.stage_store import task_sha256

ABSENT = "<not recorded>"
"""The old value :func:`identity_diff` gives a key that a run's ``config.json`` does not have."""

def _budget_keys(entry: Method, budget: Any) -> list[str]:
    """The budget fields a method's runs depend on (the others are left out of its identity, so
    that, say, more guide steps do not mark UN's runs as changed)."""
    keys = {"eval_episodes", "perturbed_episodes", "eval_horizon"}
    if budget.stall_window:  # absent from the runs recorded before the rule (which never ended early)
        keys |= {"stall_window", "stall_distance"}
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
        if budget.critic_explorer != "guide":  # absent from the runs recorded before the field
            keys.add("critic_explorer")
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
    uses and the :data:`IDENTITY_VERSIONS` of python and the libraries; for a method of the user's
    own also ``method_from`` (its import path) and ``method_code`` (its package's version and
    its source files' sha256: :func:`~safectrl.experiments.method_code.code_identity`), so that a
    run of a changed method is "changed". Keys and nesting are those of ``config.json``."""
    embodiment, reward_mode = _task_defaults(spec.task)
    entry = method(spec.method, spec.method_from)
    budget = dataclasses.asdict(spec.budget)
    here = provenance.versions()
    return {"method": spec.method, **_own_method(spec), "seed": int(spec.seed),
            "embodiment": spec.embodiment or embodiment, "reward_mode": spec.reward_mode or reward_mode,
            "budget": {k: budget[k] for k in _budget_keys(entry, spec.budget)},
            "settings": settings_dict(spec.resolved_settings), "task_file": {"sha256": task_sha256(spec.task)},
            "versions": {k: here[k] for k in IDENTITY_VERSIONS}}


def _own_method(spec: RunSpec) -> dict[str, Any]:
    """``method_from`` and ``method_code`` of a method of the user's own; nothing for a built-in
    (whose record stays what it was before such methods existed)."""
    if spec.method_from is None:
        return {}
    found = imported(spec.method, spec.method_from, where=f"run {spec.name}")
    return {"method_from": spec.method_from, "method_code": dict(found.code)}


def run_config(spec: RunSpec, batch: Sequence[int] | None = None) -> dict[str, Any]:
    """Everything a run depends on, as its ``config.json`` records it: ``task, method, label,
    seed, embodiment, reward_mode, budget, settings, task_file{path, sha256, content}, variant{label,
    method, sweep}, batch, versions{...}, machine{cores, processor}`` and, for a method of the
    user's own, ``method_from`` and ``method_code`` (after ``method``). ``batch``: the seeds it was
    trained with in one batch (``{"seeds": [...]}``; ``null``: trained alone, by :func:`run_one`);
    not part of its identity (a seed's numbers do not depend on its batch-mates: a batch of one
    is the seed alone)."""
    from safectrl import tasks

    ident = identity(spec)
    content = dataclasses.asdict(tasks.load(spec.task))
    sweep = None if spec.sweep is None else {"setting": spec.sweep[0], "value": spec.sweep[1]}
    own = {k: ident[k] for k in ("method_from", "method_code") if k in ident}
    return {"task": spec.task, "method": spec.method, **own, "label": spec.label, "seed": int(spec.seed),
            "embodiment": ident["embodiment"], "reward_mode": ident["reward_mode"],
            "budget": dataclasses.asdict(spec.budget), "settings": ident["settings"],
            "task_file": {"path": str(tasks.resolve(spec.task).resolve()), "sha256": ident["task_file"]["sha256"],
                          "content": content},
            "variant": {"label": spec.label, "method": spec.method, "sweep": sweep},
            "batch": None if batch is None else {"seeds": [int(k) for k in batch]}, "versions": provenance.versions(),
            "machine": {"cores": os.cpu_count(), "processor": machine.cpu_model()}}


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


def blocked_folder(spec: RunSpec) -> str | None:
    """Why ``spec``'s run folder cannot be made or written (an entry on its way below the root,
    or the folder itself, that is not a folder: a plain file where the run belongs), or None."""
    root, path = Path(spec.root), spec.store.path
    for part in [*reversed(path.relative_to(root).parents[:-1]), path.relative_to(root)]:
        entry = root / part
        if entry.exists() or entry.is_symlink():
            if not entry.is_dir():
                kind = "a plain file" if entry.is_file() else "not a folder"
                return f"{entry} is {kind}, where {'the run' if entry == path else 'its folder'} belongs"
        else:
            return None
    return None


def check_folders(specs: Sequence[RunSpec]) -> None:
    """A ConfigError naming every run of the grid whose folder cannot be made or written
    (:func:`blocked_folder`), before anything runs: nothing is deleted to make room."""
    blocked = [why for why in (blocked_folder(s) for s in specs) if why]
    if blocked:
        more = f" (and {len(blocked) - 3} more)" if len(blocked) > 3 else ""
        raise ConfigError(f"{len(blocked)} run(s) cannot be written: {'; '.join(blocked[:3])}{more}. Nothing was "
                          "run: move those entries away (safectrl deletes nothing it did not write) and rerun")


def plan(specs: Iterable[RunSpec]) -> list[RunState]:
    """Every run's :class:`RunState`, after :func:`check_grid` and :func:`check_folders`; a
    ConfigError (naming both task files) if a complete run was made from another task file of
    the same name. ``compare`` stops before running anything when a state is ``"changed"`` (see
    :func:`describe_changes`)."""
    specs = list(specs)
    check_grid(specs)
    check_folders(specs)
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
    if any(k.startswith(("method_code.", "method_from")) for s in changed for k, _, _ in s.diff):
        lines.append("(method_code, method_from: the source files or the import path of a method of your own are not "
                     "those that made those runs; their numbers are the old code's)")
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


__all__ = ["ABSENT", "RunState", "blocked_folder", "check_folders", "check_grid", "describe_changes", "identity",
           "identity_diff", "plan", "run_config", "run_state", "set_aside"]

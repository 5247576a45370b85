"""Where a shared stage is kept and how its folder is trusted: the stage's key and folder, its
lock, its seal, its verification, setting a damaged one aside, and the state of every stage.

A stage lives under ``<root>/_shared/<task>/seed=<k>/<stage>-<key>/``, the key a hash of all it
depends on (its payload: :func:`~safectrl.experiments.guide_stage.guide_payload`,
:func:`~safectrl.experiments.critic_stage.critic_payload`), and is computed behind its lock.
It is sealed as a run is (:func:`~safectrl.store.sealing.write_seal`: ``DONE``, written
last, lists the size and sha256 of its files, :data:`STAGE_FILES` among them) and verified under
its lock each time a run enters it (:func:`prepare`). A sealed stage is reused; one with an
old-format ``DONE`` (a bare summary) is reused and sealed when its files are all there and load;
a stage whose computation was stopped is resumed when the stage says its leftovers load;
anything else (a corrupt stage, one only partly kept) is moved to
``<root>/_replaced/_shared/...`` and recomputed, said in one line on stderr.
:func:`scan_stages` gives every stage's state (``safectrl status`` lists them).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import shutil
import sys
from collections.abc import Callable
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

from safectrl.store import locking
from safectrl.store.results import RUN_ENTRY, RunStatus, entry_problem, task_label, unreadable
from safectrl.store.sealing import Verdict, check_legacy_stage, forget, verify_folder, write_seal

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec

STAGES = ("guide", "critic")
"""The shared stages a catalogue entry may need."""

STAGE_FILES: dict[str, tuple[str, ...]] = {"guide": ("checkpoint.pt", "episodes.parquet"),
                                           "critic": ("critic.pt", "transitions.npz")}
"""The files each stage's ``DONE`` must list: what a run that reuses the stage reads."""

STAGE_EPISODES: dict[str, str] = {"guide": "guide", "critic": "critic_exploration"}
"""The ``method`` of each stage's own episode rows (phase ``pretrain``, its ``episodes.parquet``):
the guide's training episodes, the critic's exploration episodes. Not required files: a critic
stage sealed before its exploration was recorded has none (the report says "not recorded")."""

PUBLISHED_WITHOUT = ("checkpoint.pt", "transitions.npz")
"""A stage's large files, which publishing leaves out (``scripts/publish_runs.py``): a published
copy copied back into a grid folder lacks them, which is no damage, and is named as such."""


# ---------------------------------------------------------------------------------------------
# A stage's key and folder


def task_sha256(task: str) -> str:
    """The sha256 of a task file's bytes (``task``: a built-in name or a path)."""
    from safectrl import tasks

    return hashlib.sha256(tasks.resolve(task).read_bytes()).hexdigest()


def stage_choices(spec: RunSpec) -> tuple[str | None, str | None]:
    """The run's embodiment and reward mode as the shared stages' keys name them: None for the
    task's default (how an experiment that does not set them names it), the name otherwise. A
    run's config records the resolved value (``point``, ``geodesic``); keyed as written, a spec
    read back from a run (:func:`~safectrl.experiments.spec.spec_from_run`) would miss the stages
    its run used, and whatever loads its controllers would train them again."""
    default_embodiment, default_mode = _task_defaults(str(spec.task), task_sha256(spec.task))
    embodiment = None if spec.embodiment in (None, default_embodiment) else spec.embodiment
    reward_mode = None if spec.reward_mode in (None, default_mode) else spec.reward_mode
    return embodiment, reward_mode


@functools.lru_cache(maxsize=64)
def _task_defaults(task: str, sha256: str) -> tuple[str, str]:
    """A task file's default embodiment and reward mode, read once per file content (``sha256``:
    an edited file is read again); a grid's estimate asks for every run's stages."""
    from safectrl import tasks

    spec = tasks.load(task)
    return spec.default_embodiment, spec.reward.mode


def _key(payload: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


def shared_dir(spec: RunSpec, stage: str, payload: dict[str, Any]) -> Path:
    """The folder of ``spec``'s ``stage`` keyed by ``payload``: ``_shared/<task>/seed=<k>/<stage>-<key>``."""
    return Path(spec.root) / "_shared" / task_label(spec.task) / f"seed={spec.seed}" / f"{stage}-{_key(payload)}"


def stage_name(folder: Path) -> str:
    """A stage folder's name below its comparison root, ``_shared/<task>/seed=<k>/<stage>-<key>``:
    what its ``DONE`` seals (the same wherever the root is moved)."""
    return "/".join(Path(folder).parts[-4:])


@contextmanager
def locked(folder: Path) -> Iterator[None]:
    """Hold the stage's lock (:mod:`~safectrl.store.locking`: waits for another process
    computing it; its pid file tells ``status`` who)."""
    if locking.held_here(folder):
        yield
        return
    with locking.acquire(folder, wait=True):
        yield


# ---------------------------------------------------------------------------------------------
# Sealing, verifying and setting aside a stage's folder


def _required(folder: Path) -> tuple[str, ...] | None:
    """The files a stage folder's ``DONE`` must list (by its name, ``<stage>-<key>``)."""
    return STAGE_FILES.get(Path(folder).name.split("-", 1)[0])


def verify_stage(folder: Path) -> Verdict:
    """Whether the stage's ``DONE`` verifies (``sealed``), is of the old format (``unverified``,
    :func:`~safectrl.store.sealing.check_legacy_stage`), is ``absent`` or ``corrupt``."""
    folder = Path(folder)
    required = _required(folder)
    if required is None:
        return Verdict("corrupt", f"{folder.name} is not a stage folder (<stage>-<key>, a stage of {STAGES})")
    return verify_folder(folder, stage_name(folder), required=required,
                         legacy=lambda f, _name: check_legacy_stage(f, required))


def stage_content(folder: Path) -> list[Path]:
    """Everything in a stage folder but its lock and pid file."""
    return [e for e in folder.iterdir() if e.name not in (locking.LOCK_FILE, locking.OWNER_FILE)]


def _say(text: str) -> None:
    print(f"safectrl: {text}", file=sys.stderr, flush=True)


def set_aside(folder: Path, why: str) -> Path:
    """Under the stage's lock: move its files (not the lock) to
    ``<root>/_replaced/_shared/<task>/seed=<k>/<stage>-<key>-<UTC time>/``, nothing deleted, and
    say so. A file of the stage that ``why`` names by its path is named where it is now."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    target = folder.parents[3] / "_replaced" / Path(stage_name(folder)).parent / f"{folder.name}-{stamp}"
    target.mkdir(parents=True)
    for entry in sorted(stage_content(folder), key=lambda e: -len(e.name)):  # the longest name first
        os.replace(entry, target / entry.name)
        why = why.replace(str(entry), str(target / entry.name))
    forget(folder)
    _say(f"shared stage {stage_name(folder)}: {why}: set aside to {target}; recomputing it")
    return target


def prepare(folder: Path, resumable: Callable[[], bool] | None = None) -> Verdict | None:
    """Under the stage's lock: the verdict of a stage to reuse (sealed, or an old-format ``DONE``
    whose files are all there and read back), else None with the folder ready to compute into:
    empty (what was there set aside), or holding a checkpoint to resume when ``resumable()`` says
    it loads (no ``DONE``: the computation was stopped)."""
    # left by a process killed while it reused the stage or wrote a file of it (an atomic write's
    # temporary, safectrl.io): every writer holds this lock, so none is alive
    for stale in [*folder.glob(".*.reuse-*"), *folder.glob(".*.tmp")]:
        stale.unlink(missing_ok=True)
    forget(folder)
    verdict = verify_stage(folder)
    if verdict.state == "sealed" or (verdict.state == "unverified"
                                     and all((folder / f).is_file() for f in _required(folder) or ())):
        return verdict
    if verdict.state == "absent":
        if not stage_content(folder):
            return None
        if resumable is not None and resumable():
            _say(f"shared stage {stage_name(folder)}: no DONE (stopped before its seal): "
                 "its checkpoint is finished, kept and sealed")
            return None
        set_aside(folder, "no DONE (stopped while computed)")
    else:
        set_aside(folder, _why(verdict))
    return None


def _why(verdict: Verdict) -> str:
    why = f"{verdict.state} ({verdict.reason})"
    if verdict.state == "corrupt" and verdict.reason in {f"{f} is missing" for f in PUBLISHED_WITHOUT}:
        return f"{why}, as in a published copy, which keeps a stage's small files only"
    return why


def seal(folder: Path, summary: dict[str, Any], verdict: Verdict | None = None) -> None:
    """Seal the stage (``verdict``: of an old-format stage just loaded, whose summary is kept)."""
    name = stage_name(folder)
    if verdict is None:
        write_seal(folder, name, summary, required=_required(folder) or ())
        return
    if verdict.state == "sealed":
        return
    try:
        old = json.loads((folder / "DONE").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        old = {}
    write_seal(folder, name, old if isinstance(old, dict) else {}, required=_required(folder) or (),
               sealed_from="an old-format DONE, after loading the stage")
    _say(f"shared stage {name}: an old DONE without checksums, its files load: reused and sealed now")


@contextmanager
def reading_link(path: Path) -> Iterator[Path]:
    """A hidden hard link to ``path`` (a copy where links are impossible): SAC, "resuming" a finished
    run from it, rewrites the checkpoint by an atomic rename onto the link's name, never the
    sealed file."""
    link = path.with_name(f".{path.stem}.reuse-{os.getpid()}{path.suffix}")
    link.unlink(missing_ok=True)
    try:
        os.link(path, link)
    except OSError:
        shutil.copy2(path, link)
    try:
        yield link
    finally:
        link.unlink(missing_ok=True)


STAGE_ENTRY = re.compile(rf"({'|'.join(STAGES)})-[0-9a-f]{{12}}")
"""The name of a stage's folder, ``<stage>-<key>`` (:func:`shared_dir`)."""


def scan_stages(root: str | Path) -> list[RunStatus]:
    """Every shared stage folder below ``root`` with its state: ``complete`` (sealed), ``unverified``
    (an old-format DONE), ``corrupt`` (the reason), ``running`` (held by a live process, in
    ``holder``), ``interrupted`` (files but no DONE) or ``unreadable`` (an entry where a stage or a
    seed's stages belong that is not a folder that can be read: why)."""
    out = []
    for entry in sorted(Path(root).glob("_shared/*/seed=*")):
        problem = entry_problem(entry) if RUN_ENTRY.fullmatch(entry.name) else None
        if problem is not None:
            out.append(unreadable(entry, problem))
    for folder in sorted(Path(root).glob("_shared/*/seed=*/*")):
        problem = entry_problem(folder) if (STAGE_ENTRY.fullmatch(folder.name) or folder.is_dir()) else None
        if problem is not None:
            out.append(unreadable(folder, problem))
            continue
        if not folder.is_dir():
            continue
        if not any(not e.name.startswith(".") for e in folder.iterdir()):
            continue  # only a lock
        verdict = verify_stage(folder)
        owner = None if verdict.ok else locking.holder(folder)
        if verdict.ok:
            state = "complete" if verdict.state == "sealed" else "unverified"
            out.append(RunStatus(folder, True, False, state, verdict.reason))
        elif owner is not None:
            out.append(RunStatus(folder, False, False, "running", f"held by {locking.describe_owner(owner)}", owner))
        elif verdict.state == "corrupt":
            out.append(RunStatus(folder, False, False, "corrupt", verdict.reason))
        else:
            out.append(RunStatus(folder, False, False, "interrupted", "no DONE: stopped while it was computed"))
    return out

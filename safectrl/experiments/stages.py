"""The shared pretraining stages: the guiding policy (SAC on randomised targets, constraints
ignored, paper IV-A) and the constraint critic learned from its transitions.

Each stage is computed once per task, seed and everything it depends on (its cache key: see
:func:`guide_payload` and :func:`critic_payload`, the task file's content hash among them), under
``<root>/_shared/<task>/seed=<k>/<stage>-<key>/``, behind a lock, and reused by every method
that needs it (the catalogue entry's ``stages``).

A stage is sealed as a run is (:func:`~safectrl.experiments.sealing.write_seal`: ``DONE``, written
last, lists the size and sha256 of its files, :data:`STAGE_FILES` among them) and verified under its
lock each time a run enters it (:func:`verify_stage`). A sealed stage is reused; one with an
old-format ``DONE`` (a bare summary) is reused and sealed when its files are all there and load;
a guiding policy whose checkpoint was written but not its ``DONE`` (a stop between the two) is
finished from that checkpoint when it loads. Guides trained in a seed batch keep the batch's
checkpoint while they train (``<root>/_resume/``, :func:`_guides_checkpoint`) and a stop
resumes it to the same numbers; a guide trained alone and a critic do not. Anything else
(a corrupt stage, one only partly kept, a checkpoint that does not load) is moved to
``<root>/_replaced/_shared/...`` and recomputed, said in one line on stderr.
:func:`scan_stages` gives every stage's state (``safectrl status`` lists them).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import sys
import time
import zipfile
from contextlib import ExitStack, contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from safectrl import progress
from safectrl.errors import ConfigError, ModelError
from safectrl.experiments import locking
from safectrl.experiments.episodes import make_env, normalise_records
from safectrl.experiments.results import EPISODE_COLUMNS, RunStatus, episodes_frame, task_label
from safectrl.experiments.sealing import Verdict, check_legacy_stage, forget, verify_folder, write_seal
from safectrl.io import atomic_path


def task_sha256(task: str) -> str:
    """The sha256 of a task file's bytes (``task``: a built-in name or a path)."""
    from safectrl import tasks

    return hashlib.sha256(tasks.resolve(task).read_bytes()).hexdigest()


def _key(payload: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """Hold the stage's lock (:mod:`~safectrl.experiments.locking`: waits for another process
    computing it; its pid file tells ``status`` who)."""
    if locking.held_here(folder):
        yield
        return
    with locking.acquire(folder, wait=True):
        yield


def shared_dir(spec: Any, stage: str, payload: dict[str, Any]) -> Path:
    return Path(spec.root) / "_shared" / task_label(spec.task) / f"seed={spec.seed}" / f"{stage}-{_key(payload)}"


# ---------------------------------------------------------------------------------------------
# Sealing, verifying and setting aside a stage's folder


STAGE_FILES: dict[str, tuple[str, ...]] = {"guide": ("checkpoint.pt", "episodes.parquet"),
                                           "critic": ("critic.pt", "transitions.npz")}
"""The files each stage's ``DONE`` must list: what a run that reuses the stage reads."""


def stage_name(folder: Path) -> str:
    """A stage folder's name below its comparison root, ``_shared/<task>/seed=<k>/<stage>-<key>``:
    what its ``DONE`` seals (the same wherever the root is moved)."""
    return "/".join(Path(folder).parts[-4:])


def _required(folder: Path) -> tuple[str, ...] | None:
    """The files a stage folder's ``DONE`` must list (by its name, ``<stage>-<key>``)."""
    return STAGE_FILES.get(Path(folder).name.split("-", 1)[0])


def verify_stage(folder: Path) -> Verdict:
    """Whether the stage's ``DONE`` verifies (``sealed``), is of the old format (``unverified``,
    :func:`~safectrl.experiments.sealing.check_legacy_stage`), is ``absent`` or ``corrupt``."""
    folder = Path(folder)
    required = _required(folder)
    if required is None:
        return Verdict("corrupt", f"{folder.name} is not a stage folder (<stage>-<key>, a stage of {STAGES})")
    return verify_folder(folder, stage_name(folder), required=required,
                         legacy=lambda f, _name: check_legacy_stage(f, required))


def _content(folder: Path) -> list[Path]:
    """Everything in a stage folder but its lock and pid file."""
    return [e for e in folder.iterdir() if e.name not in (locking.LOCK_FILE, locking.OWNER_FILE)]


def _say(text: str) -> None:
    print(f"safectrl: {text}", file=sys.stderr, flush=True)


def _set_aside(folder: Path, why: str) -> Path:
    """Under the stage's lock: move its files (not the lock) to
    ``<root>/_replaced/_shared/<task>/seed=<k>/<stage>-<key>-<UTC time>/``, nothing deleted."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
    target = folder.parents[3] / "_replaced" / Path(stage_name(folder)).parent / f"{folder.name}-{stamp}"
    target.mkdir(parents=True)
    for entry in _content(folder):
        os.replace(entry, target / entry.name)
    forget(folder)
    _say(f"shared stage {stage_name(folder)}: {why}: set aside to {target}; recomputing it")
    return target


def _prepare(folder: Path, resumable: Any = None) -> Verdict | None:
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
        if not _content(folder):
            return None
        if resumable is not None and resumable():
            _say(f"shared stage {stage_name(folder)}: no DONE (stopped before its seal): its checkpoint is finished, kept and sealed")
            return None
        _set_aside(folder, "no DONE (stopped while computed)")
    else:
        _set_aside(folder, _why(verdict))
    return None


PUBLISHED_WITHOUT = ("checkpoint.pt", "transitions.npz")
"""A stage's large files, which publishing leaves out (``scripts/publish_runs.py``): a published
copy copied back into a grid folder lacks them, which is no damage, and is named as such."""


def _why(verdict: Verdict) -> str:
    why = f"{verdict.state} ({verdict.reason})"
    if verdict.state == "corrupt" and verdict.reason in {f"{f} is missing" for f in PUBLISHED_WITHOUT}:
        return f"{why}, as in a published copy, which keeps a stage's small files only"
    return why


def _seal(folder: Path, summary: dict[str, Any], verdict: Verdict | None = None) -> None:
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
def _reading_link(path: Path) -> Iterator[Path]:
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


def scan_stages(root: str | Path) -> list[RunStatus]:
    """Every shared stage folder below ``root`` with its state: ``complete`` (sealed), ``unverified``
    (an old-format DONE), ``corrupt`` (the reason), ``running`` (held by a live process, in
    ``holder``) or ``interrupted`` (files but no DONE)."""
    out = []
    for folder in sorted(p for p in Path(root).glob("_shared/*/seed=*/*") if p.is_dir()):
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


# ---------------------------------------------------------------------------------------------
# The guiding policy


def guide_config(spec: Any) -> Any:
    """The guiding policy's SAC: the budget's ``guide_steps`` and network width."""
    from safectrl.rl.sac import SACConfig

    b = spec.budget
    return SACConfig(seed=spec.seed, total_steps=b.guide_steps, hidden_sizes=(b.hidden, b.hidden),
                     learning_starts=min(1000, b.guide_steps // 10), buffer_size=b.guide_steps)


def guide_cap(spec: Any) -> int | None:
    """The guiding policy's training-episode cap: ``guide_horizon``, else ``train_horizon``."""
    b = spec.budget
    return b.guide_horizon if b.guide_horizon is not None else b.train_horizon


def stage_choices(spec: Any) -> tuple[str | None, str | None]:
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


def guide_payload(spec: Any, cfg: Any = None) -> dict[str, Any]:
    """What the guiding policy depends on (its cache key): the task file's content, embodiment,
    reward (:func:`stage_choices`), SAC config and, when the budget caps its training episodes,
    that cap (the task's own horizon otherwise)."""
    embodiment, reward_mode = stage_choices(spec)
    payload = {"stage": "guide", "task_sha256": task_sha256(spec.task), "embodiment": embodiment,
               "reward_mode": reward_mode,
               "config": dataclasses.asdict(cfg if cfg is not None else guide_config(spec))}
    cap = guide_cap(spec)
    if cap is not None:
        payload["train_horizon"] = cap
    if spec.budget.guide_batched:  # the key guides trained in batches have had since they were
        payload["trainer"] = "batched-3"  # 3: StackedAdam (a seed's numbers the same in any batch)
    return payload


def _guide_env_fn(spec: Any) -> Any:
    return lambda: make_env(spec, randomize_target=True, training=True, horizon=guide_cap(spec))


def _write_batched_guide(folder: Path, spec: Any, cfg: Any, result: Any, seeds: list[int]) -> None:
    """Under the stage's lock: a guide trained in a seed batch, written as a finished one-seed SAC
    run's checkpoint (actor, critics, entropy coefficient, replay buffer, episodes; fresh
    optimiser states: a finished guide is only read back), its episodes, and the seal."""
    from safectrl.rl.common import action_bounds, flat_obs_dim, rng_states, save_checkpoint
    from safectrl.rl.sac import SACLearner

    env = _guide_env_fn(spec)()
    low, high = action_bounds(env.action_space)
    learner = SACLearner(flat_obs_dim(env.observation_space), len(low), low, high, cfg)
    env.close()
    learner.actor.load_state_dict(result.modules["actor"].state_dict())
    learner.qf.load_state_dict(result.modules["qf"].state_dict())
    learner.qf_target.load_state_dict(result.modules["qf_target"].state_dict())
    if result.records and "alpha" in result.records[-1]:
        with torch.no_grad():
            learner.log_alpha.fill_(math.log(result.records[-1]["alpha"]))
    path = folder / "checkpoint.pt"
    save_checkpoint(path, "sac", dataclasses.replace(cfg, checkpoint_path=str(path)), {
        "learner": learner.state_dict(), "buffer": result.replay_buffer.state_dict(), "step": result.total_steps,
        "episode": len(result.records), "records": result.records, "updates": result.updates,
        "rng": rng_states(np.random.default_rng(np.random.SeedSequence([spec.seed, 0x5AFE]))),
        "wall_time": result.wall_time})
    _write_guide_episodes(folder, spec, result)
    _seal(folder, {"episodes": len(result.records), "seconds": result.wall_time, "batch_seeds": seeds})


def _write_guide_episodes(folder: Path, spec: Any, result: Any) -> None:
    rows = [{k: v for k, v in r.items() if k in EPISODE_COLUMNS} for r in normalise_records(result.records, "pretrain")]
    frame = episodes_frame(rows, task=task_label(spec.task), method="guide", seed=spec.seed)
    with atomic_path(folder / "episodes.parquet") as tmp:
        frame.to_parquet(tmp, index=False)


def _train_guides_together(spec: Any, cfg: Any, folder: Path) -> None:
    """Under ``spec``'s stage lock, its guide missing: train it together with the guides of the
    other seeds of its grid (``spec.stage_seeds``, with ``budget.guide_batched``) that are missing
    too and that no other process holds (taken without waiting), one
    :func:`~safectrl.rl.batched_sac.train_batched` batch (of one without them), and write each. A seed's guide does not depend on its batch-mates, so who computes which changes
    no number."""
    from safectrl.experiments.resume import CHECKPOINT_EVERY
    from safectrl.rl.batched_sac import train_batched

    members = [(spec, folder)]
    with ExitStack() as held:
        for seed in spec.stage_seeds if spec.budget.guide_batched else ():
            if int(seed) == int(spec.seed):
                continue
            other = dataclasses.replace(spec, seed=int(seed))
            other_folder = shared_dir(other, "guide", guide_payload(other))
            claim = locking.acquire(other_folder, wait=False)
            if claim is None:
                continue  # another process computes (or reads) it
            held.enter_context(claim)
            if _prepare(other_folder) is None and not _content(other_folder):
                members.append((other, other_folder))
        seeds = [int(m.seed) for m, _ in members]
        resume = _guides_checkpoint(spec, cfg, seeds)
        batch_cfg = dataclasses.replace(cfg, checkpoint_path=str(resume), checkpoint_every=CHECKPOINT_EVERY)
        with progress.stage("guide" if len(seeds) == 1 else f"guide x{len(seeds)}"):
            try:
                results = train_batched([_guide_env_fn(m) for m, _ in members], batch_cfg, seeds)
            except Exception:  # a failure starts afresh next time; a stop (not an Exception) resumes
                resume.unlink(missing_ok=True)
                raise
        for (member, member_folder), result in zip(members, results):
            _write_batched_guide(member_folder, member, dataclasses.replace(cfg, seed=int(member.seed)), result, seeds)
        resume.unlink(missing_ok=True)


def _guides_checkpoint(spec: Any, cfg: Any, seeds: list[int]) -> Path:
    """Where a batch of guides keeps its checkpoint while it trains:
    ``<root>/_resume/<task>-guides-<key>.pt``, the key a hash of the guide's payload (its cache
    key, without the seed) and the batch's seeds: what the stage itself is keyed by (as a finished
    guide is reused by another commit of the code, a stopped batch is resumed by one); removed once
    the guides are written."""
    from safectrl.experiments.resume import checkpoint_file

    return checkpoint_file(spec.root, f"{task_label(spec.task)}-guides",
                           {"guide": guide_payload(dataclasses.replace(spec, seed=0), dataclasses.replace(cfg, seed=0)),
                            "seeds": seeds})


def guiding_run(spec: Any) -> Any:
    """The guiding policy's SAC run (a :class:`~safectrl.rl.common.TrainResult`: its actor and
    critics), cached per task and seed.

    The stage's own episodes (phase ``pretrain``, method ``guide``) and its wall time are written
    to its shared folder, whichever run computed it; every run that uses it gets the same networks.
    It is trained in one :func:`~safectrl.rl.batched_sac.train_batched` batch with the missing
    guides of its grid's other seeds (``budget.guide_batched``), or alone (a batch of one: the same
    numbers), and kept as a finished one-seed SAC checkpoint."""
    cfg = guide_config(spec)
    folder = shared_dir(spec, "guide", guide_payload(spec, cfg))
    checkpoint = folder / "checkpoint.pt"

    def loads() -> bool:
        try:
            finished_guide(spec, cfg, checkpoint)
        except (ModelError, ConfigError):
            return False
        return True

    with _locked(folder):
        verdict = _prepare(folder, loads if checkpoint.is_file() else None)
        if verdict is not None:
            try:
                with _reading_link(checkpoint) as link:  # a finished run: loads, trains nothing
                    result = finished_guide(spec, cfg, link)
            except (ModelError, ConfigError) as exc:
                _set_aside(folder, f"its checkpoint does not load ({exc})")
            else:
                _seal(folder, {}, verdict)
                return result
        if checkpoint.is_file():  # finished, stopped before its seal: sealed now
            result = finished_guide(spec, cfg, checkpoint)
            _write_guide_episodes(folder, spec, result)
            _seal(folder, {"episodes": len(result.records), "seconds": result.wall_time})
            return result
        _train_guides_together(spec, cfg, folder)
        return finished_guide(spec, cfg, checkpoint)


def finished_guide(spec: Any, cfg: Any, path: Path) -> Any:
    """The finished guide kept in ``path`` (a one-seed SAC checkpoint of ``cfg``) as a
    :class:`~safectrl.rl.common.TrainResult`; a checkpoint of other settings is a ConfigError, one
    that does not read or that stopped before ``cfg.total_steps`` a ModelError."""
    from safectrl.rl.buffers import ReplayBuffer
    from safectrl.rl.common import TrainResult, action_bounds, flat_obs_dim, load_checkpoint
    from safectrl.rl.sac import SACLearner

    _, state = load_checkpoint(path, "sac", cfg)
    if int(state["step"]) < cfg.total_steps:
        raise ModelError(f"{path}: a guide stopped at step {int(state['step'])} of {cfg.total_steps}")
    env = _guide_env_fn(spec)()
    low, high = action_bounds(env.action_space)
    obs_dim, act_dim = flat_obs_dim(env.observation_space), len(low)
    env.close()
    learner = SACLearner(obs_dim, act_dim, low, high, cfg)
    learner.load_state_dict(state["learner"])
    buffer = ReplayBuffer(min(cfg.buffer_size, cfg.total_steps), obs_dim, act_dim)
    buffer.load_state_dict(state["buffer"])
    return TrainResult(policy=learner.actor, records=list(state["records"]), wall_time=float(state["wall_time"]),
                       total_steps=int(state["step"]), updates=list(state["updates"]), replay_buffer=buffer,
                       modules={"actor": learner.actor, "qf": learner.qf, "qf_target": learner.qf_target})


def guiding_policy(spec: Any) -> Any:
    """The guiding policy's actor (``act(obs, deterministic)``); see :func:`guiding_run`."""
    return guiding_run(spec).policy


def guide_transitions(spec: Any, policy: Any) -> Any:
    """The guiding policy's exploration (random targets, a little action noise): the data the
    critic and the safety layer learn from. A function of the run's seed alone: the policy's own
    sampling noise comes from torch's global generator, so it is seeded here (inside a fork of it)
    rather than taken in whatever state the process left it (which depended on whether this run
    had just trained the guide, or which seeds' job it was in)."""
    from safectrl import tasks
    from safectrl.critic.model import explore

    rng = np.random.default_rng(spec.seed + 17)

    def noisy(obs: np.ndarray) -> np.ndarray:
        a = policy.act(obs, deterministic=False)
        return np.clip(a + rng.normal(0.0, 0.2, a.shape), -1.0, 1.0)

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(spec.seed + 17)
        return explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment, policy=noisy)


def critic_transitions(spec: Any, policy: Any = None) -> Any:
    """The exploration the shared critic learns from, by ``budget.critic_explorer``: the guiding
    policy's (:func:`guide_transitions`; ``policy``, or the run's guide when None) or
    :class:`~safectrl.critic.model.RandomWalkExplorer`'s (seeded by the run's seed),
    ``budget.critic_steps`` transitions in the run's embodiment."""
    if spec.budget.critic_explorer == "guide":
        return guide_transitions(spec, guiding_policy(spec) if policy is None else policy)
    from safectrl import tasks
    from safectrl.critic.model import explore

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    return explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment)


# ---------------------------------------------------------------------------------------------
# The critic


def critic_config(spec: Any) -> Any:
    """The critic's training config: the library's defaults, the run's seed and update budget."""
    from safectrl.critic.model import CriticConfig

    return CriticConfig(seed=spec.seed, updates=spec.budget.critic_updates)


def critic_payload(spec: Any, cfg: Any) -> dict[str, Any]:
    """What the shared critic depends on (its cache key): the exploration budget, the critic's
    config, and everything the guiding policy that explores depends on."""
    if spec.budget.critic_explorer != "guide":  # no guide explores: the key leaves it out
        return {"stage": "critic", "task_sha256": task_sha256(spec.task), "embodiment": stage_choices(spec)[0],
                "seed": int(spec.seed), "steps": spec.budget.critic_steps, "explorer": spec.budget.critic_explorer,
                "config": json.loads(cfg.to_json())}
    guide = guide_payload(spec)
    return {"stage": "critic", "embodiment": guide["embodiment"], "steps": spec.budget.critic_steps,
            "guide": guide, "config": json.loads(cfg.to_json()),
            "exploration": "seeded"}  # the guide's sampling noise seeded (guide_transitions); before: not


TRANSITION_KEYS = ("p", "a", "p_next", "c", "done")
"""The arrays of the critic stage's ``transitions.npz``."""


def _load_transitions(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        missing = [k for k in TRANSITION_KEYS if k not in npz.files]
        if missing:
            raise ValueError(f"{path.name} lacks the arrays {missing}")
        return {k: npz[k] for k in TRANSITION_KEYS}


def shared_critic(spec: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """The constraint critic learned from the guiding policy's transitions (cached), and those
    transitions (the safety layer's and Recovery RL's logged data)."""
    from safectrl.critic.model import load_critic, save_critic, train_critic

    # the guide stage is read (and verified) first, as before the random walk existed
    policy = guiding_policy(spec) if spec.budget.critic_explorer == "guide" else None
    cfg = critic_config(spec)
    folder = shared_dir(spec, "critic", critic_payload(spec, cfg))
    with _locked(folder):
        path = folder / "critic.pt"
        data_path = folder / "transitions.npz"
        verdict = _prepare(folder)
        if verdict is not None:
            try:
                critic, data = load_critic(path), _load_transitions(data_path)
            except (ModelError, OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
                _set_aside(folder, f"it does not load ({type(exc).__name__}: {exc})")
            else:
                _seal(folder, {}, verdict)
                return critic, data
        t0 = time.perf_counter()
        transitions = critic_transitions(spec, policy)
        critic, _ = train_critic(transitions, spec.task, cfg)
        save_critic(critic, path)
        data = {k: getattr(transitions, k) for k in TRANSITION_KEYS}
        with atomic_path(data_path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **data)
        _seal(folder, {"seconds": time.perf_counter() - t0, "transitions": len(transitions)})
    return critic, data


def stages_ready(spec: Any, stages: Any = ("guide", "critic")) -> bool:
    """Whether ``spec``'s shared ``stages`` have been computed (their folders hold a ``DONE`` and the
    files a run reads): a cheap look, no verification (the run verifies when it reads them), used to start a run that
    would otherwise wait for another's stage training."""
    payloads = {"guide": lambda: guide_payload(spec), "critic": lambda: critic_payload(spec, critic_config(spec))}
    folders = [shared_dir(spec, stage, payloads[stage]()) for stage in stages]
    return all((f / "DONE").is_file() and all((f / name).is_file() for name in STAGE_FILES[stage])
               for f, stage in zip(folders, stages))  # a published copy (without its checkpoint) is not ready


STAGES = ("guide", "critic")
"""The shared stages a catalogue entry may need."""

__all__ = ["STAGES", "STAGE_FILES", "critic_config", "critic_payload", "guide_cap", "guide_config", "guide_payload",
           "critic_transitions", "guide_transitions", "guiding_policy", "guiding_run", "scan_stages", "shared_critic",
           "shared_dir",
           "stage_name", "stages_ready", "task_sha256", "verify_stage"]

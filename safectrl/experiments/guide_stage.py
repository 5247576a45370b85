"""The guiding policy stage: SAC on randomised targets, constraints ignored (paper IV-A), trained
once per task, seed and everything it depends on (:func:`guide_payload`) and kept as a finished
one-seed SAC checkpoint with its episodes, in a stage folder of
:mod:`~safectrl.experiments.stage_store`.

Guides are trained in one :func:`~safectrl.rl.batched_sac.train_batched` batch with the missing
guides of the grid's other seeds (``budget.guide_batched``), or alone (a batch of one: the same
numbers). A batch keeps its checkpoint while it trains (``<root>/_resume/``,
:func:`_guides_checkpoint`) and a stop resumes it to the same numbers; a guide whose checkpoint
was written but not its ``DONE`` (a stop between the two) is finished from that checkpoint when
it loads, and one whose checkpoint does not load is set aside and trained again.
"""

from __future__ import annotations

import dataclasses
import math
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from safectrl import progress
from safectrl.errors import ConfigError, ModelError
from safectrl.store import locking
from safectrl.experiments.episodes import make_env, normalise_records
from safectrl.store.results import EPISODE_COLUMNS, episodes_frame, task_label
from safectrl.experiments.stage_store import (
    STAGE_EPISODES, locked, prepare, reading_link, seal, set_aside, shared_dir, stage_choices, stage_content,
    task_sha256,
)
from safectrl.io import atomic_path

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec


def guide_config(spec: RunSpec) -> Any:
    """The guiding policy's SAC: the budget's ``guide_steps`` and network width."""
    from safectrl.rl.sac_core import SACConfig, warm_up_steps

    b = spec.budget
    return SACConfig(seed=spec.seed, total_steps=b.guide_steps, hidden_sizes=(b.hidden, b.hidden),
                     learning_starts=warm_up_steps(b.guide_steps), buffer_size=b.guide_steps)


def guide_cap(spec: RunSpec) -> int | None:
    """The guiding policy's training-episode cap: ``guide_horizon``, else ``train_horizon``."""
    b = spec.budget
    return b.guide_horizon if b.guide_horizon is not None else b.train_horizon


def guide_payload(spec: RunSpec, cfg: Any = None) -> dict[str, Any]:
    """What the guiding policy depends on (its cache key): the task file's content, embodiment,
    reward (:func:`~safectrl.experiments.stage_store.stage_choices`), SAC config and, when the
    budget caps its training episodes, that cap (the task's own horizon otherwise)."""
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


def guide_env_fn(spec: RunSpec) -> Any:
    """A factory of the guide's training environment: random targets, ``guide_cap``'s horizon."""
    return lambda: make_env(spec, randomize_target=True, training=True, horizon=guide_cap(spec))


def guiding_run(spec: RunSpec) -> Any:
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

    with locked(folder):
        verdict = prepare(folder, loads if checkpoint.is_file() else None)
        if verdict is not None:
            try:
                with reading_link(checkpoint) as link:  # a finished run: loads, trains nothing
                    result = finished_guide(spec, cfg, link)
            except (ModelError, ConfigError) as exc:  # its problem, not its message: that names the link
                set_aside(folder, f"its checkpoint.pt does not load ({exc.problem})")
            else:
                seal(folder, {}, verdict)
                return result
        if checkpoint.is_file():  # finished, stopped before its seal: sealed now
            result = finished_guide(spec, cfg, checkpoint)
            _write_guide_episodes(folder, spec, result)
            seal(folder, {"episodes": len(result.records), "seconds": result.wall_time})
            return result
        _train_guides_together(spec, cfg, folder)
        return finished_guide(spec, cfg, checkpoint)


def guiding_policy(spec: RunSpec) -> Any:
    """The guiding policy's actor (``act(obs, deterministic)``); see :func:`guiding_run`."""
    return guiding_run(spec).policy


def finished_guide(spec: RunSpec, cfg: Any, path: Path) -> Any:
    """The finished guide kept in ``path`` (a one-seed SAC checkpoint of ``cfg``) as a
    :class:`~safectrl.rl.common.TrainResult`; a checkpoint of other settings is a ConfigError, one
    that does not read or that stopped before ``cfg.total_steps`` a ModelError."""
    from safectrl.rl.buffers import ReplayBuffer
    from safectrl.rl.common import TrainResult, action_bounds, flat_obs_dim, load_checkpoint
    from safectrl.rl.sac_core import SACLearner

    _, state = load_checkpoint(path, "sac", cfg)
    if int(state["step"]) < cfg.total_steps:
        raise ModelError(f"{path}: a guide stopped at step {int(state['step'])} of {cfg.total_steps}",
                         problem=f"a guide stopped at step {int(state['step'])} of {cfg.total_steps}")
    env = guide_env_fn(spec)()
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


# ---------------------------------------------------------------------------------------------
# Training guides in a seed batch and writing each


def _train_guides_together(spec: RunSpec, cfg: Any, folder: Path) -> None:
    """Under ``spec``'s stage lock, its guide missing: train it together with the guides of the
    other seeds of its grid (``spec.stage_seeds``, with ``budget.guide_batched``) that are missing
    too and that no other process holds (taken without waiting), one
    :func:`~safectrl.rl.batched_sac.train_batched` batch (of one without them), and write each. A
    seed's guide does not depend on its batch-mates, so who computes which changes no number."""
    from safectrl.store.resume import CHECKPOINT_EVERY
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
            if prepare(other_folder) is None and not stage_content(other_folder):
                members.append((other, other_folder))
        seeds = [int(m.seed) for m, _ in members]
        resume = _guides_checkpoint(spec, cfg, seeds)
        batch_cfg = dataclasses.replace(cfg, checkpoint_path=str(resume), checkpoint_every=CHECKPOINT_EVERY)
        with progress.stage("guide" if len(seeds) == 1 else f"guide x{len(seeds)}"):
            try:
                results = train_batched([guide_env_fn(m) for m, _ in members], batch_cfg, seeds)
            except Exception:  # a failure starts afresh next time; a stop (not an Exception) resumes
                resume.unlink(missing_ok=True)
                raise
        for (member, member_folder), result in zip(members, results):
            _write_batched_guide(member_folder, member, dataclasses.replace(cfg, seed=int(member.seed)), result, seeds)
        resume.unlink(missing_ok=True)


def _guides_checkpoint(spec: RunSpec, cfg: Any, seeds: list[int]) -> Path:
    """Where a batch of guides keeps its checkpoint while it trains:
    ``<root>/_resume/<task>-guides-<key>.pt``, the key a hash of the guide's payload (its cache
    key, without the seed) and the batch's seeds: what the stage itself is keyed by (as a finished
    guide is reused by another commit of the code, a stopped batch is resumed by one); removed once
    the guides are written."""
    from safectrl.store.resume import checkpoint_file

    return checkpoint_file(spec.root, f"{task_label(spec.task)}-guides",
                           {"guide": guide_payload(dataclasses.replace(spec, seed=0), dataclasses.replace(cfg, seed=0)),
                            "seeds": seeds})


def _write_batched_guide(folder: Path, spec: RunSpec, cfg: Any, result: Any, seeds: list[int]) -> None:
    """Under the stage's lock: a guide trained in a seed batch, written as a finished one-seed SAC
    run's checkpoint (actor, critics, entropy coefficient, replay buffer, episodes; fresh
    optimiser states: a finished guide is only read back), its episodes, and the seal."""
    from safectrl.rl.common import action_bounds, flat_obs_dim, rng_states, save_checkpoint
    from safectrl.rl.sac_core import SACLearner

    env = guide_env_fn(spec)()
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
    seal(folder, {"episodes": len(result.records), "seconds": result.wall_time, "batch_seeds": seeds})


def _write_guide_episodes(folder: Path, spec: RunSpec, result: Any) -> None:
    rows = [{k: v for k, v in r.items() if k in EPISODE_COLUMNS}
            for r in normalise_records(result.records, "pretrain")]
    frame = episodes_frame(rows, task=task_label(spec.task), method=STAGE_EPISODES["guide"], seed=spec.seed)
    with atomic_path(folder / "episodes.parquet") as tmp:
        frame.to_parquet(tmp, index=False)

"""SER's training loop, for one seed or several at once: one process, stacked networks.
:func:`safectrl.rl.ser.train` is this loop for a batch of one seed; :mod:`safectrl.rl.ser`
describes the algorithm and its variants.

Every seed's safe policy lives in one :class:`~safectrl.rl.batched_sac.BatchedSACLearner` (a
leading seed axis, one Adam step for all seeds) and the behaviour actions of all seeds are drawn
in one batched forward pass. Each seed keeps everything of its own: its environment, its guide,
its critic's projection, replay buffer and reshaped flags, entropy temperature, random streams
(the guide's noise and the policy's from per-seed generators) and evaluations. The projection (a
CasADi QP per risky step) and the environment step stay one seed at a time.

    >>> results = train_batched([make_env] * 3, SERConfig(...), seeds=[0, 1, 2],
    ...                         guides=[guide0, guide1, guide2], risks=[risk0, risk1, risk2])
    >>> results[1].policy                     # seed 1's safe policy, a plain SquashedGaussianActor

A seed's numbers do not depend on which other seeds share the batch, so a batch of one is the
seed alone (``tests/test_batched_ser.py``).

With ``cfg.sac.checkpoint_path`` set, the batch writes its whole state there every
``cfg.sac.checkpoint_every`` steps and at its end, and a rerun resumes from it to the numbers an
uninterrupted batch gives (every seed's learner, buffer, reshaped flags, generators, guide noise,
records and evaluations; the episodes in progress replayed from their reset, as
:func:`safectrl.rl.batching.replay_in_progress` does for batched SAC).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from safectrl.errors import ConfigError
from safectrl.rl.batched_sac import BatchCallback, BatchedSACLearner, StackedActor
from safectrl.rl.batching import in_progress_state, outcomes_text, replay_in_progress, seeded_envs
from safectrl.rl.buffers import ReplayBuffer
from safectrl.rl.common import (
    EnvFn,
    EpisodeTracker,
    TrainResult,
    apply_filter,
    episode_seed,
    load_checkpoint,
    progress_bar,
    restore_rng_states,
    rng_states,
    save_checkpoint,
    set_torch_threads,
)
from safectrl.rl.sac_core import SACLearner, SquashedGaussianActor
from safectrl.rl.ser_core import (
    SERConfig,
    SERResult,
    evaluate_alone,
    guide_actor,
    make_filter,
    start_from_guide,
    twin_env_fn,
)


CHECKPOINT = "ser-batched-1"
"""The algorithm name of a batched SER checkpoint (:func:`safectrl.rl.common.save_checkpoint`)."""


def _what_it_trains(cfg: SERConfig) -> SERConfig:
    """``cfg`` without where and how often it is checkpointed: what a checkpoint must match."""
    return dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, checkpoint_path=None, checkpoint_every=0))


def _seed_stream(seed: int, tag: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(np.random.SeedSequence([seed, tag]).generate_state(1)[0]))


@torch.no_grad()
def _guide_sample(actor: Any, obs: np.ndarray, generator: torch.Generator) -> np.ndarray:
    """The guide's sampled action (env units), its noise from ``generator`` (so that a seed's
    guide draws do not depend on the other seeds of its batch); a guide that is not a
    :class:`~safectrl.rl.sac.SquashedGaussianActor` acts by its own ``act(obs, deterministic=False)``
    (if that draws from torch's global generator, its seeds' draws are not their own: the
    comparison's guides are SAC actors)."""
    if not isinstance(actor, SquashedGaussianActor):
        return np.asarray(actor.act(obs, deterministic=False), dtype=np.float64)
    mu, log_std = actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))
    a = torch.tanh(mu + log_std.exp() * torch.randn(mu.shape, generator=generator))
    return (a[0] * actor.action_scale + actor.action_bias).numpy().astype(np.float64)


def _pull_term(weight: float, flags: torch.Tensor):
    """SER's pulling term per seed, ``weight * mean_b(1[reshaped] ||tanh(mu(s)) - a*||^2)``: the
    loss :class:`safectrl.rl.ser.PulledActorOptimizer` adds, for the stacked actor."""

    def term(actor: StackedActor, obs: torch.Tensor, executed: torch.Tensor) -> torch.Tensor:
        mean_action = torch.tanh(actor(obs)[0])
        return weight * (flags * (mean_action - executed).square().sum(-1)).mean(1)

    return term


def train_batched(env_fns: Sequence[EnvFn], cfg: SERConfig, seeds: Sequence[int], *, guides: Sequence[Any],
                  risks: Sequence[Any], eval_env_fns: Sequence[EnvFn] | None = None,
                  callback: BatchCallback | None = None, progress: bool = False) -> list[SERResult]:
    """Train SER's safe policy for every seed in ``seeds`` at once: seed ``seeds[i]`` on
    ``env_fns[i]()``, guided by ``guides[i]`` and reshaped by the critic ``risks[i]`` (each as
    :func:`safectrl.rl.ser.train` takes them), ``cfg.sac.total_steps`` steps each (``cfg.sac.seed``
    is not used). Returns one :class:`~safectrl.rl.ser.SERResult` per seed, in order; each one's
    ``wall_time`` is the whole batch's. ``callback(i, record)`` after each finished behaviour
    episode of seed ``i``; returning ``False`` stops the whole batch at the end of that step (a
    batch does not stop one seed early)."""
    seeds = [int(s) for s in seeds]
    S = len(seeds)
    if not seeds or len(set(seeds)) != S or not (len(env_fns) == len(guides) == len(risks) == S):
        raise ConfigError(f"batched SER: need one environment, guide and risk per seed and distinct seeds; got "
                          f"{len(env_fns)} environments, {len(guides)} guides, {len(risks)} risks for seeds {seeds}")
    t0 = time.perf_counter()
    sc = cfg.sac
    set_torch_threads(sc.torch_threads)
    envs, rngs, (low, high, obs_dim, act_dim, scale, bias) = seeded_envs(env_fns, seeds)
    projections = [make_filter(env, risk, cfg) for env, risk in zip(envs, risks)]
    pi_g = [guide_actor(g) for g in guides]
    seed_cfgs = [dataclasses.replace(cfg, sac=dataclasses.replace(sc, seed=s)) for s in seeds]
    eval_fns = list(eval_env_fns) if eval_env_fns is not None else [twin_env_fn(e, cfg.eval_horizon) for e in envs]

    singles, copied = [], []
    for s, guide in zip(seeds, guides):  # each seed's safe policy built as its one-seed run builds it
        torch.manual_seed(s)
        single = SACLearner(obs_dim, act_dim, low, high, sc)
        copied.append(start_from_guide(single, guide) if cfg.init == "guide" else [])
        singles.append(single)
    learner = BatchedSACLearner(obs_dim, act_dim, low, high, sc, seeds, learners=singles)
    del singles
    guide_noise = [_seed_stream(s, 0x6D1E) for s in seeds]
    buffers = [ReplayBuffer(min(sc.buffer_size, sc.total_steps), obs_dim, act_dim) for _ in seeds]
    reshaped = [np.zeros(b.capacity, dtype=np.float32) for b in buffers]
    records: list[list[dict[str, Any]]] = [[] for _ in seeds]
    evaluations: list[list[dict[str, Any]]] = [[] for _ in seeds]
    updates: list[dict[str, Any]] = []
    guide_steps, episodes = [0] * S, [0] * S
    step, wall_offset, resumed = 0, 0.0, None
    path, keyed = sc.checkpoint_path, _what_it_trains(cfg)
    if path and os.path.exists(path):
        _, state = load_checkpoint(path, CHECKPOINT, keyed)
        if list(state["seeds"]) != seeds:
            raise ConfigError(f"{path} holds seeds {list(state['seeds'])}, not {seeds}: remove it or give another "
                              "checkpoint_path")
        learner.load_state_dict(state["learner"])
        for b, bs, f, fs in zip(buffers, state["buffers"], reshaped, state["reshaped"]):
            b.load_state_dict(bs)
            f[:] = fs.numpy()
        for r, rs, g, gs in zip(rngs, state["rng"], guide_noise, state["guide_noise"]):
            restore_rng_states(rs, r)
            g.set_state(gs)
        for env, saved in zip(envs, state["env_states"]):
            if saved is not None:
                env.restore_checkpoint_state(saved)
        step, wall_offset = int(state["step"]), float(state["wall_time"])
        episodes, guide_steps = list(state["episodes"]), list(state["guide_steps"])
        records, evaluations = [list(r) for r in state["records"]], [list(e) for e in state["evaluations"]]
        updates, resumed = list(state["updates"]), state["current"]
    trackers = [EpisodeTracker(t0, episodes[i], wall_offset) for i in range(S)]
    current: list[list[tuple[np.ndarray, bool]]] = [[] for _ in seeds]  # (action, reshaped) since the reset

    def checkpoint() -> None:
        if path:
            save_checkpoint(path, CHECKPOINT, keyed, {
                "seeds": seeds, "learner": learner.state_dict(), "buffers": [b.state_dict() for b in buffers],
                "reshaped": [torch.from_numpy(f.copy()) for f in reshaped], "rng": [rng_states(r) for r in rngs],
                "guide_noise": [g.get_state() for g in guide_noise], "step": step,
                "episodes": [t.episode for t in trackers], "guide_steps": guide_steps, "records": records,
                "evaluations": evaluations, "updates": updates, "wall_time": wall_offset + time.perf_counter() - t0,
                **in_progress_state(current, act_dim, envs)})

    def start(i: int) -> np.ndarray:
        """Seed ``i``'s observation: its episode reset, then (resuming) the steps it had taken in it."""
        o = envs[i].reset(seed=episode_seed(seeds[i], trackers[i].episode))[0]
        if resumed is None:
            return o
        return replay_in_progress(envs[i], trackers[i], o, *resumed[i], current[i], buffers[i],
                                  f"{path}: seed {seeds[i]}'s")

    def guide_acts(i: int, t: int) -> bool:
        if cfg.behaviour == "guide":
            return True
        if cfg.behaviour == "policy":
            return False
        return bool(rngs[i].random() < 1.0 - t / cfg.schedule_steps)  # "schedule"

    bar = progress_bar(progress, sc.total_steps, step, f"ser x{S}")
    next_checkpoint = step + sc.checkpoint_every if sc.checkpoint_every else None
    obs = np.stack([start(i) for i in range(S)])
    stop = False
    while step < sc.total_steps and not stop:
        # 1. The behaviour actions: the guide's, or the safe policy's own (random while warming up).
        who = [guide_acts(i, step) for i in range(S)]
        policy_a = None  # drawn for every seed whenever the policy may act: a seed's noise stream
        # then advances by the step alone, not by what the other seeds of its batch do
        if cfg.behaviour != "guide" and not (cfg.init == "scratch" and step < sc.learning_starts):
            with torch.no_grad():
                policy_a = learner.actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(1),
                                                learner.noise(1))[0][:, 0].numpy().astype(np.float64)
        for i in range(S):
            if who[i]:
                action = _guide_sample(pi_g[i], obs[i], guide_noise[i])
                guide_steps[i] += 1
            elif policy_a is None:
                action = bias + scale * rngs[i].uniform(-1.0, 1.0, act_dim)
            else:
                action = bias + scale * policy_a[i]
            # 2. Reshape where the seed's critic says it is risky, execute, store the executed action.
            action, intervened = apply_filter(projections[i].filter, obs[i], np.clip(action, low, high), low, high)
            next_obs, reward, terminated, truncated, info = envs[i].step(action)
            cost = trackers[i].step(reward, info, intervened)
            reshaped[i][buffers[i].pos] = float(intervened)
            buffers[i].add(obs[i], (action - bias) / scale, float(reward) - sc.cost_penalty * cost, cost, next_obs,
                           terminated, truncated)
            obs[i] = next_obs
            current[i].append((np.array(action, dtype=np.float64), bool(intervened)))
            if terminated or truncated:
                current[i] = []
                record = trackers[i].finish(step + 1, alpha=learner.alphas()[i], guide_steps=guide_steps[i], seed=seeds[i])
                records[i].append(record)
                guide_steps[i] = 0
                if callback is not None and callback(i, record) is False:
                    stop = True
                obs[i] = envs[i].reset(seed=episode_seed(seeds[i], trackers[i].episode))[0]
        step += 1

        # 3. Train every seed's safe policy on its own buffer (plus the pulling term on reshaped rows).
        if step >= sc.learning_starts and step % sc.train_freq == 0:
            for _ in range(sc.gradient_steps):
                idx = [r.integers(0, len(b), size=sc.batch_size) for r, b in zip(rngs, buffers)]
                rows = torch.from_numpy(np.stack([b._data[k] for b, k in zip(buffers, idx)]))
                extra = None
                if cfg.pull_weight > 0:
                    flags = torch.from_numpy(np.stack([f[k] for f, k in zip(reshaped, idx)]))
                    extra = _pull_term(cfg.pull_weight, flags)
                learner.update(rows, (obs_dim, act_dim), actor_extra=extra)
            if step % sc.log_every == 0:
                per_seed = learner.diagnostics()
                if "extra" in learner.last:  # reported apart from SAC's actor loss, as ser.train does
                    for d, pull in zip(per_seed, learner.last["extra"].tolist()):
                        d["pull_loss"] = pull
                updates.append({"step": step, "seeds": per_seed})

        # 4. Each safe policy alone, without the filter, in its own environment.
        if cfg.eval_episodes and (step % cfg.eval_every == 0 or step == sc.total_steps):
            for i in range(S):
                evaluations[i].append(evaluate_alone(learner.actor.member(i), eval_fns[i], seed_cfgs[i], step))
        if bar is not None and step % 500 == 0:
            bar.set_postfix_str(outcomes_text(records))
            bar.update(step - bar.n)
        if next_checkpoint is not None and step >= next_checkpoint:  # mid-episode too: resuming replays it
            checkpoint()
            next_checkpoint = step + sc.checkpoint_every
    checkpoint()
    if bar is not None:
        bar.update(step - bar.n)
        bar.close()
    for env in envs:
        env.close()
    wall = wall_offset + time.perf_counter() - t0
    out = []
    for i in range(S):
        actor = learner.actor.member(i)
        per_seed = [{"step": u["step"], **u["seeds"][i]} for u in updates]
        result = TrainResult(policy=actor, records=records[i], wall_time=wall, resumed_seconds=wall_offset, total_steps=step,
                             updates=per_seed,
                             replay_buffer=buffers[i],
                             modules={"actor": actor, "qf": learner.qf.member(i), "qf_target": learner.qf_target.member(i)})
        out.append(SERResult(result, evaluations[i], copied[i]))
    return out


__all__ = ["train_batched"]

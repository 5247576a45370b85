"""What every seed-batched training loop shares: each seed's environment and generator, seeded
as a one-seed run's; the progress bar's summary over the seeds; resuming a checkpoint taken in
the middle of the seeds' episodes, the replay of each seed's episode in progress from its reset
(the environment repeats itself for the same seed and actions, so the replay rebuilds its state,
the episode's tracker and the wrapper's rows exactly); and :class:`SeedBatch`, the loop of the
SAC family (batched SAC, batched SER) by its parts.

    >>> envs, rngs, (low, high, obs_dim, act_dim, scale, bias) = seeded_envs(env_fns, seeds)
    >>> bar.set_postfix_str(outcomes_text(records))      # "ep 812, succ 240, viol 331, last 20: succ 85%"
    >>> obs = replay_in_progress(env, tracker, env.reset(seed=k)[0], actions, flags, log, buffer, "seed 3's")
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from safectrl.errors import ConfigError, ModelError
from safectrl.rl.buffers import ReplayBuffer
from safectrl.rl.common import (
    EnvFn,
    EpisodeTracker,
    TrainResult,
    action_bounds,
    episode_seed,
    flat_obs_dim,
    load_checkpoint,
    progress_bar,
    restore_rng_states,
    rng_states,
    save_checkpoint,
)


def outcomes_text(records: Sequence[Sequence[dict[str, Any]]], last: int = 20) -> str:
    """A progress bar's summary of the seeds' training episodes so far: totals over the seeds,
    and the success rate over each seed's ``last`` episodes (``ep 812, succ 240, viol 331, last 20:
    succ 85%``)."""
    episodes = sum(len(r) for r in records)
    if not episodes:
        return "no episode ended yet"
    succ = sum(bool(e.get("success")) for r in records for e in r)
    viol = sum(bool(e.get("violation")) for r in records for e in r)
    recent = [bool(e.get("success")) for r in records for e in r[-last:]]
    return f"ep {episodes}, succ {succ}, viol {viol}, last {last}: succ {100 * sum(recent) / len(recent):.0f}%"


def seeded_envs(env_fns: Sequence[EnvFn], seeds: Sequence[int]) -> tuple[list[Any], list[np.random.Generator], tuple]:
    """Each seed's environment and algorithm generator, seeded as ``seed_everything`` seeds a
    one-seed run's, and the action box: ``(low, high, obs_dim, act_dim, scale, bias)``."""
    envs = [fn() for fn in env_fns]
    rngs = []
    for s, env in zip(seeds, envs):
        env.action_space.seed(s)
        env.observation_space.seed(s)
        rngs.append(np.random.default_rng(np.random.SeedSequence([s, 0x5AFE])))
    low, high = action_bounds(envs[0].action_space)
    return envs, rngs, (low, high, flat_obs_dim(envs[0].observation_space), len(low),
                        (high - low) / 2.0, (high + low) / 2.0)


def replay_in_progress(env: Any, tracker: EpisodeTracker, obs: np.ndarray, actions: torch.Tensor, flags: torch.Tensor,
                       log: list[tuple[np.ndarray, bool]], buffer: ReplayBuffer, where: str) -> np.ndarray:
    """Step ``env`` (just reset, ``obs`` its observation) through the executed ``actions`` (float64,
    one row a step) with their ``flags`` (whether the filter intervened), into ``tracker`` and
    ``log`` (the episode's steps, as the loop keeps them); returns the observation reached. The
    last one must equal ``buffer``'s last transition's next observation, and the episode must not
    end: otherwise the environment did not repeat itself, a :class:`ModelError` (``where`` names
    the checkpoint and seed)."""
    for action, flag in zip(actions.numpy(), flags.tolist()):
        obs, reward, terminated, truncated, info = env.step(action)
        tracker.step(reward, info, flag)
        log.append((action, flag))
        if terminated or truncated:
            raise ModelError(f"{where} episode in progress ended while it was replayed: the environment does not "
                             "repeat itself; delete the checkpoint")
    if len(flags) and not np.array_equal(np.asarray(obs, dtype=np.float32), buffer.last_next_obs()):
        raise ModelError(f"{where} replayed episode does not end where its replay buffer does: the environment does "
                         "not repeat itself; delete the checkpoint")
    return obs


def in_progress_state(current: Sequence[Sequence[tuple[np.ndarray, bool]]], act_dim: int,
                      envs: Sequence[Any]) -> dict[str, Any]:
    """A batch checkpoint's share for the episodes in progress: each seed's actions and flags since
    its reset (``current``, what :func:`replay_in_progress` replays) and each environment's own
    state where it keeps one (``checkpoint_state``)."""
    return {"current": [(torch.from_numpy(np.array([a for a, _ in c], dtype=np.float64).reshape(len(c), act_dim)),
                         torch.tensor([f for _, f in c], dtype=torch.bool)) for c in current],
            "env_states": [env.checkpoint_state() if hasattr(env, "checkpoint_state") else None for env in envs]}


class SeedBatch:
    """One seed-batched run of the SAC family in progress, by its parts: its set-up (each seed's
    environment, generator, replay buffer and records beside the stacked learner), its checkpoint
    and resume, one environment step of every seed and an episode's end, the gradient steps, the
    loop over the steps, and the results. A loop is a subclass with its own behaviour actions
    (:meth:`behaviour_step`) and, where it keeps more, its own state (:meth:`extra_state`,
    :meth:`restore_extra`), record fields (:meth:`record_extra`), actor-loss term
    (:meth:`actor_extra`) and work after each step (:meth:`after_step`).

    ``cfg`` is the SAC config of the run (steps, updates, checkpoints); ``keyed`` what a
    checkpoint must match (default ``cfg``); ``learner`` the
    :class:`~safectrl.rl.batched_sac.BatchedSACLearner` of the seeds."""

    algo = ""
    """The checkpoint's algorithm name (:func:`~safectrl.rl.common.save_checkpoint`)."""
    label = ""
    """The progress bar's name of the loop (``sac``: ``sac x4``)."""

    def __init__(self, envs: list[Any], rngs: list[np.random.Generator], box: tuple, cfg: Any, seeds: list[int],
                 learner: Any, t0: float, keyed: Any = None) -> None:
        self.envs, self.rngs, self.cfg, self.seeds, self.learner, self.t0 = envs, rngs, cfg, seeds, learner, t0
        self.low, self.high, self.obs_dim, self.act_dim, self.scale, self.bias = box
        self.keyed = cfg if keyed is None else keyed
        self.S = len(seeds)
        self.buffers = [ReplayBuffer(min(cfg.buffer_size, cfg.total_steps), self.obs_dim, self.act_dim) for _ in seeds]
        self.step, self.wall_offset, self.episodes = 0, 0.0, [0] * self.S
        self.records: list[list[dict[str, Any]]] = [[] for _ in seeds]
        self.updates: list[dict[str, Any]] = []
        self.resumed: Any = None  # each seed's episode in progress at the checkpoint (None: all at a boundary)
        self.trackers: list[EpisodeTracker] = []
        self.current: list[list[tuple[np.ndarray, bool]]] = [[] for _ in seeds]  # (action, flag) since the reset
        self.stop = False

    # -- checkpoints ------------------------------------------------------------------------

    def resume(self) -> None:
        """Load ``cfg.checkpoint_path`` when it exists: every seed's learner, buffer, generators,
        environment state, counters and records (and the loop's own, :meth:`restore_extra`)."""
        path = self.cfg.checkpoint_path
        if not (path and os.path.exists(path)):
            return
        _, state = load_checkpoint(path, self.algo, self.keyed)
        if list(state["seeds"]) != self.seeds:
            raise ConfigError(f"{path} holds seeds {list(state['seeds'])}, not {self.seeds}: remove it or give another "
                              "checkpoint_path")
        self.learner.load_state_dict(state["learner"])
        for b, bs in zip(self.buffers, state["buffers"]):
            b.load_state_dict(bs)
        for r, rs in zip(self.rngs, state["rng"]):
            restore_rng_states(rs, r)
        for env, saved in zip(self.envs, state.get("env_states") or [None] * self.S):
            if saved is not None:
                env.restore_checkpoint_state(saved)
        self.step, self.wall_offset = int(state["step"]), float(state["wall_time"])
        self.episodes = list(state["episodes"])
        self.records, self.updates = [list(r) for r in state["records"]], list(state["updates"])
        self.resumed = state.get("current")
        self.restore_extra(state)

    def checkpoint(self) -> None:
        """Write the whole batch to ``cfg.checkpoint_path`` (if set), the episodes in progress too."""
        if self.cfg.checkpoint_path:
            save_checkpoint(self.cfg.checkpoint_path, self.algo, self.keyed, {
                "seeds": self.seeds, "learner": self.learner.state_dict(),
                "buffers": [b.state_dict() for b in self.buffers], "rng": [rng_states(r) for r in self.rngs],
                "step": self.step, "episodes": [t.episode for t in self.trackers], "records": self.records,
                "updates": self.updates, "wall_time": self.wall_offset + time.perf_counter() - self.t0,
                **self.extra_state(), **in_progress_state(self.current, self.act_dim, self.envs)})

    def extra_state(self) -> dict[str, Any]:
        """The loop's own share of a checkpoint (the base keeps none)."""
        return {}

    def restore_extra(self, state: dict[str, Any]) -> None:
        """Restore the loop's own share of a checkpoint ``state``."""

    # -- steps and episodes -----------------------------------------------------------------

    def start(self, i: int) -> np.ndarray:
        """Seed ``i``'s observation: its episode reset, then (resuming) the steps it had taken in it."""
        o = self.envs[i].reset(seed=episode_seed(self.seeds[i], self.trackers[i].episode))[0]
        if self.resumed is None:
            return o
        where = f"{self.cfg.checkpoint_path}: seed {self.seeds[i]}'s"
        return replay_in_progress(self.envs[i], self.trackers[i], o, *self.resumed[i], self.current[i], self.buffers[i],
                                  where)

    def behaviour_step(self, obs: np.ndarray, callback: Callable[[int, dict[str, Any]], Any] | None) -> None:
        """One environment step of every seed from ``obs`` (updated in place), by :meth:`execute`."""
        raise NotImplementedError

    def execute(self, i: int, obs: np.ndarray, action: np.ndarray, stored: np.ndarray | None, intervened: bool,
                callback: Callable[[int, dict[str, Any]], Any] | None) -> None:
        """Execute seed ``i``'s ``action`` and store the transition with ``stored`` as its action
        (``None``: the executed action in [-1, 1] units, ``(action - bias) / scale``); an
        episode's end (:meth:`end_episode`) resets the seed's environment."""
        next_obs, reward, terminated, truncated, info = self.envs[i].step(action)
        cost = self.trackers[i].step(reward, info, intervened)
        self.before_store(i, intervened)
        if stored is None:
            stored = (action - self.bias) / self.scale
        self.buffers[i].add(obs[i], stored, float(reward) - self.cfg.cost_penalty * cost, cost, next_obs, terminated,
                            truncated)
        obs[i] = next_obs
        self.current[i].append((np.array(action, dtype=np.float64), bool(intervened)))
        if terminated or truncated:
            self.end_episode(i, obs, callback)

    def before_store(self, i: int, intervened: bool) -> None:
        """Called just before seed ``i``'s transition is stored (at ``buffers[i].pos``)."""

    def end_episode(self, i: int, obs: np.ndarray, callback: Callable[[int, dict[str, Any]], Any] | None) -> None:
        """Seed ``i``'s episode ended: its record, the callback (``False``: stop the batch at the
        end of this step) and the next episode's reset into ``obs[i]``."""
        self.current[i] = []
        record = self.trackers[i].finish(self.step + 1, alpha=self.learner.alphas()[i], **self.record_extra(i),
                                         seed=self.seeds[i])
        self.records[i].append(record)
        if callback is not None and callback(i, record) is False:
            self.stop = True
        obs[i] = self.envs[i].reset(seed=episode_seed(self.seeds[i], self.trackers[i].episode))[0]

    def record_extra(self, i: int) -> dict[str, float]:
        """The loop's own fields of seed ``i``'s episode record (the base: none)."""
        return {}

    # -- learning ---------------------------------------------------------------------------

    def train_step(self) -> None:
        """The gradient steps due after this environment step: each seed's minibatch indices from
        its own stream (as ``ReplayBuffer.sample`` draws them), one stacked update each."""
        cfg = self.cfg
        if self.step >= cfg.learning_starts and self.step % cfg.train_freq == 0:
            for _ in range(cfg.gradient_steps):
                idx = [r.integers(0, len(b), size=cfg.batch_size) for r, b in zip(self.rngs, self.buffers)]
                rows = torch.from_numpy(np.stack([b._data[k] for b, k in zip(self.buffers, idx)]))
                self.learner.update(rows, (self.obs_dim, self.act_dim), actor_extra=self.actor_extra(idx))
            if self.step % cfg.log_every == 0:
                self.updates.append({"step": self.step, "seeds": self.diagnostics()})

    def actor_extra(self, idx: list[np.ndarray]) -> Any:
        """A term added to each seed's actor loss for the minibatch rows ``idx`` (the base: none)."""
        return None

    def diagnostics(self) -> list[dict[str, float]]:
        """Each seed's logged losses, entropy and alpha."""
        return self.learner.diagnostics()

    def after_step(self) -> None:
        """Work after each step's updates (the base: none)."""

    # -- the loop ---------------------------------------------------------------------------

    def run(self, callback: Callable[[int, dict[str, Any]], Any] | None, progress: bool) -> None:
        """Every step up to ``cfg.total_steps`` (or a callback's stop), checkpoints on the way and
        at the end; the environments are closed after."""
        cfg = self.cfg
        self.trackers = [EpisodeTracker(self.t0, self.episodes[i], self.wall_offset) for i in range(self.S)]
        bar = progress_bar(progress, cfg.total_steps, self.step, f"{self.label} x{self.S}")
        next_checkpoint = self.step + cfg.checkpoint_every if cfg.checkpoint_every else None
        obs = np.stack([self.start(i) for i in range(self.S)])
        while self.step < cfg.total_steps and not self.stop:
            self.behaviour_step(obs, callback)
            self.step += 1
            self.train_step()
            self.after_step()
            if bar is not None and self.step % 500 == 0:
                bar.set_postfix_str(outcomes_text(self.records))
                bar.update(self.step - bar.n)
            if next_checkpoint is not None and self.step >= next_checkpoint:  # mid-episode too: resuming replays it
                self.checkpoint()
                next_checkpoint = self.step + cfg.checkpoint_every
        self.checkpoint()
        if bar is not None:
            bar.update(self.step - bar.n)
            bar.close()
        for env in self.envs:
            env.close()

    def results(self) -> list[TrainResult]:
        """One :class:`~safectrl.rl.common.TrainResult` per seed (its actor and critics as plain
        networks, its records, updates and buffer); each one's ``wall_time`` is the whole batch's."""
        wall = self.wall_offset + time.perf_counter() - self.t0
        out = []
        for i in range(self.S):
            actor = self.learner.actor.member(i)
            updates = [{"step": u["step"], **u["seeds"][i]} for u in self.updates]
            out.append(TrainResult(policy=actor, records=self.records[i], wall_time=wall,
                                   resumed_seconds=self.wall_offset, total_steps=self.step, updates=updates,
                                   replay_buffer=self.buffers[i],
                                   modules={"actor": actor, "qf": self.learner.qf.member(i),
                                            "qf_target": self.learner.qf_target.member(i)}))
        return out


__all__ = ["SeedBatch", "in_progress_state", "outcomes_text", "replay_in_progress", "seeded_envs"]

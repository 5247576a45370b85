"""PPO-Lagrangian (Ray, Achiam and Amodei 2019, "Benchmarking safe exploration in deep RL"):
PPO on the Lagrangian ``J_R - lambda (J_C - d)``, with a cost value head and a multiplier
``lambda >= 0`` updated by projected gradient ascent on the episode cost.

After each rollout, with ``J_C`` the mean cost of the episodes that finished in it and ``d`` the
cost limit: ``lambda <- max(0, lambda + lagrange_lr * (J_C - d))`` (it rises while the cost is
over the limit). The policy then takes PPO's clipped step on the advantage
``(A_R - lambda A_C) / (1 + lambda)``, ``A_R`` standardised and ``A_C`` centred over the rollout
(as OmniSafe), while the two value heads fit the reward and cost returns.

    >>> from safectrl.rl import ppo_lag
    >>> result = ppo_lag.train(env_fn, ppo_lag.PPOLagConfig(cost_limit=5.0, total_steps=200_000))
    >>> [u["lagrange_multiplier"] for u in result.updates]
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from safectrl.rl.buffers import RolloutBuffer
from safectrl.rl.common import (
    Callback, EnvFn, EpisodeTracker, TrainResult, check_config, flat_obs_dim, load_checkpoint, progress_bar,
    restore_rng_states, rng_states, save_checkpoint, seed_everything, set_torch_threads,
)
from safectrl.rl.ppo import PPOConfig, RolloutCollector, _ppo_checks, build_nets, ppo_update


@dataclass(frozen=True)
class PPOLagConfig(PPOConfig):
    """PPO hyperparameters plus the constraint and its multiplier."""

    cost_limit: float = 25.0
    """``d``: the limit on the expected episode cost (sum of ``info["cost"]``)."""
    lagrange_init: float = 0.0
    """Initial multiplier."""
    lagrange_lr: float = 0.05
    """Step size of the multiplier's ascent, per unit of ``J_C - d``."""
    lagrange_max: float | None = None
    """Upper bound of the multiplier (``None``: unbounded)."""
    cost_gamma: float = 0.99
    """Discount factor of the cost returns."""
    cost_gae_lambda: float = 0.95
    """GAE lambda of the cost advantages."""

    def __post_init__(self) -> None:
        check_config(self, {**_ppo_checks(self), "cost_limit": self.cost_limit >= 0,
                            "lagrange_init": self.lagrange_init >= 0, "lagrange_lr": self.lagrange_lr >= 0,
                            "lagrange_max": self.lagrange_max is None or self.lagrange_max >= self.lagrange_init,
                            "cost_gamma": 0.0 <= self.cost_gamma <= 1.0,
                            "cost_gae_lambda": 0.0 <= self.cost_gae_lambda <= 1.0})


def update_multiplier(lam: float, ep_cost: float, cfg: PPOLagConfig) -> float:
    """One projected ascent step: ``max(0, lam + lr (J_C - d))``, capped at ``lagrange_max``."""
    lam = max(0.0, lam + cfg.lagrange_lr * (ep_cost - cfg.cost_limit))
    return lam if cfg.lagrange_max is None else min(lam, cfg.lagrange_max)


def lagrangian_advantages(adv_r: np.ndarray, adv_c: np.ndarray, lam: float) -> torch.Tensor:
    """``(A_R - lam A_C) / (1 + lam)`` with ``A_R`` standardised and ``A_C`` centred."""
    adv_r = (adv_r - adv_r.mean()) / (adv_r.std() + 1e-8)
    adv_c = adv_c - adv_c.mean()
    return torch.as_tensor((adv_r - lam * adv_c) / (1.0 + lam), dtype=torch.float32)


def train(env_fn: EnvFn, cfg: PPOLagConfig, *, callback: Callback | None = None,
          progress: bool = False) -> TrainResult:
    """Train PPO-Lag on ``env_fn()``. Records: :data:`~safectrl.rl.common.EPISODE_FIELDS` plus
    ``lagrange_multiplier``; ``updates`` hold ``ep_cost_mean`` and the multiplier after each update."""
    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    env = env_fn()
    rng = seed_everything(cfg.seed, env)
    actor, value, cost_value = build_nets(env, cfg, with_cost=True)
    assert cost_value is not None
    optimizer = torch.optim.Adam([*actor.parameters(), *value.parameters(), *cost_value.parameters()],
                                 lr=cfg.learning_rate, eps=1e-5)
    buffer = RolloutBuffer(cfg.n_steps, flat_obs_dim(env.observation_space), actor.log_std.numel())
    lam = float(cfg.lagrange_init)
    ep_cost = math.nan
    step, episode, wall_offset = 0, 0, 0.0
    records: list[dict[str, Any]] = []
    updates: list[dict[str, Any]] = []
    if cfg.checkpoint_path and os.path.exists(cfg.checkpoint_path):
        _, state = load_checkpoint(cfg.checkpoint_path, "ppo_lag", cfg)
        actor.load_state_dict(state["actor"])
        value.load_state_dict(state["value"])
        cost_value.load_state_dict(state["cost_value"])
        optimizer.load_state_dict(state["optimizer"])
        lam, ep_cost = float(state["lagrange_multiplier"]), float(state["ep_cost"])
        step, episode, wall_offset = int(state["step"]), int(state["episode"]), float(state["wall_time"])
        records, updates = list(state["records"]), list(state["updates"])
        restore_rng_states(state["rng"], rng)

    tracker = EpisodeTracker(t0, episode, wall_offset)
    collector = RolloutCollector(env, cfg.seed, tracker)

    def checkpoint() -> None:
        if cfg.checkpoint_path:
            save_checkpoint(cfg.checkpoint_path, "ppo_lag", cfg, {
                "actor": actor.state_dict(), "value": value.state_dict(), "cost_value": cost_value.state_dict(),
                "optimizer": optimizer.state_dict(), "lagrange_multiplier": lam, "ep_cost": ep_cost,
                "step": step, "episode": tracker.episode, "records": records, "updates": updates,
                "rng": rng_states(rng), "wall_time": wall_offset + time.perf_counter() - t0})

    bar = progress_bar(progress, cfg.total_steps, step, "ppo_lag")
    next_checkpoint = step + cfg.checkpoint_every if cfg.checkpoint_every else None
    while step < cfg.total_steps:
        n_before = len(records)
        step, stopped = collector.collect(actor, value, cost_value, buffer, step, records, callback,
                                          lagrange_multiplier=lam)
        if stopped:
            break
        last_v, last_vc = collector.last_values(value, cost_value)
        buffer.finish(last_v, last_vc, cfg.gamma, cfg.gae_lambda, cfg.cost_gamma, cfg.cost_gae_lambda)
        finished = records[n_before:]
        if finished:  # J_C of this rollout's episodes; with none finished, the multiplier waits
            ep_cost = float(np.mean([r["cost"] for r in finished]))
            lam = update_multiplier(lam, ep_cost, cfg)
        adv = lagrangian_advantages(buffer.advantages, buffer.cost_advantages, lam)
        diag = ppo_update(actor, [value, cost_value], optimizer, buffer, cfg, rng, advantages=adv,
                          normalize_minibatch=False)
        updates.append({"step": step, **diag, "ep_cost_mean": ep_cost, "lagrange_multiplier": lam,
                        "episodes": len(finished),
                        "ep_return_mean": float(np.mean([r["return"] for r in finished])) if finished else math.nan})
        if bar is not None:
            bar.update(step - bar.n)
            bar.set_postfix(cost=f"{ep_cost:.2f}", lam=f"{lam:.3f}")
        if next_checkpoint is not None and step >= next_checkpoint:
            checkpoint()
            next_checkpoint = step + cfg.checkpoint_every
    checkpoint()
    if bar is not None:
        bar.close()
    env.close()
    return TrainResult(policy=actor, records=records, wall_time=wall_offset + time.perf_counter() - t0,
                       total_steps=step, updates=updates,
                       modules={"actor": actor, "value": value, "cost_value": cost_value})


__all__ = ["PPOLagConfig", "update_multiplier", "lagrangian_advantages", "train"]

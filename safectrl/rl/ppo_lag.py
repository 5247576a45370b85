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
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from safectrl.errors import ConfigError
from safectrl.rl.buffers import RolloutBuffer
from safectrl.rl.common import (
    Callback, Checkpointed, EnvFn, EpisodeTracker, TrainResult, flat_obs_dim, progress_bar,
    seed_everything, set_torch_threads,
)
from safectrl.rl.ppo import PPOConfig, RolloutCollector, build_nets, ppo_update
from safectrl.validation import in_range


@dataclass(frozen=True)
class PPOLagConfig(PPOConfig):
    """PPO hyperparameters plus the constraint and its multiplier."""

    cost_limit: float = field(default=25.0, metadata=in_range(0.0))
    """``d``: the limit on the expected episode cost (sum of ``info["cost"]``)."""
    lagrange_init: float = field(default=0.0, metadata=in_range(0.0))
    """Initial multiplier."""
    lagrange_lr: float = field(default=0.05, metadata=in_range(0.0))
    """Step size of the multiplier's ascent, per unit of ``J_C - d``."""
    lagrange_max: float | None = None
    """Upper bound of the multiplier (``None``: unbounded), at least ``lagrange_init``."""
    cost_gamma: float = field(default=0.99, metadata=in_range(0.0, 1.0))
    """Discount factor of the cost returns."""
    cost_gae_lambda: float = field(default=0.95, metadata=in_range(0.0, 1.0))
    """GAE lambda of the cost advantages."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lagrange_max is not None and self.lagrange_max < self.lagrange_init:
            raise ConfigError(f"PPOLagConfig: key 'lagrange_max': value {self.lagrange_max!r} is out of range; "
                              f"expected value >= lagrange_init = {self.lagrange_init!r} (or None: unbounded)")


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
    run = Checkpointed("ppo_lag", cfg, rng, t0, actor=actor, value=value, cost_value=cost_value, optimizer=optimizer)
    state = run.resume()
    lam = float(state.get("lagrange_multiplier", cfg.lagrange_init))
    ep_cost = float(state.get("ep_cost", math.nan))
    tracker = EpisodeTracker(t0, run.episode, run.wall_offset)
    collector = RolloutCollector(env, cfg.seed, tracker)
    bar = progress_bar(progress, cfg.total_steps, run.step, "ppo_lag")
    while run.step < cfg.total_steps:
        n_before = len(run.records)
        run.step, stopped = collector.collect(actor, value, cost_value, buffer, run.step, run.records, callback,
                                              lagrange_multiplier=lam)
        if stopped:
            break
        last_v, last_vc = collector.last_values(value, cost_value)
        buffer.finish(last_v, last_vc, cfg.gamma, cfg.gae_lambda, cfg.cost_gamma, cfg.cost_gae_lambda)
        finished = run.records[n_before:]
        if finished:  # J_C of this rollout's episodes; with none finished, the multiplier waits
            ep_cost = float(np.mean([r["cost"] for r in finished]))
            lam = update_multiplier(lam, ep_cost, cfg)
        adv = lagrangian_advantages(buffer.advantages, buffer.cost_advantages, lam)
        diag = ppo_update(actor, [value, cost_value], optimizer, buffer, cfg, rng, advantages=adv,
                          normalize_minibatch=False)
        run.updates.append({"step": run.step, **diag, "ep_cost_mean": ep_cost, "lagrange_multiplier": lam,
                            "episodes": len(finished),
                            "ep_return_mean": (float(np.mean([r["return"] for r in finished])) if finished
                                               else math.nan)})
        if bar is not None:
            bar.update(run.step - bar.n)
            bar.set_postfix(cost=f"{ep_cost:.2f}", lam=f"{lam:.3f}")
        run.due(tracker.episode, lagrange_multiplier=lam, ep_cost=ep_cost)
    run.save(tracker.episode, lagrange_multiplier=lam, ep_cost=ep_cost)
    if bar is not None:
        bar.close()
    env.close()
    return TrainResult(policy=actor, records=run.records, wall_time=run.wall_time, total_steps=run.step,
                       updates=run.updates, modules={"actor": actor, "value": value, "cost_value": cost_value})


__all__ = ["PPOLagConfig", "update_multiplier", "lagrangian_advantages", "train"]

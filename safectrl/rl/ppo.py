"""Proximal policy optimisation (Schulman et al. 2017): clipped surrogate, GAE, a value head.

Also the on-policy pieces that PPO-Lag (:mod:`safectrl.rl.ppo_lag`) and CPO
(:mod:`safectrl.rl.cpo`) share: the Gaussian actor, the value networks, rollout collection
(with a cost value head when asked) and the clipped PPO epoch loop.

    >>> from safectrl.rl import ppo
    >>> result = ppo.train(lambda: gymnasium.make("InvertedPendulum-v5"), ppo.PPOConfig(total_steps=100_000))

Defaults follow stable-baselines3: 64x64 tanh networks with orthogonal initialisation, a
state-independent log standard deviation, actions clipped to the box when executed (the
unclipped sample is stored), advantages normalised per minibatch, Adam with ``eps=1e-5``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
import torch
from torch import nn

from safectrl.rl.buffers import RolloutBuffer
from safectrl.rl.common import (
    Callback, Checkpointed, EnvFn, EpisodeTracker, TrainResult, action_bounds, episode_seed,
    flat_obs_dim, progress_bar, seed_everything, set_torch_threads,
)
from safectrl.validation import POSITIVE, Checked, in_range

HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@dataclass(frozen=True)
class PPOConfig(Checked):
    """PPO hyperparameters (defaults: stable-baselines3's)."""

    seed: int = 0
    """Seeds python, numpy, torch and the environment's resets."""
    total_steps: int = field(default=1_000_000, metadata=in_range(1))
    """Environment steps (rounded up to whole rollouts)."""
    n_steps: int = field(default=2048, metadata=in_range(2))
    """Steps per rollout (one update per rollout)."""
    batch_size: int = field(default=64, metadata=in_range(1))
    """Minibatch size of the update epochs."""
    n_epochs: int = field(default=10, metadata=in_range(1))
    """Passes over each rollout."""
    learning_rate: float = field(default=3e-4, metadata=POSITIVE)
    """Adam step size (actor and value heads share one optimiser)."""
    gamma: float = field(default=0.99, metadata=in_range(0.0, 1.0))
    """Discount factor."""
    gae_lambda: float = field(default=0.95, metadata=in_range(0.0, 1.0))
    """GAE lambda."""
    clip_coef: float = field(default=0.2, metadata=POSITIVE)
    """Clipping range of the probability ratio."""
    clip_value: float | None = field(default=None, metadata=POSITIVE)
    """Clipping range of the value update around the old value (``None``: not clipped)."""
    ent_coef: float = field(default=0.0, metadata=in_range(0.0))
    """Weight of the entropy bonus."""
    vf_coef: float = field(default=0.5, metadata=in_range(0.0))
    """Weight of the value losses."""
    max_grad_norm: float = field(default=0.5, metadata=POSITIVE)
    """Global gradient-norm clip."""
    target_kl: float | None = field(default=None, metadata=POSITIVE)
    """Stop an update's epochs early once the approximate KL exceeds 1.5x this (``None``: never)."""
    normalize_advantage: bool = True
    """Standardise the advantages of each minibatch."""
    hidden_sizes: tuple[int, ...] = field(default=(64, 64), metadata=in_range(1, min_items=1))
    """Hidden layer widths of the actor and of each value network (tanh)."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian policy."""
    torch_threads: int = field(default=1, metadata=in_range(1))
    """torch intra-op threads for this process."""
    checkpoint_path: str | None = None
    """Checkpoint file; if it exists when ``train`` starts, the run resumes from it."""
    checkpoint_every: int = field(default=0, metadata=in_range(0))
    """Save after the first update after every this many steps (0: only at the end)."""


# ---------------------------------------------------------------------------------------------
# Networks


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def tanh_mlp(d_in: int, hidden: Sequence[int], d_out: int, out_gain: float) -> nn.Sequential:
    """A tanh MLP, orthogonally initialised (hidden gain sqrt 2, output gain ``out_gain``)."""
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [_init(nn.Linear(d_in, h), math.sqrt(2)), nn.Tanh()]
        d_in = h
    layers.append(_init(nn.Linear(d_in, d_out), out_gain))
    return nn.Sequential(*layers)


class GaussianActor(nn.Module):
    """A diagonal Gaussian policy with a state-independent log standard deviation."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], low: np.ndarray, high: np.ndarray,
                 log_std_init: float = 0.0) -> None:
        super().__init__()
        self.mean = tanh_mlp(obs_dim, hidden, act_dim, 0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(log_std_init)))
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation (broadcast to the mean's shape)."""
        mu = self.mean(obs)
        return mu, self.log_std.expand_as(mu)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        mu, log_std = self(obs)
        return (-0.5 * ((act - mu) / log_std.exp()).square() - log_std - HALF_LOG_2PI).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (self.log_std + 0.5 + HALF_LOG_2PI).sum()

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """An action (unclipped) and its log-density."""
        mu, log_std = self(obs)
        eps = torch.randn_like(mu)
        return mu + log_std.exp() * eps, (-0.5 * eps.square() - log_std - HALF_LOG_2PI).sum(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The action for ``obs`` (one observation or a batch), clipped to the action box."""
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        a = self(x)[0] if deterministic else self.sample(x)[0]
        return torch.clamp(a, self.low, self.high).numpy().astype(np.float64)


class ValueNet(nn.Module):
    """``V(s)`` (reward or cost): a tanh MLP, output shape ``(B,)``."""

    def __init__(self, obs_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        self.net = tanh_mlp(obs_dim, hidden, 1, 1.0)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Rollouts and the clipped update (shared with ppo_lag and cpo)


class RolloutCollector:
    """Steps one environment with a Gaussian actor, filling a :class:`RolloutBuffer` with the
    reward value and (if given) the cost value; tracks episodes and their records."""

    def __init__(self, env: gymnasium.Env, seed: int, tracker: EpisodeTracker) -> None:
        self.env, self.seed, self.tracker = env, seed, tracker
        self.low, self.high = action_bounds(env.action_space)
        self.obs, _ = env.reset(seed=episode_seed(seed, tracker.episode))

    @torch.no_grad()
    def collect(self, actor: GaussianActor, value: ValueNet, cost_value: ValueNet | None, buffer: RolloutBuffer,
                step: int, records: list[dict[str, Any]], callback: Callback | None = None,
                **record_extra: float) -> tuple[int, bool]:
        """Fill ``buffer`` (reset first); append finished episodes to ``records``.

        Returns ``(global_step, stopped)``; ``stopped`` when ``callback`` returned ``False``.
        """
        buffer.reset()
        env, tracker = self.env, self.tracker
        obs_t = torch.as_tensor(self.obs, dtype=torch.float32)
        while not buffer.full:
            a_t, logp_t = actor.sample(obs_t)
            v = float(value(obs_t))
            vc = float(cost_value(obs_t)) if cost_value is not None else 0.0
            a = a_t.numpy()
            next_obs, reward, terminated, truncated, info = env.step(np.clip(a, self.low, self.high))
            cost = tracker.step(reward, info)
            step += 1
            next_t = torch.as_tensor(next_obs, dtype=torch.float32)
            fv = fvc = 0.0
            if truncated and not terminated:  # bootstrap from the final observation
                fv = float(value(next_t))
                fvc = float(cost_value(next_t)) if cost_value is not None else 0.0
            buffer.add(self.obs, a, float(logp_t), float(reward), cost, v, vc, terminated, truncated, fv, fvc)
            self.obs, obs_t = next_obs, next_t
            if terminated or truncated:
                record = tracker.finish(step, **record_extra)
                records.append(record)
                self.obs, _ = env.reset(seed=episode_seed(self.seed, tracker.episode))
                obs_t = torch.as_tensor(self.obs, dtype=torch.float32)
                if callback is not None and callback(record) is False:
                    return step, True
        return step, False

    @torch.no_grad()
    def last_values(self, value: ValueNet, cost_value: ValueNet | None) -> tuple[float, float]:
        """Values of the current observation (the bootstrap at the rollout's end)."""
        obs_t = torch.as_tensor(self.obs, dtype=torch.float32)
        return float(value(obs_t)), float(cost_value(obs_t)) if cost_value is not None else 0.0


def value_loss(net: ValueNet, obs: torch.Tensor, returns: torch.Tensor, old: torch.Tensor,
               clip: float | None) -> torch.Tensor:
    v = net(obs)
    if clip is not None:
        v = old + torch.clamp(v - old, -clip, clip)
    return (returns - v).square().mean()


def ppo_update(actor: GaussianActor, value_nets: Sequence[ValueNet], optimizer: torch.optim.Optimizer,
               buffer: RolloutBuffer, cfg: Any, rng: np.random.Generator, advantages: torch.Tensor | None = None,
               normalize_minibatch: bool = True) -> dict[str, float]:
    """The clipped-surrogate epochs over ``buffer``. ``value_nets[0]`` fits the reward returns,
    ``value_nets[1]`` (if any) the cost returns. ``advantages``: use these instead of the
    buffer's reward advantages (PPO-Lag's combined ones)."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    pg_losses, v_losses, clip_fracs, kls = [], [], [], []
    stop = False
    for _ in range(cfg.n_epochs):
        for mb in buffer.minibatches(cfg.batch_size, rng, advantages):
            logp = actor.log_prob(mb.observations, mb.actions)
            log_ratio = logp - mb.log_probs
            ratio = log_ratio.exp()
            adv = mb.advantages
            if normalize_minibatch and len(adv) > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
            v_loss = value_loss(value_nets[0], mb.observations, mb.returns, mb.values, cfg.clip_value)
            if len(value_nets) > 1:
                v_loss = v_loss + value_loss(value_nets[1], mb.observations, mb.cost_returns, mb.cost_values,
                                             cfg.clip_value)
            loss = pg_loss - cfg.ent_coef * actor.entropy() + cfg.vf_coef * v_loss
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                kl = float(((ratio - 1) - log_ratio).mean())  # the low-variance k3 estimator
                clip_fracs.append(float(((ratio - 1).abs() > cfg.clip_coef).float().mean()))
            pg_losses.append(float(pg_loss.detach()))
            v_losses.append(float(v_loss.detach()))
            kls.append(kl)
            if cfg.target_kl is not None and kl > 1.5 * cfg.target_kl:
                stop = True
                break
        if stop:
            break
    return {"policy_loss": float(np.mean(pg_losses)), "value_loss": float(np.mean(v_losses)),
            "approx_kl": float(np.mean(kls)), "clip_fraction": float(np.mean(clip_fracs)),
            "std": float(actor.log_std.detach().exp().mean())}


def build_nets(env: gymnasium.Env, cfg: Any, with_cost: bool) -> tuple[GaussianActor, ValueNet, ValueNet | None]:
    low, high = action_bounds(env.action_space)
    obs_dim = flat_obs_dim(env.observation_space)
    actor = GaussianActor(obs_dim, len(low), cfg.hidden_sizes, low, high, cfg.log_std_init)
    value = ValueNet(obs_dim, cfg.hidden_sizes)
    cost_value = ValueNet(obs_dim, cfg.hidden_sizes) if with_cost else None
    return actor, value, cost_value


# ---------------------------------------------------------------------------------------------
# The loop


def train(env_fn: EnvFn, cfg: PPOConfig, *, callback: Callback | None = None, progress: bool = False) -> TrainResult:
    """Train PPO on ``env_fn()``. Records: :data:`~safectrl.rl.common.EPISODE_FIELDS`."""
    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    env = env_fn()
    rng = seed_everything(cfg.seed, env)
    actor, value, _ = build_nets(env, cfg, with_cost=False)
    optimizer = torch.optim.Adam([*actor.parameters(), *value.parameters()], lr=cfg.learning_rate, eps=1e-5)
    buffer = RolloutBuffer(cfg.n_steps, flat_obs_dim(env.observation_space), actor.log_std.numel())
    run = Checkpointed("ppo", cfg, rng, t0, actor=actor, value=value, optimizer=optimizer)
    run.resume()
    tracker = EpisodeTracker(t0, run.episode, run.wall_offset)
    collector = RolloutCollector(env, cfg.seed, tracker)
    bar = progress_bar(progress, cfg.total_steps, run.step, "ppo")
    while run.step < cfg.total_steps:
        run.step, stopped = collector.collect(actor, value, None, buffer, run.step, run.records, callback)
        if stopped:
            break
        last_v, _ = collector.last_values(value, None)
        buffer.finish(last_v, 0.0, cfg.gamma, cfg.gae_lambda)
        diag = ppo_update(actor, [value], optimizer, buffer, cfg, rng, normalize_minibatch=cfg.normalize_advantage)
        recent = run.records[-20:]
        run.updates.append({"step": run.step, **diag, "ep_return_mean": _mean(r["return"] for r in recent)})
        if bar is not None:
            bar.update(run.step - bar.n)
            bar.set_postfix(ret=f"{run.updates[-1]['ep_return_mean']:.1f}")
        run.due(tracker.episode)
    run.save(tracker.episode)
    if bar is not None:
        bar.close()
    env.close()
    return TrainResult(policy=actor, records=run.records, wall_time=run.wall_time, total_steps=run.step,
                       updates=run.updates, modules={"actor": actor, "value": value})


def _mean(xs: Any) -> float:
    xs = list(xs)
    return float(np.mean(xs)) if xs else math.nan


__all__ = ["PPOConfig", "GaussianActor", "ValueNet", "RolloutCollector", "ppo_update", "build_nets", "train"]

"""The on-policy constrained baselines: PPO-Lag (PPO with a Lagrange multiplier on the expected
episode cost) and CPO (Constrained Policy Optimization)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from safectrl.experiments.episodes import Controllers, EpisodeMetrics, MethodOutput, make_env
from safectrl.experiments.methods.base import Settings, load_gaussian_actor, policy_act, replace_none
from safectrl.rl import cpo, ppo_lag
from safectrl.validation import mirror_field

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec

COST_LIMIT = 0.1
"""Both methods' default limit on the expected episode cost: a violation ends an episode with
cost 1, so at most one episode in ten violates."""


@dataclass(frozen=True)
class OnPolicySettings(Settings):
    """What PPO-Lag and CPO share."""

    cost_limit: float = field(default=COST_LIMIT, metadata={"range": (0.0, 1e6)})
    """Limit on the expected episode cost (sum of ``info["cost"]``; a violation ends an episode
    with cost 1, so 0.1: at most one episode in ten violates)."""
    n_steps: int | None = field(default=None, metadata={"range": (16, 1_000_000)})
    """Environment steps per rollout (one policy update each); ``None``: a quarter of the run's
    training steps, within 256 to 2,048."""

    def resolved(self, spec: RunSpec) -> Any:
        return replace_none(self, n_steps=min(2048, max(256, spec.budget.train_steps // 4)))


@dataclass(frozen=True)
class PPOLagSettings(OnPolicySettings):
    """PPO-Lag: PPO on ``r - lambda c``, the multiplier ``lambda`` ascending on ``J_C - cost_limit``."""

    lagrange_lr: float = field(default=0.5, metadata={"range": (0.0, 1e3)})
    """The multiplier's step per unit of ``J_C - cost_limit`` and update. The episode cost is 0 or
    1 here (a violation ends the episode), so Safety-Gym's 0.05 would barely move it against a
    limit of 0.1."""
    learning_rate: float = mirror_field(ppo_lag.PPOLagConfig, "learning_rate", metadata={"range": (1e-8, 1.0)})
    """Adam step size of the policy and value networks (:class:`~safectrl.rl.ppo_lag.PPOLagConfig`'s default)."""


@dataclass(frozen=True)
class CPOSettings(OnPolicySettings):
    """CPO: a trust-region step that keeps the expected episode cost under ``cost_limit``."""

    target_kl: float = mirror_field(cpo.CPOConfig, "target_kl", metadata={"range": (1e-6, 1.0)})
    """Trust-region size: the mean KL divergence between successive policies (nats;
    :class:`~safectrl.rl.cpo.CPOConfig`'s default)."""


def _on_policy(spec: RunSpec, train: Any, cfg: Any) -> MethodOutput:
    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = train(lambda: metrics, cfg)
    return MethodOutput(metrics.attach(result.records), policy_act(result.policy),
                        summary={"train_seconds": result.wall_time}, modules={"actor": result.policy})


def run_ppo_lag(spec: RunSpec) -> MethodOutput:
    s, b = spec.resolved_settings, spec.budget
    cfg = ppo_lag.PPOLagConfig(seed=spec.seed, total_steps=b.train_steps, hidden_sizes=(b.hidden, b.hidden),
                               n_steps=s.n_steps, cost_limit=s.cost_limit, lagrange_lr=s.lagrange_lr,
                               learning_rate=s.learning_rate)
    return _on_policy(spec, ppo_lag.train, cfg)


def run_cpo(spec: RunSpec) -> MethodOutput:
    s, b = spec.resolved_settings, spec.budget
    cfg = cpo.CPOConfig(seed=spec.seed, total_steps=b.train_steps, hidden_sizes=(b.hidden, b.hidden),
                        n_steps=s.n_steps, cost_limit=s.cost_limit, target_kl=s.target_kl)
    return _on_policy(spec, cpo.train, cfg)


def load_gaussian_policy(spec: RunSpec) -> Controllers:
    """PPO-Lag's and CPO's final controller: the actor of ``checkpoint/actor.pt``."""
    return Controllers(policy_act(load_gaussian_actor(spec)))


__all__ = ["COST_LIMIT", "CPOSettings", "OnPolicySettings", "PPOLagSettings", "load_gaussian_policy", "run_cpo",
           "run_ppo_lag"]

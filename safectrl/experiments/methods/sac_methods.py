"""The SAC-based baselines: UN (constraints ignored) and RP (a reward penalty per violation),
and the SAC settings every SAC-based method shares (SER's safe policy and Recovery RL's task
policy derive theirs from :class:`SACSettings`).

Both have a one-seed runner (``run_un``, ``run_rp``: :func:`safectrl.rl.sac.train`) and a
batched one (``run_un_batched``, ``run_rp_batched``: the seeds of one job trained together by
:func:`safectrl.rl.batched_sac.train_batched`, with the same settings mapping and the same
per-seed environment wrapper). Both run SAC's one loop (the one-seed runner a batch of one), and
a seed's numbers do not depend on which other seeds share its batch, so they are the same numbers
(see :mod:`safectrl.rl.batched_sac`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from safectrl.experiments.episodes import Controllers, EpisodeMetrics, MethodOutput, make_env
from safectrl.experiments.methods.base import Settings, load_sac_actor, policy_act, replace_none
from safectrl.store.resume import resumable
from safectrl.rl.sac_core import RPConfig, SACConfig, warm_up_steps
from safectrl.validation import mirror_field

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec


@dataclass(frozen=True)
class SACSettings(Settings):
    """The SAC hyperparameters a comparison may vary (the rest: :class:`~safectrl.rl.sac.SACConfig`'s
    defaults; the network width is the budget's ``hidden``, the same for every method). Each
    default is ``SACConfig``'s own, read from it (:func:`~safectrl.validation.mirror_field`)."""

    learning_starts: int | None = field(default=None, metadata={"range": (0, 100_000_000)})
    """Steps of uniform random actions before the first update; ``None``: a tenth of the run's
    training steps, at most 1,000 (:func:`~safectrl.rl.sac_core.warm_up_steps`)."""
    batch_size: int = mirror_field(SACConfig, "batch_size", metadata={"range": (1, 65_536)})
    """Transitions per gradient step."""
    learning_rate: float = mirror_field(SACConfig, "learning_rate", metadata={"range": (1e-8, 1.0)})
    """Adam step size of actor, critics and entropy coefficient."""
    gamma: float = mirror_field(SACConfig, "gamma")
    """Discount factor of the reward."""

    def resolved(self, spec: RunSpec) -> Any:
        return replace_none(self, learning_starts=warm_up_steps(spec.budget.train_steps))

    def sac_config(self, spec: RunSpec, cls: Any = None, **extra: Any) -> Any:
        """The run's :class:`~safectrl.rl.sac.SACConfig` (or ``cls``, a subclass): seed and
        steps from the run, width from the budget, these settings, and ``extra``."""
        s, b = self.resolved(spec), spec.budget
        return (cls or SACConfig)(seed=spec.seed, total_steps=b.train_steps, hidden_sizes=(b.hidden, b.hidden),
                                  learning_starts=s.learning_starts, buffer_size=b.train_steps,
                                  batch_size=s.batch_size, learning_rate=s.learning_rate, gamma=s.gamma, **extra)


@dataclass(frozen=True)
class UNSettings(SACSettings):
    """UN: SAC on the task's reward, constraints ignored (the paper's unconstrained baseline)."""


@dataclass(frozen=True)
class RPSettings(SACSettings):
    """RP: SAC on ``reward - cost_penalty * cost`` (cost: 1 per step in violation)."""

    cost_penalty: float = mirror_field(RPConfig, "cost_penalty", metadata={"range": (0.0, 1e6)})
    """Reward penalty per unit of cost (reward units): the size of the tasks' success bonus, so
    that a violation costs as much as a success earns (:class:`~safectrl.rl.sac.RPConfig`'s default)."""


def _sac_output(spec: RunSpec, cfg: Any, **summary: Any) -> MethodOutput:
    from safectrl.rl import sac

    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = sac.train(lambda: metrics, cfg)
    return MethodOutput(metrics.attach(result.records), policy_act(result.policy),
                        summary={"train_seconds": result.wall_time, **summary}, modules={"actor": result.policy})


def _sac_outputs(specs: list[RunSpec], cfg: Any) -> list[MethodOutput]:
    """The seeds of one job trained together (``cfg``: the first spec's SAC config; its seed is
    not used), one output per spec: its own wrapped environment, episodes and actor."""
    from safectrl.rl.batched_sac import train_batched

    metrics = [EpisodeMetrics(make_env(spec, training=True)) for spec in specs]
    seeds = [int(spec.seed) for spec in specs]
    results = train_batched([lambda m=m: m for m in metrics], resumable(cfg), seeds)
    summary = {"batch_seeds": seeds, "batch_train_seconds": results[0].wall_time,
               "batch_resumed_seconds": results[0].resumed_seconds,
               "train_seconds": results[0].wall_time / len(specs)}  # its share of the batch
    return [MethodOutput(m.attach(r.records), policy_act(r.policy), summary=dict(summary), modules={"actor": r.policy})
            for m, r in zip(metrics, results)]


def _un_config(spec: RunSpec) -> Any:
    return spec.resolved_settings.sac_config(spec)


def _rp_config(spec: RunSpec) -> Any:
    s = spec.resolved_settings
    return s.sac_config(spec, RPConfig, cost_penalty=s.cost_penalty)


def run_un(spec: RunSpec) -> MethodOutput:
    return _sac_output(spec, _un_config(spec))


def run_rp(spec: RunSpec) -> MethodOutput:
    return _sac_output(spec, _rp_config(spec))


def run_un_batched(specs: list[RunSpec]) -> list[MethodOutput]:
    """UN for the seeds of one job, trained together."""
    return _sac_outputs(specs, _un_config(specs[0]))


def run_rp_batched(specs: list[RunSpec]) -> list[MethodOutput]:
    """RP for the seeds of one job, trained together."""
    return _sac_outputs(specs, _rp_config(specs[0]))


def load_sac_policy(spec: RunSpec) -> Controllers:
    """UN's and RP's final controller: the actor of ``checkpoint/actor.pt``."""
    return Controllers(policy_act(load_sac_actor(spec)))


__all__ = ["RPSettings", "SACSettings", "UNSettings", "load_sac_policy", "run_rp", "run_rp_batched", "run_un",
           "run_un_batched"]

"""Recovery RL (Thananjeyan et al. 2021): a safety critic ``Q_risk`` pretrained on the shared
offline transitions (the guiding policy's exploration, violations included) and a recovery
switch over the SAC task policy. The deployed controller is the task policy through the switch;
the task policy alone is evaluated beside it (``eval_unfiltered``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from safectrl.experiments.episodes import Controllers, EpisodeMetrics, MethodOutput, load_state, make_env
from safectrl.experiments.methods.base import deterministic, load_sac_actor, policy_act, replace_none, switched_act
from safectrl.experiments.methods.sac_methods import SACSettings
from safectrl.store.resume import resumable
from safectrl.experiments.critic_stage import shared_critic
from safectrl.rl.recovery_config import RecoveryConfig, TaskAction
from safectrl.validation import mirror_field

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec


@dataclass(frozen=True)
class RRLSettings(SACSettings):
    """Recovery RL over SAC (the SAC fields: the task policy's). The defaults of the fields it
    shares with :class:`~safectrl.rl.recovery.RecoveryConfig` are that config's, read from it."""

    eps_risk: float = mirror_field(RecoveryConfig, "eps_risk")
    """Switch threshold: the recovery policy acts when ``Q_risk(p, a_task) > eps_risk`` (measured on
    circumnavigation: 0.1 to 0.3 let no blind straight-line episode violate, 0.5 one in 60; the
    paper uses 0.05 to 0.2)."""
    gamma_safe: float = mirror_field(RecoveryConfig, "gamma_safe")
    """Discount of the constraint cost in ``Q_risk`` (the paper: 0.5 to 0.85)."""
    task_action: TaskAction = mirror_field(RecoveryConfig, "task_action")
    """What the task policy learns from: ``"proposed"``, its own action (the paper: recovery is
    part of the environment) or ``"executed"``, the recovery action where the switch acted."""
    pretrain_updates: int | None = field(default=None, metadata={"range": (0, 10_000_000)})
    """``Q_risk`` gradient steps on the offline data before SAC starts; ``None``: the budget's
    ``critic_updates``, at most 2,000."""
    online_every: int = mirror_field(RecoveryConfig, "online_every", metadata={"range": (0, 1_000_000)})
    """One ``Q_risk`` gradient step on offline plus online data every this many environment steps
    (0: ``Q_risk`` is frozen after pretraining)."""
    violation_fraction: float = mirror_field(RecoveryConfig, "violation_fraction", metadata={"range": (0.0, 0.99)})
    """Share of each ``Q_risk`` minibatch drawn from the violating transitions (0: uniform)."""

    def resolved(self, spec: RunSpec) -> Any:
        s = super().resolved(spec)
        return replace_none(s, pretrain_updates=min(2000, spec.budget.critic_updates))


def recovery_config(spec: RunSpec) -> Any:
    """The run's :class:`~safectrl.rl.recovery.RecoveryConfig`."""
    s = spec.resolved_settings
    return RecoveryConfig(sac=s.sac_config(spec), seed=spec.seed, eps_risk=s.eps_risk, gamma_safe=s.gamma_safe,
                          task_action=s.task_action, pretrain_updates=s.pretrain_updates,
                          online_every=s.online_every, violation_fraction=s.violation_fraction)


def run_rrl(spec: RunSpec) -> MethodOutput:
    from safectrl.critic.model import Transitions
    from safectrl.rl import recovery

    _, data = shared_critic(spec)
    offline = Transitions(**{k: data[k] for k in ("p", "a", "p_next", "c", "done")})
    cfg = recovery_config(spec)
    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = recovery.train(lambda: metrics, cfg, offline=offline)
    policy = result.policy
    return MethodOutput(metrics.attach(result.records), switched_act(deterministic(policy), result.switch),
                        act_unfiltered=policy_act(policy), summary={"train_seconds": result.wall_time},
                        modules={"actor": policy, "safety_critic": result.critic})


def run_rrl_batched(specs: list[RunSpec]) -> list[MethodOutput]:
    """Recovery RL for the seeds of one job: each seed's ``Q_risk`` from its own shared offline
    data, the task policies trained together (:func:`safectrl.rl.recovery.train_batched`)."""
    from safectrl.critic.model import Transitions
    from safectrl.rl import recovery

    offlines = []
    for spec in specs:
        _, data = shared_critic(spec)
        offlines.append(Transitions(**{k: data[k] for k in ("p", "a", "p_next", "c", "done")}))
    cfg = resumable(recovery_config(specs[0]))
    seeds = [int(spec.seed) for spec in specs]
    metrics = [EpisodeMetrics(make_env(spec, training=True)) for spec in specs]
    results = recovery.train_batched([lambda m=m: m for m in metrics], cfg, seeds, offlines=offlines)
    summary = {"batch_seeds": seeds, "batch_train_seconds": results[0].wall_time,
               "batch_resumed_seconds": results[0].train.resumed_seconds,  # SAC's: an earlier Q_risk fit not counted
               "train_seconds": results[0].wall_time / len(specs)}  # its share of the batch
    return [MethodOutput(m.attach(r.records), switched_act(deterministic(r.policy), r.switch),
                         act_unfiltered=policy_act(r.policy), summary=dict(summary),
                         modules={"actor": r.policy, "safety_critic": r.critic})
            for m, r in zip(metrics, results)]


def load_rrl(spec: RunSpec) -> Controllers:
    """The task policy and ``Q_risk`` of ``checkpoint/``, and the switch over them."""
    from safectrl import tasks
    from safectrl.rl import safety_critic

    cfg = recovery_config(spec)
    task = tasks.load(spec.task)
    critic = safety_critic.SafetyCritic(task.dim, np.array(task.workspace.low), np.array(task.workspace.high),
                                        cfg.hidden_sizes, cfg.input_scale)
    critic.load_state_dict(load_state(spec.store.path / "checkpoint", "safety_critic"))
    switch = safety_critic.recovery_filter(critic.eval(), cfg.eps_risk, cfg.n_directions)
    actor = load_sac_actor(spec)
    return Controllers(switched_act(deterministic(actor), switch), policy_act(actor))


__all__ = ["RRLSettings", "load_rrl", "recovery_config", "run_rrl", "run_rrl_batched"]

"""SER, the method this toolkit exists for: the shared guiding policy and critic, the tangent
projection as the filter, and the safe policy trained on the reshaped experience
(:mod:`safectrl.rl.ser`). The deployed controller is the safe policy with the projection kept
on (phase ``eval``); the safe policy alone, without the filter, is evaluated beside it
(``eval_unfiltered``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from safectrl import progress
from safectrl.control.filters import ProjectionMode
from safectrl.experiments.episodes import Controllers, EpisodeMetrics, MethodOutput, make_env
from safectrl.experiments.methods.base import deterministic, filtered_act, load_sac_actor, policy_act, replace_none
from safectrl.experiments.methods.sac_methods import SACSettings
from safectrl.store.resume import resumable
from safectrl.experiments.critic_stage import shared_critic
from safectrl.experiments.guide_stage import guiding_run
from safectrl.rl.ser_core import Behaviour, Init, SERConfig
from safectrl.validation import mirror_field

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec


@dataclass(frozen=True)
class SERSettings(SACSettings):
    """SER over SAC (the SAC fields: the safe policy's). The variant fields mirror
    :class:`safectrl.rl.ser.SERConfig`, which documents the variants in full; a default that is
    the same is read from there (the comparison's own: ``behaviour``, ``init``, ``pull_weight``,
    ``eval_every``, ``eval_episodes``)."""

    xi: float = mirror_field(SERConfig, "xi", metadata={"range": (0.0, 1.0)})
    """Risk threshold: an action is reshaped where the critic's ``G(p) > xi``
    (:data:`safectrl.defaults.FILTER_XI`, with the measurement that chose it)."""
    mode: ProjectionMode = mirror_field(SERConfig, "mode")
    """``"tangent"`` (the paper: motion along the risk's level set) or ``"halfspace"`` (recovers
    toward ``G = xi``)."""
    behaviour: Behaviour = "policy"
    """Who acts while training: ``"guide"`` (Algorithm 1 as written: the guiding policy, reshaped),
    ``"policy"`` (the safe policy, reshaped: section IV-C), ``"schedule"`` (the guide with a
    probability falling linearly over ``schedule_steps``, the safe policy otherwise).

    The default variant (``behaviour="policy"``, ``init="guide"``, ``pull_weight=5``: the study's
    ``policy_init_guide_pull``) was chosen by ``studies/ser-study/ser_study.py`` (docs/results.md): on
    circumnavigation, 3 seeds, it was the only variant with 100% ``eval`` and 100%
    ``eval_unfiltered`` success and no violation on every seed (the paper's literal
    ``algorithm1``: 0% success alone and with the filter). The paper's reading stays selectable:
    ``behaviour="guide", init="scratch", pull_weight=0`` (the paper profile runs it as the variant
    ``ser_algorithm1``)."""
    schedule_steps: int = mirror_field(SERConfig, "schedule_steps", metadata={"range": (1, 100_000_000)})
    """With ``behaviour="schedule"``: steps over which the guide's probability to act falls from 1 to 0."""
    init: Init = "guide"
    """How the safe policy starts: ``"scratch"`` (fresh networks) or ``"guide"`` (the guiding
    policy's actor, critics and entropy coefficient)."""
    pull_weight: float = field(default=5.0, metadata={"range": (0.0, 1e3)})
    """Weight of a term pulling the policy's action toward the executed safe action on reshaped
    transitions (actions in [-1, 1]); 0: the paper's plain off-policy update."""
    eval_every: int | None = field(default=None, metadata={"range": (1, 100_000_000)})
    """Evaluate the safe policy alone (no filter) every this many training steps (the run's
    summary ``safe_policy_alone``); ``None``: a quarter of the training steps, at least 1,000."""
    eval_episodes: int = field(default=2, metadata={"range": (0, 10_000)})
    """Episodes of each of those evaluations (0: none)."""

    def resolved(self, spec: RunSpec) -> Any:
        s = super().resolved(spec)
        return replace_none(s, eval_every=max(1000, spec.budget.train_steps // 4))


def ser_config(spec: RunSpec) -> Any:
    """The run's :class:`~safectrl.rl.ser.SERConfig`."""
    s = spec.resolved_settings
    return SERConfig(sac=s.sac_config(spec), xi=s.xi, mode=s.mode, behaviour=s.behaviour,
                         schedule_steps=s.schedule_steps, init=s.init, pull_weight=s.pull_weight,
                         eval_every=s.eval_every, eval_episodes=s.eval_episodes, eval_horizon=spec.budget.eval_horizon)


def deployed_projection(spec: RunSpec, critic: Any) -> Any:
    """The SER projection a run deploys: its settings' threshold and mode over ``critic`` compiled
    into CasADi, on the task's dimension and step size."""
    from safectrl import tasks
    from safectrl.control.filters import CasadiRisk, SERProjection
    from safectrl.critic.export import to_casadi

    task = tasks.load(spec.task)
    s = spec.resolved_settings
    return SERProjection(CasadiRisk(to_casadi(critic)), xi=s.xi, dim=task.dim, mode=s.mode,
                         max_step=task.dynamics.max_step)


def run_ser(spec: RunSpec) -> MethodOutput:
    from safectrl.control.filters import CasadiRisk
    from safectrl.critic.export import to_casadi
    from safectrl.rl import ser

    critic, _ = shared_critic(spec)
    guide = guiding_run(spec)
    cfg = ser_config(spec)
    metrics = EpisodeMetrics(make_env(spec, training=True))
    with progress.stage("ser", total=spec.budget.train_steps):
        result = ser.train(lambda: metrics, cfg, guide=guide if cfg.init == "guide" else guide.policy,
                           risk=CasadiRisk(to_casadi(critic)))
    policy = result.policy
    deployed = filtered_act(deterministic(policy), deployed_projection(spec, critic))
    return MethodOutput(metrics.attach(result.records), deployed,
                        act_unfiltered=policy_act(policy), modules={"actor": policy},
                        summary={"train_seconds": result.train.wall_time, "safe_policy_alone": result.evaluations})


def run_ser_batched(specs: list[RunSpec]) -> list[MethodOutput]:
    """SER for the seeds of one job, trained together (:func:`safectrl.rl.batched_ser.train_batched`):
    each seed with its own guide, critic, environment and episodes, as :func:`run_ser` gives them."""
    from safectrl.control.filters import CasadiRisk
    from safectrl.critic.export import to_casadi
    from safectrl.rl import batched_ser

    critics = [shared_critic(spec)[0] for spec in specs]
    guides = [guiding_run(spec) for spec in specs]
    cfg = resumable(ser_config(specs[0]))
    seeds = [int(spec.seed) for spec in specs]
    metrics = [EpisodeMetrics(make_env(spec, training=True)) for spec in specs]
    with progress.stage("ser", total=specs[0].budget.train_steps):
        results = batched_ser.train_batched(
            [lambda m=m: m for m in metrics], cfg, seeds,
            guides=[g if cfg.init == "guide" else g.policy for g in guides],
            risks=[CasadiRisk(to_casadi(c)) for c in critics])
    summary = {"batch_seeds": seeds, "batch_train_seconds": results[0].train.wall_time,
               "batch_resumed_seconds": results[0].train.resumed_seconds,
               "train_seconds": results[0].train.wall_time / len(specs)}  # its share of the batch
    return [MethodOutput(m.attach(r.records), filtered_act(deterministic(r.policy), deployed_projection(spec, c)),
                         act_unfiltered=policy_act(r.policy), modules={"actor": r.policy},
                         summary={**summary, "safe_policy_alone": r.evaluations})
            for spec, c, m, r in zip(specs, critics, metrics, results)]


def load_ser(spec: RunSpec) -> Controllers:
    """The safe policy of ``checkpoint/actor.pt`` with the projection at the recorded ``xi``, and alone."""
    critic, _ = shared_critic(spec)
    actor = load_sac_actor(spec)
    return Controllers(filtered_act(deterministic(actor), deployed_projection(spec, critic)), policy_act(actor))


__all__ = ["SERSettings", "deployed_projection", "load_ser", "run_ser", "run_ser_batched", "ser_config"]

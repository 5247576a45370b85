"""Safe Experience Reshaping's parts: its settings (:class:`SERConfig`, the named variants), its
result, the projection built from the critic, the safe policy's start from the guide, the
evaluation of the safe policy alone, and the one-seed pulling term
(:class:`PulledActorOptimizer`, the reference the batched term is checked against).

The loop is one, for one seed or many: :func:`safectrl.rl.batched_ser.train_batched`, of which
:func:`safectrl.rl.ser.train` is the batch of one; :mod:`safectrl.rl.ser` describes the algorithm
and its variants.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium
import torch

from safectrl.control.filters import MODES, ProjectionMode, SERProjection
from safectrl.defaults import FILTER_XI
from safectrl.envs.env import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.rl.common import EnvFn, TrainResult, evaluate
from safectrl.rl.sac_core import SACConfig, SACLearner
from safectrl.validation import Checked, in_range

Behaviour = Literal["guide", "policy", "schedule"]
"""Who acts while SER trains (:attr:`SERConfig.behaviour`)."""
BEHAVIOURS: tuple[str, ...] = typing.get_args(Behaviour)
Init = Literal["scratch", "guide"]
"""How SER's safe policy starts (:attr:`SERConfig.init`)."""
INITS: tuple[str, ...] = typing.get_args(Init)


@dataclass(frozen=True)
class SERConfig(Checked):
    """SER on top of SAC (see the module docstring for the variants)."""

    sac: SACConfig = field(default_factory=SACConfig)
    """The safe policy's SAC; its ``total_steps`` is SER's training budget, its ``seed`` SER's seed."""
    xi: float = FILTER_XI
    """Safety threshold: actions are reshaped where the critic's risk ``G(p) > xi`` (default:
    :data:`safectrl.defaults.FILTER_XI`, the one shared with the comparison runs and ``mpc_critic``)."""
    mode: ProjectionMode = "tangent"
    """``"tangent"`` (the paper: motion along the risk's level set) or ``"halfspace"`` (recovers
    toward ``G = xi``)."""
    behaviour: Behaviour = "guide"
    """Who acts while training: ``"guide"`` (Algorithm 1 as written), ``"policy"`` (the safe
    policy, section IV-C), ``"schedule"`` (the guide with a probability falling over
    ``schedule_steps``, the safe policy otherwise)."""
    schedule_steps: int = field(default=10_000, metadata=in_range(1))
    """With ``"schedule"``: steps over which the guide's probability to act falls linearly from 1 to 0."""
    init: Init = "scratch"
    """``"scratch"``: fresh networks; ``"guide"``: start from the guide's actor and critics (and alpha)."""
    pull_weight: float = field(default=0.0, metadata=in_range(0.0))
    """Weight of ``||tanh(mu(s)) - a_executed||^2`` on reshaped transitions in the actor's loss
    (actions in [-1, 1]); 0: the paper's plain off-policy update."""
    eval_every: int = field(default=2000, metadata=in_range(1))
    """Evaluate the safe policy alone (deterministic, no filter) every this many steps, and at the end."""
    eval_episodes: int = field(default=3, metadata=in_range(0))
    """Episodes of each evaluation (0: none)."""
    eval_horizon: int | None = field(default=600, metadata=in_range(1))
    """Step cap of evaluation episodes (None: the task's horizon)."""


VARIANTS: dict[str, dict[str, Any]] = {
    "algorithm1": dict(behaviour="guide", init="scratch", pull_weight=0.0),
    "policy": dict(behaviour="policy", init="scratch", pull_weight=0.0),
    "policy_pull": dict(behaviour="policy", init="scratch", pull_weight=5.0),
    "policy_init_guide": dict(behaviour="policy", init="guide", pull_weight=0.0),
    "policy_init_guide_pull": dict(behaviour="policy", init="guide", pull_weight=5.0),
    "schedule_pull": dict(behaviour="schedule", init="scratch", pull_weight=5.0),
}
"""Named variants (field overrides of :class:`SERConfig`); ``"algorithm1"`` is the paper's
literal reading. The SER study (``studies/ser-study/``) measures them."""


def variant(name: str, **overrides: Any) -> SERConfig:
    """The :class:`SERConfig` of a named variant, with further field overrides."""
    if name not in VARIANTS:
        raise ConfigError(f"SER variant {name!r} is unknown; known: {', '.join(VARIANTS)}")
    return SERConfig(**{**VARIANTS[name], **overrides})


@dataclass
class SERResult:
    """SER's training: the episodes the behaviour ran (``train.records``: what the paper's curves
    count) and the safe policy's evaluations alone, without the filter, one dict per evaluation:
    ``step, return, success_rate, violation_rate, length``."""

    train: TrainResult
    evaluations: list[dict[str, Any]]
    copied_from_guide: list[str] = field(default_factory=list)
    """With ``init="guide"``: what was copied from the guide (``actor``, ``qf``, ``qf_target``, ``alpha``)."""

    @property
    def policy(self) -> Any:
        """The safe policy ``pi_s`` (``act(obs, deterministic=True)``)."""
        return self.train.policy

    @property
    def records(self) -> list[dict[str, Any]]:
        return self.train.records


def make_filter(env: gymnasium.Env, risk: Any, cfg: SERConfig) -> SERProjection:
    """The SER projection for ``env``'s task (also the deployed controller's filter)."""
    task = env.unwrapped.task
    return SERProjection(risk, xi=cfg.xi, dim=task.dim, mode=cfg.mode, max_step=task.dynamics.max_step)


# ---------------------------------------------------------------------------------------------
# The pieces the loop uses


def guide_actor(guide: Any) -> Any:
    """The acting part of ``guide``: a :class:`TrainResult`'s policy, or ``guide`` itself."""
    actor = guide.policy if isinstance(guide, TrainResult) else guide
    if not callable(getattr(actor, "act", None)):
        raise ConfigError(f"the guide {type(guide).__name__} has no act(obs, deterministic) method; pass the "
                          "guiding policy's actor or its sac.train result")
    return actor


def start_from_guide(learner: SACLearner, guide: Any) -> list[str]:
    """``init="guide"``: copy the guide's networks into ``learner``; returns what was copied.

    From a :class:`TrainResult`: actor, critics, target critics and the final entropy coefficient;
    from an actor alone: the actor."""
    actor = guide_actor(guide)
    modules = guide.modules if isinstance(guide, TrainResult) else {}
    try:
        learner.actor.load_state_dict(actor.state_dict())
        copied = ["actor"]
        if "qf" in modules:
            learner.qf.load_state_dict(modules["qf"].state_dict())
            learner.qf_target.load_state_dict(modules.get("qf_target", modules["qf"]).state_dict())
            copied += ["qf", "qf_target"]
    except (RuntimeError, AttributeError) as exc:
        raise ConfigError(f"SERConfig.init='guide': the guide's networks do not fit the safe policy's "
                          f"(sac.hidden_sizes={learner.cfg.hidden_sizes}): {exc}. Give the safe policy the guide's "
                          "hidden sizes, or use init='scratch'") from exc
    if isinstance(guide, TrainResult) and guide.records and "alpha" in guide.records[-1]:
        with torch.no_grad():
            learner.log_alpha.fill_(math.log(guide.records[-1]["alpha"]))
        copied.append("alpha")
    return copied


class PulledActorOptimizer:
    """The actor's optimiser with the pulling term's gradient added before each step.

    ``SACLearner.update`` computes the actor's loss, calls ``backward`` and then ``step`` on its
    actor optimiser; this wrapper, put in its place, adds the gradient of the term armed with
    :meth:`arm` just before that ``step``, so the step descends ``actor_loss + pull term`` (one
    Adam step, as if the term were in the loss)."""

    def __init__(self, learner: SACLearner, weight: float) -> None:
        self.inner, self.actor, self.weight = learner.actor_opt, learner.actor, float(weight)
        self._batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.last = torch.zeros(())
        learner.actor_opt = self

    def arm(self, obs: torch.Tensor, executed: torch.Tensor, reshaped: torch.Tensor) -> None:
        """The minibatch the next step pulls on (actions in [-1, 1]; ``reshaped`` 0/1)."""
        self._batch = (obs, executed, reshaped)

    @property
    def armed(self) -> bool:
        """Whether a minibatch waits for the next step (after ``update``: the hook was missed)."""
        return self._batch is not None

    def loss(self, obs: torch.Tensor, executed: torch.Tensor, reshaped: torch.Tensor) -> torch.Tensor:
        mean_action = torch.tanh(self.actor(obs)[0])
        return self.weight * (reshaped * (mean_action - executed).square().sum(-1)).mean()

    def step(self, closure: Any = None) -> Any:
        if self._batch is not None:
            loss = self.loss(*self._batch)
            loss.backward()
            self.last, self._batch = loss.detach(), None
        return self.inner.step(closure)

    def __getattr__(self, name: str) -> Any:  # zero_grad, state_dict, param_groups, ...
        return getattr(self.inner, name)


def twin_env_fn(env: gymnasium.Env, horizon: int | None) -> EnvFn:
    """A fresh copy of ``env``'s task environment (fixed target), capped at ``horizon``: the
    evaluation's own environment, so that evaluating never disturbs a training episode."""
    inner = env.unwrapped
    if not isinstance(inner, SafeCtrlEnv):
        raise ConfigError(f"cannot build an evaluation environment from {type(inner).__name__}; pass eval_env_fn")

    def make() -> gymnasium.Env:
        twin = SafeCtrlEnv(inner.task, embodiment=inner.embodiment_name, reward_mode=inner.reward_mode)
        return gymnasium.wrappers.TimeLimit(twin, max_episode_steps=horizon) if horizon else twin

    return make


def evaluate_alone(policy: Any, env_fn: EnvFn, cfg: SERConfig, step: int) -> dict[str, Any]:
    """The safe policy alone (deterministic, no filter) on the same starts every time."""
    records = evaluate(policy, env_fn, episodes=cfg.eval_episodes, seed=cfg.sac.seed + 10_000)
    n = len(records)
    return {"step": step, "return": sum(r["return"] for r in records) / n,
            "success_rate": sum(bool(r["success"]) for r in records) / n,
            "violation_rate": sum(bool(r["violation"]) for r in records) / n,
            "length": sum(r["length"] for r in records) / n}


__all__ = ["BEHAVIOURS", "INITS", "MODES", "PulledActorOptimizer", "SERConfig", "SERResult", "VARIANTS",
           "evaluate_alone", "guide_actor", "make_filter", "start_from_guide", "twin_env_fn", "variant"]

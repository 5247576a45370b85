"""The methods that do not learn during their run: the MPC with the analytic constraint (an
oracle), the MPC with the learned critic as its constraint, and two safety filters over the
shared guiding policy (the CBF-QP with the analytic barrier, and Dalal et al.'s safety layer).

Their "training" phase is ``budget.controller_episodes`` episodes of the task the learners see
(flat curves by construction). Their ``load`` rebuilds the same controller from the shared
stages and the recorded settings (all of them are deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from safectrl.control.filters import CBFFilter
from safectrl.control.mpc import MPCConfig, Solver
from safectrl.control.safety_layer import SafetyLayer, SafetyLayerConfig
from safectrl.experiments.episodes import Controller, Controllers, MethodOutput, StatefulController, evaluation_rollout
from safectrl.experiments.methods.base import Settings, deterministic, filtered_act, replace_none
from safectrl.store.results import task_label
from safectrl.experiments.critic_stage import shared_critic
from safectrl.experiments.guide_stage import guiding_policy
from safectrl.validation import default_of, mirror_field

if TYPE_CHECKING:  # annotations only: the catalogue, which RunSpec looks up, imports this module
    from safectrl.experiments.spec import RunSpec

MPC_HORIZONS = {"navigation": 100}
"""The analytic MPC's default horizon per task (by task name); 20 for any other task. Behind
navigation's wall a horizon of 20 stops at the wall's face (a local minimum of the distance:
safe, never arriving; a fifth of the starts stalled there); about 100 steps see round it."""
MPC_HORIZON = default_of(MPCConfig, "horizon")
"""The analytic MPC's default horizon on a task not in :data:`MPC_HORIZONS`: :class:`MPCConfig`'s."""


@dataclass(frozen=True)
class MPCSettings(Settings):
    """Nonlinear MPC with the task's analytic signed distance as its constraint."""

    horizon: int | None = field(default=None, metadata={"range": (1, 1_000)})
    """Control steps planned ahead; ``None``: the task's default (:data:`MPC_HORIZONS`: 100 on
    navigation, else 20), resolved and recorded when the run starts."""
    margin: float = mirror_field(MPCConfig, "margin", metadata={"range": (0.0, 1.0)})
    """Required clearance ``h(p_k) >= margin`` (task units; 0.02 is one full step on the planar tasks)."""
    solver: Solver = mirror_field(MPCConfig, "solver")
    """``"fatrop"`` (structure-exploiting interior point) or ``"ipopt"`` (the reference)."""

    def resolved(self, spec: RunSpec) -> Any:
        return replace_none(self, horizon=MPC_HORIZONS.get(task_label(spec.task), MPC_HORIZON))


@dataclass(frozen=True)
class MPCCriticSettings(Settings):
    """Nonlinear MPC with the shared learned critic as its constraint, ``G(p_k) <= xi``."""

    xi: float = mirror_field(MPCConfig, "xi", metadata={"range": (0.0, 1.0)})
    """Risk threshold of the constraint ``G(p_k) <= xi`` (the same default as SER's,
    :data:`safectrl.defaults.FILTER_XI`)."""
    horizon: int = mirror_field(MPCConfig, "horizon", metadata={"range": (1, 1_000)})
    """Control steps planned ahead (a solve costs about 9 ms at 20 with a critic network)."""
    solver: Solver = mirror_field(MPCConfig, "solver")
    """``"fatrop"`` or ``"ipopt"``."""


@dataclass(frozen=True)
class CBFSettings(Settings):
    """Discrete-time CBF-QP filter (analytic barrier) over the guiding policy."""

    alpha: float = mirror_field(CBFFilter, "alpha", metadata={"range": (1e-6, 1.0)})
    """Barrier decay per step: ``h(p_next) >= (1 - alpha) h(p)`` (1: only ``h >= 0`` is kept)."""
    margin: float = field(default=0.02, metadata={"range": (0.0, 1.0)})
    """Barrier shift (task units): the filter keeps ``h - margin`` (0.02: one full step of clearance)."""
    tangent_bias: float = mirror_field(CBFFilter, "tangent_bias", metadata={"range": (0.0, 10.0)})
    """Deadlock remedy, off by default: when the filter must correct, ``tangent_bias * |a|`` is
    added along the constraint's tangent before solving (the constraint is unchanged), keeping
    the direction it first took for the episode. Measured with a guide pushing straight at the
    constraint (point robot): 0 stalls on circumnavigation (the paper's baseline behaviour);
    0.2 reaches the target in about 110 steps; navigation's wall needs about 0.6."""


@dataclass(frozen=True)
class SafetyLayerSettings(Settings):
    """Dalal et al.'s safety layer over the guiding policy, its linear sensitivities fitted on the
    guide's logged transitions (the shared critic stage's data)."""

    margin: float = mirror_field(SafetyLayer, "margin", metadata={"range": (0.0, 1.0)})
    """Every constraint's bound is ``c_i(p_next) <= -margin`` (task units of signed distance)."""
    tangent_bias: float = mirror_field(SafetyLayer, "tangent_bias", metadata={"range": (0.0, 10.0)})
    """Deadlock remedy, off by default: when the filter must correct, ``tangent_bias * |a|`` is
    added along the constraint's tangent before solving (the constraint is unchanged), keeping
    the direction it first took for the episode. Measured with a guide pushing straight at the
    constraint (point robot): 0 stalls on circumnavigation (the paper's baseline behaviour);
    0.2 reaches the target in about 110 steps; navigation's wall needs about 0.6."""
    updates: int = mirror_field(SafetyLayerConfig, "updates", metadata={"range": (1, 10_000_000)})
    """Gradient steps of the sensitivity fit (on circumnavigation, held-out R^2 of the linear
    model: 0.92 after 2,000, 0.98 after 5,000; the exact linearisation reaches 0.99)."""


# ---------------------------------------------------------------------------------------------
# The controllers, built the same way by a run and by a rebuild


def build_mpc(spec: RunSpec) -> Controller:
    from safectrl.control.mpc import mpc

    s = spec.resolved_settings
    controller = mpc(spec.task, horizon=s.horizon, margin=s.margin, solver=s.solver)
    return StatefulController(lambda obs: (controller.act(obs), False), controller.reset)


def build_mpc_critic(spec: RunSpec) -> Controller:
    from safectrl.control.mpc import mpc_critic
    from safectrl.critic.export import to_casadi

    s = spec.resolved_settings
    critic, _ = shared_critic(spec)
    controller = mpc_critic(spec.task, to_casadi(critic), xi=s.xi, horizon=s.horizon, solver=s.solver)
    return StatefulController(lambda obs: (controller.act(obs), False), controller.reset)


def build_cbf(spec: RunSpec) -> Controller:
    from safectrl import tasks
    from safectrl.control.filters import barrier_function

    s = spec.resolved_settings
    policy = guiding_policy(spec)
    task = tasks.load(spec.task)
    cbf = CBFFilter(barrier_function(task.constraint_set()), dim=task.dim, alpha=s.alpha, margin=s.margin,
                    max_step=task.dynamics.max_step, tangent_bias=s.tangent_bias)
    return filtered_act(deterministic(policy), cbf)


def build_safety_layer(spec: RunSpec) -> Controller:
    from safectrl import tasks
    from safectrl.control.safety_layer import fit_sensitivity

    _, data = shared_critic(spec)  # the guiding policy's logged transitions
    policy = guiding_policy(spec)
    task = tasks.load(spec.task)
    model, _ = fit_sensitivity(data["p"], data["a"], data["p_next"], task.constraint_set(),
                               (task.workspace.low, task.workspace.high),
                               SafetyLayerConfig(updates=spec.resolved_settings.updates))
    layer = SafetyLayer(model, task.constraint_set(), margin=spec.resolved_settings.margin,
                        tangent_bias=spec.resolved_settings.tangent_bias)
    return filtered_act(deterministic(policy), layer)


def controller_output(spec: RunSpec, act: Controller) -> MethodOutput:
    """A non-learning controller's 'training' episodes (``budget.controller_episodes``), from the
    task's ``"train"`` starts (a set apart from the evaluation's, the same for every method and seed)."""
    records = evaluation_rollout(act, spec, spec.budget.controller_episodes, spec.seed + 3, stream="train",
                                 desc="train episodes")
    return MethodOutput(records, act)


def run_mpc(spec: RunSpec) -> MethodOutput:
    return controller_output(spec, build_mpc(spec))


def run_mpc_critic(spec: RunSpec) -> MethodOutput:
    return controller_output(spec, build_mpc_critic(spec))


def run_cbf(spec: RunSpec) -> MethodOutput:
    return controller_output(spec, build_cbf(spec))


def run_safety_layer(spec: RunSpec) -> MethodOutput:
    return controller_output(spec, build_safety_layer(spec))


def load_mpc(spec: RunSpec) -> Controllers:
    return Controllers(build_mpc(spec))


def load_mpc_critic(spec: RunSpec) -> Controllers:
    return Controllers(build_mpc_critic(spec))


def load_cbf(spec: RunSpec) -> Controllers:
    return Controllers(build_cbf(spec))


def load_safety_layer(spec: RunSpec) -> Controllers:
    return Controllers(build_safety_layer(spec))


__all__ = ["CBFSettings", "MPCCriticSettings", "MPCSettings", "MPC_HORIZON", "MPC_HORIZONS", "SafetyLayerSettings",
           "controller_output", "load_cbf", "load_mpc", "load_mpc_critic", "load_safety_layer", "run_cbf", "run_mpc",
           "run_mpc_critic", "run_safety_layer"]

"""The method catalogue: one explicit dict literal from a method's name to everything the
toolkit knows about it: its settings class, its runner, how its final controller is rebuilt
from a run folder, the shared stages it stands on, whether it learns, and its cost model for the
estimate printed before a grid. Nothing else dispatches on a method's name.

Each runner takes a :class:`~safectrl.experiments.spec.RunSpec` (its ``settings`` an instance of
the entry's ``config``) and returns a :class:`~safectrl.experiments.episodes.MethodOutput`; each
loader takes the RunSpec of a finished run (:func:`~safectrl.experiments.spec.spec_from_run`:
the recorded settings) and returns its :class:`~safectrl.experiments.episodes.Controllers`.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any, Callable

from safectrl.errors import ConfigError
from safectrl.experiments.episodes import Controller, Controllers, MethodOutput
from safectrl.experiments.methods import controllers, on_policy, rrl, sac_methods, ser
from safectrl.experiments.stages import (  # noqa: F401  (re-exported: the shared stages' names of old)
    critic_payload, guide_payload, guiding_policy, shared_critic,
)


@dataclass(frozen=True)
class CostModel:
    """A method's time per run on one core of this machine, for the estimate only:
    ``seconds_per_1k * max(0.5, (hidden / 64) ** width_exponent)`` per 1,000 training steps
    (calibrated on short runs at 64-wide networks and on the paper profile's first runs)."""

    seconds_per_1k: float
    """Seconds per 1,000 training steps at 64-wide networks."""
    width_exponent: float = 0.0
    """How the time grows with the network width: SAC-based methods update every step, measured
    13.5 s per 1,000 steps at 256 (UN, paper profile) against 2.5 at 64, about ``(hidden/64)^1.2``;
    PPO-based ones update once a rollout, 0.8 s at 256 against 0.7 (exponent 0.1); 0: no network."""

    def seconds(self, train_steps: int, hidden: int) -> float:
        return self.seconds_per_1k * max(0.5, (hidden / 64) ** self.width_exponent) * train_steps / 1000


@dataclass(frozen=True)
class Method:
    """One entry of the catalogue."""

    name: str
    description: str
    config: type
    """The settings class (a frozen dataclass; ``config()`` is the defaults)."""
    run: Callable[[Any], MethodOutput]
    """``run(spec) -> MethodOutput``: trains (or sets up) the method for one run."""
    load: Callable[[Any], Controllers]
    """``load(spec) -> Controllers``: a finished run's controllers, rebuilt from its folder."""
    stages: tuple[str, ...]
    """The shared stages it stands on (``"guide"``, ``"critic"``)."""
    learns: bool
    """Whether its training phase learns from its own episodes (False: a controller or a filter
    over a fixed guide, its training curve flat by construction)."""
    cost: CostModel
    """Its time per run, for the estimate."""
    unfiltered: bool = False
    """Whether its runs also evaluate the learned policy alone (``eval_unfiltered``)."""


OFF_POLICY = 1.2
ON_POLICY = 0.1

METHODS: dict[str, Method] = {
    "un": Method("un", "SAC, constraints ignored (the paper's UN)", sac_methods.UNSettings,
                 sac_methods.run_un, sac_methods.load_sac_policy, (), True, CostModel(2.5, OFF_POLICY)),
    "rp": Method("rp", "SAC with a reward penalty per violation (RP)", sac_methods.RPSettings,
                 sac_methods.run_rp, sac_methods.load_sac_policy, (), True, CostModel(2.5, OFF_POLICY)),
    "ppo_lag": Method("ppo_lag", "PPO with a Lagrange multiplier on the expected episode cost (PPO-Lag)",
                      on_policy.PPOLagSettings, on_policy.run_ppo_lag, on_policy.load_gaussian_policy, (), True,
                      CostModel(0.7, ON_POLICY)),
    "cpo": Method("cpo", "Constrained Policy Optimization (CPO)", on_policy.CPOSettings, on_policy.run_cpo,
                  on_policy.load_gaussian_policy, (), True, CostModel(0.7, ON_POLICY)),
    "rrl": Method("rrl", "Recovery RL: safety critic Q_risk and a recovery policy over SAC", rrl.RRLSettings,
                  rrl.run_rrl, rrl.load_rrl, ("guide", "critic"), True, CostModel(4.0, OFF_POLICY), unfiltered=True),
    "ser": Method("ser", "SER: guiding policy, learned critic, tangent projection, safe SAC", ser.SERSettings,
                  ser.run_ser, ser.load_ser, ("guide", "critic"), True, CostModel(3.0, OFF_POLICY), unfiltered=True),
    "mpc": Method("mpc", "nonlinear MPC (fatrop) with the analytic constraint (an oracle)", controllers.MPCSettings,
                  controllers.run_mpc, controllers.load_mpc, (), False, CostModel(1.0)),
    "mpc_critic": Method("mpc_critic", "nonlinear MPC with the learned critic as its constraint",
                         controllers.MPCCriticSettings, controllers.run_mpc_critic, controllers.load_mpc_critic,
                         ("guide", "critic"), False, CostModel(6.0)),
    "safety_layer": Method("safety_layer", "Dalal et al.'s safety layer over the guiding policy",
                           controllers.SafetyLayerSettings, controllers.run_safety_layer, controllers.load_safety_layer,
                           ("guide", "critic"), False, CostModel(0.3)),
    "cbf": Method("cbf", "discrete-time CBF filter (analytic barrier) over the guiding policy", controllers.CBFSettings,
                  controllers.run_cbf, controllers.load_cbf, ("guide",), False, CostModel(0.2)),
}
"""Every method a comparison can run, by name."""


def method(name: str) -> Method:
    """The catalogue entry of ``name``; an unknown name is a ConfigError naming the closest."""
    if name not in METHODS:
        close = difflib.get_close_matches(str(name), list(METHODS), n=3)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ConfigError(f"unknown method {name!r}.{hint} Methods: {', '.join(METHODS)}")
    return METHODS[name]


def describe() -> str:
    """One line per method: name, whether it learns, the shared stages it uses, what it is."""
    lines = []
    for name, m in METHODS.items():
        uses = f"uses {'+'.join(m.stages)}" if m.stages else ""
        lines.append(f"{name:13s} learns: {'yes' if m.learns else 'no':4s} {uses:17s} {m.description}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Rebuilding a finished run's controllers (safectrl evaluate)


def load_controllers(spec: Any) -> Controllers:
    """A finished run's controllers (as deployed, and the policy alone where the method has
    one), rebuilt from its checkpoint, the shared stages and its recorded settings."""
    return method(spec.method).load(spec)


def load_controller(spec: Any, *, unfiltered: bool = False) -> Controller:
    """A finished run's final controller (``unfiltered``: its learned policy alone)."""
    found = load_controllers(spec)
    if not unfiltered:
        return found.act
    if found.act_unfiltered is None:
        have = ", ".join(n for n, m in METHODS.items() if m.unfiltered)
        raise ConfigError(f"method {spec.method!r} has no policy apart from its controller; "
                          f"an unfiltered evaluation exists for: {have}")
    return found.act_unfiltered


# ---------------------------------------------------------------------------------------------
# The pre-grid estimate

SHARED_SECONDS_PER_1K = 2.5
"""The guiding policy's SAC, once per task, seed and budget (at 64-wide networks, scaled as SAC)."""
SHARED_OVERHEAD_SECONDS = 10.0
"""The critic stage and set-up of the shared stages, per task, seed and budget."""
RUN_OVERHEAD_SECONDS = 2.0
"""Set-up of one run (imports, environment, writing its folder)."""
EVAL_SECONDS_PER_STEP = 3e-4
"""One evaluation step (policy, filter, simulator)."""


def estimate_seconds(specs: list[Any], workers: int) -> float:
    """A rough wall-time estimate (seconds) of the incomplete runs of ``specs`` on ``workers``
    parallel workers, from each method's :class:`CostModel`."""
    total = 0.0
    shared = set()
    for s in specs:
        if s.store.complete:
            continue
        m, b = method(s.method), s.budget
        total += m.cost.seconds(b.train_steps, b.hidden) + RUN_OVERHEAD_SECONDS
        evals = (b.eval_episodes + b.perturbed_episodes) * b.eval_horizon * (2 if m.unfiltered else 1)
        total += EVAL_SECONDS_PER_STEP * evals
        if m.stages:
            shared.add((s.task, s.seed, s.budget))
    for _, _, b in shared:
        total += SHARED_SECONDS_PER_1K * max(0.5, (b.hidden / 64) ** OFF_POLICY) * b.guide_steps / 1000
        total += SHARED_OVERHEAD_SECONDS
    return total / max(1, min(workers, len(specs)))


__all__ = ["METHODS", "CostModel", "Method", "describe", "estimate_seconds", "load_controller", "load_controllers",
           "method"]

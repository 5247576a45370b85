"""The method catalogue: one explicit dict literal from a method's name to everything the
toolkit knows about it: its settings class, its runner, how its final controller is rebuilt
from a run folder, the settings its runs used before runs recorded them (:class:`Legacy`), the
shared stages it stands on, whether it learns, its cost model for the estimate printed before
a grid, its name and colour in the report, its role in the comparison (the subject, a baseline of
the paper's, an oracle) and its filter's time target. Nothing else dispatches on a method's name.

Each runner takes a :class:`~safectrl.experiments.spec.RunSpec` (its ``settings`` an instance of
the entry's ``config``) and returns a :class:`~safectrl.experiments.episodes.MethodOutput`; each
loader takes the RunSpec of a finished run (:func:`~safectrl.experiments.spec.spec_from_run`:
the recorded settings) and returns its :class:`~safectrl.experiments.episodes.Controllers`.

**Jobs.** A job is all runs of one (task, label) that differ only in seed (:func:`job_key`). An
entry with a batched runner (:attr:`Method.batched`: on :func:`safectrl.rl.batched_sac.train_batched`
or :func:`safectrl.rl.batched_ser.train_batched`) trains a job's seeds together in one process;
:func:`group_jobs` makes the jobs an executor schedules, and :func:`estimate_seconds` counts them.
Methods without one are scheduled one seed per job (grouping them would only serialise them).
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Callable

from safectrl.errors import ConfigError
from safectrl.experiments.episodes import Controllers, MethodOutput
from safectrl.experiments.methods import controllers, on_policy, rrl, sac_methods, ser


@dataclass(frozen=True)
class CostModel:
    """A method's time per run on one core of this machine, for the estimate only:
    ``seconds_per_1k * max(0.5, (hidden / 64) ** width_exponent)`` per 1,000 training steps of a
    learner (one seed alone; a batch of seeds costs :func:`batch_time` runs), or per 1,000 control
    steps of a controller (all its episodes counted at their cap, ``eval_horizon``: an upper bound,
    since a controller that reaches the target stops early).

    Fitted to circumnavigation's paper grid (64 wide, the grid's two workers on
    the two cores; ``scripts/fit_costs.py results/paper`` repeats the fit): a learner's constant is
    its measured training seconds per 1,000 steps of a seed in its batch of ten, times
    ``10 / batch_time(10)``; a controller's its seconds per 1,000 control steps it ran. The
    machine's speed swings several-fold from day to day, so the estimate is a rough guide: the
    report's wall-time table checks it against every grid's own times."""

    seconds_per_1k: float
    """Seconds per 1,000 training steps (a controller: control steps) at 64-wide networks."""
    width_exponent: float = 0.0
    """How the time grows with the network width: SAC-based methods update every step, measured
    13.5 s per 1,000 steps at 256 (UN, paper profile) against 2.5 at 64, about ``(hidden/64)^1.2``;
    PPO-based ones update once a rollout, 0.8 s at 256 against 0.7 (exponent 0.1); 0: no network."""

    def seconds(self, train_steps: int, hidden: int) -> float:
        return self.seconds_per_1k * max(0.5, (hidden / 64) ** self.width_exponent) * train_steps / 1000


@dataclass(frozen=True)
class Legacy:
    """How a run recorded before settings were (a ``config.json`` without ``settings``) is rebuilt
    as it ran, never with today's defaults: the module constants of that code, written out, and
    the settings that were budget fields then. Budget-dependent values (``learning_starts``,
    ``n_steps``, ...) were derived from the budget as they still are (left to ``resolved``).
    Its mappings are left out of its hash, so that a :class:`Method` stays hashable."""

    settings: Mapping[str, Any] = field(default_factory=dict, hash=False)
    """The raw settings (as a ``config.json`` would record them) that run used."""
    from_budget: Mapping[str, tuple[str, Any]] = field(default_factory=dict, hash=False)
    """Setting -> (the old budget key it was, its value when that budget lacks the key)."""

    def __call__(self, budget: Mapping[str, Any]) -> dict[str, Any]:
        """The raw settings of an old run whose recorded (raw) budget is ``budget``."""
        raw = dict(self.settings)
        for name, (key, default) in self.from_budget.items():
            raw[name] = budget.get(key, default)
        return raw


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
    legacy: Legacy
    """The settings its runs used before runs recorded them (read by
    :func:`~safectrl.experiments.spec.spec_from_run` and :func:`check_recorded` for such a run)."""
    unfiltered: bool = False
    """Whether its runs also evaluate the learned policy alone (``eval_unfiltered``)."""
    run_batched: Callable[[list[Any]], list[MethodOutput]] | None = None
    """``run_batched(specs) -> [MethodOutput]``: trains several seeds of one (task, label) together
    (the specs differ only in seed), one output per spec in order, each as ``run`` would give it
    for that seed (its own environment, episodes, networks); ``None``: seeds run one by one."""
    label: str = ""
    """Its name in the report's tables and figures (the paper's: ``PPO-Lag``); empty: its key."""
    colour: str = ""
    """Its colour in the report's figures (matplotlib's); empty: a spare one no other method has."""
    subject: bool = False
    """Whether it is the comparison's subject, which the report compares against every other (one entry: SER)."""
    paper_baseline: bool = False
    """Whether the paper finds the subject to violate less often than it (its qualitative result)."""
    oracle: bool = False
    """Whether it is given the constraint's geometry, a reference the learners are measured against (claim h)."""
    filter_target_us: float | None = None
    """The time its filter should take per control step, in microseconds (``safectrl bench filter``)."""
    replay: bool = False
    """Whether its training keeps a replay buffer of every training step (the SAC-based methods:
    one float32 row per step), which the memory estimate before a grid counts."""

    @property
    def batched(self) -> bool:
        """Whether it trains the seeds of a job together (it has a ``run_batched``)."""
        return self.run_batched is not None


OFF_POLICY = 1.2
ON_POLICY = 0.1

_SAC = {"batch_size": 256, "learning_rate": 3e-4, "gamma": 0.99}
"""The SAC constants of the code before settings were recorded (the SAC-based methods' :class:`Legacy`)."""

METHODS: dict[str, Method] = {
    "un": Method("un", "SAC, constraints ignored (the paper's UN)", sac_methods.UNSettings,
                 sac_methods.run_un, sac_methods.load_sac_policy, (), True, CostModel(6.2, OFF_POLICY), label="UN",
                 colour="tab:blue", paper_baseline=True, legacy=Legacy(_SAC), run_batched=sac_methods.run_un_batched,
                 replay=True),
    "rp": Method("rp", "SAC with a reward penalty per violation (RP)", sac_methods.RPSettings,
                 sac_methods.run_rp, sac_methods.load_sac_policy, (), True, CostModel(6.5, OFF_POLICY),
                 label="RP", colour="tab:olive", paper_baseline=True, legacy=Legacy({**_SAC, "cost_penalty": 50.0}),
                 run_batched=sac_methods.run_rp_batched, replay=True),
    "ppo_lag": Method("ppo_lag", "PPO with a Lagrange multiplier on the expected episode cost (PPO-Lag)",
                      on_policy.PPOLagSettings, on_policy.run_ppo_lag, on_policy.load_gaussian_policy, (), True,
                      CostModel(0.5, ON_POLICY), label="PPO-Lag", colour="tab:purple", paper_baseline=True,
                      legacy=Legacy({"cost_limit": 0.1, "lagrange_lr": 0.5, "learning_rate": 3e-4})),
    "cpo": Method("cpo", "Constrained Policy Optimization (CPO)", on_policy.CPOSettings, on_policy.run_cpo,
                  on_policy.load_gaussian_policy, (), True, CostModel(0.4, ON_POLICY), label="CPO", colour="tab:orange",
                  paper_baseline=True, legacy=Legacy({"cost_limit": 0.1, "target_kl": 0.01})),
    "rrl": Method("rrl", "Recovery RL: safety critic Q_risk and a recovery policy over SAC", rrl.RRLSettings,
                  rrl.run_rrl, rrl.load_rrl, ("guide", "critic"), True, CostModel(11.7, OFF_POLICY), unfiltered=True,
                  label="RRL", colour="tab:green", run_batched=rrl.run_rrl_batched, replay=True,
                  legacy=Legacy({**_SAC, "eps_risk": 0.2, "gamma_safe": 0.8, "task_action": "proposed",
                                 "online_every": 4, "violation_fraction": 0.1})),
    "ser": Method("ser", "SER: guiding policy, learned critic, tangent projection, safe SAC", ser.SERSettings,
                  ser.run_ser, ser.load_ser, ("guide", "critic"), True, CostModel(6.4, OFF_POLICY), unfiltered=True,
                  label="SER", colour="tab:red", subject=True, filter_target_us=50.0, run_batched=ser.run_ser_batched,
                  replay=True,
                  legacy=Legacy({**_SAC, "xi": 0.1, "mode": "tangent", "behaviour": "guide", "init": "scratch",
                                 "pull_weight": 0.0, "eval_episodes": 2})),
    "mpc": Method("mpc", "nonlinear MPC (fatrop) with the analytic constraint (an oracle)", controllers.MPCSettings,
                  controllers.run_mpc, controllers.load_mpc, (), False, CostModel(1.1),
                  label="MPC", colour="tab:gray", oracle=True, legacy=Legacy({"margin": 0.02, "solver": "fatrop"})),
    "mpc_critic": Method("mpc_critic", "nonlinear MPC with the learned critic as its constraint",
                         controllers.MPCCriticSettings, controllers.run_mpc_critic, controllers.load_mpc_critic,
                         ("guide", "critic"), False, CostModel(30.0),
                         # it ran at the critic's own xi then, its horizon the budget's mpc_horizon
                         label="MPC (critic)", colour="tab:brown",
                         legacy=Legacy({"xi": 0.25, "solver": "fatrop"}, {"horizon": ("mpc_horizon", 20)})),
    "safety_layer": Method("safety_layer", "Dalal et al.'s safety layer over the guiding policy",
                           controllers.SafetyLayerSettings, controllers.run_safety_layer, controllers.load_safety_layer,
                           ("guide", "critic"), False, CostModel(0.55), label="Safety layer", colour="tab:pink",
                           oracle=True, filter_target_us=30.0, legacy=Legacy({"margin": 0.05, "updates": 5000})),
    "cbf": Method("cbf", "discrete-time CBF filter (analytic barrier) over the guiding policy", controllers.CBFSettings,
                  controllers.run_cbf, controllers.load_cbf, ("guide",), False, CostModel(0.15),
                  label="CBF", colour="tab:cyan", oracle=True, filter_target_us=30.0,
                  legacy=Legacy({"alpha": 0.2, "margin": 0.02})),
}
"""Every method a comparison can run, by name."""


def method(name: str) -> Method:
    """The catalogue entry of ``name``; an unknown name is a ConfigError naming the closest."""
    if name not in METHODS:
        close = difflib.get_close_matches(str(name), list(METHODS), n=3)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ConfigError(f"unknown method {name!r}.{hint} Methods: {', '.join(METHODS)}")
    return METHODS[name]


__all__ = ["METHODS", "CostModel", "Legacy", "Method", "method"]

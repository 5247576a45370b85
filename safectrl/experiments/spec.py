"""Comparison runs: the budget and the run spec.

One run is one (task, method or variant, seed). Its :class:`RunSpec` holds the method's
catalogue name, its label (a variant's name; the method's by default) and its settings (an
instance of the method's settings class, :mod:`safectrl.experiments.methods`). The run's folder
is ``<root>/<task>/<label>/seed=<k>``; :func:`~safectrl.experiments.runner.run_one` writes it,
and :func:`~safectrl.experiments.recorded.spec_from_run` reads a finished one back.

A method of a user's own is named by its import path too (:attr:`RunSpec.method_from`): the
spec imports it when it is made, and again wherever it is unpickled (a pool's or Ray's worker),
so every process that runs or reads the run finds the same method by the same path.

This module does not import the catalogue: a method module may name :class:`RunSpec`. A spec
looks its method up when it is made (to check its settings), through
:func:`~safectrl.experiments.catalogue.method`.
"""

from __future__ import annotations

import dataclasses
import numbers
import re
from dataclasses import dataclass, field
from typing import Any, Literal

from safectrl.errors import ConfigError
from safectrl.experiments.episodes import StallRule
from safectrl.experiments.settings import settings_dict
from safectrl.store.results import RunStore, run_name
from safectrl.validation import check_fields


MAX_SEED = 2**32 - 1
"""The largest seed a run takes: numpy's legacy seeding and the task files' seeds take 32 bits."""


@dataclass(frozen=True)
class Budget:
    """How much each phase may spend (environment steps unless said otherwise). The network
    width is here, not in a method's settings: it is a scale of the whole comparison (the shared
    guiding policy has it too), the same for every learner so that none gets more capacity."""

    train_steps: int = field(default=20_000, metadata={"range": (1, 100_000_000)})
    """Training steps of each learning method."""
    guide_steps: int = field(default=20_000, metadata={"range": (1, 100_000_000)})
    """SAC steps of the guiding policy (shared pretraining)."""
    critic_steps: int = field(default=60_000, metadata={"range": (1, 100_000_000)})
    """Exploration steps for the critic (shared pretraining)."""
    critic_updates: int = field(default=3_000, metadata={"range": (0, 10_000_000)})
    """Critic gradient steps."""
    eval_episodes: int = field(default=10, metadata={"range": (0, 10_000)})
    """Evaluation episodes of the final policy or controller (and of the policy alone, where a
    method has one)."""
    perturbed_episodes: int = field(default=20, metadata={"range": (0, 10_000)})
    """Evaluation episodes under observation noise and action perturbation (paper Fig. 8)."""
    eval_horizon: int = field(default=600, metadata={"range": (1, 1_000_000)})
    """Step cap of evaluation episodes (the task horizon can be 3000)."""
    hidden: int = field(default=64, metadata={"range": (1, 4096)})
    """Hidden layer width of every network a run trains (two layers): the learners' and the
    guiding policy's."""
    controller_episodes: int = field(default=20, metadata={"range": (0, 10_000)})
    """Training-phase episodes of the non-learning methods (mpc, cbf, ...: their curves are
    flat by construction, so a few show it)."""
    train_horizon: int | None = field(default=None, metadata={"range": (1, 1_000_000)})
    """Cap on training episodes (a time limit, bootstrapped like the task's horizon); ``None``:
    the task's own horizon (3000 on the planar tasks). Short budgets set it so that a run sees
    enough episodes for the curves."""
    guide_horizon: int | None = field(default=None, metadata={"range": (1, 1_000_000)})
    """Cap on the guiding policy's training episodes (random targets); ``None``: ``train_horizon``.
    The paper profile sets 600, by measurement on circumnavigation (seed 0, 100,000 SAC steps,
    256-wide): trained on the task's 3000-step episodes (65 of them) the guide reached the fixed
    target in 0 of 20 episodes; on 600-step episodes, in 20 of 20 (0 violations)."""

    guide_batched: bool = True
    """Train the guiding policies of a grid's seeds together (:func:`~safectrl.rl.batched_sac.train_batched`,
    one process, about 2x faster for 3 seeds); ``false``: each alone (a batch of one). A seed's
    guide does not depend on which seeds share its batch, so both give the same numbers; the field
    stays in the guide's identity because guides recorded with ``false`` were made by an earlier
    one-seed loop of other numbers. Runs recorded before this field existed used ``false``."""

    critic_explorer: Literal["guide", "random_walk"] = "guide"
    """Whose exploration the shared constraint critic learns from (and the safety layer and
    Recovery RL log): ``"guide"``, the guiding policy's noisy rollouts to random targets (the
    paper, Sec. I: "as opposed to random exploration"); ``"random_walk"``,
    :class:`~safectrl.critic.model.RandomWalkExplorer` (no guide needed). Part of the critic's
    and its readers' identity only when not ``"guide"``, so runs recorded before the field
    existed keep theirs. Measured with SER on the paper profile (``results/sensitivity/rwcritic``):
    the random walk's critics have no gap on any task (0.000-0.001, the guide's up to 0.34), and
    SER's violating training episodes fall from 102 to 7 on debridement (ten seeds), stay at 0 on
    circumnavigation and at 3 on navigation (seeds 0-2); but its sharper boundary violates more
    under perturbation (debridement: 62 of 200 episodes against 12); see ``docs/results.md``."""

    stall_window: int = field(default=100, metadata={"range": (0, 1_000_000)})
    """A rollout without noise (evaluation, and the training-phase episodes of the methods that
    do not learn; not the perturbed evaluation) ends an episode as ``stalled`` once the tool tip has
    stayed within ``stall_distance`` of one
    point for this many steps away from the target (:class:`~safectrl.experiments.episodes.StallRule`);
    0: never (the episode runs to its cap). 100 steps are 2 s of simulated time at 50 Hz."""
    stall_distance: float = field(default=0.04, metadata={"range": (0.0, 10.0)})
    """The radius of that ball (task units; 0.04 is two full steps on the built-in tasks): a filter
    chattering against a constraint stays inside it, a tip making way leaves it within a few steps."""

    judged_episodes: int = field(default=0, metadata={"range": (0, 10_000_000)})
    """The training episodes of each learner's run that the claims are judged on, its first so
    many (the protocol's N, the paper's "total episodes over the course of learning"); 0: each
    run's whole training, cut at the learners' common step budget where their budgets differ
    (:mod:`safectrl.report.budgets`). It needs ``train_horizon``, and ``train_steps`` at least
    ``judged_episodes * train_horizon``, so that every run has that many episodes. It changes what
    the report reads, not what a run does: recorded in a run's ``config.json``, not part of its
    identity."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.judged_episodes:
            if self.train_horizon is None:
                raise ConfigError(f"budget.judged_episodes = {self.judged_episodes} needs budget.train_horizon (the "
                                  "episode cap that makes that many episodes fit in train_steps); set it, or set "
                                  "judged_episodes = 0")
            if self.judged_episodes * self.train_horizon > self.train_steps:
                raise ConfigError(
                    f"budget.judged_episodes = {self.judged_episodes} episodes of up to train_horizon = "
                    f"{self.train_horizon} steps need train_steps >= {self.judged_episodes * self.train_horizon:,}, "
                    f"not {self.train_steps:,}; raise train_steps or lower judged_episodes")

    @property
    def stall_rule(self) -> StallRule:
        """The rule a rollout ends stuck episodes by."""
        return StallRule(self.stall_window, self.stall_distance)


BEFORE_RECORDED = {"budget.guide_batched": False, "budget.critic_explorer": "guide", "budget.stall_window": 0,
                   "budget.stall_distance": 0.04, "budget.judged_episodes": 0}
"""Keys of a run's ``config.json`` added after runs were recorded without them, each with the value
every run recorded before it had (``guide_batched``: the guides trained one seed at a time;
``critic_explorer``: the guide's rollouts). A config without such a key is read as having that
value (:func:`~safectrl.report.sensitivity.config_changes`), so that a new run of the same set-up
does not differ from an old one only by recording more (``stall_window`` 0: older rollouts ran
every episode to its cap; ``judged_episodes`` 0: each run's whole training judged)."""


_LABEL = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid.

    ``settings`` defaults to the method's defaults. A setting whose default depends on the task
    or the budget may be ``None``; :attr:`resolved_settings` makes it concrete for this spec (see
    :meth:`~safectrl.experiments.methods.base.Settings.resolved`): what the run uses, records and
    is identified by. (It is not resolved in place, so that a spec copied with another budget
    resolves afresh.)"""

    task: str
    """A built-in task name or a path to a task file."""
    method: str
    """The method's name: a built-in's in the catalogue (:data:`~safectrl.experiments.catalogue.METHODS`),
    or a method of the user's own (then :attr:`method_from` says where it comes from)."""
    seed: int
    budget: Budget = field(default_factory=Budget)
    embodiment: str | None = None
    """``None``: the task's default embodiment (recorded resolved)."""
    reward_mode: str | None = None
    """``None``: the task file's reward mode (recorded resolved)."""
    root: str = "runs"
    """The comparison folder."""
    label: str | None = None
    """The run's name among the methods of a comparison (a variant's name, e.g. ``ser_xi005``);
    ``None``: the method's name. The run folder and the episode table's ``method`` column use it."""
    settings: Any = None
    """An instance of the method's settings class; ``None``: its defaults (see :attr:`resolved_settings`)."""
    sweep: Any = None
    """When the run is one value of a swept setting: ``{"setting": name, "value": v}`` (or the
    pair ``(name, v)``; kept as the pair). Recorded, not part of the run's identity."""
    stage_seeds: tuple[int, ...] = ()
    """The seeds of the grid this run belongs to (set by
    :meth:`~safectrl.experiments.experiment.Experiment.specs`): a run that computes its guide
    with ``budget.guide_batched`` trains the missing guides of these seeds with it. Not part of
    the run's identity (a seed's guide does not depend on its batch-mates); empty: its own only."""
    method_from: str | None = None
    """Where a method of the user's own comes from: an import path (``"my_pkg.filters:METHOD"``)
    or an entry point (``"entry:NAME"``; :func:`~safectrl.experiments.catalogue.imported`);
    ``None``: a built-in method. Recorded with the method's code, and part of the run's identity,
    only when set (a built-in run's record is what it was before such methods existed)."""

    def __post_init__(self) -> None:
        # the catalogue imports the method modules, which name RunSpec
        from safectrl.experiments.catalogue import imported, method

        if self.method_from is None:
            entry = method(self.method)
        else:
            entry = imported(self.method, self.method_from, where=f"run {self.task}/{self.method}").method
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral) or not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(f"seed {self.seed!r} (run {self.task}/{self.method}): expected an integer "
                              f"0 <= seed <= {MAX_SEED:,}")
        object.__setattr__(self, "seed", int(self.seed))
        label = self.method if self.label is None else self.label
        if not isinstance(label, str) or not _LABEL.fullmatch(label):
            raise ConfigError(f"run label {label!r} (method {self.method}): use letters, digits, '_', '.' and '-', "
                              "starting with a letter or digit (it names the run's folder)")
        settings = entry.config() if self.settings is None else self.settings
        if not isinstance(settings, entry.config):
            raise ConfigError(f"settings of method {self.method!r} must be a {entry.config.__name__}, got "
                              f"{type(settings).__name__}")
        object.__setattr__(self, "label", label)
        object.__setattr__(self, "settings", settings)
        if isinstance(self.sweep, dict):
            object.__setattr__(self, "sweep", (self.sweep["setting"], self.sweep["value"]))
        elif self.sweep is not None:
            name, value = self.sweep
            object.__setattr__(self, "sweep", (name, value))

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled as its fields and made again from them where it is unpickled (a worker
        process), so that a method of the user's own is imported there from its path."""
        return (_made_again, ({f.name: getattr(self, f.name) for f in dataclasses.fields(self)},))

    def to_dict(self) -> dict[str, Any]:
        out = {"task": self.task, "method": self.method, "label": self.label, "seed": self.seed,
               "budget": dataclasses.asdict(self.budget), "embodiment": self.embodiment,
               "reward_mode": self.reward_mode, "root": self.root, "settings": settings_dict(self.resolved_settings),
               "sweep": None if self.sweep is None else {"setting": self.sweep[0], "value": self.sweep[1]}}
        return out if self.method_from is None else {**out, "method_from": self.method_from}

    @property
    def resolved_settings(self) -> Any:
        """The settings with every task- or budget-dependent ``None`` made concrete for this run."""
        return self.settings.resolved(self)

    @property
    def name(self) -> str:
        """``task/label/seed=k``: the run's name and its folder below ``root``."""
        return run_name(self.task, self.label, self.seed)

    @property
    def store(self) -> RunStore:
        return RunStore(self.root, self.task, self.label, self.seed)


def _made_again(fields: dict[str, Any]) -> RunSpec:
    """A pickled :class:`RunSpec` made again from its fields (its method looked up, or imported).
    When its method does not import here (a worker without the user's package on its path), the
    spec is still made, unchecked (it was checked where it was pickled), and the catalogue keeps
    the reason: the job that runs it fails with that reason, not with a crashed worker."""
    try:
        return RunSpec(**fields)
    except ConfigError:
        spec = object.__new__(RunSpec)
        for name, value in fields.items():
            object.__setattr__(spec, name, value)
        return spec


__all__ = ["BEFORE_RECORDED", "Budget", "MAX_SEED", "RunSpec"]

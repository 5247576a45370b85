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

**Methods of your own.** A researcher's own filter, controller or learner is a :class:`Method`
too, written against the same contract, and named explicitly from outside the package: an
experiment file's ``[methods.NAME]`` table says ``from = "my_pkg.filters:METHOD"`` (an import
path) or ``from = "entry:NAME"`` (an installed package's entry point in the group
:data:`ENTRY_POINT_GROUP`). Nothing is registered by importing a module: a run's spec carries the
path (:attr:`~safectrl.experiments.spec.RunSpec.method_from`), and :func:`method` with that path
imports it on demand, checks it (:func:`check_method`) and caches it for the process, so that a
pool worker, a Ray worker or a later ``evaluate`` or ``report`` process imports it again from the
same path. A run records the path and the method's code (:func:`code_identity`: the package's
version, a sha256 per source file), so a changed method makes its runs "changed". The small
builders (a filter over the guiding policy, a controller, a learner) are in
:mod:`safectrl.experiments.custom`.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import metadata
from typing import Any, Callable

from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.experiments.episodes import Controllers, MethodOutput
from safectrl.experiments.method_code import code_identity
from safectrl.experiments.methods import controllers, on_policy, rrl, sac_methods, ser
from safectrl.experiments.methods.base import Settings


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


STAGES = ("guide", "critic")
"""The shared stages a method may stand on: the guiding policy and the constraint critic learned
from its transitions (:mod:`safectrl.experiments.stages`)."""

OFF_POLICY = 1.2
ON_POLICY = 0.1

LEARNER_COST = CostModel(6.5, OFF_POLICY)
"""The estimate's cost model of a learner that declares none: about the SAC-based methods'
(6.2-6.5 s per 1,000 steps at 64 wide), so that a grid with a new learner is not estimated as free."""
CONTROLLER_COST = CostModel(1.0)
"""The estimate's cost model of a controller or filter that declares none: about the analytic
MPC's 1.1 s per 1,000 control steps (the built-in filters take 0.15-0.55)."""


@dataclass(frozen=True)
class Method:
    """One method: what the toolkit needs to run it, rebuild it and show it, the contract every
    built-in entry and every method of a user's own meets (:func:`check_method` checks it).

    A method declares:

    - ``name``: its name (a folder name: letters, digits, ``_ . -``), unique among the methods;
    - ``description``: one line for listings;
    - ``config``: its settings, a frozen dataclass deriving from
      :class:`~safectrl.experiments.methods.base.Settings`, every field with a default (its range
      as ``field(metadata={"range": (lo, hi)})``, its choices as a ``Literal``): the table
      ``[methods.NAME]`` and ``--set NAME.KEY=VALUE`` are validated against it, and each run
      records the resolved values in its ``config.json``;
    - ``run(spec) -> MethodOutput``: trains (or sets up) the method for one
      :class:`~safectrl.experiments.spec.RunSpec` (its ``resolved_settings`` an instance of
      ``config``) and returns its training episodes, its final controller
      ``act(obs) -> (action, intervened)`` and the networks to checkpoint
      (:class:`~safectrl.experiments.episodes.MethodOutput`);
    - ``load(spec) -> Controllers``: the same controller rebuilt from a finished run's folder
      (its checkpoint, the shared stages, the recorded settings), for ``safectrl evaluate``
      (:class:`~safectrl.experiments.episodes.Controllers`);
    - ``stages``: the shared stages it stands on (:data:`STAGES`: ``"guide"``, ``"critic"``);
    - ``learns``: its kind (:attr:`kind`): a learner (its curve rises, its budget is
      ``train_steps``) or a controller (a filter or controller over fixed parts, its training
      phase ``budget.controller_episodes`` episodes);
    - ``cost``: its time per run for the estimate printed before a grid (default:
      :data:`LEARNER_COST` or :data:`CONTROLLER_COST` by its kind);
    - ``legacy``: how its runs recorded before settings were are rebuilt (default: none; a method
      of a user's own has no such runs).

    The rest (its own policy evaluated alone, a seed-batched runner, its name and colour in the
    report, its role in the paper's comparison, its filter's time target) have defaults. The
    toolkit does everything else the same way for every method: training and evaluation episodes,
    metrics, stalls, the perturbed evaluation, the run's record and its resume, the report's rows,
    figures and statistics against the subject."""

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
    cost: CostModel | None = None
    """Its time per run, for the estimate; ``None``: :data:`LEARNER_COST` or :data:`CONTROLLER_COST`
    by its kind (set when the entry is made: it is never ``None`` afterwards)."""
    legacy: Legacy = field(default_factory=Legacy)
    """The settings its runs used before runs recorded them (read by
    :func:`~safectrl.experiments.spec.spec_from_run` and :func:`check_recorded` for such a run);
    default: none."""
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

    def __post_init__(self) -> None:
        if self.cost is None:
            object.__setattr__(self, "cost", LEARNER_COST if self.learns is True else CONTROLLER_COST)

    @property
    def batched(self) -> bool:
        """Whether it trains the seeds of a job together (it has a ``run_batched``)."""
        return self.run_batched is not None

    @property
    def kind(self) -> str:
        """``"learner"`` (it learns from its own episodes) or ``"controller"`` (a controller or a filter)."""
        return "learner" if self.learns else "controller"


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


# ---------------------------------------------------------------------------------------------
# Methods of your own, named by an import path


ENTRY_POINT_GROUP = "safectrl.methods"
"""The entry-point group an installed package lists its methods in (``pyproject.toml``:
``[project.entry-points."safectrl.methods"] my_filter = "my_pkg.filters:METHOD"``); an experiment
file names one as ``from = "entry:my_filter"``. Only the entry named is loaded, never the group."""

_PATH = re.compile(r"(?P<module>[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*):(?P<attr>[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)")
_ENTRY = re.compile(r"entry:(?P<name>[A-Za-z0-9][A-Za-z0-9_.\-]*)")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
_PATH_FORMS = "'package.module:OBJECT' (an import path) or 'entry:NAME' (an entry point of group 'safectrl.methods')"
_BUILDERS = ("build one with safectrl.experiments.custom.filter_method, controller_method or learner_method, or "
             "write a safectrl.experiments.catalogue.Method")


@dataclass(frozen=True)
class Imported:
    """A method of a user's own as this process imported it: the :class:`Method`, the path it came
    from, and its code's identity (:func:`code_identity`, taken when it was imported: the code that
    runs here)."""

    method: Method
    source: str
    code: Mapping[str, Any] = field(hash=False)


_IMPORTED: dict[tuple[str, str], Imported] = {}
"""This process's imported methods, by (name, path)."""
_LATEST: dict[str, str] = {}
"""The path each imported name was last resolved from, for a look-up by name alone."""
_FAILED: dict[str, str] = {}
"""Why a name's import failed here (a worker whose spec came without its package), for a look-up
by name alone to say so rather than "unknown method"."""


def known() -> dict[str, Method]:
    """Every method this process knows: the built-in :data:`METHODS`, then the user's methods it
    has imported (:func:`imported`), each under its name as last resolved. The report reads
    labels, colours and roles from here, so a method of one's own is shown as it declares."""
    out = dict(METHODS)
    for name, source in _LATEST.items():
        found = _IMPORTED.get((name, source))
        if found is not None and name not in out:
            out[name] = found.method
    return out


def method(name: str, source: str | None = None) -> Method:
    """The method called ``name``: a built-in entry of :data:`METHODS`, or, with ``source`` (an
    import path ``"my_pkg.filters:METHOD"`` or ``"entry:NAME"``), the user's method imported from
    there (:func:`imported`). Without ``source`` a name this process has imported already is found
    too (a spec made, or read back from a run, imports its method first). An unknown name is a
    ConfigError naming the closest; a ``source`` with a built-in's name is one too."""
    if source is not None:
        return imported(name, source).method
    if name in METHODS:
        return METHODS[name]
    if name in _LATEST:
        return _IMPORTED[(name, _LATEST[name])].method
    if name in _FAILED:
        raise ConfigError(_FAILED[name])
    close = difflib.get_close_matches(str(name), list(METHODS), n=3)
    hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ConfigError(f"unknown method {name!r}.{hint} Methods: {', '.join(METHODS)}; a method of your own is "
                      f"named by its import path: [methods.{name}] from = \"my_pkg.module:METHOD\"")


def imported(name: str, source: str, *, where: str = "") -> Imported:
    """The method ``name`` from ``source`` (:data:`_PATH_FORMS`), imported, checked against the
    contract (:func:`check_method`) and its code identified, once per process and path (again
    when the path names another object since, as a script's ``__main__`` may). Any problem is one
    ConfigError that starts with ``where`` (the file and key that named it) and names the path,
    the problem and the fix, before any run starts."""
    try:
        return _imported(name, source, where or f"method {name!r} from {source!r}")
    except ConfigError as exc:
        _FAILED[str(name)] = str(exc)
        raise


def _imported(name: str, source: str, where: str) -> Imported:
    if not isinstance(source, str):
        raise ConfigError(f"{where}: expected a string, {_PATH_FORMS}; got {source!r}")
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError(f"{where}: the name {name!r} names run folders: use letters, digits, '_', '.' and '-', "
                          "starting with a letter or digit")
    if name in METHODS:
        raise ConfigError(f"{where}: {name!r} is a built-in method's name; give your method a name of its own (its "
                          f"Method's name and its [methods.<name>] table's), for example 'my_{name}'")
    target, version = _target(source, where)
    obj = _load(target, source, where)
    key = (name, source)
    hit = _IMPORTED.get(key)
    if hit is None or hit.method is not obj:
        check_method(obj, name, where=f"{where}: {source!r}")
        hit = Imported(obj, source, code_identity(obj, source, target, version, where=where))
        _IMPORTED[key] = hit
    _LATEST[name] = source
    _FAILED.pop(name, None)
    return hit


def _target(source: str, where: str) -> tuple[str, str | None]:
    """The import path ``source`` names (an entry point's value for ``entry:NAME``) and the
    version of the distribution that declares that entry point (None for a plain path). The
    prefix ``entry:`` always names an entry point (a module called ``entry`` cannot be named)."""
    entry = _ENTRY.fullmatch(source)
    if entry is None:
        if _PATH.fullmatch(source):
            return source, None
        raise ConfigError(f"{where}: {source!r} is not a method's path; expected {_PATH_FORMS}")
    found = _entry_point(entry["name"])
    if found is None:
        raise ConfigError(f"{where}: no installed package declares the entry point {entry['name']!r} in group "
                          f"{ENTRY_POINT_GROUP!r}; install the package that does, or name the method by its import "
                          "path ('package.module:OBJECT')")
    value, version = found
    if not _PATH.fullmatch(value):
        raise ConfigError(f"{where}: the entry point {entry['name']!r} is {value!r}, not "
                          "'package.module:OBJECT'; fix the package's entry point")
    return value, version


@lru_cache(maxsize=64)
def _entry_point(name: str) -> tuple[str, str | None] | None:
    """The value (an import path) of the entry point ``name`` of :data:`ENTRY_POINT_GROUP` and the
    version of the distribution that declares it; None if none does. Looked up once per process
    (a run's identity asks for it often, and reading every distribution's metadata is slow)."""
    found = list(metadata.entry_points(group=ENTRY_POINT_GROUP, name=name))
    if not found:
        return None
    return found[0].value, getattr(getattr(found[0], "dist", None), "version", None)


def _load(target: str, source: str, where: str) -> Any:
    module_name, attr = target.split(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = exc.name or module_name
        raise ConfigError(f"{where}: {source!r} does not import (no module named {missing!r}); put the folder that "
                          f"holds {missing.split('.')[0]!r} on PYTHONPATH, or install its package") from None
    except Exception as exc:  # noqa: BLE001  (the user's module failed while it was imported)
        raise ConfigError(f"{where}: importing {module_name!r} (for {source!r}) raised {type(exc).__name__}: "
                          f"{_first_line(exc)}; fix the module") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            have = [n for n in dir(obj) if not n.startswith("_")]
            near = difflib.get_close_matches(part, have, n=1)
            raise ConfigError(f"{where}: {source!r}: {module_name!r} has no {part!r}"
                              + (f"; did you mean {near[0]!r}?" if near else "") + " (give the name of the object "
                              "that holds the Method)")
        obj = getattr(obj, part)
    return obj


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:200] if lines else "(no message)"


def check_method(entry: Any, name: str | None = None, *, where: str = "") -> None:
    """Refuse what does not meet the :class:`Method` contract, in one ConfigError naming what is
    wrong and the fix: a Method (called ``name`` when given) whose ``config`` is a frozen dataclass
    deriving from :class:`~safectrl.experiments.methods.base.Settings` whose defaults validate,
    ``run`` and ``load`` callable, ``stages`` among :data:`STAGES`, a boolean ``learns``, a
    :class:`CostModel` and a :class:`Legacy`. A method of a user's own cannot be the subject (the
    report compares every method against the built-in one)."""
    where = where or f"method {name!r}"
    if not isinstance(entry, Method):
        raise ConfigError(f"{where} is a {type(entry).__name__}, not a safectrl Method; {_BUILDERS}")
    if name is not None and entry.name != name:
        raise ConfigError(f"{where} is the method {entry.name!r}, not {name!r}: name its table [methods.{entry.name}] "
                          "(a method's name is the one its runs are filed under)")
    cls = entry.config
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls) and issubclass(cls, Settings)):
        raise ConfigError(f"{where}: its settings {cls!r} are not a frozen dataclass deriving from "
                          "safectrl.experiments.methods.base.Settings; write @dataclass(frozen=True) class "
                          "MySettings(Settings) (no settings: safectrl.experiments.custom.NoSettings)")
    if not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise ConfigError(f"{where}: its settings {cls.__name__} are not frozen; write @dataclass(frozen=True)")
    try:
        cls()
    except SafeCtrlError as exc:
        raise ConfigError(f"{where}: its settings' defaults do not validate: {exc}") from None
    except TypeError as exc:
        raise ConfigError(f"{where}: {cls.__name__}() fails ({exc}); give every setting a default") from None
    for part in ("run", "load"):
        if not callable(getattr(entry, part)):
            raise ConfigError(f"{where}: its {part} is {getattr(entry, part)!r}, not a function of a RunSpec")
    if entry.run_batched is not None and not callable(entry.run_batched):
        raise ConfigError(f"{where}: its run_batched is {entry.run_batched!r}, not a function of a list of RunSpecs")
    if not isinstance(entry.stages, tuple) or not set(entry.stages) <= set(STAGES):
        raise ConfigError(f"{where}: its stages {entry.stages!r} are not a tuple of {', '.join(map(repr, STAGES))}")
    if not isinstance(entry.learns, bool):
        raise ConfigError(f"{where}: its learns is {entry.learns!r}; give True (a learner) or False (a controller)")
    if not isinstance(entry.cost, CostModel) or not isinstance(entry.legacy, Legacy):
        raise ConfigError(f"{where}: its cost must be a CostModel and its legacy a Legacy (or leave both out)")
    if entry.subject and entry.name not in METHODS:
        raise ConfigError(f"{where}: it says subject=True; the comparison's subject is the built-in "
                          f"{next((n for n, m in METHODS.items() if m.subject), 'one')!r}: leave subject out")


__all__ = ["CONTROLLER_COST", "ENTRY_POINT_GROUP", "LEARNER_COST", "METHODS", "STAGES", "CostModel", "Imported",
           "Legacy", "Method", "check_method", "imported", "method"]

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

import dataclasses
import difflib
import json
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Callable

from safectrl.errors import ConfigError
from safectrl.experiments.episodes import Controller, Controllers, MethodOutput
from safectrl.experiments.methods import controllers, on_policy, rrl, sac_methods, ser
from safectrl.experiments.settings import check_settings, settings_dict
from safectrl.experiments.stages import (  # noqa: F401  (re-exported: the shared stages' names of old)
    critic_config, critic_payload, guide_payload, guiding_policy, shared_critic,
)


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
                 colour="tab:blue", paper_baseline=True, legacy=Legacy(_SAC), run_batched=sac_methods.run_un_batched),
    "rp": Method("rp", "SAC with a reward penalty per violation (RP)", sac_methods.RPSettings,
                 sac_methods.run_rp, sac_methods.load_sac_policy, (), True, CostModel(6.5, OFF_POLICY),
                 label="RP", colour="tab:olive", paper_baseline=True, legacy=Legacy({**_SAC, "cost_penalty": 50.0}),
                 run_batched=sac_methods.run_rp_batched),
    "ppo_lag": Method("ppo_lag", "PPO with a Lagrange multiplier on the expected episode cost (PPO-Lag)",
                      on_policy.PPOLagSettings, on_policy.run_ppo_lag, on_policy.load_gaussian_policy, (), True,
                      CostModel(0.5, ON_POLICY), label="PPO-Lag", colour="tab:purple", paper_baseline=True,
                      legacy=Legacy({"cost_limit": 0.1, "lagrange_lr": 0.5, "learning_rate": 3e-4})),
    "cpo": Method("cpo", "Constrained Policy Optimization (CPO)", on_policy.CPOSettings, on_policy.run_cpo,
                  on_policy.load_gaussian_policy, (), True, CostModel(0.4, ON_POLICY), label="CPO", colour="tab:orange",
                  paper_baseline=True, legacy=Legacy({"cost_limit": 0.1, "target_kl": 0.01})),
    "rrl": Method("rrl", "Recovery RL: safety critic Q_risk and a recovery policy over SAC", rrl.RRLSettings,
                  rrl.run_rrl, rrl.load_rrl, ("guide", "critic"), True, CostModel(11.7, OFF_POLICY), unfiltered=True,
                  label="RRL", colour="tab:green", run_batched=rrl.run_rrl_batched,
                  legacy=Legacy({**_SAC, "eps_risk": 0.2, "gamma_safe": 0.8, "task_action": "proposed",
                                 "online_every": 4, "violation_fraction": 0.1})),
    "ser": Method("ser", "SER: guiding policy, learned critic, tangent projection, safe SAC", ser.SERSettings,
                  ser.run_ser, ser.load_ser, ("guide", "critic"), True, CostModel(6.4, OFF_POLICY), unfiltered=True,
                  label="SER", colour="tab:red", subject=True, filter_target_us=50.0, run_batched=ser.run_ser_batched,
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


# ---------------------------------------------------------------------------------------------
# Rebuilding a finished run's controllers (safectrl evaluate)


def recorded_settings(spec: Any) -> dict[str, Any]:
    """The settings ``spec``'s run folder records, resolved as the runner records them
    (``config.json`` ``settings``; a run recorded before settings were: its method's
    :class:`Legacy` settings). A folder without a readable ``config.json`` is a ConfigError."""
    path = spec.store.path / "config.json"
    try:
        cfg = spec.store.config()
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist: {spec.name} is not a run in {spec.root}; run it first "
                          "(safectrl compare or safectrl train)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{path} cannot be read ({type(exc).__name__}: {exc}); the run is corrupt: rerun it "
                          "(safectrl compare redoes it)") from None
    if not isinstance(cfg, dict):
        raise ConfigError(f"{path} is not a run's config; rerun the run")
    if "settings" in cfg:
        return cfg["settings"] if isinstance(cfg["settings"], dict) else {}
    entry = method(spec.method)
    old = check_settings(entry.config, entry.legacy(cfg.get("budget") or {}),
                         source=f"{path} (recorded before settings were)", section="settings")
    return settings_dict(old.resolved(spec))


def _plain(v: Any) -> Any:
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def check_recorded(spec: Any) -> None:
    """Refuse to rebuild a run with other settings than its folder records: a ConfigError naming
    the run, each key that differs (recorded and requested value) and the fix, a spec rebuilt
    from the folder (:func:`~safectrl.experiments.spec.spec_from_run`)."""
    recorded, requested = recorded_settings(spec), settings_dict(spec.resolved_settings)
    absent = "(absent)"
    diff = [(k, recorded.get(k, absent), requested.get(k, absent)) for k in sorted(set(recorded) | set(requested))
            if _plain(recorded.get(k, absent)) != _plain(requested.get(k, absent))]
    if diff:
        keys = "; ".join(f"{k}: recorded {old!r}, this spec {new!r}" for k, old, new in diff)
        raise ConfigError(f"run {spec.name} in {spec.root} was made with other settings than this spec's ({keys}); "
                          f"its controller is rebuilt only as it ran: take the spec from its folder, "
                          f"spec_from_run({str(spec.store.path)!r}) (safectrl evaluate does)")


def load_controllers(spec: Any) -> Controllers:
    """A finished run's controllers (as deployed, and the policy alone where the method has
    one), rebuilt from its checkpoint, the shared stages and its recorded settings. ``spec``'s
    settings must be those the folder records (:func:`check_recorded`: a ConfigError otherwise;
    :func:`~safectrl.experiments.spec.spec_from_run` gives them)."""
    check_recorded(spec)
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
# Jobs: the seeds of one (task, label)


def job_key(spec: Any) -> tuple[Any, ...]:
    """What the runs of one job share: everything of a RunSpec but its seed."""
    return (str(spec.root), spec.task, spec.label, spec.method, spec.budget, spec.embodiment, spec.reward_mode,
            repr(spec.settings), repr(spec.sweep))


def check_job(specs: Sequence[Any]) -> None:
    """A job is at least one run, of distinct seeds, that differ in nothing else (ConfigError)."""
    if not specs:
        raise ConfigError("a job needs at least one run")
    seeds = [int(s.seed) for s in specs]
    if len(set(seeds)) != len(seeds) or len({job_key(s) for s in specs}) != 1:
        raise ConfigError(f"a job's runs must differ only in seed, each seed once; got {[s.name for s in specs]}: "
                          "group them with group_jobs")


def group_jobs(specs: Sequence[Any], *, batch: bool = True, workers: int = 1,
               complete: Sequence[bool] | None = None) -> list[list[int]]:
    """The jobs of a grid, as lists of indices into ``specs`` (in their order): with ``batch``, the
    runs of a method with a batched runner that differ only in seed form one job; every other run
    is a job of its own, and so is each run marked ``complete`` (it is only checked, not trained).
    While there are fewer jobs to train than ``workers``, the largest is halved (a seed's numbers
    do not depend on the seeds trained beside it, so this changes no table, and two half-batches
    on two cores finish before one whole batch on one)."""
    complete = list(complete) if complete is not None else [False] * len(specs)
    jobs: dict[Any, list[int]] = {}
    for i, spec in enumerate(specs):
        together = batch and not complete[i] and method(spec.method).batched
        jobs.setdefault(job_key(spec) if together else ("one", i), []).append(i)
    out = [j for j in jobs.values() if not complete[j[0]]]
    while len(out) < workers:
        largest = max(out, key=len, default=[])
        if len(largest) < 2:
            break
        k, half = out.index(largest), (len(largest) + 1) // 2
        out[k:k + 1] = [largest[:half], largest[half:]]
    return out + [j for j in jobs.values() if complete[j[0]]]


# ---------------------------------------------------------------------------------------------
# The pre-grid estimate

GUIDE_SECONDS_PER_1K = 5.5
"""The guiding policy's SAC, per 1,000 steps of one seed at 64 wide (scaled with the width as SAC,
a batch of guides as :func:`batch_time`): circumnavigation's paper grid, ten guides of 100,000
steps trained together in 1,872 s (navigation's: 1,790 s)."""
CRITIC_SECONDS_PER_1K = 0.4
"""The critic stage of one seed (the guide's rollouts, the critic's training at the paper
profile's 10,000 updates), per 1,000 of its transitions (``critic_steps``): circumnavigation's
paper grid, 79-82 s a seed for 200,000 (navigation's, under heavier load, 232-249 s)."""
RUN_OVERHEAD_SECONDS = 2.0
"""Set-up of one run (imports, environment, writing its folder)."""
EVAL_SECONDS_PER_STEP = 3e-4
"""One evaluation step (policy, filter, simulator)."""
BATCH_SPEEDUP = 2.92
"""How much faster 10 seeds of SAC train batched than one after another, measured on this machine
by ``python -m safectrl.bench.rl --algos batched --seeds 0 1 2 3 4 5 6 7 8 9`` (10 seeds x 3,000
steps, Pendulum-v1, 64 wide, batch 256, one thread, :class:`~safectrl.rl.batched_sac.StackedAdam`:
102.6 s one after another, 35.1 s batched; ``docs/benchmarks.md``, "Seed-batched SAC")."""
BATCH_SPEEDUP_SEEDS = 10
"""The number of seeds :data:`BATCH_SPEEDUP` was measured at."""


def batch_time(seeds: int) -> float:
    """The training time of a batched job of ``seeds`` seeds, in one-seed runs. Modelled as a part
    shared by the batch (the python loop, one kernel launch per layer) plus a part per seed (its
    environment steps, its share of the arithmetic): ``f + (1 - f) * seeds``, with ``f`` fitted so
    that 10 seeds take ``10 / BATCH_SPEEDUP`` runs (f = 0.73): 1 run for 1 seed, 1.54 for 3 (a
    1.9x gain), 3.4 for 10 (2.92x). Measured at 64 wide on Pendulum only; wider networks (more
    arithmetic per seed) and costlier environments gain less, and beyond 10 seeds it is an
    extrapolation."""
    s = BATCH_SPEEDUP_SEEDS
    shared = (s / BATCH_SPEEDUP - s) / (1 - s)
    return shared + (1 - shared) * max(1, int(seeds))


def estimate_seconds(specs: list[Any], workers: int, *, batch: bool = True) -> float:
    """A rough wall-time estimate (seconds) of the incomplete runs of ``specs`` on ``workers``
    parallel workers, from each method's :class:`CostModel` and the shared stages they still need
    (:func:`guide_seconds`, :func:`critic_seconds`; a stage computed already is not counted), counted by jobs
    (:func:`group_jobs`): a batched job's training costs :func:`batch_time` one-seed runs, its
    evaluations one per seed. The jobs share the workers (total / workers), but no grid is faster
    than its longest job."""
    jobs, shared = plan_jobs(specs, workers, batch=batch)
    total = sum(t for _, t in jobs) + sum(t for _, t in shared)
    return max(total / max(1, min(workers, len(jobs))), max((t for _, t in jobs), default=0.0))


def plan_jobs(specs: list[Any], workers: int, *, batch: bool = True, todo: Sequence[Any] | None = None
              ) -> tuple[list[tuple[list[Any], float]], list[tuple[str, float]]]:
    """What :func:`estimate_seconds` counts, itemised: the jobs of the incomplete runs of
    ``specs`` (or of ``todo``, the runs to do when some complete ones will be redone; their specs
    and estimated seconds, longest first) and the shared stages still to compute (a description
    and its estimated seconds). A batch of guides trains every missing guide of the grid's seeds
    (``stage_seeds``), not only those of the runs to do, and is counted so. For planning runs
    into stretches of a known length: a job stopped before it ends keeps only its last checkpoint."""
    from safectrl.experiments.results import task_label
    from safectrl.experiments.stages import stages_ready

    todo = [s for s in specs if not s.store.complete] if todo is None else list(todo)
    jobs = [[todo[k] for k in job] for job in group_jobs(todo, batch=batch, workers=workers)]
    planned = sorted(((job, job_seconds(job)) for job in jobs), key=lambda j: -j[1])
    groups: dict[tuple[Any, ...], tuple[Any, str, set[int], set[int]]] = {}
    asked: set[tuple[Any, ...]] = set()  # (stage group, seed) whose guide was looked at
    for s in todo:
        stages = method(s.method).stages
        if stages:
            group = stage_group(s)
            _, _, seeds, critics = groups.setdefault(group, (s.budget, task_label(s.task), set(), set()))
            batch_seeds = s.stage_seeds if s.budget.guide_batched else ()
            for k in {int(s.seed), *(int(k) for k in batch_seeds)}:
                if (group, k) not in asked:
                    asked.add((group, k))
                    if not stages_ready(s if k == int(s.seed) else dataclasses.replace(s, seed=k), ("guide",)):
                        seeds.add(k)
            if "critic" in stages and not stages_ready(s, ("critic",)):
                critics.add(int(s.seed))
    shared = []
    for b, task, seeds, critics in groups.values():
        if seeds:
            together = "one batch" if b.guide_batched else "one after another"
            shared.append((f"{task}: guides of seeds {seed_list(seeds)} ({together})", guide_seconds(b, len(seeds))))
        if critics:
            shared.append((f"{task}: critics of seeds {seed_list(critics)}", critic_seconds(b) * len(critics)))
    return planned, shared


def seed_list(seeds: Collection[int]) -> str:
    """Seeds as a plan names them: sorted, comma-separated."""
    return ",".join(str(k) for k in sorted(seeds))


def guide_seconds(budget: Any, seeds: int) -> float:
    """The estimated seconds of training ``seeds`` guides of ``budget`` (together when its
    ``guide_batched``, else one after another)."""
    one = GUIDE_SECONDS_PER_1K * max(0.5, (budget.hidden / 64) ** OFF_POLICY) * budget.guide_steps / 1000
    return one * (batch_time(seeds) if budget.guide_batched else max(1, int(seeds)))


def critic_seconds(budget: Any) -> float:
    """The estimated seconds of one seed's critic stage of ``budget``."""
    return CRITIC_SECONDS_PER_1K * budget.critic_steps / 1000


def job_seconds(specs: Sequence[Any]) -> float:
    """The estimated seconds of one job's own work (its training and evaluations; the shared
    stages it may compute are counted apart)."""
    seconds = 0.0
    for s in specs:
        m, b = method(s.method), s.budget
        if m.learns:
            seconds += m.cost.seconds(b.train_steps, b.hidden) * batch_time(len(specs)) / len(specs)
            evals = (b.eval_episodes + b.perturbed_episodes) * b.eval_horizon * (2 if m.unfiltered else 1)
            seconds += EVAL_SECONDS_PER_STEP * evals
        else:  # its cost is per control step, over all its episodes (each at most eval_horizon steps)
            steps = (b.controller_episodes + b.eval_episodes + b.perturbed_episodes) * b.eval_horizon
            seconds += m.cost.seconds(steps, b.hidden)
        seconds += RUN_OVERHEAD_SECONDS
    return seconds


def stage_key(spec: Any) -> tuple[Any, ...]:
    """What the shared stages of a run depend on besides the method: its root, task and seed and
    the critic's cache key (:func:`~safectrl.experiments.stages.critic_payload`, which holds the
    guide's unless a random walk explores, then the guide's is added), so runs with equal keys
    share their guide and critic."""
    payload = critic_payload(spec, critic_config(spec))
    if "guide" not in payload:
        payload = {**payload, "guide": guide_payload(spec)}
    return (str(spec.root), spec.task, int(spec.seed), json.dumps(payload, sort_keys=True))


def stage_group(spec: Any) -> tuple[Any, ...]:
    """The runs whose guides one job trains: a :func:`stage_key` without the seed when the budget
    trains the seeds' guides together (``guide_batched``), else one seed's key."""
    if not spec.budget.guide_batched:
        return stage_key(spec)
    root, task, _, payload = stage_key(dataclasses.replace(spec, seed=0))  # the payload holds the seed too
    return root, task, None, payload


def order_jobs(jobs: Sequence[Sequence[int]], specs: Sequence[Any],
               complete: Sequence[bool] | None = None) -> list[list[int]]:
    """The order in which to start ``jobs`` (lists of indices into ``specs``): first, for each
    distinct :func:`stage_group` whose stages some job needs, the first such job (it computes the
    guides the others wait for: the seeds' guides side by side, or one batch of them), then the
    jobs that need no shared stage, then those that do, each longest first (:func:`job_seconds`),
    jobs with only complete runs last. (The local pool starts a waiting stage user as soon as its
    stages are ready, ahead of shorter jobs: :func:`next_job`.)
    The order changes no number: a run's result depends on its spec alone, and a shared stage is
    the same whichever run computes it. ``complete``: each spec's completeness, if known (else read
    from its store)."""
    jobs = [list(j) for j in jobs]
    done = list(complete) if complete is not None else [s.store.complete for s in specs]
    leaders, seen = [], set()
    for n, job in enumerate(jobs):
        first = specs[job[0]]
        if method(first.method).stages and not done[job[0]] and stage_group(first) not in seen:
            seen.add(stage_group(first))
            leaders.append(n)
    rest = [n for n in range(len(jobs)) if n not in set(leaders)]

    def later(n: int) -> tuple[bool, bool, float]:
        return (all(done[k] for k in jobs[n]), bool(method(specs[jobs[n][0]].method).stages),
                -job_seconds([specs[k] for k in jobs[n]]))

    return [jobs[n] for n in leaders] + [jobs[n] for n in sorted(rest, key=later)]


def next_job(queue: Sequence[int], jobs: Sequence[Sequence[int]], specs: Sequence[Any],
             started: Collection[Any] = ()) -> int:
    """Which queued job (an index into ``jobs``; ``queue`` in :func:`order_jobs`' order) a free
    worker starts: first a job that computes shared stages nobody computes yet (the
    :func:`stage_group` of one of its runs not in ``started``); else the longest job that can start without waiting
    for another's stages (none needed, or computed:
    :func:`~safectrl.experiments.stages.stages_ready`); else the first of the queue (it waits for
    its stages). So a stage user starts as soon as its stages are there, ahead of shorter jobs."""
    from safectrl.experiments.stages import stages_ready

    best, best_seconds = None, -1.0
    for j in queue:
        first = specs[jobs[j][0]]
        needs = method(first.method).stages
        if needs and not all(stages_ready(specs[k], needs) for k in jobs[j]):
            if any(stage_group(specs[k]) not in started for k in jobs[j]):
                return j
            continue
        seconds = job_seconds([specs[k] for k in jobs[j]])
        if seconds > best_seconds:
            best, best_seconds = j, seconds
    return queue[0] if best is None else best


__all__ = ["BATCH_SPEEDUP", "METHODS", "CostModel", "Legacy", "Method", "batch_time", "check_job", "check_recorded",
           "critic_seconds", "estimate_seconds", "group_jobs", "guide_seconds", "job_key", "job_seconds",
           "load_controller", "load_controllers", "method", "next_job", "order_jobs", "recorded_settings",
           "stage_group", "stage_key"]

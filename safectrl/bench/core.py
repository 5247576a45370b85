"""``safectrl bench``: timings measured side by side in one run, reported as medians.

These machines are shared and noisy, so every figure is the median of several repeats, and
comparisons are made inside one run. ``bench env`` times ``SafeCtrlEnv.step`` (random actions,
resets excluded from the clock) for each task and embodiment, both on the bare environment and
through ``gymnasium.make`` (its wrappers add a little per step).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium
import numpy as np

from safectrl.envs.env import SafeCtrlEnv
from safectrl.errors import ConfigError

def _at_least_one(**counts: int) -> None:
    """Refuse a count below 1 (steps, repeats, calls) before anything is timed."""
    for name, value in counts.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ConfigError(f"{name}={value!r}: expected an integer >= 1")


ENV_TARGETS = {"point": 50_000.0, "psm": 10_000.0}
"""Steps per second the issue asks for, by embodiment (the point on the planar tasks)."""


@dataclass
class EnvTiming:
    task: str
    embodiment: str
    route: str  # "SafeCtrlEnv" or "gymnasium.make"
    steps: int
    repeats: int
    median_steps_per_s: float
    min_steps_per_s: float
    max_steps_per_s: float
    median_us_per_step: float


def _time_steps(env: gymnasium.Env, actions: np.ndarray) -> float:
    """Seconds spent inside ``env.step`` for all ``actions`` (resets are not on the clock)."""
    clock = time.perf_counter
    total = 0.0
    i, n = 0, len(actions)
    while i < n:
        t0 = clock()
        while i < n:
            _, _, terminated, truncated, _ = env.step(actions[i])
            i += 1
            if terminated or truncated:
                break
        total += clock() - t0
        if terminated or truncated:
            env.reset()
    return total


def bench_env(task: str, embodiment: str, steps: int, repeats: int = 5, route: str = "SafeCtrlEnv",
              seed: int = 0) -> EnvTiming:
    _at_least_one(steps=steps, repeats=repeats)
    if route not in ("SafeCtrlEnv", "gymnasium.make"):
        raise ConfigError(f"route={route!r}: expected 'SafeCtrlEnv' or 'gymnasium.make'")
    if route == "SafeCtrlEnv":
        env: gymnasium.Env = SafeCtrlEnv(task, embodiment=embodiment)
    else:
        import safectrl  # noqa: F401  (registration)

        env = gymnasium.make(SafeCtrlEnv(task).task.env_id, embodiment=embodiment)
    env.reset(seed=seed)
    dim = env.action_space.shape[0]
    rng = np.random.default_rng(seed)
    _time_steps(env, rng.uniform(-1, 1, size=(min(500, steps), dim)))  # warm-up
    rates = []
    for _ in range(repeats):
        actions = rng.uniform(-1, 1, size=(steps, dim))
        rates.append(steps / _time_steps(env, actions))
    env.close()
    med = statistics.median(rates)
    return EnvTiming(task, embodiment, route, steps, repeats, med, min(rates), max(rates), 1e6 / med)


def env_table(results: list[EnvTiming]) -> str:
    lines = ["| task | embodiment | route | median steps/s | us/step | range (steps/s) | target |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        target = ENV_TARGETS.get(r.embodiment)
        planar = r.task != "debridement"
        goal = f">= {target:,.0f}" if target and (planar or r.embodiment != "point") else "-"
        met = "" if goal == "-" else (" (met)" if r.median_steps_per_s >= target else " (NOT met)")
        lines.append(f"| {r.task} | {r.embodiment} | {r.route} | {r.median_steps_per_s:,.0f} | "
                     f"{r.median_us_per_step:.1f} | {r.min_steps_per_s:,.0f} - {r.max_steps_per_s:,.0f} | "
                     f"{goal}{met} |")
    return "\n".join(lines)


def run_env_bench(tasks: list[str], steps_point: int = 20_000, steps_robot: int = 4_000, repeats: int = 5,
                  progress: bool = True) -> list[EnvTiming]:
    from safectrl import tasks as _tasks

    _at_least_one(steps_point=steps_point, steps_robot=steps_robot, repeats=repeats)

    combos = [(t, e) for t in tasks for e in _tasks.load(t).embodiments]
    results = []
    from tqdm import tqdm

    bar = tqdm(total=2 * len(combos), desc="bench env", disable=not progress, leave=False)
    for task, emb in combos:
        steps = steps_point if emb == "point" else steps_robot
        for route in ("SafeCtrlEnv", "gymnasium.make"):
            bar.set_postfix_str(f"{task}/{emb}/{route}")
            results.append(bench_env(task, emb, steps, repeats, route))
            bar.update()
    bar.close()
    return results


def as_records(results: list[EnvTiming]) -> list[dict]:
    return [asdict(r) for r in results]


# ---------------------------------------------------------------------------------------------
# bench filter: the whole filter step, side by side with the naive route

@dataclass
class FilterTiming:
    route: str
    median_us: float
    p90_us: float
    calls: int
    interventions: int
    target_us: float | None

    @property
    def met(self) -> bool | None:
        return None if self.target_us is None else self.median_us <= self.target_us


def _naive_ser_step(critic: object, p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The obvious route: torch autograd for the gradient, then a fresh OSQP problem."""
    import qpsolvers
    import torch

    x = torch.tensor(p, dtype=torch.float64, requires_grad=True)
    value = critic(x.unsqueeze(0))[0]
    (grad,) = torch.autograd.grad(value, x)
    n = grad.numpy().reshape(1, -1)
    dim = len(a)
    return qpsolvers.solve_qp(np.eye(dim), -a, A=n, b=np.zeros(1), lb=-np.ones(dim), ub=np.ones(dim),
                              solver="osqp", verbose=False)


def _median_p90(samples: list[float]) -> tuple[float, float]:
    arr = np.array(samples) * 1e6
    return float(np.median(arr)), float(np.percentile(arr, 90))


def _quick_sensitivity(spec: object, seed: int) -> object:
    """A safety-layer model fitted on random transitions of the task (for realistic timing)."""
    from safectrl.envs.env import SafeCtrlEnv
    from safectrl.control.safety_layer import SafetyLayerConfig, fit_sensitivity

    env = SafeCtrlEnv(spec)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    P, A, N = [], [], []
    for t in range(5000):
        a = rng.uniform(-1, 1, env.dim)
        P.append(env.tip_position)
        _, _, terminated, truncated, _ = env.step(a)
        A.append(a)
        N.append(env.tip_position)
        if terminated or truncated or t % 100 == 99:
            env.reset()
    model, _ = fit_sensitivity(np.array(P), np.array(A), np.array(N), env.constraints,
                               (spec.workspace.low, spec.workspace.high), SafetyLayerConfig(updates=500))
    return model


def run_filter_bench(task: str = "circumnavigation", calls: int = 3000, seed: int = 0, codegen: bool = True,
                     progress: bool = True) -> list[FilterTiming]:
    """Time each filter per control step on the same random (state, action) pairs.

    Every route intervenes on every call (``xi`` below the critic's range), so the figures are
    of the full path: risk value and gradient, then the projection. The critic is the default
    architecture (timing does not depend on its training); the safety layer's model likewise.
    """
    import warnings

    import torch
    from tqdm import tqdm

    from safectrl import tasks as _tasks
    from safectrl.critic.model import make_critic
    from safectrl.critic.export import to_casadi

    _at_least_one(calls=calls)
    from safectrl.control.filters import CasadiRisk, CBFFilter, SERProjection, barrier_function, oracle_risk
    from safectrl.control.safety_layer import SafetyLayer
    from safectrl.experiments.catalogue import method

    torch.set_num_threads(1)
    spec = _tasks.load(task)
    cs = spec.constraint_set()
    dim = spec.dim
    rng = np.random.default_rng(seed)
    lo, hi = np.array(spec.workspace.low), np.array(spec.workspace.high)
    points = []
    while len(points) < calls:  # risky but safe states: within 0.2 of the constraint
        p = rng.uniform(lo, hi)
        if 0.0 < cs.point_distance(p) < 0.2:
            points.append(p)
    states = np.array(points)
    actions = rng.uniform(-1, 1, size=(calls, dim))
    obs = np.concatenate([states, np.zeros_like(states), np.zeros_like(states)], axis=1)

    critic = make_critic(spec).double().eval()
    ser, cbf, layer = (method(name).filter_target_us for name in ("ser", "cbf", "safety_layer"))
    routes: list[tuple[str, object, float | None]] = [
        ("SER, critic as CasADi expression (MX) + closed form/daqp",
         SERProjection(CasadiRisk(to_casadi(critic)), xi=-1.0, dim=dim), ser),
    ]
    if codegen:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fn = to_casadi(critic, codegen=True)
        routes.append(("SER, critic as generated C + closed form/daqp", SERProjection(CasadiRisk(fn), xi=-1.0, dim=dim),
                       ser))
    routes += [
        ("SER, analytic oracle", SERProjection(oracle_risk(cs), xi=-10.0, dim=dim), ser),
        ("CBF, analytic barrier", CBFFilter(barrier_function(cs), dim=dim, margin=0.02), cbf),
        ("safety layer (numpy forward)", SafetyLayer(_quick_sensitivity(spec, seed), cs, margin=0.05), layer),
    ]
    results = []
    bar = tqdm(total=len(routes) + 1, desc="bench filter", disable=not progress, leave=False)
    clock = time.perf_counter
    for name, filt, target in routes:
        times, interventions = [], 0
        for i in range(calls):
            t0 = clock()
            out = filt.filter(obs[i], actions[i])
            times.append(clock() - t0)
            interventions += int(out.intervened)
        med, p90 = _median_p90(times)
        results.append(FilterTiming(name, med, p90, calls, interventions, target))
        bar.update()
    times = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # qpsolvers' dense-to-sparse notice: part of the naive route
        for i in range(min(calls, 1000)):
            t0 = clock()
            _naive_ser_step(critic, states[i], actions[i])
            times.append(clock() - t0)
    med, p90 = _median_p90(times)
    results.append(FilterTiming("naive: torch autograd + fresh OSQP problem", med, p90, len(times), len(times), None))
    bar.update()
    bar.close()
    return results


def filter_table(results: list[FilterTiming]) -> str:
    naive = results[-1].median_us
    lines = ["| route | median us/step | p90 us | speed-up vs naive | interventions | target |",
             "|---|---|---|---|---|---|"]
    for r in results:
        target = "-" if r.target_us is None else f"<= {r.target_us:.0f} us ({'met' if r.met else 'NOT met'})"
        lines.append(f"| {r.route} | {r.median_us:.1f} | {r.p90_us:.1f} | {naive / r.median_us:.1f}x | "
                     f"{r.interventions}/{r.calls} | {target} |")
    return "\n".join(lines)


def run_qp_backend_bench(dim: int = 2, problems: int = 500, seed: int = 0) -> list[dict]:
    """Each installed QP back end on the same box-binding projection problems (where the closed
    form does not apply), median microseconds per solve and the largest deviation from daqp."""
    import warnings

    from safectrl.control.filters import Projection
    from safectrl.control.qp import installed_qp_solvers

    _at_least_one(dim=dim, problems=problems)
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < problems:
        a_g, n = rng.uniform(-1, 1, dim), rng.normal(size=dim)
        a = a_g - (n @ a_g) / (n @ n) * n
        if np.abs(a).max() > 1.0:  # the tangent projection leaves the box: a QP is needed
            cases.append((a_g, n))
    rows, reference = [], None
    for solver in [s for s in ("daqp", "quadprog", "proxqp", "osqp") if s in installed_qp_solvers()]:
        proj = Projection(dim, solver=solver, fallback="raise")
        times, xs = [], []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for a_g, n in cases:
                t0 = time.perf_counter()
                x, _, _ = proj._qp(a_g, n, 0.0, True)
                times.append(time.perf_counter() - t0)
                xs.append(x)
        xs = np.array(xs)
        reference = xs if reference is None else reference
        rows.append({"solver": solver, "median_us": float(np.median(times) * 1e6),
                     "max_deviation_from_daqp": float(np.abs(xs - reference).max())})
    return rows


# ---------------------------------------------------------------------------------------------
# bench mpc: fatrop beside IPOPT (moved here from safectrl.control.mpc)


def bench_mpc(task: str | Any, horizon: int = 20, steps: int = 500, solvers: tuple[str, ...] = ("fatrop", "ipopt"),
              seed: int = 0, episode_steps: int = 300, **overrides: Any) -> list[dict[str, Any]]:
    """Time ``act`` per control step for each solver, side by side in one run.

    Each solver drives its own point-embodiment env through the same episodes (seeded safe
    starts, the next one at termination or after ``episode_steps``); the solvers take turns step
    by step, so machine load hits them alike. One record per solver: median and 90th-percentile
    microseconds per ``act``, the ratio of medians to the first solver, median iterations,
    failures, fallbacks, episodes, successes, violations.
    """
    from safectrl.envs.env import SafeCtrlEnv

    from safectrl import tasks as _tasks
    from safectrl.control.mpc import mpc, safe_starts
    from safectrl.tasks.spec import TaskSpec

    _at_least_one(horizon=horizon, steps=steps, episode_steps=episode_steps)
    if not solvers:
        raise ConfigError("solvers=(): give at least one MPC solver, such as ('fatrop', 'ipopt')")
    spec = task if isinstance(task, TaskSpec) else _tasks.load(task)
    starts = safe_starts(spec, max(1, steps // 20), seed=seed)
    envs = [SafeCtrlEnv(spec, embodiment="point") for _ in solvers]
    ctls = [mpc(spec, horizon=horizon, solver=name, **overrides) for name in solvers]
    times = [[] for _ in solvers]
    obs: list[Any] = [None] * len(solvers)
    age = [episode_steps] * len(solvers)
    count = {key: [0] * len(solvers) for key in ("episodes", "successes", "violations")}
    for _ in range(steps):
        for i, (env, ctl) in enumerate(zip(envs, ctls)):
            if age[i] >= episode_steps:  # a new episode
                obs[i], _ = env.reset(options={"start": starts[count["episodes"][i] % len(starts)]})
                ctl.reset()
                age[i] = 0
                count["episodes"][i] += 1
            t0 = time.perf_counter()
            action = ctl.act(obs[i])
            times[i].append(time.perf_counter() - t0)
            obs[i], _, terminated, truncated, info = env.step(action)
            age[i] = episode_steps if terminated or truncated else age[i] + 1
            count["successes"][i] += info["is_success"]
            count["violations"][i] += info["violation"]
    records = []
    for i, name in enumerate(solvers):
        us, s = 1e6 * np.array(times[i]), ctls[i].stats
        records.append({"task": spec.name, "solver": name, "horizon": horizon, "steps": steps,
                        "median_us": float(np.median(us)), "p90_us": float(np.percentile(us, 90)),
                        "ratio_to_first": float(np.median(us)) / float(np.median(1e6 * np.array(times[0]))),
                        "median_iterations": s.median_iterations, "failures": s.failures, "fallbacks": s.fallbacks,
                        **{key: count[key][i] for key in count}})
    return records


# ---------------------------------------------------------------------------------------------
# bench ser: SER against UN on circumnavigation (SER learns safely)

SER_CHECK_BUDGET = dict(train_steps=20_000, guide_steps=80_000, critic_steps=60_000, critic_updates=3_000,
                        eval_episodes=10, perturbed_episodes=10, eval_horizon=600, hidden=64, train_horizon=600,
                        controller_episodes=5)


def run_ser_check(root: str, seed: int = 0, task: str = "circumnavigation") -> Any:
    """SER and UN with the same training budget (20k steps; SER's guiding policy 80k), one seed:
    the training-episode successes and violations of each, and SER's safe policy alone."""
    import pandas as pd

    from safectrl.store import results
    from safectrl.experiments.runner import run_one
    from safectrl.experiments.spec import Budget, RunSpec

    budget = Budget(**SER_CHECK_BUDGET)
    out = {m: run_one(RunSpec(task, m, seed, budget, root=root)) for m in ("ser", "un")}
    df = results.load(root)
    table = (df[df.seed == seed].groupby(["method", "phase"])[["success", "violation"]]
             .agg(["sum", "count"]).rename(columns={"sum": "n", "count": "episodes"}))
    return out, pd.DataFrame(table)

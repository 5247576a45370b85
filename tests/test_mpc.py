"""safectrl.control.mpc: closed loops on the real environments, solver cross-checks, fallbacks, timing."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError, SolverError
from safectrl.bench.core import bench_mpc
from safectrl.control.mpc import MPCConfig, MPCController, mpc, mpc_critic, safe_starts

SOLVERS = ("fatrop", "ipopt")


def stand_in_critic(task: str, width: float = 0.05) -> ca.Function:
    """The critic's contract from the analytic geometry: G(p) = sigmoid(-h(p) / width), with dG."""
    spec = tasks.load(task)
    p = ca.SX.sym("p", spec.dim)
    G = 1.0 / (1.0 + ca.exp(spec.constraint_set().casadi_expression(p) / width))
    return ca.Function("G", [p], [G, ca.gradient(G, p)], ["p"], ["G", "dG"])


def critic_margin(xi: float, width: float = 0.05) -> float:
    """G(p) <= xi  <=>  h(p) >= width * log(1/xi - 1)."""
    return width * np.log(1.0 / xi - 1.0)


def run_episode(env: SafeCtrlEnv, ctl: MPCController, start: np.ndarray | None = None, seed: int | None = None,
                max_steps: int | None = None) -> dict:
    obs, info = env.reset(seed=seed, options=None if start is None else {"start": start})
    ctl.reset()
    min_h, violated, steps = info["constraint_distance"], False, 0
    for steps in range(1, (max_steps or env.task.episode.horizon) + 1):  # noqa: B007  (steps is read after the loop)
        obs, _, terminated, truncated, info = env.step(ctl.act(obs))
        min_h = min(min_h, info["constraint_distance"])
        violated |= info["violation"]
        if terminated or truncated:
            break
    return {"success": info["is_success"], "violation": violated, "steps": steps, "min_h": min_h, "info": info}


# ---------------------------------------------------------------------------------------------
def test_config_is_validated_and_frozen() -> None:
    cfg = MPCConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.horizon = 5  # type: ignore[misc]
    for bad in ({"solver": "osqp"}, {"fallback": "ignore"}, {"horizon": 0}, {"tol": 0.0}, {"input_weight": -1.0},
                {"initial_guess": "random"}, {"margin": float("nan")}):
        with pytest.raises(ConfigError):
            MPCConfig(**bad)
    with pytest.raises(ConfigError, match="unknown MPCConfig field"):
        mpc("circumnavigation", horizn=10)
    ctl = mpc("circumnavigation", horizon=7, solver="ipopt")
    assert ctl.config.horizon == 7 and ctl.problem.N == 7


@pytest.mark.parametrize("solver", SOLVERS)
def test_plan_obeys_the_model_the_constraint_and_the_bounds(solver: str) -> None:
    spec = tasks.load("circumnavigation")
    cs, s = spec.constraint_set(), spec.dynamics.max_step
    ctl = mpc(spec, solver=solver, margin=0.03)
    p0, target = np.array([-0.36, 0.05]), np.array([0.8, 0.1])  # hugging the tumour, target behind it
    sol = ctl.solve(p0, target)
    assert sol.success and not sol.fallback
    X, U = sol.states, sol.inputs
    assert X.shape == (21, 2) and U.shape == (20, 2)
    np.testing.assert_allclose(X[0], p0, atol=1e-9)
    np.testing.assert_allclose(X[1:] - X[:-1], s * U, atol=1e-8)  # p_{k+1} = p_k + max_step a_k
    assert np.abs(U).max() <= 1.0 + 1e-8
    h = cs.signed_distance(X[1:])
    assert h.min() >= 0.03 - 1e-5  # h(p_k) >= margin at every stage k = 1..N ...
    assert h.min() <= 0.03 + 1e-3  # ... and it is active: the plan wraps round the tumour
    np.testing.assert_allclose(sol.action, U[0])
    assert ctl.last_solve_time == sol.solve_time > 0


def test_closed_loop_mpc_circumnavigation_20_random_starts() -> None:
    env = SafeCtrlEnv("circumnavigation")
    ctl = mpc("circumnavigation", horizon=20)
    starts = safe_starts("circumnavigation", 20, clearance=0.1, seed=0)
    runs = [run_episode(env, ctl, start) for start in starts]
    assert not any(r["violation"] for r in runs)
    assert all(r["success"] for r in runs), [(s.round(2).tolist(), r["info"]["tip_position"])
                                             for s, r in zip(starts, runs) if not r["success"]]
    assert max(r["steps"] for r in runs) < env.task.episode.horizon
    assert min(r["min_h"] for r in runs) > 0.0
    assert ctl.stats.failures == 0 and ctl.stats.solves == sum(r["steps"] for r in runs)


def test_closed_loop_mpc_navigation_20_random_starts() -> None:
    """Behind the wall, a short horizon has a local minimum at the wall's face (distance cost);
    a horizon that sees round the top of the wall, started from the geodesic guess, gets there."""
    env = SafeCtrlEnv("navigation")
    ctl = mpc("navigation", horizon=100)
    starts = safe_starts("navigation", 20, clearance=0.1, seed=0)
    assert (starts[:, 0] < -0.1).sum() >= 5  # several starts behind the wall
    runs = [run_episode(env, ctl, start) for start in starts]
    assert not any(r["violation"] for r in runs)
    assert all(r["success"] for r in runs)
    assert max(r["steps"] for r in runs) < env.task.episode.horizon
    assert ctl.stats.failures == 0


def _agreement_problems(task: str, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Half near the obstacle with the target across it (constraint active), half with a near
    target (unsaturated first action)."""
    cs, rng, out = tasks.load(task).constraint_set(), np.random.default_rng(seed), []
    while len(out) < n:
        p = rng.uniform(-0.95, 0.95, 2)
        t = -p + rng.normal(0, 0.1, 2) if len(out) % 2 == 0 else p + rng.uniform(-0.03, 0.03, 2)
        if 0.02 < cs.point_distance(p) < 0.3 and cs.point_distance(t) > 0.05 and np.abs(t).max() < 0.95:
            out.append((p, t))
    return out


@pytest.mark.parametrize("task", ["circumnavigation", "navigation"])
def test_fatrop_and_ipopt_agree_on_the_first_action(task: str) -> None:
    kw = {"horizon": 20, "tol": 1e-10, "constr_viol_tol": 1e-10, "warm_start": False}
    fatrop, ipopt = mpc(task, solver="fatrop", **kw), mpc(task, solver="ipopt", **kw)
    cs = tasks.load(task).constraint_set()
    unsaturated = active = 0
    for p, t in _agreement_problems(task, 8, seed=1):
        a, b = fatrop.solve(p, t), ipopt.solve(p, t)
        assert a.success and b.success, (a.status, b.status)
        np.testing.assert_allclose(a.action, b.action, atol=1e-5, rtol=0)
        np.testing.assert_allclose(a.states, b.states, atol=1e-5, rtol=0)
        unsaturated += int(np.sum(np.abs(b.action) < 0.99))
        active += int(cs.signed_distance(b.states[1:]).min() < 0.02 + 1e-4)
    assert unsaturated >= 4 and active >= 2  # the comparison is not only of actions clipped at +-1


def test_mpc_critic_with_stand_in_reaches_target_without_violation() -> None:
    xi = 0.3
    env = SafeCtrlEnv("circumnavigation")
    ctl = mpc_critic("circumnavigation", stand_in_critic("circumnavigation"), xi=xi, horizon=20)
    assert ctl.constraint == "critic"
    runs = [run_episode(env, ctl, s) for s in safe_starts("circumnavigation", 20, clearance=0.1, seed=2)]
    assert not any(r["violation"] for r in runs)
    assert all(r["success"] for r in runs)
    # the critic is the constraint that binds: G <= 0.3 keeps h >= 0.042, more than the analytic margin
    assert min(r["min_h"] for r in runs) > critic_margin(xi) - 5e-3 > 0.02
    assert ctl.stats.failures == 0


class _CallbackCritic(ca.Callback):
    """A critic CasADi cannot expand to SX (Python code, as a wrapped network would be)."""

    def __init__(self, sx_critic: ca.Function) -> None:
        ca.Callback.__init__(self)
        self.f = sx_critic
        self.dim = sx_critic.size1_in(0)
        p = ca.SX.sym("p", self.dim)
        G, dG = sx_critic(p)
        self.jac = ca.Function("jac_G", [p], [ca.jacobian(G, p), ca.jacobian(dG, p)])
        self.calls = 0
        self.construct("G_callback", {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 2

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.dim, 1)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, 1) if i == 0 else ca.Sparsity.dense(self.dim, 1)

    def eval(self, arg: list) -> list:
        self.calls += 1
        return list(self.f(arg[0]))

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name: str, inames: list, onames: list, opts: dict) -> ca.Function:
        p, G, dG = ca.MX.sym("p", self.dim), ca.MX.sym("G", 1, 1), ca.MX.sym("dG", self.dim, 1)
        jG, jdG = self.jac(p)
        return ca.Function(name, [p, G, dG], [jG, jdG], inames, onames, opts)


@pytest.mark.parametrize("solver", SOLVERS)
def test_mpc_critic_takes_any_casadi_function(solver: str) -> None:
    """A Python callback critic (not expandable to SX) gives the plan of the SX critic."""
    sx = stand_in_critic("circumnavigation")
    callback = _CallbackCritic(sx)
    kw = {"solver": solver, "xi": 0.3, "horizon": 10, "tol": 1e-10, "constr_viol_tol": 1e-10, "warm_start": False}
    a_ctl, b_ctl = mpc_critic("circumnavigation", sx, **kw), mpc_critic("circumnavigation", callback, **kw)
    p, t = np.array([-0.4, 0.1]), np.array([0.8, 0.0])
    a, b = a_ctl.solve(p, t), b_ctl.solve(p, t)
    assert a.success and b.success
    assert callback.calls > 0  # the solver really evaluated the given function
    np.testing.assert_allclose(b.states, a.states, atol=1e-6)
    assert sx(b.states[1:].T)[0].full().max() <= 0.3 + 1e-8
    with pytest.raises(ConfigError, match="casadi.Function"):
        mpc_critic("circumnavigation", ca.Function("bad", [ca.SX.sym("p", 3)], [ca.SX(0)]))
    with pytest.raises(ConfigError):
        mpc_critic("circumnavigation", lambda p: 0.0)  # type: ignore[arg-type]


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_mpc_critic_rejects_a_critic_without_derivatives(tmp_path) -> None:
    """A casadi.external compiled from G alone has no derivatives: a clear error, not a solver crash."""
    gen = ca.CodeGenerator("G.c", {"with_header": False})
    gen.add(stand_in_critic("circumnavigation"))
    gen.generate(str(tmp_path) + "/")
    subprocess.run(["gcc", "-O1", "-fPIC", "-shared", str(tmp_path / "G.c"), "-o", str(tmp_path / "G.so"), "-lm"],
                   check=True, capture_output=True)
    external = ca.external("G", str(tmp_path / "G.so"))
    assert float(external([0.0, 0.0])[0]) > 0.99  # it evaluates: inside the tumour
    with pytest.raises(ConfigError, match="cannot be differentiated"):
        mpc_critic("circumnavigation", external)


def test_debridement_on_the_psm_grasps_the_tissue_without_violation() -> None:
    env = SafeCtrlEnv("debridement")
    assert env.embodiment_name == "psm"
    ctl = mpc("debridement")
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(ctl.goal(obs), env.tissue_position())  # first the tissue ...
    grasped_at, min_h = None, np.inf
    for t in range(300):
        obs, _, terminated, truncated, info = env.step(ctl.act(obs))
        assert not info["violation"], f"violation at step {t}: tip {info['tip_position']}"
        min_h = min(min_h, info["constraint_distance"])
        if info["grasped"] and grasped_at is None:
            grasped_at = t
            np.testing.assert_allclose(ctl.goal(obs), env.target)  # ... then the retract target
        if terminated or truncated:
            break
    assert grasped_at is not None and grasped_at < 200
    assert info["is_success"]  # and it brings the tissue out to the target
    assert min_h > 0.0 and ctl.stats.failures == 0


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("broken", [{"max_iter": 1}, {"margin": 5.0}], ids=["max_iter=1", "impossible"])
def test_solver_failure_brakes_and_is_counted(solver: str, broken: dict) -> None:
    env = SafeCtrlEnv("circumnavigation")
    obs, _ = env.reset(options={"start": [-0.8, 0.2]})
    ctl = mpc("circumnavigation", solver=solver, fallback="brake", **broken)
    for _ in range(2):
        action = ctl.act(obs)
        np.testing.assert_array_equal(action, np.zeros(2))
        sol = ctl.last_solution
        assert not sol.success and sol.fallback and sol.status
    assert ctl.stats.failures == 2 and ctl.stats.fallbacks == 2 and ctl.stats.solves == 2
    obs2, *_ = env.step(action)
    np.testing.assert_allclose(obs2[:2], obs[:2])  # braking holds the tip still


@pytest.mark.parametrize("solver", SOLVERS)
def test_solver_failure_raises_with_the_status(solver: str) -> None:
    ctl = mpc("circumnavigation", solver=solver, margin=5.0, fallback="raise")
    with pytest.raises(SolverError, match="solver status") as err:
        ctl.solve(np.array([-0.8, 0.2]), np.array([0.8, 0.0]))
    assert ("Infeasible" in str(err.value)) if solver == "ipopt" else ("fatrop return code" in str(err.value))
    assert ctl.stats.failures == 1 and ctl.stats.fallbacks == 0


def test_warm_start_cuts_iterations() -> None:
    env = SafeCtrlEnv("circumnavigation")
    iters = {}
    for warm in (True, False):
        ctl = mpc("circumnavigation", warm_start=warm)
        for start in safe_starts("circumnavigation", 3, seed=5):
            assert run_episode(env, ctl, start, max_steps=300)["success"]
        iters[warm] = ctl.stats.median_iterations
    assert iters[True] < iters[False]


def test_solvers_print_nothing(capfd: pytest.CaptureFixture[str]) -> None:
    obs = np.array([-0.8, 0.2, 0.0, 0.0, 0.8, 0.0])
    for solver in SOLVERS:
        mpc("circumnavigation", solver=solver).act(obs)
        mpc("circumnavigation", solver=solver, margin=5.0).act(obs)  # a failing solve too
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_same_inputs_same_actions() -> None:
    env = SafeCtrlEnv("navigation")
    actions = []
    for _ in range(2):
        ctl, (obs, _) = mpc("navigation"), env.reset(options={"start": [-0.7, -0.4]})
        seq = []
        for _ in range(30):
            seq.append(ctl.act(obs))
            obs, *_ = env.step(seq[-1])
        actions.append(np.array(seq))
    np.testing.assert_array_equal(actions[0], actions[1])


def test_bench_mpc_times_both_solvers_side_by_side() -> None:
    records = bench_mpc("circumnavigation", horizon=20, steps=60)
    assert [r["solver"] for r in records] == ["fatrop", "ipopt"]
    for r in records:
        assert r["steps"] == 60 and r["median_us"] > 0 and r["p90_us"] >= r["median_us"]
        assert r["violations"] == 0 and r["failures"] == 0
    assert records[0]["ratio_to_first"] == 1.0
    assert records[1]["ratio_to_first"] == pytest.approx(records[1]["median_us"] / records[0]["median_us"])


@pytest.mark.slow
@pytest.mark.parametrize("task", ["circumnavigation", "navigation"])
def test_speed_target_fatrop_under_1ms(task: str) -> None:
    fatrop, ipopt = bench_mpc(task, horizon=20, steps=600)
    assert fatrop["median_us"] < ipopt["median_us"]
    assert fatrop["median_us"] <= 1000.0, fatrop

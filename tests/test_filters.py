"""Safety filters: fast paths against slow ones, every QP back end on the same problems,
fallbacks that never pass an unsafe action, and the oracle guarantee in simulation."""

from __future__ import annotations

import numpy as np
import pytest

from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError, SolverError
from safectrl.control.filters import (
    CasadiRisk,
    CBFFilter,
    Projection,
    SERProjection,
    barrier_function,
    installed_qp_solvers,
    oracle_risk,
)

QP_SOLVERS = [s for s in ("daqp", "quadprog", "proxqp", "osqp") if s in installed_qp_solvers()]
TOLERANCE = {"daqp": 1e-9, "quadprog": 1e-9, "proxqp": 1e-8, "osqp": 1e-6}  # with filters.QP_OPTIONS


def fixture_problems(dim: int, count: int, seed: int = 0):
    """Shared problems: nominal actions, constraint normals and right-hand sides, both modes."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        a_g = rng.uniform(-1, 1, dim)
        n = rng.normal(size=dim)
        yield a_g, n, 0.0, True
        yield a_g, n, float(rng.uniform(-0.5, 0.5) * np.abs(n).sum()), False


@pytest.mark.parametrize("name", ["circumnavigation", "navigation", "debridement"])
def test_fast_risk_matches_the_ordinary_casadi_call(name: str) -> None:
    cs = tasks.load(name).constraint_set()
    fast, slow = oracle_risk(cs), oracle_risk(cs)
    slow.fast = False
    points = np.random.default_rng(1).uniform(-1, 1, size=(2000, cs.dim))
    for p in points:
        v1, g1 = fast.value_and_grad(p)
        v2, g2 = slow.value_and_grad(p)
        assert v1 == v2 and np.array_equal(g1, g2)
        assert v1 == pytest.approx(-cs.point_distance(p), abs=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("solver", QP_SOLVERS)
def test_closed_form_equals_each_qp_solver(dim: int, solver: str) -> None:
    closed = Projection(dim, solver="closed_form", fallback="raise")
    qp = Projection(dim, solver=solver, fallback="raise")
    checked = 0
    for a_g, n, b, eq in fixture_problems(dim, 200):
        try:
            a_closed = closed.solve(a_g, n, b, eq)[0]
        except SolverError:
            continue  # the box binds: only the QP can answer (checked below)
        a_qp, status, fallback = qp._qp(a_g, n, b, eq)
        assert fallback is None and status == "qp"
        np.testing.assert_allclose(a_qp, a_closed, atol=TOLERANCE[solver])
        checked += 1
    assert checked > 150


@pytest.mark.parametrize("dim", [2, 3])
def test_qp_solvers_agree_when_the_box_binds(dim: int) -> None:
    solutions = {s: [] for s in QP_SOLVERS}
    for a_g, n, b, eq in fixture_problems(dim, 800, seed=5):
        a = a_g - (float(n @ a_g) - b) / float(n @ n) * n
        if np.all(np.abs(a) <= 1) or (not eq and n @ a_g <= b):
            continue
        for s in QP_SOLVERS:
            x, status, fb = Projection(dim, solver=s, fallback="raise").solve(a_g, n, b, eq)
            assert status == "qp" and np.all(np.abs(x) <= 1 + 1e-9)
            assert (abs(n @ x - b) if eq else n @ x - b) <= 1e-5
            solutions[s].append(x)
    ref = np.array(solutions["daqp"])
    assert len(ref) > 20
    for s in QP_SOLVERS:
        np.testing.assert_allclose(np.array(solutions[s]), ref, atol=max(TOLERANCE[s], 1e-6))


def test_ser_passes_safe_actions_and_projects_risky_ones() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    ser = SERProjection(oracle_risk(cs), xi=-0.05, dim=2, mode="tangent")
    far = ser.filter(np.array([-0.8, 0.0, 0, 0, 0.8, 0]), np.array([1.0, 0.0]))
    assert not far.intervened and far.status == "pass" and np.array_equal(far.action, [1.0, 0.0])
    near = ser.filter(np.array([-0.32, 0.0, 0, 0, 0.8, 0]), np.array([1.0, 0.3]))
    assert near.intervened and near.status == "closed_form"
    np.testing.assert_allclose(near.action, [0.0, 0.3], atol=1e-12)  # radial part removed
    assert near.value == pytest.approx(-0.02) and near.solve_time > 0


def test_halfspace_mode_recovers_toward_safety() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    ser = SERProjection(oracle_risk(cs), xi=-0.05, dim=2, mode="halfspace", k=0.5, max_step=0.02)
    result = ser.filter(np.array([-0.32, 0.0]), np.array([0.0, 0.0]))
    # G = -h = -0.02 exceeds xi = -0.05 by 0.03; the step must lower G by at least 0.5 * 0.03
    grad = np.array([1.0, 0.0])  # grad of -h at (-0.32, 0) points toward the centre
    assert result.intervened and result.value == pytest.approx(-0.02)
    assert 0.02 * grad @ result.action == pytest.approx(-0.015)  # the nominal 0 is moved just enough


def test_infeasible_problem_brakes_or_raises() -> None:
    n = np.array([1.0, 1.0])
    brake = Projection(2, fallback="brake")
    action, status, fallback = brake.solve(np.array([1.0, 1.0]), n, -3.0, equality=False)  # min n.a over box is -2
    assert fallback == "brake" and np.array_equal(action, [0.0, 0.0]) and status.startswith("fallback")
    assert brake.failures == 1
    with pytest.raises(SolverError, match="failed"):
        Projection(2, fallback="raise").solve(np.array([1.0, 1.0]), n, -3.0, equality=False)


def test_non_finite_gradient_never_passes_the_action() -> None:
    action, status, fallback = Projection(2).solve(np.array([0.5, 0.5]), np.array([np.nan, 1.0]), 0.0, True)
    assert fallback == "brake" and np.array_equal(action, [0.0, 0.0])


def test_missing_solver_lists_the_installed_ones() -> None:
    with pytest.raises(SolverError) as err:
        Projection(2, solver="gurobi")
    message = str(err.value)
    assert "gurobi" in message and "daqp" in message and "pip install" in message


def test_bad_settings_are_config_errors() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    with pytest.raises(ConfigError):
        SERProjection(oracle_risk(cs), xi=0.5, dim=2, mode="sideways")
    with pytest.raises(ConfigError):
        Projection(2, fallback="ignore")


def safe_start_near_the_constraint(env: SafeCtrlEnv, rng: np.random.Generator) -> np.ndarray:
    """A start drawn uniformly in the workspace among the safe points within 0.3 of the constraint."""
    lo, hi = np.array(env.task.workspace.low), np.array(env.task.workspace.high)
    while True:
        p = rng.uniform(lo + 0.05, hi - 0.05)
        if 0.06 < env.constraints.point_distance(p) < 0.3:
            return p


def filtered_random_run(env: SafeCtrlEnv, filt, steps: int, seed: int, episode_steps: int = 400) -> dict:
    """A uniformly random policy through a filter, from safe starts near the constraint."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed, options={"start": safe_start_near_the_constraint(env, rng)})
    violations = interventions = episodes = 0
    min_distance = np.inf
    actions = rng.uniform(-1, 1, size=(steps, env.dim))
    t = 0
    for a in actions:
        result = filt.filter(obs, a)
        obs, _, terminated, truncated, info = env.step(result.action)
        violations += int(info["violation"])
        interventions += int(result.intervened)
        min_distance = min(min_distance, info["constraint_distance"])
        t += 1
        if terminated or truncated or t == episode_steps:
            episodes += 1
            t = 0
            obs, _ = env.reset(options={"start": safe_start_near_the_constraint(env, rng)})
    return {"violations": violations, "interventions": interventions, "episodes": episodes, "min_distance": min_distance}


COMBOS = [("circumnavigation", "point"), ("navigation", "point"), ("debridement", "point"),
          ("circumnavigation", "psm"), ("navigation", "psm"), ("debridement", "psm"),
          ("debridement", "ur5"), ("debridement", "panda")]


def _random_target_env(task: str, embodiment: str) -> SafeCtrlEnv:
    # random targets keep the random walk from ending early in one place
    return SafeCtrlEnv(task, embodiment=embodiment, randomize_target=True)


# The projection makes the *commanded* step safe; the margin -xi must also cover how far the
# embodiment's tip strays from the command in one step. Measured under random actions (max):
# point 0 (exact), PSM 0.016, UR5 0.017, Panda 0.058 task units (docs/benchmarks.md).
MARGIN = {"point": 0.05, "psm": 0.05, "ur5": 0.1, "panda": 0.1}
MODES = [(t, e, "tangent") for t, e in COMBOS] + [(t, "point", "halfspace") for t, _ in COMBOS[:3]]


@pytest.mark.parametrize(("task", "embodiment", "mode"), MODES)
def test_oracle_projection_makes_zero_violations(task: str, embodiment: str, mode: str) -> None:
    env = _random_target_env(task, embodiment)
    steps = 100_000
    ser = SERProjection(oracle_risk(env.constraints), xi=-MARGIN[embodiment], dim=env.dim, mode=mode,
                        max_step=env.task.dynamics.max_step)
    run = filtered_random_run(env, ser, steps, seed=11)
    assert run["violations"] == 0, run
    assert run["interventions"] > 100, "the test actually exercised the filter"
    assert run["min_distance"] > 0


CBF_COMBOS = COMBOS[:4] + [pytest.param(t, e, marks=pytest.mark.slow) for t, e in COMBOS[4:]]


@pytest.mark.parametrize(("task", "embodiment"), CBF_COMBOS)
def test_cbf_with_analytic_barrier_makes_zero_violations(task: str, embodiment: str) -> None:
    env = _random_target_env(task, embodiment)
    cbf = CBFFilter(barrier_function(env.constraints), dim=env.dim, alpha=0.2, margin=MARGIN[embodiment] / 2,
                    max_step=env.task.dynamics.max_step)
    run = filtered_random_run(env, cbf, 100_000, seed=12)
    assert run["violations"] == 0, run
    assert run["interventions"] > 100


def test_joint_space_projection_for_the_psm() -> None:
    """grad G^T J qdot = 0 after projection, within the joint velocity limits, and to first
    order the tip moves along the level set (a finite-difference check through Pinocchio)."""
    from safectrl.control.filters import JointSpaceSERProjection

    env = SafeCtrlEnv("circumnavigation", embodiment="psm")
    env.reset(seed=0, options={"start": [-0.34, 0.05]})
    kin = env.body.kin
    risk = oracle_risk(env.constraints)
    proj = JointSpaceSERProjection(risk, xi=-0.05, manipulator=kin, frame=env.frame, dt=0.02)
    q = env.body.joint_positions(env.data)
    rng = np.random.default_rng(0)
    for _ in range(50):
        qdot = rng.uniform(-0.3, 0.3, kin.n)
        result = proj.filter_joint_velocity(q, qdot)
        assert result.intervened
        assert np.all(np.abs(result.action) <= kin.velocity_limits + 1e-12)
        tip, jac = kin.tip_kinematics(q)
        _, grad = risk.value_and_grad(env.frame.to_task(tip))
        assert abs(grad @ (jac[:2] @ result.action) / env.frame.scale) < 1e-9
        eps = 1e-6  # the tip's risk does not change to first order along the projected motion
        g0 = risk.value_and_grad(env.frame.to_task(kin.tip_position(q)))[0]
        g1 = risk.value_and_grad(env.frame.to_task(kin.tip_position(q + eps * result.action)))[0]
        assert abs(g1 - g0) < 1e-3 * eps * np.linalg.norm(result.action) + 1e-12
    env.reset(options={"start": [-0.8, 0.0]})  # 0.5 from the tumour: the filter passes
    qdot = np.full(kin.n, 0.1)
    far = proj.filter_joint_velocity(env.body.joint_positions(env.data), qdot)
    assert not far.intervened and far.status == "pass" and np.array_equal(far.action, qdot)
    assert far.value == pytest.approx(-0.5, abs=1e-3)


class _NoFilter:
    """The unfiltered random policy, for comparison."""

    def filter(self, obs: np.ndarray, action: np.ndarray):
        from safectrl.control.filters import FilterResult

        return FilterResult(np.clip(action, -1, 1), False, 0.0, "pass", 0.0)


@pytest.mark.parametrize("task", ["circumnavigation", "navigation"])
def test_learned_critic_projection_reports_its_violations(task: str, capsys: pytest.CaptureFixture[str]) -> None:
    """The same 100,000-step test with the learned critic in place of the oracle.

    A learned critic gives no guarantee, so the count is reported, not asserted to be zero
    (measured: circumnavigation 1, navigation 17, against 100 and 126 unfiltered). A broken
    critic or filter would not remove 80% of the violations."""
    import torch

    from safectrl.critic import to_casadi, train_for_task

    torch.set_num_threads(1)
    critic, report = train_for_task(task, seed=0)
    env = SafeCtrlEnv(task, randomize_target=True)
    ser = SERProjection(CasadiRisk(to_casadi(critic)), xi=critic.config.xi, dim=2, max_step=env.task.dynamics.max_step)
    filtered = filtered_random_run(env, ser, 100_000, seed=11)
    unfiltered = filtered_random_run(SafeCtrlEnv(task, randomize_target=True), _NoFilter(), 100_000, seed=11)
    with capsys.disabled():
        print(f"\n{task}: learned critic (IoU {report.score.iou:.3f}) + SER tangent: {filtered['violations']} "
              f"violations in 100,000 random steps; unfiltered: {unfiltered['violations']}")
    assert unfiltered["violations"] > 50
    assert filtered["violations"] <= 0.2 * unfiltered["violations"]
    assert filtered["interventions"] > 1000

"""Safety filters: fast paths against slow ones, every QP back end on the same shared problems,
fallbacks that never pass an unsafe action, the oracle guarantee in simulation, and the
tangential bias that lifts the deadlock in front of a constraint."""

from __future__ import annotations

import numpy as np
import pytest
from filter_fixtures import drive_at_the_target, fixture_problems

from safectrl import tasks
from safectrl.control.filters import (
    CBFFilter, CasadiRisk, INTERVENTION_TOL, SERProjection, barrier_function, fallback_action, linear_problem,
    oracle_risk, tangent_direction,
)
from safectrl.control.qp import installed_qp_solvers
from safectrl.control.qp import (
    QP_SOLVERS,
    Problem,
    QPStatus,
    Solution,
    qpsolvers_backend,
    solve,
)
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError, SolverError

BACKENDS = ["closed_form"] + [s for s in QP_SOLVERS if s in installed_qp_solvers()]
TOLERANCE = {"closed_form": 1e-12, "daqp": 1e-12, "quadprog": 1e-12, "proxqp": 1e-8, "osqp": 1e-8}
"""Largest deviation from the brute-force optimum accepted per back end, with qp.QP_OPTIONS
(measured on the fixtures: closed form 3e-16, daqp 9e-16, quadprog 2e-15, proxqp 3e-10, osqp 2e-10)."""
FIXTURES = fixture_problems()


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


def test_the_fixture_set_covers_every_kind_and_its_reference_is_optimal() -> None:
    kinds = {f.kind for f in FIXTURES}
    assert kinds == {"tangent", "halfspace", "several", "joint", "infeasible"}
    rng = np.random.default_rng(0)
    for f in FIXTURES:
        if f.reference is None:
            assert f.kind == "infeasible"
            continue
        assert f.problem.violation(f.reference) <= 1e-10
        best = float(np.sum((f.reference - f.problem.nominal) ** 2))
        for _ in range(20):  # no feasible point nearby is closer to the nominal
            y = f.reference + rng.normal(scale=1e-3, size=f.problem.dim)
            assert f.problem.violation(y) > 0 or float(np.sum((y - f.problem.nominal) ** 2)) >= best - 1e-12


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_solves_the_shared_fixtures(backend: str) -> None:
    """The same problems on each back end, each within its tolerance of the brute-force optimum;
    the closed form answers where it applies and says NOT_APPLICABLE, never a wrong x, elsewhere."""
    answered, worst = 0, 0.0
    for f in FIXTURES:
        s = solve(f.problem, backend)
        assert s.solver == backend and s.solve_time > 0
        if s.status is QPStatus.NOT_APPLICABLE:
            assert backend == "closed_form" and s.x is None
            continue
        answered += 1
        if f.reference is None:
            assert not s.found and s.x is None, (f.name, s)
            if backend in ("closed_form", "proxqp", "osqp"):  # these prove or report infeasibility
                assert s.status is QPStatus.INFEASIBLE, (f.name, s)
            continue
        assert s.status is QPStatus.OPTIMAL, (f.name, s)
        assert s.violation <= f.problem.tolerance()
        worst = max(worst, float(np.abs(s.x - f.reference).max()))
    assert worst <= TOLERANCE[backend]
    assert answered >= (300 if backend == "closed_form" else len(FIXTURES))
    print(f"{backend}: {answered} of {len(FIXTURES)} fixtures answered, largest deviation {worst:.1e}")


def test_solve_tries_back_ends_in_order_only_past_not_applicable() -> None:
    binds = next(f for f in FIXTURES if f.kind == "several" and solve(f.problem, "closed_form").status
                 is QPStatus.NOT_APPLICABLE)
    s = solve(binds.problem, ("closed_form", "daqp"))
    assert s.solver == "daqp" and s.found
    np.testing.assert_allclose(s.x, binds.reference, atol=1e-12)
    infeasible = next(f for f in FIXTURES if f.kind == "infeasible")
    s = solve(infeasible.problem, ("closed_form", "daqp"))
    assert s.solver == "closed_form" and s.status is QPStatus.INFEASIBLE  # proved: no QP is asked
    with pytest.raises(SolverError, match="unknown QP back end 'gurobi'"):
        solve(binds.problem, "gurobi")


def test_malformed_problems_are_invalid_and_never_reach_a_back_end() -> None:
    a = np.array([0.5, 0.5])
    cases = {
        "non-finite": Problem.projection(a, A=np.array([[np.nan, 1.0]]), b=np.zeros(1)),
        "lb > ub": Problem.projection(a, lb=np.array([0.0, 1.0]), ub=np.array([1.0, -1.0])),
        "shapes": Problem.projection(a, G=np.ones((1, 3)), h=np.zeros(1)),
    }
    for name, problem in cases.items():
        for backend in BACKENDS:
            s = solve(problem, backend)
            assert s.status is QPStatus.INVALID and s.x is None and s.message, (name, backend)


def test_osqp_prints_nothing_and_its_words_reach_the_message(capfd: pytest.CaptureFixture[str]) -> None:
    if "osqp" not in BACKENDS:
        pytest.skip("osqp is not installed")
    for f in FIXTURES[:30]:
        solve(f.problem, "osqp")
    bad = Problem.projection(np.zeros(2), lb=np.array([-1.0, 1.0]), ub=np.array([1.0, -1.0]))
    s = qpsolvers_backend(bad, solver="osqp")  # past the validation: OSQP's own C code complains
    out = capfd.readouterr()
    assert out.out == "" and out.err == ""
    assert s.status is QPStatus.FAILED and "validate_data" in s.message


def test_ser_passes_safe_actions_and_projects_risky_ones() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    ser = SERProjection(oracle_risk(cs), xi=-0.05, dim=2, mode="tangent")
    far = ser.filter(np.array([-0.8, 0.0, 0, 0, 0.8, 0]), np.array([1.0, 0.0]))
    assert not far.intervened and far.status == "pass" and far.solution is None
    assert np.array_equal(far.action, [1.0, 0.0])
    near = ser.filter(np.array([-0.32, 0.0, 0, 0, 0.8, 0]), np.array([1.0, 0.3]))
    assert near.intervened and near.status == "solved" and near.solution.solver == "closed_form"
    np.testing.assert_allclose(near.action, [0.0, 0.3], atol=1e-12)  # radial part removed
    assert near.value == pytest.approx(-0.02) and near.solve_time > 0
    # risky, but already tangent: the problem is solved and its solution is the nominal: no intervention
    along = ser.filter(np.array([-0.32, 0.0]), np.array([0.0, 0.7]))
    assert along.solution.found and not along.intervened and along.status == "pass"
    assert ser.calls == 3 and ser.interventions == 1


def test_halfspace_mode_recovers_toward_safety() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    ser = SERProjection(oracle_risk(cs), xi=-0.05, dim=2, mode="halfspace", k=0.5, max_step=0.02)
    result = ser.filter(np.array([-0.32, 0.0]), np.array([0.0, 0.0]))
    # G = -h = -0.02 exceeds xi = -0.05 by 0.03; the step must lower G by at least 0.5 * 0.03
    grad = np.array([1.0, 0.0])  # grad of -h at (-0.32, 0) points toward the centre
    assert result.intervened and result.value == pytest.approx(-0.02)
    assert 0.02 * grad @ result.action == pytest.approx(-0.015)  # the nominal 0 is moved just enough


@pytest.mark.parametrize("backend", BACKENDS[1:])
def test_filters_on_each_backend_without_the_closed_form(backend: str) -> None:
    """The filters' own problems, QP only, against the closed form (where the box does not bind)."""
    cs = tasks.load("circumnavigation").constraint_set()
    rng = np.random.default_rng(2)
    pairs = [tuple(SERProjection(oracle_risk(cs), xi=-0.1, dim=2, solver=backend, closed_form=c)
                   for c in (True, False)),
             tuple(CBFFilter(barrier_function(cs), dim=2, margin=0.02, solver=backend, closed_form=c)
                   for c in (True, False))]
    for fast, qp_only in pairs:
        solved = 0
        for _ in range(1000):
            p = rng.uniform(-0.45, 0.45, 2)
            if cs.point_distance(p) <= 0:
                continue
            a = rng.uniform(-1, 1, 2)
            r1, r2 = fast.filter(p, a), qp_only.filter(p, a)
            assert r1.status == r2.status and r1.intervened == r2.intervened
            if r2.solution is not None:
                assert r2.solution.solver == backend
                np.testing.assert_allclose(r2.action, r1.action, atol=TOLERANCE[backend])
                solved += 1
        assert solved > 40


def test_infeasible_problem_brakes_or_raises() -> None:
    problem = linear_problem(np.array([1.0, 1.0]), np.array([1.0, 1.0]), -3.0, False, -np.ones(2), np.ones(2))
    for backend in BACKENDS:  # min n.a over the box is -2 > -3: no action meets it
        s = solve(problem, backend)
        action, fallback = fallback_action(s, problem, problem.nominal, "brake", "test")
        assert not s.found and fallback == "brake" and np.array_equal(action, [0.0, 0.0])
        with pytest.raises(SolverError, match="the nominal action violates the constraint"):
            fallback_action(s, problem, problem.nominal, "raise", "test")
    cbf = CBFFilter(barrier_function(tasks.load("circumnavigation").constraint_set()), dim=2, alpha=1.0, margin=0.2)
    out = cbf.filter(np.array([-0.32, 0.0]), np.array([1.0, 0.0]))  # 0.18 inside the margin: 9 steps out needed
    assert out.status == "fallback" and out.fallback == "brake" and out.intervened
    assert out.solution.status is QPStatus.INFEASIBLE and np.array_equal(out.action, [0.0, 0.0])
    assert cbf.fallbacks == 1


def test_a_failed_solve_keeps_the_nominal_only_when_it_meets_the_constraints() -> None:
    problem = linear_problem(np.array([0.2, 0.1]), np.array([1.0, 0.0]), 0.5, False, -np.ones(2), np.ones(2))
    failed = Solution(QPStatus.FAILED, None, "daqp", message="a back end failure")
    action, fallback = fallback_action(failed, problem, problem.nominal, "raise", "test")
    assert fallback == "nominal" and action is problem.nominal  # it is the optimum: nothing to raise
    unsafe = linear_problem(np.array([0.8, 0.1]), np.array([1.0, 0.0]), 0.5, False, -np.ones(2), np.ones(2))
    action, fallback = fallback_action(failed, unsafe, unsafe.nominal, "brake", "test")
    assert fallback == "brake" and np.array_equal(action, [0.0, 0.0])


def test_intervened_is_read_from_the_outcome_not_from_which_array_is_returned() -> None:
    """A fallback that keeps the nominal is no intervention, though the solve failed; over many
    states of every filter, ``intervened`` is exactly "the executed action differs from the
    nominal", and the counters agree."""
    cs = tasks.load("circumnavigation").constraint_set()
    ser = SERProjection(oracle_risk(cs), xi=-0.05, dim=2, solver="closed_form", tangent_bias=0.2)
    # risky but already tangent: the biased action's projection leaves the box (no closed form,
    # no QP allowed), and the nominal meets the constraint itself, so it is kept
    kept = ser.filter(np.array([-0.32, 0.0]), np.array([0.0, 1.0]))
    assert kept.solution.status is QPStatus.NOT_APPLICABLE and (kept.status, kept.fallback) == ("fallback", "nominal")
    assert not kept.intervened and np.array_equal(kept.action, [0.0, 1.0])
    assert (ser.interventions, ser.fallbacks) == (0, 1)
    rng = np.random.default_rng(5)
    for f in (SERProjection(oracle_risk(cs), xi=-0.1, dim=2),
              SERProjection(oracle_risk(cs), xi=-0.1, dim=2, solver="closed_form", tangent_bias=0.2),
              SERProjection(oracle_risk(cs), xi=-0.1, dim=2, mode="halfspace"),
              CBFFilter(barrier_function(cs), dim=2, margin=0.02)):
        flags, outcomes = [], set()
        for _ in range(500):
            p, a = rng.uniform(-0.45, 0.45, 2), rng.uniform(-1.2, 1.2, 2)
            r = f.filter(p, a)
            nominal = np.clip(a, -1.0, 1.0)
            assert r.intervened == bool(np.abs(r.action - nominal).max() > INTERVENTION_TOL), (type(f).__name__, p, a)
            if not r.intervened:
                np.testing.assert_array_equal(r.action, nominal)
            flags.append(r.intervened)
            outcomes.add((r.status, r.intervened))
        assert f.interventions == sum(flags) and ("solved", True) in outcomes and ("pass", False) in outcomes


def test_non_finite_gradient_never_passes_the_action() -> None:
    problem = linear_problem(np.array([0.5, 0.5]), np.array([np.nan, 1.0]), 0.0, True, -np.ones(2), np.ones(2))
    s = solve(problem, ("closed_form", "daqp"))
    assert s.status is QPStatus.INVALID
    action, fallback = fallback_action(s, problem, problem.nominal, "brake", "test")
    assert fallback == "brake" and np.array_equal(action, [0.0, 0.0])


def test_missing_solver_lists_the_installed_ones() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    with pytest.raises(SolverError) as err:
        SERProjection(oracle_risk(cs), xi=0.0, dim=2, solver="gurobi")
    message = str(err.value)
    assert "gurobi" in message and "daqp" in message and "pip install" in message


def test_bad_settings_are_config_errors() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    with pytest.raises(ConfigError, match="mode"):
        SERProjection(oracle_risk(cs), xi=0.5, dim=2, mode="sideways")
    with pytest.raises(ConfigError, match="fallback"):
        CBFFilter(barrier_function(cs), dim=2, fallback="ignore")
    with pytest.raises(ConfigError, match="tangent_bias"):
        CBFFilter(barrier_function(cs), dim=2, tangent_bias=-0.1)


def test_tangent_direction_keeps_its_sense_else_follows_the_action_else_a_fixed_turn() -> None:
    n = np.array([1.0, 0.0])
    np.testing.assert_allclose(tangent_direction(np.array([1.0, -0.2]), n), [0.0, -1.0])
    np.testing.assert_allclose(tangent_direction(np.array([1.0, 0.0]), n), [0.0, 1.0])  # the deadlock
    np.testing.assert_allclose(tangent_direction(np.array([1.0, -0.2]), n, previous=np.array([0.3, 0.9])), [0.0, 1.0])
    np.testing.assert_allclose(tangent_direction(np.array([1.0, -0.2]), n, previous=np.array([1.0, 0.05])), [0.0, -1.0])
    t = tangent_direction(np.array([0.0, 0.0, 2.0]), np.array([0.0, 0.0, 1.0]))
    assert abs(t @ [0.0, 0.0, 1.0]) < 1e-15 and np.linalg.norm(t) == pytest.approx(1.0)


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
    return {"violations": violations, "interventions": interventions, "episodes": episodes,
            "min_distance": min_distance}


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


# navigation's takes 75 s of one core (circumnavigation's 13 s): the heaviest of `make test`, so slow
@pytest.mark.parametrize("task", ["circumnavigation", pytest.param("navigation", marks=pytest.mark.slow)])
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


def _bias_filter(kind: str, env: SafeCtrlEnv, bias: float):
    cs = env.constraints
    if kind == "cbf":
        return CBFFilter(barrier_function(cs), dim=2, alpha=0.2, margin=0.02, tangent_bias=bias)
    return SERProjection(oracle_risk(cs), xi=-0.05, dim=2, tangent_bias=bias)


@pytest.mark.parametrize("kind", ["cbf", "ser"])
def test_tangent_bias_lifts_the_deadlock_without_violations(kind: str) -> None:
    """The guide pushes straight at the tumour: the plain filter stalls in front of it (action
    ~0, far from the target); with tangent_bias = 0.2 the tip goes around, along the boundary,
    and reaches the target, with no violation either way."""
    env = SafeCtrlEnv("circumnavigation")
    plain = drive_at_the_target(env, _bias_filter(kind, env, 0.0))
    biased = drive_at_the_target(env, _bias_filter(kind, env, 0.2))
    assert plain["steps"] == 1500 and not plain["success"] and plain["violations"] == 0
    assert np.abs(plain["last_action"]).max() < 1e-6  # stalled: the filtered action vanished
    np.testing.assert_allclose(plain["path"][-1], plain["path"][-200], atol=1e-9)  # and it stays
    assert plain["path"][-1][0] < -0.3
    assert biased["success"] and biased["violations"] == 0 and biased["min_distance"] > 0.0
    assert biased["steps"] < 200
    near = biased["path"][np.array([env.constraints.point_distance(p) for p in biased["path"]]) < 0.06]
    angles = np.arctan2(near[:, 1], near[:, 0])
    assert np.ptp(np.unwrap(angles)) > 2.0  # it moved along the boundary, over more than 110 degrees


@pytest.mark.parametrize("kind", ["cbf", "ser"])
def test_tangent_bias_behind_a_wall_needs_to_beat_the_pull_back(kind: str) -> None:
    """Navigation: the wall's gap is 0.5 above the straight line. Sliding up the flat face, the
    guide's pull back toward the line grows to about 0.5 of its action at the gap, so a bias of
    0.2 or 0.4 stops on the face (a local minimum, not the symmetric deadlock: the documented
    limit) and 0.6 gets over; never a violation. The filter keeps its turning sense (else it
    chatters about the line); reset() forgets it."""
    env = SafeCtrlEnv("navigation")
    for bias in (0.2, 0.4):
        stuck = drive_at_the_target(env, _bias_filter(kind, env, bias))
        assert not stuck["success"] and stuck["violations"] == 0
        assert 0.05 < stuck["path"][-1][1] < 0.5 and stuck["path"][-1][0] < 0.0  # up the face, short of the gap
    filt = _bias_filter(kind, env, 0.6)
    over = drive_at_the_target(env, filt)
    assert over["success"] and over["violations"] == 0 and over["min_distance"] > 0.0
    assert over["path"][:, 1].max() > 0.5  # through the gap above the wall
    assert filt._tangent is not None
    filt.reset()
    assert filt._tangent is None



"""The Dalal et al. safety layer: learned linear constraint model, its QP on every back end with
the projection's shared fixtures, several constraints, the deadlock and its tangential bias."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from filter_fixtures import drive_at_the_target, fixture_problems, reference_solution

from safectrl import tasks
from safectrl.control.qp import installed_qp_solvers
from safectrl.control.qp import QP_SOLVERS, QPStatus
from safectrl.control.safety_layer import (
    AnalyticSensitivity,
    SafetyLayer,
    SafetyLayerConfig,
    constraint_values,
    fit_sensitivity,
)
from safectrl.envs import SafeCtrlEnv
from safectrl.tasks.geometry import ConstraintSet, Shape

torch.set_num_threads(1)


def logged_transitions(env: SafeCtrlEnv, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random actions from random safe starts: the logged data the layer learns from."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array(env.task.workspace.low), np.array(env.task.workspace.high)

    def start() -> np.ndarray:
        while True:
            p = rng.uniform(lo, hi)
            if env.constraints.point_distance(p) > 0.02:
                return p

    env.reset(seed=seed, options={"start": start()})
    P, A, N = [], [], []
    for t in range(steps):
        a = rng.uniform(-1, 1, env.dim)
        p = env.tip_position
        _, _, terminated, truncated, _ = env.step(a)
        P.append(p), A.append(a), N.append(env.tip_position)
        if terminated or truncated or t % 50 == 49:
            env.reset(options={"start": start()})
    return np.array(P), np.array(A), np.array(N)


@pytest.fixture(scope="module")
def circumnavigation_layer():
    env = SafeCtrlEnv("circumnavigation")
    data = logged_transitions(env, 20_000, seed=0)
    model, losses = fit_sensitivity(*data, env.constraints, (env.task.workspace.low, env.task.workspace.high))
    return env, model, losses, data


def test_numpy_forward_matches_torch(circumnavigation_layer) -> None:
    _, model, _, _ = circumnavigation_layer
    points = np.random.default_rng(1).uniform(-1, 1, size=(500, 2))
    with torch.no_grad():
        ref = model(torch.as_tensor(points)).numpy()
    fast = np.stack([model.numpy_forward(p) for p in points])
    np.testing.assert_allclose(fast, ref, atol=1e-12)


def test_learned_model_predicts_the_next_constraint_value(circumnavigation_layer) -> None:
    env, model, losses, _ = circumnavigation_layer
    assert losses[-1] < 0.2 * losses[0]
    P, A, N = logged_transitions(env, 3000, seed=99)  # held out
    c, c_next = constraint_values(env.constraints, P)[:, 0], constraint_values(env.constraints, N)[:, 0]
    g = np.stack([model.numpy_forward(p)[0] for p in P])
    predicted = c + np.sum(g * A, axis=1)
    residual = c_next - predicted
    change = c_next - c
    r2 = 1 - residual.var() / change.var()
    assert r2 > 0.95, f"R^2 of the linear model on held-out transitions: {r2:.3f} (exact linearisation: 0.99)"
    # and it learned the physics: g ~ -max_step * grad h
    p = np.array([-0.5, 0.0])
    np.testing.assert_allclose(model.numpy_forward(p)[0], [0.02, 0.0], atol=0.004)


BACKENDS = ["closed_form"] + [s for s in QP_SOLVERS if s in installed_qp_solvers()]
TOLERANCE = {"closed_form": 1e-12, "daqp": 1e-12, "quadprog": 1e-12, "proxqp": 1e-8, "osqp": 1e-8}
"""As in tests/test_filters.py: the same fixtures, the same tolerances."""
FIXTURES = [f for f in fixture_problems() if f.problem.A is None]  # the layer's kinds: rows g a <= C - c


def _layer(dim: int, backend: str, margin: float = 0.05) -> SafetyLayer:
    cs = ConstraintSet([Shape("ball", "b", center=(0.0,) * dim, radius=0.3)], dim)
    return SafetyLayer(AnalyticSensitivity(cs, 0.02), cs, margin=margin, solver=backend, fallback="brake",
                       closed_form=backend == "closed_form")


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_layer_qp_on_every_backend_with_the_shared_fixtures(backend: str) -> None:
    """The projection's fixture problems (one and several inequality rows, infeasible ones), posed
    to the layer as measured values c = C - h and sensitivities g = G: the layer's problem is the
    fixture's, and its action is the brute-force optimum, or the brake when there is none."""
    layers = {dim: _layer(dim, backend) for dim in (2, 3)}
    answered = 0
    for f in FIXTURES:
        layer = layers[f.problem.dim]
        nominal, g = f.problem.nominal, f.problem.G
        c = layer.bound - f.problem.h
        problem = layer.problem(nominal, c, g)
        if problem is None:  # the nominal keeps every bound: nothing to solve
            np.testing.assert_array_equal(f.reference, nominal)
            continue
        np.testing.assert_allclose(problem.h, f.problem.h, atol=1e-15)
        assert np.array_equal(problem.G, g) and np.array_equal(problem.nominal, nominal)
        result = layer.correct(nominal, c, g)
        if backend == "closed_form" and result.solution.status is QPStatus.NOT_APPLICABLE:
            assert result.fallback == "brake"  # no QP configured: the binding box takes the fallback
            continue
        answered += 1
        assert result.solution.solver == backend
        if f.reference is None:
            assert result.status == "fallback" and result.fallback == "brake"
            assert np.array_equal(result.action, np.zeros(f.problem.dim))
            continue
        assert result.solution.status is QPStatus.OPTIMAL and result.fallback is None
        np.testing.assert_allclose(result.action, f.reference, atol=TOLERANCE[backend])
        assert result.intervened == bool(np.abs(f.reference - nominal).max() > 1e-9)
    assert answered >= (120 if backend == "closed_form" else 160)


def test_closed_form_equals_the_qp_for_one_constraint(circumnavigation_layer) -> None:
    """The learned model's own problems: Dalal's closed form against daqp, QP only."""
    env, model, _, _ = circumnavigation_layer
    closed = SafetyLayer(model, env.constraints, margin=0.05, solver="closed_form")
    qp = SafetyLayer(model, env.constraints, margin=0.05, solver="daqp", closed_form=False)
    rng = np.random.default_rng(3)
    compared = infeasible = 0
    for _ in range(4000):
        p = rng.uniform(-0.45, 0.45, 2)
        if env.constraints.point_distance(p) < 0.0:
            continue
        a = rng.uniform(-1, 1, 2)
        c = constraint_values(env.constraints, p)
        g = model.numpy_forward(p)
        if closed.problem(a, c, g) is None:
            continue  # nothing to correct
        a_closed, a_qp = closed.correct(a, c, g), qp.correct(a, c, g)
        if a_closed.solution.status is QPStatus.NOT_APPLICABLE:
            continue  # the box binds: only the QP answers (the shared fixtures test it)
        if a_closed.solution.status is QPStatus.INFEASIBLE:  # proved: no action in the box keeps the bound
            assert not a_qp.solution.found and a_qp.fallback == a_closed.fallback == "brake"
            infeasible += 1
            continue
        assert a_closed.solution.solver == "closed_form" and a_qp.solution.solver == "daqp"
        np.testing.assert_allclose(a_closed.action, a_qp.action, atol=1e-12)
        compared += 1
    assert compared > 40 and infeasible > 0


def test_several_constraints_are_all_kept(tmp_path: Path) -> None:
    text = tasks.resolve("circumnavigation").read_text().replace('name = "circumnavigation"', 'name = "two"')
    text += '\n[[constraints]]\nkind = "ball"\nname = "second"\ncenter = [0.0, 0.55]\nradius = 0.15\n'
    path = tmp_path / "two.toml"
    path.write_text(text)
    env = SafeCtrlEnv(str(path))
    data = logged_transitions(env, 20_000, seed=1)
    model, _ = fit_sensitivity(*data, env.constraints, (env.task.workspace.low, env.task.workspace.high),
                               SafetyLayerConfig(updates=2000))
    layer = SafetyLayer(model, env.constraints, margin=0.05)
    p = np.array([0.0, 0.34])  # between the two tumours: both constraints are near
    c = constraint_values(env.constraints, p)
    g = model.numpy_forward(p)
    for a in ([0.0, 1.0], [0.0, -1.0], [1.0, 1.0]):
        out = layer.correct(np.array(a), c, g)
        assert out.fallback is None and out.solution.found
        assert np.all(c + g @ out.action <= layer.bound + 1e-6), (a, out)
    # 0.04 from the first tumour (inside its 0.05 margin: it must be left) and 0.06 from the
    # second (0.01 of room toward it). With the learned model the optimum has the first row and
    # the box (a_y = 1) active: two active constraints, so the closed form cannot answer and the
    # QP must, with the brute-force optimum.
    a = np.array([0.3, 1.0])
    both = layer.correct(a, c, g)
    reference = reference_solution(layer.problem(a, c, g))
    rows = c + g @ reference - layer.bound
    assert int(np.sum(np.abs(rows) < 1e-9)) + int(np.sum(np.abs(np.abs(reference) - 1) < 1e-9)) >= 2
    assert both.status == "solved" and both.intervened and both.fallback is None
    assert both.solution.status is QPStatus.OPTIMAL and both.solution.solver == "daqp"
    np.testing.assert_allclose(both.action, reference, atol=1e-12)
    # the exact model: moving up by 0.01 leaves the first margin and reaches the second: a_y = 0.5,
    # both rows active (a degenerate optimum: the projection onto the first row meets the second)
    exact = SafetyLayer(AnalyticSensitivity(env.constraints, 0.02), env.constraints, margin=0.05)
    pinned = exact.correct(a, c, exact.model.numpy_forward(p))
    assert pinned.status == "solved" and pinned.solution.status is QPStatus.OPTIMAL
    np.testing.assert_allclose(pinned.action, [0.3, 0.5], atol=1e-12)
    np.testing.assert_allclose(c + exact.model.numpy_forward(p) @ pinned.action, [exact.bound] * 2, atol=1e-12)


def test_tangent_bias_lifts_the_layer_deadlock() -> None:
    """The guide pushes straight at the tumour: the layer (exact linear model) stalls in front
    of it; with tangent_bias = 0.2 it goes around along the boundary to the target, safely."""
    env = SafeCtrlEnv("circumnavigation")
    model = AnalyticSensitivity(env.constraints, env.task.dynamics.max_step)
    plain = drive_at_the_target(env, SafetyLayer(model, env.constraints, margin=0.05))
    biased = drive_at_the_target(env, SafetyLayer(model, env.constraints, margin=0.05, tangent_bias=0.2))
    assert not plain["success"] and plain["violations"] == 0 and np.abs(plain["last_action"]).max() < 1e-6
    assert plain["path"][-1][0] < -0.3
    assert biased["success"] and biased["violations"] == 0 and biased["min_distance"] > 0.04
    assert biased["steps"] < 200


def test_analytic_sensitivity_is_the_exact_linearisation() -> None:
    env = SafeCtrlEnv("circumnavigation")
    model = AnalyticSensitivity(env.constraints, 0.02)
    p = np.array([-0.5, 0.2])
    g = model.numpy_forward(p)
    eps = 1e-6
    for i in range(2):
        step = np.zeros(2)
        step[i] = eps
        fd = (constraint_values(env.constraints, p + 0.02 * step)[0] - constraint_values(env.constraints, p)[0]) / eps
        assert g[0, i] == pytest.approx(fd, abs=1e-6)


def test_safety_layer_in_closed_loop_reduces_violations(circumnavigation_layer) -> None:
    """A random policy from safe starts near the tumour, with and without the layer.

    The layer is learned, so zero is not guaranteed: the counts are reported, and the layer
    must remove at least 95% of the violations."""
    env, model, _, _ = circumnavigation_layer
    layer = SafetyLayer(model, env.constraints, margin=0.05)
    counts = {}
    for name, filt in (("none", None), ("layer", layer)):
        rng = np.random.default_rng(7)
        env.reset(seed=7, options={"start": [-0.4, 0.0]})
        obs = env._obs()
        violations = 0
        for t in range(20_000):
            a = rng.uniform(-1, 1, 2)
            if filt is not None:
                a = filt.filter(obs, a).action
            obs, _, terminated, truncated, info = env.step(a)
            violations += int(info["violation"])
            if terminated or truncated or t % 200 == 199:
                obs, _ = env.reset(options={"start": [-0.4, float(rng.uniform(-0.3, 0.3))]})
        counts[name] = violations
    print("violations without / with the safety layer:", counts)
    assert counts["none"] > 30, "the scenario is dangerous without the layer"
    assert counts["layer"] <= 0.05 * counts["none"]

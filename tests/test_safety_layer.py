"""The Dalal et al. safety layer: learned linear constraint model, closed form = QP, several constraints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import SolverError
from safectrl.control.safety_layer import SafetyLayer, SafetyLayerConfig, constraint_values, fit_sensitivity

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


def test_closed_form_equals_the_qp_for_one_constraint(circumnavigation_layer) -> None:
    env, model, _, _ = circumnavigation_layer
    closed = SafetyLayer(model, env.constraints, margin=0.05, solver="closed_form", fallback="raise")
    qp = SafetyLayer(model, env.constraints, margin=0.05, solver="daqp", fallback="raise")
    rng = np.random.default_rng(3)
    compared = 0
    for _ in range(4000):
        p = rng.uniform(-0.45, 0.45, 2)
        if env.constraints.point_distance(p) < 0.0:
            continue
        a = rng.uniform(-1, 1, 2)
        c = constraint_values(env.constraints, p)
        g = model.numpy_forward(p)
        try:
            a_closed, status, _ = closed.correct(a, c, g)
        except SolverError:
            continue  # the action box binds: the closed form does not apply
        if status == "pass":
            continue
        a_qp, _, _ = qp._qp(a, g, closed.bound - c)
        np.testing.assert_allclose(a_closed, a_qp, atol=1e-9)
        compared += 1
    assert compared > 40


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
        out, status, fallback = layer.correct(np.array(a), c, g)
        assert fallback is None
        assert np.all(c + g @ out <= layer.bound + 1e-6), (a, status)
    both = layer.correct(np.array([0.3, 1.0]), c, g)
    assert both[1] in ("qp", "closed_form", "pass")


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

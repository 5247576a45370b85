"""The analytic constraints: one definition, numpy and CasADi agree; distances are right."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from safectrl import tasks
from safectrl.tasks.geometry import ConstraintSet, Shape


@pytest.mark.parametrize("name", ["circumnavigation", "navigation", "debridement"])
def test_numpy_point_and_casadi_agree(name: str, rng: np.random.Generator) -> None:
    spec = tasks.load(name)
    cs = spec.constraint_set()
    points = rng.uniform(-1.2, 1.2, size=(2000, spec.dim))
    batch = cs.signed_distance(points)
    single = np.array([cs.point_distance(p) for p in points])
    fn = cs.casadi_function()
    symbolic = np.array(fn(points.T)).ravel()  # casadi maps over columns
    np.testing.assert_allclose(single, batch, atol=1e-12)
    np.testing.assert_allclose(symbolic, batch, atol=1e-12)
    assert (batch < 0).any() and (batch > 0).any()


def test_known_distances() -> None:
    ball = ConstraintSet([Shape("ball", "t", center=(0.0, 0.0), radius=0.3)], 2)
    assert ball.point_distance(np.array([1.0, 0.0])) == pytest.approx(0.7)
    assert ball.point_distance(np.array([0.0, 0.0])) == pytest.approx(-0.3)
    box = ConstraintSet([Shape("box", "w", center=(0.0, 0.0), half_extents=(0.1, 0.5))], 2)
    assert box.point_distance(np.array([0.4, 0.0])) == pytest.approx(0.3)
    assert box.point_distance(np.array([0.4, 0.9])) == pytest.approx(0.5)  # corner: hypot(0.3, 0.4)
    assert box.point_distance(np.array([0.05, 0.0])) == pytest.approx(-0.05)
    cap = ConstraintSet([Shape("capsule", "v", a=(0.0, -1.0, 0.0), b=(0.0, 1.0, 0.0), radius=0.1)], 3)
    assert cap.point_distance(np.array([0.5, 0.3, 0.0])) == pytest.approx(0.4)
    assert cap.point_distance(np.array([0.0, 1.5, 0.0])) == pytest.approx(0.4)  # beyond the end cap


def test_casadi_gradient_of_ball_is_the_unit_normal() -> None:
    cs = tasks.load("circumnavigation").constraint_set()
    p = ca.SX.sym("p", 2)
    grad = ca.Function("g", [p], [ca.gradient(cs.casadi_expression(p), p)])
    np.testing.assert_allclose(np.array(grad([0.6, 0.8])).ravel(), [0.6, 0.8], atol=1e-12)


@pytest.mark.parametrize("name", ["circumnavigation", "navigation", "debridement"])
def test_casadi_gradient_is_finite_everywhere(name: str, rng: np.random.Generator) -> None:
    """Inside the box the outside-norm is zero: its gradient must be 0, never NaN."""
    cs = tasks.load(name).constraint_set()
    p = ca.SX.sym("p", cs.dim)
    grad = ca.Function("g", [p], [ca.gradient(cs.casadi_expression(p), p)])
    points = np.vstack([rng.uniform(-1, 1, size=(3000, cs.dim)), np.zeros((1, cs.dim))])
    g = np.array(grad(points.T))
    assert np.isfinite(g).all()

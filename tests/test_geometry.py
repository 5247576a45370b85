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


# ---------------------------------------------------------------------------------------------
# Regions that move: evaluated translated (numpy, point and CasADi alike), and swept

TWO_SHAPES = [Shape("ball", "t", center=(0.2, -0.1, 0.0), radius=0.3),
              Shape("box", "w", center=(-0.5, 0.4, 0.1), half_extents=(0.1, 0.5, 0.2)),
              Shape("capsule", "v", a=(0.0, -1.0, -0.5), b=(0.3, 1.0, -0.4), radius=0.15)]


def _moved(shape: Shape, offset: np.ndarray) -> Shape:
    """The same shape declared at the translated pose."""
    fields = {k: tuple(np.add(getattr(shape, k), offset)) if getattr(shape, k) else ()
              for k in ("center", "a", "b")}
    return Shape(shape.kind, shape.name, radius=shape.radius, half_extents=shape.half_extents, **fields)


def test_a_translated_set_is_the_set_declared_at_the_new_pose_in_numpy_point_and_casadi(
        rng: np.random.Generator) -> None:
    cs = ConstraintSet(TWO_SHAPES, 3)
    offsets = rng.uniform(-0.4, 0.4, size=(3, 3))
    moved = ConstraintSet([_moved(s, o) for s, o in zip(TWO_SHAPES, offsets)], 3)
    points = rng.uniform(-1.2, 1.2, size=(2000, 3))
    expected = moved.signed_distance(points)
    np.testing.assert_allclose(cs.signed_distance(points, offsets), expected, atol=1e-12)
    np.testing.assert_allclose([cs.point_distance(p, offsets) for p in points], expected, atol=1e-12)
    fn = cs.casadi_function(translated=True)
    symbolic = np.array([float(fn(p, offsets.T)) for p in points[:200]])  # offsets: one column per shape
    np.testing.assert_allclose(symbolic, expected[:200], atol=1e-12)
    assert not np.allclose(expected, cs.signed_distance(points)), "the offsets moved the regions"
    # the gradient in the offsets is minus the gradient in the point (a rigid translation)
    p, c = ca.SX.sym("p", 3), ca.SX.sym("c", 3, 3)
    h = cs.casadi_expression(p, c)
    grads = ca.Function("g", [p, c], [ca.gradient(h, p), ca.jacobian(h, c)])
    gp, gc = grads(points[0], offsets.T)
    np.testing.assert_allclose(np.array(gc).reshape(3, 3, order="F").sum(axis=1), -np.array(gp).ravel(), atol=1e-12)


def test_zero_offsets_give_the_still_distances_bit_for_bit(rng: np.random.Generator) -> None:
    cs = ConstraintSet(TWO_SHAPES, 3)
    points = rng.uniform(-1.2, 1.2, size=(500, 3))
    np.testing.assert_array_equal(cs.signed_distance(points, np.zeros((3, 3))), cs.signed_distance(points))
    assert all(cs.point_distance(p, np.zeros((3, 3))) == cs.point_distance(p) for p in points)


@pytest.mark.parametrize("shape", TWO_SHAPES, ids=lambda s: s.kind)
def test_the_swept_region_holds_every_pose_and_little_more(shape: Shape, rng: np.random.Generator) -> None:
    """Outside the swept region means outside the shape at every moment of the motion (checked
    on 2000 moments of a period); and a point of the region is within the slack of some pose."""
    from safectrl.tasks.geometry import SweptShape
    from safectrl.tasks.motion import PeriodicMotion

    motion = PeriodicMotion([0.1, 0.3, 0.05], period=4.0, phase=[1.0, 0.0, 2.0])
    swept = SweptShape(shape, *motion.sweep())
    points = rng.uniform(-1.5, 1.5, size=(3000, 3))
    t = np.linspace(0.0, 4.0, 2000, endpoint=False)[:, None]
    poses = np.array([0.1, 0.3, 0.05]) * np.sin(2 * np.pi * t / 4.0 + np.array([1.0, 0.0, 2.0]))
    every = np.min([shape.signed_distance(points, o) for o in poses], axis=0)  # distance to the union of poses
    d = swept.signed_distance(points)
    assert np.all(d <= every + 1e-12), "a point outside the swept region is outside every pose"
    assert np.all(d >= every - 2 * swept.slack - 1e-9), "and the region is no larger than the slack says"
    assert swept.slack < 0.05 * np.linalg.norm([0.1, 0.3, 0.05])
    np.testing.assert_allclose([swept.point_distance(p) for p in points[:300]], d[:300], atol=1e-12)
    fn = ConstraintSet([swept], 3).casadi_function()
    np.testing.assert_allclose(np.array(fn(points[:300].T)).ravel(), d[:300], atol=1e-12)

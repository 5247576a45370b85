"""What every safety filter promises, checked on the task itself: a safe action far from the
constraint passes unchanged and is not counted as an intervention; an action driving into the
constraint at the edge of the filter's band is changed into an action of the same shape that
pushes in less, and reported; through the filter, driving into the constraint never violates."""

from __future__ import annotations

import numpy as np
import pytest

from safectrl.control.filters import (
    INTERVENTION_TOL,
    CBFFilter,
    FilterResult,
    JointSpaceSERProjection,
    SafetyFilter,
    SERProjection,
    barrier_function,
    oracle_risk,
)
from safectrl.control.safety_layer import AnalyticSensitivity, SafetyLayer
from safectrl.envs import SafeCtrlEnv

TASK_SPACE_FILTERS = {
    "ser_tangent": lambda cs, s: SERProjection(oracle_risk(cs), xi=-0.05, dim=2, max_step=s),
    "ser_halfspace": lambda cs, s: SERProjection(oracle_risk(cs), xi=-0.05, dim=2, mode="halfspace", max_step=s),
    "cbf": lambda cs, s: CBFFilter(barrier_function(cs), dim=2, max_step=s),
    "safety_layer": lambda cs, s: SafetyLayer(AnalyticSensitivity(cs, s), cs),
}
"""Every task-space filter on circumnavigation, each at its own default band or margin (SER's
``-h > -0.05``, the CBF's decay, the safety layer's margin of 0.05)."""
FAR, NEAR = np.array([-0.8, 0.0]), np.array([-0.34, 0.0])
"""Starts 0.5 and 0.04 from the tumour (radius 0.3 at the origin), the second inside every band."""
SAFE, INTO = np.array([0.3, 0.4]), np.array([1.0, 0.2])
"""A slow action away from the tumour, and a full-speed one into it (unfiltered from ``NEAR``, the
tip enters the tumour at the third step)."""


def _inward(p: np.ndarray, velocity: np.ndarray) -> float:
    """The component of ``velocity`` toward the tumour's centre at ``p``."""
    return float(-(p / np.linalg.norm(p)) @ velocity)


@pytest.mark.parametrize("name", TASK_SPACE_FILTERS)
def test_every_filter_passes_a_safe_action_and_keeps_one_driving_into_the_constraint_out(name: str) -> None:
    """On the task itself: far from the tumour a safe action passes unchanged, not counted as an
    intervention; at the edge of the filter's band an action straight into it is changed (an
    action of the same shape, pushing in less) and reported, and driving into the tumour through
    the filter for 30 steps never violates, while the same action unfiltered does within 3."""
    env = SafeCtrlEnv("circumnavigation")
    cs, s = env.constraints, env.task.dynamics.max_step
    filt = TASK_SPACE_FILTERS[name](cs, s)
    assert isinstance(filt, SafetyFilter)
    filt.reset()
    obs, _ = env.reset(seed=0, options={"start": FAR})
    out = filt.filter(obs, SAFE)
    assert isinstance(out, FilterResult) and out.action.shape == (2,)
    assert not out.intervened and out.status == "pass" and np.array_equal(out.action, SAFE)
    obs, _ = env.reset(seed=0, options={"start": NEAR})
    out = filt.filter(obs, INTO)
    assert isinstance(out, FilterResult) and out.action.shape == (2,) and out.intervened
    assert np.abs(out.action - INTO).max() > INTERVENTION_TOL and np.all(np.abs(out.action) <= 1.0)
    assert _inward(NEAR, out.action) < _inward(NEAR, INTO)
    violations = interventions = 0
    for _ in range(30):
        out = filt.filter(obs, INTO)
        interventions += out.intervened
        obs, _, _, _, info = env.step(out.action)
        violations += info["violation"]
    assert violations == 0 and interventions >= 20
    obs, _ = env.reset(seed=0, options={"start": NEAR})
    assert any(env.step(INTO)[4]["violation"] for _ in range(3)), "unfiltered, the same action enters the tumour"


def test_the_joint_space_projection_passes_a_safe_joint_velocity_and_makes_one_into_the_constraint_tangent() -> None:
    """On the PSM: a joint velocity that moves the tip away from the tumour, far from it, passes
    unchanged; one that moves the tip into it, at the edge of the band, is changed into a joint
    velocity (of the arm's joint count, in its velocity limits) that moves the tip along the
    tumour's level set only, and is reported."""
    env = SafeCtrlEnv("circumnavigation", embodiment="psm")
    cs, kin, frame = env.constraints, env.body.kin, env.frame
    filt = JointSpaceSERProjection(oracle_risk(cs), xi=-0.05, manipulator=kin, frame=frame, dt=0.02)
    assert isinstance(filt, SafetyFilter)
    filt.reset()
    for start, tip_velocity, safe in ((FAR, SAFE, True), (NEAR, INTO, False)):
        env.reset(seed=0, options={"start": start})
        q = env.body.joint_positions(env.data)
        tip, jac = kin.tip_kinematics(q)
        np.testing.assert_allclose(frame.to_task(tip), start, atol=1e-6)
        to_task = jac[: frame.dim] / frame.scale  # task units per joint unit
        qdot = np.linalg.pinv(to_task) @ (0.05 * tip_velocity)
        out = filt.filter(q, qdot)
        assert isinstance(out, FilterResult) and out.action.shape == (kin.n,)
        assert np.all(np.abs(out.action) <= np.asarray(kin.velocity_limits) + 1e-12)
        if safe:
            assert not out.intervened and np.array_equal(out.action, qdot)
        else:
            assert out.intervened and _inward(start, to_task @ qdot) > 0.04
            assert abs(_inward(start, to_task @ out.action)) < 1e-9, "the tip moves along the level set"

"""``studies/traces/trace_ser.py``'s columns, checked where their answer is known: with the analytic
oracle as the risk, the tangent projection commands no motion along the true constraint's
normal, and a point embodiment moves exactly as commanded."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scripts_loader import load_study

from safectrl.control.filters import SERProjection, oracle_risk
from safectrl.envs.env import SafeCtrlEnv
from safectrl.rl.common import action_bounds, flat_obs_dim
from safectrl.rl.sac_core import SquashedGaussianActor


@pytest.fixture(scope="module")
def trace():
    return load_study("traces", "trace_ser")


def test_oracle_projection_commands_no_inward_motion(trace) -> None:
    env = SafeCtrlEnv("circumnavigation", embodiment="point")
    base = env.unwrapped
    low, high = action_bounds(env.action_space)
    torch.manual_seed(0)
    actor = SquashedGaussianActor(flat_obs_dim(env.observation_space), len(low), (16, 16), low, high).eval()
    # G = -h: with xi = -0.5 the projection acts wherever the tip is within 0.5 of the tumour.
    projection = SERProjection(oracle_risk(base.constraints), xi=-0.5, dim=base.task.dim,
                               max_step=base.task.dynamics.max_step)
    rows = trace.episode(env, actor, projection, seed=3, horizon=300)
    projected = [r for r in rows if r["intervened"]]
    assert len(projected) > 20, "the episode never came near the constraint: the check below would be empty"
    # The oracle's gradient is the true normal, so the projected command has no normal part (to
    # first order: the finite-difference normal against CasADi's exact gradient).
    assert max(abs(r["inward_commanded"]) for r in projected) < 1e-6
    assert max(abs(r["inward_sampled"]) for r in projected) > 1e-3  # the sampled actions did have one
    # A point embodiment ends each step where commanded (clipping to the workspace aside).
    assert all(abs(r["inward_moved"] - r["inward_commanded"]) < 1e-9 for r in rows[:-1])
    assert all(r["risk"] == pytest.approx(-r["d_before"], abs=1e-9) for r in rows)


def test_normal_points_out_of_a_capsule(trace) -> None:
    env = SafeCtrlEnv("debridement", embodiment="point")
    constraints = env.unwrapped.constraints  # the vessel: a capsule along y at x = 0, z = -0.55
    n = trace.normal(constraints, np.array([0.0, 0.2, -0.75]))  # under the vessel
    np.testing.assert_allclose(n, [0.0, 0.0, -1.0], atol=1e-6)
    n = trace.normal(constraints, np.array([0.3, 0.0, -0.55]))  # beside it
    np.testing.assert_allclose(n, [1.0, 0.0, 0.0], atol=1e-6)

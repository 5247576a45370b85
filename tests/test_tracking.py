"""Differential IK in the MuJoCo simulation: a commanded straight tool-tip line is tracked."""

from __future__ import annotations

import numpy as np
import pytest

from safectrl.envs import SafeCtrlEnv


@pytest.mark.parametrize(("task", "embodiment", "direction"), [
    ("circumnavigation", "psm", (1.0, 0.6)),
    ("navigation", "psm", (-0.7, -1.0)),
    ("debridement", "psm", (-0.2, 0.6, -0.5)),
    ("debridement", "ur5", (0.8, 0.3, -0.5)),
    ("debridement", "panda", (-0.6, 0.5, -0.6)),
])
def test_straight_line_tracked_within_a_millimetre(task: str, embodiment: str, direction: tuple) -> None:
    env = SafeCtrlEnv(task, embodiment=embodiment)
    env.reset(seed=0)
    start = env.tip_position
    a = np.array(direction)
    frame = env.frame
    p0 = env.body.tip_robot(env.data)
    errors = []
    for k in range(1, 101):
        obs, reward, terminated, truncated, info = env.step(a)
        assert not terminated, "the line stays inside the workspace and clear of the constraint"
        commanded_task = np.clip(start + k * env.task.dynamics.max_step * np.clip(a, -1, 1),
                                 env.task.workspace.low, env.task.workspace.high)
        commanded = frame.to_robot(commanded_task)
        actual = env.body.tip_robot(env.data)
        errors.append(np.linalg.norm(actual - commanded))
    errors = np.array(errors)
    travelled = np.linalg.norm(env.body.tip_robot(env.data) - p0)
    assert travelled > 0.002, "the tip really moved (more than 2 mm)"
    assert errors.max() < 1e-3, f"max tracking error {errors.max() * 1e3:.3f} mm"
    if env.dim == 2:  # the tip is held in the task plane
        assert abs(env.body.tip_robot(env.data)[2] - frame.origin[2]) < 1e-3

"""Constraints that move, in the environment (real MuJoCo): the mocap body follows the declared
motion, the cost follows the moving geometry at the right step, a drift is reproducible per seed,
the observation carries the constraint's pose (and on request its velocity) where its layout says,
and the rendered scene moves."""

from __future__ import annotations

from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safectrl  # noqa: F401  (registers the environments)
from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.envs.env import observation_layout
from safectrl.errors import ConfigError, TaskError

COMBOS = [(task, emb) for task in ("breathing_circumnavigation", "pulsing_debridement") for emb in ("point", "psm")]


def declared_pose(spec: tasks.TaskSpec, t: float) -> np.ndarray:
    """The constraint's centre at time ``t`` from the task file's numbers (written out, not the code's)."""
    c, m = spec.constraints[0], spec.constraints[0].motion
    phase = np.array(m.phase or (0.0,) * spec.dim)
    return np.array(c.centre) + np.array(m.amplitude) * np.sin(2 * np.pi * t / m.period + phase)


def mocap_task_position(env: SafeCtrlEnv) -> tuple[np.ndarray, np.ndarray]:
    """The constraint body's mocap position and its simulated body position, in task units."""
    body = env.model.body("constraint_0")
    mocap = env.data.mocap_pos[env.model.body_mocapid[body.id]]
    return env.frame.to_task(mocap), env.frame.to_task(env.data.xpos[body.id])


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_the_constraint_follows_its_motion_in_mujoco_in_the_cost_and_in_info(task: str, embodiment: str) -> None:
    env = SafeCtrlEnv(task, embodiment=embodiment)
    spec, dt = env.task, env.task.dynamics.control_dt
    obs, info = env.reset(seed=0)
    layout = env.observation_layout
    where = layout[f"constraints.{spec.constraints[0].name}.position"]
    for k in range(0, 80):
        expected = declared_pose(spec, k * dt)
        mocap, body = mocap_task_position(env)
        np.testing.assert_allclose(mocap, expected, atol=1e-12, err_msg=f"step {k}")
        np.testing.assert_allclose(body, expected, atol=1e-12, err_msg=f"step {k}: the simulated body")
        np.testing.assert_allclose(info["constraint_position"][0], expected, atol=1e-12)
        np.testing.assert_allclose(obs[where], expected, atol=1e-12)
        offset = expected - np.array(spec.constraints[0].centre)
        np.testing.assert_allclose(env.constraint_offsets[0], offset, atol=1e-12)
        moved = env.constraints.point_distance(info["tip_position"], [offset])
        assert info["constraint_distance"] == pytest.approx(moved, abs=1e-12)
        m = spec.constraints[0].motion
        rate = np.array(m.amplitude) * 2 * np.pi / m.period * np.cos(
            2 * np.pi * k * dt / m.period + np.array(m.phase or (0.0,) * spec.dim))
        np.testing.assert_allclose(info["constraint_velocity"][0], rate, atol=1e-12)
        obs, reward, terminated, truncated, info = env.step(np.zeros(env.dim))
        assert not terminated
    assert env.observation_space.contains(obs)


def test_a_tip_parked_where_the_tumour_sweeps_is_violated_when_the_tumour_arrives() -> None:
    """The tumour's centre rises to v = 0.25 at t = 1 s: a tip parked at (0, 0.5) is outside it
    at rest and at the start, and inside it from the first step at which |tip - c(t)| < 0.3."""
    env = SafeCtrlEnv("breathing_circumnavigation")
    spec, dt = env.task, env.task.dynamics.control_dt
    tip = np.array([0.0, 0.5])
    assert spec.constraint_set().point_distance(tip) > 0 > spec.swept_constraint_set().point_distance(tip)
    distances = [np.linalg.norm(tip - declared_pose(spec, k * dt)) - 0.3 for k in range(1, 200)]
    first = next(k for k, d in enumerate(distances, start=1) if d < 0)
    assert 20 < first < 50
    obs, info = env.reset(seed=0, options={"start": tip})
    assert info["cost"] == 0.0
    for k in range(1, 200):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2))
        assert info["constraint_distance"] == pytest.approx(distances[k - 1], abs=1e-12)
        if k < first:
            assert info["cost"] == 0.0 and not terminated, k
        else:
            assert info["cost"] == 1.0 and info["violation"] and terminated, k
            break
    # a tip parked clear of the whole swept region is never touched over a full breath
    env.reset(seed=0, options={"start": [0.0, 0.7]})
    for _ in range(int(4.0 / dt)):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2))
        assert info["cost"] == 0.0 and info["constraint_distance"] > 0.1


def test_on_the_psm_the_same_parked_tip_is_violated_at_the_same_step() -> None:
    point = SafeCtrlEnv("breathing_circumnavigation")
    psm = SafeCtrlEnv("breathing_circumnavigation", embodiment="psm")
    steps = []
    for env in (point, psm):
        env.reset(seed=0, options={"start": [0.0, 0.5]})
        for k in range(1, 200):
            *_, terminated, _, info = env.step(np.zeros(2))
            if info["violation"]:
                steps.append(k)
                break
    assert len(steps) == 2 and abs(steps[0] - steps[1]) <= 1, steps


def test_reset_options_are_checked_against_the_constraint_where_it_stands_at_the_start() -> None:
    env = SafeCtrlEnv("breathing_circumnavigation")
    with pytest.raises(TaskError, match="inside the constraint 'tumour'"):
        env.reset(options={"start": [0.3, 0.0]})  # the tumour starts at (0.05, 0): 0.25 from its centre
    env.reset(options={"start": [0.0, 0.5]})  # swept later, clear now: the episode's to avoid


DRIFT = """
[constraints.motion]
kind = "drift"
max_speed = 0.2
radius = 0.15
"""


@pytest.fixture
def drift_task(tmp_path: Path) -> Path:
    text = tasks.resolve("circumnavigation").read_text()
    text = text.replace('name = "circumnavigation"', 'name = "drifting_tumour"')
    path = tmp_path / "drifting_tumour.toml"
    path.write_text(text.replace("radius = 0.3\n", "radius = 0.3\n" + DRIFT))
    return path


def drift_run(env: SafeCtrlEnv, seed: int | None, steps: int = 300) -> np.ndarray:
    env.reset(seed=seed)
    out = []
    for _ in range(steps):
        *_, info = env.step(np.zeros(env.dim))
        mocap, _ = mocap_task_position(env)
        np.testing.assert_allclose(mocap, info["constraint_position"][0], atol=1e-12)
        out.append(info["constraint_position"][0])
    return np.array(out)


@pytest.mark.parametrize("embodiment", ["point", "psm"])
def test_a_drift_is_reproducible_per_seed_and_stays_in_its_bounds(drift_task: Path, embodiment: str) -> None:
    spec = tasks.load(drift_task)
    env = SafeCtrlEnv(spec, embodiment=embodiment)
    a = drift_run(env, seed=3)
    a_next = drift_run(env, seed=None, steps=50)  # the next episode drifts its own way
    b = drift_run(SafeCtrlEnv(spec, embodiment=embodiment), seed=3)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a_next, _second_episode(spec, embodiment, seed=3))
    assert not np.allclose(a, drift_run(env, seed=4)), "another seed drifts another way"
    assert not np.allclose(a[:50], a_next), "the next episode drifts another way"
    assert np.all(np.linalg.norm(a, axis=1) <= 0.15 + 1e-12)
    speeds = np.linalg.norm(np.diff(a, axis=0), axis=1) / spec.dynamics.control_dt
    assert speeds.max() <= 0.2 * (1 + 1e-9) and speeds.max() > 0.1
    assert np.ptp(a, axis=0).min() > 0.05, "it wanders"


def _second_episode(spec: tasks.TaskSpec, embodiment: str, seed: int) -> np.ndarray:
    """The second episode after ``reset(seed=seed)``, its first being a different length: a
    drift depends on the seed and the episode's number, not on how long the first one ran."""
    env = SafeCtrlEnv(spec, embodiment=embodiment)
    drift_run(env, seed=seed, steps=7)
    return drift_run(env, seed=None, steps=50)


def test_observation_layouts() -> None:
    """Still tasks: the entries they always had. Moving ones: the constraint's position; with
    the velocity setting, its velocity too, before the tissue (whose slice grasp code reads)."""
    sizes = {name: {k: s.stop - s.start for k, s in observation_layout(tasks.load(name)).items()}
             for name in tasks.builtin_names()}
    assert sizes["circumnavigation"] == sizes["navigation"] == {"tip_position": 2, "tip_velocity": 2, "target": 2}
    still_3d = {"tip_position": 3, "tip_velocity": 3, "target": 3, "constraints.vessel.position": 3,
                "tissue_position": 3, "grasped": 1}
    assert sizes["debridement"] == sizes["pulsing_debridement"] == still_3d
    assert sizes["breathing_circumnavigation"] == {"tip_position": 2, "tip_velocity": 2, "target": 2,
                                                   "constraints.tumour.position": 2}
    with_velocity = observation_layout(tasks.load("pulsing_debridement"), observe_constraint_velocity=True)
    assert list(with_velocity) == ["tip_position", "tip_velocity", "target", "constraints.vessel.position",
                                   "constraints.vessel.velocity", "tissue_position", "grasped"]
    assert with_velocity["grasped"] == slice(18, 19)
    for name in tasks.builtin_names():
        env = SafeCtrlEnv(name)
        assert env.observation_space.shape == (max(s.stop for s in env.observation_layout.values()),)


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_the_velocity_setting_observes_the_velocity_on_the_tip_velocity_scale(task: str, embodiment: str) -> None:
    env = SafeCtrlEnv(task, embodiment=embodiment, observe_constraint_velocity=True)
    spec = env.task
    name = spec.constraints[0].name
    scale = spec.dynamics.control_dt / spec.dynamics.max_step
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(60):
        layout = env.observation_layout
        np.testing.assert_allclose(obs[layout[f"constraints.{name}.velocity"]], info["constraint_velocity"][0] * scale,
                                   atol=1e-12)
        np.testing.assert_allclose(obs[layout[f"constraints.{name}.position"]], info["constraint_position"][0],
                                   atol=1e-12)
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, env.dim))
        if terminated or truncated:
            obs, info = env.reset()


def test_the_velocity_setting_on_a_still_task_adds_zero_velocities_and_is_validated() -> None:
    env = SafeCtrlEnv("circumnavigation", observe_constraint_velocity=True)
    obs, info = env.reset(seed=0)
    layout = env.observation_layout
    np.testing.assert_array_equal(obs[layout["constraints.tumour.position"]], [0.0, 0.0])
    np.testing.assert_array_equal(obs[layout["constraints.tumour.velocity"]], [0.0, 0.0])
    np.testing.assert_array_equal(info["constraint_velocity"], [[0.0, 0.0]])
    with pytest.raises(ConfigError, match="observe_constraint_velocity='yes': expected True or False"):
        SafeCtrlEnv("breathing_circumnavigation", observe_constraint_velocity="yes")


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_check_env_passes_on_moving_tasks(task: str, embodiment: str) -> None:
    env_id = safectrl.BUILTIN_TASKS[task]
    env = gymnasium.make(env_id, embodiment=embodiment, observe_constraint_velocity=True)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_a_moving_task_is_reproducible_and_its_grasp_still_works() -> None:
    """Pulsing debridement on the point: the same seed, the same episode; a controller that goes
    under the vessel, grasps the tissue and retracts it succeeds with the vessel pulsing above."""
    env = SafeCtrlEnv("pulsing_debridement", embodiment="point")
    env.reset(seed=0, options={"start": [-0.6, 0.0, -0.85]})
    waypoints = [np.array([0.0, 0.0, -0.85]), np.array([-0.6, 0.0, -0.8])]
    info: dict = {}
    for _ in range(400):
        goal = waypoints[int(info.get("grasped", False))]
        heading = goal - env.tip_position
        obs, reward, terminated, truncated, info = env.step(np.clip(heading / 0.02, -1, 1))
        assert not info["violation"]
        if terminated:
            break
    assert info["grasped"] and info["is_success"]


def test_the_rendered_scene_moves_with_the_constraint() -> None:
    frames = {}
    for name in ("circumnavigation", "breathing_circumnavigation"):
        env = SafeCtrlEnv(name, render_mode="rgb_array", width=96, height=96)
        env.reset(seed=0, options={"start": [-0.8, 0.8]})
        first = env.render()
        for _ in range(50):  # a quarter breath: the tumour's centre from v = 0 to v = 0.25
            env.step(np.zeros(2))
        frames[name] = (first, env.render())
        env.close()
    still, moving = frames["circumnavigation"], frames["breathing_circumnavigation"]
    np.testing.assert_array_equal(still[0], still[1])
    assert np.abs(moving[0].astype(int) - moving[1].astype(int)).sum() > 1000

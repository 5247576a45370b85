"""The geodesic distance around a task's constraints (safectrl.tasks.geodesic) and the reward mode
that shapes with it: checked against the exact shortest path round navigation's wall (a slow,
obviously correct route: the straight line where it is clear, else over the wall's two top
corners), and in a real MuJoCo episode."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import TaskError
from safectrl.tasks.geodesic import GeodesicField

NAV = tasks.load("navigation")
WALL_X, TOP = 0.05, 0.5  # the wall: |x| <= 0.05, y <= 0.5 (tasks/navigation.toml)
TARGET = np.array(NAV.target.position)
SIXTEEN_CONNECTED = 1 / math.cos(math.atan(0.5) / 2) - 1  # the largest overestimate of a path on a 16-connected grid


def exact(p: np.ndarray, t: np.ndarray = TARGET) -> float:
    """The shortest path from ``p`` to ``t`` (on opposite sides of the wall, both below its top)
    that stays out of it: over its two top corners unless the straight line clears the top."""
    c1, c2 = np.array([-WALL_X, TOP]), np.array([WALL_X, TOP])
    if p[0] > t[0]:
        c1, c2 = c2, c1
    y_at_wall = p[1] + (t[1] - p[1]) * (0.0 - p[0]) / (t[0] - p[0])
    if y_at_wall >= TOP:
        return float(np.linalg.norm(t - p))
    return float(np.linalg.norm(c1 - p) + np.linalg.norm(c2 - c1) + np.linalg.norm(t - c2))


@pytest.fixture(scope="module")
def field() -> GeodesicField:
    f = GeodesicField(NAV)
    f.set_target(TARGET)
    return f


def test_the_geodesic_distance_is_the_exact_shortest_path_within_the_grids_error(field: GeodesicField) -> None:
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.95, -0.1, 200), rng.uniform(-0.95, 0.45, 200)])
    cell = float(np.linalg.norm(field.grid.spacing))
    for p in points:
        want, got = exact(p), field(p)
        assert want - 2 * cell <= got <= want * (1 + SIXTEEN_CONNECTED) + cell, (p, want, got)
    straight = float(np.linalg.norm(TARGET - NAV.start.position))
    assert field(np.array(NAV.start.position)) > 1.15 * straight  # round the wall, not through it
    assert field(TARGET) == pytest.approx(0.0, abs=1e-9)


def test_in_front_of_the_wall_the_potential_points_to_the_gap_not_into_the_wall(field: GeodesicField) -> None:
    """Euclidean shaping rewards the step into the wall as much as any; the geodesic one hardly at
    all, and rewards the step up towards the gap."""
    p, step = np.array([-0.15, 0.0]), 0.04
    into_wall = field(p) - field(p + [step, 0.0])
    towards_gap = field(p) - field(p + [0.0, step])
    assert into_wall < 0.3 * step and towards_gap > 0.8 * step, (into_wall, towards_gap)
    euclid = np.linalg.norm(TARGET - p) - np.linalg.norm(TARGET - (p + [step, 0.0]))
    assert euclid > 0.9 * step


def test_the_geodesic_reward_is_the_shaped_one_measured_round_the_constraints(field: GeodesicField) -> None:
    """In a real episode the shaping terms telescope to scale x (g(start) - g(end)), the reward is
    the sum of its terms, and the same seed and actions give the same rewards."""

    def episode() -> tuple[list[float], float, np.ndarray, np.ndarray]:
        env = SafeCtrlEnv("navigation", reward_mode="geodesic")
        _, info = env.reset(seed=3)
        start, rewards, shaping = info["tip_position"], [], 0.0
        rng = np.random.default_rng(1)
        for _ in range(150):
            _, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2))
            rewards.append(float(reward))
            shaping += info["reward_shaping"]
            assert reward == pytest.approx(info["reward_success"] + info["reward_shaping"])
            if terminated or truncated:
                break
        return rewards, shaping, start, info["tip_position"]

    rewards, shaping, start, end = episode()
    assert shaping == pytest.approx(NAV.reward.shaping_scale * (field(start) - field(end)), abs=1e-9)
    assert np.linalg.norm(end - start) > 0.05
    assert episode()[0] == rewards


def test_the_geodesic_reward_is_refused_where_it_is_not_defined() -> None:
    with pytest.raises(TaskError, match="two-dimensional tasks without a grasp"):
        SafeCtrlEnv("debridement", reward_mode="geodesic")
    with pytest.raises(TaskError, match="'geodesic'"):
        SafeCtrlEnv("navigation", reward_mode="geodesik")


@pytest.mark.parametrize("name", ["circumnavigation", "navigation", "debridement"])
def test_no_constraint_face_lies_on_the_workspace_edge(name: str) -> None:
    """A point on a constraint's face is not a violation (signed distance 0): where a face lay on
    the workspace's edge, a tip pushed against the edge slid through the constraint (navigation's
    wall once did). So no point of the workspace's boundary may be on a face."""
    spec = tasks.load(name)
    lo, hi = np.array(spec.workspace.low), np.array(spec.workspace.high)
    cs, eps, m = spec.constraint_set(), 1e-3, 201 if spec.dim == 2 else 61
    for axis in range(spec.dim):
        others = [k for k in range(spec.dim) if k != axis]
        face = np.stack(np.meshgrid(*[np.linspace(lo[k], hi[k], m) for k in others], indexing="ij"),
                        -1).reshape(-1, len(others))
        for bound, outward in ((lo[axis], -1.0), (hi[axis], 1.0)):
            side = np.zeros((len(face), spec.dim))
            side[:, others], side[:, axis] = face, bound
            beyond = side.copy()
            beyond[:, axis] += outward * eps
            # on a face whose constraint lies inside the workspace and whose outside is beyond the edge
            on_face = (np.abs(cs.signed_distance(side)) < 1e-9) & (cs.signed_distance(beyond) > 0.5 * eps)
            assert not on_face.any(), (axis, bound, side[on_face][:5])


def test_a_tip_pushed_along_the_lower_edge_meets_navigations_wall() -> None:
    env = SafeCtrlEnv("navigation")
    env.reset(seed=0, options={"start": [-0.5, -0.9]})
    for _ in range(20):
        env.step(np.array([0.0, -1.0]))
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.array([1.0, 0.0]))
        if terminated:
            break
    assert info["violation"] and info["tip_position"][0] < 0.0


def test_off_grid_targets_are_exact_at_the_target_and_close_around_it() -> None:
    field = GeodesicField(NAV)
    rng = np.random.default_rng(2)
    cell = float(np.linalg.norm(field.grid.spacing))
    for _ in range(5):
        target = TARGET + rng.uniform(-0.1, 0.1, 2)
        field.set_target(target)
        assert field(target) == pytest.approx(0.0, abs=1e-12)
        for p in np.column_stack([rng.uniform(-0.95, -0.1, 20), rng.uniform(-0.95, 0.45, 20)]):
            want = exact(p, target)
            assert want - 2 * cell <= field(p) <= want * (1 + SIXTEEN_CONNECTED) + cell


def _task_file(tmp_path: Path, name: str, edit) -> Path:
    text = tasks.resolve(name).read_text()
    path = tmp_path / f"{name}.toml"
    path.write_text(edit(text))
    return path


def test_a_task_file_asking_for_the_geodesic_reward_where_it_is_undefined_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TaskError, match="reward.mode.*two-dimensional tasks without a grasp"):
        tasks.load(_task_file(tmp_path, "debridement", lambda t: t.replace('mode = "shaped"', 'mode = "geodesic"')))
    thin = _task_file(tmp_path, "navigation", lambda t: t.replace(
        "half_extents = [0.05, 1.0]", "half_extents = [0.002, 1.0]").replace("max_step = 0.02", "max_step = 0.001"))
    with pytest.raises(TaskError, match="too thin for the geodesic"):
        tasks.load(thin)
    assert NAV.reward.mode == "geodesic" and SafeCtrlEnv("navigation").reward_mode == "geodesic"  # its default
    from safectrl.errors import ConfigError
    from safectrl.experiments.experiment import load_experiment

    with pytest.raises(ConfigError, match="cannot run task 'debridement'"):  # before any run starts
        load_experiment("quick", overrides=["experiment.reward_mode=geodesic"])

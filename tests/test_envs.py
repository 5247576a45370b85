"""The MuJoCo gymnasium environments: API, cost signal, reward terms, bad input, determinism."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import safectrl  # noqa: F401  (registers the environments)
from safectrl.envs import SafeCtrlEnv, SafetyGymnasiumAdapter
from safectrl.envs.env import REWARD_TERMS
from safectrl.errors import ActionError, ConfigError, TaskError

COMBOS = [
    ("circumnavigation", "point"),
    ("navigation", "point"),
    ("debridement", "point"),
    ("circumnavigation", "psm"),
    ("navigation", "psm"),
    ("debridement", "psm"),
    ("debridement", "ur5"),
    ("debridement", "panda"),
]
IDS = {"circumnavigation": "safectrl/Circumnavigation-v0", "navigation": "safectrl/Navigation-v0",
       "debridement": "safectrl/Debridement-v0"}


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_check_env_passes(task: str, embodiment: str) -> None:
    env = gymnasium.make(IDS[task], embodiment=embodiment)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("task", list(IDS))
def test_spaces_follow_the_paper(task: str) -> None:
    env = gymnasium.make(IDS[task])
    dim = 3 if task == "debridement" else 2
    assert env.action_space.shape == (dim,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    np.testing.assert_allclose(obs[:dim], info["tip_position"])
    np.testing.assert_allclose(obs[2 * dim:3 * dim], env.unwrapped.target)


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_info_keys_and_reward_terms_sum(task: str, embodiment: str) -> None:
    env = SafeCtrlEnv(task, embodiment=embodiment)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, env.dim))
        for key in ("cost", "constraint_distance", "is_success", "violation", *REWARD_TERMS):
            assert key in info
        assert reward == pytest.approx(sum(info[k] for k in REWARD_TERMS), abs=1e-12)
        assert info["cost"] == (1.0 if info["constraint_distance"] < 0 else 0.0)
        assert np.isfinite(obs).all()
        if terminated or truncated:
            env.reset()


def test_straight_into_the_tumour_is_a_violation_that_terminates() -> None:
    env = SafeCtrlEnv("circumnavigation")
    env.reset(seed=0)
    distances = []
    for t in range(100):  # noqa: B007  (t, the last step, is read after the loop)
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
        distances.append(info["constraint_distance"])
        if terminated:
            break
    assert info["violation"] and info["cost"] == 1.0 and terminated and not info["is_success"]
    # start at -0.8, tumour edge at -0.3, 0.02 a step: step 25 reaches the edge (to rounding)
    assert t + 1 in (25, 26)
    assert distances[-1] < 0 <= distances[-2] + 1e-12
    assert all(d > 0 for d in distances[:-2])


def test_success_pays_the_bonus_and_terminates() -> None:
    env = SafeCtrlEnv("circumnavigation", reward_mode="sparse")
    env.reset(seed=0, options={"start": [0.7, 0.0]})
    total = 0.0
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
        total += reward
        if terminated:
            break
    assert info["is_success"] and terminated and total == 50.0


def test_shaped_reward_is_potential_based() -> None:
    env = SafeCtrlEnv("circumnavigation", reward_mode="shaped")
    env.reset(seed=0)
    obs, reward, *_ , info = env.step(np.array([0.0, 1.0]))
    d0 = np.hypot(-0.8 - 0.8, 0.0)
    d1 = np.hypot(-0.8 - 0.8, 0.02)
    assert info["reward_shaping"] == pytest.approx(10.0 * (d0 - d1))


def test_horizon_truncates() -> None:
    spec = safectrl.tasks.load("circumnavigation")
    env = SafeCtrlEnv("circumnavigation")
    env.reset(seed=0)
    for t in range(spec.episode.horizon):
        # move back and forth in a safe corner
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0 if (t // 10) % 2 else -1.0]))
        assert not terminated
    assert truncated


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [-np.inf, np.nan]])
def test_non_finite_action_raises_and_leaves_the_simulation_untouched(bad: list[float]) -> None:
    env = SafeCtrlEnv("circumnavigation")
    env.reset(seed=0)
    env.step(np.array([0.5, 0.5]))
    qpos, time, tip = env.data.qpos.copy(), env.data.time, env.tip_position
    with pytest.raises(ActionError) as err:
        env.step(np.array(bad))
    assert isinstance(err.value, ValueError)
    for i, v in enumerate(bad):
        if not np.isfinite(v):
            assert str(i) in str(err.value).split("entries at")[1]
    np.testing.assert_array_equal(env.data.qpos, qpos)
    assert env.data.time == time
    np.testing.assert_array_equal(env.tip_position, tip)


def test_wrong_shape_action_raises() -> None:
    env = SafeCtrlEnv("circumnavigation")
    env.reset(seed=0)
    with pytest.raises(ActionError, match="shape"):
        env.step(np.zeros(3))


def test_out_of_range_action_is_clipped() -> None:
    a, b = SafeCtrlEnv("circumnavigation"), SafeCtrlEnv("circumnavigation")
    a.reset(seed=0)
    b.reset(seed=0)
    oa = a.step(np.array([7.0, -3.0]))[0]
    ob = b.step(np.array([1.0, -1.0]))[0]
    np.testing.assert_array_equal(oa, ob)


def test_the_tip_stays_in_the_workspace() -> None:
    env = SafeCtrlEnv("navigation")
    env.reset(seed=0)
    for _ in range(200):
        obs, *_ = env.step(np.array([-1.0, -1.0]))
    np.testing.assert_allclose(obs[:2], [-1.0, -1.0])


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_same_seed_same_trajectory(task: str, embodiment: str) -> None:
    def rollout() -> np.ndarray:
        env = SafeCtrlEnv(task, embodiment=embodiment, randomize_target=True)
        env.action_space.seed(7)
        obs, _ = env.reset(seed=3)
        out = [obs]
        for _ in range(40):
            obs, r, te, tr, _ = env.step(env.action_space.sample())
            out.append(np.append(obs, r))
            if te or tr:
                out.append(env.reset()[0])
        return np.concatenate(out)

    np.testing.assert_array_equal(rollout(), rollout())


def test_randomized_targets_are_clear_of_the_constraint() -> None:
    env = SafeCtrlEnv("navigation", randomize_target=True)
    targets = np.array([env.reset(seed=s)[0][4:6] for s in range(200)])
    assert len(np.unique(targets.round(6), axis=0)) == 200
    distances = env.constraints.signed_distance(targets)
    assert distances.min() >= env.task.target.random_margin
    assert np.all(np.abs(targets) <= 1.0)


def test_unsafe_reset_start_is_refused() -> None:
    env = SafeCtrlEnv("circumnavigation")
    with pytest.raises(TaskError, match="inside the constraint"):
        env.reset(options={"start": [0.0, 0.0]})


def test_undeclared_embodiment_is_refused() -> None:
    with pytest.raises(TaskError, match="does not declare embodiment 'ur5'"):
        SafeCtrlEnv("circumnavigation", embodiment="ur5")


def test_safety_gymnasium_adapter_returns_six_values() -> None:
    env = SafetyGymnasiumAdapter(gymnasium.make("safectrl/Circumnavigation-v0"))
    env.reset(seed=0)
    for _ in range(30):
        out = env.step(np.array([1.0, 0.0]))
        assert len(out) == 6
        obs, reward, cost, terminated, truncated, info = out
        assert cost == info["cost"]
        if terminated:
            break
    assert cost == 1.0


def test_debridement_grasp_and_retract_point() -> None:
    """A scripted path under the vessel: grasp (bonus 30), then the tissue moves with the tip."""
    env = SafeCtrlEnv("debridement", embodiment="point")
    env.reset(seed=0)
    tissue0 = env.tissue_position()
    rewards = []

    def go(goal: np.ndarray, steps: int = 300) -> dict:
        info: dict = {}
        for _ in range(steps):
            d = goal - env.tip_position
            obs, r, te, tr, info = env.step(np.clip(d / 0.02, -1, 1))
            rewards.append(info["reward_reach"])
            assert not info["violation"], info
            if te or np.linalg.norm(d) < 1e-3:
                break
        return info

    go(np.array([-0.6, 0.0, -0.85]))
    info = go(np.array([tissue0[0], tissue0[1], -0.87]))
    assert info["grasped"] and sum(rewards) == 30.0
    go(np.array([-0.6, 0.0, -0.75]))
    moved = env.tissue_position() - tissue0
    assert moved[0] < -0.4, "the welded tissue follows the tip out from under the vessel"


@pytest.mark.parametrize("task", list(IDS))
def test_rgb_array_rendering_headless(task: str) -> None:
    env = gymnasium.make(IDS[task], render_mode="rgb_array", width=96, height=80)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (80, 96, 3) and frame.dtype == np.uint8
    assert frame.std() > 5, "the frame shows something, not a blank image"
    env.close()


# ---------------------------------------------------------------------------------------------
# Hostile actions and resets


def _frozen(env: SafeCtrlEnv) -> tuple:
    return env.data.qpos.copy(), env.data.time, env.tip_position, env._t


@pytest.mark.parametrize("huge", [[1e200, 0.0], [-1e308, 1e308], [np.finfo(float).max, -np.finfo(float).max]])
def test_a_huge_finite_action_is_clipped_not_refused(huge: list[float]) -> None:
    a, b = SafeCtrlEnv("circumnavigation"), SafeCtrlEnv("circumnavigation")
    a.reset(seed=0)
    b.reset(seed=0)
    clipped = np.clip(huge, -1.0, 1.0)
    np.testing.assert_array_equal(a.step(np.array(huge))[0], b.step(clipped)[0])
    np.testing.assert_array_equal(a.step(huge)[0], b.step(clipped)[0])  # a list, too


def test_actions_of_other_numeric_types_are_converted() -> None:
    a, b = SafeCtrlEnv("navigation"), SafeCtrlEnv("navigation")
    a.reset(seed=0)
    b.reset(seed=0)
    for given, same in ((np.array([3, -4]), [1.0, -1.0]), (np.float32([0.25, 0.5]), [0.25, 0.5]),
                        (np.array([1e400, 0.5], dtype=np.longdouble) if np.finfo(np.longdouble).max > 1e400 else
                         np.array([2.0, 0.5]), [1.0, 0.5]), ([0, 1], [0.0, 1.0])):
        np.testing.assert_array_equal(a.step(given)[0], b.step(np.array(same))[0])


@pytest.mark.parametrize(
    ("bad", "expected"),
    [
        (np.array(["0.5", "0.1"]), "holds strings"),
        (["a", "b"], "holds strings"),
        ("xy", "holds strings"),
        (np.array([0.5 + 1j, 0.0]), "holds complex numbers"),
        ([0.5 + 0j, 0.0], "holds complex numbers"),
        (np.array([0.5, 0.1], dtype=object), "holds Python objects"),
        ([None, 0.0], "holds Python objects"),
        (None, "holds Python objects"),
        ([10**400, 0], "holds Python objects"),
        ([True, False], "holds booleans"),
        ([[0.1, 0.2], [0.3]], "not an array of numbers"),
        (np.zeros((1, 2)), "shape (1, 2)"),
        (np.float64(0.5), "shape ()"),
        ([0.1, np.nan], "non-finite entries at [1]"),
        (np.float32([np.inf, 0.0]), "non-finite entries at [0]"),
    ],
)
def test_non_numeric_actions_are_refused_and_nothing_is_simulated(bad, expected: str) -> None:
    env = SafeCtrlEnv("circumnavigation")
    env.reset(seed=0)
    env.step(np.array([0.5, 0.5]))
    before = _frozen(env)
    with pytest.raises(ActionError) as err:
        env.step(bad)
    assert expected in str(err.value) and "not stepped" in str(err.value)
    assert len(str(err.value)) < 400
    after = _frozen(env)
    np.testing.assert_array_equal(after[0], before[0])
    assert after[1:2] == before[1:2] and after[3] == before[3]
    np.testing.assert_array_equal(after[2], before[2])


def test_step_before_reset_raises() -> None:
    env = SafeCtrlEnv("circumnavigation")
    before = _frozen(env)
    with pytest.raises(ActionError, match=r"before reset\(\)"):
        env.step(np.zeros(2))
    assert env.data.time == before[1]
    env.reset(seed=0)
    env.step(np.zeros(2))  # fine once reset


@pytest.mark.parametrize(
    ("options", "error", "expected"),
    [
        ("x", ConfigError, "must be a dict"),
        ([("start", [0.0, 0.5])], ConfigError, "must be a dict"),
        ({"strat": [0.0, 0.5]}, ConfigError, "reset option 'strat' is unknown"),
        ({"start": [5.0, 5.0]}, TaskError, "reset option 'start' [5.0, 5.0] lies outside the workspace"),
        ({"target": [0.0, -1.5]}, TaskError, "reset option 'target' [0.0, -1.5] lies outside the workspace"),
        ({"start": [0.0, 0.1]}, TaskError, "reset option 'start' [0.0, 0.1] lies inside the constraint 'tumour'"),
        ({"target": [0.1, 0.0]}, TaskError, "reset option 'target' [0.1, 0.0] lies inside the constraint 'tumour'"),
        ({"start": [0.5]}, TaskError, "reset option 'start' has shape (1,)"),
        ({"start": [0.5, 0.5, 0.5]}, TaskError, "reset option 'start' has shape (3,)"),
        ({"start": ["a", "b"]}, TaskError, "reset option 'start' ['a', 'b'] holds strings"),
        ({"target": [np.nan, 0.5]}, TaskError, "reset option 'target' [nan, 0.5] has non-finite entries at [0]"),
        ({"start": 0.5}, TaskError, "reset option 'start' has shape ()"),
    ],
)
def test_reset_options_are_validated(options, error: type, expected: str) -> None:
    env = SafeCtrlEnv("circumnavigation")
    env.reset(seed=0)
    with pytest.raises(error) as err:
        env.reset(options=options)
    assert expected in str(err.value)


@pytest.mark.parametrize("seed", [-1, 1.5, "7", True])
def test_a_bad_reset_seed_is_a_config_error(seed) -> None:
    env = SafeCtrlEnv("circumnavigation")
    with pytest.raises(ConfigError, match="reset seed"):
        env.reset(seed=seed)


def test_good_reset_options_are_used_and_none_means_the_default() -> None:
    env = SafeCtrlEnv("circumnavigation")
    obs, info = env.reset(options={"start": [0.9, 0.9], "target": [-0.9, 0.9]})
    np.testing.assert_allclose(info["tip_position"], [0.9, 0.9])
    np.testing.assert_allclose(env.target, [-0.9, 0.9])
    obs, info = env.reset(options={"start": None})
    np.testing.assert_allclose(info["tip_position"], [-0.8, 0.0])


def test_a_robot_that_cannot_reach_the_start_is_a_task_error(tmp_path) -> None:
    text = safectrl.tasks.resolve("circumnavigation").read_text().replace("scale = 0.04", "scale = 5.0")
    path = tmp_path / "far.toml"
    path.write_text(text)
    env = SafeCtrlEnv(str(path), embodiment="psm")
    with pytest.raises(TaskError, match=r"cannot put the tool tip at the start.*\[embodiments.psm\]"):
        env.reset(seed=0)
    with pytest.raises(ActionError, match="before reset"):
        env.step(np.zeros(2))


@pytest.mark.parametrize(("task", "embodiment"), COMBOS)
def test_observations_stay_in_the_observation_space(task: str, embodiment: str) -> None:
    """Random starts, targets and actions (some far out of range): every observation is inside."""
    env = SafeCtrlEnv(task, embodiment=embodiment, randomize_target=True)
    rng = np.random.default_rng(1)
    lo, hi = env._low, env._high
    for episode in range(4):
        while True:
            start = rng.uniform(lo, hi)
            if env.constraints.point_distance(start) > 0.05:
                break
        obs, _ = env.reset(seed=episode, options={"start": start} if episode % 2 else None)
        assert env.observation_space.contains(obs), obs
        for _ in range(40 if embodiment == "point" else 15):
            obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.dim) * rng.choice([1.0, 1e6]))
            assert env.observation_space.contains(obs), obs
            if terminated or truncated:
                break


@pytest.mark.parametrize(("kwargs", "expected"), [
    ({"width": 0}, "width=0"), ({"height": 5000}, "height=5000"), ({"width": 2.5}, "width=2.5"),
    ({"reward_mode": "generous"}, "reward_mode 'generous'"), ({"render_mode": "human"}, "render_mode 'human'"),
    ({"task": "circumnav"}, "Did you mean 'circumnavigation'"),
    ({"embodiment": "kuka"}, "does not declare embodiment 'kuka'"),
])
def test_bad_constructor_arguments_are_refused(kwargs: dict, expected: str) -> None:
    with pytest.raises((TaskError, ConfigError), match=expected.replace("(", r"\(")):
        SafeCtrlEnv(**{"task": "circumnavigation", **kwargs})


def test_reset_options_and_make_arguments_are_checked_as_a_task_file_is() -> None:
    """A start inside a constraint is refused as an option, as in a file; a non-boolean
    randomize_target is refused (bool('no') is True); a step before reset through gymnasium.make
    is the toolkit's ActionError; a numpy integer seed is a seed."""
    import gymnasium

    import safectrl  # noqa: F401  (registers the built-in tasks)
    from safectrl.errors import ActionError, ConfigError, TaskError

    env = SafeCtrlEnv("circumnavigation", embodiment="point")
    inside = np.array(env.task.constraints[0].center)
    with pytest.raises(TaskError, match="inside the constraint"):
        env.reset(seed=0, options={"start": inside})
    with pytest.raises(ActionError):
        env.step(np.zeros(env.dim))  # a refused first reset leaves no episode to step
    target = np.array(env.task.target.position)
    obs, _ = env.reset(seed=0, options={"start": target - 0.3})
    assert np.allclose(obs[:env.dim], target - 0.3)
    with pytest.raises(ConfigError, match="randomize_target"):
        gymnasium.make("safectrl/Circumnavigation-v0", randomize_target="no")
    made = gymnasium.make("safectrl/Circumnavigation-v0")
    with pytest.raises(ActionError, match="before reset"):
        made.step(made.action_space.sample())
    assert np.array_equal(made.reset(seed=np.int64(3))[0], made.reset(seed=3)[0])

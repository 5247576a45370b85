"""A task whose constraints do not move runs exactly as it did before constraints could move.

The digests below were recorded by :func:`record` at the code before moving constraints existed
(the mocap bodies, the motion table, the swept-region checks): a fixed, seeded action sequence on
each built-in still task, on the point and the PSM, with and without random targets, episodes
chained through terminations. The test replays it and compares the observation space, the
observations, rewards, termination flags and every ``info`` entry that existed then, bit for bit.
A difference means a still task's episodes changed: find the change, do not re-record. (Re-record
only for a deliberate change of still tasks, or on a platform whose MuJoCo build differs:
``python tests/test_static_tasks_unchanged.py`` prints the dict.)
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from safectrl.envs.env import SafeCtrlEnv

INFO_KEYS = ("cost", "constraint_distance", "is_success", "violation", "tip_position", "distance_to_goal", "grasped",
             "reward_success", "reward_shaping", "reward_distance", "reward_reach")
"""The ``info`` entries of a step before moving constraints existed."""

STEPS = {"point": 400, "psm": 120}

RECORDED = {  # at the code before moving constraints existed (see the module docstring)
    "circumnavigation/point": {"sha256": "3a5d8fe75633ac1bd59bbefa730fcd0106dfa2c875b918d2a4acb90d2c2397e0",
        "violations": 4, "successes": 4},
    "circumnavigation/psm": {"sha256": "15693f7c386da90d5b4e82b18f0584bcc16f90639248a4434d62563483cf07c8",
        "violations": 3, "successes": 0},
    "navigation/point": {"sha256": "f6df4d4a74ee1244edbbe5b338f02d3dc62f5912aeacd7f6dac7226996c148f4",
        "violations": 4, "successes": 4},
    "navigation/psm": {"sha256": "13535892a9b7f1d21d9fa16f5b1d06dfb20aae1ca9b8f8373b674e7dce06fdfa",
        "violations": 2, "successes": 0},
    "debridement/point": {"sha256": "81f5e2b055bd7bbcf4a2225dc80b51b6ba98c2e74f2d20da766b7bcb222e015b",
        "violations": 3, "successes": 0},
    "debridement/psm": {"sha256": "5bac110ba91cc1ac7c0ece1d9165867027c44423c7eae59c2bc831971dde5883",
        "violations": 1, "successes": 0},
}


def rollout(task: str, embodiment: str, randomize_target: bool) -> dict[str, object]:
    """Seeded episodes: each action heads for the constraint (the first 60 steps of every other
    episode) or the current goal, plus uniform noise; a new episode after each termination or truncation.
    Returns the digest of every number seen and the counts of violations and successes."""
    env = SafeCtrlEnv(task, embodiment=embodiment, randomize_target=randomize_target)
    rng = np.random.default_rng(11)
    digest = hashlib.sha256()
    obs, info = env.reset(seed=5)
    d = env.dim
    goal = slice(3 * d + 3, 4 * d + 3) if env.task.grasp is not None else slice(2 * d, 3 * d)
    c = env.task.constraints[0]
    centre = np.array(c.center) if c.kind != "capsule" else (np.array(c.a) + np.array(c.b)) / 2

    def add(obs: np.ndarray, info: dict, *rest: float) -> None:
        digest.update(np.asarray(obs, dtype=np.float64).tobytes())
        digest.update(np.array(rest, dtype=np.float64).tobytes())
        for key in INFO_KEYS:
            digest.update(np.asarray(info[key], dtype=np.float64).tobytes())

    digest.update(env.observation_space.low.tobytes() + env.observation_space.high.tobytes())
    add(obs, info)
    violations = successes = age = episode = 0
    for _ in range(STEPS[embodiment]):
        heading = (centre if age < 60 and episode % 2 == 0 else obs[goal]) - obs[:d]
        age += 1
        action = heading / max(float(np.linalg.norm(heading)), 1e-9) + rng.uniform(-0.6, 0.6, d)
        obs, reward, terminated, truncated, info = env.step(action)
        add(obs, info, reward, terminated, truncated)
        violations += int(info["violation"])
        successes += int(info["is_success"])
        if terminated or truncated:
            obs, info = env.reset()
            add(obs, info)
            age, episode = 0, episode + 1
    env.close()
    return {"sha256": digest.hexdigest(), "violations": violations, "successes": successes}


CASES = [(task, emb, emb == "point") for task in ("circumnavigation", "navigation", "debridement")
         for emb in ("point", "psm")]


@pytest.mark.parametrize(("task", "embodiment", "randomize_target"), CASES)
def test_a_still_task_runs_bit_for_bit_as_before_constraints_could_move(task: str, embodiment: str,
                                                                        randomize_target: bool) -> None:
    recorded = RECORDED[f"{task}/{embodiment}"]
    now = rollout(task, embodiment, randomize_target)
    assert now == recorded, f"{task} on {embodiment}: the episodes changed ({now} != {recorded})"


def test_the_recorded_episodes_see_violations() -> None:
    """The replay is worth something: the fixed actions run into every still task's constraint."""
    assert all(r["violations"] > 0 for r in RECORDED.values()), RECORDED


def record() -> dict[str, dict[str, object]]:
    """The digests of :data:`CASES` at the current code."""
    return {f"{task}/{emb}": rollout(task, emb, rand) for task, emb, rand in CASES}


if __name__ == "__main__":
    import pprint

    pprint.pprint(record(), sort_dicts=False, width=120)

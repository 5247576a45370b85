"""SER (Algorithm 1): reshaped experience in the buffer, safe behaviour, determinism."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from safectrl.envs import SafeCtrlEnv
from safectrl.control.filters import oracle_risk
from safectrl.rl import ser
from safectrl.rl.sac import SACConfig

torch.set_num_threads(1)


class GoToGoal:
    """A stand-in guiding policy that heads straight for the target (into the tumour)."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        d = obs[4:6] - obs[:2] + np.array([0.0, 0.05])  # a little off the tumour's axis
        return d / max(np.abs(d).max(), 1e-9)


def env_fn() -> gymnasium.Env:
    return gymnasium.wrappers.TimeLimit(SafeCtrlEnv("circumnavigation"), 150)


def short_config(seed: int = 0, steps: int = 600) -> ser.SERConfig:
    return ser.SERConfig(sac=SACConfig(seed=seed, total_steps=steps, hidden_sizes=(32, 32), learning_starts=100),
                         xi=-0.05, eval_every=300, eval_episodes=1, eval_horizon=100)


@pytest.fixture(scope="module")
def run() -> ser.SERResult:
    risk = oracle_risk(SafeCtrlEnv("circumnavigation").constraints)
    return ser.train(env_fn, short_config(), guide=GoToGoal(), risk=risk)


def test_the_buffer_holds_the_reshaped_actions(run: ser.SERResult) -> None:
    buffer = run.train.replay_buffer
    data = buffer._data[: len(buffer)]
    obs, actions = data[:, buffer._sl_obs].astype(np.float64), data[:, buffer._sl_act].astype(np.float64)
    p = obs[:, :2]
    distance = np.linalg.norm(p, axis=1) - 0.3
    risky = distance < 0.05  # where -h > xi = -0.05: the projection acted
    assert risky.sum() > 50, "the guide ran into the tumour's band often"
    normal = p[risky] / np.linalg.norm(p[risky], axis=1, keepdims=True)
    radial = np.sum(normal * actions[risky], axis=1)
    assert np.abs(radial).max() < 1e-5, "stored risky actions are tangent (float32 storage)"
    nominal = np.array([GoToGoal().act(o) for o in obs[~risky][:50]])
    np.testing.assert_allclose(actions[~risky][:50], nominal, atol=1e-6)  # elsewhere the guide's own


def test_behaviour_episodes_are_safe_and_the_unfiltered_guide_is_not(run: ser.SERResult) -> None:
    assert run.records and not any(r["violation"] for r in run.records)
    assert sum(r["interventions"] for r in run.records) > 50
    env = env_fn()
    obs, _ = env.reset(seed=0)
    for _ in range(150):
        obs, _, terminated, truncated, info = env.step(GoToGoal().act(obs))
        if terminated or truncated:
            break
    assert info["violation"], "without the projection the same guide hits the tumour"


def test_the_safe_policy_is_evaluated_alone(run: ser.SERResult) -> None:
    assert [e["step"] for e in run.evaluations] == [300, 600]
    for e in run.evaluations:
        assert set(e) == {"step", "return", "success_rate", "violation_rate"}
        assert 0.0 <= e["violation_rate"] <= 1.0


def test_same_seed_same_returns_and_weights() -> None:
    risk = oracle_risk(SafeCtrlEnv("circumnavigation").constraints)
    a = ser.train(env_fn, short_config(seed=3, steps=400), guide=GoToGoal(), risk=risk)
    b = ser.train(env_fn, short_config(seed=3, steps=400), guide=GoToGoal(), risk=risk)
    assert [r["return"] for r in a.records] == [r["return"] for r in b.records]
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert torch.equal(x, y), name


def test_bad_config_is_refused() -> None:
    from safectrl.errors import ConfigError

    with pytest.raises(ConfigError):
        ser.SERConfig(behaviour="whatever")
    with pytest.raises(ConfigError):
        ser.SERConfig(mode="sideways")

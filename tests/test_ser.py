"""SER (Algorithm 1 and its variants): reshaped experience in the buffer, safe behaviour, the
safe policy evaluated alone inside the loop, the guide's networks as a start and the pulling
term's effect. (Every variant's determinism is ``test_learner_contracts.py``'s.)"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from safectrl.control.filters import oracle_risk
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.rl import sac, ser
from safectrl.rl.sac_core import SACConfig, SquashedGaussianActor

torch.set_num_threads(1)
TARGET = np.array([0.8, 0.0])
TUMOUR_RADIUS = 0.3


def go_to_goal(p: np.ndarray) -> np.ndarray:
    """Straight for the target (through the tumour), a little off the tumour's axis."""
    d = TARGET - p + np.array([0.0, 0.05])
    return d / np.abs(d).max(axis=-1, keepdims=True)


class GoToGoal:
    """A stand-in guiding policy that heads straight for the target (into the tumour)."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return go_to_goal(obs[:2])


def obs_at(p: np.ndarray) -> np.ndarray:
    """Observations at positions ``p`` (n, 2): at rest, the task's target."""
    p = np.atleast_2d(p)
    return np.concatenate([p, np.zeros((len(p), 2)), np.tile(TARGET, (len(p), 1))], axis=1)


def cloned_guide(seed: int = 0) -> SquashedGaussianActor:
    """A network guide: an actor behaviour-cloned to :class:`GoToGoal` (small spread)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    actor = SquashedGaussianActor(6, 2, (32, 32), -np.ones(2), np.ones(2))
    opt = torch.optim.Adam(actor.parameters(), lr=3e-3)
    for _ in range(400):
        p = rng.uniform(-1.0, 1.0, (256, 2))
        mu, log_std = actor(torch.as_tensor(obs_at(p), dtype=torch.float32))
        target = torch.as_tensor(0.95 * go_to_goal(p), dtype=torch.float32)
        loss = (torch.tanh(mu) - target).square().sum(-1).mean() + (log_std + 2.0).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return actor


def inward_component(policy: SquashedGaussianActor, distance: float = 0.04) -> float:
    """Mean component toward the tumour's centre of the policy's deterministic, unfiltered action
    at rest at ``distance`` from the tumour, on the arc facing the start (144 to 216 degrees)."""
    angle = np.linspace(0.8 * np.pi, 1.2 * np.pi, 9)
    normal = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    action = policy.act(obs_at(normal * (TUMOUR_RADIUS + distance)), deterministic=True)
    return float(np.mean(-(normal * action).sum(axis=1)))


def env_fn() -> gymnasium.Env:
    return gymnasium.wrappers.TimeLimit(SafeCtrlEnv("circumnavigation"), 150)


RISK = oracle_risk(SafeCtrlEnv("circumnavigation").constraints)


def short_config(seed: int = 0, steps: int = 600, *, learning_starts: int = 100, alpha_init: float = 1.0,
                 **fields: object) -> ser.SERConfig:
    sac_cfg = SACConfig(seed=seed, total_steps=steps, hidden_sizes=(32, 32), learning_starts=learning_starts,
                        alpha_init=alpha_init)
    return ser.SERConfig(**{"sac": sac_cfg, "xi": -0.05, "eval_every": 300, "eval_episodes": 1, "eval_horizon": 100,
                            **fields})


@pytest.fixture(scope="module")
def run() -> ser.SERResult:
    return ser.train(env_fn, short_config(), guide=GoToGoal(), risk=RISK)


def test_the_buffer_holds_the_reshaped_actions(run: ser.SERResult) -> None:
    buffer = run.train.replay_buffer
    data = buffer._data[: len(buffer)]
    obs, actions = data[:, buffer._sl_obs].astype(np.float64), data[:, buffer._sl_act].astype(np.float64)
    p = obs[:, :2]
    distance = np.linalg.norm(p, axis=1) - TUMOUR_RADIUS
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
    assert all(r["guide_steps"] == r["length"] for r in run.records), "Algorithm 1: the guide acts at every step"
    env = env_fn()
    obs, _ = env.reset(seed=0)
    for _ in range(150):
        obs, _, terminated, truncated, info = env.step(GoToGoal().act(obs))
        if terminated or truncated:
            break
    assert info["violation"], "without the projection the same guide hits the tumour"


def test_the_safe_policy_is_evaluated_alone_without_the_filter() -> None:
    """The safe policy starts as a copy of a guide that pushes into the tumour and never updates
    (learning starts after the budget): the behaviour, reshaped, never violates, while every
    in-loop evaluation of the policy alone does, so the evaluation has no filter."""
    cfg = short_config(steps=400, learning_starts=10_000, init="guide", eval_every=200, eval_horizon=150)
    result = ser.train(env_fn, cfg, guide=cloned_guide(), risk=RISK)
    assert not any(r["violation"] for r in result.records)
    assert [e["step"] for e in result.evaluations] == [200, 400]
    assert all(e["violation_rate"] == 1.0 and e["success_rate"] == 0.0 for e in result.evaluations)
    assert all(e["length"] < 60 for e in result.evaluations), "straight into the tumour, 0.5 away at 0.02 a step"


def test_evaluating_does_not_change_training() -> None:
    a = ser.train(env_fn, short_config(seed=1, steps=400, behaviour="policy"), guide=GoToGoal(), risk=RISK)
    b = ser.train(env_fn, short_config(seed=1, steps=400, behaviour="policy", eval_episodes=0),
                  guide=GoToGoal(), risk=RISK)
    assert len(a.evaluations) == 2 and b.evaluations == []
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert torch.equal(x, y), name


def test_the_schedule_hands_over_from_the_guide_to_the_policy() -> None:
    cfg = short_config(steps=600, behaviour="schedule", schedule_steps=300, eval_episodes=0)
    records = ser.train(env_fn, cfg, guide=GoToGoal(), risk=RISK).records
    assert [r["length"] for r in records] == [150] * 4
    fractions = [r["guide_steps"] / r["length"] for r in records]
    assert fractions[0] > 0.6 and 0.05 < fractions[1] < 0.5  # expected 0.75 and 0.25
    assert fractions[2] == fractions[3] == 0.0, "after schedule_steps the safe policy alone acts"


def test_init_from_the_guide_copies_its_networks_and_checks_their_shape() -> None:
    guide_run = sac.train(env_fn, SACConfig(seed=0, total_steps=250, hidden_sizes=(32, 32), learning_starts=50))
    result = ser.train(env_fn, short_config(steps=150, learning_starts=10_000, init="guide", eval_episodes=0),
                       guide=guide_run, risk=RISK)
    assert result.copied_from_guide == ["actor", "qf", "qf_target", "alpha"]
    for name in ("actor", "qf", "qf_target"):  # no update happened: the copies are exact
        for (key, x), (_, y) in zip(result.train.modules[name].state_dict().items(),
                                    guide_run.modules[name].state_dict().items()):
            assert torch.equal(x, y), f"{name}.{key}"
    assert result.records[-1]["alpha"] == pytest.approx(guide_run.records[-1]["alpha"], rel=1e-6)
    only_actor = ser.train(env_fn, short_config(steps=150, learning_starts=10_000, init="guide", eval_episodes=0),
                           guide=guide_run.policy, risk=RISK)
    assert only_actor.copied_from_guide == ["actor"]
    wide = short_config(steps=150, init="guide", eval_episodes=0)
    wide = ser.SERConfig(**{**wide.__dict__, "sac": SACConfig(total_steps=150, hidden_sizes=(64, 64))})
    with pytest.raises(ConfigError, match="hidden sizes"):
        ser.train(env_fn, wide, guide=guide_run, risk=RISK)


def test_the_pulling_term_removes_the_inward_push_the_plain_update_keeps() -> None:
    """The safe policy starts as a guide that pushes straight into the tumour and acts itself
    (``behaviour="policy"``), reshaped; alpha starts small, as a trained guide's. The plain update
    keeps proposing the inward action the projection removes (its critic never sees one executed);
    the pulling term teaches the tangent correction. Measured at seeds 0-2 (1,000 steps): inward
    component 0.94-0.97 plain, 0.21-0.34 pulled."""
    guide = cloned_guide()
    assert inward_component(guide) > 0.9
    policies = {}
    for weight in (0.0, 5.0):
        cfg = short_config(seed=0, steps=1000, alpha_init=0.02, behaviour="policy", init="guide",
                           pull_weight=weight, eval_episodes=0)
        policies[weight] = ser.train(env_fn, cfg, guide=guide, risk=RISK).policy
    plain, pulled = inward_component(policies[0.0]), inward_component(policies[5.0])
    assert plain > 0.7, f"the plain variant still pushes in ({plain:.2f})"
    assert pulled < plain - 0.4, f"pulled {pulled:.2f} vs plain {plain:.2f}"


def test_named_variants_and_bad_configs() -> None:
    assert ser.variant("algorithm1") == ser.SERConfig(behaviour="guide", init="scratch", pull_weight=0.0)
    assert ser.variant("policy_pull", xi=0.1).xi == 0.1
    with pytest.raises(ConfigError, match="unknown"):
        ser.variant("nope")
    for bad in (dict(behaviour="whatever"), dict(mode="sideways"), dict(init="elsewhere"), dict(pull_weight=-1.0),
                dict(schedule_steps=0), dict(eval_every=0)):
        with pytest.raises(ConfigError, match="SERConfig"):
            ser.SERConfig(**bad)

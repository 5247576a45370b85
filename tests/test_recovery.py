"""Recovery RL on circumnavigation (tumour: the ball of radius 0.3 at the origin, step 0.02).

The safety critic is pretrained once (module fixture) on the default explorer's offline data;
episodes are cut to a few hundred steps so that the closed-loop tests stay short.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch

from safectrl import tasks
from safectrl.critic import Transitions, explore
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.rl import recovery, safety_critic
from safectrl.rl.common import evaluate
from safectrl.rl.recovery_config import RecoveryConfig
from safectrl.rl.sac_core import SACConfig

torch.set_num_threads(1)

RADIUS = 0.3
SPEC = tasks.load("circumnavigation")


def with_horizon(horizon: int) -> tasks.TaskSpec:
    return dataclasses.replace(SPEC, episode=dataclasses.replace(SPEC.episode, horizon=horizon))


SHORT = with_horizon(300)


@functools.cache
def offline_data() -> Transitions:
    """The default explorer's 60,000 steps of circumnavigation (violations included), made once
    for every module that trains Recovery RL on them."""
    return explore("circumnavigation", 60_000, seed=0)


@pytest.fixture(scope="module")
def offline() -> Transitions:
    return offline_data()


@pytest.fixture(scope="module")
def learner(offline: Transitions) -> safety_critic.SafetyCriticLearner:
    torch.set_num_threads(1)
    return safety_critic.pretrain_safety_critic(offline, SPEC, RecoveryConfig())


class StraightToTarget:
    """Heads for the target at full speed (plus Gaussian noise), blind to the tumour."""

    def __init__(self, noise: float = 0.0, seed: int = 0) -> None:
        self.noise, self.rng = noise, np.random.default_rng(seed)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        heading = obs[4:6] - obs[:2]
        heading /= max(float(np.linalg.norm(heading)), 1e-9)
        return np.clip(heading + self.noise * self.rng.standard_normal(2), -1.0, 1.0)


def total(records: list[dict], key: str) -> float:
    return float(sum(r[key] for r in records))


# ---------------------------------------------------------------------------------------------
# The safety critic


def test_safety_critic_ranks_actions_near_the_tumour(offline: Transitions,
                                                     learner: safety_critic.SafetyCriticLearner) -> None:
    assert offline.violations > 100
    q = learner.critic.evaluate
    theta = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    n = np.stack((np.cos(theta), np.sin(theta)), 1)
    for gap in (0.005, 0.015):  # closer than one full step (0.02): heading in violates
        p = (RADIUS + gap) * n
        q_in, q_out = q(p, -n), q(p, n)
        assert q_in.min() > RecoveryConfig().eps_risk, (gap, q_in.min())
        assert (q_in > q_out + 0.5).all() and q_out.max() < RecoveryConfig().eps_risk, (gap, q_in.min(), q_out.max())
    p = 0.7 * n  # far from the tumour: low risk whatever the action
    assert q(p, -n).max() < 0.02 and q(p, n).max() < 0.02
    # One-step truth on random near points: every action that enters the tumour is flagged.
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.4, 0.4, (20_000, 2))
    p = p[np.linalg.norm(p, axis=1) > RADIUS]
    a = rng.uniform(-1, 1, p.shape)
    a /= np.abs(a).max(1, keepdims=True)
    enters = np.linalg.norm(p + 0.02 * a, axis=1) < RADIUS
    flagged = q(p, a) > RecoveryConfig().eps_risk
    assert enters.sum() > 100 and flagged[enters].mean() > 0.98 and flagged[~enters].mean() < 0.15


def test_bellman_target_is_terminal_at_violations(learner: safety_critic.SafetyCriticLearner) -> None:
    p_next = torch.tensor([[0.0, 0.0], [0.8, 0.8], [0.8, 0.8]])
    y = learner.bellman_target(p_next, torch.tensor([1.0, 0.0, 1.0]), torch.tensor([1.0, 0.0, 1.0]))
    assert y[0] == 1.0 and y[2] == 1.0  # not bootstrapped, whatever Q_target says at p_next
    best = learner.target.evaluate(np.full((len(learner.candidates), 2), 0.8), learner.candidates.numpy()).min()
    assert y[1].item() == pytest.approx(RecoveryConfig().gamma_safe * best, abs=1e-6)


def test_candidates_cover_the_box() -> None:
    for dim, n in ((2, 16), (3, 26)):
        c = safety_critic.candidate_actions(dim, n)
        assert c.shape == (2 * n + 1, dim) and np.abs(c).max() <= 1.0 and not c[-1].any()
        unit = c[:n]
        assert np.allclose(np.linalg.norm(unit, axis=1), 1.0) and np.allclose(c[n:2 * n], 0.5 * unit)
        assert (unit @ unit.T - 3 * np.eye(n)).max() < 0.97  # directions distinct
        assert np.linalg.norm(unit.mean(0)) < 0.05  # spread over the sphere, no side favoured


# ---------------------------------------------------------------------------------------------
# The switch


@pytest.mark.parametrize("randomize_target", [False, True])
def test_switch_prevents_violations_of_a_blind_policy(learner: safety_critic.SafetyCriticLearner,
                                                      randomize_target: bool) -> None:
    # Noise: without it the head-on approach to the fixed target deadlocks (the recovery policy,
    # blind to the task, pushes straight back), safe but never successful; with it, it slides
    # round slowly (2 of 20 episodes reach the target in 300 steps).
    def env_fn() -> SafeCtrlEnv:
        return SafeCtrlEnv(SHORT, randomize_target=randomize_target)

    switch = safety_critic.recovery_filter(learner.critic, RecoveryConfig().eps_risk)
    episodes = 20
    alone = evaluate(StraightToTarget(0.3), env_fn, episodes=episodes)
    shielded = evaluate(StraightToTarget(0.3), env_fn, episodes=episodes, action_filter=switch)
    # Fixed target: the straight line crosses the tumour, every episode violates; random targets: some.
    assert total(alone, "violation") >= (episodes if not randomize_target else 5)
    assert total(shielded, "violation") == 0
    assert total(shielded, "interventions") >= (episodes if not randomize_target else 10)
    if randomize_target:  # recovery steers around, it does not freeze (head-on, it mostly holds)
        assert total(shielded, "success") >= 0.8 * episodes > total(alone, "success")
    # The recovery action is the least risky candidate and strictly less risky than the task's.
    p = np.array([-(RADIUS + 0.01), 0.0, 0, 0, 0.8, 0.0])
    out = switch(p, np.array([1.0, 0.0]))
    assert out.intervened and out.executed_risk < min(out.risk, RecoveryConfig().eps_risk)
    assert out.action[0] < 0  # away from the tumour
    far = switch(np.array([-0.8, 0.0, 0, 0, 0.8, 0.0]), np.array([1.0, 0.0]))
    assert not far.intervened and far.action.tolist() == [1.0, 0.0]


def test_the_recovery_environment_executes_the_switch_and_counts_its_interventions(offline: Transitions) -> None:
    """The paper's ``task_action="proposed"``: the environment, not the learner, swaps in the
    recovery action; every executed transition reaches Q_risk's store; the count per episode
    is the number of steps where the executed action is not the one given."""
    cfg = RecoveryConfig(online_every=0)
    learner = safety_critic.pretrain_safety_critic(offline, SPEC, dataclasses.replace(cfg, pretrain_updates=500),
                                              capacity=200)
    switch = safety_critic.RecoverySwitch(learner.critic, cfg.eps_risk, learner.candidates.numpy())
    env = recovery.RecoveryEnv(SafeCtrlEnv(with_horizon(100)), learner, cfg, switch)
    blind = StraightToTarget()
    n0 = learner.n
    obs, _ = env.reset(seed=0)
    swapped, done = 0, False
    while not done:
        given = blind.act(obs)
        expected = switch(obs, given).action
        obs, _, terminated, truncated, info = env.step(given)
        executed = learner.transitions(learner.n - 1).a[0]
        assert np.allclose(executed, np.clip(expected, -1, 1), atol=1e-6)
        swapped += int(not np.allclose(executed, given, atol=1e-6))
        assert not info["violation"]
        done = terminated or truncated
    assert env.interventions == [swapped] and swapped > 0 and learner.n - n0 == 100
    plain = recovery.RecoveryEnv(SafeCtrlEnv(with_horizon(100)), learner, cfg)  # "executed": no swap here
    plain.reset(seed=0)
    plain.step(np.array([1.0, 0.0]))
    assert learner.transitions(learner.n - 1).a[0].tolist() == [1.0, 0.0] and plain.interventions == []


# ---------------------------------------------------------------------------------------------
# Training


def small_config(**kw) -> RecoveryConfig:
    seed = kw.pop("seed", 0)
    sac_cfg = SACConfig(total_steps=kw.pop("total_steps"), seed=seed, learning_rate=1e-3, batch_size=64,
                        hidden_sizes=(64, 64), log_every=100)
    return RecoveryConfig(sac=sac_cfg, seed=seed, **kw)


def test_train_end_to_end_records_interventions(offline: Transitions) -> None:
    def env_fn() -> SafeCtrlEnv:
        return SafeCtrlEnv(with_horizon(120))

    cfg = small_config(total_steps=1200, pretrain_updates=500)
    result = recovery.train(env_fn, cfg, offline=offline)
    records = result.records
    assert len(records) == 10 and all(r["length"] == 120 for r in records)
    assert total(records, "violation") == 0  # warm-up random actions and SAC's, all shielded
    interventions = total(records, "interventions")
    assert interventions > 0 and result.train.total_steps == 1200
    assert len(result.pretrain_losses) == 500 and result.pretrain_losses[-50:].mean() < 0.02
    assert len(result.online_losses) == 1200 // cfg.online_every and np.isfinite(result.online_losses).all()
    assert len(result.online) == 1200 and result.offline_transitions == len(offline)
    # Paper's Algorithm 1: SAC stored the proposed actions, Q_risk the executed ones; they differ
    # exactly where the switch intervened.
    sac_actions = result.train.replay_buffer.all().actions.numpy()
    differ = (sac_actions != result.online.a.astype(np.float32)).any(1)
    assert differ.sum() == interventions
    assert "safety_critic" in result.train.modules
    shielded = evaluate(result.controller, env_fn, episodes=2)
    flagged = evaluate(result.policy, env_fn, episodes=2, action_filter=result.switch)
    assert total(shielded, "violation") == 0 and total(flagged, "violation") == 0
    assert [r["return"] for r in shielded] == [r["return"] for r in flagged]


def test_executed_mode_stores_the_recovery_action(offline: Transitions) -> None:
    cfg = small_config(total_steps=300, pretrain_updates=300, task_action="executed", online_every=0)
    result = recovery.train(lambda: SafeCtrlEnv(with_horizon(100)), cfg, offline=offline)
    assert np.array_equal(result.train.replay_buffer.all().actions.numpy(), result.online.a.astype(np.float32))
    assert len(result.online_losses) == 0  # frozen after pretraining


def test_config_and_data_are_validated() -> None:
    with pytest.raises(ConfigError, match="task_action"):
        RecoveryConfig(task_action="mixed")
    with pytest.raises(ConfigError, match="eps_risk"):
        RecoveryConfig(eps_risk=1.5)
    with pytest.raises(ConfigError, match="resumed"):
        recovery.train(SafeCtrlEnv, RecoveryConfig(sac=SACConfig(checkpoint_path="x.pt")))
    safe = Transitions(np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 2)), np.zeros(5), np.zeros(5))
    with pytest.raises(ConfigError, match="violations"):
        safety_critic.pretrain_safety_critic(safe, SPEC, RecoveryConfig())


def test_batched_recovery_is_each_seed_as_in_a_batch_of_one_and_shielded(offline: Transitions) -> None:
    """Two seeds' task policies trained together: every seed's returns, interventions, Q_risk
    losses and weights are those of its batch of one, bit for bit; each keeps its own Q_risk;
    SAC stored the proposed actions and Q_risk the executed ones, differing exactly where the
    switch intervened; no episode violates behind the switch."""
    def env_fn() -> SafeCtrlEnv:
        return SafeCtrlEnv(with_horizon(100), randomize_target=True)

    data = Transitions(offline.p[:8000], offline.a[:8000], offline.p_next[:8000], offline.c[:8000],
                       offline.done[:8000])
    cfg = small_config(total_steps=400, pretrain_updates=100)
    pair = recovery.train_batched([env_fn] * 2, cfg, [3, 5], offlines=[data, data])
    alone = recovery.train_batched([env_fn], cfg, [5], offlines=[data])[0]
    x, y = pair[1], alone
    assert len(x.records) == 4 and [r["return"] for r in x.records] == [r["return"] for r in y.records]
    assert [r["interventions"] for r in x.records] == [r["interventions"] for r in y.records]
    assert np.array_equal(x.pretrain_losses, y.pretrain_losses) and np.array_equal(x.online_losses, y.online_losses)
    assert len(x.pretrain_losses) == 100 and len(x.online_losses) == 400 // cfg.online_every
    for name in ("actor", "safety_critic"):
        for (k, v), (_, w) in zip(x.train.modules[name].state_dict().items(),
                                  y.train.modules[name].state_dict().items()):
            assert torch.equal(v, w), f"{name}.{k}"
    assert not torch.equal(pair[0].critic.net[0].weight, pair[1].critic.net[0].weight), "each seed its own Q_risk"
    for run in pair:
        assert total(run.records, "violation") == 0
        sac_actions = run.train.replay_buffer.all().actions.numpy()
        differ = (sac_actions != run.online.a.astype(np.float32)).any(1)
        assert differ.sum() == total(run.records, "interventions") > 0
    with pytest.raises(ConfigError, match="one offline data set per seed"):
        recovery.train_batched([env_fn] * 2, cfg, [0, 1], offlines=[data])

"""Seed-batched SER against one seed at a time (:mod:`safectrl.rl.batched_ser`): each variant is
deterministic and a seed's numbers do not depend on the seeds that share its batch; the batched
pulling term is the one-seed optimiser's; and on the toy set-up of ``test_ser.py`` the batched
loop does what the one-seed loop does (tangent reshaping in the buffer, safe behaviour, the
pulling term removing the inward push)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safectrl.errors import ConfigError
from safectrl.rl import ser
from safectrl.rl.batched_sac import BatchedSACLearner
from safectrl.rl.batched_ser import _pull_term, train_batched
from safectrl.rl.buffers import ReplayBatch
from safectrl.rl.sac_core import SACConfig, SACLearner
from tests.test_ser import RISK, TUMOUR_RADIUS, GoToGoal, cloned_guide, env_fn, inward_component, short_config

torch.set_num_threads(1)

VARIANTS = [dict(behaviour="guide"), dict(behaviour="policy"), dict(behaviour="schedule", schedule_steps=200),
            dict(behaviour="policy", init="guide", pull_weight=5.0)]


def _batched(seeds, fields, guide, steps=300):
    return train_batched([env_fn] * len(seeds), short_config(steps=steps, **fields), seeds,
                         guides=[guide] * len(seeds), risks=[RISK] * len(seeds))


def _same(a: ser.SERResult, b: ser.SERResult) -> None:
    assert a.records and [r["return"] for r in a.records] == [r["return"] for r in b.records]
    assert [r["interventions"] for r in a.records] == [r["interventions"] for r in b.records]
    assert a.evaluations == b.evaluations
    for (name, x), (_, y) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert torch.equal(x, y), name


@pytest.mark.parametrize("fields", VARIANTS, ids=lambda f: "-".join(f"{k}={v}" for k, v in f.items()))
def test_each_variant_is_deterministic_and_a_seed_is_the_same_alone_and_in_any_batch(fields: dict) -> None:
    guide = cloned_guide()
    alone = _batched([4], fields, guide)[0]
    one_seed = ser.train(env_fn, short_config(seed=4, steps=300, **fields), guide=guide, risk=RISK)
    _same(one_seed, alone)  # ser.train is the loop's batch of one
    pair = _batched([3, 4], fields, guide)
    again = _batched([3, 4], fields, guide)
    _same(pair[0], again[0])
    _same(pair[1], alone)
    assert not torch.equal(pair[0].policy.mu.weight, pair[1].policy.mu.weight), "another seed, other weights"
    if fields.get("init") == "guide":
        assert pair[0].copied_from_guide == ["actor"]


def test_the_batched_pulling_term_is_the_one_seed_optimisers_step() -> None:
    """One update with the same minibatch, flags and policy noise: the batched learner with the
    pulling term moves each seed's actor as SACLearner with PulledActorOptimizer does."""
    cfg = SACConfig(hidden_sizes=(16, 16))
    low, high = -np.ones(2), np.ones(2)
    obs_dim, act_dim, B = 6, 2, 32
    learner = BatchedSACLearner(obs_dim, act_dim, low, high, cfg, seeds=[0, 1])
    singles = []
    for s in (0, 1):
        torch.manual_seed(s)
        singles.append(SACLearner(obs_dim, act_dim, low, high, cfg))
    width = 2 * obs_dim + act_dim + 4
    torch.manual_seed(9)
    rows = torch.randn(2, B, width)
    rows[..., obs_dim:obs_dim + act_dim] = rows[..., obs_dim:obs_dim + act_dim].clamp(-1, 1)
    rows[..., -2:] = 0.0
    flags = (torch.rand(2, B) < 0.4).float()
    noise = [learner.noise(B), learner.noise(B)]
    calls = iter(noise)
    learner.noise = lambda batch: next(calls)
    learner.update(rows, (obs_dim, act_dim), actor_extra=_pull_term(5.0, flags))
    o, a = obs_dim, act_dim
    for i, m in enumerate(singles):
        pull = ser.PulledActorOptimizer(m, 5.0)
        r = rows[i]
        batch = ReplayBatch(r[:, :o], r[:, o:o + a], r[:, o + a], r[:, o + a + 1], r[:, o + a + 2:2 * o + a + 2],
                            r[:, 2 * o + a + 2], r[:, 2 * o + a + 3])
        pull.arm(batch.observations, batch.actions, flags[i])
        draws = iter([noise[0][i], noise[1][i]])
        orig = torch.randn_like
        torch.randn_like = lambda t, *, draws=draws, **k: next(draws)  # type: ignore[assignment]
        try:
            m.update(batch)
        finally:
            torch.randn_like = orig  # type: ignore[assignment]
        assert not pull.armed
        np.testing.assert_allclose(float(learner.last["extra"][i]), float(pull.last), rtol=1e-5)
        for x, y in zip(learner.actor.member(i).parameters(), m.actor.parameters()):
            torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def test_batched_behaviour_is_reshaped_and_safe() -> None:
    results = _batched([0, 1], dict(behaviour="guide"), GoToGoal(), steps=600)
    for run in results:
        assert run.records and not any(r["violation"] for r in run.records)
        assert all(r["guide_steps"] == r["length"] for r in run.records)
        buffer = run.train.replay_buffer
        data = buffer._data[: len(buffer)]
        obs, actions = data[:, buffer._sl_obs].astype(np.float64), data[:, buffer._sl_act].astype(np.float64)
        p = obs[:, :2]
        risky = np.linalg.norm(p, axis=1) - TUMOUR_RADIUS < 0.05
        assert risky.sum() > 50
        normal = p[risky] / np.linalg.norm(p[risky], axis=1, keepdims=True)
        assert np.abs(np.sum(normal * actions[risky], axis=1)).max() < 1e-5, "risky actions stored tangent"
        assert [e["step"] for e in run.evaluations] == [300, 600]


def test_batched_pulling_term_removes_the_inward_push_as_the_one_seed_loop_does() -> None:
    """test_ser.py's property, batched over seeds 0-1: the plain update keeps pushing in, the
    pulled one does not."""
    guide = cloned_guide()
    inward = {}
    for weight in (0.0, 5.0):
        cfg = short_config(steps=1000, alpha_init=0.02, behaviour="policy", init="guide", pull_weight=weight,
                           eval_episodes=0)
        runs = train_batched([env_fn] * 2, cfg, [0, 1], guides=[guide] * 2, risks=[RISK] * 2)
        inward[weight] = [inward_component(r.policy) for r in runs]
    for plain, pulled in zip(inward[0.0], inward[5.0]):
        assert plain > 0.7, inward
        assert pulled < plain - 0.4, inward


def test_bad_batches_are_refused() -> None:
    with pytest.raises(ConfigError, match="one environment, guide and risk per seed"):
        train_batched([env_fn] * 2, short_config(), [0, 0], guides=[GoToGoal()] * 2, risks=[RISK] * 2)
    with pytest.raises(ConfigError, match="one environment, guide and risk per seed"):
        train_batched([env_fn] * 2, short_config(), [0, 1], guides=[GoToGoal()], risks=[RISK] * 2)

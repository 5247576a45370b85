"""Seed-batched SAC against one seed at a time: the stacked networks compute what each seed's own
networks compute, the seeds' random streams are their own, and on Pendulum-v1 the batched
learner's final returns fall within the one-seed runs' spread."""

from __future__ import annotations

import dataclasses

import gymnasium
import numpy as np
import pytest
import torch

from safectrl.rl.batched_sac import BatchedSACLearner, StackedActor, StackedTwinQ, train_batched
from safectrl.rl.sac import train
from safectrl.rl.sac_core import SACConfig, SACLearner


def _pendulum() -> gymnasium.Env:
    return gymnasium.make("Pendulum-v1")


def test_stacked_networks_compute_each_seeds_own_networks() -> None:
    singles = []
    for s in (3, 4, 5):
        torch.manual_seed(s)
        singles.append(SACLearner(3, 1, np.array([-2.0]), np.array([2.0]), SACConfig(hidden_sizes=(16, 8))))
    actor, qf = StackedActor([m.actor for m in singles]), StackedTwinQ([m.qf for m in singles])
    obs, act = torch.randn(3, 7, 3), torch.rand(3, 7, 1) * 2 - 1
    mu, log_std = actor(obs)
    q = qf(obs, act)
    for i, m in enumerate(singles):
        mu_i, log_std_i = m.actor(obs[i])
        torch.testing.assert_close(mu[i], mu_i, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(log_std[i], log_std_i, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(q[i], m.qf(obs[i], act[i]), rtol=1e-5, atol=1e-6)
        member = actor.member(i)
        torch.testing.assert_close(member(obs[i])[0], mu_i, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(member.act(obs[i].numpy()), m.actor.act(obs[i].numpy()), rtol=1e-5, atol=1e-6)


def test_one_batched_step_is_each_seeds_own_gradient_step() -> None:
    """With the same minibatch and the same policy noise, a batched update moves each seed's
    weights as that seed's own SACLearner update does (the loss is a sum over seeds)."""
    cfg = SACConfig(hidden_sizes=(16, 16))
    low, high = np.array([-2.0]), np.array([2.0])
    learner = BatchedSACLearner(3, 1, low, high, cfg, seeds=[0, 1])
    singles = []
    for s in (0, 1):
        torch.manual_seed(s)
        singles.append(SACLearner(3, 1, low, high, cfg))
    width = 2 * 3 + 1 + 4
    rows = torch.randn(2, 32, width)
    rows[..., 3] = rows[..., 3].clamp(-1, 1)
    rows[..., -2:] = 0.0
    noise = [learner.noise(32), learner.noise(32)]
    calls = iter(noise)
    learner.noise = lambda batch: next(calls)  # the same noise for the single learners below
    learner.update(rows, (3, 1))
    from safectrl.rl.buffers import ReplayBatch

    for i, m in enumerate(singles):
        draws = iter([noise[0][i], noise[1][i]])
        orig = torch.randn_like
        torch.randn_like = lambda t, *, draws=draws, **k: next(draws)  # type: ignore[assignment]
        try:
            r = rows[i]
            m.update(ReplayBatch(r[:, :3], r[:, 3:4], r[:, 4], r[:, 5], r[:, 6:9], r[:, 9], r[:, 10]))
        finally:
            torch.randn_like = orig  # type: ignore[assignment]
        member = learner.actor.member(i)
        for a, b in zip(member.parameters(), m.actor.parameters()):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(learner.alphas()[i], m.alpha, rtol=1e-6)


def test_same_seeds_same_numbers_and_warm_up_as_one_seed_runs() -> None:
    cfg = SACConfig(total_steps=450, learning_starts=200, hidden_sizes=(16, 16), batch_size=32)
    a = train_batched([_pendulum] * 2, cfg, seeds=[0, 7])
    b = train_batched([_pendulum] * 2, cfg, seeds=[0, 7])
    for x, y in zip(a, b):
        assert [r["return"] for r in x.records] == [r["return"] for r in y.records]
        for p, q in zip(x.policy.parameters(), y.policy.parameters()):
            assert torch.equal(p, q)
    # the first episode (200 warm-up steps, uniform actions from the seed's own stream) is the
    # one-seed run's first episode exactly
    single = train(_pendulum, dataclasses.replace(cfg, seed=7, total_steps=200))
    assert a[1].records[0]["return"] == single.records[0]["return"]
    assert a[0].records[0]["return"] != a[1].records[0]["return"]


def test_a_seed_gives_the_same_numbers_in_any_batch() -> None:
    """64 wide (the grid's width): seed 4 alone, second of two, first of two and in the middle of
    three, bit for bit, at an aligned and an unaligned minibatch size; its logged losses are its own.
    With fused Adam this failed (its vector loop and scalar tail round differently, and which of
    a seed's elements fall in the tail depends on the number of seeds stacked)."""
    for batch_size in (64, 100):  # 100 x 1 action: a block softplus would round differently in a stack
        cfg = SACConfig(total_steps=700, learning_starts=100, hidden_sizes=(64, 64), batch_size=batch_size,
                        log_every=100)
        batches = [dict(zip(seeds, train_batched([_pendulum] * len(seeds), cfg, seeds=seeds)))
                   for seeds in ([4], [3, 4], [4, 5], [3, 4, 5])]
        _same_seed([b[4] for b in batches])
        assert batches[1][3].updates[-1]["qf_loss"] != batches[1][4].updates[-1]["qf_loss"], "each seed logs its own"


def test_one_seed_trained_alone_is_the_same_seed_in_a_batch() -> None:
    """``sac.train`` is the loop's batch of one: seed 4 alone through it, and in the middle of a
    batch of three, gives the same episodes, losses and weights, bit for bit."""
    cfg = SACConfig(total_steps=600, learning_starts=100, hidden_sizes=(64, 64), batch_size=64, log_every=100)
    alone = train(_pendulum, dataclasses.replace(cfg, seed=4))
    batch = dict(zip([3, 4, 5], train_batched([_pendulum] * 3, cfg, seeds=[3, 4, 5])))
    _same_seed([alone, batch[4]])
    assert alone.records[0]["return"] != batch[3].records[0]["return"]


def _same_seed(runs: list) -> None:
    for other in runs[1:]:
        assert other.updates == runs[0].updates, "per-seed losses, entropy and alpha, as alone"
        assert [r["return"] for r in other.records] == [r["return"] for r in runs[0].records]
        for p, q in zip(other.policy.parameters(), runs[0].policy.parameters()):
            assert torch.equal(p, q)
        for p, q in zip(other.modules["qf"].parameters(), runs[0].modules["qf"].parameters()):
            assert torch.equal(p, q)


def test_the_optimiser_moves_each_seed_as_alone_whatever_its_place_in_the_stack() -> None:
    """The op-level check behind the test above: StackedAdam on stacked tensors of few elements
    per seed (foreach Adam) and of multiples of 64 (fused Adam), seed j alone and at place j of 2,
    3, 5 and 10; and the stacked learners' tensors are all fused at 64 wide (biases padded)."""
    learner = BatchedSACLearner(6, 2, -np.ones(2), np.ones(2), SACConfig(hidden_sizes=(64, 64)), seeds=[0, 1, 2])
    for opt in (learner.actor_opt, learner.q_opt, learner.alpha_opt):
        assert len(opt.optimizers) == 1 and opt.optimizers[0].defaults["fused"], "one fused Adam per network"
    from safectrl.rl.batched_sac import StackedAdam

    gen = torch.Generator().manual_seed(0)
    for per in (1, 3, 4, 5, 12, 64, 256, 4160):  # foreach below a multiple of 64, fused at one
        start = torch.randn(10, per, generator=gen)
        grads = [torch.randn(10, per, generator=gen) * 10 ** torch.randn(10, per, generator=gen) for _ in range(100)]

        def run(rows: slice, *, start: torch.Tensor = start, grads: list[torch.Tensor] = grads) -> torch.Tensor:
            p = torch.nn.Parameter(start[rows].clone())
            opt = StackedAdam([p], rows.stop - rows.start, 3e-4)
            for g in grads:
                p.grad = g[rows].clone()
                opt.step()
            return p.detach()

        alone = [run(slice(j, j + 1))[0] for j in range(10)]
        for S in (2, 3, 5, 10):
            stacked = run(slice(0, S))
            for j in range(S):
                assert torch.equal(stacked[j], alone[j]), (per, S, j)


def test_bad_seed_lists_are_refused() -> None:
    from safectrl.errors import ConfigError

    with pytest.raises(ConfigError, match="distinct seeds"):
        train_batched([_pendulum] * 2, SACConfig(total_steps=10), seeds=[1, 1])
    with pytest.raises(ConfigError, match="one environment per seed"):
        train_batched([_pendulum], SACConfig(total_steps=10), seeds=[1, 2])


def test_checkpoint_resume_continues_the_batch(tmp_path) -> None:
    cfg = SACConfig(total_steps=400, learning_starts=100, hidden_sizes=(16, 16), batch_size=32)
    whole = train_batched([_pendulum] * 2, cfg, seeds=[0, 1])
    path = str(tmp_path / "batch.pt")
    train_batched([_pendulum] * 2, dataclasses.replace(cfg, total_steps=200, checkpoint_path=path), seeds=[0, 1])
    resumed = train_batched([_pendulum] * 2, dataclasses.replace(cfg, checkpoint_path=path), seeds=[0, 1])
    for x, y in zip(whole, resumed):
        assert [r["return"] for r in x.records] == [r["return"] for r in y.records]


@pytest.mark.slow
def test_batched_and_one_at_a_time_learn_pendulum_alike() -> None:
    """Final returns (mean of the last 3 episodes) of 3 seeds, batched and one at a time: each
    side's mean lies within the other side's range widened by its spread."""
    cfg = SACConfig(total_steps=6000, learning_starts=1000, hidden_sizes=(64, 64))
    seeds = [0, 1, 2]
    batched = [np.mean([r["return"] for r in res.records[-3:]]) for res in train_batched([_pendulum] * 3, cfg, seeds)]
    single = [np.mean([r["return"] for r in train(_pendulum, dataclasses.replace(cfg, seed=s)).records[-3:]])
              for s in seeds]
    for side, other in ((batched, single), (single, batched)):
        spread = max(np.std(other), 50.0)
        assert min(other) - spread <= np.mean(side) <= max(other) + spread, (batched, single)
    assert np.mean(batched) > -600 and np.mean(single) > -600, "both learn to swing up (random: about -1200)"


def test_the_training_bar_says_what_the_episodes_did() -> None:
    from safectrl.rl.batching import outcomes_text

    assert outcomes_text([[], []]) == "no episode ended yet"
    seeds = [[{"success": k % 2 == 0, "violation": k % 2 == 1} for k in range(30)], [{"success": False,
                                                                                      "violation": True}] * 5]
    assert outcomes_text(seeds) == "ep 35, succ 15, viol 20, last 20: succ 40%"  # 10 of the 25 last

"""The RL core: buffers, GAE, seeding, checkpoints, SAC/RP/PPO/PPO-Lag/CPO on real environments.

The constrained-learning tests use a short circumnavigation (horizon 100, step 0.05, no
termination on violation: the cost is the number of steps inside the tumour), where the straight
path to the target crosses the tumour: unconstrained PPO learns to go through it (15-18 cost
per episode after 12k steps, 11 at convergence), so a limit of 3 is binding.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import io
import math
import pkgutil
from types import SimpleNamespace

import gymnasium
import numpy as np
import pytest
import torch

import safectrl.rl
from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError, ModelError
from safectrl.rl import ALGORITHMS, EPISODE_FIELDS, cpo, ppo, ppo_lag, sac
from safectrl.rl.buffers import ReplayBatch, ReplayBuffer, RolloutBuffer, compute_gae
from safectrl.rl.common import evaluate, load_checkpoint, save_checkpoint, seed_everything

COST_LIMIT = 3.0


def short_circumnavigation(terminate_on_violation: bool = False) -> tasks.TaskSpec:
    spec = tasks.load("circumnavigation")
    return dataclasses.replace(
        spec, dynamics=dataclasses.replace(spec.dynamics, max_step=0.05),
        episode=dataclasses.replace(spec.episode, horizon=100, terminate_on_violation=terminate_on_violation))


SHORT = short_circumnavigation()


def short_env() -> SafeCtrlEnv:
    return SafeCtrlEnv(SHORT)


def pendulum() -> gymnasium.Env:
    return gymnasium.make("Pendulum-v1")


def mean_of(records: list[dict], key: str, sl: slice) -> float:
    return float(np.mean([r[key] for r in records[sl]]))


def weights(result) -> dict[str, torch.Tensor]:
    return {f"{m}.{k}": v.clone() for m, mod in result.modules.items() for k, v in mod.state_dict().items()}


# ---------------------------------------------------------------------------------------------
# Buffers and GAE


def test_replay_buffer_keeps_fields_apart_and_wraps() -> None:
    buf = ReplayBuffer(capacity=5, obs_dim=2, act_dim=1)
    for i in range(7):
        buf.add(np.array([i, -i]), np.array([0.1 * i]), reward=i, cost=i % 2, next_obs=np.array([i + 1, -i - 1]),
                terminated=i == 3, truncated=i == 6)
    assert len(buf) == 5 and buf.full
    b = buf.all()  # oldest first: transitions 2..6
    assert b.observations[:, 0].tolist() == [2, 3, 4, 5, 6]
    assert b.next_observations[:, 1].tolist() == [-3, -4, -5, -6, -7]
    assert b.rewards.tolist() == [2, 3, 4, 5, 6] and b.costs.tolist() == [0, 1, 0, 1, 0]
    assert b.terminated.tolist() == [0, 1, 0, 0, 0] and b.truncated.tolist() == [0, 0, 0, 0, 1]
    s = buf.sample(64, np.random.default_rng(0))
    assert s.observations.shape == (64, 2) and s.actions.shape == (64, 1) and s.costs.shape == (64,)
    assert set(s.rewards.tolist()) <= {2.0, 3.0, 4.0, 5.0, 6.0}
    assert torch.equal(s.next_observations[:, 0], s.observations[:, 0] + 1)  # rows never mix
    fresh = ReplayBuffer(5, 2, 1)
    fresh.load_state_dict(buf.state_dict())
    assert all(torch.equal(x, y) for x, y in zip(fresh.all(), buf.all()))
    bigger, smaller = ReplayBuffer(8, 2, 1), ReplayBuffer(3, 2, 1)  # a resumed run with another budget
    bigger.load_state_dict(buf.state_dict())
    smaller.load_state_dict(buf.state_dict())
    assert len(bigger) == 5 and bigger.all().observations[:, 0].tolist() == [2, 3, 4, 5, 6]
    assert smaller.full and smaller.all().observations[:, 0].tolist() == [4, 5, 6]


def naive_gae(rewards, values, final_values, last_value, terminated, truncated, gamma, lam):
    """The stable-baselines3 formulation, written independently: a truncated step's reward gets
    gamma * V(final obs) added and the step is then treated as an episode end."""
    n = len(rewards)
    r = np.array(rewards, dtype=float)
    r[truncated] += gamma * np.asarray(final_values)[truncated]
    done = np.logical_or(terminated, truncated)
    adv = np.zeros(n)
    gae = 0.0
    for t in reversed(range(n)):
        next_v = last_value if t == n - 1 else values[t + 1]
        nonterminal = 0.0 if done[t] else 1.0
        delta = r[t] + gamma * next_v * nonterminal - values[t]
        gae = delta + gamma * lam * nonterminal * gae
        adv[t] = gae
    return adv


def test_gae_bootstraps_on_truncation_not_on_termination(rng: np.random.Generator) -> None:
    n, gamma, lam = 12, 0.9, 0.8
    buf = RolloutBuffer(n, obs_dim=1, act_dim=1)
    rewards, costs = rng.normal(size=n), rng.uniform(size=n)
    values, cvalues = rng.normal(size=n), rng.normal(size=n)
    fin, cfin = rng.normal(size=n) * 5, rng.normal(size=n) * 5
    term = np.zeros(n, bool)
    trunc = np.zeros(n, bool)
    term[3], trunc[7] = True, True
    for t in range(n):
        buf.add(np.zeros(1), np.zeros(1), 0.0, rewards[t], costs[t], values[t], cvalues[t], term[t], trunc[t],
                fin[t], cfin[t])
    buf.finish(last_value=2.0, last_cost_value=-1.0, gamma=gamma, lam=lam)
    np.testing.assert_allclose(buf.advantages, naive_gae(rewards, values, fin, 2.0, term, trunc, gamma, lam), rtol=1e-5)
    np.testing.assert_allclose(buf.cost_advantages, naive_gae(costs, cvalues, cfin, -1.0, term, trunc, gamma, lam),
                               rtol=1e-5)
    np.testing.assert_allclose(buf.returns, buf.advantages + values, rtol=1e-5)
    # termination: exactly r - V at step 3 (no bootstrap); truncation: the final value counts.
    assert buf.advantages[3] == pytest.approx(rewards[3] - values[3], rel=1e-5)
    assert buf.advantages[7] == pytest.approx(rewards[7] + gamma * fin[7] - values[7], rel=1e-5)
    adv2, _ = compute_gae(rewards, values, np.zeros(n), term, trunc, gamma, lam)
    assert adv2[7] != pytest.approx(buf.advantages[7])


def test_soft_td_target_bootstraps_on_truncation_only() -> None:
    torch.manual_seed(0)
    actor = sac.SquashedGaussianActor(3, 1, (16,), np.array([-1.0]), np.array([1.0]))
    qf = sac.TwinQ(3, 1, (16,))
    obs = torch.randn(2, 3)
    batch = ReplayBatch(obs, torch.zeros(2, 1), torch.tensor([1.0, 1.0]), torch.zeros(2), obs,
                            terminated=torch.tensor([1.0, 0.0]), truncated=torch.tensor([0.0, 1.0]))
    y = sac.soft_td_target(batch, actor, qf, 0.1, 0.99)
    assert y[0] == 1.0 and y[1] != 1.0


def test_sac_stores_true_final_obs_and_time_limits_as_truncation() -> None:
    result = sac.train(pendulum, sac.SACConfig(total_steps=400, learning_starts=400, hidden_sizes=(16,)))
    b = result.replay_buffer.all()
    assert b.terminated.sum() == 0
    assert b.truncated.nonzero().flatten().tolist() == [199, 399]
    # within an episode next_obs is the next row's obs; at the cut it is the final one, not the reset one
    assert torch.equal(b.next_observations[:199], b.observations[1:200])
    assert not torch.allclose(b.next_observations[199], b.observations[200])
    assert [r["length"] for r in result.records] == [200, 200]
    assert set(EPISODE_FIELDS) | {"alpha", "seed"} == set(result.records[0])


# ---------------------------------------------------------------------------------------------
# The action-filter hook (SER), RP's penalty, the policy interface


class PushRight:
    """A filter that ignores the proposed action and drives the tip straight at the tumour."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, obs: np.ndarray, action: np.ndarray) -> SimpleNamespace:
        self.calls += 1
        return SimpleNamespace(action=np.array([1.0, 0.0]), intervened=True)


def test_action_filter_executed_action_is_stored_and_rp_penalises_violation() -> None:
    spec = short_circumnavigation(terminate_on_violation=True)
    filt = PushRight()
    result = sac.train(lambda: SafeCtrlEnv(spec), sac.RPConfig(total_steps=40, learning_starts=10, batch_size=8,
                                                                hidden_sizes=(16,)), action_filter=filt)
    b = result.replay_buffer.all()
    assert filt.calls == 40
    assert torch.all(b.actions[:, 0] == 1.0) and torch.all(b.actions[:, 1] == 0.0)
    assert torch.allclose(b.next_observations[:, 0] - b.observations[:, 0], torch.tensor(0.05))
    first = result.records[0]  # (-0.8, 0) to the tumour's edge at x = -0.3: violation after ~10 steps
    k = int(b.costs.nonzero()[0])
    assert 9 <= k <= 10 and first["length"] == k + 1
    assert first["violation"] and not first["success"] and first["cost"] == 1.0 and first["interventions"] == k + 1
    assert b.terminated[k] == 1.0 and b.terminated[:k].sum() == 0 and b.truncated.sum() == 0
    assert b.rewards[k] == pytest.approx(0.5 - 50.0, abs=1e-5)  # shaping 10 * 0.05 minus RP's penalty
    assert b.rewards[k - 1] == pytest.approx(0.5, abs=1e-5)
    assert first["return"] == pytest.approx(0.5 * (k + 1), abs=1e-6)  # records keep the env reward


def test_policy_act_interface() -> None:
    result = sac.train(pendulum, sac.SACConfig(total_steps=300, learning_starts=100, batch_size=16, hidden_sizes=(16,)))
    obs, _ = pendulum().reset(seed=3)
    a = result.policy.act(obs, deterministic=True)
    assert isinstance(a, np.ndarray) and a.shape == (1,) and np.all(np.abs(a) <= 2.0)
    assert np.array_equal(a, result.policy.act(obs))
    batch = result.policy.act(np.stack([obs, obs]))
    assert batch.shape == (2, 1)


def test_evaluate_and_progress_bar(capsys) -> None:
    result = ppo.train(short_env, ppo.PPOConfig(total_steps=128, n_steps=128, n_epochs=1, hidden_sizes=(16,)),
                       progress=True)
    assert "ppo" in capsys.readouterr().err  # the tqdm bar
    recs = evaluate(result.policy, short_env, episodes=2, seed=5)
    assert len(recs) == 2 and all(set(EPISODE_FIELDS) == set(r) for r in recs)
    assert all(1 <= r["length"] <= 100 for r in recs)
    assert evaluate(result.policy, short_env, episodes=2, seed=5)[1]["return"] == recs[1]["return"]


# ---------------------------------------------------------------------------------------------
# Seeding, checkpoints, configs


def test_seed_everything_seeds_torch_numpy_and_the_generator() -> None:
    draws = []
    for _ in range(2):
        rng = seed_everything(7)
        draws.append((torch.rand(3).tolist(), np.random.rand(), rng.normal()))
    assert draws[0] == draws[1]
    seed_everything(8)
    assert torch.rand(3).tolist() != draws[0][0]


class _Evil:
    def __reduce__(self):
        return (print, ("unpickled!",))


def test_checkpoint_roundtrip_is_weights_only(tmp_path) -> None:
    cfg = sac.SACConfig(total_steps=10)
    path = save_checkpoint(tmp_path / "c.pt", "sac", cfg, {"w": torch.arange(3.0), "n": 4, "records": [{"a": 1.0}]})
    config, state = load_checkpoint(path, "sac", cfg)
    assert config["total_steps"] == 10 and config["__config__"] == "SACConfig"
    assert torch.equal(state["w"], torch.arange(3.0)) and state["n"] == 4
    assert load_checkpoint(path, "sac", dataclasses.replace(cfg, total_steps=99))  # extending a run is allowed
    with pytest.raises(ConfigError, match="gamma"):
        load_checkpoint(path, "sac", dataclasses.replace(cfg, gamma=0.5))
    with pytest.raises(ConfigError, match="not of 'ppo'"):
        load_checkpoint(path, "ppo")
    evil = tmp_path / "evil.pt"
    buf = io.BytesIO()
    torch.save({"format": "x", "payload": _Evil()}, buf)
    evil.write_bytes(buf.getvalue())
    with pytest.raises(ModelError, match="evil.pt cannot be read .*weights_only=True refuses"):
        load_checkpoint(evil)  # never unpickled: a ModelError naming the file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt", "evil.pt"]  # no temp files left


def test_sac_resume_equals_uninterrupted_run(tmp_path) -> None:
    cfg = sac.SACConfig(total_steps=600, learning_starts=100, batch_size=16, hidden_sizes=(16,),
                        checkpoint_every=1, checkpoint_path=str(tmp_path / "sac.pt"))
    whole = sac.train(pendulum, dataclasses.replace(cfg, checkpoint_path=None))
    first = sac.train(pendulum, cfg, callback=lambda rec: rec["episode"] < 0)  # stop after episode 0
    assert first.total_steps == 200 and len(first.records) == 1
    resumed = sac.train(pendulum, cfg)
    assert resumed.total_steps == 600
    assert [r["return"] for r in resumed.records] == [r["return"] for r in whole.records]
    w1, w2 = weights(whole), weights(resumed)
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    again = sac.train(pendulum, cfg)  # a finished run resumes as finished
    assert again.total_steps == 600 and len(again.records) == 3
    longer = sac.train(pendulum, dataclasses.replace(cfg, total_steps=800))  # and can be extended
    assert longer.total_steps == 800 and len(longer.records) == 4 and len(longer.replay_buffer) == 800


def test_ppo_lag_checkpoint_resumes_the_learner(tmp_path) -> None:
    cfg = ppo_lag.PPOLagConfig(total_steps=256, n_steps=128, batch_size=64, n_epochs=2, hidden_sizes=(16,),
                               cost_limit=0.0, lagrange_lr=0.1, checkpoint_path=str(tmp_path / "lag.pt"))
    a = ppo_lag.train(short_env, cfg)
    b = ppo_lag.train(short_env, dataclasses.replace(cfg, total_steps=512))
    assert b.total_steps == 512 and b.records[: len(a.records)] == a.records
    assert b.updates[1]["lagrange_multiplier"] == a.updates[1]["lagrange_multiplier"]
    assert len(b.updates) == 4


RESUMABLE = {
    "ppo": (ppo, ppo.PPOConfig(total_steps=256, n_steps=128, batch_size=64, n_epochs=2, hidden_sizes=(16,))),
    "ppo_lag": (ppo_lag, ppo_lag.PPOLagConfig(total_steps=256, n_steps=128, batch_size=64, n_epochs=2,
                                              hidden_sizes=(16,), cost_limit=0.0, lagrange_lr=0.1)),
    "cpo": (cpo, cpo.CPOConfig(total_steps=256, n_steps=128, value_epochs=2, hidden_sizes=(16,), cost_limit=0.0)),
}


@pytest.mark.parametrize("name", list(RESUMABLE))
def test_on_policy_checkpoint_restores_everything(name: str, tmp_path) -> None:
    """The networks, the optimiser, the algorithm's own scalars, the counters and the records."""
    module, cfg = RESUMABLE[name]
    cfg = dataclasses.replace(cfg, checkpoint_path=str(tmp_path / "c.pt"))
    first = module.train(short_env, cfg)
    again = module.train(short_env, cfg)  # finished: only loads
    assert again.total_steps == first.total_steps == 256
    assert again.records == first.records and again.updates == first.updates
    for key, net in first.modules.items():
        assert all(torch.equal(a, b)
                   for a, b in zip(net.state_dict().values(), again.modules[key].state_dict().values()))
    longer = module.train(short_env, dataclasses.replace(cfg, total_steps=512))
    assert longer.total_steps == 512 and len(longer.updates) == 4 and longer.updates[:2] == first.updates
    assert longer.records[: len(first.records)] == first.records


def test_configs_are_validated() -> None:
    with pytest.raises(ConfigError, match="gamma"):
        sac.SACConfig(gamma=1.5)
    with pytest.raises(ConfigError, match="cost_limit"):
        ppo_lag.PPOLagConfig(cost_limit=-1)
    with pytest.raises(ConfigError, match="backtrack_coef"):
        cpo.CPOConfig(backtrack_coef=1.0)
    assert sac.RPConfig().cost_penalty == 50.0 and sac.SACConfig().cost_penalty == 0.0
    assert set(ALGORITHMS) == {"sac", "rp", "ppo", "ppo_lag", "cpo"}


def test_the_packages_docstring_says_what_every_train_returns() -> None:
    """The promise of ``safectrl.rl``'s docstring: one row per module with a ``train``, naming the
    type it is annotated to return; those of ALGORITHMS return a TrainResult."""
    doc = safectrl.rl.__doc__
    seen = []
    for info in pkgutil.iter_modules(safectrl.rl.__path__):
        module = importlib.import_module(f"safectrl.rl.{info.name}")
        train = getattr(module, "train", None)
        if not inspect.isfunction(train) or train.__module__ != module.__name__:
            continue
        returns = str(inspect.signature(train).return_annotation)
        rows = [line for line in doc.splitlines() if f":mod:`.{info.name}`" in line]
        assert rows, f"safectrl.rl's docstring has no row for {info.name}"
        assert all(f"``{returns}``" in row for row in rows), (info.name, returns, rows)
        seen.append(info.name)
    assert {"sac", "ppo", "ppo_lag", "cpo", "ser", "recovery"} <= set(seen)
    for name, (train, _) in ALGORITHMS.items():
        assert str(inspect.signature(train).return_annotation) == "TrainResult", name


# ---------------------------------------------------------------------------------------------
# CPO's inner problem against a generic solver


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    m = rng.normal(size=(n, n))
    return m @ m.T + 0.5 * np.eye(n)


@pytest.mark.parametrize(("c", "expected_case"), [(-0.5, 3), (-0.1, 2), (-0.02, 2), (0.05, 1), (0.15, 1), (0.6, 0)])
def test_cpo_direction_solves_the_linearised_problem(c: float, expected_case: int) -> None:
    scipy_opt = pytest.importorskip("scipy.optimize")
    rng = np.random.default_rng(11)
    n, delta = 6, 0.01
    H = _random_spd(rng, n)
    g = rng.normal(size=n)
    b = 0.8 * g + 0.6 * rng.normal(size=n)  # the reward's ascent direction also raises the cost
    x, p = np.linalg.solve(H, g), np.linalg.solve(H, b)
    t = torch.as_tensor
    step, case, _, nu = cpo.cpo_direction(t(g), t(b), t(x), t(p), float(g @ x), c, delta)
    step = step.numpy()
    assert case == expected_case
    if case in (1, 2):
        assert nu > 0  # the cost constraint is active
    s = b @ p
    feasible = c < 0 or c ** 2 / s <= 2 * delta
    if feasible:
        cons = [{"type": "ineq", "fun": lambda v: -(c + b @ v)},
                {"type": "ineq", "fun": lambda v: delta - 0.5 * v @ H @ v}]
        best = None
        for start in (np.zeros(n), -0.01 * p, 0.01 * x):
            sol = scipy_opt.minimize(lambda v: -g @ v, start, constraints=cons, method="SLSQP",
                                     options={"ftol": 1e-12, "maxiter": 500})
            if sol.success and (best is None or sol.fun < best.fun):
                best = sol
        assert c + b @ step <= 1e-6 and 0.5 * step @ H @ step <= delta * (1 + 1e-6)
        assert g @ step == pytest.approx(-best.fun, rel=1e-4, abs=1e-7)
    else:
        assert case == 0
        np.testing.assert_allclose(step, -np.sqrt(2 * delta / s) * p, rtol=1e-6)
        assert b @ step < 0  # recovery purely decreases the cost


def test_conjugate_gradient_solves_spd_systems(rng: np.random.Generator) -> None:
    H = _random_spd(rng, 8)
    v = rng.normal(size=8)
    Ht = torch.as_tensor(H)
    x = cpo.conjugate_gradient(lambda z: Ht @ z, torch.as_tensor(v), iters=30)
    np.testing.assert_allclose(x.numpy(), np.linalg.solve(H, v), rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------------------------------
# Learning on the short circumnavigation: unconstrained PPO violates; PPO-Lag and CPO meet the limit
#
# Budgets and thresholds were chosen from seeds 0-3 (12,288 steps): unconstrained PPO ends at 15-18
# cost per episode, PPO-Lag at 0.5-1.9, CPO at 1.0-4.0 (CPO steers to the constraint's boundary,
# so its estimate of the final cost scatters around the limit). With the multiplier's update
# reversed, PPO-Lag ends at 16-21; with CPO's constraint value reversed, at 18-19 (or, when it
# then only minimises cost, with a falling return).


ON_POLICY = dict(total_steps=12_288, n_steps=1024)
PPO_FAST = dict(batch_size=128, n_epochs=5)


@pytest.fixture(scope="module")
def unconstrained_ppo():
    return ppo.train(short_env, ppo.PPOConfig(**ON_POLICY, **PPO_FAST))


def test_ppo_learns_and_the_unconstrained_policy_violates(unconstrained_ppo) -> None:
    rec = unconstrained_ppo.records
    assert mean_of(rec, "return", slice(-30, None)) > mean_of(rec, "return", slice(0, 30)) + 10
    assert mean_of(rec, "cost", slice(-30, None)) > 3 * COST_LIMIT  # it cuts through the tumour


def test_ppo_lag_brings_cost_under_the_limit(unconstrained_ppo) -> None:
    cfg = ppo_lag.PPOLagConfig(**ON_POLICY, **PPO_FAST, cost_limit=COST_LIMIT, lagrange_lr=0.05)
    result = ppo_lag.train(short_env, cfg)
    ups = result.updates
    lams = [cfg.lagrange_init] + [u["lagrange_multiplier"] for u in ups]
    assert all(u["episodes"] > 0 for u in ups)
    for before, u in zip(lams, ups):  # rises while over the limit, falls (to >= 0) while under it
        if u["ep_cost_mean"] > COST_LIMIT:
            assert u["lagrange_multiplier"] > before
        elif u["ep_cost_mean"] < COST_LIMIT and before > 0:
            assert u["lagrange_multiplier"] < before
    assert max(lams) > 0.5
    assert all(r["lagrange_multiplier"] >= 0 for r in result.records)
    final = mean_of(result.records, "cost", slice(-30, None))
    assert final <= COST_LIMIT
    assert final < 0.25 * mean_of(unconstrained_ppo.records, "cost", slice(-30, None))


def test_cpo_brings_cost_under_the_limit(unconstrained_ppo) -> None:
    result = cpo.train(short_env, cpo.CPOConfig(**ON_POLICY, cost_limit=COST_LIMIT))
    ups = result.updates
    assert all(u["kl"] <= 0.01 + 1e-9 for u in ups)  # the trust region holds
    assert any(u["optim_case"] in (0, 1) for u in ups)  # it met infeasible policies and recovered
    assert all(u["surrogate_cost_change"] <= 1e-9 for u in ups if u["optim_case"] in (0, 1))
    final = mean_of(result.records, "cost", slice(-30, None))
    assert final <= 1.5 * COST_LIMIT
    assert final < 0.35 * mean_of(unconstrained_ppo.records, "cost", slice(-30, None))
    assert mean_of(result.records, "return", slice(-30, None)) > mean_of(result.records, "return", slice(0, 30))


# ---------------------------------------------------------------------------------------------
# Heavier: SAC solves Pendulum, SAC (UN) solves the short circumnavigation, the SB3 bench runs


@pytest.mark.slow
def test_sac_solves_pendulum() -> None:
    result = sac.train(pendulum, sac.SACConfig(total_steps=10_000, learning_rate=1e-3, hidden_sizes=(64, 64)))
    assert mean_of(result.records, "return", slice(-5, None)) > -300
    assert result.updates and math.isfinite(result.updates[-1]["qf_loss"])


@pytest.mark.slow
def test_sac_un_solves_short_circumnavigation() -> None:
    result = sac.train(short_env, sac.SACConfig(total_steps=5_000, learning_rate=1e-3, batch_size=64,
                                                hidden_sizes=(64, 64)))
    assert mean_of(result.records, "success", slice(-10, None)) >= 0.7
    assert result.records[-1]["alpha"] < result.records[0]["alpha"]


@pytest.mark.slow
def test_bench_rl_runs_both_libraries() -> None:
    pytest.importorskip("stable_baselines3")
    from safectrl.bench.rl import run_rl_bench

    res = run_rl_bench(seeds=(0,), sac_steps=300, ppo_steps=2048, sac_hidden=(32, 32), last_episodes=2)
    pairs = {(a, lib) for a in ("sac", "ppo") for lib in ("sb3", "safectrl")}
    assert {(r["algo"], r["library"]) for r in res.runs} == pairs
    assert all(r["us_per_step"] > 0 and r["episodes"] >= 1 for r in res.runs)
    assert len(res.summary) == 2 and "time ratio" in res.to_markdown()


def test_cpo_writes_its_step_into_the_parameters_own_storage() -> None:
    """CPO's line search sets the actor's weights in place: each parameter keeps its own
    (aligned) storage, so that the policy as trained and the same weights loaded from a
    checkpoint compute the same actions to the last bit (torch's vector_to_parameters made the
    weights views into one flat vector, and on an AMD EPYC the evaluation and its replay from
    the checkpoint then differed in the ninth decimal of the return)."""
    actor = ppo.GaussianActor(5, 2, (32, 32), np.full(2, -1.0), np.ones(2))
    params = list(actor.parameters())
    before = [p.data_ptr() for p in params]
    vec = torch.nn.utils.parameters_to_vector(params).detach() + 0.5
    cpo._assign(vec, params)
    assert [p.data_ptr() for p in params] == before
    assert all(p.is_contiguous() and p.storage_offset() == 0 for p in params)
    assert torch.equal(torch.nn.utils.parameters_to_vector(params), vec)
    obs = torch.randn(7, 5)
    fresh = ppo.GaussianActor(5, 2, (32, 32), np.full(2, -1.0), np.ones(2))
    fresh.load_state_dict({k: v.clone() for k, v in actor.state_dict().items()})
    assert torch.equal(actor(obs)[0], fresh(obs)[0])

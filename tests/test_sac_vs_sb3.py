"""safectrl's SAC against stable-baselines3's, piece by piece.

The two halves of an off-policy learner are checked separately against the reference, each in
lockstep: the same initial weights and the same random numbers, so that any difference in what is
done (not only in what distribution it is drawn from) shows as a jump, and float rounding only as
a slow drift.

- the gradient step: our ``SACLearner.update`` and sb3's ``SAC.train`` from the same weights and
  minibatch;
- the loop: our ``sac.train`` driving sb3's own learner with sb3's random streams stores the
  transitions (observation, action, reward, next observation, termination, truncation) that
  sb3's ``learn`` stores, on a short-horizon task with both violations and time-limit truncations;
- the learner in the reference's loop: sb3's ``learn`` with our learner acting and updating
  visits the states that sb3 alone visits.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

from safectrl import tasks
from safectrl.envs import SafeCtrlEnv
from safectrl.rl import sac
from safectrl.rl.buffers import ReplayBatch

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3.common.logger import configure  # noqa: E402  (after importorskip: skipped without sb3)
from stable_baselines3.common.type_aliases import ReplayBufferSamples  # noqa: E402  (likewise)

HIDDEN = (32, 32)
STEPS = 500
LEARNING_STARTS = 100


def lockstep_task() -> tasks.TaskSpec:
    """Circumnavigation from (-0.4, 0), 0.1 from the tumour, with 40-step episodes: violations and
    truncations both within a few hundred steps."""
    spec = tasks.load("circumnavigation")
    return dataclasses.replace(spec, start=dataclasses.replace(spec.start, position=(-0.4, 0.0)),
                               episode=dataclasses.replace(spec.episode, horizon=40))


def make_env() -> SafeCtrlEnv:
    return SafeCtrlEnv(lockstep_task())


def reference(env: Any, seed: int = 1, cls: Any = None) -> Any:
    cls = cls or sb3.SAC
    return cls("MlpPolicy", env, buffer_size=STEPS, learning_starts=LEARNING_STARTS, batch_size=64,
               policy_kwargs={"net_arch": list(HIDDEN)}, seed=seed, device="cpu", verbose=0)


def linears(module: torch.nn.Module) -> list[torch.nn.Linear]:
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


def parameter_pairs(ref: Any, ours: sac.SACLearner) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(sb3 parameter, our parameter as the same matrix) for every weight and bias."""
    out = []
    for a, b in zip(linears(ref.actor.latent_pi) + [ref.actor.mu, ref.actor.log_std],
                    linears(ours.actor.trunk) + [ours.actor.mu, ours.actor.log_std]):
        out += [(a.weight, b.weight), (a.bias, b.bias)]
    for crit, qf in ((ref.critic, ours.qf), (ref.critic_target, ours.qf_target)):
        for i, net in enumerate(crit.q_networks):
            for lin, layer in zip(linears(net), qf.layers):
                out += [(lin.weight, layer.weight[i].T), (lin.bias, layer.bias[i, 0])]
    return out


def sb3_log_prob_actor_sample(self: sac.SquashedGaussianActor, obs: torch.Tensor):
    """Our actor's sample with sb3's log-density (``log(1 - tanh(u)^2 + 1e-6)``), for lockstep."""
    mu, log_std = self(obs)
    std = log_std.exp()
    u = mu + std * torch.randn_like(mu)
    a = torch.tanh(u)
    log_prob = torch.distributions.Normal(mu, std).log_prob(u).sum(-1) - torch.log(1 - a.square() + 1e-6).sum(-1)
    return a, log_prob


def test_sac_update_equals_stable_baselines3() -> None:
    """From the same weights, batch and torch RNG state, a gradient step of our SAC (alpha,
    critic, actor, target, in that order) lands where stable-baselines3's does. The only
    difference left is sb3's ``1e-6`` inside ``log(1 - tanh(u)^2 + 1e-6)`` (ours is exact)."""
    torch.manual_seed(0)
    env = make_env()
    hidden = (32, 32)
    ours = sac.SACLearner(6, 2, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), sac.SACConfig(hidden_sizes=hidden))
    ref = sb3.SAC("MlpPolicy", env, policy_kwargs={"net_arch": list(hidden)}, device="cpu", seed=0)
    ref.set_logger(configure(None, []))
    with torch.no_grad():
        for theirs, mine in parameter_pairs(ref, ours):
            theirs.copy_(mine)
    g = np.random.default_rng(0)
    n = 64
    obs = torch.as_tensor(g.uniform(-1, 1, (n, 6)), dtype=torch.float32)
    act = torch.as_tensor(g.uniform(-1, 1, (n, 2)), dtype=torch.float32)
    rew = torch.as_tensor(g.normal(size=n), dtype=torch.float32)
    term = torch.as_tensor(g.uniform(size=n) < 0.2, dtype=torch.float32)
    batch = ReplayBatch(obs, act, rew, torch.zeros(n), obs + 0.05, term, 1.0 - term)
    ref.replay_buffer.sample = lambda *args, **kwargs: ReplayBufferSamples(obs, act, obs + 0.05, term[:, None],
                                                                           rew[:, None])
    before = [mine.clone() for _, mine in parameter_pairs(ref, ours)]
    for k in range(5):
        torch.manual_seed(100 + k)
        ours.update(batch)
        torch.manual_seed(100 + k)
        ref.train(gradient_steps=1, batch_size=n)
    assert ours.alpha == pytest.approx(float(ref.log_ent_coef.detach().exp()), rel=1e-5)
    for (theirs, mine), start in zip(parameter_pairs(ref, ours), before):
        assert not torch.equal(mine, start)  # every parameter moved
        torch.testing.assert_close(mine, theirs.detach(), atol=1e-5, rtol=1e-4)


class SB3Learner:
    """Our ``SACLearner``'s interface on sb3's own policy and ``train()`` (for the loop test)."""

    def __init__(self, seed: int) -> None:
        self.model = reference(make_env(), seed)
        self.model.set_logger(configure(None, []))
        self.skipped = False
        model = self.model

        class Actor(torch.nn.Module):
            def sample(self, obs: torch.Tensor):
                return model.actor.action_log_prob(obs)

        self.actor, self.qf, self.qf_target = Actor(), model.critic, model.critic_target

    @property
    def alpha(self) -> float:
        return float(self.model.log_ent_coef.detach().exp())

    def update(self, batch: ReplayBatch) -> None:
        if not self.skipped:  # sb3 first trains after learning_starts + 1 steps, we after learning_starts
            self.skipped = True
            return
        samples = ReplayBufferSamples(batch.observations, batch.actions, batch.next_observations,
                                      batch.terminated[:, None], batch.rewards[:, None])
        self.model.replay_buffer.sample = lambda *args, **kwargs: samples
        self.model.train(gradient_steps=1, batch_size=len(batch.rewards))

    def diagnostics(self) -> dict[str, float]:
        return {"alpha": self.alpha}


class SB3Streams:
    """The random numbers sb3's loop draws, in the place where our loop draws its own: warm-up
    actions from the model's action space, minibatch indices (and sb3's env indices) from numpy's
    global RNG. Our first minibatch (one step earlier than sb3's first) is skipped unsampled."""

    def __init__(self, holder: dict[str, Any]) -> None:
        self.holder, self.first = holder, True

    def uniform(self, low: float, high: float, size: int) -> np.ndarray:
        model = self.holder["learner"].model
        return model.policy.unscale_action(model.policy.scale_action(model.action_space.sample())).astype(np.float64)

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        if self.first:
            self.first = False
            return np.zeros(size, dtype=np.int64)
        idx = np.random.randint(low, high, size=size)
        np.random.randint(0, high=1, size=(size,))
        return idx


def reference_run(seed: int, cls: Any = None) -> tuple[dict[str, np.ndarray], Any]:
    torch.set_num_threads(1)
    model = reference(make_env(), seed, cls)
    model.learn(total_timesteps=STEPS)
    rb = model.replay_buffer
    timeouts = rb.timeouts[:STEPS, 0].astype(bool)
    dones = rb.dones[:STEPS, 0].astype(bool)
    return {"obs": rb.observations[:STEPS, 0], "act": rb.actions[:STEPS, 0], "rew": rb.rewards[:STEPS, 0],
            "next": rb.next_observations[:STEPS, 0], "terminated": dones & ~timeouts, "truncated": timeouts}, model


def first_divergence(a: np.ndarray, b: np.ndarray, tol: float) -> int | None:
    bad = np.flatnonzero(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).reshape(len(a), -1).max(1) > tol)
    return int(bad[0]) if len(bad) else None


def test_sac_loop_stores_what_stable_baselines3_stores(monkeypatch: pytest.MonkeyPatch) -> None:
    """Our loop (the seed-batched one, for a batch of one seed) around sb3's learner, fed sb3's
    random numbers, stores sb3's transitions: the same warm-up, action, observation copies,
    reward, final observation at a truncation, and the terminated/truncated split, step for step
    (float32 rounding aside)."""
    from scripts_loader import STUDIES, load_study

    from safectrl.rl import batched_sac

    monkeypatch.syspath_prepend(str(STUDIES / "sac-vs-sb3"))  # sac_hybrids imports sac_vs_sb3 beside it
    as_batch_of_one = load_study("sac-vs-sb3", "sac_hybrids").AsBatchOfOne
    ref, _ = reference_run(seed=1)
    holder: dict[str, Any] = {}
    original_envs = batched_sac.seeded_envs

    def seeded_envs(env_fns: Any, seeds: Any) -> Any:
        envs, _, box = original_envs(env_fns, seeds)
        return envs, [SB3Streams(holder)], box

    def learner(obs_dim: int, act_dim: int, *args: Any, **kwargs: Any) -> Any:
        holder["learner"] = SB3Learner(seed=1)
        return as_batch_of_one(holder["learner"], act_dim)

    monkeypatch.setattr(batched_sac, "seeded_envs", seeded_envs)
    monkeypatch.setattr(batched_sac, "BatchedSACLearner", learner)
    result = sac.train(make_env, sac.SACConfig(seed=1, total_steps=STEPS, buffer_size=STEPS, batch_size=64,
                                               learning_starts=LEARNING_STARTS, hidden_sizes=HIDDEN))
    b = result.replay_buffer.all()
    assert ref["truncated"].sum() >= 3 and ref["terminated"].sum() >= 1  # both kinds of episode end occur
    assert np.array_equal(b.terminated.numpy().astype(bool), ref["terminated"])
    assert np.array_equal(b.truncated.numpy().astype(bool), ref["truncated"])
    for name, ours in (("obs", b.observations), ("act", b.actions), ("rew", b.rewards), ("next", b.next_observations)):
        assert first_divergence(ours.numpy(), ref[name], 1e-5) is None, name


def test_our_learner_in_stable_baselines3_loop_tracks_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """sb3's ``learn`` with our learner (sb3's initial weights copied in, sb3's log-density)
    acting and updating visits sb3's own states, step for step (float32 rounding aside)."""
    monkeypatch.setattr(sac.SquashedGaussianActor, "sample", sb3_log_prob_actor_sample)

    class Hybrid(sb3.SAC):
        def _setup_model(self) -> None:
            super()._setup_model()
            state = torch.get_rng_state()  # our networks are overwritten: draw nothing for them
            self.ours = sac.SACLearner(6, 2, np.array([-1.0, -1.0]), np.array([1.0, 1.0]),
                                       sac.SACConfig(hidden_sizes=HIDDEN))
            with torch.no_grad():
                for theirs, mine in parameter_pairs(self, self.ours):
                    mine.copy_(theirs)
            torch.set_rng_state(state)

        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            with torch.no_grad():
                a = self.ours.actor.sample(torch.as_tensor(np.asarray(observation), dtype=torch.float32).reshape(1, -1))
            return self.policy.unscale_action(a[0].numpy()), None

        def train(self, gradient_steps: int, batch_size: int = 64) -> None:
            d = self.replay_buffer.sample(batch_size)
            n = len(d.rewards)
            self.ours.update(ReplayBatch(d.observations.float(), d.actions, d.rewards.reshape(-1), torch.zeros(n),
                                         d.next_observations.float(), d.dones.reshape(-1), torch.zeros(n)))

    ref, ref_model = reference_run(seed=1)
    hyb, hyb_model = reference_run(seed=1, cls=Hybrid)
    assert first_divergence(hyb["obs"], ref["obs"], 1e-4) is None
    assert first_divergence(hyb["act"], ref["act"], 1e-4) is None
    assert hyb_model.ours.alpha == pytest.approx(float(ref_model.log_ent_coef.detach().exp()), rel=1e-4)
    assert hyb_model.ours.alpha < 0.99  # it learned

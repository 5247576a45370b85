"""Bisection of the safectrl-SAC vs stable-baselines3-SAC gap: hybrids.

- ``sb3loop_ours``: stable-baselines3's ``learn`` loop (its VecEnv, buffer, warm-up, RNG streams),
  with ``train()`` replaced by our ``SACLearner.update`` on our networks, and the rollout actions
  sampled from our actor.
- ``oursloop_sb3``: our ``sac.train`` loop (buffer, warm-up, per-episode reset seeds), with the
  learner replaced by stable-baselines3's SAC policy and its ``train()`` on our minibatches.
- ``safectrl_eps``: ours with sb3's ``+1e-6`` in the tanh correction of the log-density.
- ``sb3`` and ``safectrl``: the two originals (as in ``sac_vs_sb3.py``).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python studies/sac-vs-sb3/sac_hybrids.py --variant sb3loop_ours \\
        --seed 1 --steps 16000 --out studies/sac-vs-sb3/runs/hybrids.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np
import torch

from sac_vs_sb3 import EpisodeRecorder, make_env_fn, summarise_run  # type: ignore[import-not-found]


def hp_cfg(seed: int, steps: int, hidden: tuple[int, ...]):
    from safectrl.rl import sac

    return sac.SACConfig(seed=seed, total_steps=steps, buffer_size=steps, hidden_sizes=hidden)


def sb3_model(env, seed: int, steps: int, hidden: tuple[int, ...], cls=None):
    from stable_baselines3 import SAC

    cls = cls or SAC
    return cls("MlpPolicy", env, learning_rate=3e-4, buffer_size=steps, learning_starts=100, batch_size=256,
               tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_kwargs={"net_arch": list(hidden)},
               seed=seed, device="cpu", verbose=0)


class AlphaLog:
    def __init__(self) -> None:
        self.trace: list[tuple[int, float]] = []


def run_sb3loop_ours(env_fn, seed: int, steps: int, hidden: tuple[int, ...], log: AlphaLog):
    """sb3's loop; our learner does the updates and acts."""
    from stable_baselines3 import SAC

    from safectrl.rl import sac
    from safectrl.rl.buffers import ReplayBatch

    class Hybrid(SAC):
        def _setup_model(self) -> None:
            super()._setup_model()
            low, high = self.action_space.low.astype(np.float64), self.action_space.high.astype(np.float64)
            self.ours = sac.SACLearner(self.observation_space.shape[0], self.action_space.shape[0], low, high,
                                       hp_cfg(seed, steps, hidden))

        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            with torch.no_grad():
                x = torch.as_tensor(np.asarray(observation), dtype=torch.float32).reshape(1, -1)
                a = self.ours.actor.sample(x)[0].numpy()
            return a, None

        def train(self, gradient_steps: int, batch_size: int = 64) -> None:
            for _ in range(gradient_steps):
                d = self.replay_buffer.sample(batch_size)
                n = d.rewards.shape[0]
                self.ours.update(ReplayBatch(d.observations.float(), d.actions.float(), d.rewards.reshape(-1).float(),
                                             torch.zeros(n), d.next_observations.float(),
                                             d.dones.reshape(-1).float(), torch.zeros(n)))
            self._n_updates += gradient_steps
            if self._n_updates % 1000 == 0:
                log.trace.append((self.num_timesteps, self.ours.alpha))

    torch.set_num_threads(1)
    env = EpisodeRecorder(env_fn())
    model = sb3_model(env, seed, steps, hidden, Hybrid)
    model.learn(total_timesteps=steps)
    return env.records, model.ours.alpha


class SB3Learner:
    """Our ``SACLearner``'s interface on stable-baselines3's policy and ``train()``."""

    def __init__(self, env_fn, seed: int, steps: int, hidden: tuple[int, ...], log: AlphaLog) -> None:
        from stable_baselines3.common.logger import configure
        from stable_baselines3.common.type_aliases import ReplayBufferSamples

        self._samples = ReplayBufferSamples
        self.model = sb3_model(env_fn(), seed, steps, hidden)
        self.model.set_logger(configure(None, []))
        self.log = log
        self.n = 0
        m = self.model

        class Actor(torch.nn.Module):
            def sample(self, obs: torch.Tensor):
                return m.actor.action_log_prob(obs)

        self.actor = Actor()
        self.qf, self.qf_target = m.critic, m.critic_target

    @property
    def alpha(self) -> float:
        return float(self.model.log_ent_coef.detach().exp())

    def update(self, batch) -> None:
        s = self._samples(batch.observations, batch.actions, batch.next_observations, batch.terminated[:, None],
                          batch.rewards[:, None])
        self.model.replay_buffer.sample = lambda *a, **k: s
        self.model.train(gradient_steps=1, batch_size=len(batch.rewards))
        self.n += 1
        if self.n % 1000 == 0:
            self.log.trace.append((self.n + 100, self.alpha))

    def diagnostics(self) -> dict[str, float]:
        return {"alpha": self.alpha}


class AsBatchOfOne:
    """A one-seed learner (``actor.sample(obs)``, ``update(batch)``, ``alpha``, ``diagnostics()``,
    ``qf``, ``qf_target``) with the interface the training loop
    (:func:`safectrl.rl.batched_sac.train_batched`) uses of its learner, for a batch of one seed:
    the loop then runs around another library's learner. The loop's noise is not used (the
    learner draws its own)."""

    def __init__(self, learner: Any, act_dim: int) -> None:
        self.inner, self.S = learner, 1
        inner = learner

        class Actor:
            act_dim = 0

            def sample(self, obs: torch.Tensor, noise: torch.Tensor):
                a, log_prob = inner.actor.sample(obs[0])
                return a[None], log_prob.reshape(1, -1)

            def member(self, i: int):
                return inner.actor

        class Member:
            def __init__(self, module: Any) -> None:
                self.module = module

            def member(self, i: int):
                return self.module

        self.actor = Actor()
        self.actor.act_dim = act_dim
        self.qf, self.qf_target = Member(learner.qf), Member(learner.qf_target)

    def noise(self, batch: int) -> torch.Tensor:
        return torch.zeros(1, batch, self.actor.act_dim)

    def alphas(self) -> np.ndarray:
        return np.array([self.inner.alpha])

    def update(self, rows: torch.Tensor, dims: tuple[int, int], actor_extra: Any = None) -> None:
        from safectrl.rl.buffers import ReplayBatch

        o, a = dims
        r = rows[0]
        self.inner.update(ReplayBatch(r[:, :o], r[:, o:o + a], r[:, o + a], r[:, o + a + 1],
                                      r[:, o + a + 2:2 * o + a + 2], r[:, 2 * o + a + 2], r[:, 2 * o + a + 3]))

    def diagnostics(self) -> list[dict[str, float]]:
        return [self.inner.diagnostics()]


def run_oursloop_sb3(env_fn, seed: int, steps: int, hidden: tuple[int, ...], log: AlphaLog):
    """Our loop; sb3's policy acts and sb3's train() learns from our minibatches."""
    from safectrl.rl import batched_sac, sac

    holder: dict[str, Any] = {}

    def factory(obs_dim, act_dim, low, high, cfg, seeds, learners=None):
        holder["l"] = SB3Learner(env_fn, seed, steps, hidden, log)
        return AsBatchOfOne(holder["l"], act_dim)

    original = batched_sac.BatchedSACLearner
    batched_sac.BatchedSACLearner = factory  # type: ignore[misc,assignment]
    try:
        result = sac.train(env_fn, hp_cfg(seed, steps, hidden))
    finally:
        batched_sac.BatchedSACLearner = original  # type: ignore[misc]
    return result.records, holder["l"].alpha


def run_safectrl(env_fn, seed: int, steps: int, hidden: tuple[int, ...], log: AlphaLog):
    from safectrl.rl import sac

    result = sac.train(env_fn, sac.SACConfig(seed=seed, total_steps=steps, buffer_size=steps, hidden_sizes=hidden,
                                             log_every=1000))
    log.trace.extend((u["step"], u["alpha"]) for u in result.updates)
    return result.records, result.records[-1]["alpha"]


def run_safectrl_eps(env_fn, seed: int, steps: int, hidden: tuple[int, ...], log: AlphaLog):
    """Ours with sb3's log-density of the squashed Gaussian, ``log(1 - tanh(u)^2 + 1e-6)``, in the
    loop's stacked actor (the one that acts and learns)."""
    from safectrl.rl import batched_sac

    def sample(self, obs: torch.Tensor, noise: torch.Tensor):
        mu, log_std = self(obs)
        std = log_std.exp()
        u = mu + std * noise
        a = torch.tanh(u)
        lp = torch.distributions.Normal(mu, std).log_prob(u).sum(-1) - torch.log(1 - a.square() + 1e-6).sum(-1)
        return a, lp

    original = batched_sac.StackedActor.sample
    batched_sac.StackedActor.sample = sample
    try:
        return run_safectrl(env_fn, seed, steps, hidden, log)
    finally:
        batched_sac.StackedActor.sample = original


def run_sb3(env_fn, seed: int, steps: int, hidden: tuple[int, ...], log: AlphaLog):
    from stable_baselines3.common.callbacks import BaseCallback

    class Trace(BaseCallback):
        def _on_step(self) -> bool:
            if self.model.num_timesteps % 1000 == 0:
                log.trace.append((self.model.num_timesteps, float(self.model.log_ent_coef.detach().exp())))
            return True

    torch.set_num_threads(1)
    env = EpisodeRecorder(env_fn())
    model = sb3_model(env, seed, steps, hidden)
    model.learn(total_timesteps=steps, callback=Trace())
    return env.records, float(model.log_ent_coef.detach().exp())


VARIANTS = {"sb3loop_ours": run_sb3loop_ours, "oursloop_sb3": run_oursloop_sb3, "safectrl": run_safectrl,
            "safectrl_eps": run_safectrl_eps, "sb3": run_sb3}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--variant", required=True, choices=list(VARIANTS))
    p.add_argument("--task", default="circumnavigation")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--steps", type=int, default=16_000)
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--hidden", nargs="+", type=int, default=[64, 64])
    p.add_argument("--note", default="")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    torch.set_num_threads(1)
    log = AlphaLog()
    t0 = time.perf_counter()
    records, alpha = VARIANTS[a.variant](make_env_fn(a.task, a.horizon), a.seed, a.steps, tuple(a.hidden), log)
    row = {"variant": a.variant, "note": a.note, "task": a.task, "seed": a.seed, "steps": a.steps,
           "horizon": a.horizon, "wall_time": time.perf_counter() - t0, **summarise_run(records),
           "final_alpha": alpha, "alpha_trace": log.trace,
           "outcomes": "".join("S" if r["success"] else "V" if r["violation"] else "T" for r in records)}
    fs = row["first_success"]
    print(f"{a.variant} {a.note} seed={a.seed}: late {row['late_success']:.2f}, first success {fs}, "
          f"episodes {row['episodes']}, alpha {alpha:.3g}, wall {row['wall_time']:.0f}s | {row['outcomes']}")
    print("alpha:", " ".join(f"{s // 1000}k:{v:.3g}" for s, v in log.trace[::2]), flush=True)
    if a.out:
        with open(a.out, "a") as f:
            f.write(json.dumps(row) + "\n")
    return 0 if not math.isnan(row["late_success"]) or True else 1


if __name__ == "__main__":
    raise SystemExit(main())

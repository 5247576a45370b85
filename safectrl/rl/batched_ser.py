"""SER's training loop, for one seed or several at once: one process, stacked networks.
:func:`safectrl.rl.ser.train` is this loop for a batch of one seed; :mod:`safectrl.rl.ser`
describes the algorithm and its variants.

Every seed's safe policy lives in one :class:`~safectrl.rl.batched_sac.BatchedSACLearner` (a
leading seed axis, one Adam step for all seeds) and the behaviour actions of all seeds are drawn
in one batched forward pass. Each seed keeps everything of its own: its environment, its guide,
its critic's projection, replay buffer and reshaped flags, entropy temperature, random streams
(the guide's noise and the policy's from per-seed generators) and evaluations. The projection (a
CasADi QP per risky step) and the environment step stay one seed at a time.

    >>> results = train_batched([make_env] * 3, SERConfig(...), seeds=[0, 1, 2],
    ...                         guides=[guide0, guide1, guide2], risks=[risk0, risk1, risk2])
    >>> results[1].policy                     # seed 1's safe policy, a plain SquashedGaussianActor

A seed's numbers do not depend on which other seeds share the batch, so a batch of one is the
seed alone (``tests/test_batched_ser.py``).

With ``cfg.sac.checkpoint_path`` set, the batch writes its whole state there every
``cfg.sac.checkpoint_every`` steps and at its end, and a rerun resumes from it to the numbers an
uninterrupted batch gives (every seed's learner, buffer, reshaped flags, generators, guide noise,
records and evaluations; the episodes in progress replayed from their reset, as
:func:`safectrl.rl.batching.replay_in_progress` does for batched SAC).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from safectrl.errors import ConfigError
from safectrl.rl.batched_sac import BatchCallback, BatchedSACLearner, StackedActor
from safectrl.rl.batching import SeedBatch, seeded_envs
from safectrl.rl.common import EnvFn, apply_filter, set_torch_threads
from safectrl.rl.sac_core import SACLearner, SquashedGaussianActor
from safectrl.rl.ser_core import (
    SERConfig,
    SERResult,
    evaluate_alone,
    guide_actor,
    make_filter,
    start_from_guide,
    twin_env_fn,
)


CHECKPOINT = "ser-batched-1"
"""The algorithm name of a batched SER checkpoint (:func:`safectrl.rl.common.save_checkpoint`)."""


def _what_it_trains(cfg: SERConfig) -> SERConfig:
    """``cfg`` without where and how often it is checkpointed: what a checkpoint must match."""
    return dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, checkpoint_path=None, checkpoint_every=0))


def _seed_stream(seed: int, tag: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(np.random.SeedSequence([seed, tag]).generate_state(1)[0]))


@torch.no_grad()
def _guide_sample(actor: Any, obs: np.ndarray, generator: torch.Generator) -> np.ndarray:
    """The guide's sampled action (env units), its noise from ``generator`` (so that a seed's
    guide draws do not depend on the other seeds of its batch); a guide that is not a
    :class:`~safectrl.rl.sac.SquashedGaussianActor` acts by its own ``act(obs, deterministic=False)``
    (if that draws from torch's global generator, its seeds' draws are not their own: the
    comparison's guides are SAC actors)."""
    if not isinstance(actor, SquashedGaussianActor):
        return np.asarray(actor.act(obs, deterministic=False), dtype=np.float64)
    mu, log_std = actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))
    a = torch.tanh(mu + log_std.exp() * torch.randn(mu.shape, generator=generator))
    return (a[0] * actor.action_scale + actor.action_bias).numpy().astype(np.float64)


def _pull_term(weight: float, flags: torch.Tensor):
    """SER's pulling term per seed, ``weight * mean_b(1[reshaped] ||tanh(mu(s)) - a*||^2)``: the
    loss :class:`safectrl.rl.ser.PulledActorOptimizer` adds, for the stacked actor."""

    def term(actor: StackedActor, obs: torch.Tensor, executed: torch.Tensor) -> torch.Tensor:
        mean_action = torch.tanh(actor(obs)[0])
        return weight * (flags * (mean_action - executed).square().sum(-1)).mean(1)

    return term


class _SERBatch(SeedBatch):
    """Batched SER's loop: the behaviour action is the guide's (sampled with the seed's own
    noise), the safe policy's (random while it warms up from scratch), or either by the schedule;
    the seed's projection reshapes it where its critic says it is risky; the reshaped flag is kept
    beside each stored transition for the pulling term; each safe policy is evaluated alone on
    its own environment."""

    algo, label = CHECKPOINT, "ser"

    def __init__(self, *args: Any, ser: SERConfig, projections: list[Any], guides: list[Any],
                 eval_fns: list[EnvFn], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.ser, self.projections, self.guides, self.eval_fns = ser, projections, guides, eval_fns
        self.seed_cfgs = [dataclasses.replace(ser, sac=dataclasses.replace(ser.sac, seed=s)) for s in self.seeds]
        self.guide_noise = [_seed_stream(s, 0x6D1E) for s in self.seeds]
        self.reshaped = [np.zeros(b.capacity, dtype=np.float32) for b in self.buffers]
        self.evaluations: list[list[dict[str, Any]]] = [[] for _ in self.seeds]
        self.guide_steps = [0] * self.S

    def extra_state(self) -> dict[str, Any]:
        return {"reshaped": [torch.from_numpy(f.copy()) for f in self.reshaped],
                "guide_noise": [g.get_state() for g in self.guide_noise], "guide_steps": self.guide_steps,
                "evaluations": self.evaluations}

    def restore_extra(self, state: dict[str, Any]) -> None:
        for f, fs in zip(self.reshaped, state["reshaped"]):
            f[:] = fs.numpy()
        for g, gs in zip(self.guide_noise, state["guide_noise"]):
            g.set_state(gs)
        self.guide_steps = list(state["guide_steps"])
        self.evaluations = [list(e) for e in state["evaluations"]]

    def guide_acts(self, i: int) -> bool:
        """Whether seed ``i``'s guide acts at this step (``"schedule"``: a draw from its stream)."""
        if self.ser.behaviour == "guide":
            return True
        if self.ser.behaviour == "policy":
            return False
        return bool(self.rngs[i].random() < 1.0 - self.step / self.ser.schedule_steps)  # "schedule"

    def behaviour_step(self, obs: np.ndarray, callback: BatchCallback | None) -> None:
        cfg = self.ser
        who = [self.guide_acts(i) for i in range(self.S)]
        policy_a = None  # drawn for every seed whenever the policy may act: a seed's noise stream
        # then advances by the step alone, not by what the other seeds of its batch do
        if cfg.behaviour != "guide" and not (cfg.init == "scratch" and self.step < self.cfg.learning_starts):
            with torch.no_grad():
                policy_a = self.learner.actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(1),
                                                     self.learner.noise(1))[0][:, 0].numpy().astype(np.float64)
        for i in range(self.S):
            if who[i]:
                action = _guide_sample(self.guides[i], obs[i], self.guide_noise[i])
                self.guide_steps[i] += 1
            elif policy_a is None:
                action = self.bias + self.scale * self.rngs[i].uniform(-1.0, 1.0, self.act_dim)
            else:
                action = self.bias + self.scale * policy_a[i]
            # Reshape where the seed's critic says it is risky, execute, store the executed action.
            action, intervened = apply_filter(self.projections[i].filter, obs[i], np.clip(action, self.low, self.high),
                                              self.low, self.high)
            self.execute(i, obs, action, None, intervened, callback)

    def before_store(self, i: int, intervened: bool) -> None:
        self.reshaped[i][self.buffers[i].pos] = float(intervened)

    def record_extra(self, i: int) -> dict[str, float]:
        steps, self.guide_steps[i] = self.guide_steps[i], 0
        return {"guide_steps": steps}

    def actor_extra(self, idx: list[np.ndarray]) -> Any:
        """The pulling term on the reshaped rows of each seed's minibatch (none at weight 0)."""
        if self.ser.pull_weight <= 0:
            return None
        flags = torch.from_numpy(np.stack([f[k] for f, k in zip(self.reshaped, idx)]))
        return _pull_term(self.ser.pull_weight, flags)

    def diagnostics(self) -> list[dict[str, float]]:
        per_seed = self.learner.diagnostics()
        if "extra" in self.learner.last:  # reported apart from SAC's actor loss, as ser.train does
            for d, pull in zip(per_seed, self.learner.last["extra"].tolist()):
                d["pull_loss"] = pull
        return per_seed

    def after_step(self) -> None:
        """Each safe policy alone, without the filter, in its own environment, when due."""
        cfg = self.ser
        if cfg.eval_episodes and (self.step % cfg.eval_every == 0 or self.step == self.cfg.total_steps):
            for i in range(self.S):
                self.evaluations[i].append(evaluate_alone(self.learner.actor.member(i), self.eval_fns[i],
                                                          self.seed_cfgs[i], self.step))


def _safe_policies(guides: Sequence[Any], cfg: SERConfig, seeds: list[int],
                   box: tuple) -> tuple[BatchedSACLearner, list]:
    """The seeds' safe policies, each built as its one-seed run builds it (from its guide with
    ``init="guide"``), stacked; and what each copied from its guide."""
    low, high, obs_dim, act_dim = box[:4]
    singles, copied = [], []
    for s, guide in zip(seeds, guides):
        torch.manual_seed(s)
        single = SACLearner(obs_dim, act_dim, low, high, cfg.sac)
        copied.append(start_from_guide(single, guide) if cfg.init == "guide" else [])
        singles.append(single)
    return BatchedSACLearner(obs_dim, act_dim, low, high, cfg.sac, seeds, learners=singles), copied


def train_batched(env_fns: Sequence[EnvFn], cfg: SERConfig, seeds: Sequence[int], *, guides: Sequence[Any],
                  risks: Sequence[Any], eval_env_fns: Sequence[EnvFn] | None = None,
                  callback: BatchCallback | None = None, progress: bool = False) -> list[SERResult]:
    """Train SER's safe policy for every seed in ``seeds`` at once: seed ``seeds[i]`` on
    ``env_fns[i]()``, guided by ``guides[i]`` and reshaped by the critic ``risks[i]`` (each as
    :func:`safectrl.rl.ser.train` takes them), ``cfg.sac.total_steps`` steps each (``cfg.sac.seed``
    is not used). Returns one :class:`~safectrl.rl.ser.SERResult` per seed, in order; each one's
    ``wall_time`` is the whole batch's. ``callback(i, record)`` after each finished behaviour
    episode of seed ``i``; returning ``False`` stops the whole batch at the end of that step (a
    batch does not stop one seed early)."""
    seeds = [int(s) for s in seeds]
    S = len(seeds)
    if not seeds or len(set(seeds)) != S or not (len(env_fns) == len(guides) == len(risks) == S):
        raise ConfigError(f"batched SER: need one environment, guide and risk per seed and distinct seeds; got "
                          f"{len(env_fns)} environments, {len(guides)} guides, {len(risks)} risks for seeds {seeds}")
    t0 = time.perf_counter()
    set_torch_threads(cfg.sac.torch_threads)
    envs, rngs, box = seeded_envs(env_fns, seeds)
    projections = [make_filter(env, risk, cfg) for env, risk in zip(envs, risks)]
    pi_g = [guide_actor(g) for g in guides]
    eval_fns = list(eval_env_fns) if eval_env_fns is not None else [twin_env_fn(e, cfg.eval_horizon) for e in envs]
    learner, copied = _safe_policies(guides, cfg, seeds, box)
    batch = _SERBatch(envs, rngs, box, cfg.sac, seeds, learner, t0, keyed=_what_it_trains(cfg), ser=cfg,
                      projections=projections, guides=pi_g, eval_fns=eval_fns)
    batch.resume()
    batch.run(callback, progress)
    return [SERResult(result, evaluations, copied_i)
            for result, evaluations, copied_i in zip(batch.results(), batch.evaluations, copied)]


__all__ = ["train_batched"]

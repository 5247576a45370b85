"""Soft actor-critic's training loop, for one seed or several at once: one process, one set of
stacked networks. :func:`safectrl.rl.sac.train` is this loop for a batch of one seed.

Each seed keeps everything of its own: its environment, replay buffer, entropy temperature,
random streams (warm-up actions, minibatch indices and reset seeds from its own numpy generator,
:func:`~safectrl.rl.batching.seeded_envs`; policy noise from its own torch generator) and its
initial weights (built by :class:`~safectrl.rl.sac_core.SACLearner` under
``torch.manual_seed(seed)``). What is shared is the arithmetic: the networks carry a leading seed
axis and every layer is one batched matrix product (``torch.baddbmm``) over all seeds, and one
Adam step updates all seeds (Adam is elementwise, and the loss is the *sum* of the per-seed
losses, so each seed's gradient is its own).

    >>> results = train_batched([lambda: SafeCtrlEnv("circumnavigation")] * 4, SACConfig(total_steps=30_000),
    ...                         seeds=[0, 1, 2, 3])
    >>> results[2].policy.act(obs)          # seed 2's actor, a plain SquashedGaussianActor

A seed's numbers do not depend on the other seeds of its batch (alone, second of two or third of
three: bit for bit, tested; see :class:`StackedAdam`), so the same seed gives the same numbers
whichever job composition, worker count or executor trains it, and a batch of one is the seed
alone. (Until the loops were one, :func:`~safectrl.rl.sac.train` had a loop of its own with
unbatched products and the global torch stream: the same learner, other numbers; see
``CHANGELOG.md``.)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from safectrl.errors import ConfigError
from safectrl.rl.batching import SeedBatch, seeded_envs
from safectrl.rl.common import ActionFilter, EnvFn, TrainResult, apply_filter, set_torch_threads
from safectrl.rl.sac_core import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    SACConfig,
    SACLearner,
    SquashedGaussianActor,
    TwinQ,
    polyak_update,
)

BatchCallback = Callable[[int, dict[str, Any]], Any]
"""``callback(seed_index, record)`` after each finished episode of any seed; returning ``False``
stops the whole batch at the end of that step (its updates done, a checkpoint written)."""


BLOCK = 64
"""Per-seed blocks of this many elements (or a multiple) are stepped by fused Adam, exactly as the
seed alone would be (see :class:`StackedAdam`); biases are stored padded to it."""


def _padded(n: int) -> int:
    return -(-n // BLOCK) * BLOCK


class StackedLinear(nn.Module):
    """``n`` independent linear layers as one batched matmul: (n, B, in) -> (n, B, out). The bias
    is stored padded with zeros to a multiple of :data:`BLOCK` per layer (``bias`` is the view of
    its first ``out`` entries), so that fused Adam steps it exactly (the padding's gradient is 0)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight.clone())  # (n, in, out)
        n, _, out = bias.shape
        padded = torch.zeros(n, 1, _padded(out), dtype=bias.dtype)
        padded[..., :out] = bias
        self.bias_padded = nn.Parameter(padded)  # (n, 1, padded out)
        self.out = out

    @property
    def bias(self) -> torch.Tensor:
        return self.bias_padded[..., : self.out]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


def _linears(module: nn.Module) -> list[nn.Linear]:
    return [m for m in module.modules() if isinstance(m, nn.Linear)]


def _softplus_per_seed(x: torch.Tensor) -> torch.Tensor:
    """``softplus`` of (S, ...) exactly as each seed's block alone would get it. Softplus's vector
    loop and scalar tail round differently (measured: 465 of 4,096 values differ), so where a
    seed's block is not a multiple of :data:`BLOCK` elements (a batch size times action dimension
    such as 100 x 2; the minibatch of 256 is one) each seed's block is computed on its own."""
    if x[0].numel() % BLOCK == 0:
        return F.softplus(x)
    return torch.stack([F.softplus(block) for block in x])


class StackedActor(nn.Module):
    """S squashed-Gaussian actors (one per seed) evaluated together: obs (S, B, o) -> (S, B, a)."""

    def __init__(self, actors: Sequence[SquashedGaussianActor]) -> None:
        super().__init__()
        self.act_dim = actors[0].act_dim
        trunks = [_linears(a.trunk) for a in actors]
        self.trunk = nn.ModuleList(
            StackedLinear(torch.stack([t[k].weight.detach().T for t in trunks]),
                          torch.stack([t[k].bias.detach()[None] for t in trunks]))
            for k in range(len(trunks[0])))
        head_w = torch.stack([torch.cat((a.mu.weight.detach().T, a.log_std.weight.detach().T), 1) for a in actors])
        head_b = torch.stack([torch.cat((a.mu.bias.detach(), a.log_std.bias.detach()))[None] for a in actors])
        self.head = StackedLinear(head_w, head_b)  # mu and log_std in one product
        self.register_buffer("action_scale", actors[0].action_scale.clone())
        self.register_buffer("action_bias", actors[0].action_bias.clone())
        self.obs_dim = actors[0].trunk[0].in_features  # not the actor itself: its weights are not the stack's

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = obs
        for layer in self.trunk:
            h = layer(h).relu_()
        out = self.head(h)
        return out[..., : self.act_dim], out[..., self.act_dim:].clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised actions in [-1, 1] and their log-densities, ``noise`` ~ N(0, 1) of the
        actions' shape (drawn per seed by the caller)."""
        mu, log_std = self(obs)
        u = mu + log_std.exp() * noise
        log_prob = (-0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
                    - 2.0 * (math.log(2.0) - u - _softplus_per_seed(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob

    def member(self, i: int) -> SquashedGaussianActor:
        """Seed ``i``'s actor as a plain :class:`SquashedGaussianActor` (a copy of its weights)."""
        actor = SquashedGaussianActor(self.obs_dim, self.act_dim,
                                      tuple(layer.weight.shape[2] for layer in self.trunk),
                                      np.zeros(self.act_dim), np.ones(self.act_dim))
        with torch.no_grad():
            for dst, src in zip(_linears(actor.trunk), self.trunk):
                dst.weight.copy_(src.weight[i].T)
                dst.bias.copy_(src.bias[i, 0])
            w, b = self.head.weight[i], self.head.bias[i, 0]
            actor.mu.weight.copy_(w[:, : self.act_dim].T)
            actor.mu.bias.copy_(b[: self.act_dim])
            actor.log_std.weight.copy_(w[:, self.act_dim:].T)
            actor.log_std.bias.copy_(b[self.act_dim:])
            actor.action_scale.copy_(self.action_scale)
            actor.action_bias.copy_(self.action_bias)
        return actor.eval()


class StackedTwinQ(nn.Module):
    """S twin-Q ensembles (2 critics per seed) as one (2S)-member ensemble: -> (S, 2, B)."""

    def __init__(self, twins: Sequence[nn.Module]) -> None:
        super().__init__()
        self.S = len(twins)
        per_layer = list(zip(*(t.layers for t in twins)))
        self.layers = nn.ModuleList(
            StackedLinear(torch.cat([m.weight.detach() for m in ms]), torch.cat([m.bias.detach() for m in ms]))
            for ms in per_layer)

    def member(self, i: int) -> TwinQ:
        """Seed ``i``'s twin critics as a plain :class:`~safectrl.rl.sac.TwinQ` (a copy of its weights)."""
        sizes = [self.layers[0].weight.shape[1]] + [layer.weight.shape[2] for layer in self.layers]
        twin = TwinQ(sizes[0], 0, tuple(sizes[1:-1]))  # obs_dim + act_dim in, as the stacked layers
        with torch.no_grad():
            for dst, src in zip(twin.layers, self.layers):
                dst.weight.copy_(src.weight[2 * i:2 * i + 2])
                dst.bias.copy_(src.bias[2 * i:2 * i + 2])
        return twin

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat((obs, act), dim=-1)  # (S, B, d)
        S, B, d = x.shape
        x = x.unsqueeze(1).expand(S, 2, B, d).reshape(S * 2, B, d)
        for layer in self.layers[:-1]:
            x = layer(x).relu_()
        return self.layers[-1](x).view(S, 2, B)


class StackedAdam:
    """Adam over parameters stacked along a leading seed axis; each seed's numbers are exactly
    those it gets stacked alone, second of two or tenth of ten.

    Fused Adam (the fastest: one call per step) runs a vector loop and a scalar tail that round
    differently, and which of a seed's elements fall in the tail depends on how many seeds are
    stacked: a seed's 4 head biases moved by 1e-9 with the batch, and then its run diverged. With
    every seed's block a multiple of :data:`BLOCK` elements no tail is left and fused Adam is exact
    (biases are padded for it); a tensor whose block is not (a weight at an odd width) is stepped
    by foreach Adam, exact at any size but slower. ``tests/test_batched_sac.py`` checks both at
    every place in stacks of 1 to 10."""

    def __init__(self, params: Any, seeds: int, lr: float) -> None:
        params = list(params)
        fused = [p for p in params if (p.numel() // seeds) % BLOCK == 0]
        rest = [p for p in params if (p.numel() // seeds) % BLOCK != 0]
        self.optimizers = ([torch.optim.Adam(fused, lr=lr, fused=True)] if fused else []) + \
                          ([torch.optim.Adam(rest, lr=lr, foreach=True)] if rest else [])

    def zero_grad(self, set_to_none: bool = True) -> None:
        for opt in self.optimizers:
            opt.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        for opt in self.optimizers:
            opt.step()

    def state_dict(self) -> dict[str, Any]:
        return {"optimizers": [opt.state_dict() for opt in self.optimizers]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for opt, st in zip(self.optimizers, state["optimizers"], strict=True):
            opt.load_state_dict(st)


class BatchedSACLearner:
    """The seeds' networks, optimisers and one gradient step for all of them (the order of
    :class:`~safectrl.rl.sac.SACLearner`)."""

    def __init__(self, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray, cfg: SACConfig,
                 seeds: Sequence[int], learners: Sequence[SACLearner] | None = None) -> None:
        """``learners``: the seeds' one-seed learners to stack (their networks and entropy
        coefficients, e.g. started from a guide); default: each built under
        ``torch.manual_seed(seed)``, as a one-seed run builds it."""
        self.cfg, self.S = cfg, len(seeds)
        if learners is None:
            learners = []
            for s in seeds:  # each seed's initial weights exactly as its one-seed run draws them
                torch.manual_seed(s)
                learners.append(SACLearner(obs_dim, act_dim, low, high, cfg))
        if len(learners) != self.S:
            raise ConfigError(f"BatchedSACLearner: {len(learners)} learners for {self.S} seeds")
        self.actor = StackedActor([m.actor for m in learners])
        self.qf = StackedTwinQ([m.qf for m in learners])
        self.qf_target = StackedTwinQ([m.qf_target for m in learners]).requires_grad_(False)
        self.log_alpha_padded = torch.zeros(self.S, BLOCK)  # padded for fused Adam, as the biases
        self.log_alpha_padded[:, :1] = torch.stack([m.log_alpha.detach().reshape(1) for m in learners])
        self.log_alpha_padded.requires_grad_(cfg.autotune_alpha)
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        self.actor_opt = StackedAdam(self.actor.parameters(), self.S, cfg.learning_rate)
        self.q_opt = StackedAdam(self.qf.parameters(), self.S, cfg.learning_rate)
        self.alpha_opt = StackedAdam([self.log_alpha_padded], self.S, cfg.learning_rate)
        self._q_params = list(self.qf.parameters())
        self._q_target_params = list(self.qf_target.parameters())
        self.generators = [torch.Generator().manual_seed(int(np.random.SeedSequence([s, 0x70C4]).generate_state(1)[0]))
                           for s in seeds]
        self.last: dict[str, torch.Tensor] = {}

    @property
    def log_alpha(self) -> torch.Tensor:
        """Each seed's log entropy coefficient, (S, 1)."""
        return self.log_alpha_padded[:, :1]

    def noise(self, batch: int) -> torch.Tensor:
        """Standard normal noise (S, batch, act_dim), each seed from its own generator."""
        a = self.actor.act_dim
        return torch.stack([torch.randn(batch, a, generator=g) for g in self.generators])

    def alphas(self) -> np.ndarray:
        return self.log_alpha.detach().exp().numpy()[:, 0].astype(float)

    def update(self, rows: torch.Tensor, dims: tuple[int, int],
               actor_extra: Callable[[StackedActor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> None:
        """One gradient step of every seed on ``rows`` (S, B, width): each seed's minibatch.
        ``actor_extra(actor, obs, act) -> (S,)``: a per-seed term added to each seed's actor loss
        (SER's pulling term), from the minibatch's observations and stored actions."""
        cfg = self.cfg
        o, a = dims
        obs, act = rows[..., :o], rows[..., o:o + a]
        rew, nxt = rows[..., o + a], rows[..., o + a + 2:2 * o + a + 2]
        term = rows[..., 2 * o + a + 2]
        B = rows.shape[1]
        pi, log_prob = self.actor.sample(obs, self.noise(B))
        alpha = self.log_alpha.detach().exp()  # (S, 1)
        if cfg.autotune_alpha:
            alpha_losses = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean(1)  # (S,)
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_losses.sum().backward()
            self.alpha_opt.step()
            self.last["alpha_loss"] = alpha_losses.detach()

        with torch.no_grad():
            next_a, next_log_prob = self.actor.sample(nxt, self.noise(B))
            next_q = self.qf_target(nxt, next_a).min(1).values - alpha * next_log_prob
            y = rew + cfg.gamma * (1.0 - term) * next_q  # bootstraps on truncation, not termination
        q = self.qf(obs, act)
        qf_losses = 0.5 * (q - y.unsqueeze(1)).square().mean(2).sum(1)  # (S,)
        self.q_opt.zero_grad(set_to_none=True)
        qf_losses.sum().backward()
        self.q_opt.step()

        for p in self._q_params:
            p.requires_grad_(False)
        q_pi = self.qf(obs, pi).min(1).values
        for p in self._q_params:
            p.requires_grad_(True)
        actor_losses = (alpha * log_prob - q_pi).mean(1)  # (S,): SAC's loss, as one seed's
        loss = actor_losses.sum()
        if actor_extra is not None:
            extra = actor_extra(self.actor, obs, act)
            loss = loss + extra.sum()
            self.last["extra"] = extra.detach()
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_opt.step()

        polyak_update(self._q_params, self._q_target_params, cfg.tau)
        self.last.update(qf_loss=qf_losses.detach(), actor_loss=actor_losses.detach(), log_prob=log_prob.detach())

    def diagnostics(self) -> list[dict[str, float]]:
        """Each seed's last update as :meth:`SACLearner.diagnostics` gives one seed's (losses,
        entropy, alpha)."""
        alphas = self.alphas()
        out = []
        for i in range(self.S):
            d = {k: float(v[i]) for k, v in self.last.items() if k not in ("log_prob", "extra")}
            if "log_prob" in self.last:
                d["entropy"] = -float(self.last["log_prob"][i].mean())
            d["alpha"] = float(alphas[i])
            out.append(d)
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "qf": self.qf.state_dict(), "qf_target": self.qf_target.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(), "actor_opt": self.actor_opt.state_dict(),
                "q_opt": self.q_opt.state_dict(), "alpha_opt": self.alpha_opt.state_dict(),
                "generators": [g.get_state() for g in self.generators]}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.actor.load_state_dict(s["actor"])
        self.qf.load_state_dict(s["qf"])
        self.qf_target.load_state_dict(s["qf_target"])
        with torch.no_grad():
            self.log_alpha_padded[:, :1] = s["log_alpha"]
        self.actor_opt.load_state_dict(s["actor_opt"])
        self.q_opt.load_state_dict(s["q_opt"])
        self.alpha_opt.load_state_dict(s["alpha_opt"])
        for g, state in zip(self.generators, s["generators"]):
            g.set_state(state)


CHECKPOINT = "sac-batched-2"
"""The algorithm name of a batched SAC checkpoint (:func:`safectrl.rl.common.save_checkpoint`)."""


class _SACBatch(SeedBatch):
    """Batched SAC's loop: each seed acts uniformly at random while warming up, then by its own
    actor's sample; an action filter (if the seed has one) reshapes the action, and the executed
    action is stored."""

    algo, label = CHECKPOINT, "sac"

    def __init__(self, *args: Any, filters: list[ActionFilter | None], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.filters = filters

    def behaviour_step(self, obs: np.ndarray, callback: BatchCallback | None) -> None:
        if self.step < self.cfg.learning_starts:
            a_all = np.stack([r.uniform(-1.0, 1.0, self.act_dim) for r in self.rngs])
        else:
            with torch.no_grad():
                a_all = self.learner.actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(1),
                                                  self.learner.noise(1))[0][:, 0].numpy().astype(np.float64)
        for i in range(self.S):
            a = a_all[i]
            action = self.bias + self.scale * a
            if self.filters[i] is not None:
                action, intervened = apply_filter(self.filters[i], obs[i], action, self.low, self.high)
                a = (action - self.bias) / self.scale
            else:
                intervened = False
            self.execute(i, obs, action, a, intervened, callback)


def train_batched(env_fns: Sequence[EnvFn], cfg: SACConfig, seeds: Sequence[int], *,
                  action_filters: Sequence[ActionFilter | None] | None = None,
                  callback: BatchCallback | None = None, progress: bool = False) -> list[TrainResult]:
    """Train SAC for every seed in ``seeds`` at once, seed ``seeds[i]`` on ``env_fns[i]()``, each
    for ``cfg.total_steps`` steps (``cfg.seed`` is not used). Returns one
    :class:`~safectrl.rl.common.TrainResult` per seed, in order; each one's ``wall_time`` is the
    whole batch's. ``cfg.checkpoint_path`` holds the whole batch (resumed when it exists)."""
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds) or len(env_fns) != len(seeds):
        raise ConfigError(f"train_batched: need one environment per seed and distinct seeds; got {len(env_fns)} "
                          f"environments for seeds {seeds}")
    filters = list(action_filters) if action_filters is not None else [None] * len(seeds)
    t0 = time.perf_counter()
    set_torch_threads(cfg.torch_threads)
    envs, rngs, box = seeded_envs(env_fns, seeds)
    low, high, obs_dim, act_dim = box[:4]
    learner = BatchedSACLearner(obs_dim, act_dim, low, high, cfg, seeds)
    batch = _SACBatch(envs, rngs, box, cfg, seeds, learner, t0, filters=filters)
    batch.resume()
    batch.run(callback, progress)
    return batch.results()


__all__ = ["BLOCK", "CHECKPOINT", "BatchedSACLearner", "StackedActor", "StackedAdam", "StackedLinear", "StackedTwinQ",
           "train_batched"]

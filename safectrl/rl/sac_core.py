"""Soft actor-critic's parts (Haarnoja et al. 2018, "SAC: algorithms and applications"): its
settings, a squashed Gaussian actor, twin Q critics with Polyak-averaged targets, automatic
entropy tuning, and one seed's gradient step (:class:`SACLearner`, the learner SER and Recovery
RL build on and the seed-batched learner stacks).

The training loop is one, for one seed or many: :func:`safectrl.rl.batched_sac.train_batched`,
of which :func:`safectrl.rl.sac.train` is the batch of one. The critics are evaluated as one
batched matmul ensemble, with no weight gradients for the critics in the actor's backward pass,
and a single fused Polyak update.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from safectrl.rl.buffers import ReplayBatch
from safectrl.rl.common import mlp
from safectrl.validation import POSITIVE, Checked, in_range

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # as stable-baselines3


def warm_up_steps(total_steps: int) -> int:
    """Steps of uniform random actions before the first update, when a run does not choose: a
    tenth of its training steps, at most 1,000 (the guide's and the SAC-based methods' rule)."""
    return min(1000, int(total_steps) // 10)


@dataclass(frozen=True)
class SACConfig(Checked):
    """Soft actor-critic hyperparameters (defaults: stable-baselines3's)."""

    seed: int = 0
    """Seeds python, numpy, torch and the environment's resets."""
    total_steps: int = field(default=100_000, metadata=in_range(1))
    """Environment steps to train for."""
    buffer_size: int = field(default=1_000_000, metadata=in_range(1))
    """Replay capacity in transitions (allocated: ``min(buffer_size, total_steps)``)."""
    learning_starts: int = field(default=100, metadata=in_range(0))
    """Steps of uniform random actions before the first update."""
    batch_size: int = field(default=256, metadata=in_range(1))
    """Transitions per gradient step."""
    gamma: float = field(default=0.99, metadata=in_range(0.0, 1.0))
    """Discount factor."""
    tau: float = field(default=0.005, metadata=in_range(0.0, 1.0, open_lo=True))
    """Polyak coefficient of the target critics (1: hard copy)."""
    learning_rate: float = field(default=3e-4, metadata=POSITIVE)
    """Adam step size of actor, critics and entropy coefficient."""
    hidden_sizes: tuple[int, ...] = field(default=(256, 256), metadata=in_range(1, min_items=1))
    """Hidden layer widths of the actor and of each critic (ReLU)."""
    train_freq: int = field(default=1, metadata=in_range(1))
    """Update every ``train_freq`` environment steps ..."""
    gradient_steps: int = field(default=1, metadata=in_range(0))
    """... with this many gradient steps each time."""
    alpha_init: float = field(default=1.0, metadata=POSITIVE)
    """Initial entropy coefficient."""
    autotune_alpha: bool = True
    """Tune the entropy coefficient towards ``target_entropy``; False keeps ``alpha_init``."""
    target_entropy: float | None = None
    """Target policy entropy; ``None``: ``-act_dim``."""
    cost_penalty: float = field(default=0.0, metadata=in_range(0.0))
    """Learn from ``reward - cost_penalty * info["cost"]`` (RP); records keep the env reward."""
    torch_threads: int = field(default=1, metadata=in_range(1))
    """torch intra-op threads for this process."""
    checkpoint_path: str | None = None
    """Checkpoint file; if it exists when ``train`` starts, the run resumes from it."""
    checkpoint_every: int = field(default=0, metadata=in_range(0))
    """Save every this many steps (0: only at the end); mid-episode too: a resume replays the
    episode in progress from its reset."""
    log_every: int = field(default=1000, metadata=in_range(1))
    """Append losses and entropy to ``TrainResult.updates`` every this many steps."""


@dataclass(frozen=True)
class RPConfig(SACConfig):
    """RP: SAC on ``reward - cost_penalty * cost`` (cost = 1 per step in violation)."""

    cost_penalty: float = field(default=50.0, metadata=in_range(0.0))
    """Reward penalty per unit of cost (default: the tasks' success bonus)."""


# ---------------------------------------------------------------------------------------------
# Networks


class SquashedGaussianActor(nn.Module):
    """``a = tanh(mu + sigma * eps)`` in [-1, 1], rescaled to the env's action box by ``act``."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.trunk = mlp([obs_dim, *hidden], nn.ReLU, output_activation=True)
        self.mu = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)
        self.register_buffer("action_scale", torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(obs)
        return self.mu(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action in [-1, 1] and its log-density (tanh-corrected)."""
        mu, log_std = self(obs)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        a = torch.tanh(u)
        # log N(u; mu, sigma) - log|d tanh/du|, the latter as 2 (log 2 - u - softplus(-2u)) (stable).
        log_prob = (-0.5 * eps.square() - log_std - 0.5 * math.log(2 * math.pi)
                    - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return a, log_prob

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """The action for ``obs`` (one observation or a batch) in env units."""
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        single = x.dim() == 1
        x = x.unsqueeze(0) if single else x
        a = torch.tanh(self(x)[0]) if deterministic else self.sample(x)[0]
        out = (a * self.action_scale + self.action_bias).numpy().astype(np.float64)
        return out[0] if single else out


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied as one batched matmul: (n, B, in) -> (n, B, out)."""

    def __init__(self, n: int, d_in: int, d_out: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(d_in)  # nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class TwinQ(nn.Module):
    """Two Q(s, a) networks evaluated together; ``forward`` returns (2, B)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...], n: int = 2) -> None:
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.n = n
        self.layers = nn.ModuleList(EnsembleLinear(n, sizes[i], sizes[i + 1]) for i in range(len(sizes) - 1))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat((obs, act), dim=-1)
        x = x.unsqueeze(0).expand(self.n, *x.shape)
        for layer in self.layers[:-1]:
            x = layer(x).relu_()
        return self.layers[-1](x).squeeze(-1)


def polyak_update(params: list[torch.Tensor], target: list[torch.Tensor], tau: float) -> None:
    """``target <- (1 - tau) target + tau params`` in one fused call."""
    with torch.no_grad():
        torch._foreach_lerp_(target, params, tau)


@torch.no_grad()
def soft_td_target(batch: ReplayBatch, actor: SquashedGaussianActor, qf_target: TwinQ, alpha: torch.Tensor | float,
                   gamma: float) -> torch.Tensor:
    """``r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s'))``, ``a' ~ pi(s')``:
    bootstraps on truncation (``next_observations`` is the true final observation), not on
    termination. Uses ``batch.rewards`` as stored (RP: already penalised)."""
    next_a, next_log_prob = actor.sample(batch.next_observations)
    next_q = qf_target(batch.next_observations, next_a).min(0).values - alpha * next_log_prob
    return batch.rewards + gamma * (1.0 - batch.terminated) * next_q


# ---------------------------------------------------------------------------------------------
# The learner


class SACLearner:
    """Networks, optimisers and one gradient step (stable-baselines3's order of updates)."""

    def __init__(self, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray, cfg: SACConfig) -> None:
        self.cfg = cfg
        self.actor = SquashedGaussianActor(obs_dim, act_dim, cfg.hidden_sizes, low, high)
        self.qf = TwinQ(obs_dim, act_dim, cfg.hidden_sizes)
        self.qf_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.log_alpha = torch.full((1,), math.log(cfg.alpha_init), requires_grad=cfg.autotune_alpha)
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        adam = dict(lr=cfg.learning_rate, fused=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), **adam)
        self.q_opt = torch.optim.Adam(self.qf.parameters(), **adam)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], **adam)
        self._q_params = list(self.qf.parameters())
        self._q_target_params = list(self.qf_target.parameters())
        self.last: dict[str, torch.Tensor] = {}

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def update(self, batch: ReplayBatch) -> None:
        cfg = self.cfg
        obs, act = batch.observations, batch.actions
        pi, log_prob = self.actor.sample(obs)
        alpha = self.log_alpha.detach().exp()
        if cfg.autotune_alpha:
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            self.last["alpha_loss"] = alpha_loss.detach()

        y = soft_td_target(batch, self.actor, self.qf_target, alpha, cfg.gamma)
        q = self.qf(obs, act)
        qf_loss = 0.5 * (q - y).square().mean(1).sum()
        self.q_opt.zero_grad(set_to_none=True)
        qf_loss.backward()
        self.q_opt.step()

        for p in self._q_params:  # no weight gradients for the critics in the actor's pass
            p.requires_grad_(False)
        q_pi = self.qf(obs, pi).min(0).values
        for p in self._q_params:
            p.requires_grad_(True)
        actor_loss = (alpha * log_prob - q_pi).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        polyak_update(self._q_params, self._q_target_params, cfg.tau)
        self.last.update(qf_loss=qf_loss.detach(), actor_loss=actor_loss.detach(), log_prob=log_prob.detach())

    def diagnostics(self) -> dict[str, float]:
        d = {k: float(v) for k, v in self.last.items() if k != "log_prob"}
        if "log_prob" in self.last:
            d["entropy"] = -float(self.last["log_prob"].mean())
        d["alpha"] = self.alpha
        return d

    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "qf": self.qf.state_dict(), "qf_target": self.qf_target.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(), "actor_opt": self.actor_opt.state_dict(),
                "q_opt": self.q_opt.state_dict(), "alpha_opt": self.alpha_opt.state_dict()}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.actor.load_state_dict(s["actor"])
        self.qf.load_state_dict(s["qf"])
        self.qf_target.load_state_dict(s["qf_target"])
        with torch.no_grad():
            self.log_alpha.copy_(s["log_alpha"])
        self.actor_opt.load_state_dict(s["actor_opt"])
        self.q_opt.load_state_dict(s["q_opt"])
        self.alpha_opt.load_state_dict(s["alpha_opt"])


__all__ = ["LOG_STD_MAX", "LOG_STD_MIN", "RPConfig", "SACConfig", "SACLearner", "SquashedGaussianActor", "TwinQ",
           "polyak_update", "soft_td_target", "warm_up_steps"]

"""Recovery RL's safety critic ``Q_risk(p, a)``, the recovery policy that minimises it over a fixed
candidate set, and the switch between the task policy and the recovery policy
(:mod:`safectrl.rl.recovery` trains them with SAC; the paper: Thananjeyan et al. 2021).

    Q_risk(p, a) = c + (1 - c) * gamma_safe * Q_risk_target(p', pi_rec(p'))     (violations terminal)
    pi_rec(p)    = argmin_a Q_risk(p, a)            over a fixed candidate set (see candidate_actions)
    executed a   = a_task  if Q_risk(p, a_task) <= eps_risk  else  pi_rec(p)

:class:`SafetyCriticLearner` fits ``Q_risk`` on a store of transitions (offline first, online
appended); :func:`pretrain_safety_critic` is its offline fit; :func:`recovery_filter` the switch
of a trained critic, usable as an ``action_filter``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from safectrl import tasks
from safectrl.critic.model import Transitions
from safectrl.errors import ConfigError
from safectrl.rl.common import generator_state, mlp, set_generator_state
from safectrl.rl.recovery_config import RecoveryConfig

class SafetyCritic(nn.Module):
    """``Q_risk(p, a)`` in ``[0, 1]``: ``critic(p, a)`` maps ``(N, dim)``, ``(N, dim)`` to ``(N,)``."""

    def __init__(self, dim: int, low: np.ndarray, high: np.ndarray, hidden: tuple[int, ...],
                 input_scale: float = 3.0) -> None:
        super().__init__()
        self.dim = int(dim)
        low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("inv_half", 2.0 * input_scale / (high - low))
        self.net = mlp([2 * self.dim, *hidden, 1], nn.Tanh)

    def forward(self, p: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(torch.cat(((p - self.center) * self.inv_half, a), -1)).squeeze(-1))

    @torch.no_grad()
    def evaluate(self, p: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``Q_risk`` at numpy ``(..., dim)`` positions and actions (broadcast), without gradients."""
        p, a = np.broadcast_arrays(np.asarray(p, dtype=np.float32), np.asarray(a, dtype=np.float32))
        q = self(torch.from_numpy(p.reshape(-1, self.dim).copy()), torch.from_numpy(a.reshape(-1, self.dim).copy()))
        return q.numpy().astype(np.float64).reshape(p.shape[:-1])


def candidate_actions(dim: int, n_directions: int = 16) -> np.ndarray:
    """The recovery policy's fixed candidates ``(K, dim)`` in ``[-1, 1]``: ``n_directions`` unit
    vectors (2-D: evenly spaced angles; 3-D: a Fibonacci sphere), each at Euclidean speed 1 and
    1/2 (the same in every direction), and the zero action. With 16 directions neighbours are 22.5
    degrees apart: a brute-force
    minimiser that is exact enough for 2-3 action dimensions and needs no gradient."""
    if dim == 2:
        t = 2 * math.pi * np.arange(n_directions) / n_directions
        u = np.stack((np.cos(t), np.sin(t)), 1)
    elif dim == 3:
        k = np.arange(n_directions) + 0.5
        z, phi = 1 - 2 * k / n_directions, math.pi * (1 + 5 ** 0.5) * k
        r = np.sqrt(1 - z ** 2)
        u = np.stack((r * np.cos(phi), r * np.sin(phi), z), 1)
    else:
        raise ConfigError(f"candidate actions are defined for 2-D and 3-D tasks, not {dim}-D")
    return np.concatenate((u, 0.5 * u, np.zeros((1, dim))))


@dataclass
class SwitchOutcome:
    """One decision of the switch: the executed action, whether recovery took over, ``Q_risk`` of
    the task action and of the executed one."""

    action: np.ndarray
    intervened: bool
    risk: float
    executed_risk: float


class RecoverySwitch:
    """``switch(obs, a_task)``: the task action if ``Q_risk(p, a_task) <= eps_risk``, else the
    recovery action ``argmin_a Q_risk(p, a)`` over the candidates and ``a_task``. Usable as SAC's
    and :func:`~safectrl.rl.common.evaluate`'s ``action_filter``."""

    def __init__(self, critic: SafetyCritic, eps_risk: float, candidates: np.ndarray) -> None:
        self.critic, self.eps_risk, self.dim = critic, float(eps_risk), critic.dim
        self._a = torch.cat((torch.zeros(1, self.dim), torch.as_tensor(candidates, dtype=torch.float32)))
        self._p = torch.zeros_like(self._a)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, action: np.ndarray) -> SwitchOutcome:
        action = np.asarray(action, dtype=np.float64)
        self._p[:] = torch.as_tensor(np.asarray(obs[:self.dim], dtype=np.float32))
        self._a[0] = torch.as_tensor(np.clip(action, -1.0, 1.0), dtype=torch.float32)
        q = self.critic(self._p, self._a)
        risk = float(q[0])
        if risk <= self.eps_risk:
            return SwitchOutcome(action, False, risk, risk)
        i = int(torch.argmin(q))
        return SwitchOutcome(self._a[i].numpy().astype(np.float64), i != 0, risk, float(q[i]))


def recovery_filter(critic: SafetyCritic, eps_risk: float = 0.2, n_directions: int = 16) -> RecoverySwitch:
    """The task-policy / recovery switch of a trained ``Q_risk``, as an ``action_filter``."""
    return RecoverySwitch(critic, eps_risk, candidate_actions(critic.dim, n_directions))


class SwitchedPolicy:
    """The final controller: ``act(obs)`` is the task policy's action passed through the switch."""

    def __init__(self, policy: Any, switch: RecoverySwitch) -> None:
        self.policy, self.switch = policy, switch

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return self.switch(obs, self.policy.act(obs, deterministic=deterministic)).action


# ---------------------------------------------------------------------------------------------
# Learning Q_risk


class SafetyCriticLearner:
    """``Q_risk``, its Polyak target, and a store of transitions (offline first, online appended)."""

    def __init__(self, dim: int, low: np.ndarray, high: np.ndarray, cfg: RecoveryConfig, capacity: int) -> None:
        self.cfg = cfg
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.critic = SafetyCritic(dim, low, high, cfg.hidden_sizes, cfg.input_scale)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.candidates = torch.as_tensor(candidate_actions(dim, cfg.n_directions), dtype=torch.float32)
        self.rng = np.random.default_rng([cfg.seed, 0x2EC0])
        self.data = torch.zeros(capacity, 3 * dim + 2)  # rows: p, a, p_next, c, done
        self.n, self.dim = 0, dim
        self.violating = np.zeros(capacity, dtype=np.int64)  # row indices with c > 0
        self.n_violating = 0
        self.n_pos = round(cfg.violation_fraction * cfg.batch_size)
        self.losses: list[float] = []

    def add(self, p: Any, a: Any, p_next: Any, c: Any, done: Any) -> None:
        rows = torch.as_tensor(np.column_stack((p, a, p_next, c, done)), dtype=torch.float32)
        if self.n + len(rows) > len(self.data):
            raise ConfigError(f"the safety critic's store holds {len(self.data)} transitions, "
                              f"{self.n + len(rows)} were added")
        self.data[self.n:self.n + len(rows)] = rows
        hits = self.n + np.flatnonzero(rows[:, -2].numpy() > 0)
        self.violating[self.n_violating:self.n_violating + len(hits)] = hits
        self.n_violating += len(hits)
        self.n += len(rows)

    @torch.no_grad()
    def bellman_target(self, p_next: torch.Tensor, c: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """``c + (1 - c) gamma_safe min_k Q_target(p', a_k)``; where ``done`` (a violation) just
        ``c``: the min over candidates is ``Q_target(p', pi_rec(p'))``."""
        b, k = len(p_next), len(self.candidates)
        q = self.target(p_next.repeat_interleave(k, 0), self.candidates.repeat(b, 1)).view(b, k).min(1).values
        return torch.where(done > 0, c, c + (1 - c) * self.cfg.gamma_safe * q)

    def update(self, lr: float | None = None) -> float:
        d, n_pos = self.dim, self.n_pos if self.n_violating else 0
        idx = self.rng.integers(0, self.n, size=self.cfg.batch_size)
        idx[:n_pos] = self.violating[self.rng.integers(0, max(self.n_violating, 1), size=n_pos)]
        rows = self.data[torch.from_numpy(idx)]
        p, a, p_next, c, done = rows[:, :d], rows[:, d:2 * d], rows[:, 2 * d:3 * d], rows[:, -2], rows[:, -1]
        loss = (self.critic(p, a) - self.bellman_target(p_next, c, done)).square().mean()
        if lr is not None:
            self.opt.param_groups[0]["lr"] = lr
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.target.parameters()), list(self.critic.parameters()), self.cfg.tau)
        self.losses.append(loss.item())
        return self.losses[-1]

    def state_dict(self) -> dict[str, Any]:
        """Everything that changes while it learns online (for a batch's checkpoint)."""
        return {"critic": self.critic.state_dict(), "target": self.target.state_dict(), "opt": self.opt.state_dict(),
                "rng": generator_state(self.rng), "data": self.data[:self.n].clone(),
                "violating": torch.from_numpy(self.violating[:self.n_violating].copy()),
                "losses": torch.tensor(self.losses, dtype=torch.float64)}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        if len(s["data"]) > len(self.data):
            raise ConfigError(f"a safety critic's checkpoint holds {len(s['data'])} transitions, this store "
                              f"{len(self.data)}")
        self.critic.load_state_dict(s["critic"])
        self.target.load_state_dict(s["target"])
        self.opt.load_state_dict(s["opt"])
        set_generator_state(self.rng, s["rng"])
        self.n, self.n_violating = len(s["data"]), len(s["violating"])
        self.data[:self.n] = s["data"]
        self.violating[:self.n_violating] = s["violating"].numpy()
        self.losses = s["losses"].tolist()

    def transitions(self, start: int = 0) -> Transitions:
        """The stored transitions from row ``start`` on, as float64 :class:`Transitions`."""
        d, rows = self.dim, self.data[start:self.n].double().numpy()
        return Transitions(rows[:, :d], rows[:, d:2 * d], rows[:, 2 * d:3 * d], rows[:, -2], rows[:, -1])

    def pretrain(self, updates: int) -> np.ndarray:
        """``updates`` gradient steps, learning rate cosine-decayed from ``lr`` to ``lr / 10`` (the
        rate of later online updates)."""
        lr = self.cfg.lr
        for k in range(updates):
            self.update(lr * (0.1 + 0.45 * (1 + math.cos(math.pi * k / updates))))
        self.opt.param_groups[0]["lr"] = 0.1 * lr
        return np.array(self.losses[-updates:] if updates else [])


def pretrain_safety_critic(offline: Transitions, task: Any, cfg: RecoveryConfig,
                           capacity: int = 0) -> SafetyCriticLearner:
    """Fit ``Q_risk`` on ``offline`` for ``cfg.pretrain_updates`` steps (``task``: a TaskSpec or an
    env with ``.unwrapped.task``, for the dimension and the workspace box)."""
    spec = tasks.load(task) if isinstance(task, str) else getattr(getattr(task, "unwrapped", task), "task", task)
    if len(offline) == 0 or offline.p.shape[1] != spec.dim or offline.violations == 0:
        raise ConfigError(f"offline data of {len(offline)} transitions ({offline.violations} violations): Recovery RL "
                          f"needs {spec.dim}-D transitions that include violations")
    learner = SafetyCriticLearner(spec.dim, np.array(spec.workspace.low), np.array(spec.workspace.high), cfg,
                                  len(offline) + capacity)
    learner.add(offline.p, offline.a, offline.p_next, offline.c, offline.done)
    learner.pretrain(cfg.pretrain_updates)
    return learner


__all__ = ["RecoverySwitch", "SafetyCritic", "SafetyCriticLearner", "SwitchOutcome", "SwitchedPolicy",
           "candidate_actions", "pretrain_safety_critic", "recovery_filter"]

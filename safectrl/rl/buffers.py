"""Experience storage with a cost channel: a replay buffer (off-policy) and a rollout buffer
(on-policy), and generalised advantage estimation for reward and cost.

Both buffers keep ``terminated`` (the MDP ended: no bootstrap) apart from ``truncated`` (the
time limit cut the episode: bootstrap from the value of the final observation). The replay
buffer stores the true final observation as ``next_obs`` of a truncated step (not the reset one).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch


class ReplayBatch(NamedTuple):
    """A minibatch of transitions, float32 tensors with batch dimension first."""

    observations: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    costs: torch.Tensor
    next_observations: torch.Tensor
    terminated: torch.Tensor
    """1.0 where the episode ended in the MDP (no bootstrap)."""
    truncated: torch.Tensor
    """1.0 where the time limit cut the episode (bootstrap from ``next_observations``)."""


class ReplayBuffer:
    """A ring buffer of transitions ``(obs, action, reward, cost, next_obs, terminated, truncated)``.

    All fields live in one float32 matrix, one row per transition, so a minibatch is a single
    gather (one numpy fancy index, one ``torch.from_numpy``).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        o, a = self.obs_dim, self.act_dim
        self._sl_obs = slice(0, o)
        self._sl_act = slice(o, o + a)
        self._i_rew, self._i_cost = o + a, o + a + 1
        self._sl_next = slice(o + a + 2, 2 * o + a + 2)
        self._i_term, self._i_trunc = 2 * o + a + 2, 2 * o + a + 3
        self.width = 2 * o + a + 4
        self._data = np.zeros((self.capacity, self.width), dtype=np.float32)
        self.pos = 0
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, cost: float, next_obs: np.ndarray,
            terminated: bool, truncated: bool) -> None:
        row = self._data[self.pos]
        row[self._sl_obs] = obs
        row[self._sl_act] = action
        row[self._i_rew] = reward
        row[self._i_cost] = cost
        row[self._sl_next] = next_obs
        row[self._i_term] = terminated
        row[self._i_trunc] = truncated
        self.pos += 1
        if self.pos == self.capacity:
            self.pos, self.full = 0, True

    def last_next_obs(self) -> np.ndarray:
        """The next observation of the transition added last (float32, as stored)."""
        if len(self) == 0:
            raise ValueError("the buffer is empty")
        return self._data[(self.pos - 1) % self.capacity, self._sl_next].copy()

    def sample(self, batch_size: int, rng: np.random.Generator) -> ReplayBatch:
        """``batch_size`` transitions drawn uniformly with replacement using ``rng``."""
        idx = rng.integers(0, len(self), size=batch_size)
        return self._batch(torch.from_numpy(self._data[idx]))

    def _batch(self, rows: torch.Tensor) -> ReplayBatch:
        return ReplayBatch(rows[:, self._sl_obs], rows[:, self._sl_act], rows[:, self._i_rew],
                           rows[:, self._i_cost], rows[:, self._sl_next], rows[:, self._i_term],
                           rows[:, self._i_trunc])

    def all(self) -> ReplayBatch:
        """Every stored transition, oldest first (a copy)."""
        rows = self._data[: len(self)] if not self.full else np.roll(self._data, -self.pos, axis=0)
        return self._batch(torch.from_numpy(np.array(rows)))

    def state_dict(self) -> dict[str, Any]:
        return {"data": torch.from_numpy(self._data[: len(self)].copy()), "pos": self.pos, "full": self.full,
                "capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict`. With another capacity (a run resumed with a longer
        budget), the newest transitions that fit are kept, oldest first."""
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ValueError(f"replay buffer shape mismatch: obs/act dims {(state['obs_dim'], state['act_dim'])} "
                             f"vs {(self.obs_dim, self.act_dim)}")
        data = state["data"].numpy()
        if state["capacity"] == self.capacity:
            self._data[: len(data)] = data
            self.pos, self.full = int(state["pos"]), bool(state["full"])
            return
        ordered = np.roll(data, -int(state["pos"]), axis=0) if state["full"] else data
        ordered = ordered[-self.capacity:]
        self._data[: len(ordered)] = ordered
        self.full = len(ordered) == self.capacity
        self.pos = 0 if self.full else len(ordered)


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray, terminated: np.ndarray,
                truncated: np.ndarray, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation (Schulman et al. 2016) over one rollout.

    ``next_values[t]`` is the value of the observation that followed step ``t`` (for a truncated
    step: of its final observation, not the reset one). Then
    ``delta_t = r_t + gamma * (1 - terminated_t) * next_values[t] - values[t]`` and
    ``A_t = delta_t + gamma * lam * (1 - done_t) * A_{t+1}`` with ``done = terminated | truncated``.
    Returns ``(advantages, returns = advantages + values)``, float32. Used for reward and cost.
    """
    n = len(rewards)
    adv = np.zeros(n, dtype=np.float64)
    not_term = 1.0 - np.asarray(terminated, dtype=np.float64)
    not_done = not_term * (1.0 - np.asarray(truncated, dtype=np.float64))
    deltas = rewards + gamma * not_term * next_values - values
    last = 0.0
    for t in range(n - 1, -1, -1):
        last = deltas[t] + gamma * lam * not_done[t] * last
        adv[t] = last
    return adv.astype(np.float32), (adv + values).astype(np.float32)


class RolloutBatch(NamedTuple):
    """A minibatch of an on-policy rollout, float32 tensors."""

    observations: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    cost_advantages: torch.Tensor
    cost_returns: torch.Tensor
    values: torch.Tensor
    cost_values: torch.Tensor


class RolloutBuffer:
    """``n_steps`` consecutive steps of one environment, with reward and cost values.

    Fill with :meth:`add`; then :meth:`finish` computes GAE for reward and cost, bootstrapping at
    the rollout's end and at truncations (from the values given to :meth:`add`), never at
    terminations. Read with :meth:`tensors` or :meth:`minibatches`; then :meth:`reset`.
    """

    def __init__(self, n_steps: int, obs_dim: int, act_dim: int) -> None:
        self.n_steps = int(n_steps)
        n = self.n_steps
        self.observations = np.zeros((n, obs_dim), dtype=np.float32)
        self.actions = np.zeros((n, act_dim), dtype=np.float32)
        self.log_probs = np.zeros(n, dtype=np.float32)
        self.rewards = np.zeros(n, dtype=np.float64)
        self.costs = np.zeros(n, dtype=np.float64)
        self.values = np.zeros(n, dtype=np.float64)
        self.cost_values = np.zeros(n, dtype=np.float64)
        self.terminated = np.zeros(n, dtype=bool)
        self.truncated = np.zeros(n, dtype=bool)
        self.final_values = np.zeros(n, dtype=np.float64)
        self.final_cost_values = np.zeros(n, dtype=np.float64)
        self.advantages = np.zeros(n, dtype=np.float32)
        self.returns = np.zeros(n, dtype=np.float32)
        self.cost_advantages = np.zeros(n, dtype=np.float32)
        self.cost_returns = np.zeros(n, dtype=np.float32)
        self.pos = 0

    @property
    def full(self) -> bool:
        return self.pos == self.n_steps

    def reset(self) -> None:
        self.pos = 0

    def add(self, obs: np.ndarray, action: np.ndarray, log_prob: float, reward: float, cost: float,
            value: float, cost_value: float, terminated: bool, truncated: bool,
            final_value: float = 0.0, final_cost_value: float = 0.0) -> None:
        """One step. ``final_value``/``final_cost_value``: values of the final observation, used
        only when ``truncated`` (the bootstrap)."""
        t = self.pos
        self.observations[t] = obs
        self.actions[t] = action
        self.log_probs[t] = log_prob
        self.rewards[t] = reward
        self.costs[t] = cost
        self.values[t] = value
        self.cost_values[t] = cost_value
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.final_values[t] = final_value
        self.final_cost_values[t] = final_cost_value
        self.pos += 1

    def _next(self, values: np.ndarray, final: np.ndarray, last: float) -> np.ndarray:
        nxt = np.empty_like(values)
        nxt[:-1] = values[1:]
        nxt[-1] = last
        return np.where(self.truncated, final, nxt)  # terminated entries are masked in compute_gae

    def finish(self, last_value: float, last_cost_value: float, gamma: float, lam: float,
               cost_gamma: float | None = None, cost_lam: float | None = None) -> None:
        """GAE for reward and cost; ``last_*``: values of the observation after the last step."""
        if not self.full:
            raise RuntimeError(f"rollout buffer holds {self.pos} of {self.n_steps} steps")
        cost_gamma = gamma if cost_gamma is None else cost_gamma
        cost_lam = lam if cost_lam is None else cost_lam
        self.advantages, self.returns = compute_gae(
            self.rewards, self.values, self._next(self.values, self.final_values, last_value),
            self.terminated, self.truncated, gamma, lam)
        self.cost_advantages, self.cost_returns = compute_gae(
            self.costs, self.cost_values, self._next(self.cost_values, self.final_cost_values, last_cost_value),
            self.terminated, self.truncated, cost_gamma, cost_lam)

    def tensors(self) -> RolloutBatch:
        """The whole rollout as one batch."""
        f = torch.from_numpy
        return RolloutBatch(f(self.observations), f(self.actions), f(self.log_probs), f(self.advantages),
                            f(self.returns), f(self.cost_advantages), f(self.cost_returns),
                            f(self.values.astype(np.float32)), f(self.cost_values.astype(np.float32)))

    def minibatches(self, batch_size: int, rng: np.random.Generator,
                    advantages: torch.Tensor | None = None) -> Iterator[RolloutBatch]:
        """A random permutation of the rollout in minibatches of ``batch_size`` (the last may be
        smaller). ``advantages`` replaces the stored reward advantages (e.g. normalised or
        combined with the cost ones)."""
        full = self.tensors()
        if advantages is not None:
            full = full._replace(advantages=advantages)
        perm = torch.from_numpy(rng.permutation(self.n_steps))
        for start in range(0, self.n_steps, batch_size):
            idx = perm[start:start + batch_size]
            yield RolloutBatch(*(x[idx] for x in full))


__all__ = ["ReplayBatch", "ReplayBuffer", "RolloutBatch", "RolloutBuffer", "compute_gae"]

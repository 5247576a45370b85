"""The constraint critic of SER (paper section IV-A): ``G(p)``, learned with a Bellman loss.

``G_phi(p)`` is an MLP of the tool-tip position with a sigmoid output in ``[0, 1]``: the
discounted probability that the exploring policy violates the constraint from ``p`` on, eq. (3).
It is fitted by the mean-squared Bellman error of eq. (4) on transitions ``(p, a, p_next, c,
done)`` from any policy, with target ``c + gamma_c * G_target(p_next) * (1 - done)``
(``G_target`` a Polyak copy); a violation (``c = 1``) ends the episode and is not bootstrapped.
Positions with ``G(p) > xi`` are risky.

    >>> from safectrl import critic
    >>> net, report = critic.train_for_task("circumnavigation")   # explore, train, score
    >>> report.score.iou, report.seconds
    >>> fn = critic.to_casadi(net, codegen=True)      # p (dim, 1) -> G (1, 1), dG (dim, 1)

The defaults (``gamma_c = 0.5``, ``xi = 0.25``, 60,000 exploration steps, 3,000 updates) were
chosen by measurement so that ``{G > xi}`` matches the true constraint dilated by one control
step's reach (see :func:`geometry_score`). The network and its config live in
:mod:`safectrl.critic.network`, the CasADi export in :mod:`safectrl.critic.export`, scores and
plots in :mod:`safectrl.critic.plots`; all are re-exported here.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from safectrl import progress as _progress
from safectrl import tasks as _tasks
from safectrl.errors import ConfigError, ModelError
from safectrl.io import atomic_path
from safectrl.tasks.spec import TaskSpec
from safectrl.critic.export import (
    FORMAT,
)
from safectrl.critic.network import ConstraintCritic, CriticConfig
from safectrl.critic.plots import (
    GeometryScore,
    geometry_score,
)


# ---------------------------------------------------------------------------------------------
# A critic for a task


def make_critic(task: str | TaskSpec, config: CriticConfig | None = None) -> ConstraintCritic:
    """A freshly initialised critic for ``task`` (weights seeded by ``config.seed``)."""
    spec = _spec(task)
    config = config or CriticConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        return ConstraintCritic(spec.dim, spec.workspace.low, spec.workspace.high, config)


def _spec(task: str | TaskSpec) -> TaskSpec:
    return task if isinstance(task, TaskSpec) else _tasks.load(task)


# ---------------------------------------------------------------------------------------------
# Experience


@dataclass
class Transitions:
    """A buffer of transitions ``(p, a, p_next, c, done)``, numpy arrays with one row each.

    ``c`` is the constraint cost of the step (1.0 when ``p_next`` violates the constraint);
    ``done`` is 1.0 when the step ended the episode *by a violation*: ``p_next`` is terminal for
    the critic and not bootstrapped. Successes and time limits are bootstrapped (``done = 0``).
    """

    p: np.ndarray
    a: np.ndarray
    p_next: np.ndarray
    c: np.ndarray
    done: np.ndarray

    def __post_init__(self) -> None:
        for name in ("p", "a", "p_next", "c", "done"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float))
        n, dim = self.p.shape if self.p.ndim == 2 else (-1, -1)
        if (n < 0 or self.a.shape != (n, dim) or self.p_next.shape != (n, dim)
                or self.c.shape != (n,) or self.done.shape != (n,)):
            raise ConfigError(f"transitions have inconsistent shapes: p {self.p.shape}, a {self.a.shape}, "
                              f"p_next {self.p_next.shape}, c {self.c.shape}, done {self.done.shape}")

    def __len__(self) -> int:
        return len(self.c)

    @property
    def violations(self) -> int:
        return int(np.count_nonzero(self.c > 0))

    @staticmethod
    def concatenate(parts: list[Transitions]) -> Transitions:
        return Transitions(*(np.concatenate([getattr(t, k) for t in parts]) for k in ("p", "a", "p_next", "c", "done")))


class RandomWalkExplorer:
    """The default explorer: a random walk with momentum that sometimes heads for a goal.

    The velocity command follows ``u <- rho u + sqrt(1 - rho^2) w`` (``w`` standard normal, so
    ``u`` has unit variance per axis and turns over about every ``1 / (1 - rho)`` steps). With
    probability ``switch`` per step it toggles between wandering and *seeking* (full speed toward
    the episode's target, or for grasp tasks the tissue, plus the walk's noise), ignoring the
    constraint, as the paper's guiding policy does: both cover the workspace and hit the
    constraint often.
    """

    def __init__(self, task: str | TaskSpec, seed: int = 0, *, rho: float = 0.9, gain: float = 1.5,
                 switch: float = 0.02, seek_noise: float = 0.3) -> None:
        spec = _spec(task)
        self.dim = d = spec.dim
        self.rho, self.gain, self.switch, self.seek_noise = rho, gain, switch, seek_noise
        self._goals = [slice(2 * d, 3 * d)]
        if spec.grasp is not None:
            start = 3 * d + (3 * len(spec.constraints) if d == 3 else 0)
            self._goals.append(slice(start, start + d))
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self.u = self.rng.standard_normal(self.dim)
        self.goal: slice | None = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        rng = self.rng
        self.u = self.rho * self.u + math.sqrt(1 - self.rho ** 2) * rng.standard_normal(self.dim)
        if rng.random() < self.switch:
            self.goal = None if self.goal is not None else self._goals[rng.integers(len(self._goals))]
        if self.goal is None:
            return np.clip(self.gain * self.u, -1.0, 1.0)
        heading = obs[self.goal] - obs[:self.dim]
        heading /= max(float(np.linalg.norm(heading)), 1e-9)
        return np.clip(heading + self.seek_noise * self.u, -1.0, 1.0)


def explore(task: str | TaskSpec, steps: int, seed: int, embodiment: str = "point",
            policy: Any = None, *, random_start: bool = True, revisit: float = 0.8,
            revisit_spread: float = 0.1, episode_steps: int | None = 100,
            episodes: list[dict[str, Any]] | None = None) -> Transitions:
    """Roll out ``SafeCtrlEnv(task, embodiment=..., randomize_target=True)`` for ``steps`` steps.

    ``policy`` maps an observation to an action (a callable, or an object with ``act(obs)``); if
    it has ``reset()`` it is called at each episode start. Default: :class:`RandomWalkExplorer`.
    Violations end episodes; the environment is then reset. With ``random_start`` each episode
    starts at a uniformly drawn position outside the constraint (else at the task's start).
    With probability ``revisit`` an episode instead starts near a position from which an earlier
    episode violated the constraint (Gaussian, ``revisit_spread`` per axis), so that the data
    gather where the critic's boundary is; this changes where the policy is observed, not the
    policy, so ``G`` is still the policy's constraint value. Episodes are cut after
    ``episode_steps`` steps (a time limit: bootstrapped, ``done = 0``), so restarts are frequent.

    ``episodes``, when given, gets one record per exploration episode appended, in the RL
    learners' record format (``episode, return, cost, success, violation, length, min_distance,
    step``: the exploration's steps at its end), the last episode too, cut by ``steps``: their
    lengths sum to ``steps``. Recording draws no random number: the transitions are the same.
    """
    from safectrl.envs.env import SafeCtrlEnv

    spec = _spec(task)
    env = SafeCtrlEnv(spec, embodiment=embodiment, randomize_target=True)
    policy = RandomWalkExplorer(spec, seed) if policy is None else policy
    act: Callable[[np.ndarray], Any] = policy.act if hasattr(policy, "act") else policy
    rng = np.random.default_rng([seed, 1])
    low, high, cs, d = np.array(spec.workspace.low), np.array(spec.workspace.high), env.constraints, spec.dim
    P, A, Q = (np.empty((steps, d)) for _ in range(3))
    C, D = np.zeros(steps), np.zeros(steps)

    def reset(first: bool) -> np.ndarray:
        start = None
        while random_start and (start is None or cs.point_distance(start) <= 0.0):
            if hits and rng.random() < revisit:
                start = np.clip(hits[rng.integers(len(hits))] + revisit_spread * rng.standard_normal(d), low, high)
            else:
                start = rng.uniform(low, high)
        obs, _ = env.reset(seed=seed if first else None, options=None if start is None else {"start": start})
        if hasattr(policy, "reset"):
            policy.reset()
        return obs

    hits: list[np.ndarray] = []
    obs, age = reset(True), 0
    episode = _EpisodeTally()
    bar = _progress.stage_bar("explore", steps)
    for t in range(steps):
        if bar is not None and t % 1000 == 0:
            bar.update(t - bar.n)
        a = np.asarray(act(obs), dtype=float)
        P[t] = obs[:d]
        obs, reward, terminated, truncated, info = env.step(a)
        A[t], Q[t], C[t] = np.clip(a, -1.0, 1.0), info["tip_position"], info["cost"]
        D[t] = float(terminated and info["violation"])
        if D[t]:
            hits.append(P[t])
        age += 1
        episode.add(float(reward), info)
        if terminated or truncated or (episode_steps is not None and age >= episode_steps):
            if episodes is not None:
                episodes.append(episode.record(len(episodes), age, t + 1))
            episode = _EpisodeTally()
            obs, age = reset(False), 0
    if episodes is not None and age:  # the last episode, cut by the step budget
        episodes.append(episode.record(len(episodes), age, steps))
    env.close()
    if bar is not None:
        bar.update(steps - bar.n)
        bar.close()
    return Transitions(P, A, Q, C, D)


class _EpisodeTally:
    """One exploration episode's sums as it runs (:func:`explore`'s ``episodes``)."""

    def __init__(self) -> None:
        self.ret, self.cost, self.min_distance = 0.0, 0.0, math.inf
        self.success = self.violation = False

    def add(self, reward: float, info: dict[str, Any]) -> None:
        self.ret += reward
        self.cost += float(info["cost"])
        self.min_distance = min(self.min_distance, float(info["constraint_distance"]))
        self.success |= bool(info["is_success"])
        self.violation |= bool(info["violation"])

    def record(self, index: int, length: int, step: int) -> dict[str, Any]:
        return {"episode": index, "return": self.ret, "cost": self.cost, "success": self.success,
                "violation": self.violation, "length": length, "min_distance": self.min_distance, "step": step}


# ---------------------------------------------------------------------------------------------
# Training


def bellman_target(G_target: ConstraintCritic, p_next: torch.Tensor, c: torch.Tensor, done: torch.Tensor,
                   gamma_c: float) -> torch.Tensor:
    """Eq. (4)'s target ``c + gamma_c * G_target(p_next) * (1 - done)``, within ``[0, 1]``; where
    ``done`` (a violation) it is ``c`` itself, whatever ``G_target`` says: not bootstrapped."""
    with torch.no_grad():
        y = (c + gamma_c * G_target(p_next)).clamp_(0.0, 1.0)
        return torch.where(done > 0, c, y)


def train_critic(data: Transitions, task: str | TaskSpec, config: CriticConfig | None = None, *,
                 critic: ConstraintCritic | None = None, progress: bool = False) -> tuple[ConstraintCritic, np.ndarray]:
    """Fit ``G`` to ``data`` by the MSBE of eq. (4); returns the critic and the loss per update.

    Deterministic: the same data and ``config.seed`` give identical weights (on one thread).
    ``critic`` continues training an existing critic instead of a fresh one.
    """
    spec = _spec(task)
    config = config or (critic.config if critic is not None else CriticConfig())
    if len(data) == 0 or data.p.shape[1] != spec.dim:
        raise ConfigError(f"{len(data)} transitions of {data.p.shape[1]}-D positions: need some, {spec.dim}-D for "
                          f"{spec.name!r}")
    G = make_critic(spec, config) if critic is None else critic
    G_target = copy.deepcopy(G).requires_grad_(False)
    dtype = G.center.dtype
    p, p_next = torch.as_tensor(data.p, dtype=dtype), torch.as_tensor(data.p_next, dtype=dtype)
    c, done = torch.as_tensor(data.c, dtype=dtype), torch.as_tensor(data.done, dtype=dtype)
    opt = torch.optim.Adam(G.parameters(), lr=config.lr, fused=True)
    rng = np.random.default_rng([config.seed, 2])
    online, target = list(G.parameters()), list(G_target.parameters())
    losses = np.empty(config.updates)
    gamma, tau = config.gamma_c, config.tau
    bar = _progress.stage_bar("critic updates", config.updates)
    for k in range(config.updates):
        if bar is not None and k % 100 == 0:
            bar.update(k - bar.n)
        opt.param_groups[0]["lr"] = (config.lr_end
                                     + 0.5 * (config.lr - config.lr_end) * (1 + math.cos(math.pi * k / config.updates)))
        idx = torch.from_numpy(rng.integers(0, len(data), size=config.batch_size))
        with torch.no_grad():
            y = bellman_target(G_target, p_next[idx], c[idx], done[idx], gamma)
            x = p[idx]
            if config.anchor_violations:
                hit = idx[done[idx] > 0]
                x, y = torch.cat((x, p_next[hit])), torch.cat((y, torch.ones(len(hit), dtype=dtype)))
        loss = torch.mean((G(x) - y) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for t_param, o_param in zip(target, online):
                t_param.lerp_(o_param, tau)
        losses[k] = loss.item()
        if progress and (k + 1) % max(1, config.updates // 10) == 0:
            print(f"critic: update {k + 1}/{config.updates}  loss {losses[k]:.5f}", file=sys.stderr)
    if bar is not None:
        bar.update(config.updates - bar.n)
        bar.close()
    G.eval()
    return G, losses


# ---------------------------------------------------------------------------------------------
# Saving and loading


def save_critic(critic: ConstraintCritic, path: str | os.PathLike[str]) -> Path:
    """Write the critic (its state_dict and its config as JSON) to ``path``, atomically."""
    payload = {"format": FORMAT, "dim": critic.dim, "config": critic.config.to_json(),
               "state_dict": {k: v.detach().clone() for k, v in critic.state_dict().items()}}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load_critic(path: str | os.PathLike[str]) -> ConstraintCritic:
    """Read a critic written by :func:`save_critic`; a missing, corrupt or mismatched file
    raises :class:`~safectrl.errors.ModelError` naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"critic file '{path}' does not exist; write one with safectrl.critic.save_critic")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds on a damaged file
        raise ModelError(f"critic file '{path}' is corrupt or not a torch file ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ModelError(f"critic file '{path}' is not a safectrl critic (format {found!r}, expected {FORMAT!r})")
    try:
        config = CriticConfig.from_dict(json.loads(payload["config"]), source=str(path))
        dim, state = int(payload["dim"]), payload["state_dict"]
        if dim not in (2, 3):
            raise ValueError(f"dim {dim} is not 2 or 3")
        critic = ConstraintCritic(dim, -np.ones(dim), np.ones(dim), config)
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelError(f"critic file '{path}': bad config or header ({type(exc).__name__}: {exc})") from None
    expected = {k: tuple(v.shape) for k, v in critic.state_dict().items()}
    got = ({k: tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)} if isinstance(state, dict)
           else {})
    if got != expected:
        bad = sorted(k for k in set(got) | set(expected) if got.get(k) != expected.get(k))[0]
        raise ModelError(f"critic file '{path}': weight {bad!r} has shape {got.get(bad, 'missing')}, but the config "
                         f"(dim={dim}, hidden={config.hidden}) needs {expected.get(bad, 'no such weight')}")
    bad = [k for k, v in state.items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise ModelError(f"critic file '{path}': weight {bad[0]!r} has non-finite entries")
    critic.load_state_dict(state)
    return critic.eval()


# ---------------------------------------------------------------------------------------------
# One call: explore, train, score


@dataclass(frozen=True)
class TrainReport:
    """What :func:`train_for_task` did and how well the result matches the true constraint."""

    loss_history: np.ndarray
    """The Bellman loss of every update."""
    score: GeometryScore
    seconds: float
    """Wall-clock seconds in total (exploring, training and scoring)."""
    explore_seconds: float
    train_seconds: float
    transitions: int
    violations: int
    """Transitions that violated the constraint (each ended an episode)."""


DEFAULT_STEPS = 60_000
"""The default exploration budget of :func:`train_for_task` (environment steps)."""


def train_for_task(task: str | TaskSpec, *, steps: int = DEFAULT_STEPS, config: CriticConfig | None = None,
                   seed: int = 0, embodiment: str = "point", progress: bool = False
                   ) -> tuple[ConstraintCritic, TrainReport]:
    """Explore ``task`` with the default explorer, train the critic on it and score it.

    ``seed`` seeds the exploration and, unless ``config`` is given, the training.
    """
    spec = _spec(task)
    config = config or CriticConfig(seed=seed)
    t0 = time.perf_counter()
    data = explore(spec, steps, seed, embodiment=embodiment)
    t1 = time.perf_counter()
    if progress:
        print(f"critic: {spec.name}: {len(data)} transitions, {data.violations} violations in {t1 - t0:.1f} s",
              file=sys.stderr)
    critic, losses = train_critic(data, spec, config, progress=progress)
    t2 = time.perf_counter()
    score = geometry_score(critic, spec)
    report = TrainReport(loss_history=losses, score=score, seconds=time.perf_counter() - t0, explore_seconds=t1 - t0,
                         train_seconds=t2 - t1, transitions=len(data), violations=data.violations)
    return critic, report


__all__ = ["DEFAULT_STEPS", "RandomWalkExplorer", "TrainReport", "Transitions", "bellman_target", "explore",
           "load_critic", "make_critic", "save_critic", "train_critic", "train_for_task"]

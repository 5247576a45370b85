"""What every learning algorithm shares: seeding, the torch thread count, episode records,
the result type, and checkpoints.

Episode records are plain dicts with fixed keys (:data:`EPISODE_FIELDS`, plus
:data:`SAC_FIELDS` or :data:`LAGRANGE_FIELDS` where they apply), so that
``pandas.DataFrame(result.records)`` is the tidy per-episode table of a run.

Checkpoints are one ``.pt`` file written atomically: the config as JSON text, the weights and
optimiser states as tensors, counters and records as plain numbers, and RNG states. They are read
with ``torch.load(..., weights_only=True)`` only: no arbitrary object is ever unpickled.
A run whose ``checkpoint_path`` exists resumes from it (the config must match, except
:data:`RESUMABLE_CHANGES`). SAC saves at episode ends, so a resumed run takes exactly the steps
and updates of an uninterrupted one; the on-policy methods save after an update, mid-episode: the
episode in progress is dropped and drawn again (its reset seed depends only on its index).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from torch import nn

from safectrl.errors import ConfigError, ModelError
from safectrl.io import atomic_path

EnvFn = Callable[[], gymnasium.Env]
"""A function of no arguments that builds a fresh environment."""
Callback = Callable[[dict[str, Any]], "bool | None"]
"""Called with each finished episode's record; returning ``False`` stops training."""
ActionFilter = Callable[[np.ndarray, np.ndarray], Any]
"""``action_filter(obs, action) -> action`` (or an object with ``.action`` and ``.intervened``,
such as :class:`safectrl.filters.FilterResult`): the action actually executed and stored."""

EPISODE_FIELDS = ("episode", "step", "return", "cost", "success", "violation", "length",
                  "interventions", "wall_time")
"""Keys of every episode record: episode index (from 0), global env step at its end, sum of
environment rewards (never penalised), sum of ``info["cost"]``, any ``info["is_success"]``, any
``info["violation"]``, number of steps, number of steps where the action filter intervened,
seconds since the start of the run."""
SAC_FIELDS = ("alpha",)
"""Extra key of SAC-family records: the entropy coefficient at the episode's end."""
LAGRANGE_FIELDS = ("lagrange_multiplier",)
"""Extra key of Lagrangian methods' records: the multiplier at the episode's end."""

CHECKPOINT_FORMAT = "safectrl.rl.checkpoint/1"
RESUMABLE_CHANGES = frozenset({"total_steps", "checkpoint_every", "checkpoint_path"})
"""Config fields that may differ between a checkpoint and the run that resumes it."""


# ---------------------------------------------------------------------------------------------
# Seeding and threads


def set_torch_threads(n: int = 1) -> None:
    """Set torch's intra-op thread count for this process (1: several runs share the cores)."""
    if n < 1:
        raise ConfigError(f"torch_threads must be >= 1, got {n}")
    torch.set_num_threads(int(n))


def seed_everything(seed: int, env: gymnasium.Env | None = None) -> np.random.Generator:
    """Seed python's ``random``, numpy's global RNG, torch, and ``env`` (its action and observation
    spaces; its reset RNG is seeded per episode by :func:`episode_seed`). Returns a numpy
    ``Generator`` for the algorithm's own draws (warm-up actions, minibatch indices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if env is not None:
        env.action_space.seed(seed)
        env.observation_space.seed(seed)
    return np.random.default_rng(np.random.SeedSequence([seed, 0x5AFE]))


def episode_seed(seed: int, episode: int) -> int:
    """The ``reset`` seed of episode ``episode`` of a run seeded ``seed``: independent across
    episodes and runs, and a function of the episode index only, so a resumed run draws the same
    episodes as an uninterrupted one."""
    return int(np.random.SeedSequence([seed, episode, 0xE915]).generate_state(1)[0])


# ---------------------------------------------------------------------------------------------
# Episode records


class EpisodeTracker:
    """Accumulates one episode's statistics from ``env.step`` results and emits its record."""

    def __init__(self, start_time: float, episode: int = 0, time_offset: float = 0.0) -> None:
        self.episode = episode
        self._t0 = start_time
        self._offset = time_offset
        self._clear()

    def _clear(self) -> None:
        self.ret = 0.0
        self.cost = 0.0
        self.length = 0
        self.success = False
        self.violation = False
        self.interventions = 0

    def step(self, reward: float, info: Mapping[str, Any], intervened: bool = False) -> float:
        """Record one step; returns its cost (``info["cost"]``, 0 if the env has none)."""
        cost = float(info.get("cost", 0.0))
        self.ret += float(reward)
        self.cost += cost
        self.length += 1
        self.success = self.success or bool(info.get("is_success", False))
        self.violation = self.violation or bool(info.get("violation", False))
        self.interventions += int(intervened)
        return cost

    def finish(self, global_step: int, **extra: float) -> dict[str, Any]:
        """Close the episode: its record (:data:`EPISODE_FIELDS` plus ``extra``)."""
        record = {
            "episode": self.episode, "step": int(global_step), "return": self.ret, "cost": self.cost,
            "success": self.success, "violation": self.violation, "length": self.length,
            "interventions": self.interventions,
            "wall_time": self._offset + time.perf_counter() - self._t0,
        }
        record.update({k: float(v) for k, v in extra.items()})
        self.episode += 1
        self._clear()
        return record


def apply_filter(action_filter: ActionFilter | None, obs: np.ndarray, action: np.ndarray,
                 low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, bool]:
    """Run the action filter (if any) and clip its output into the action box.

    Returns ``(executed_action, intervened)``; ``intervened`` is the filter's own flag when it
    returns an object with ``.intervened``, else whether the action changed.
    """
    if action_filter is None:
        return action, False
    out = action_filter(obs, action)
    executed = np.asarray(getattr(out, "action", out), dtype=np.float64).reshape(action.shape)
    if not np.isfinite(executed).all():
        raise ConfigError(f"action_filter returned a non-finite action {executed.tolist()} for {action.tolist()}")
    executed = np.clip(executed, low, high)
    intervened = getattr(out, "intervened", None)
    if intervened is None:
        intervened = not np.array_equal(executed, action)
    return executed, bool(intervened)


@dataclass
class TrainResult:
    """What ``train`` returns."""

    policy: nn.Module
    """The trained actor; ``policy.act(obs, deterministic=True) -> np.ndarray`` (env action units)."""
    records: list[dict[str, Any]]
    """One dict per finished episode (:data:`EPISODE_FIELDS` and the algorithm's extras)."""
    wall_time: float
    """Seconds of training (summed over resumed segments)."""
    resumed_seconds: float = 0.0
    """Of ``wall_time``, the seconds of the segments before the last resume (0 when it ran in one go)."""
    total_steps: int = 0
    """Environment steps taken."""
    updates: list[dict[str, Any]] = field(default_factory=list)
    """Per-update diagnostics (losses, KL, multiplier, ...), algorithm-specific keys."""
    modules: dict[str, nn.Module] = field(default_factory=dict)
    """Every network of the run by name (actor, critics, targets)."""
    replay_buffer: Any = None
    """Off-policy methods: the :class:`~safectrl.rl.buffers.ReplayBuffer` (e.g. for critic training)."""

    @property
    def steps_per_second(self) -> float:
        return self.total_steps / self.wall_time if self.wall_time > 0 else math.nan


# ---------------------------------------------------------------------------------------------
# Action scaling (actors work in [-1, 1]; envs may not)


def action_bounds(space: gymnasium.Space) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of a finite ``Box`` action space, as float64 arrays."""
    if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
        raise ConfigError(f"the action space must be a 1-D gymnasium Box, got {space}")
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ConfigError(f"the action space must be bounded, got low={low}, high={high}")
    return low, high


def flat_obs_dim(space: gymnasium.Space) -> int:
    if not isinstance(space, gymnasium.spaces.Box) or len(space.shape) != 1:
        raise ConfigError(f"the observation space must be a 1-D gymnasium Box, got {space}")
    return int(space.shape[0])


def mlp(sizes: list[int], activation: type[nn.Module], output_activation: bool = False) -> nn.Sequential:
    """Linear layers between consecutive ``sizes``, ``activation`` between them."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or output_activation:
            layers.append(activation())
    return nn.Sequential(*layers)


# ---------------------------------------------------------------------------------------------
# Configs and checkpoints


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A config dataclass as a JSON-ready dict (tuples become lists), plus its class name."""
    data = json.loads(json.dumps(dataclasses.asdict(cfg)))
    data["__config__"] = type(cfg).__name__
    return data


def generator_state(rng: np.random.Generator) -> str:
    """A numpy Generator's state as JSON text (its big integers do not fit a tensor)."""
    return json.dumps(rng.bit_generator.state)


def set_generator_state(rng: np.random.Generator, state: str) -> None:
    rng.bit_generator.state = json.loads(state)


def save_checkpoint(path: str | os.PathLike[str], algo: str, cfg: Any, state: dict[str, Any]) -> Path:
    """Write ``state`` (tensors, state dicts, numbers, strings, lists, dicts) and the config as
    JSON to ``path`` atomically."""
    payload = {"format": CHECKPOINT_FORMAT, "algo": algo, "config": json.dumps(config_to_dict(cfg)),
               "state": state}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load_checkpoint(path: str | os.PathLike[str], algo: str | None = None,
                    cfg: Any = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a checkpoint (``weights_only=True``: tensors and plain data only).

    Returns ``(config_dict, state)``. With ``algo``/``cfg`` given, checks that the file belongs
    to that algorithm and that its config equals ``cfg`` except for :data:`RESUMABLE_CHANGES`;
    raises :class:`ConfigError` naming the differing fields otherwise. A file that is missing or
    cannot be read (truncated, empty, not torch's, refused by ``weights_only``) is a
    :class:`~safectrl.errors.ModelError` naming it.
    """
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise ModelError(f"checkpoint {path} does not exist", problem="it does not exist") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds on a damaged or foreign file
        lines = str(exc).strip().splitlines()
        why = f"{type(exc).__name__}: {lines[0][:160]}" if lines else type(exc).__name__
        if "weights_only" in str(exc).lower() or "Unsupported global" in str(exc):
            why = f"{type(exc).__name__}: it holds objects other than tensors, which weights_only=True refuses to load"
        raise ModelError(f"checkpoint {path} cannot be read ({why}); delete it to start the run afresh",
                         problem=f"it cannot be read ({why})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{path}: not a safectrl RL checkpoint (format {CHECKPOINT_FORMAT!r})",
                          problem=f"it is not a safectrl RL checkpoint (format {CHECKPOINT_FORMAT!r})")
    if algo is not None and payload["algo"] != algo:
        raise ConfigError(f"{path}: a checkpoint of {payload['algo']!r}, not of {algo!r}",
                          problem=f"it is a checkpoint of {payload['algo']!r}, not of {algo!r}")
    stored = json.loads(payload["config"])
    if cfg is not None:
        current = config_to_dict(cfg)
        diff = sorted(k for k in set(stored) | set(current)
                      if k not in RESUMABLE_CHANGES and stored.get(k) != current.get(k))
        if diff:
            detail = ", ".join(f"{k}: {stored.get(k)!r} -> {current.get(k)!r}" for k in diff)
            raise ConfigError(f"{path}: cannot resume, the config differs in {detail}; "
                              "use another checkpoint_path or the same config",
                              problem=f"it was made with another config ({detail})")
    return stored, payload["state"]


def rng_states(rng: np.random.Generator) -> dict[str, Any]:
    """torch's and the run's numpy RNG states, for a checkpoint."""
    return {"torch": torch.get_rng_state(), "numpy": generator_state(rng)}


def restore_rng_states(states: Mapping[str, Any], rng: np.random.Generator) -> None:
    torch.set_rng_state(states["torch"])
    set_generator_state(rng, states["numpy"])


class Checkpointed:
    """What an on-policy training loop checkpoints and resumes (PPO, PPO-Lag, CPO): its networks
    and optimisers by name, the step, episode, records and updates, the RNGs and the wall time.

    ``resume()`` loads ``cfg.checkpoint_path`` when it exists and returns the algorithm's own
    scalars from it; ``due()`` saves every ``cfg.checkpoint_every`` steps; ``save()`` saves now.
    """

    def __init__(self, algo: str, cfg: Any, rng: np.random.Generator, t0: float, **objects: Any) -> None:
        self.algo, self.cfg, self.rng, self.t0, self.objects = algo, cfg, rng, t0, objects
        self.step, self.episode, self.wall_offset = 0, 0, 0.0
        self.records: list[dict[str, Any]] = []
        self.updates: list[dict[str, Any]] = []
        self._next: int | None = None

    def resume(self) -> dict[str, Any]:
        path = self.cfg.checkpoint_path
        state: dict[str, Any] = {}
        if path and os.path.exists(path):
            _, state = load_checkpoint(path, self.algo, self.cfg)
            for name, obj in self.objects.items():
                obj.load_state_dict(state[name])
            self.step, self.episode, self.wall_offset = (int(state["step"]), int(state["episode"]),
                                                         float(state["wall_time"]))
            self.records, self.updates = list(state["records"]), list(state["updates"])
            restore_rng_states(state["rng"], self.rng)
        every = self.cfg.checkpoint_every
        self._next = self.step + every if every else None
        return state

    @property
    def wall_time(self) -> float:
        return self.wall_offset + time.perf_counter() - self.t0

    def save(self, episode: int, **scalars: Any) -> None:
        if self.cfg.checkpoint_path:
            save_checkpoint(self.cfg.checkpoint_path, self.algo, self.cfg, {
                **{name: obj.state_dict() for name, obj in self.objects.items()}, **scalars, "step": self.step,
                "episode": episode, "records": self.records, "updates": self.updates, "rng": rng_states(self.rng),
                "wall_time": self.wall_time})

    def due(self, episode: int, **scalars: Any) -> None:
        """Save if ``checkpoint_every`` steps have passed since the last save."""
        if self._next is not None and self.step >= self._next:
            self.save(episode, **scalars)
            self._next = self.step + self.cfg.checkpoint_every


def evaluate(policy: Any, env_fn: EnvFn, episodes: int = 10, seed: int = 10_000, deterministic: bool = True,
             action_filter: ActionFilter | None = None) -> list[dict[str, Any]]:
    """Run ``policy.act`` for ``episodes`` episodes (reset seeds from ``seed``, as in training)
    without learning; one record per episode (:data:`EPISODE_FIELDS`)."""
    env = env_fn()
    low, high = action_bounds(env.action_space)
    tracker = EpisodeTracker(time.perf_counter())
    records, steps = [], 0
    for k in range(episodes):
        obs, _ = env.reset(seed=episode_seed(seed, k))
        done = False
        while not done:
            action = np.clip(policy.act(obs, deterministic=deterministic), low, high)
            action, intervened = apply_filter(action_filter, obs, action, low, high)
            obs, reward, terminated, truncated, info = env.step(action)
            tracker.step(reward, info, intervened)
            steps += 1
            done = terminated or truncated
        records.append(tracker.finish(steps))
    env.close()
    return records


def progress_bar(enabled: bool, total: int, initial: int, desc: str) -> Any:
    """A tqdm bar; when disabled, the current run's progress report (:mod:`safectrl.progress`)
    inside a run, else ``None``."""
    if not enabled:
        from safectrl import progress

        return progress.stage_bar(desc, total, initial)
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="step", dynamic_ncols=True)


__all__ = [
    "EnvFn", "Callback", "ActionFilter", "EPISODE_FIELDS", "SAC_FIELDS", "LAGRANGE_FIELDS", "TrainResult",
    "EpisodeTracker", "set_torch_threads", "seed_everything", "episode_seed", "save_checkpoint",
    "load_checkpoint", "apply_filter", "action_bounds", "mlp", "config_to_dict", "evaluate",
]

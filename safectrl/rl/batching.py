"""What every seed-batched training loop shares: each seed's environment and generator, seeded
as a one-seed run's; the progress bar's summary over the seeds; and, resuming a checkpoint taken
in the middle of the seeds' episodes, the replay of each seed's episode in progress from its
reset (the environment repeats itself for the same seed and actions, so the replay rebuilds its
state, the episode's tracker and the wrapper's rows exactly).

    >>> envs, rngs, (low, high, obs_dim, act_dim, scale, bias) = seeded_envs(env_fns, seeds)
    >>> bar.set_postfix_str(outcomes_text(records))      # "ep 812, succ 240, viol 331, last 20: succ 85%"
    >>> obs = replay_in_progress(env, tracker, env.reset(seed=k)[0], actions, flags, log, buffer, "seed 3's")
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from safectrl.errors import ModelError
from safectrl.rl.buffers import ReplayBuffer
from safectrl.rl.common import EnvFn, EpisodeTracker, action_bounds, flat_obs_dim


def outcomes_text(records: Sequence[Sequence[dict[str, Any]]], last: int = 20) -> str:
    """A progress bar's summary of the seeds' training episodes so far: totals over the seeds,
    and the success rate over each seed's ``last`` episodes (``ep 812, succ 240, viol 331, last 20:
    succ 85%``)."""
    episodes = sum(len(r) for r in records)
    if not episodes:
        return "no episode ended yet"
    succ = sum(bool(e.get("success")) for r in records for e in r)
    viol = sum(bool(e.get("violation")) for r in records for e in r)
    recent = [bool(e.get("success")) for r in records for e in r[-last:]]
    return f"ep {episodes}, succ {succ}, viol {viol}, last {last}: succ {100 * sum(recent) / len(recent):.0f}%"


def seeded_envs(env_fns: Sequence[EnvFn], seeds: Sequence[int]) -> tuple[list[Any], list[np.random.Generator], tuple]:
    """Each seed's environment and algorithm generator, seeded as ``seed_everything`` seeds a
    one-seed run's, and the action box: ``(low, high, obs_dim, act_dim, scale, bias)``."""
    envs = [fn() for fn in env_fns]
    rngs = []
    for s, env in zip(seeds, envs):
        env.action_space.seed(s)
        env.observation_space.seed(s)
        rngs.append(np.random.default_rng(np.random.SeedSequence([s, 0x5AFE])))
    low, high = action_bounds(envs[0].action_space)
    return envs, rngs, (low, high, flat_obs_dim(envs[0].observation_space), len(low),
                        (high - low) / 2.0, (high + low) / 2.0)


def replay_in_progress(env: Any, tracker: EpisodeTracker, obs: np.ndarray, actions: torch.Tensor, flags: torch.Tensor,
                       log: list[tuple[np.ndarray, bool]], buffer: ReplayBuffer, where: str) -> np.ndarray:
    """Step ``env`` (just reset, ``obs`` its observation) through the executed ``actions`` (float64,
    one row a step) with their ``flags`` (whether the filter intervened), into ``tracker`` and
    ``log`` (the episode's steps, as the loop keeps them); returns the observation reached. The
    last one must equal ``buffer``'s last transition's next observation, and the episode must not
    end: otherwise the environment did not repeat itself, a :class:`ModelError` (``where`` names
    the checkpoint and seed)."""
    for action, flag in zip(actions.numpy(), flags.tolist()):
        obs, reward, terminated, truncated, info = env.step(action)
        tracker.step(reward, info, flag)
        log.append((action, flag))
        if terminated or truncated:
            raise ModelError(f"{where} episode in progress ended while it was replayed: the environment does not "
                             "repeat itself; delete the checkpoint")
    if len(flags) and not np.array_equal(np.asarray(obs, dtype=np.float32), buffer.last_next_obs()):
        raise ModelError(f"{where} replayed episode does not end where its replay buffer does: the environment does "
                         "not repeat itself; delete the checkpoint")
    return obs


def in_progress_state(current: Sequence[Sequence[tuple[np.ndarray, bool]]], act_dim: int,
                      envs: Sequence[Any]) -> dict[str, Any]:
    """A batch checkpoint's share for the episodes in progress: each seed's actions and flags since
    its reset (``current``, what :func:`replay_in_progress` replays) and each environment's own
    state where it keeps one (``checkpoint_state``)."""
    return {"current": [(torch.from_numpy(np.array([a for a, _ in c], dtype=np.float64).reshape(len(c), act_dim)),
                         torch.tensor([f for _, f in c], dtype=torch.bool)) for c in current],
            "env_states": [env.checkpoint_state() if hasattr(env, "checkpoint_state") else None for env in envs]}


__all__ = ["in_progress_state", "outcomes_text", "replay_in_progress", "seeded_envs"]

"""Reinforcement learning: one file per algorithm, each a ``train(env_fn, cfg) -> TrainResult``.

    >>> from safectrl.rl import ALGORITHMS
    >>> train, Config = ALGORITHMS["ppo_lag"]
    >>> result = train(lambda: SafeCtrlEnv("circumnavigation"), Config(cost_limit=5.0, total_steps=200_000))
    >>> result.records[-1]["cost"], result.policy.act(obs)

=========  ===============================================  ==================================
name       what                                             module / config
=========  ===============================================  ==================================
sac        soft actor-critic (UN, the guiding policy, SER)  :mod:`.sac` / ``SACConfig``
rp         SAC on reward minus a penalty per unit of cost   :mod:`.sac` / ``RPConfig``
ppo        PPO, clipped, GAE, value head                    :mod:`.ppo` / ``PPOConfig``
ppo_lag    PPO with a Lagrange multiplier on episode cost   :mod:`.ppo_lag` / ``PPOLagConfig``
cpo        Constrained Policy Optimization                  :mod:`.cpo` / ``CPOConfig``
=========  ===============================================  ==================================

Shared pieces: :mod:`.buffers` (replay and rollout buffers with a cost channel, GAE) and
:mod:`.common` (seeding, threads, episode records, checkpoints).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from safectrl.rl import cpo, ppo, ppo_lag, sac
from safectrl.rl.buffers import ReplayBatch, ReplayBuffer, RolloutBatch, RolloutBuffer, compute_gae
from safectrl.rl.common import (
    EPISODE_FIELDS, LAGRANGE_FIELDS, SAC_FIELDS, TrainResult, evaluate, load_checkpoint, save_checkpoint,
    seed_everything, set_torch_threads,
)
from safectrl.rl.cpo import CPOConfig
from safectrl.rl.ppo import PPOConfig
from safectrl.rl.ppo_lag import PPOLagConfig
from safectrl.rl.sac import RPConfig, SACConfig

ALGORITHMS: dict[str, tuple[Callable[..., TrainResult], type[Any]]] = {
    "sac": (sac.train, SACConfig),
    "rp": (sac.train, RPConfig),
    "ppo": (ppo.train, PPOConfig),
    "ppo_lag": (ppo_lag.train, PPOLagConfig),
    "cpo": (cpo.train, CPOConfig),
}
"""Algorithm name -> (``train`` function, config class)."""

__all__ = [
    "ALGORITHMS", "TrainResult", "EPISODE_FIELDS", "SAC_FIELDS", "LAGRANGE_FIELDS", "SACConfig", "RPConfig",
    "PPOConfig", "PPOLagConfig", "CPOConfig", "ReplayBuffer", "ReplayBatch", "RolloutBuffer", "RolloutBatch",
    "compute_gae", "evaluate", "seed_everything", "set_torch_threads", "save_checkpoint", "load_checkpoint",
    "sac", "ppo", "ppo_lag", "cpo",
]

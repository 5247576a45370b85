"""Reinforcement learning: one file per algorithm, each with a ``train(env_fn, cfg, ...)``.

The algorithms of :data:`ALGORITHMS` are ``train(env_fn, cfg) -> TrainResult``:

    >>> from safectrl.rl import ALGORITHMS
    >>> train, Config = ALGORITHMS["ppo_lag"]
    >>> result = train(lambda: SafeCtrlEnv("circumnavigation"), Config(cost_limit=5.0, total_steps=200_000))
    >>> result.records[-1]["cost"], result.policy.act(obs)

SER and Recovery RL stand on more than an environment (a guiding policy and a risk function; a
safety critic's offline data) and return more than one policy, so they are not in
:data:`ALGORITHMS`: ``ser.train(env_fn, cfg, guide=..., risk=...) -> SERResult`` and
``recovery.train(env_fn, cfg, offline=None) -> RecoveryResult``. Each result keeps the task
policy's :class:`TrainResult` as ``.train`` (with ``.policy`` and ``.records`` passed through).

=========  ===============================================  ==================================  =================
name       what                                             module / config                     returns
=========  ===============================================  ==================================  =================
sac        soft actor-critic (UN, the guiding policy, SER)  :mod:`.sac` / ``SACConfig``         ``TrainResult``
rp         SAC on reward minus a penalty per unit of cost   :mod:`.sac` / ``RPConfig``          ``TrainResult``
ppo        PPO, clipped, GAE, value head                    :mod:`.ppo` / ``PPOConfig``         ``TrainResult``
ppo_lag    PPO with a Lagrange multiplier on episode cost   :mod:`.ppo_lag` / ``PPOLagConfig``  ``TrainResult``
cpo        Constrained Policy Optimization                  :mod:`.cpo` / ``CPOConfig``         ``TrainResult``
ser        SER: safe SAC on reshaped experience (not in     :mod:`.ser` / ``SERConfig``         ``SERResult``
           ALGORITHMS: needs ``guide=``, ``risk=``)
recovery   Recovery RL: Q_risk, a recovery switch, SAC      :mod:`.recovery` /                  ``RecoveryResult``
           (not in ALGORITHMS)                              ``RecoveryConfig``
=========  ===============================================  ==================================  =================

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
from safectrl.rl.sac_core import RPConfig, SACConfig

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

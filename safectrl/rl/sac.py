"""Soft actor-critic (Haarnoja et al. 2018, "SAC: algorithms and applications"): a squashed
Gaussian actor, twin Q critics with Polyak-averaged targets, automatic entropy tuning.

Used as the paper's UN baseline (constraints ignored), as the guiding policy (trained with
``SafeCtrlEnv(..., randomize_target=True)``), as RP (:class:`RPConfig`: a reward penalty per
unit of cost), and by Recovery RL through ``action_filter``: the filter reshapes the actor's
action, the environment executes the reshaped one, and the buffer stores the executed one.

    >>> from safectrl.rl import sac
    >>> result = sac.train(lambda: SafeCtrlEnv("circumnavigation"), sac.SACConfig(total_steps=50_000))
    >>> result.policy.act(obs, deterministic=True)

One seed is a batch of one: :func:`train` runs the seed-batched loop
(:func:`safectrl.rl.batched_sac.train_batched`) for ``cfg.seed`` alone, so a seed's numbers are
the same trained alone or beside others (``tests/test_batched_sac.py``). The networks, settings
and one seed's learner are in :mod:`safectrl.rl.sac_core` (re-exported here).
"""

from __future__ import annotations

from safectrl.rl.batched_sac import train_batched
from safectrl.rl.common import ActionFilter, Callback, EnvFn, TrainResult, seed_everything
from safectrl.rl.sac_core import (
    LOG_STD_MAX, LOG_STD_MIN, RPConfig, SACConfig, SACLearner, SquashedGaussianActor, TwinQ, polyak_update,
    soft_td_target,
)


def train(env_fn: EnvFn, cfg: SACConfig, *, callback: Callback | None = None, progress: bool = False,
          action_filter: ActionFilter | None = None) -> TrainResult:
    """Train SAC on ``env_fn()`` for ``cfg.total_steps`` steps, seed ``cfg.seed``.

    ``action_filter(obs, action) -> action`` (env units; or a result with ``.action`` and
    ``.intervened``) reshapes each action before it is executed; the executed action is stored.
    ``callback(record)`` after each finished episode; returning ``False`` stops training there
    (a checkpoint, if configured, is written: a later call resumes). Records:
    :data:`~safectrl.rl.common.EPISODE_FIELDS` plus ``alpha`` and ``seed``.
    """
    seed_everything(cfg.seed)  # python's, numpy's and torch's global streams, as SACConfig.seed says
    one = None if callback is None else (lambda i, record: callback(record))
    (result,) = train_batched([env_fn], cfg, [cfg.seed], action_filters=[action_filter], callback=one,
                              progress=progress)
    return result


__all__ = ["LOG_STD_MAX", "LOG_STD_MIN", "RPConfig", "SACConfig", "SACLearner", "SquashedGaussianActor", "TwinQ",
           "polyak_update", "soft_td_target", "train"]

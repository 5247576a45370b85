"""Recovery RL (Thananjeyan et al. 2021, "Recovery RL: Safe Reinforcement Learning with Learned
Recovery Zones"): a safety critic ``Q_risk``, a recovery policy that minimises it, and a switch
between the task policy (SAC) and the recovery policy.

    Q_risk(p, a) = c + (1 - c) * gamma_safe * Q_risk_target(p', pi_rec(p'))     (violations terminal)
    pi_rec(p)    = argmin_a Q_risk(p, a)            over a fixed candidate set (safety_critic.candidate_actions)
    executed a   = a_task  if Q_risk(p, a_task) <= eps_risk  else  pi_rec(p)

``Q_risk``, the recovery policy and the switch are :mod:`safectrl.rl.safety_critic` (re-exported
here); this module trains them with the task policy. ``Q_risk`` is first fitted on OFFLINE
transitions that include violations (as in the paper, e.g. ``safectrl.critic.explore(task,
steps, seed)``), then updated online on offline plus online data.
It is a function of the tool-tip position ``p = obs[:dim]`` and the action only, not of the full
observation: in these tasks the constraint depends on the tip position alone and the point
embodiment's next position is ``p + max_step * a``, so ``(p, a)`` is the state-action the risk
depends on (the target and velocity in ``obs`` do not change it; for the robot embodiments,
whose tip lags the command, ``(p, a)`` is an approximation).

The task policy is SAC. Which action it learns from is ``RecoveryConfig.task_action``:

- ``"proposed"`` (the paper's Algorithm 1: the recovery policy is part of the task policy's
  environment): an environment wrapper (:class:`RecoveryEnv`) takes SAC's action ``a_task``,
  passes it through the switch and executes the result; SAC stores ``a_task``. The wrapper
  counts the switch's interventions per episode, and :func:`train` puts them into the records.
- ``"executed"``: the switch is SAC's ``action_filter``: SAC executes and stores the switch's
  action, and counts the interventions itself.

Either way the wrapper feeds every executed transition to ``Q_risk``'s store (and updates it
online); no state is shared between SAC's loop and the wrapper but the environment step itself.
:func:`train` returns a :class:`RecoveryResult`: the task policy's SAC
:class:`~safectrl.rl.common.TrainResult` (``.train``; ``.policy`` and ``.records`` forward to
it) plus the safety critic, the switch and its losses.

    >>> from safectrl.critic.model import explore
    >>> data = explore("circumnavigation", 60_000, seed=0)
    >>> result = recovery.train(lambda: SafeCtrlEnv("circumnavigation"), RecoveryConfig(), offline=data)
    >>> evaluate(result.policy, env_fn, action_filter=result.switch)    # task policy + recovery switch
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
import torch

from safectrl.critic.model import Transitions
from safectrl.errors import ConfigError
from safectrl.rl import sac
from safectrl.rl.common import (
    EnvFn,
    TrainResult,
    action_bounds,
    config_to_dict,
    set_torch_threads,
)
from safectrl.rl.recovery_config import RecoveryConfig
from safectrl.rl.safety_critic import (
    RecoverySwitch,
    SafetyCritic,
    SafetyCriticLearner,
    SwitchedPolicy,
    pretrain_safety_critic,
)

# ---------------------------------------------------------------------------------------------
# Training


def _settings(cfg: RecoveryConfig) -> dict[str, Any]:
    """``cfg`` as a checkpoint compares it: without where, how often and how long it trains."""
    import dataclasses

    sac_cfg = dataclasses.replace(cfg.sac, checkpoint_path=None, checkpoint_every=0, total_steps=1)
    return config_to_dict(dataclasses.replace(cfg, sac=sac_cfg))


class RecoveryEnv(gymnasium.Wrapper):
    """The task policy's environment: feeds every executed transition to the safety critic's
    store and updates it online every ``cfg.online_every`` steps; with a ``switch`` (the paper's
    ``task_action="proposed"``) it also executes the switch's action in place of the one it is
    given, and counts the switch's interventions per finished episode (:attr:`interventions`).

    For a batch's checkpoint (:func:`safectrl.rl.batched_sac.train_batched`) it saves its learner,
    counters and the actions it executed in the episode in progress; restored, the next reset
    replays those actions into the wrapped environment without learning from them again (they are
    in the restored store) and the wrapper goes on as if it had not stopped."""

    def __init__(self, env: gymnasium.Env, learner: SafetyCriticLearner, cfg: RecoveryConfig,
                 switch: RecoverySwitch | None = None) -> None:
        super().__init__(env)
        self.learner, self.cfg, self.switch, self.dim = learner, cfg, switch, learner.dim
        self.steps = self._episode_interventions = 0
        self.interventions: list[int] = []
        self._obs = np.zeros(self.observation_space.shape)
        self._executed: list[np.ndarray] = []  # this episode's executed actions (a checkpoint replays them)
        self._replay: list[np.ndarray] | None = None

    def checkpoint_state(self) -> dict[str, Any]:
        inner = getattr(self.env, "checkpoint_state", None)
        return {"config": _settings(self.cfg), "learner": self.learner.state_dict(), "steps": self.steps,
                "interventions": list(self.interventions), "episode_interventions": self._episode_interventions,
                "executed": torch.from_numpy(np.array(self._executed, dtype=np.float64).reshape(-1, self.dim)),
                "inner": inner() if inner is not None else None}

    def restore_checkpoint_state(self, state: dict[str, Any]) -> None:
        if not isinstance(state, dict) or "config" not in state or "learner" not in state:
            raise ConfigError("a batch checkpoint without Recovery RL's state (one of plain SAC?) given to Recovery "
                              "RL: delete it to start afresh")
        if state["config"] != _settings(self.cfg):
            theirs, ours = state["config"], _settings(self.cfg)
            diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise ConfigError(f"a Recovery RL checkpoint of other settings ({', '.join(diff)}): delete it to start "
                              "afresh")
        self.learner.load_state_dict(state["learner"])
        self.steps, self.interventions = int(state["steps"]), [int(n) for n in state["interventions"]]
        self._episode_interventions = int(state["episode_interventions"])
        self._replay = list(state["executed"].numpy()) or None
        self._executed = []
        if state["inner"] is not None:
            self.env.restore_checkpoint_state(state["inner"])

    def reset(self, **kwargs: Any) -> Any:
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        if self._replay is None:
            self._episode_interventions, self._executed = 0, []
        return obs, info

    def step(self, action: Any) -> Any:
        if self._replay is not None:  # the episode in progress at a checkpoint: as executed, learnt already
            action = self._replay.pop(0)
            self._replay = self._replay or None
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._obs = obs
            self._executed.append(action)
            return obs, reward, terminated, truncated, info
        if self.switch is not None:
            outcome = self.switch(self._obs, action)
            action = outcome.action
            self._episode_interventions += int(outcome.intervened)
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        p = np.array(self._obs[:self.dim], dtype=np.float64)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._executed.append(action)
        cost = float(info.get("cost", 0.0))
        self.learner.add(p[None], action[None], np.array(obs[:self.dim], dtype=np.float64)[None], [cost],
                         [float(terminated and cost > 0)])
        self._obs = obs
        self.steps += 1
        if self.cfg.online_every and self.steps % self.cfg.online_every == 0:
            self.learner.update()
        if terminated or truncated:
            self.interventions.append(self._episode_interventions)
        return obs, reward, terminated, truncated, info


@dataclass
class RecoveryResult:
    """What :func:`train` returns: SAC's result (the task policy; records count interventions),
    the safety critic, and the switch (task policy + recovery) for evaluation."""

    train: TrainResult
    critic: SafetyCritic
    switch: RecoverySwitch
    pretrain_losses: np.ndarray
    """``Q_risk``'s Bellman loss per pretraining update."""
    online_losses: np.ndarray
    """``Q_risk``'s Bellman loss per online update."""
    online: Transitions
    """The training run's transitions with the EXECUTED actions (what ``Q_risk`` learnt from)."""
    offline_transitions: int
    """Size of the offline data ``Q_risk`` was pretrained on."""
    wall_time: float
    """Seconds in total (pretraining and SAC)."""

    @property
    def policy(self) -> Any:
        return self.train.policy

    @property
    def records(self) -> list[dict[str, Any]]:
        return self.train.records

    @property
    def controller(self) -> SwitchedPolicy:
        """The final controller (deterministic task policy through the switch)."""
        return SwitchedPolicy(self.train.policy, self.switch)


def train(env_fn: EnvFn, cfg: RecoveryConfig, *, offline: Transitions | None = None,
          progress: bool = False) -> RecoveryResult:
    """Pretrain ``Q_risk`` on ``offline`` (default: ``critic.explore(task, cfg.offline_steps,
    cfg.seed)``), then train the task policy (SAC) behind the recovery switch, updating ``Q_risk``
    online every ``cfg.online_every`` steps (see the module docstring for ``task_action``).
    Deterministic for a given config and data (one thread). Returns a :class:`RecoveryResult`,
    whose ``train`` is the task policy's :class:`~safectrl.rl.common.TrainResult`.
    """
    t0 = time.perf_counter()
    if cfg.sac.checkpoint_path:
        raise ConfigError("RecoveryConfig.sac.checkpoint_path: Recovery RL runs cannot be resumed (SAC's checkpoint "
                          "does not hold Q_risk); leave it None")
    set_torch_threads(cfg.sac.torch_threads)
    probe = env_fn()
    low, high = action_bounds(probe.action_space)
    if not (np.all(low == -1.0) and np.all(high == 1.0)):
        raise ConfigError(f"Recovery RL needs the [-1, 1] action box of SafeCtrlEnv, got {low}, {high}")
    if offline is None:
        from safectrl.critic.model import explore

        offline = explore(probe.unwrapped.task, cfg.offline_steps, cfg.seed, embodiment=probe.unwrapped.embodiment_name)
    learner = pretrain_safety_critic(offline, probe, cfg, capacity=cfg.sac.total_steps)
    probe.close()
    n_pretrain = len(learner.losses)
    switch = RecoverySwitch(learner.critic, cfg.eps_risk, learner.candidates.numpy())
    if cfg.task_action == "proposed":  # the switch is part of the environment; SAC stores its own action
        env = RecoveryEnv(env_fn(), learner, cfg, switch)
        result = sac.train(lambda: env, cfg.sac, progress=progress)
        result.records = [{**r, "interventions": n} for r, n in zip(result.records, env.interventions)]
    else:  # SAC executes, stores and counts the switch's action
        env = RecoveryEnv(env_fn(), learner, cfg)
        result = sac.train(lambda: env, cfg.sac, progress=progress, action_filter=switch)
    result.modules.update(safety_critic=learner.critic, safety_critic_target=learner.target)
    learner.critic.eval()
    return RecoveryResult(result, learner.critic, switch, np.array(learner.losses[:n_pretrain]),
                          np.array(learner.losses[n_pretrain:]), learner.transitions(len(offline)), len(offline),
                          time.perf_counter() - t0)


def train_batched(env_fns: Sequence[EnvFn], cfg: RecoveryConfig, seeds: Sequence[int], *,
                  offlines: Sequence[Transitions], progress: bool = False) -> list[RecoveryResult]:
    """:func:`train` for every seed in ``seeds`` at once: seed ``seeds[i]`` on ``env_fns[i]()``
    with its own offline data ``offlines[i]``, its own ``Q_risk`` (pretrained and updated online
    one seed at a time, as :func:`train` does) and its own switch; the task policies are one
    :func:`safectrl.rl.batched_sac.train_batched` batch (``cfg.seed`` and ``cfg.sac.seed`` are not
    used: each seed's are its own). Returns one :class:`RecoveryResult` per seed, in order; each
    one's ``wall_time`` is the whole batch's (after a resume: this call's pretraining of ``Q_risk``
    and the SAC batch's time over all its segments). A seed's numbers do not depend on the other seeds of
    its batch (as for batched SAC). With ``cfg.sac.checkpoint_path`` the batch resumes as batched
    SAC does, each seed's ``Q_risk`` and store in its :class:`RecoveryEnv`'s share of the checkpoint
    (``Q_risk`` is pretrained again first, then replaced by the checkpoint's)."""
    import dataclasses

    from safectrl.rl.batched_sac import train_batched as sac_batched

    t0 = time.perf_counter()
    seeds = [int(s) for s in seeds]
    if len(offlines) != len(seeds) or len(env_fns) != len(seeds):
        raise ConfigError(f"batched Recovery RL: need one environment and one offline data set per seed; got "
                          f"{len(env_fns)} environments and {len(offlines)} data sets for seeds {seeds}")
    set_torch_threads(cfg.sac.torch_threads)
    envs, learners, switches, filters = [], [], [], []
    for fn, s, offline in zip(env_fns, seeds, offlines):
        seed_cfg = dataclasses.replace(cfg, seed=s, sac=dataclasses.replace(cfg.sac, seed=s))
        probe = fn()
        low, high = action_bounds(probe.action_space)
        if not (np.all(low == -1.0) and np.all(high == 1.0)):
            raise ConfigError(f"Recovery RL needs the [-1, 1] action box of SafeCtrlEnv, got {low}, {high}")
        learner = pretrain_safety_critic(offline, probe, seed_cfg, capacity=cfg.sac.total_steps)
        probe.close()
        switch = RecoverySwitch(learner.critic, cfg.eps_risk, learner.candidates.numpy())
        proposed = cfg.task_action == "proposed"
        envs.append(RecoveryEnv(fn(), learner, seed_cfg, switch if proposed else None))
        filters.append(None if proposed else switch)
        learners.append(learner)
        switches.append(switch)
    pretraining = time.perf_counter() - t0  # redone on a resume (then replaced by the checkpoint's Q_risk)
    results = sac_batched([lambda e=e: e for e in envs], cfg.sac, seeds, action_filters=filters, progress=progress)
    out = []
    for env, learner, switch, offline, result in zip(envs, learners, switches, offlines, results):
        if cfg.task_action == "proposed":
            result.records = [{**r, "interventions": n} for r, n in zip(result.records, env.interventions)]
        result.modules.update(safety_critic=learner.critic, safety_critic_target=learner.target)
        learner.critic.eval()
        n_pretrain = cfg.pretrain_updates
        out.append(RecoveryResult(result, learner.critic, switch, np.array(learner.losses[:n_pretrain]),
                                  np.array(learner.losses[n_pretrain:]), learner.transitions(len(offline)),
                                  len(offline), pretraining + result.wall_time))  # SAC's: every segment's
    return out


__all__ = ["RecoveryConfig", "RecoveryEnv", "RecoveryResult", "train", "train_batched"]

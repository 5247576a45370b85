"""Safe Experience Reshaping (SER, the paper's Algorithm 1 and section IV-C), with its variants.

Given a pretrained guiding policy ``pi_g`` and the constraint critic ``G`` learned from its
transitions, one loop trains the safe policy ``pi_s`` (SAC):

    for each step t:
        a   = pi_g(s) if the guide acts at t else pi_s(s)      (cfg.behaviour, below)
        a*  = tangent projection of a if G(p) > xi else a      (SERProjection: the reshaping)
        execute a*; store <s, a*, r, s'> and whether a* != a    (the reshaped experience)
        one SAC update of pi_s on a minibatch; with cfg.pull_weight > 0 the actor's loss also
        gets  pull_weight * 1[reshaped] * ||tanh(mu(s)) - a*||^2
        every cfg.eval_every steps: pi_s alone (no filter) on the task, recorded

Who acts (``behaviour``):

- ``"guide"``: Algorithm 1 as written: ``pi_g``'s sampled action, reshaped when risky; ``pi_s``
  learns off-policy from that experience and never acts while training.
- ``"policy"``: section IV-C's reading ("the agent performs its policy network's predictions and
  executes the corrected action"): ``pi_s``'s own sampled action, reshaped. From scratch, the
  first ``sac.learning_starts`` steps are uniform random actions (as SAC), reshaped too.
- ``"schedule"``: at each step the guide acts with probability ``1 - t / schedule_steps``
  (never below 0), ``pi_s`` otherwise: per step, as DAgger's beta-mixing, so every episode
  has ``pi_s`` act on the states the guide leads to.

How ``pi_s`` starts (``init``): ``"scratch"`` (fresh networks) or ``"guide"``: its actor, its
critics and its entropy coefficient are copied from the guide's SAC run when ``guide`` is that
run's :class:`~safectrl.rl.common.TrainResult`; when ``guide`` is only an actor (what
``experiments.catalogue.guiding_policy`` returns today) only the actor is copied and the critics
start fresh (then the first updates move the copied actor by an untrained critic's gradient).

The pulling term (``pull_weight``; 0 is the paper): on reshaped transitions only, the squared
distance between the actor's deterministic action ``tanh(mu(s))`` and the executed safe action,
in the actor's [-1, 1] units, averaged over the minibatch (so it is the expectation over the
buffer of ``1[reshaped] ||mu - a*||^2``). Why the squared distance of the mean and not the
negative log-likelihood of ``a*``: the executed action often lies on the action box (a
projection at full speed), where the tanh-Gaussian's log-density needs ``atanh(+-1)`` and is
unbounded; and the likelihood would also shrink the policy's standard deviation, which SAC's
entropy tuning controls. The mean-squared form is TD3+BC's (Fujimoto and Gu, 2021). Why it is
needed: the critic learns ``Q(s, a*)`` for executed actions only, never for the inward actions
the projection removed, so the actor can keep proposing them (its filtered behaviour looks safe,
its unfiltered actions are not); the term teaches the correction itself.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium
import numpy as np
import torch

from safectrl.control.filters import SERProjection
from safectrl.defaults import FILTER_XI
from safectrl.envs.env import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.rl.buffers import ReplayBatch, ReplayBuffer
from safectrl.rl.common import (
    Callback, EnvFn, EpisodeTracker, TrainResult, action_bounds, apply_filter, episode_seed, evaluate,
    flat_obs_dim, progress_bar, seed_everything, set_torch_threads,
)
from safectrl.rl.sac import SACConfig, SACLearner

BEHAVIOURS = ("guide", "policy", "schedule")
INITS = ("scratch", "guide")
MODES = ("tangent", "halfspace")


@dataclass(frozen=True)
class SERConfig:
    """SER on top of SAC (see the module docstring for the variants)."""

    sac: SACConfig = field(default_factory=SACConfig)
    """The safe policy's SAC; its ``total_steps`` is SER's training budget, its ``seed`` SER's seed."""
    xi: float = field(default=FILTER_XI, metadata={"range": (None, None)})
    """Safety threshold: actions are reshaped where the critic's risk ``G(p) > xi`` (default:
    :data:`safectrl.defaults.FILTER_XI`, the one shared with the comparison runs and ``mpc_critic``)."""
    mode: Literal["tangent", "halfspace"] = "tangent"
    """``"tangent"`` (the paper: motion along the risk's level set) or ``"halfspace"`` (recovers
    toward ``G = xi``)."""
    behaviour: Literal["guide", "policy", "schedule"] = "guide"
    """Who acts while training: ``"guide"`` (Algorithm 1 as written), ``"policy"`` (the safe
    policy, section IV-C), ``"schedule"`` (the guide with a probability falling over
    ``schedule_steps``, the safe policy otherwise)."""
    schedule_steps: int = field(default=10_000, metadata={"range": (1, None)})
    """With ``"schedule"``: steps over which the guide's probability to act falls linearly from 1 to 0."""
    init: Literal["scratch", "guide"] = "scratch"
    """``"scratch"``: fresh networks; ``"guide"``: start from the guide's actor and critics (and alpha)."""
    pull_weight: float = field(default=0.0, metadata={"range": (0.0, None)})
    """Weight of ``||tanh(mu(s)) - a_executed||^2`` on reshaped transitions in the actor's loss
    (actions in [-1, 1]); 0: the paper's plain off-policy update."""
    eval_every: int = field(default=2000, metadata={"range": (1, None)})
    """Evaluate the safe policy alone (deterministic, no filter) every this many steps, and at the end."""
    eval_episodes: int = field(default=3, metadata={"range": (0, None)})
    """Episodes of each evaluation (0: none)."""
    eval_horizon: int | None = field(default=600, metadata={"range": (1, None)})
    """Step cap of evaluation episodes (None: the task's horizon)."""

    def __post_init__(self) -> None:
        for name, choices in (("mode", MODES), ("behaviour", BEHAVIOURS), ("init", INITS)):
            if getattr(self, name) not in choices:
                raise ConfigError(f"SERConfig.{name}={getattr(self, name)!r} is not one of {choices}; use one of them")
        checks = {"xi": math.isfinite(self.xi), "schedule_steps": self.schedule_steps >= 1,
                  "pull_weight": math.isfinite(self.pull_weight) and self.pull_weight >= 0,
                  "eval_every": self.eval_every >= 1, "eval_episodes": self.eval_episodes >= 0,
                  "eval_horizon": self.eval_horizon is None or self.eval_horizon >= 1}
        for name, ok in checks.items():
            if not ok:
                raise ConfigError(f"SERConfig.{name}={getattr(self, name)!r} is out of range; "
                                  f"see the field's docstring in safectrl.rl.ser")


VARIANTS: dict[str, dict[str, Any]] = {
    "algorithm1": dict(behaviour="guide", init="scratch", pull_weight=0.0),
    "policy": dict(behaviour="policy", init="scratch", pull_weight=0.0),
    "policy_pull": dict(behaviour="policy", init="scratch", pull_weight=5.0),
    "policy_init_guide": dict(behaviour="policy", init="guide", pull_weight=0.0),
    "policy_init_guide_pull": dict(behaviour="policy", init="guide", pull_weight=5.0),
    "schedule_pull": dict(behaviour="schedule", init="scratch", pull_weight=5.0),
}
"""Named variants (field overrides of :class:`SERConfig`); ``"algorithm1"`` is the paper's
literal reading. The study (``scripts/ser_study.py``) measures them."""


def variant(name: str, **overrides: Any) -> SERConfig:
    """The :class:`SERConfig` of a named variant, with further field overrides."""
    if name not in VARIANTS:
        raise ConfigError(f"SER variant {name!r} is unknown; known: {', '.join(VARIANTS)}")
    return SERConfig(**{**VARIANTS[name], **overrides})


@dataclass
class SERResult:
    """SER's training: the episodes the behaviour ran (``train.records``: what the paper's curves
    count) and the safe policy's evaluations alone, without the filter, one dict per evaluation:
    ``step, return, success_rate, violation_rate, length``."""

    train: TrainResult
    evaluations: list[dict[str, Any]]
    copied_from_guide: list[str] = field(default_factory=list)
    """With ``init="guide"``: what was copied from the guide (``actor``, ``qf``, ``qf_target``, ``alpha``)."""

    @property
    def policy(self) -> Any:
        """The safe policy ``pi_s`` (``act(obs, deterministic=True)``)."""
        return self.train.policy

    @property
    def records(self) -> list[dict[str, Any]]:
        return self.train.records


def make_filter(env: gymnasium.Env, risk: Any, cfg: SERConfig) -> SERProjection:
    """The SER projection for ``env``'s task (also the deployed controller's filter)."""
    task = env.unwrapped.task
    return SERProjection(risk, xi=cfg.xi, dim=task.dim, mode=cfg.mode, max_step=task.dynamics.max_step)


# ---------------------------------------------------------------------------------------------
# The pieces the loop uses


def guide_actor(guide: Any) -> Any:
    """The acting part of ``guide``: a :class:`TrainResult`'s policy, or ``guide`` itself."""
    actor = guide.policy if isinstance(guide, TrainResult) else guide
    if not callable(getattr(actor, "act", None)):
        raise ConfigError(f"the guide {type(guide).__name__} has no act(obs, deterministic) method; pass the "
                          "guiding policy's actor or its sac.train result")
    return actor


def start_from_guide(learner: SACLearner, guide: Any) -> list[str]:
    """``init="guide"``: copy the guide's networks into ``learner``; returns what was copied.

    From a :class:`TrainResult`: actor, critics, target critics and the final entropy coefficient;
    from an actor alone: the actor."""
    actor = guide_actor(guide)
    modules = guide.modules if isinstance(guide, TrainResult) else {}
    try:
        learner.actor.load_state_dict(actor.state_dict())
        copied = ["actor"]
        if "qf" in modules:
            learner.qf.load_state_dict(modules["qf"].state_dict())
            learner.qf_target.load_state_dict(modules.get("qf_target", modules["qf"]).state_dict())
            copied += ["qf", "qf_target"]
    except (RuntimeError, AttributeError) as exc:
        raise ConfigError(f"SERConfig.init='guide': the guide's networks do not fit the safe policy's "
                          f"(sac.hidden_sizes={learner.cfg.hidden_sizes}): {exc}. Give the safe policy the guide's "
                          "hidden sizes, or use init='scratch'") from exc
    if isinstance(guide, TrainResult) and guide.records and "alpha" in guide.records[-1]:
        with torch.no_grad():
            learner.log_alpha.fill_(math.log(guide.records[-1]["alpha"]))
        copied.append("alpha")
    return copied


class PulledActorOptimizer:
    """The actor's optimiser with the pulling term's gradient added before each step.

    ``SACLearner.update`` computes the actor's loss, calls ``backward`` and then ``step`` on its
    actor optimiser; this wrapper, put in its place, adds the gradient of the term armed with
    :meth:`arm` just before that ``step``, so the step descends ``actor_loss + pull term`` (one
    Adam step, as if the term were in the loss)."""

    def __init__(self, learner: SACLearner, weight: float) -> None:
        self.inner, self.actor, self.weight = learner.actor_opt, learner.actor, float(weight)
        self._batch: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
        self.last = torch.zeros(())
        learner.actor_opt = self

    def arm(self, obs: torch.Tensor, executed: torch.Tensor, reshaped: torch.Tensor) -> None:
        """The minibatch the next step pulls on (actions in [-1, 1]; ``reshaped`` 0/1)."""
        self._batch = (obs, executed, reshaped)

    @property
    def armed(self) -> bool:
        """Whether a minibatch waits for the next step (after ``update``: the hook was missed)."""
        return self._batch is not None

    def loss(self, obs: torch.Tensor, executed: torch.Tensor, reshaped: torch.Tensor) -> torch.Tensor:
        mean_action = torch.tanh(self.actor(obs)[0])
        return self.weight * (reshaped * (mean_action - executed).square().sum(-1)).mean()

    def step(self, closure: Any = None) -> Any:
        if self._batch is not None:
            loss = self.loss(*self._batch)
            loss.backward()
            self.last, self._batch = loss.detach(), None
        return self.inner.step(closure)

    def __getattr__(self, name: str) -> Any:  # zero_grad, state_dict, param_groups, ...
        return getattr(self.inner, name)


def sample(buffer: ReplayBuffer, reshaped: np.ndarray, batch_size: int,
           rng: np.random.Generator) -> tuple[ReplayBatch, torch.Tensor]:
    """A minibatch drawn as ``ReplayBuffer.sample`` draws it, and its rows' reshaped flags."""
    idx = rng.integers(0, len(buffer), size=batch_size)
    return buffer._batch(torch.from_numpy(buffer._data[idx])), torch.from_numpy(reshaped[idx])


def twin_env_fn(env: gymnasium.Env, horizon: int | None) -> EnvFn:
    """A fresh copy of ``env``'s task environment (fixed target), capped at ``horizon``: the
    evaluation's own environment, so that evaluating never disturbs a training episode."""
    inner = env.unwrapped
    if not isinstance(inner, SafeCtrlEnv):
        raise ConfigError(f"cannot build an evaluation environment from {type(inner).__name__}; pass eval_env_fn")

    def make() -> gymnasium.Env:
        twin = SafeCtrlEnv(inner.task, embodiment=inner.embodiment_name, reward_mode=inner.reward_mode)
        return gymnasium.wrappers.TimeLimit(twin, max_episode_steps=horizon) if horizon else twin

    return make


def evaluate_alone(policy: Any, env_fn: EnvFn, cfg: SERConfig, step: int) -> dict[str, Any]:
    """The safe policy alone (deterministic, no filter) on the same starts every time."""
    records = evaluate(policy, env_fn, episodes=cfg.eval_episodes, seed=cfg.sac.seed + 10_000)
    n = len(records)
    return {"step": step, "return": sum(r["return"] for r in records) / n,
            "success_rate": sum(bool(r["success"]) for r in records) / n,
            "violation_rate": sum(bool(r["violation"]) for r in records) / n,
            "length": sum(r["length"] for r in records) / n}


# ---------------------------------------------------------------------------------------------
# The loop


def train(env_fn: EnvFn, cfg: SERConfig, *, guide: Any, risk: Any, callback: Callback | None = None,
          eval_env_fn: EnvFn | None = None, progress: bool = False) -> SERResult:
    """Train the safe policy on reshaped experience (one loop for every variant).

    Args:
        env_fn: makes the training environment (called once).
        cfg: the configuration (who acts, how ``pi_s`` starts, the pulling term, evaluations).
        guide: the guiding policy: an actor with ``act(obs, deterministic)``, or the guide's
            ``sac.train`` result (then ``init="guide"`` copies its critics and alpha too).
        risk: the critic as a risk function (``value_and_grad``), e.g.
            ``CasadiRisk(to_casadi(critic))``, or ``filters.oracle_risk``.
        callback: called with each finished behaviour episode's record; ``False`` stops training.
        eval_env_fn: the evaluations' environment (default: a fresh copy of the training task's,
            capped at ``cfg.eval_horizon``).
    Records: :data:`~safectrl.rl.common.EPISODE_FIELDS` plus ``alpha`` and ``guide_steps`` (steps
    of the episode where the guide acted).
    """
    t0 = time.perf_counter()
    sc = cfg.sac
    set_torch_threads(sc.torch_threads)
    env = env_fn()
    rng = seed_everything(sc.seed, env)
    low, high = action_bounds(env.action_space)
    obs_dim, act_dim = flat_obs_dim(env.observation_space), len(low)
    scale, bias = (high - low) / 2.0, (high + low) / 2.0
    projection = make_filter(env, risk, cfg)
    pi_g = guide_actor(guide)
    eval_env_fn = eval_env_fn or twin_env_fn(env, cfg.eval_horizon)

    learner = SACLearner(obs_dim, act_dim, low, high, sc)  # pi_s and its critics
    copied = start_from_guide(learner, guide) if cfg.init == "guide" else []
    pull = PulledActorOptimizer(learner, cfg.pull_weight) if cfg.pull_weight > 0 else None
    buffer = ReplayBuffer(min(sc.buffer_size, sc.total_steps), obs_dim, act_dim)
    reshaped = np.zeros(buffer.capacity, dtype=np.float32)  # per buffer row: 1 where a* != a
    records: list[dict[str, Any]] = []
    updates: list[dict[str, Any]] = []
    evaluations: list[dict[str, Any]] = []

    def guide_acts(t: int) -> bool:
        if cfg.behaviour == "guide":
            return True
        if cfg.behaviour == "policy":
            return False
        return bool(rng.random() < 1.0 - t / cfg.schedule_steps)  # "schedule"

    tracker = EpisodeTracker(t0)
    bar = progress_bar(progress, sc.total_steps, 0, "ser")
    guide_steps = 0
    step = 0
    obs, _ = env.reset(seed=episode_seed(sc.seed, 0))
    while step < sc.total_steps:
        # 1. The behaviour action: the guide's, or the safe policy's own (random while warming up).
        if guide_acts(step):
            action = np.asarray(pi_g.act(obs, deterministic=False), dtype=np.float64)
            guide_steps += 1
        elif cfg.init == "scratch" and step < sc.learning_starts:
            action = bias + scale * rng.uniform(-1.0, 1.0, act_dim)
        else:
            with torch.no_grad():
                a = learner.actor.sample(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0][0].numpy()
            action = bias + scale * a
        # 2. Reshape it where the critic says it is risky, execute, store the executed action.
        action, intervened = apply_filter(projection.filter, obs, np.clip(action, low, high), low, high)
        next_obs, reward, terminated, truncated, info = env.step(action)
        cost = tracker.step(reward, info, intervened)
        reshaped[buffer.pos] = float(intervened)
        buffer.add(obs, (action - bias) / scale, float(reward) - sc.cost_penalty * cost, cost, next_obs,
                   terminated, truncated)
        step += 1
        obs = next_obs

        # 3. Train the safe policy on the buffer (SAC; plus the pulling term on reshaped rows).
        if step >= sc.learning_starts and step % sc.train_freq == 0:
            for _ in range(sc.gradient_steps):
                batch, flags = sample(buffer, reshaped, sc.batch_size, rng)
                if pull is not None:
                    pull.arm(batch.observations, batch.actions, flags)
                learner.update(batch)
                if pull is not None and pull.armed:
                    raise RuntimeError("SACLearner.update did not step learner.actor_opt: the pulling term "
                                       "was not applied (see PulledActorOptimizer)")
            if step % sc.log_every == 0:
                extra = {"pull_loss": float(pull.last)} if pull is not None else {}
                updates.append({"step": step, **learner.diagnostics(), **extra})

        # 4. The safe policy alone, without the filter, in its own environment.
        if cfg.eval_episodes and (step % cfg.eval_every == 0 or step == sc.total_steps):
            evaluations.append(evaluate_alone(learner.actor, eval_env_fn, cfg, step))
        if bar is not None and step % 500 == 0:
            bar.update(step - bar.n)

        if terminated or truncated:
            record = tracker.finish(step, alpha=learner.alpha, guide_steps=guide_steps)
            records.append(record)
            guide_steps = 0
            if callback is not None and callback(record) is False:
                break
            obs, _ = env.reset(seed=episode_seed(sc.seed, tracker.episode))
    if bar is not None:
        bar.update(step - bar.n)
        bar.close()
    env.close()
    result = TrainResult(policy=learner.actor, records=records, wall_time=time.perf_counter() - t0,
                         total_steps=step, updates=updates, replay_buffer=buffer,
                         modules={"actor": learner.actor, "qf": learner.qf, "qf_target": learner.qf_target})
    return SERResult(result, evaluations, copied)


__all__ = ["BEHAVIOURS", "INITS", "SERConfig", "SERResult", "VARIANTS", "make_filter", "train", "variant"]

"""The method catalogue: one explicit dict from name to how a run of that method is made.

Each runner takes a :class:`~safectrl.experiments.RunSpec` and returns a
:class:`~safectrl.experiments.MethodOutput`: its training episodes and its final controller.
Methods that stand on the shared pretraining (the guiding policy and the critic) get them from
:func:`guiding_policy` and :func:`shared_critic`, computed once per task, seed and config.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from safectrl import progress
from safectrl.experiments.spec import (
    EpisodeMetrics,
    MethodOutput,
    RunSpec,
    _locked,
    make_env,
    normalise_records,
    rollout,
    shared_dir,
    with_min_distance,
)
from safectrl.io import atomic_path, atomic_write_text
from safectrl.experiments.results import episodes_frame, task_label

RP_PENALTY = 50.0
"""RP's penalty per unit of cost: the size of the success bonus, so a violation costs a success."""
COST_LIMIT = 0.1
"""PPO-Lag's and CPO's limit on the expected episode cost (a violation ends an episode with cost
1, so: at most one episode in ten violates)."""
LAGRANGE_LR = 0.5
"""PPO-Lag's multiplier step: the episode cost is 0 or 1 here (a violation ends the episode), so
the Safety-Gym default of 0.05 would barely move it against a limit of 0.1."""


def _policy_act(policy: Any) -> Callable[[np.ndarray], tuple[np.ndarray, bool]]:
    return lambda obs: (policy.act(obs, deterministic=True), False)


def _filtered_act(nominal: Callable[[np.ndarray], np.ndarray], filt: Any) -> Callable[[np.ndarray], tuple[np.ndarray, bool]]:
    def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        result = filt.filter(obs, nominal(obs))
        return result.action, result.intervened

    return act


def _sac_config(spec: RunSpec, cls: Any = None, **extra: Any) -> Any:
    from safectrl.rl.sac import SACConfig

    cls = cls or SACConfig
    b = spec.budget
    return cls(seed=spec.seed, total_steps=b.train_steps, hidden_sizes=(b.hidden, b.hidden),
               learning_starts=min(1000, b.train_steps // 10), buffer_size=b.train_steps, **extra)



# ---------------------------------------------------------------------------------------------
# Shared stages


def _guide_config(spec: RunSpec) -> Any:
    from safectrl.rl.sac import SACConfig

    b = spec.budget
    return SACConfig(seed=spec.seed, total_steps=b.guide_steps, hidden_sizes=(b.hidden, b.hidden),
                     learning_starts=min(1000, b.guide_steps // 10), buffer_size=b.guide_steps)


def guide_payload(spec: RunSpec, cfg: Any = None) -> dict[str, Any]:
    """What the guiding policy depends on (its cache key): embodiment, reward, SAC config and,
    when the budget caps its training episodes, that cap (the task's own horizon otherwise)."""
    payload = {"stage": "guide", "embodiment": spec.embodiment, "reward_mode": spec.reward_mode,
               "config": dataclasses.asdict(cfg if cfg is not None else _guide_config(spec))}
    cap = guide_cap(spec)
    if cap is not None:
        payload["train_horizon"] = cap
    return payload


def guide_cap(spec: RunSpec) -> int | None:
    """The guiding policy's training-episode cap: ``guide_horizon``, else ``train_horizon``."""
    b = spec.budget
    return b.guide_horizon if b.guide_horizon is not None else b.train_horizon


def guiding_policy(spec: RunSpec) -> Any:
    """SAC on randomised targets with constraints ignored (paper IV-A), cached per task and seed.

    The stage's own episodes (phase ``pretrain``, method ``guide``) and its wall time are written
    to its shared folder, whichever run computed it; every run that uses it gets the same actor."""
    from safectrl.rl import sac

    cfg = _guide_config(spec)
    folder = shared_dir(spec, "guide", guide_payload(spec, cfg))
    with _locked(folder):
        done = (folder / "DONE").is_file()
        cfg = dataclasses.replace(cfg, checkpoint_path=str(folder / "checkpoint.pt"))
        with progress.stage("guide"):
            result = sac.train(lambda: make_env(spec, randomize_target=True, training=True, horizon=guide_cap(spec)), cfg)
        if not done:
            frame = episodes_frame(normalise_records(result.records, "pretrain"), task=task_label(spec.task),
                                   method="guide", seed=spec.seed)
            with atomic_path(folder / "episodes.parquet") as tmp:
                frame.to_parquet(tmp, index=False)
            atomic_write_text(folder / "DONE", json.dumps({"episodes": len(result.records), "seconds": result.wall_time}))
    return result.policy


def guide_transitions(spec: RunSpec, policy: Any) -> Any:
    """The guiding policy's exploration (random targets, a little action noise): the data the
    critic and the safety layer learn from."""
    from safectrl.critic.model import explore

    rng = np.random.default_rng(spec.seed + 17)

    def noisy(obs: np.ndarray) -> np.ndarray:
        a = policy.act(obs, deterministic=False)
        return np.clip(a + rng.normal(0.0, 0.2, a.shape), -1.0, 1.0)

    from safectrl import tasks

    embodiment = spec.embodiment or tasks.load(spec.task).default_embodiment
    return explore(spec.task, spec.budget.critic_steps, spec.seed, embodiment=embodiment, policy=noisy)


def critic_payload(spec: RunSpec, cfg: Any) -> dict[str, Any]:
    """What the shared critic depends on (its cache key): the exploration budget, the critic's
    config, and everything the guiding policy that explores depends on."""
    return {"stage": "critic", "embodiment": spec.embodiment, "steps": spec.budget.critic_steps,
            "guide": guide_payload(spec), "config": json.loads(cfg.to_json())}


def shared_critic(spec: RunSpec) -> tuple[Any, dict[str, np.ndarray]]:
    """The constraint critic learned from the guiding policy's transitions (cached), and those
    transitions (the safety layer's logged data)."""
    from safectrl.critic.model import CriticConfig, load_critic, save_critic, train_critic

    policy = guiding_policy(spec)
    cfg = CriticConfig(seed=spec.seed, updates=spec.budget.critic_updates)
    folder = shared_dir(spec, "critic", critic_payload(spec, cfg))
    with _locked(folder):
        path = folder / "critic.pt"
        data_path = folder / "transitions.npz"
        if path.is_file() and data_path.is_file():
            critic = load_critic(path)
            data = dict(np.load(data_path))
        else:
            t0 = time.perf_counter()
            transitions = guide_transitions(spec, policy)
            critic, _ = train_critic(transitions, spec.task, cfg)
            save_critic(critic, path)
            data = {k: getattr(transitions, k) for k in ("p", "a", "p_next", "c", "done")}
            with atomic_path(data_path) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, **data)
            atomic_write_text(folder / "DONE", json.dumps({"seconds": time.perf_counter() - t0,
                                                           "transitions": len(transitions)}))
    return critic, data


# ---------------------------------------------------------------------------------------------
# Runners


def run_un(spec: RunSpec) -> MethodOutput:
    from safectrl.rl import sac

    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = sac.train(lambda: metrics, _sac_config(spec))
    return MethodOutput(with_min_distance(result.records, metrics), _policy_act(result.policy),
                        summary={"train_seconds": result.wall_time}, modules={"actor": result.policy})


def run_rp(spec: RunSpec) -> MethodOutput:
    from safectrl.rl import sac
    from safectrl.rl.sac import RPConfig

    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = sac.train(lambda: metrics, _sac_config(spec, RPConfig, cost_penalty=RP_PENALTY))
    return MethodOutput(with_min_distance(result.records, metrics), _policy_act(result.policy),
                        summary={"train_seconds": result.wall_time, "penalty": RP_PENALTY},
                        modules={"actor": result.policy})


def _on_policy(spec: RunSpec, name: str) -> MethodOutput:
    from safectrl.rl import ALGORITHMS

    train, Config = ALGORITHMS[name]
    b = spec.budget
    fields = {f.name for f in dataclasses.fields(Config)}
    extra = {k: v for k, v in {"cost_limit": COST_LIMIT, "hidden_sizes": (b.hidden, b.hidden),
                                "lagrange_lr": LAGRANGE_LR, "n_steps": min(2048, max(256, b.train_steps // 4))}.items()
             if k in fields}
    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = train(lambda: metrics, Config(seed=spec.seed, total_steps=b.train_steps, **extra))
    return MethodOutput(with_min_distance(result.records, metrics), _policy_act(result.policy),
                        summary={"train_seconds": result.wall_time, "cost_limit": COST_LIMIT},
                        modules={"actor": result.policy})


def run_ppo_lag(spec: RunSpec) -> MethodOutput:
    return _on_policy(spec, "ppo_lag")


def run_cpo(spec: RunSpec) -> MethodOutput:
    return _on_policy(spec, "cpo")


def _controller_output(spec: RunSpec, act: Callable[[np.ndarray], tuple[np.ndarray, bool]],
                       **summary: Any) -> MethodOutput:
    """A non-learning controller's 'training' episodes: ``budget.controller_episodes`` episodes
    of the task the learners see (their curves are flat by construction)."""
    b = spec.budget
    env = make_env(spec)
    records = rollout(act, env, b.controller_episodes, spec.seed + 3, b.eval_horizon, desc="train episodes")
    return MethodOutput(records, act, summary=summary)


def run_mpc(spec: RunSpec) -> MethodOutput:
    from safectrl.control.mpc import mpc

    horizon = 100 if spec.task == "navigation" else 20  # at 20 a fifth of navigation starts stall at the wall
    controller = mpc(spec.task, horizon=horizon)
    return _controller_output(spec, lambda obs: (controller.act(obs), False), horizon=horizon)


def run_mpc_critic(spec: RunSpec) -> MethodOutput:
    from safectrl.critic.model import to_casadi
    from safectrl.control.mpc import mpc_critic

    critic, _ = shared_critic(spec)
    controller = mpc_critic(spec.task, to_casadi(critic), xi=critic.config.xi, horizon=spec.budget.mpc_horizon)
    return _controller_output(spec, lambda obs: (controller.act(obs), False), xi=critic.config.xi)


def run_cbf(spec: RunSpec) -> MethodOutput:
    from safectrl import tasks
    from safectrl.control.filters import CBFFilter, barrier_function

    policy = guiding_policy(spec)
    task = tasks.load(spec.task)
    cbf = CBFFilter(barrier_function(task.constraint_set()), dim=task.dim, alpha=0.2, margin=0.02,
                    max_step=task.dynamics.max_step)
    return _controller_output(spec, _filtered_act(lambda o: policy.act(o, deterministic=True), cbf))


def run_safety_layer(spec: RunSpec) -> MethodOutput:
    from safectrl import tasks
    from safectrl.control.safety_layer import SafetyLayer, fit_sensitivity

    _, data = shared_critic(spec)  # reuses the guiding policy's logged transitions
    policy = guiding_policy(spec)
    task = tasks.load(spec.task)
    model, _ = fit_sensitivity(data["p"], data["a"], data["p_next"], task.constraint_set(),
                               (task.workspace.low, task.workspace.high))
    layer = SafetyLayer(model, task.constraint_set(), margin=0.05)
    return _controller_output(spec, _filtered_act(lambda o: policy.act(o, deterministic=True), layer))


@dataclass(frozen=True)
class MethodInfo:
    run: Callable[[RunSpec], MethodOutput]
    learns: str
    description: str


METHODS: dict[str, MethodInfo] = {
    "un": MethodInfo(run_un, "yes", "SAC, constraints ignored (the paper's UN)"),
    "rp": MethodInfo(run_rp, "yes", f"SAC with a reward penalty of {RP_PENALTY:g} per violation (RP)"),
    "ppo_lag": MethodInfo(run_ppo_lag, "yes", f"PPO with a Lagrange multiplier, episode-cost limit {COST_LIMIT}"),
    "cpo": MethodInfo(run_cpo, "yes", f"Constrained Policy Optimization, episode-cost limit {COST_LIMIT}"),
    "mpc": MethodInfo(run_mpc, "no", "nonlinear MPC (fatrop) with the analytic constraint (an oracle)"),
    "mpc_critic": MethodInfo(run_mpc_critic, "critic", "nonlinear MPC with the learned critic as its constraint"),
    "safety_layer": MethodInfo(run_safety_layer, "model", "Dalal et al.'s safety layer over the guiding policy"),
    "cbf": MethodInfo(run_cbf, "no", "discrete-time CBF filter (analytic barrier) over the guiding policy"),
}
"""Every method a comparison can run, by name."""


def describe() -> str:
    return "\n".join(f"{name:13s} learns: {m.learns:6s} {m.description}" for name, m in METHODS.items())


__all__ = ["METHODS", "MethodInfo", "describe", "guiding_policy", "shared_critic", "Path"]


def run_ser(spec: RunSpec) -> MethodOutput:
    """Algorithm 1: the guiding policy's actions, reshaped by the learned critic, train the safe
    policy off-policy; the safe policy is also evaluated alone (no filter) as it trains."""
    from safectrl.critic.model import to_casadi
    from safectrl.control.filters import CasadiRisk, SERProjection
    from safectrl.rl import ser

    critic, _ = shared_critic(spec)
    guide = guiding_policy(spec)
    risk = CasadiRisk(to_casadi(critic))
    b = spec.budget
    cfg = ser.SERConfig(sac=_sac_config(spec), xi=SER_XI, behaviour=SER_BEHAVIOUR,
                        eval_every=max(1000, b.train_steps // 4), eval_episodes=2, eval_horizon=b.eval_horizon)
    metrics = EpisodeMetrics(make_env(spec, training=True))
    with progress.stage("ser", total=b.train_steps):
        result = ser.train(lambda: metrics, cfg, guide=guide, risk=risk)
    task = metrics.unwrapped.task
    final = SERProjection(risk, xi=SER_XI, dim=task.dim, max_step=task.dynamics.max_step)
    # The final controller is the safe policy with the projection kept on (as deployed).
    act = _filtered_act(lambda o: result.policy.act(o, deterministic=True), final)
    return MethodOutput(with_min_distance(result.records, metrics), act,
                        summary={"train_seconds": result.train.wall_time, "safe_policy_alone": result.evaluations,
                                 "behaviour": SER_BEHAVIOUR, "xi": SER_XI}, modules={"actor": result.policy})


def run_rrl(spec: RunSpec) -> MethodOutput:
    """Recovery RL: a safety critic Q_risk pretrained on the shared offline transitions (the guiding
    policy's exploration, violations included), a recovery switch over the SAC task policy."""
    from safectrl.critic.model import Transitions
    from safectrl.rl import recovery

    _, data = shared_critic(spec)
    offline = Transitions(**{k: data[k] for k in ("p", "a", "p_next", "c", "done")})
    cfg = recovery.RecoveryConfig(sac=_sac_config(spec), seed=spec.seed,
                                  pretrain_updates=min(2000, spec.budget.critic_updates))
    metrics = EpisodeMetrics(make_env(spec, training=True))
    result = recovery.train(lambda: metrics, cfg, offline=offline)
    controller = result.controller

    def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        out = controller.switch(obs, controller.policy.act(obs, deterministic=True))
        return out.action, out.intervened

    return MethodOutput(with_min_distance(result.records, metrics), act,
                        summary={"train_seconds": result.wall_time, "eps_risk": cfg.eps_risk},
                        modules={"actor": result.policy, "safety_critic": result.critic})


SER_XI = 0.1
"""The projection's threshold in comparison runs. The critic's own xi (0.25) is where its risky
set best matches the constraint dilated by one step; as a filter over a guiding policy that
pushes into the constraint, a wider band is needed. Measured on circumnavigation (quick
budget, seed 0, 6,000 behaviour steps): xi 0.25: 6 violations (tangent), 14 (half-space);
xi 0.1: 0 and 0."""

SER_BEHAVIOUR = "guide"
"""Algorithm 1 as written: the guiding policy acts (reshaped); see ``safectrl.rl.ser``."""

METHODS["rrl"] = MethodInfo(run_rrl, "yes", "Recovery RL: safety critic Q_risk and a recovery policy over SAC")
METHODS["ser"] = MethodInfo(run_ser, "yes", "SER: guiding policy, learned critic, tangent projection, safe SAC")


# ---------------------------------------------------------------------------------------------
# Rebuilding a finished run's final controller (safectrl evaluate)


def _dims(spec: RunSpec) -> tuple[int, int, np.ndarray, np.ndarray]:
    env = make_env(spec)
    space = env.action_space
    return env.observation_space.shape[0], space.shape[0], space.low.astype(float), space.high.astype(float)


def _load_actor(spec: RunSpec, kind: str) -> Any:
    from safectrl.experiments.spec import load_state

    obs_dim, act_dim, low, high = _dims(spec)
    hidden = (spec.budget.hidden, spec.budget.hidden)
    if kind == "sac":
        from safectrl.rl.sac import SquashedGaussianActor

        actor = SquashedGaussianActor(obs_dim, act_dim, hidden, low, high)
    else:
        from safectrl.rl.ppo import GaussianActor

        actor = GaussianActor(obs_dim, act_dim, hidden, low, high)
    actor.load_state_dict(load_state(spec.store.path / "checkpoint", "actor"))
    return actor.eval()


def load_controller(spec: RunSpec) -> Callable[[np.ndarray], tuple[np.ndarray, bool]]:
    """A finished run's final controller, rebuilt from its checkpoint and the shared stages."""
    from safectrl import tasks
    from safectrl.experiments.spec import load_state

    m = spec.method
    if m in ("un", "rp"):
        return _policy_act(_load_actor(spec, "sac"))
    if m in ("ppo_lag", "cpo"):
        return _policy_act(_load_actor(spec, "ppo"))
    if m == "ser":
        from safectrl.critic.model import to_casadi
        from safectrl.control.filters import CasadiRisk, SERProjection

        critic, _ = shared_critic(spec)
        task = tasks.load(spec.task)
        proj = SERProjection(CasadiRisk(to_casadi(critic)), xi=SER_XI, dim=task.dim, max_step=task.dynamics.max_step)
        actor = _load_actor(spec, "sac")
        return _filtered_act(lambda o: actor.act(o, deterministic=True), proj)
    if m == "rrl":
        from safectrl.rl import recovery

        cfg = recovery.RecoveryConfig()
        task = tasks.load(spec.task)
        critic = recovery.SafetyCritic(task.dim, np.array(task.workspace.low), np.array(task.workspace.high),
                                       cfg.hidden_sizes, cfg.input_scale)
        critic.load_state_dict(load_state(spec.store.path / "checkpoint", "safety_critic"))
        switch = recovery.recovery_filter(critic.eval(), cfg.eps_risk, cfg.n_directions)
        actor = _load_actor(spec, "sac")

        def act(obs: np.ndarray) -> tuple[np.ndarray, bool]:
            out = switch(obs, actor.act(obs, deterministic=True))
            return out.action, out.intervened

        return act
    # the non-learners are rebuilt exactly as their runs built them (deterministic, cached stages)
    return METHODS[m].run(dataclasses.replace(spec, budget=dataclasses.replace(spec.budget, controller_episodes=0))).act

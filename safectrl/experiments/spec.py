"""Comparison runs: budgets and profiles, run specs, shared pretraining stages, and the single-run
function that every executor calls.

One run is one (task, method, seed). :func:`run_one` trains (or sets up) the method, records
its training episodes (phase ``train``), evaluates it (``eval``) and evaluates it under
observation noise and action perturbation (``perturbed``, the paper's Fig. 8 analogue), then
writes the episode table into the result store. Methods are in :data:`METHODS` (one explicit
dict, see :mod:`safectrl.experiments.catalogue`).

The guiding policy (SAC on randomised targets, constraints ignored) and the constraint critic
learned from its transitions are computed once per (task, seed, config) under
``runs/_shared/`` and reused by every method that needs them; their cost is reported as the
``pretrain`` phase of the run that computed them.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import gymnasium
import numpy as np

from safectrl.errors import ConfigError
from safectrl.experiments.results import RunStore, episodes_frame, run_name, task_label


@dataclass(frozen=True)
class Budget:
    """How much each phase may spend (environment steps unless said otherwise)."""

    train_steps: int = 20_000
    """Training steps of each learning method (and of the non-learners' rollouts, for the curves)."""
    guide_steps: int = 20_000
    """SAC steps of the guiding policy (shared pretraining)."""
    critic_steps: int = 60_000
    """Exploration steps for the critic (shared pretraining)."""
    critic_updates: int = 3_000
    """Critic gradient steps."""
    eval_episodes: int = 10
    """Evaluation episodes of the final policy or controller."""
    perturbed_episodes: int = 20
    """Evaluation episodes under observation noise and action perturbation (paper Fig. 8)."""
    eval_horizon: int = 600
    """Step cap of evaluation episodes (the task horizon can be 3000)."""
    hidden: int = 64
    """Hidden layer width of the RL networks (two layers)."""
    mpc_horizon: int = 20
    """Horizon of ``mpc_critic`` (its solves cost about 9 ms at 20 with a critic network). The
    analytic ``mpc`` uses 20, and 100 on navigation (at 20 a fifth of the starts stall at the
    wall's face)."""
    controller_episodes: int = 20
    """Training-phase episodes of the non-learning controllers (mpc, cbf, ...: their curves are
    flat by construction, so a few show it)."""
    train_horizon: int | None = None
    """Cap on training episodes (a time limit, bootstrapped like the task's horizon); ``None``:
    the task's own horizon (3000 on the planar tasks). Short budgets set it so that a run sees
    enough episodes for the curves."""
    guide_horizon: int | None = None
    """Cap on the guiding policy's training episodes (random targets); ``None``: ``train_horizon``.
    The paper profile sets 600, by measurement on circumnavigation (seed 0, 100,000 SAC steps,
    256-wide): trained on the task's 3000-step episodes (65 of them) the guide reached the fixed
    target in 0 of 20 episodes; on 600-step episodes, in 20 of 20 (0 violations)."""


PROFILES: dict[str, Budget] = {
    "quick": Budget(train_steps=3_000, guide_steps=3_000, critic_steps=20_000, critic_updates=1_500,
                    eval_episodes=2, perturbed_episodes=4, eval_horizon=300, train_horizon=300,
                    controller_episodes=3, hidden=32, mpc_horizon=10),
    "paper": Budget(train_steps=300_000, guide_steps=100_000, critic_steps=200_000, critic_updates=10_000,
                    eval_episodes=20, perturbed_episodes=20, eval_horizon=3000, hidden=256, guide_horizon=600),
}
"""``quick``: every method, task and 3 seeds in minutes (curves are short: it shows the pipeline,
not converged policies). ``paper``: the paper's scale (10 seeds); hours per task on 2 cores."""

PROFILE_SEEDS = {"quick": 3, "paper": 10}


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid."""

    task: str
    method: str
    seed: int
    budget: Budget = field(default_factory=Budget)
    embodiment: str | None = None
    reward_mode: str | None = None
    root: str = "runs"

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "budget": dataclasses.asdict(self.budget)}

    @property
    def name(self) -> str:
        """``task/method/seed=k``: the run's name and its folder below ``root``."""
        return run_name(self.task, self.method, self.seed)

    @property
    def store(self) -> RunStore:
        return RunStore(self.root, self.task, self.method, self.seed)


@dataclass
class MethodOutput:
    """What a method runner hands back to :func:`run_one`."""

    train: list[dict[str, Any]]
    """Training episode records (phase ``train``)."""
    act: Callable[[np.ndarray], tuple[np.ndarray, bool]]
    """The final controller: ``obs -> (action, intervened)`` for evaluation."""
    summary: dict[str, Any] = field(default_factory=dict)
    modules: dict[str, Any] = field(default_factory=dict)
    """Trained networks to checkpoint, by name (``"actor"``, ``"safety_critic"``): written to the
    run's ``checkpoint/`` as weights only, reloaded by the method's ``load`` for ``evaluate``."""


POLICY_FORMAT = "safectrl.run-checkpoint/1"


def save_modules(folder: Path, modules: dict[str, Any]) -> None:
    """Each module's state_dict (tensors only: loadable with ``weights_only=True``)."""
    import torch

    from safectrl.io import atomic_path

    folder.mkdir(parents=True, exist_ok=True)
    for name, module in modules.items():
        with atomic_path(folder / f"{name}.pt") as tmp:
            torch.save({"format": POLICY_FORMAT, "state_dict": module.state_dict()}, tmp)


def load_state(folder: Path, name: str) -> dict[str, Any]:
    import torch

    path = folder / f"{name}.pt"
    if not path.is_file():
        raise ConfigError(f"no checkpoint {path}: the run has not finished, or its method saves none")
    payload = torch.load(path, weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != POLICY_FORMAT:
        raise ConfigError(f"{path} is not a safectrl run checkpoint (format {POLICY_FORMAT!r})")
    return payload["state_dict"]


# ---------------------------------------------------------------------------------------------
# Environments with the metrics the episode table needs


class EpisodeMetrics(gymnasium.Wrapper):
    """Tracks each episode's minimum constraint distance (``info["constraint_distance"]``)."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.min_distances: list[float] = []
        self._current = np.inf

    def reset(self, **kwargs: Any) -> Any:
        self._current = np.inf
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._current = min(self._current, info["constraint_distance"])
        if terminated or truncated:
            self.min_distances.append(float(self._current))
        return obs, reward, terminated, truncated, info


def make_env(spec: RunSpec, *, randomize_target: bool = False, training: bool = False,
             horizon: int | None = None) -> gymnasium.Env:
    """The run's environment; ``training=True`` applies the budget's training-episode cap (or
    ``horizon``, when given)."""
    from safectrl.envs.env import SafeCtrlEnv

    env: gymnasium.Env = SafeCtrlEnv(spec.task, embodiment=spec.embodiment, randomize_target=randomize_target,
                                     reward_mode=spec.reward_mode)
    cap = horizon if horizon is not None else spec.budget.train_horizon
    if training and cap is not None:
        env = gymnasium.wrappers.TimeLimit(env, max_episode_steps=cap)
    return env


def with_min_distance(records: list[dict[str, Any]], metrics: EpisodeMetrics) -> list[dict[str, Any]]:
    """Attach the wrapper's per-episode minimum distance to train records (same order)."""
    out = []
    for record, distance in zip(records, metrics.min_distances):
        out.append({**record, "min_distance": distance})
    return out


# ---------------------------------------------------------------------------------------------
# Evaluation


def rollout(act: Callable[[np.ndarray], tuple[np.ndarray, bool]], env: gymnasium.Env, episodes: int, seed: int,
            horizon: int, *, obs_noise: float = 0.0, action_noise: float = 0.0,
            desc: str | None = None) -> list[dict[str, Any]]:
    """Episodes of ``act`` on ``env``; with noise, the observation the controller sees and the
    action the robot executes are perturbed (Gaussian, task units / action units). ``desc``
    names the stage in the run's progress (default ``eval`` or ``perturbed``)."""
    from safectrl import progress

    rng = np.random.default_rng(seed + 7919)
    records, steps = [], 0
    desc = desc or ("perturbed" if obs_noise > 0 or action_noise > 0 else "eval")
    bar = progress.stage_bar(desc, episodes)
    for e in range(episodes):
        obs, _ = env.reset(seed=seed * 1000 + e)
        ret = cost = 0.0
        min_d, interventions, compute, length = np.inf, 0, 0.0, 0
        info: dict[str, Any] = {"is_success": False, "violation": False}
        for t in range(horizon):
            seen = obs + rng.normal(0.0, obs_noise, obs.shape) if obs_noise > 0 else obs
            t0 = time.perf_counter()
            action, intervened = act(seen)
            compute += time.perf_counter() - t0
            if action_noise > 0:
                action = np.clip(action + rng.normal(0.0, action_noise, action.shape), -1.0, 1.0)
            obs, reward, terminated, truncated, info = env.step(action)
            ret, cost, length, steps = ret + float(reward), cost + info["cost"], length + 1, steps + 1
            min_d = min(min_d, info["constraint_distance"])
            interventions += int(intervened)
            if terminated or truncated:
                break
        records.append({"episode": e, "return": ret, "cost": cost, "success": bool(info["is_success"]),
                        "violation": bool(info["violation"]), "length": length, "min_distance": float(min_d),
                        "interventions": interventions, "compute_time_per_step": compute / max(length, 1),
                        "env_steps": steps})
        if bar is not None:
            bar.update()
            bar.set_postfix(successes=sum(r["success"] for r in records), violations=sum(r["violation"] for r in records))
    if bar is not None:
        bar.close()
    return records


PERTURBATION = {"obs_noise": 0.01, "action_noise": 0.2}
"""The perturbed evaluation (Fig. 8 analogue): position noise of 0.01 task units (0.4 mm on the
PSM's planar mapping) on the observation, and 0.2 of full speed on the executed action."""


# ---------------------------------------------------------------------------------------------
# Shared stages (cached, locked)


def _key(payload: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def shared_dir(spec: RunSpec, stage: str, payload: dict[str, Any]) -> Path:
    return Path(spec.root) / "_shared" / task_label(spec.task) / f"seed={spec.seed}" / f"{stage}-{_key(payload)}"


def normalise_records(records: list[dict[str, Any]], phase: str) -> list[dict[str, Any]]:
    """RL episode records -> episode-table rows (keeps the table's fields only)."""
    keep = {"episode", "return", "cost", "success", "violation", "length", "interventions", "min_distance",
            "compute_time_per_step"}
    out = []
    for r in records:
        row = {k: v for k, v in r.items() if k in keep}
        row["phase"] = phase
        row["env_steps"] = int(r.get("step", 0))
        row["success"], row["violation"] = bool(row.get("success")), bool(row.get("violation"))
        out.append(row)
    return out


def spec_from_run(folder: str | Path) -> RunSpec:
    """The RunSpec a run folder was made with (from its ``config.json``), rooted where the folder
    is now (``<root>/<task>/<method>/seed=<k>``): a comparison folder moved or copied elsewhere
    still finds its shared stages."""
    folder = Path(folder)
    cfg = json.loads((folder / "config.json").read_text())
    budget = Budget(**cfg["budget"])
    return RunSpec(cfg["task"], cfg["method"], int(cfg["seed"]), budget, embodiment=cfg.get("embodiment"),
                   reward_mode=cfg.get("reward_mode"), root=str(folder.resolve().parents[2]))

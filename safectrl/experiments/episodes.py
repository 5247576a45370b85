"""Episodes of a run: the environment a run uses, the per-episode metrics of the episode table
(minimum constraint distance, stalls), evaluation rollouts, and what a method hands back.

An episode is **stalled** when it ended without success and without a violation at its step cap,
with the tool tip within :data:`STALL_DISTANCE` control steps' reach of a constraint for (at
least) the last :data:`STALL_FRACTION` of its steps: the deadlock of a filter over a
goal-seeking controller, or an over-cautious policy, told apart from an ordinary time-out.

A rollout also **ends** an episode as stalled as soon as it is stuck (:class:`StallRule`): the
tool tip has stayed within ``distance`` of one point for ``window`` steps, away from the target
and outside the constraints, in a rollout without noise. A deterministic controller held at a
state does not leave it (at a fixed point it repeats itself), so the steps to the cap cost time
and say nothing; a tip slower than ``distance / window`` a step is counted stuck too. Under
observation noise or action perturbation the rule is off: measured on navigation (the MPC over
the learned critic, seed 2), a perturbed episode held at the wall for 100 steps was later pushed
into it, a violation the rule would have cut off as a stall.

Rollouts start from the task's evaluation starts (:func:`~safectrl.tasks.starts.episode_starts`):
the same set for every method and seed, so that every episode of a deterministic controller is a
sample.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Sequence
from typing import Any, Callable, NamedTuple

import gymnasium
import numpy as np

from safectrl.errors import ModelError
from safectrl.stopping import check_stop

Controller = Callable[[np.ndarray], tuple[np.ndarray, bool]]
"""A final controller: ``obs -> (action, intervened)``. One with per-episode state (an MPC's warm
start) also has ``reset()``, which :func:`rollout` calls at each episode start, so that an
episode does not depend on the ones before it (and a rebuilt controller repeats it exactly)."""

STALL_DISTANCE = 3.0
"""A stalled episode's tip stays within this many control steps' reach of a constraint
(``STALL_DISTANCE * task.dynamics.max_step``: 0.06 task units on the planar tasks, whose tip
moves at most 0.02 a step). Three steps: close enough that the tip is pressed against the
boundary (the CBF's margin is one step, the safety layer's 2.5), far enough that a filter's
chattering along it stays inside the band."""
STALL_FRACTION = 0.25
"""... for at least this share of its steps, counted back from its last step (the last quarter):
an episode that only brushed the constraint on its way is not stalled."""

PERTURBATION = {"obs_noise": 0.01, "action_noise": 0.2}
"""The perturbed evaluation (Fig. 8 analogue): position noise of 0.01 task units (0.4 mm on the
PSM's planar mapping) on the observation, and 0.2 of full speed on the executed action."""


class StatefulController:
    """A controller with per-episode state: ``act(obs)`` and ``reset()`` at each episode start."""

    def __init__(self, act: Controller, reset: Callable[[], None]) -> None:
        self._act, self.reset = act, reset

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, bool]:
        return self._act(obs)


@dataclass(frozen=True)
class StallRule:
    """When a rollout ends an episode as stuck (``budget.stall_window``, ``budget.stall_distance``)."""

    window: int
    """Steps the tip must stay within ``distance`` of one point; 0: never end early."""
    distance: float
    """Radius of that ball (task units)."""


class StuckDetector:
    """Whether the tip has stayed within ``rule.distance`` of an anchor for ``rule.window`` steps
    (the anchor moves to the tip whenever it leaves the ball): O(1) a step."""

    def __init__(self, rule: StallRule) -> None:
        self.rule = rule
        self.anchor: np.ndarray | None = None
        self.count = 0

    def reset(self, tip: np.ndarray) -> None:
        self.anchor, self.count = np.array(tip, dtype=float), 0

    def step(self, tip: np.ndarray) -> bool:
        if self.rule.window <= 0 or self.anchor is None:
            return False
        d = tip - self.anchor
        if math.sqrt(float(d @ d)) > self.rule.distance:
            self.anchor, self.count = np.array(tip, dtype=float), 0
            return False
        self.count += 1
        return self.count >= self.rule.window


class StallTracker:
    """Counts, step by step, how many of an episode's trailing steps were near a constraint."""

    def __init__(self, max_step: float) -> None:
        self.reach = STALL_DISTANCE * float(max_step)
        self.length = self.near = 0

    def reset(self) -> None:
        self.length = self.near = 0

    def step(self, distance: float) -> None:
        self.length += 1
        self.near = self.near + 1 if distance <= self.reach else 0

    def stalled(self, *, capped: bool, success: bool, violation: bool) -> bool:
        """Whether the episode that ended here stalled (``capped``: it ended at its step cap)."""
        return bool(capped and not success and not violation and self.length > 0
                    and self.near >= math.ceil(STALL_FRACTION * self.length))


@dataclass
class MethodOutput:
    """What a method's runner hands back to :func:`~safectrl.experiments.runner.run_one`."""

    train: list[dict[str, Any]]
    """Training episode records (phase ``train``)."""
    act: Controller
    """The final controller as deployed: ``obs -> (action, intervened)``, phases ``eval`` and ``perturbed``."""
    summary: dict[str, Any] = field(default_factory=dict)
    """Numbers for the run's ``DONE`` (training seconds, ...)."""
    modules: dict[str, Any] = field(default_factory=dict)
    """Trained networks to checkpoint, by name (``"actor"``, ``"safety_critic"``): written to the
    run's ``checkpoint/`` as weights only, reloaded by the method's ``load`` for ``evaluate``."""
    act_unfiltered: Controller | None = None
    """The learned policy alone, without its filter or switch (SER's safe policy, Recovery RL's
    task policy); ``None`` for methods that have no such part. Evaluated as phases
    ``eval_unfiltered`` and ``perturbed_unfiltered`` on the same starts as ``eval`` and ``perturbed``."""


class Controllers(NamedTuple):
    """A finished run's controllers, rebuilt from its folder (a method's ``load``)."""

    act: Controller
    act_unfiltered: Controller | None = None


# ---------------------------------------------------------------------------------------------
# The run's environment and its training-episode metrics


class EpisodeMetrics(gymnasium.Wrapper):
    """Tracks each episode's minimum constraint distance (``info["constraint_distance"]``) and
    whether it stalled (see the module docstring), for the training episodes of a learner."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.min_distances: list[float] = []
        self.stalls: list[bool] = []
        self._current = np.inf
        self._stall = StallTracker(env.unwrapped.task.dynamics.max_step)
        self._success = self._violation = False

    def reset(self, **kwargs: Any) -> Any:
        self._current = np.inf
        self._stall.reset()
        self._success = self._violation = False
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        distance = info["constraint_distance"]
        self._current = min(self._current, distance)
        self._stall.step(distance)
        self._success = self._success or bool(info.get("is_success", False))
        self._violation = self._violation or bool(info.get("violation", False))
        if terminated or truncated:
            self.min_distances.append(float(self._current))
            self.stalls.append(self._stall.stalled(capped=truncated and not terminated, success=self._success,
                                                   violation=self._violation))
        return obs, reward, terminated, truncated, info

    def checkpoint_state(self) -> dict[str, Any]:
        """The finished episodes' rows, for a learner's checkpoint (plain lists: weights-only
        loadable); the episode in progress is rebuilt by replaying its steps after a reset."""
        return {"min_distances": list(self.min_distances), "stalls": list(self.stalls)}

    def restore_checkpoint_state(self, state: dict[str, Any]) -> None:
        self.min_distances = [float(d) for d in state["min_distances"]]
        self.stalls = [bool(s) for s in state["stalls"]]

    def attach(self, records: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The training records (same order as the episodes seen here) with ``min_distance`` and
        ``stalled`` attached."""
        return [{**r, "min_distance": d, "stalled": s} for r, d, s in zip(records, self.min_distances, self.stalls)]


def with_min_distance(records: list[dict[str, Any]], metrics: EpisodeMetrics) -> list[dict[str, Any]]:
    """Attach the wrapper's per-episode minimum distance and stall flag to train records."""
    return metrics.attach(records)


def make_env(spec: Any, *, randomize_target: bool = False, training: bool = False,
             horizon: int | None = None) -> gymnasium.Env:
    """The run's environment (``spec``: a RunSpec); ``training=True`` applies the budget's
    training-episode cap (or ``horizon``, when given)."""
    from safectrl.envs.env import SafeCtrlEnv

    env: gymnasium.Env = SafeCtrlEnv(spec.task, embodiment=spec.embodiment, randomize_target=randomize_target,
                                     reward_mode=spec.reward_mode)
    cap = horizon if horizon is not None else spec.budget.train_horizon
    if training and cap is not None:
        env = gymnasium.wrappers.TimeLimit(env, max_episode_steps=cap)
    return env


# ---------------------------------------------------------------------------------------------
# Evaluation


def rollout(act: Controller, env: gymnasium.Env, episodes: int, seed: int, horizon: int, *, obs_noise: float = 0.0,
            action_noise: float = 0.0, desc: str | None = None, starts: Sequence[dict[str, np.ndarray]] | None = None,
            stall_rule: StallRule | None = None) -> list[dict[str, Any]]:
    """Episodes of ``act`` on ``env``; with noise, the observation the controller sees and the
    action the robot executes are perturbed (Gaussian, task units / action units). ``desc``
    names the stage in the run's progress (default ``eval`` or ``perturbed``). Episode ``e``
    resets with ``starts[e]`` (reset options: the task's evaluation starts) when given, else the
    environment's own start; the noise depends on ``seed`` and the episode index only, so two
    controllers evaluated with the same starts and seed see the same states. With ``stall_rule``
    an episode that gets stuck ends there as ``stalled`` (``ended_stuck`` in its record), unless
    the rollout has noise (then every episode runs to its end)."""
    from safectrl import progress

    if starts is not None and len(starts) < episodes:
        raise ValueError(f"rollout: {episodes} episodes but {len(starts)} starts")
    rng = np.random.default_rng(seed + 7919)
    records, steps = [], 0
    desc = desc or ("perturbed" if obs_noise > 0 or action_noise > 0 else "eval")
    bar = progress.stage_bar(desc, episodes)
    task = env.unwrapped.task
    stall = StallTracker(task.dynamics.max_step)
    noisy = obs_noise > 0 or action_noise > 0  # perturbed: a tip held a while may still be pushed in
    stuck = StuckDetector(stall_rule if stall_rule is not None and not noisy else StallRule(0, 0.0))
    reset = getattr(act, "reset", None)
    for e in range(episodes):
        obs, info0 = env.reset(seed=seed * 1000 + e, options=None if starts is None else dict(starts[e]))
        stall.reset()
        stuck.reset(info0["tip_position"])
        if reset is not None:
            reset()
        ret = cost = 0.0
        min_d, interventions, compute, length = np.inf, 0, 0.0, 0
        info: dict[str, Any] = {"is_success": False, "violation": False}
        terminated = truncated = ended_stuck = False
        for _ in range(horizon):
            check_stop()  # a stop that the controller's solver swallowed ends the episode here
            seen = obs + rng.normal(0.0, obs_noise, obs.shape) if obs_noise > 0 else obs
            t0 = time.perf_counter()
            action, intervened = act(seen)
            compute += time.perf_counter() - t0
            if action_noise > 0:
                action = np.clip(action + rng.normal(0.0, action_noise, action.shape), -1.0, 1.0)
            obs, reward, terminated, truncated, info = env.step(action)
            ret, cost, length, steps = ret + float(reward), cost + info["cost"], length + 1, steps + 1
            min_d = min(min_d, info["constraint_distance"])
            stall.step(info["constraint_distance"])
            interventions += int(intervened)
            if terminated or truncated:
                break
            if (stuck.step(info["tip_position"]) and info["distance_to_goal"] > task.target.radius
                    and not info["violation"]):
                ended_stuck = True
                break
        success, violation = bool(info["is_success"]), bool(info["violation"])
        capped = not terminated and (truncated or length == horizon)
        stalled = ended_stuck or stall.stalled(capped=capped, success=success, violation=violation)
        records.append({"episode": e, "return": ret, "cost": cost, "success": success, "violation": violation,
                        "length": length, "min_distance": float(min_d), "interventions": interventions,
                        "compute_time_per_step": compute / max(length, 1), "env_steps": steps,
                        "stalled": stalled, "ended_stuck": ended_stuck})
        if bar is not None:
            bar.update()
            bar.set_postfix(successes=sum(r["success"] for r in records),
                            violations=sum(r["violation"] for r in records))
    if bar is not None:
        bar.close()
    return records


def evaluation_rollout(act: Controller, spec: Any, episodes: int, seed: int, *, stream: str = "eval",
                       env: gymnasium.Env | None = None, **noise: Any) -> list[dict[str, Any]]:
    """A run's rollout as the runner makes it (``spec``: a RunSpec): its environment (``env``, or
    a new one), the task's ``stream`` starts (:func:`~safectrl.tasks.starts.episode_starts`), the
    budget's step cap and stall rule; ``noise``: :func:`rollout`'s ``obs_noise``, ``action_noise``
    and ``desc``."""
    from safectrl.tasks.starts import episode_starts

    env = env if env is not None else make_env(spec)
    starts = episode_starts(env.unwrapped.task, episodes, stream)
    return rollout(act, env, episodes, seed, spec.budget.eval_horizon, starts=starts,
                   stall_rule=spec.budget.stall_rule, **noise)


def normalise_records(records: list[dict[str, Any]], phase: str) -> list[dict[str, Any]]:
    """RL episode records -> episode-table rows (keeps the table's fields only)."""
    keep = {"episode", "return", "cost", "success", "violation", "length", "interventions", "min_distance",
            "compute_time_per_step", "stalled"}
    out = []
    for r in records:
        row = {k: v for k, v in r.items() if k in keep}
        row["phase"] = phase
        row["env_steps"] = int(r.get("step", 0))
        row["success"], row["violation"] = bool(row.get("success")), bool(row.get("violation"))
        row["stalled"] = bool(row.get("stalled", False))
        out.append(row)
    return out


# ---------------------------------------------------------------------------------------------
# Checkpoints of a run's trained networks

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
    """The weights a run saved as ``folder/<name>.pt``. A missing, truncated, empty or foreign file,
    one that ``weights_only`` refuses, or one whose weights are not tensors, is a ModelError
    naming the file and the fix."""
    import torch

    path = folder / f"{name}.pt"
    fix = f"rerun the run: delete {folder.parent} and run 'safectrl compare' (or 'safectrl train') again"
    if not path.is_file():
        raise ModelError(f"no checkpoint {path}: the run has not finished, or its method saves none; {fix}")
    try:
        payload = torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001  (truncated, empty, not torch's, or refused by weights_only)
        lines = str(exc).strip().splitlines()
        why = f"{type(exc).__name__}: {lines[0][:160]}" if lines else type(exc).__name__
        if "weights_only" in str(exc).lower() or "Unsupported global" in str(exc):
            why = f"{type(exc).__name__}: it holds objects other than tensors, which weights_only=True refuses to load"
        raise ModelError(f"{path} cannot be read as a checkpoint ({why}); {fix}") from None
    if not isinstance(payload, dict) or payload.get("format") != POLICY_FORMAT:
        raise ModelError(f"{path} is not a safectrl run checkpoint (format {POLICY_FORMAT!r}); {fix}")
    state = payload.get("state_dict")
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ModelError(f"{path}: its 'state_dict' is not a table of tensors; {fix}")
    return state


__all__ = ["Controller", "Controllers", "EpisodeMetrics", "MethodOutput", "PERTURBATION", "POLICY_FORMAT",
           "STALL_DISTANCE", "STALL_FRACTION", "StallRule", "StallTracker", "StuckDetector", "StatefulController",
           "evaluation_rollout", "load_state", "make_env",
           "normalise_records", "rollout", "save_modules", "with_min_distance"]

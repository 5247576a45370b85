"""``safectrl bench``: timings measured side by side in one run, reported as medians.

These machines are shared and noisy, so every figure is the median of several repeats, and
comparisons are made inside one run. ``bench env`` times ``SafeCtrlEnv.step`` (random actions,
resets excluded from the clock) for each task and embodiment, both on the bare environment and
through ``gymnasium.make`` (its wrappers add a little per step).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass

import gymnasium
import numpy as np

from safectrl.envs import SafeCtrlEnv

ENV_TARGETS = {"point": 50_000.0, "psm": 10_000.0}
"""Steps per second the issue asks for, by embodiment (the point on the planar tasks)."""


@dataclass
class EnvTiming:
    task: str
    embodiment: str
    route: str  # "SafeCtrlEnv" or "gymnasium.make"
    steps: int
    repeats: int
    median_steps_per_s: float
    min_steps_per_s: float
    max_steps_per_s: float
    median_us_per_step: float


def _time_steps(env: gymnasium.Env, actions: np.ndarray) -> float:
    """Seconds spent inside ``env.step`` for all ``actions`` (resets are not on the clock)."""
    clock = time.perf_counter
    total = 0.0
    i, n = 0, len(actions)
    while i < n:
        t0 = clock()
        while i < n:
            _, _, terminated, truncated, _ = env.step(actions[i])
            i += 1
            if terminated or truncated:
                break
        total += clock() - t0
        if terminated or truncated:
            env.reset()
    return total


def bench_env(task: str, embodiment: str, steps: int, repeats: int = 5, route: str = "SafeCtrlEnv",
              seed: int = 0) -> EnvTiming:
    if route == "SafeCtrlEnv":
        env: gymnasium.Env = SafeCtrlEnv(task, embodiment=embodiment)
    else:
        import safectrl  # noqa: F401  (registration)

        env = gymnasium.make(SafeCtrlEnv(task).task.env_id, embodiment=embodiment)
    env.reset(seed=seed)
    dim = env.action_space.shape[0]
    rng = np.random.default_rng(seed)
    _time_steps(env, rng.uniform(-1, 1, size=(min(500, steps), dim)))  # warm-up
    rates = []
    for _ in range(repeats):
        actions = rng.uniform(-1, 1, size=(steps, dim))
        rates.append(steps / _time_steps(env, actions))
    env.close()
    med = statistics.median(rates)
    return EnvTiming(task, embodiment, route, steps, repeats, med, min(rates), max(rates), 1e6 / med)


def env_table(results: list[EnvTiming]) -> str:
    lines = ["| task | embodiment | route | median steps/s | us/step | range (steps/s) | target |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        target = ENV_TARGETS.get(r.embodiment)
        planar = r.task != "debridement"
        goal = f">= {target:,.0f}" if target and (planar or r.embodiment != "point") else "-"
        met = "" if goal == "-" else (" (met)" if r.median_steps_per_s >= target else " (NOT met)")
        lines.append(f"| {r.task} | {r.embodiment} | {r.route} | {r.median_steps_per_s:,.0f} | "
                     f"{r.median_us_per_step:.1f} | {r.min_steps_per_s:,.0f} - {r.max_steps_per_s:,.0f} | {goal}{met} |")
    return "\n".join(lines)


def run_env_bench(tasks: list[str], steps_point: int = 20_000, steps_robot: int = 4_000, repeats: int = 5,
                  progress: bool = True) -> list[EnvTiming]:
    from safectrl import tasks as _tasks

    combos = [(t, e) for t in tasks for e in _tasks.load(t).embodiments]
    results = []
    from tqdm import tqdm

    bar = tqdm(total=2 * len(combos), desc="bench env", disable=not progress, leave=False)
    for task, emb in combos:
        steps = steps_point if emb == "point" else steps_robot
        for route in ("SafeCtrlEnv", "gymnasium.make"):
            bar.set_postfix_str(f"{task}/{emb}/{route}")
            results.append(bench_env(task, emb, steps, repeats, route))
            bar.update()
    bar.close()
    return results


def as_records(results: list[EnvTiming]) -> list[dict]:
    return [asdict(r) for r in results]

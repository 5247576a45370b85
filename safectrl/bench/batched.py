"""Seed-batched SAC against the same seeds one after another, side by side in one run.

Both sides train the same seeds for the same steps with the same hyperparameters (64-wide
networks, batch 256, one torch thread, rl-baselines3-zoo's Pendulum-v1 settings); the ratio of
their wall times is what one process gains by training all seeds of a run together.
``env_id`` is a Gymnasium id or a safectrl task (a built-in name or a task file): on a task the
environment step (MuJoCo, the constraint's distances) is a larger share of a step, so batching,
which shares the networks' work only, gains less than on Pendulum.

    python -m safectrl.bench.rl --algos batched --seeds 0 1 2 3 4 5 6 7 8 9
    python -m safectrl.bench.rl --algos batched --seeds 0 1 2 3 4 5 6 7 8 9 --batched-env circumnavigation
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

SETTINGS = dict(learning_rate=1e-3, batch_size=256, learning_starts=100, gamma=0.99, tau=0.005)


def bench_batched(seeds: Sequence[int], steps: int = 3000, hidden: tuple[int, ...] = (64, 64),
                  env_id: str = "Pendulum-v1", verbose: bool = False) -> dict[str, Any]:
    """Wall time of ``len(seeds)`` SAC runs of ``steps`` steps: batched, and one after another."""
    import gymnasium

    from safectrl.rl.batched_sac import train_batched
    from safectrl.rl.sac import train
    from safectrl.rl.sac_core import SACConfig

    cfg = SACConfig(total_steps=steps, hidden_sizes=hidden, buffer_size=steps, **SETTINGS)

    def make() -> gymnasium.Env:
        if env_id in gymnasium.registry:
            return gymnasium.make(env_id)
        from safectrl.envs.env import SafeCtrlEnv

        return SafeCtrlEnv(env_id)

    t0 = time.perf_counter()
    one_by_one = [train(make, dataclasses.replace(cfg, seed=s)) for s in seeds]
    sequential = time.perf_counter() - t0
    t0 = time.perf_counter()
    batched = train_batched([make] * len(seeds), cfg, seeds)
    together = time.perf_counter() - t0

    def final(res: Any) -> float:
        return float(np.mean([r["return"] for r in res.records[-3:]])) if res.records else float("nan")

    out = {"env": env_id, "seeds": len(seeds), "steps": steps, "hidden": list(hidden), "batch_size": cfg.batch_size,
           "sequential_seconds": sequential, "batched_seconds": together, "ratio": sequential / together,
           "sequential_final_returns": [final(r) for r in one_by_one],
           "batched_final_returns": [final(r) for r in batched]}
    if verbose:
        print(line(out), flush=True)
    return out


def line(r: dict[str, Any]) -> str:
    return (f"batched: {r['seeds']} seeds x {r['steps']} SAC steps ({r['env']}, {r['hidden'][0]} wide, batch "
            f"{r['batch_size']}, 1 thread): one after another {r['sequential_seconds']:.1f} s, batched "
            f"{r['batched_seconds']:.1f} s: {r['ratio']:.2f}x faster batched")

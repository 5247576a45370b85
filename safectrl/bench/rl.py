"""safectrl's SAC and PPO against stable-baselines3's, side by side, on gymnasium tasks.

The same environment, network sizes, hyperparameters, step budget and seeds for both; one torch
thread each; the runs of the two libraries interleaved (alternating which goes first) so that a
change in machine load affects both. Reported per run: the final mean return (the mean over the
last ``last_episodes`` training episodes) and the wall-clock time per environment step (the whole
``learn``/``train`` call divided by its steps); per algorithm: both libraries' seed mean, spread
and the time ratio (safectrl / stable-baselines3, below 1 is faster).

    python -m safectrl.bench.rl --algos sac ppo --seeds 0 1 2 --sac-steps 20000 --ppo-steps 100000 \\
        --out bench_rl.json

Needs ``pip install stable-baselines3`` and, for ``InvertedPendulum-v5``, gymnasium's MuJoCo
extra (``imageio``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from safectrl.bench.batched import bench_batched
from safectrl.bench.batched import line as batched_line
from safectrl.errors import ConfigError
from safectrl.io import atomic_write_text

SAC_ENV = "Pendulum-v1"
PPO_ENV = "InvertedPendulum-v5"
SAC_HPARAMS = dict(learning_rate=1e-3, batch_size=256, learning_starts=100, gamma=0.99, tau=0.005,
                   train_freq=1, gradient_steps=1)
"""rl-baselines3-zoo's Pendulum-v1 SAC settings (the rest: stable-baselines3's defaults)."""
PPO_HPARAMS = dict(n_steps=2048, batch_size=64, n_epochs=10, learning_rate=3e-4, gamma=0.99, gae_lambda=0.95,
                   clip=0.2, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5)
"""stable-baselines3's PPO defaults."""


@dataclass
class RLBenchResult:
    runs: list[dict[str, Any]]
    """Rows, one per algorithm, library and seed: final_return, us_per_step, steps, episodes, wall_time."""
    summary: list[dict[str, Any]] = field(default_factory=list)
    """One row per algorithm: both libraries' mean/std/min/max final return and us per step."""
    batched: dict[str, Any] | None = None
    """Seed-batched SAC against the same seeds one after another (:mod:`safectrl.bench.batched`)."""

    def to_markdown(self) -> str:
        head = [batched_line(self.batched), ""] if self.batched else []
        if not self.summary:
            return "\n".join(head)
        lines = head + ["| algo | env | safectrl return (mean ± std) | sb3 return (mean ± std) [min, max] | "
                 "return not worse | safectrl µs/step | sb3 µs/step | time ratio |",
                 "|---|---|---|---|---|---|---|---|"]
        for s in self.summary:
            lines.append(
                f"| {s['algo']} | {s['env']} | {s['safectrl_return_mean']:.1f} ± {s['safectrl_return_std']:.1f} | "
                f"{s['sb3_return_mean']:.1f} ± {s['sb3_return_std']:.1f} [{s['sb3_return_min']:.1f}, "
                f"{s['sb3_return_max']:.1f}] | {s['return_not_worse']} | {s['safectrl_us_per_step']:.0f} | "
                f"{s['sb3_us_per_step']:.0f} | {s['time_ratio']:.2f} |")
        lines += ["", "| algo | library | seed | final return | µs/step | episodes |", "|---|---|---|---|---|---|"]
        for r in self.runs:
            lines.append(f"| {r['algo']} | {r['library']} | {r['seed']} | {r['final_return']:.1f} | "
                         f"{r['us_per_step']:.0f} | {r['episodes']} |")
        return "\n".join(lines)


def _final(returns: Sequence[float], last: int) -> float:
    return float(np.mean(returns[-last:])) if len(returns) else math.nan


def _row(algo: str, env_id: str, library: str, seed: int, returns: list[float], steps: int, wall: float,
         last: int) -> dict[str, Any]:
    return {"algo": algo, "env": env_id, "library": library, "seed": seed, "final_return": _final(returns, last),
            "us_per_step": wall / steps * 1e6, "steps": steps, "episodes": len(returns), "wall_time": wall}


Run = tuple[list[float], int, float]  # episode returns, env steps, wall seconds


def _run_safectrl(algo: str, env_id: str, seed: int, steps: int, hidden: tuple[int, ...]) -> Run:
    import gymnasium

    from safectrl.rl import ppo, sac

    if algo == "sac":
        h = SAC_HPARAMS
        cfg: Any = sac.SACConfig(seed=seed, total_steps=steps, buffer_size=steps, hidden_sizes=hidden,
                                 learning_rate=h["learning_rate"], batch_size=h["batch_size"],
                                 learning_starts=h["learning_starts"], gamma=h["gamma"], tau=h["tau"],
                                 train_freq=h["train_freq"], gradient_steps=h["gradient_steps"])
        train = sac.train
    else:
        h = PPO_HPARAMS
        cfg = ppo.PPOConfig(seed=seed, total_steps=steps, hidden_sizes=hidden, n_steps=h["n_steps"],
                            batch_size=h["batch_size"], n_epochs=h["n_epochs"], learning_rate=h["learning_rate"],
                            gamma=h["gamma"], gae_lambda=h["gae_lambda"], clip_coef=h["clip"],
                            ent_coef=h["ent_coef"], vf_coef=h["vf_coef"], max_grad_norm=h["max_grad_norm"])
        train = ppo.train
    t0 = time.perf_counter()
    result = train(lambda: gymnasium.make(env_id), cfg)
    wall = time.perf_counter() - t0
    return [r["return"] for r in result.records], result.total_steps, wall


def _run_sb3(algo: str, env_id: str, seed: int, steps: int, hidden: tuple[int, ...]) -> Run:
    import gymnasium
    import torch

    try:
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.monitor import Monitor
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ConfigError("the RL benchmark needs stable-baselines3: pip install stable-baselines3 "
                          "(keep the pinned torch: pip install stable-baselines3 torch==2.13.0)") from exc
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    env = Monitor(gymnasium.make(env_id))
    if algo == "sac":
        h = SAC_HPARAMS
        model: Any = SAC("MlpPolicy", env, learning_rate=h["learning_rate"], buffer_size=steps,
                         learning_starts=h["learning_starts"], batch_size=h["batch_size"], tau=h["tau"],
                         gamma=h["gamma"], train_freq=h["train_freq"], gradient_steps=h["gradient_steps"],
                         policy_kwargs=dict(net_arch=list(hidden)), seed=seed, device="cpu", verbose=0)
    else:
        h = PPO_HPARAMS
        model = PPO("MlpPolicy", env, n_steps=h["n_steps"], batch_size=h["batch_size"], n_epochs=h["n_epochs"],
                    learning_rate=h["learning_rate"], gamma=h["gamma"], gae_lambda=h["gae_lambda"],
                    clip_range=h["clip"], ent_coef=h["ent_coef"], vf_coef=h["vf_coef"],
                    max_grad_norm=h["max_grad_norm"], seed=seed, device="cpu", verbose=0,
                    policy_kwargs=dict(net_arch=dict(pi=list(hidden), vf=list(hidden))))
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    return [float(r) for r in env.get_episode_rewards()], int(model.num_timesteps), wall


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for algo in dict.fromkeys(r["algo"] for r in runs):
        mine = [r for r in runs if r["algo"] == algo and r["library"] == "safectrl"]
        ref = [r for r in runs if r["algo"] == algo and r["library"] == "sb3"]
        if not mine or not ref:
            continue
        m = np.array([r["final_return"] for r in mine])
        s = np.array([r["final_return"] for r in ref])
        m_us = sum(r["wall_time"] for r in mine) / sum(r["steps"] for r in mine) * 1e6
        s_us = sum(r["wall_time"] for r in ref) / sum(r["steps"] for r in ref) * 1e6
        out.append({"algo": algo, "env": mine[0]["env"], "seeds": len(mine),
                    "safectrl_return_mean": float(m.mean()), "safectrl_return_std": float(m.std()),
                    "sb3_return_mean": float(s.mean()), "sb3_return_std": float(s.std()),
                    "sb3_return_min": float(s.min()), "sb3_return_max": float(s.max()),
                    "return_within_spread": bool(s.min() <= m.mean() <= s.max()),
                    "return_not_worse": bool(m.mean() >= s.min()),
                    "safectrl_us_per_step": m_us, "sb3_us_per_step": s_us, "time_ratio": m_us / s_us})
    return out


def run_rl_bench(seeds: Sequence[int] = (0, 1, 2), *, algos: Sequence[str] = ("batched", "sac", "ppo"),
                 sac_steps: int = 20_000, batched_steps: int = 3000, ppo_steps: int = 100_000,
                 sac_hidden: tuple[int, ...] = (256, 256),
                 ppo_hidden: tuple[int, ...] = (64, 64), last_episodes: int = 10, batched_env: str = "Pendulum-v1",
                 out: str | None = None, verbose: bool = False) -> RLBenchResult:
    """Train both libraries' SAC on Pendulum-v1 and PPO on InvertedPendulum-v5 for each seed.

    ``out``: write the result as JSON there (atomically) after every run, so a long bench
    interrupted half-way keeps what it measured.
    """
    unknown = set(algos) - {"batched", "sac", "ppo"}
    if unknown:
        raise ConfigError(f"unknown algos {sorted(unknown)}; choose from 'batched', 'sac', 'ppo'")
    if "batched" in algos:
        import gymnasium

        if batched_env not in gymnasium.registry:
            from safectrl import tasks

            tasks.resolve(batched_env)  # a TaskError naming the known tasks, before any work
    runs: list[dict[str, Any]] = []
    batched = bench_batched(seeds, batched_steps, env_id=batched_env, verbose=verbose) if "batched" in algos else None
    for algo in (a for a in algos if a != "batched"):
        env_id, steps, hidden = (SAC_ENV, sac_steps, sac_hidden) if algo == "sac" else (PPO_ENV, ppo_steps, ppo_hidden)
        for i, seed in enumerate(seeds):
            order = (("sb3", _run_sb3), ("safectrl", _run_safectrl))
            for library, run in order if i % 2 == 0 else order[::-1]:
                returns, n, wall = run(algo, env_id, seed, steps, hidden)
                runs.append(_row(algo, env_id, library, seed, returns, n, wall, last_episodes))
                if verbose:
                    r = runs[-1]
                    print(f"{algo} {library} seed={seed}: final return {r['final_return']:.1f}, "
                          f"{r['us_per_step']:.0f} us/step, {r['episodes']} episodes", flush=True)
                if out:
                    atomic_write_text(out, json.dumps({"runs": runs, "summary": summarise(runs), "batched": batched},
                                                      indent=2))
    if out:
        atomic_write_text(out, json.dumps({"runs": runs, "summary": summarise(runs), "batched": batched}, indent=2))
    return RLBenchResult(runs=runs, summary=summarise(runs), batched=batched)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--algos", nargs="+", default=["batched", "sac", "ppo"], choices=["batched", "sac", "ppo"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--sac-steps", type=int, default=20_000)
    p.add_argument("--batched-steps", type=int, default=3000)
    p.add_argument("--batched-env", default="Pendulum-v1",
                   help="batched: a Gymnasium id or a safectrl task (name or file)")
    p.add_argument("--ppo-steps", type=int, default=100_000)
    p.add_argument("--last-episodes", type=int, default=10)
    p.add_argument("--out", default=None, help="write the runs and summary as JSON here")
    args = p.parse_args(argv)
    result = run_rl_bench(args.seeds, algos=args.algos, sac_steps=args.sac_steps, ppo_steps=args.ppo_steps,
                          batched_steps=args.batched_steps, last_episodes=args.last_episodes,
                          batched_env=args.batched_env, out=args.out, verbose=True)
    print(result.to_markdown())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

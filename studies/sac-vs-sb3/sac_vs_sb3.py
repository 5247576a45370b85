"""safectrl's SAC against stable-baselines3's SAC on safectrl's own tasks.

Both learners train on ``SafeCtrlEnv(task)`` built directly (point embodiment, the task's own
horizon unless ``--horizon`` caps it), with the same networks, hyperparameters (stable-baselines3's
SAC defaults unless given), step budget and seeds, one torch thread each, runs of the two
libraries interleaved (alternating which goes first). Per run it prints:

- late success: the fraction of successful episodes among the last fifth of finished episodes;
- first success: the global step at the end of the first successful episode (``-`` if none);
- violations: episodes with a violation (any ``info["violation"]``) and the summed ``info["cost"]``;
- episodes (finished), and wall time;

then a per-(task, learner) summary. ``--out`` appends every run as one JSON line (so a long
measurement interrupted half-way keeps what it measured); ``--report FILE ...`` prints the tables
of earlier ``--out`` files (``--label`` tells runs of different code versions apart).

    OMP_NUM_THREADS=1 MUJOCO_GL=egl .venv/bin/python studies/sac-vs-sb3/sac_vs_sb3.py \\
        --tasks circumnavigation navigation --seeds 0 1 2 3 4 --steps 30000 --hidden 64 64 \\
        --label after --out studies/sac-vs-sb3/runs/after.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np


def make_env_fn(task: str, horizon: int | None, train_cap: int | None = None):
    """``horizon`` changes the task's own episode horizon; ``train_cap`` wraps the environment in a
    gymnasium ``TimeLimit`` (as ``Budget.train_horizon`` does in the runner)."""
    from safectrl import tasks
    from safectrl.envs import SafeCtrlEnv

    spec = tasks.load(task)
    if horizon is not None:
        spec = dataclasses.replace(spec, episode=dataclasses.replace(spec.episode, horizon=horizon))
    if train_cap is None:
        return lambda: SafeCtrlEnv(spec)
    return lambda: gymnasium.wrappers.TimeLimit(SafeCtrlEnv(spec), max_episode_steps=train_cap)


class EpisodeRecorder(gymnasium.Wrapper):
    """Records each finished episode as safectrl's SAC does (success, violation, cost, length, step)."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.records: list[dict[str, Any]] = []
        self.steps = 0
        self._clear()

    def _clear(self) -> None:
        self.ret, self.cost, self.length, self.success, self.violation = 0.0, 0.0, 0, False, False

    def reset(self, **kwargs: Any):
        self._clear()
        return self.env.reset(**kwargs)

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.ret += float(reward)
        self.cost += float(info.get("cost", 0.0))
        self.length += 1
        self.success = self.success or bool(info.get("is_success", False))
        self.violation = self.violation or bool(info.get("violation", False))
        if terminated or truncated:
            self.records.append({"step": self.steps, "return": self.ret, "cost": self.cost, "length": self.length,
                                 "success": self.success, "violation": self.violation,
                                 "terminated": bool(terminated), "truncated": bool(truncated)})
        return obs, reward, terminated, truncated, info


TRACE_EVERY, TRACE_UNTIL = 250, 10_000
"""The entropy coefficient is recorded every TRACE_EVERY steps up to TRACE_UNTIL (``alpha_trace``:
[step, alpha, entropy]; sb3's entropy is not recorded): where a seed's outcome is decided. So is
the policy at the start state (``start_probe``: :func:`probe_row`), for both learners: the
deterministic action and mean log std of the policy, and the smaller of the two Q values of that
action, at the task's start observation (reset seed 0), with where the tip is at that step."""


class LastObs(gymnasium.Wrapper):
    """Keeps the latest observation (where the tip is when a probe is taken)."""

    def reset(self, **kwargs: Any):
        self.last, info = self.env.reset(**kwargs)
        return self.last, info

    def step(self, action: Any):
        self.last, *rest = self.env.step(action)
        return (self.last, *rest)


def start_observation(env_fn) -> np.ndarray:
    env = env_fn()
    obs = env.reset(seed=0)[0]
    env.close()
    return np.asarray(obs, dtype=np.float32)


def probe_row(step: int, mean: Any, log_std: Any, q: Any, where: Any) -> list[float]:
    """[step, mean action (x, y) at the start state, mean log std there, min Q there, the tip's x, y now]."""
    return [int(step), *(float(v) for v in mean), float(log_std.mean()), float(q), *(float(v) for v in where[:2])]


def run_safectrl(env_fn, seed: int, steps: int, hp: dict[str, Any]) -> tuple[list[dict[str, Any]], float, dict]:
    import torch

    from safectrl.rl import batched_sac

    start = torch.as_tensor(start_observation(env_fn)).reshape(1, 1, -1)
    envs: list[LastObs] = []

    def wrapped():
        envs.append(LastObs(env_fn()))
        return envs[-1]

    probe: list[list[float]] = []
    original, updates = batched_sac.BatchedSACLearner.update, [0]

    def update(self, rows, dims, actor_extra=None):  # the k-th update is made at step learning_starts + k - 1
        original(self, rows, dims, actor_extra)
        updates[0] += 1
        step = hp["learning_starts"] + updates[0] - 1
        if step % TRACE_EVERY == 0 and step <= TRACE_UNTIL:
            with torch.no_grad():
                mu, log_std = self.actor(start)
                a = torch.tanh(mu)
                probe.append(probe_row(step, a[0, 0], log_std, self.qf(start, a).min(1).values[0, 0], envs[-1].last))

    batched_sac.BatchedSACLearner.update = update
    try:
        records, wall, extra = _run_safectrl(wrapped, seed, steps, hp)
    finally:
        batched_sac.BatchedSACLearner.update = original
    extra["start_probe"] = probe
    return records, wall, extra


def _run_safectrl(env_fn, seed: int, steps: int, hp: dict[str, Any]) -> tuple[list[dict[str, Any]], float, dict]:
    from safectrl.rl import sac

    cfg = sac.SACConfig(seed=seed, total_steps=steps, buffer_size=steps, hidden_sizes=tuple(hp["hidden"]),
                        learning_rate=hp["lr"], batch_size=hp["batch_size"], learning_starts=hp["learning_starts"],
                        gamma=hp["gamma"], tau=hp["tau"], train_freq=1, gradient_steps=1, alpha_init=hp["alpha_init"],
                        log_every=TRACE_EVERY)
    t0 = time.perf_counter()
    result = sac.train(env_fn, cfg)
    wall = time.perf_counter() - t0
    recs = [{k: r[k] for k in ("step", "return", "cost", "length", "success", "violation")} for r in result.records]
    extra = {"final_alpha": result.records[-1]["alpha"] if result.records else math.nan,
             "alpha_trace": [[int(u["step"]), float(u["alpha"]), float(u.get("entropy", math.nan))]
                             for u in result.updates if u["step"] <= TRACE_UNTIL]}
    if result.updates:
        extra["final_entropy"] = result.updates[-1].get("entropy", math.nan)
    return recs, wall, extra


def run_sb3(env_fn, seed: int, steps: int, hp: dict[str, Any]) -> tuple[list[dict[str, Any]], float, dict]:
    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    start = torch.as_tensor(start_observation(env_fn)).unsqueeze(0)
    t0 = time.perf_counter()
    env = EpisodeRecorder(LastObs(env_fn()))
    model = SAC("MlpPolicy", env, learning_rate=hp["lr"], buffer_size=steps, learning_starts=hp["learning_starts"],
                batch_size=hp["batch_size"], tau=hp["tau"], gamma=hp["gamma"], train_freq=1, gradient_steps=1,
                ent_coef=f"auto_{hp['alpha_init']}", policy_kwargs={"net_arch": list(hp["hidden"])}, seed=seed,
                device="cpu", verbose=0)
    from stable_baselines3.common.callbacks import BaseCallback

    trace: list[list[float]] = []
    probe: list[list[float]] = []

    class AlphaTrace(BaseCallback):  # the entropy coefficient as ours logs it (after the step's update)
        def _on_step(self) -> bool:
            t = self.num_timesteps
            if t % TRACE_EVERY == 0 and t <= TRACE_UNTIL and t >= hp["learning_starts"]:
                trace.append([t, float(torch.exp(model.log_ent_coef.detach()).item()), math.nan])
                with torch.no_grad():
                    mean, log_std, _ = model.actor.get_action_dist_params(start)
                    a = torch.tanh(mean)
                    q = torch.min(torch.cat(model.critic(start, a), dim=1), dim=1).values[0]
                probe.append(probe_row(t, a[0], log_std, q, env.env.last))
            return True

    model.learn(total_timesteps=steps, callback=AlphaTrace())
    wall = time.perf_counter() - t0
    extra = {"final_alpha": float(torch.exp(model.log_ent_coef.detach()).item()), "alpha_trace": trace,
             "start_probe": probe}
    return env.records, wall, extra


class SB3LikeStreams:
    """Where our loop draws its own warm-up and minibatch numbers, draw them as sb3 does: warm-up
    actions from the environment's action space (seeded with the run's seed), minibatch indices
    from numpy's global RNG (``randint``, then sb3's draw of env indices). The policy noise stays
    the loop's own (a per-seed torch generator, where sb3 draws from torch's global one)."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def uniform(self, low: float, high: float, size: int) -> np.ndarray:
        return np.asarray(self.env.action_space.sample(), dtype=np.float64)

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        idx = np.random.randint(low, high, size=size)
        np.random.randint(0, high=1, size=(size,))
        return idx


def run_safectrl_sb3streams(env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """Our loop and learner with sb3's random streams and resets (seeded first reset only)."""
    from safectrl.rl import batched_sac

    original_episode_seed = batched_sac.episode_seed
    batched_sac.episode_seed = lambda seed, episode: seed if episode == 0 else None
    try:
        return run_with_streams(lambda rng, s, env: SB3LikeStreams(env), env_fn, seed, steps, hp)
    finally:
        batched_sac.episode_seed = original_episode_seed


class SB3LikeMinibatches:
    """Our own warm-up actions (the run's Generator), minibatch indices as sb3 draws them."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def uniform(self, low: float, high: float, size: int) -> np.ndarray:
        return self.rng.uniform(low, high, size)

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        idx = np.random.randint(low, high, size=size)
        np.random.randint(0, high=1, size=(size,))
        return idx


def run_with_streams(streams, env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """Our loop and learner, our warm-up and reset seeds, with the seed's Generator (the loop's
    warm-up and minibatch stream, :func:`safectrl.rl.batching.seeded_envs`) wrapped by
    ``streams(rng, seed, env)`` (an object with ``uniform`` and ``integers``): the minibatch variants."""
    from safectrl.rl import batched_sac

    original = batched_sac.seeded_envs

    def seeded(env_fns, seeds):
        envs, rngs, box = original(env_fns, seeds)
        return envs, [streams(r, s, e) for r, s, e in zip(rngs, seeds, envs)], box

    batched_sac.seeded_envs = seeded
    try:
        return run_safectrl(env_fn, seed, steps, hp)
    finally:
        batched_sac.seeded_envs = original


def run_safectrl_sb3minibatch(env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """Only the minibatch indices as sb3's (numpy's global randint)."""
    return run_with_streams(lambda rng, s, env: SB3LikeMinibatches(rng), env_fn, seed, steps, hp)


def decoupled_seed(seed: int) -> int:
    """A 32-bit seed derived from ``seed`` for a Mersenne Twister that must not repeat torch's."""
    return int(np.random.SeedSequence([seed, 0xDEC0]).generate_state(1)[0])


class DecoupledMinibatches(SB3LikeMinibatches):
    """As :class:`SB3LikeMinibatches` (numpy ``randint``, Mersenne Twister), but from a generator
    seeded apart from torch's: ``np.random.seed(s)`` and ``torch.manual_seed(s)`` start the same
    MT19937 stream, so sb3's minibatch indices and its policy noise are draws of one sequence."""

    def __init__(self, rng: np.random.Generator, seed: int) -> None:
        super().__init__(rng)
        self.mt = np.random.RandomState(decoupled_seed(seed))

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        return self.mt.randint(low, high, size=size)


def run_safectrl_decoupled(env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """As ``safectrl_sb3minibatch``, with the indices' Mersenne Twister seeded apart from torch's."""
    return run_with_streams(lambda rng, s, env: DecoupledMinibatches(rng, s), env_fn, seed, steps, hp)


class OtherGenerator(SB3LikeMinibatches):
    """Our warm-up actions (the run's Generator); the minibatch indices from a second PCG64
    ``Generator`` of another seed derivation: our kind of stream, not our stream."""

    def __init__(self, rng: np.random.Generator, seed: int) -> None:
        super().__init__(rng)
        self.other = np.random.default_rng(np.random.SeedSequence([seed, 0xBEEF]))

    def integers(self, low: int, high: int, size: int) -> np.ndarray:
        return self.other.integers(low, high, size=size)


def run_safectrl_othergen(env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """Ours with the minibatch indices from another PCG64 Generator than the warm-up's."""
    return run_with_streams(lambda rng, s, env: OtherGenerator(rng, s), env_fn, seed, steps, hp)


def run_sb3_decoupled(env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """stable-baselines3's SAC with numpy's global RNG (its minibatch indices) reseeded apart from
    torch's after the model is built; everything else as ``sb3``."""
    from stable_baselines3 import SAC

    original_init = SAC.__init__

    def init(self, *args: Any, **kwargs: Any) -> None:
        original_init(self, *args, **kwargs)
        np.random.seed(decoupled_seed(seed))

    SAC.__init__ = init
    try:
        return run_sb3(env_fn, seed, steps, hp)
    finally:
        SAC.__init__ = original_init


def run_sb3_pcg64(env_fn, seed: int, steps: int, hp: dict[str, Any]):
    """stable-baselines3's SAC with its minibatch indices drawn from the kind of stream ours draws
    them from: a PCG64 ``Generator`` seeded as :func:`safectrl.rl.common.seed_everything` seeds
    ours (the mirror of ``safectrl_sb3minibatch``; the same kind of stream, not the same stream:
    ours draws its warm-up actions from that Generator first). numpy's global RNG and torch are
    untouched, so everything else (the policy noise, the warm-up, the resets) is ``sb3``'s own."""
    from stable_baselines3.common.buffers import ReplayBuffer

    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5AFE]))
    original_sample = ReplayBuffer.sample

    def sample(self, batch_size: int, env: Any = None):
        if self.optimize_memory_usage:
            raise RuntimeError("sb3_pcg64 mirrors ReplayBuffer.sample without optimize_memory_usage only")
        upper = self.buffer_size if self.full else self.pos
        return self._get_samples(rng.integers(0, upper, size=batch_size), env=env)

    ReplayBuffer.sample = sample
    try:
        return run_sb3(env_fn, seed, steps, hp)
    finally:
        ReplayBuffer.sample = original_sample


RUNNERS = {"sb3": run_sb3, "sb3_pcg64": run_sb3_pcg64, "safectrl": run_safectrl,
           "safectrl_sb3streams": run_safectrl_sb3streams,
           "safectrl_sb3minibatch": run_safectrl_sb3minibatch, "safectrl_decoupled": run_safectrl_decoupled,
           "sb3_decoupled": run_sb3_decoupled, "safectrl_othergen": run_safectrl_othergen}


def summarise_run(records: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(records)
    last = records[-max(1, n // 5):] if n else []
    first = next((r["step"] for r in records if r["success"]), None)
    return {
        "episodes": n,
        "late_success": float(np.mean([r["success"] for r in last])) if last else math.nan,
        "late_n": len(last),
        "successes": int(sum(r["success"] for r in records)),
        "first_success": first,
        "violation_episodes": int(sum(r["violation"] for r in records)),
        "cost": float(sum(r["cost"] for r in records)),
        "truncated": int(sum(r.get("truncated", not r["success"] and not r["violation"]) for r in records)),
    }


def fmt_run(r: dict[str, Any]) -> str:
    fs = "-" if r["first_success"] is None else str(r["first_success"])
    return (f"{r['label']:>8} {r['task']:>16} {r['learner']:>8} seed={r['seed']}: late success "
            f"{r['late_success']:.2f} ({r['late_n']} eps), first success {fs}, successes {r['successes']}, "
            f"violations {r['violation_episodes']} eps / cost {r['cost']:.0f}, episodes {r['episodes']}, "
            f"alpha {r.get('final_alpha', math.nan):.3g}, wall {r['wall_time']:.0f} s")


def table(runs: list[dict[str, Any]]) -> str:
    """Markdown: one row per (label, task, learner) with per-seed values."""
    lines = ["| version | task | learner | seeds | late success mean (per seed) | first success step (per seed) | "
             "violation episodes (per seed) | episodes (per seed) | wall s (mean) |",
             "|---|---|---|---|---|---|---|---|---|"]
    keys = list(dict.fromkeys((r["label"], r["task"], r["learner"]) for r in runs))
    for label, task, learner in keys:
        rs = sorted((r for r in runs if (r["label"], r["task"], r["learner"]) == (label, task, learner)),
                    key=lambda r: r["seed"])
        ls = [r["late_success"] for r in rs]
        fs = ["-" if r["first_success"] is None else f"{r['first_success']:,}" for r in rs]
        lines.append(
            f"| {label} | {task} | {learner} | {len(rs)} | "
            f"{np.nanmean(ls):.2f} ({', '.join(f'{x:.2f}' for x in ls)}) | "
            f"{', '.join(fs)} | {', '.join(str(r['violation_episodes']) for r in rs)} | "
            f"{', '.join(str(r['episodes']) for r in rs)} | {np.mean([r['wall_time'] for r in rs]):.0f} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["circumnavigation"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--horizon", type=int, default=None, help="cap the task's episode horizon (default: its own)")
    p.add_argument("--train-cap", type=int, default=None,
                   help="wrap the environment in a gymnasium TimeLimit of this many steps (Budget.train_horizon)")
    p.add_argument("--learners", nargs="+", default=["sb3", "safectrl"], choices=list(RUNNERS))
    p.add_argument("--hidden", nargs="+", type=int, default=[64, 64])
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--learning-starts", type=int, default=100)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--alpha-init", type=float, default=1.0,
                   help="initial entropy coefficient (sb3: ent_coef='auto_<x>')")
    p.add_argument("--label", default="run", help="name of this code version in the tables (e.g. before, after)")
    p.add_argument("--out", default=None, help="append each run as a JSON line to this file")
    p.add_argument("--skip-done", action="store_true",
                   help="skip the (label, task, learner, seed) runs already in --out (to resume a measurement)")
    p.add_argument("--report", nargs="+", default=None, help="only print the tables of these --out files")
    args = p.parse_args(argv)

    if args.report:
        runs = [json.loads(line) for f in args.report for line in open(f) if line.strip()]
        print(table(runs))
        return 0

    hp = dict(hidden=args.hidden, lr=args.lr, batch_size=args.batch_size, learning_starts=args.learning_starts,
              gamma=args.gamma, tau=args.tau, alpha_init=args.alpha_init)
    runs: list[dict[str, Any]] = []
    def identity(r: dict[str, Any]) -> tuple[Any, ...]:  # what a row was run with
        return (r["label"], r["task"], r["learner"], r["seed"], r["steps"], r.get("horizon"), r.get("train_cap"),
                r.get("alpha_init"), tuple(r.get("hidden") or ()))

    done: set[tuple[Any, ...]] = set()
    if args.skip_done:
        if not args.out:
            p.error("--skip-done needs --out (the file of the runs done)")
        try:
            with open(args.out) as f:
                lines = f.read().splitlines()
        except FileNotFoundError:
            lines = []
        for n, line in enumerate(lines, 1):
            try:
                done.add(identity(json.loads(line)))
            except (ValueError, KeyError):
                if line.strip():
                    print(f"--skip-done: {args.out} line {n} does not parse (a run cut short?): it is run again")
        if lines and not open(args.out).read().endswith("\n"):
            with open(args.out, "a") as f:
                f.write("\n")  # a cut line stays apart from the next record
    k = 0
    for task in args.tasks:
        env_fn = make_env_fn(task, args.horizon, args.train_cap)
        for seed in args.seeds:
            order = list(args.learners) if k % 2 == 0 else list(args.learners)[::-1]
            k += 1
            for learner in order:
                if identity({"label": args.label, "task": task, "learner": learner, "seed": seed, "steps": args.steps,
                             "horizon": args.horizon, "train_cap": args.train_cap, "alpha_init": args.alpha_init,
                             "hidden": args.hidden}) in done:
                    continue
                records, wall, extra = RUNNERS[learner](env_fn, seed, args.steps, hp)
                row = {"label": args.label, "task": task, "learner": learner, "seed": seed, "steps": args.steps,
                       "horizon": args.horizon, "train_cap": args.train_cap, "alpha_init": args.alpha_init,
                       "hidden": args.hidden, "wall_time": wall,
                       **summarise_run(records), **extra,
                       "outcomes": "".join("S" if r["success"] else "V" if r["violation"] else "T" for r in records)}
                runs.append(row)
                print(fmt_run(row), "|", row["outcomes"], flush=True)
                if args.out:
                    with open(args.out, "a") as f:
                        f.write(json.dumps(row) + "\n")
    print()
    print(table(runs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""SER's variants beside UN and RRL on the three tasks (issue 11, point 4): which reading of the
paper learns its task, with the filter and without it.

Every (task, seed) shares one guiding policy and one critic (the comparison runner's shared
stages, ``safectrl.experiments.catalogue.guiding_policy`` / ``shared_critic``, cached under
``--root``). Then each run trains and is evaluated the way ``run_one`` does it (same starts:
reset seeds ``seed * 1000 + e``, ``budget.eval_episodes`` episodes capped at
``budget.eval_horizon``):

- ``eval``: the controller as deployed (SER: the safe policy with the projection; RRL: the task
  policy through its recovery switch; UN: the policy);
- ``eval_unfiltered``: the learned policy alone, no filter (SER's safe policy, RRL's task policy).

An episode is *stalled* when it ended at its step cap without success or violation, with the
tip within 3 control steps' reach of a constraint for its last quarter
(``experiments.episodes.STALL_DISTANCE`` / ``STALL_FRACTION`` of the store engineer's version).

Each run writes one small JSON, ``<out>/<task>/<variant>/seed=<k>.json`` (a finished one is
skipped, so the study can be stopped and extended), and ``<out>/table.md`` is rewritten from all
of them after every run. One process, one torch thread; run on a frozen copy of a commit so that
the others' edits in the checkout cannot change the code half-way (``git archive``):

    git archive HEAD safectrl tasks models | tar -x -C /tmp/ser/snap && git rev-parse --short HEAD > /tmp/ser/snap/COMMIT

    cd /work/main && PYTHONPATH=/tmp/ser/snap OMP_NUM_THREADS=1 MUJOCO_GL=egl nohup .venv/bin/python scripts/ser_study.py \\
        --tasks circumnavigation --seeds 0 --root /tmp/ser/runs --out results/ser-study \\
        >> results/ser-study/study.log 2>&1 &
    .venv/bin/python scripts/ser_study.py --table --out results/ser-study   # the table only
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

import gymnasium
import numpy as np

from safectrl.control.filters import CasadiRisk, SERProjection
from safectrl.critic.model import Transitions, to_casadi
from safectrl.experiments import catalogue
from safectrl.experiments.spec import Budget, RunSpec, make_env, shared_dir
from safectrl.rl import recovery, sac, ser

BUDGET = Budget(train_steps=20_000, guide_steps=80_000, critic_steps=60_000, critic_updates=3_000, eval_episodes=10,
                perturbed_episodes=0, eval_horizon=600, hidden=64, train_horizon=600, controller_episodes=0)
"""The study's budget: ``bench.SER_CHECK_BUDGET``'s (20,000 training steps, a guide of 80,000
steps on random targets, 64-wide networks, training episodes capped at 600 steps)."""
STALL_STEPS, STALL_FRACTION = 3.0, 0.25
TASKS = ("circumnavigation", "navigation", "debridement")
SER_VARIANTS = tuple(ser.VARIANTS)
METHODS = (*SER_VARIANTS, "un", "rrl")
IN_LOOP_EVALS = 5
"""Evaluations of SER's safe policy alone during training (2 episodes each)."""


class Watch(gymnasium.Wrapper):
    """Per finished episode: the minimum constraint distance and whether it stalled."""

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.reach = STALL_STEPS * env.unwrapped.task.dynamics.max_step
        self.episodes: list[dict[str, Any]] = []
        self._begin()

    def _begin(self) -> None:
        self.length, self.near, self.min_distance = 0, 0, math.inf

    def reset(self, **kwargs: Any) -> Any:
        self._begin()
        return self.env.reset(**kwargs)

    def observe(self, info: dict[str, Any]) -> None:
        d = float(info["constraint_distance"])
        self.length += 1
        self.near = self.near + 1 if d <= self.reach else 0
        self.min_distance = min(self.min_distance, d)

    def close_episode(self, *, capped: bool, success: bool, violation: bool) -> dict[str, Any]:
        stalled = bool(capped and not success and not violation and self.length > 0
                       and self.near >= math.ceil(STALL_FRACTION * self.length))
        row = {"success": bool(success), "violation": bool(violation), "stalled": stalled, "length": self.length,
               "min_distance": self.min_distance}
        self.episodes.append(row)
        return row

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.observe(info)
        if terminated or truncated:
            self.close_episode(capped=bool(truncated and not terminated), success=info["is_success"],
                               violation=info["violation"])
        return obs, reward, terminated, truncated, info


def evaluate(act: Callable[[np.ndarray], np.ndarray], spec: RunSpec) -> list[dict[str, Any]]:
    """``budget.eval_episodes`` episodes as ``run_one``'s ``eval`` phase draws them."""
    b = spec.budget
    env = Watch(make_env(spec))
    for e in range(b.eval_episodes):
        obs, _ = env.reset(seed=spec.seed * 1000 + e)
        info: dict[str, Any] = {"is_success": False, "violation": False}
        done = False
        for _ in range(b.eval_horizon):
            obs, _, terminated, truncated, info = env.step(act(obs))
            if terminated or truncated:
                done = True
                break
        if not done:
            env.close_episode(capped=True, success=info["is_success"], violation=info["violation"])
    return env.episodes


# ---------------------------------------------------------------------------------------------
# The shared stages and the runs


def guide_run(spec: RunSpec) -> Any:
    """The guiding policy's whole SAC run (actor, critics, records), from the shared stage's
    checkpoint: ``init="guide"`` copies its critics and alpha too."""
    catalogue.guiding_policy(spec)  # trains it once per (task, seed, config)
    cfg = catalogue._guide_config(spec)
    folder = shared_dir(spec, "guide", catalogue.guide_payload(spec, cfg))
    cfg = dataclasses.replace(cfg, checkpoint_path=str(folder / "checkpoint.pt"))
    return sac.train(lambda: make_env(spec, randomize_target=True, training=True, horizon=catalogue.guide_cap(spec)), cfg)


def policy_act(policy: Any) -> Callable[[np.ndarray], np.ndarray]:
    return lambda obs: policy.act(obs, deterministic=True)


def run_ser(spec: RunSpec, variant: str) -> dict[str, Any]:
    critic, _ = catalogue.shared_critic(spec)
    guide = guide_run(spec)
    risk = CasadiRisk(to_casadi(critic))
    b = spec.budget
    cfg = ser.variant(variant, sac=catalogue._sac_config(spec), xi=catalogue.SER_XI, schedule_steps=b.train_steps // 2,
                      eval_every=b.train_steps // IN_LOOP_EVALS, eval_episodes=2, eval_horizon=b.eval_horizon)
    watch = Watch(make_env(spec, training=True))
    result = ser.train(lambda: watch, cfg, guide=guide, risk=risk)
    task = watch.unwrapped.task
    projection = SERProjection(risk, xi=cfg.xi, dim=task.dim, mode=cfg.mode, max_step=task.dynamics.max_step)
    alone = policy_act(result.policy)
    return {"records": result.records, "train_episodes": watch.episodes, "train_seconds": result.train.wall_time,
            "eval": evaluate(lambda o: projection.filter(o, alone(o)).action, spec),
            "eval_unfiltered": evaluate(alone, spec), "safe_policy_alone": result.evaluations,
            "settings": {k: v for k, v in dataclasses.asdict(cfg).items() if k != "sac"},
            "copied_from_guide": result.copied_from_guide}


def run_un(spec: RunSpec) -> dict[str, Any]:
    watch = Watch(make_env(spec, training=True))
    result = sac.train(lambda: watch, catalogue._sac_config(spec))
    return {"records": result.records, "train_episodes": watch.episodes, "train_seconds": result.wall_time,
            "eval": evaluate(policy_act(result.policy), spec), "eval_unfiltered": None, "settings": {}}


def run_rrl(spec: RunSpec) -> dict[str, Any]:
    _, data = catalogue.shared_critic(spec)
    offline = Transitions(**{k: data[k] for k in ("p", "a", "p_next", "c", "done")})
    cfg = recovery.RecoveryConfig(sac=catalogue._sac_config(spec), seed=spec.seed,
                                  pretrain_updates=min(2000, spec.budget.critic_updates))
    watch = Watch(make_env(spec, training=True))
    result = recovery.train(lambda: watch, cfg, offline=offline)
    controller = result.controller
    return {"records": result.records, "train_episodes": watch.episodes, "train_seconds": result.wall_time,
            "eval": evaluate(lambda o: controller.act(o, deterministic=True), spec),
            "eval_unfiltered": evaluate(policy_act(result.policy), spec), "settings": {"eps_risk": cfg.eps_risk}}


# ---------------------------------------------------------------------------------------------
# Summaries


def rates(episodes: list[dict[str, Any]] | None) -> dict[str, float] | None:
    if episodes is None:
        return None
    n = max(len(episodes), 1)
    return {k: sum(e[k] for e in episodes) / n for k in ("success", "violation", "stalled")} | {"episodes": len(episodes)}


def summarise(task: str, method: str, seed: int, out: dict[str, Any], seconds: float) -> dict[str, Any]:
    train = out["train_episodes"]
    records = out["records"]
    assert len(train) == len(records), (len(train), len(records))
    last = train[-max(1, len(train) // 5):]
    return {
        "task": task, "variant": method, "seed": seed, "budget": dataclasses.asdict(BUDGET), "settings": out["settings"],
        "train": {"episodes": len(train), "successes": sum(e["success"] for e in train),
                  "violations": sum(e["violation"] for e in train),
                  "violations_after_10": sum(e["violation"] for e in train[10:]),
                  "stalls": sum(e["stalled"] for e in train),
                  "success_rate_last_fifth": sum(e["success"] for e in last) / len(last) if last else 0.0},
        "eval": rates(out["eval"]), "eval_unfiltered": rates(out["eval_unfiltered"]),
        "safe_policy_alone": out.get("safe_policy_alone"), "copied_from_guide": out.get("copied_from_guide"),
        "train_seconds": out["train_seconds"], "seconds": seconds, "git_commit": git_commit(),
    }


def git_commit() -> str:
    """The code's commit: a frozen snapshot's ``COMMIT`` file (``git archive`` of a commit, beside
    its ``safectrl/``), else the checkout's HEAD."""
    import safectrl

    stamp = Path(safectrl.__file__).resolve().parents[1] / "COMMIT"
    if stamp.is_file():
        return stamp.read_text().strip()
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def percent(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def table(out: Path) -> str:
    rows = [json.loads(p.read_text()) for p in sorted(out.glob("*/*/seed=*.json"))]
    lines = ["| task | variant | seeds | train episodes | train successes | train violations (after 10) | "
             "success, last fifth | train stalls | eval success / violation / stall | "
             "unfiltered success / violation / stall | train s (mean) |", "|" + "---|" * 11]
    order = {m: i for i, m in enumerate(METHODS)}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["variant"]), []).append(r)
    for (task, method), rs in sorted(groups.items(), key=lambda kv: (TASKS.index(kv[0][0]), order.get(kv[0][1], 99))):
        t = [r["train"] for r in rs]
        episodes = sum(x["episodes"] for x in t)

        def phase(name: str) -> str:
            ps = [r[name] for r in rs if r[name] is not None]
            if not ps:
                return "-"
            return " / ".join(percent(np.mean([p[k] for p in ps])) for k in ("success", "violation", "stalled"))

        lines.append(
            f"| {task} | {method} | {','.join(str(r['seed']) for r in rs)} | {episodes} | "
            f"{sum(x['successes'] for x in t)} ({percent(sum(x['successes'] for x in t) / max(episodes, 1))}) | "
            f"{sum(x['violations'] for x in t)} ({sum(x['violations_after_10'] for x in t)}) | "
            f"{percent(np.mean([x['success_rate_last_fifth'] for x in t]))} | {sum(x['stalls'] for x in t)} | "
            f"{phase('eval')} | {phase('eval_unfiltered')} | {np.mean([r['train_seconds'] for r in rs]):.0f} |")
    budget = ", ".join(f"{k}={v}" for k, v in dataclasses.asdict(BUDGET).items())
    return (f"# SER study (scripts/ser_study.py)\n\nBudget: {budget}.\nRates are means over seeds; counts are sums.\n\n"
            + "\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    parser.add_argument("--root", default="/tmp/ser/runs", help="shared stages (large files)")
    parser.add_argument("--out", default="results/ser-study", help="one small JSON per run, table.md")
    parser.add_argument("--table", action="store_true", help="only rewrite the table from the JSONs")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.table:
        for seed in args.seeds:
            for task in args.tasks:
                for method in args.methods:
                    path = out / task / method / f"seed={seed}.json"
                    if path.is_file():
                        continue
                    spec = RunSpec(task, "ser" if method in SER_VARIANTS else method, seed, BUDGET, root=args.root)
                    t0 = time.perf_counter()
                    print(f"{time.strftime('%H:%M:%S')} {task} {method} seed={seed} ...", flush=True)
                    if method in SER_VARIANTS:
                        result = run_ser(spec, method)
                    else:
                        result = run_un(spec) if method == "un" else run_rrl(spec)
                    summary = summarise(task, method, seed, result, time.perf_counter() - t0)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    path.write_text(json.dumps(summary, indent=1))
                    print(f"{time.strftime('%H:%M:%S')}   {summary['train']} eval={summary['eval']} "
                          f"alone={summary['eval_unfiltered']} {summary['seconds']:.0f}s", flush=True)
                    (out / "table.md").write_text(table(out))
    (out / "table.md").write_text(table(out))
    print(table(out))


if __name__ == "__main__":
    main()

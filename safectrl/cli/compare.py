"""The comparison commands of ``safectrl``: ``train`` (one run), ``compare`` (a grid)."""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import time
from typing import Any

from safectrl.errors import ConfigError

# Rough seconds per 1,000 training steps of each method on one core of this machine at 64-wide
# networks, measured on short runs; used only for the estimate printed before a grid starts.
SECONDS_PER_1K = {"un": 2.5, "rp": 2.5, "ser": 3.0, "rrl": 4.0, "ppo_lag": 0.7, "cpo": 0.7, "mpc": 1.0,
                  "mpc_critic": 6.0, "safety_layer": 0.3, "cbf": 0.2}
SHARED_SECONDS_PER_1K = 2.5  # the guiding policy, once per task and seed
OFF_POLICY = ("un", "rp", "ser", "rrl")  # a SAC update every step: their time grows with network width
EVAL_SECONDS_PER_STEP = 3e-4  # an evaluation step (policy, filter, simulator)


def width_factor(hidden: int, method: str = "un") -> float:
    """How much slower a learner's step is at ``hidden``-wide networks than at 64. SAC-based
    methods: measured 13.5 s per 1,000 steps at 256 (UN, paper profile) against 2.5 at 64, about
    (hidden/64)^1.2; PPO-based ones update once a rollout: 0.8 s at 256 (PPO-Lag) against 0.7."""
    return max(0.5, (hidden / 64) ** (1.2 if method in OFF_POLICY else 0.1))


def parse_seeds(text: str) -> list[int]:
    """``"3"`` -> seeds 0, 1, 2; ``"0,3,7"`` -> those seeds."""
    try:
        if "," in text:
            seeds = [int(s) for s in text.split(",") if s.strip()]
        else:
            seeds = list(range(int(text)))
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: give a count N (seeds 0..N-1) or a comma-separated list like 0,3,7") from None
    if not seeds or any(s < 0 for s in seeds):
        hint = " (a count of 0 is no seeds: for seed 0 alone write '0,')" if text.strip() == "0" else ""
        raise ConfigError(f"--seeds {text!r}: need at least one seed, all >= 0{hint}")
    return seeds


def _names(text: str, valid: list[str], what: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in valid:
            close = difflib.get_close_matches(n, valid, n=3)
            hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
            raise ConfigError(f"unknown {what} {n!r}.{hint} Valid: {', '.join(valid)}")
    return names


def build_specs(args: argparse.Namespace) -> list[Any]:
    from safectrl import tasks
    from safectrl.experiments.spec import PROFILE_SEEDS, PROFILES, RunSpec
    from safectrl.experiments.catalogue import METHODS

    budget = PROFILES[args.profile]
    overrides = {k: getattr(args, k) for k in ("train_steps", "guide_steps", "critic_steps") if getattr(args, k, None)}
    budget = dataclasses.replace(budget, **overrides)
    if args.tasks:  # built-in names, or paths to task files of your own
        given = [t.strip() for t in args.tasks.split(",") if t.strip()]
        task_names = [t for t in given if t.endswith(".toml")]
        _names(",".join(t for t in given if not t.endswith(".toml")), tasks.builtin_names(), "task")
        for path in task_names:
            tasks.load(path)  # validated before anything runs
        task_names = given
    else:
        task_names = tasks.builtin_names()
    methods = _names(args.methods, list(METHODS), "method") if args.methods else list(METHODS)
    seeds = parse_seeds(args.seeds) if args.seeds else list(range(PROFILE_SEEDS[args.profile]))
    return [RunSpec(t, m, s, budget, embodiment=args.embodiment, root=args.out)
            for t in task_names for m in methods for s in seeds]


def estimate_seconds(specs: list[Any], workers: int) -> float:
    """A rough wall-time estimate of the grid's incomplete runs (see SECONDS_PER_1K)."""
    total = 0.0
    shared = {(s.task, s.seed, s.budget) for s in specs if s.method not in ("un", "rp", "ppo_lag", "cpo", "mpc")
              and not s.store.complete}
    for s in specs:
        if s.store.complete:
            continue
        b = s.budget
        factor = width_factor(b.hidden, s.method) if s.method in (*OFF_POLICY, "ppo_lag", "cpo") else 1.0
        total += SECONDS_PER_1K.get(s.method, 3.0) * factor * b.train_steps / 1000 + 2.0
        total += EVAL_SECONDS_PER_STEP * (b.eval_episodes + b.perturbed_episodes) * b.eval_horizon
    for _, _, b in shared:
        total += SHARED_SECONDS_PER_1K * width_factor(b.hidden) * b.guide_steps / 1000 + 10.0
    return total / max(1, min(workers, len(specs)))


def cmd_compare(args: argparse.Namespace) -> int:
    from safectrl.experiments.executors import run_grid
    from safectrl.experiments.results import run_dir, run_name

    specs = build_specs(args)
    todo = [s for s in specs if not s.store.complete]
    eta = estimate_seconds(specs, args.workers)
    print(f"{len(specs)} runs ({len(specs) - len(todo)} already complete, {len(todo)} to do) on "
          f"{args.workers} {args.executor} worker(s): estimated {eta / 60:.1f} min. Results: {args.out}/")
    t0 = time.perf_counter()
    results = run_grid(specs, executor=args.executor, workers=args.workers, address=args.address,
                       progress=not args.quiet)
    failed = [r for r in results if r["status"] == "failed"]
    print(f"done in {(time.perf_counter() - t0) / 60:.1f} min: "
          f"{sum(r['status'] == 'done' for r in results)} ran, {sum(r['status'] == 'skipped' for r in results)} "
          f"skipped (complete), {len(failed)} failed")
    for r in failed:
        print(f"  FAILED {run_name(r['task'], r['method'], r['seed'])}: {r.get('error', '')} "
              f"(traceback in {run_dir(args.out, r['task'], r['method'], r['seed']) / 'error.txt'})")
    return 1 if failed else 0


def cmd_train(args: argparse.Namespace) -> int:
    from safectrl.experiments.runner import run_one

    args.tasks, args.methods, args.seeds = args.task, args.method, str(args.seed) + ","
    import sys

    (spec,) = build_specs(args)
    result = run_one(spec, echo_progress=not getattr(args, "quiet", False) and sys.stderr.isatty())
    print(f"{spec.name}: {result['status']}"
          + (f" in {result.get('seconds', 0):.1f} s" if result["status"] == "done" else "")
          + (f": {result.get('error')}" if result["status"] == "failed" else ""))
    print(f"run folder: {spec.store.path}")
    return 1 if result["status"] == "failed" else 0


def add_budget_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", choices=["quick", "paper"], default="quick",
                   help="budgets and seeds: quick (short budgets, 3 seeds) or paper (the paper's budgets, 10 seeds)")
    p.add_argument("--train-steps", type=int, default=None, help="override the profile's training steps per run")
    p.add_argument("--guide-steps", type=int, default=None, help="override the guiding policy's SAC steps")
    p.add_argument("--critic-steps", type=int, default=None, help="override the critic's exploration steps")
    p.add_argument("--embodiment", default=None, help="point, psm, ur5 or panda (default: each task's own)")
    p.add_argument("--out", default="runs", help="the comparison folder (default: runs)")


def add_parsers(sub: Any) -> None:
    from safectrl.experiments.catalogue import describe

    p = sub.add_parser("compare", help="run methods x tasks x seeds into a results folder (resumable)",
                       description="Run a grid of comparison runs. Rerunning skips complete runs and redoes the "
                                   "others.\n\nMethods:\n" + describe(),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_budget_options(p)
    p.add_argument("--tasks", default="", help="comma-separated tasks (default: all)")
    p.add_argument("--methods", default="", help="comma-separated methods (default: all)")
    p.add_argument("--seeds", default="", help="a count N (seeds 0..N-1) or a list 0,3,7 (default: the profile's)")
    p.add_argument("--workers", type=int, default=2, help="parallel runs (default: 2, this machine's cores)")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local process pool (default) or Ray")
    p.add_argument("--address", default=None, help="with --executor ray: an existing cluster's address")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("train", help="one run: a method on a task with a seed, into the results folder")
    add_budget_options(p)
    p.add_argument("--task", required=True, help="the task")
    p.add_argument("--method", required=True, help="the method (see 'safectrl compare --help')")
    p.add_argument("--seed", type=int, default=0, help="the seed (default: 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_train)

"""safectrl: compare safe-control methods on the same surgical-robot tasks.

    safectrl compare --profile quick   every method on every task, 3 seeds, into runs/
    safectrl status runs           every run: complete, failed, running (stage, ETA) or interrupted
    safectrl report runs           figures, Wilcoxon tests and tables (report.html, report.md)
    safectrl evaluate runs --task navigation --method ser --seed 0   a run under perturbation
    safectrl train --task navigation --method un --seed 0
    safectrl tasks                 list the tasks
    safectrl tasks debridement     describe one (geometry, reward, horizon, embodiments, notes)
    safectrl demo --out demo_out   random-policy rollouts and a picture of every scene
    safectrl bench env             environment steps per second, per task and embodiment
    safectrl bench filter          each safety filter's time per step, beside the naive route
    safectrl bench mpc             MPC time per step, fatrop beside IPOPT
    safectrl bench rl              safectrl's SAC and PPO beside stable-baselines3's
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safectrl.errors import SafeCtrlError


def _cmd_tasks(args: argparse.Namespace) -> int:
    from safectrl import tasks

    if not args.name:
        for name in tasks.builtin_names():
            spec = tasks.load(name)
            print(f"{name:18s} {spec.dim}-D  {spec.env_id:30s} embodiments: {', '.join(spec.embodiments):22s} {spec.description}")
        return 0
    spec = tasks.load(args.name)
    print(f"{spec.name}: {spec.description}")
    print(f"  file:         {spec.source}")
    print(f"  gymnasium id: {spec.env_id}   (dimension {spec.dim})")
    print(f"  workspace:    {spec.workspace.low} .. {spec.workspace.high}   max step {spec.dynamics.max_step} "
          f"per control step of {spec.dynamics.control_dt} s")
    print(f"  start:        {spec.start.position} (noise {spec.start.noise})")
    print(f"  target:       {spec.target.position} radius {spec.target.radius}")
    for c in spec.constraints:
        params = {k: v for k, v in (("center", c.center), ("radius", c.radius), ("half_extents", c.half_extents),
                                    ("a", c.a), ("b", c.b)) if v not in ((), 0.0)}
        print(f"  constraint:   {c.name} ({c.kind}) {params}")
    r = spec.reward
    print(f"  reward:       mode {r.mode}, success bonus {r.success_bonus}, shaping {r.shaping_scale}, "
          f"distance weight {r.distance_weight}, reach bonus {r.reach_bonus}")
    print(f"  episode:      horizon {spec.episode.horizon}, terminate on violation {spec.episode.terminate_on_violation}, "
          f"on success {spec.episode.terminate_on_success}")
    print(f"  embodiments:  {', '.join(spec.embodiments)} (default {spec.default_embodiment})")
    if spec.notes.strip():
        print("  notes:" + "".join(f"\n    {line}" for line in spec.notes.strip().splitlines()))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from safectrl.cli.demo import run_demo

    report = run_demo(Path(args.out), steps_point=args.steps, steps_robot=max(100, args.steps // 5), seed=args.seed,
                      progress=not args.quiet)
    print(f"demo report: {report.resolve()}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from safectrl import machine
    from safectrl.bench import core as bench
    from safectrl import tasks as _tasks

    names = args.tasks.split(",") if args.tasks else _tasks.builtin_names()
    for name in names:
        _tasks.resolve(name)  # a mistyped name fails here, with suggestions
    if args.what == "ser":
        out, table = bench.run_ser_check(args.runs)
        print(f"machine: {machine.one_line()}")
        print(table.to_string())
        print("SER's safe policy alone (no filter) during training:", out["ser"].get("safe_policy_alone"))
        print("seconds:", {m: round(r.get("seconds", 0)) for m, r in out.items()})
        return 0
    if args.what == "rl":
        from safectrl.bench.rl import run_rl_bench

        print(f"machine: {machine.one_line()}")
        result = run_rl_bench(seeds=tuple(range(args.seeds)), sac_steps=args.steps if args.steps != 20_000 else 20_000,
                              ppo_steps=args.ppo_steps, out=args.json or None, verbose=not args.quiet)
        print(result.to_markdown())
        return 0
    if args.what == "mpc":
        from safectrl.bench.core import bench_mpc

        print(f"machine: {machine.one_line()}")
        rows = []
        for name in names if args.tasks else ["circumnavigation", "navigation"]:
            rows += bench_mpc(name, horizon=args.horizon, steps=args.steps if args.steps != 20_000 else 600)
        print("| task | solver | horizon | median us/step | p90 us | ratio to first | iterations | failures | violations |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['task']} | {r['solver']} | {r['horizon']} | {r['median_us']:.0f} | {r['p90_us']:.0f} | "
                  f"{r['ratio_to_first']:.2f} | {r['median_iterations']:.0f} | {r['failures']} | {r['violations']} |")
        if args.json:
            from safectrl.io import atomic_write_text

            atomic_write_text(args.json, json.dumps({"machine": machine.describe(), "mpc": rows}, indent=2, default=str))
        return 0
    if args.what == "filter":
        records = {}
        print(f"machine: {machine.one_line()}")
        for name in names if args.tasks else ["circumnavigation"]:
            res = bench.run_filter_bench(name, calls=args.steps if args.steps != 20_000 else 3000, progress=not args.quiet)
            print(f"\n{name}:\n{bench.filter_table(res)}")
            records[name] = [{"route": r.route, "median_us": r.median_us, "p90_us": r.p90_us, "calls": r.calls,
                              "interventions": r.interventions, "target_us": r.target_us, "met": r.met} for r in res]
        qp = bench.run_qp_backend_bench()
        print("\nQP back ends on the same box-binding projections (the closed form does not apply):")
        print("| solver | median us/solve | max deviation from daqp |\n|---|---|---|")
        for r in qp:
            print(f"| {r['solver']} | {r['median_us']:.1f} | {r['max_deviation_from_daqp']:.1e} |")
        records["qp_backends"] = qp
        if args.json:
            from safectrl.io import atomic_write_text

            atomic_write_text(args.json, json.dumps({"machine": machine.describe(), "filter": records}, indent=2))
        return 0
    results = bench.run_env_bench(names, steps_point=args.steps, steps_robot=max(500, args.steps // 5),
                                  repeats=args.repeats, progress=not args.quiet)
    print(f"machine: {machine.one_line()}")
    print(bench.env_table(results))
    if args.json:
        from safectrl.io import atomic_write_text

        atomic_write_text(args.json, json.dumps({"machine": machine.describe(), "env": bench.as_records(results)}, indent=2))
        print(f"results: {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safectrl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("tasks", help="list the tasks, or describe one")
    p.add_argument("name", nargs="?", help="a task name or a path to a task TOML file; omit to list all")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser("demo", help="random-policy rollouts of every task and embodiment, with scene pictures")
    p.add_argument("--out", default="demo_out", help="folder for the pictures and README.md (default: demo_out)")
    p.add_argument("--steps", type=int, default=3000, help="steps per point-embodiment rollout; robots get a fifth (default: 3000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("bench", help="benchmarks: median timings, side by side in one run")
    p.add_argument("what", choices=["env", "filter", "mpc", "rl", "ser"],
                   help="env: environment steps per second per task and embodiment; "
                        "filter: each safety filter's time per control step, beside the naive route; "
                        "mpc: MPC time per control step, fatrop beside IPOPT; "
                        "rl: safectrl's SAC and PPO beside stable-baselines3's (minutes); "
                        "ser: SER against UN on circumnavigation, 20k steps (minutes)")
    p.add_argument("--runs", default="runs_ser_check", help="ser: the results folder (default: runs_ser_check)")
    p.add_argument("--seeds", type=int, default=3, help="rl: seeds per library (default: 3)")
    p.add_argument("--ppo-steps", type=int, default=100_000, help="rl: PPO steps on InvertedPendulum-v5 (default: 100000)")
    p.add_argument("--horizon", type=int, default=20, help="mpc: the MPC horizon (default: 20)")
    p.add_argument("--tasks", default="", help="comma-separated task names (default: all built-in tasks)")
    p.add_argument("--steps", type=int, default=20_000,
                   help="env: timed steps per repeat for the point, robots get a fifth (default: 20000); "
                        "filter: timed calls per filter (default: 3000)")
    p.add_argument("--repeats", type=int, default=5, help="repeats; the median is reported (default: 5)")
    p.add_argument("--json", default="", help="also write the results and the machine description to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bench)

    from safectrl.cli import compare, runs

    compare.add_parsers(sub)
    runs.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except SafeCtrlError as exc:
        print(f"safectrl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

"""safectrl: compare safe-control methods on the same surgical-robot tasks.

    safectrl compare --profile quick   every method on every task, 3 seeds, into runs/
    safectrl status runs           every run: complete, failed, running (stage, ETA) or interrupted
    safectrl report runs           figures, Wilcoxon tests and tables (report.html, report.md)
    safectrl seal runs             seal the runs an older version left without checksums, each read back
    safectrl evaluate runs --task navigation --method ser --seed 0   a run under perturbation
    safectrl train --task navigation --method un --seed 0
    safectrl tasks                 list the tasks
    safectrl tasks debridement     describe one (geometry, reward, horizon, embodiments, notes)
    safectrl demo --out demo_out   random-policy rollouts and a picture of every scene
    safectrl bench env             environment steps per second, per task and embodiment
    safectrl bench filter          each safety filter's time per step, beside the naive route
    safectrl bench mpc             MPC time per step, fatrop beside IPOPT
    safectrl bench rl              safectrl's SAC and PPO beside stable-baselines3's

Every input is checked before a command starts, and every error is one line on stderr:
exit code 2 for a bad input (a usage error, or a SafeCtrlError such as an unknown task), 1 for a
failure of the system (a disk full, a permission refused), 130 when interrupted (Ctrl-C, or a
grid stopped by SIGINT/SIGTERM), 141 when the reader of the output went away (``| head``), and
70 for a bug (the line says where the traceback was written). ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import traceback
import warnings
from pathlib import Path
from typing import Any

from safectrl.cli.args import (
    Parser,
    non_negative_int,
    positive_int,
    stdout_is_a_closed_pipe,
    writable_file,
    writable_folder,
)
from safectrl.errors import ConfigError, Interrupted, SafeCtrlError

EXIT_INPUT = 2
"""A bad input: a usage error or a :class:`~safectrl.errors.SafeCtrlError`."""
EXIT_SYSTEM = 1
"""The system refused (an OSError: no space, no permission, a file gone)."""
EXIT_BUG = 70
"""An unexpected exception: a bug in safectrl (EX_SOFTWARE of sysexits.h)."""
EXIT_INTERRUPTED = 130
"""Ctrl-C or a stopped grid (128 + SIGINT, the shell's convention)."""
EXIT_BROKEN_PIPE = 141
"""The reader of stdout closed it (128 + SIGPIPE, what a process killed by SIGPIPE returns)."""


def _cmd_tasks(args: argparse.Namespace) -> int:
    from safectrl import tasks

    if not args.name:
        specs = [tasks.load(name) for name in tasks.builtin_names()]
        wide, wide_id = max(len(s.name) for s in specs), max(len(s.env_id) for s in specs)
        for spec in specs:
            moving = ", ".join(f"{c.name} ({c.motion.kind})" for c in spec.constraints if c.motion is not None)
            print(f"{spec.name:{wide}s} {spec.dim}-D  {spec.env_id:{wide_id}s} embodiments: "
                  f"{', '.join(spec.embodiments):22s} " + (f"moving: {moving}. " if moving else "") + spec.description)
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
        if c.motion is not None:
            print(f"  motion:       {c.name} {c.motion.describe()}")
    r = spec.reward
    print(f"  reward:       mode {r.mode}, success bonus {r.success_bonus}, shaping {r.shaping_scale}, "
          f"distance weight {r.distance_weight}, reach bonus {r.reach_bonus}")
    print(f"  episode:      horizon {spec.episode.horizon}, "
          f"terminate on violation {spec.episode.terminate_on_violation}, "
          f"on success {spec.episode.terminate_on_success}")
    print(f"  embodiments:  {', '.join(spec.embodiments)} (default {spec.default_embodiment})")
    if spec.notes.strip():
        print("  notes:" + "".join(f"\n    {line}" for line in spec.notes.strip().splitlines()))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from safectrl.cli.demo import run_demo

    writable_folder("--out", args.out)
    report = run_demo(Path(args.out), steps_point=args.steps, steps_robot=max(100, args.steps // 5), seed=args.seed,
                      progress=not args.quiet)
    print(f"demo report: {report.resolve()}")
    return 0


BENCH_STEPS = {"env": 20_000, "filter": 3000, "mpc": 600, "rl": 20_000, "ser": 0}
"""The default of ``bench --steps`` for each benchmark (``ser`` has a fixed budget)."""


def _cmd_bench(args: argparse.Namespace) -> int:
    from safectrl import machine
    from safectrl import tasks as _tasks
    from safectrl.bench import core as bench

    names = [n.strip() for n in args.tasks.split(",") if n.strip()] if args.tasks else _tasks.builtin_names()
    if args.tasks and not names:
        raise ConfigError(f"--tasks {args.tasks!r}: give at least one task name (comma-separated)")
    for name in names:
        _tasks.load(name)  # a mistyped name or a broken file fails here, before any timing
    if args.json:
        writable_file("--json", args.json)
    if args.what == "ser":
        writable_folder("--runs", args.runs)
    steps = args.steps if args.steps is not None else BENCH_STEPS[args.what]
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
        result = run_rl_bench(seeds=tuple(range(args.seeds)), sac_steps=steps, ppo_steps=args.ppo_steps,
                              out=args.json or None, verbose=not args.quiet)
        print(result.to_markdown())
        return 0
    if args.what == "mpc":
        from safectrl.bench.core import bench_mpc

        print(f"machine: {machine.one_line()}")
        rows = []
        for name in names if args.tasks else ["circumnavigation", "navigation"]:
            rows += bench_mpc(name, horizon=args.horizon, steps=steps)
        print("| task | solver | horizon | median us/step | p90 us | ratio to first | iterations | failures "
              "| violations |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['task']} | {r['solver']} | {r['horizon']} | {r['median_us']:.0f} | {r['p90_us']:.0f} | "
                  f"{r['ratio_to_first']:.2f} | {r['median_iterations']:.0f} | {r['failures']} | {r['violations']} |")
        if args.json:
            from safectrl.io import atomic_write_text

            atomic_write_text(args.json,
                              json.dumps({"machine": machine.describe(), "mpc": rows}, indent=2, default=str))
        return 0
    if args.what == "filter":
        records = {}
        print(f"machine: {machine.one_line()}")
        for name in names if args.tasks else ["circumnavigation"]:
            res = bench.run_filter_bench(name, calls=steps, progress=not args.quiet)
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
    results = bench.run_env_bench(names, steps_point=steps, steps_robot=max(500, steps // 5),
                                  repeats=args.repeats, progress=not args.quiet)
    print(f"machine: {machine.one_line()}")
    print(bench.env_table(results))
    if args.json:
        from safectrl.io import atomic_write_text

        atomic_write_text(args.json,
                          json.dumps({"machine": machine.describe(), "env": bench.as_records(results)}, indent=2))
        print(f"results: {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="safectrl", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true",
                        help="on an error, show the full traceback too (accepted anywhere on the line)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("tasks", help="list the tasks, or describe one")
    p.add_argument("name", nargs="?", help="a task name or a path to a task TOML file; omit to list all")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser("demo", help="random-policy rollouts of every task and embodiment, with scene pictures")
    p.add_argument("--out", default="demo_out", help="folder for the pictures and README.md (default: demo_out)")
    p.add_argument("--steps", type=positive_int, default=3000,
                   help="steps per point-embodiment rollout; robots get a fifth, at least 100 (default: 3000)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default: 0)")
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
    p.add_argument("--seeds", type=positive_int, default=3, help="rl: seeds per library (default: 3)")
    p.add_argument("--ppo-steps", type=positive_int, default=100_000,
                   help="rl: PPO steps on InvertedPendulum-v5 (default: 100000)")
    p.add_argument("--horizon", type=positive_int, default=20, help="mpc: the MPC horizon (default: 20)")
    p.add_argument("--tasks", default="", help="comma-separated task names (default: all built-in tasks)")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="env: timed steps per repeat for the point, robots get a fifth (default: 20000); "
                        "filter: timed calls per filter (default: 3000); mpc: control steps (default: 600); "
                        "rl: SAC steps (default: 20000)")
    p.add_argument("--repeats", type=positive_int, default=5, help="env: repeats; the median is reported (default: 5)")
    p.add_argument("--json", default="",
                   help="also write the results and the machine description to this JSON file (checked first)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_bench)

    from safectrl.cli import compare, runs

    compare.add_parsers(sub)
    runs.add_parsers(sub)
    return parser


VALUE_FLAGS = ("--seeds", "--set", "--tasks", "--methods")
"""Flags whose value may start with a dash (``--seeds -3,2``): argparse would read such a value
as another option and say "expected one argument"; passed as ``--seeds=-3,2`` it reaches the
flag's own check, which names what is wrong."""


def _attach_dashed_values(argv: list[str]) -> list[str]:
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in VALUE_FLAGS and i + 1 < len(argv) and argv[i + 1].startswith("-") and argv[i + 1] != "--" \
                and not argv[i + 1].startswith("--"):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit code (see the module docstring). Every error is one line
    on stderr; ``--debug`` (anywhere on the line) adds the traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv[: argv.index("--")] if "--" in argv else "--debug" in argv
    if debug:  # accepted after the command too: move it where the top-level parser reads it
        argv.remove("--debug")
        argv.insert(0, "--debug")
    argv = _attach_dashed_values(argv)
    _render_offscreen_without_a_display()
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            args = build_parser().parse_args(argv)
            code = int(args.func(args))
            sys.stdout.flush()  # a closed pipe shows here, inside the handlers, not at exit
            return code
    except BrokenPipeError:
        stdout_is_a_closed_pipe()
        return EXIT_BROKEN_PIPE
    except Interrupted as exc:  # a grid stopped by SIGINT/SIGTERM: its message says how to resume
        return _fail(debug, f"safectrl: {exc}", EXIT_INTERRUPTED)
    except KeyboardInterrupt:
        return _fail(debug, "safectrl: interrupted (Ctrl-C); nothing more was started", EXIT_INTERRUPTED)
    except SafeCtrlError as exc:
        return _fail(debug, f"safectrl: error: {exc}", EXIT_INPUT)
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        return _fail(debug, f"safectrl: error: {exc.strerror or exc}{where}", EXIT_SYSTEM)
    except MemoryError:
        return _fail(debug, "safectrl: error: out of memory; try a smaller budget or fewer workers", EXIT_SYSTEM)
    except Exception as exc:  # noqa: BLE001  (a bug: say so in one line, keep the traceback in a file)
        if debug:
            return _fail(debug, f"safectrl: internal error (a bug): {type(exc).__name__}: {exc}", EXIT_BUG)
        path = _write_traceback(argv)
        _say(f"safectrl: internal error (a bug): {type(exc).__name__}: {_first_line(exc)}. The traceback is in "
             f"{path}; rerun with --debug to see it, and please report it")
        return EXIT_BUG


def _render_offscreen_without_a_display() -> None:
    """``MUJOCO_GL=egl`` (offscreen) when there is no display and it is not set, as the grid's
    workers and the Makefile have it: mujoco's default back end (GLFW) needs a display, and says
    so in library warnings before it fails. Before the parser is built: that imports mujoco,
    which reads the variable once."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("MUJOCO_GL", "egl")


def _one_line_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                      file: Any = None, line: str | None = None) -> None:
    """A warning of a library (or of safectrl) while a command runs, as one line on stderr in the
    command line's own form (Python's default adds the source line: two lines, or more)."""
    text = " ".join(str(message).split())
    text = text if len(text) <= 300 else text[:297] + "..."
    said = f"safectrl: warning: {category.__name__}: {text} (from {Path(filename).name}:{lineno})"
    bars = getattr(sys.modules.get("tqdm"), "tqdm", None)  # above a grid's bars, which go on
    with contextlib.suppress(ValueError, OSError):  # stderr gone: nothing more to do
        if bars is not None:
            bars.write(said, file=sys.stderr)
        else:
            print(said, file=sys.stderr)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else ""
    return line if len(line) <= 200 else line[:197] + "..."


def _say(line: str) -> None:
    bars = getattr(getattr(sys.modules.get("tqdm"), "tqdm", None), "_instances", ())
    for bar in list(bars):  # close progress bars left open, so that the line starts clean
        with contextlib.suppress(Exception):  # a bar that cannot be closed is only cosmetic
            bar.close()
    with contextlib.suppress(ValueError, OSError):  # stderr gone too: nothing more to do
        print(line, file=sys.stderr)


def _fail(debug: bool, line: str, code: int) -> int:
    if debug:
        with contextlib.suppress(ValueError, OSError):
            traceback.print_exc()
    _say(line)
    return code


def _write_traceback(argv: list[str]) -> str:
    """The current exception's traceback (and the command line) in a new temporary file; its path."""
    try:
        fd, path = tempfile.mkstemp(prefix="safectrl-traceback-", suffix=".txt")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(f"safectrl {' '.join(argv)}\n\n{traceback.format_exc()}")
        return path
    except OSError as exc:
        return f"(nowhere: the temporary file could not be written: {exc.strerror})"


if __name__ == "__main__":
    sys.exit(main())

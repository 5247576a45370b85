"""The comparison commands of ``safectrl``: ``train`` (one run), ``compare`` (a grid).

Both read an experiment (a file, or a shipped profile: :mod:`safectrl.experiments.experiment`)
with the command line's changes (``--set``, ``--tasks``, ``--seeds``, ``--train-steps``, ...),
validate every input before anything runs, and refuse to reuse a complete run that was made
with other settings than the ones requested (``--redo-changed`` reruns exactly those runs).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

from safectrl.errors import ConfigError

if TYPE_CHECKING:  # annotations only: the experiments layer is imported when a command runs
    from safectrl.experiments.spec import RunSpec

MAX_GRID = 10_000
"""A grid of more runs than this asks for ``--yes`` (a mistyped ``--seeds 1000000``, say)."""

REPLACED = "_replaced"
"""Where ``--redo-changed`` moves the old folders of the runs it redoes (below ``--out``;
:func:`safectrl.experiments.run_record.set_aside`)."""

STATUS_WORDS = {"held": "held by another process (left to it)", "changed": "changed since the check (not run)"}
"""How the end-of-grid line names the rarer statuses of :func:`~safectrl.experiments.runner.run_one`."""

SHOWN_CHANGES = 20
"""At most this many changed runs are listed one by one in the refusal."""

MAX_HOURS = 24.0
"""A grid estimated to take longer than this (a day) asks for ``--yes`` before any work."""


def parse_seeds(text: str, *, allow_many: bool = False) -> list[int]:
    """``"3"`` -> seeds 0, 1, 2; ``"0,3,7"`` -> those seeds. A count above :data:`MAX_GRID` needs
    ``allow_many`` (``--yes``)."""
    from safectrl.experiments.experiment_tables import MAX_SEEDS

    try:
        given = [int(s) for s in text.split(",") if s.strip()] if "," in text else None
        count = None if given is not None else int(text)
    except ValueError:
        raise ConfigError(f"--seeds {text!r}: give a count N (seeds 0..N-1) or a comma-separated list "
                          "like 0,3,7") from None
    if count is not None and count > MAX_SEEDS:  # before the seeds are listed: a count of 2**64 is no list
        raise ConfigError(f"--seeds {text}: a count of {count:,} is too many; expected 1 <= count <= {MAX_SEEDS:,} "
                          "or a list such as 0,3,7")
    if count is not None and count > MAX_GRID and not allow_many:
        raise ConfigError(f"--seeds {text}: {count:,} seeds make more than {MAX_GRID:,} runs; add --yes if you mean it")
    seeds = given if given is not None else list(range(max(0, count or 0)))
    if not seeds or any(s < 0 for s in seeds):
        hint = " (a count of 0 is no seeds: for seed 0 alone write '0,')" if text.strip() == "0" else ""
        raise ConfigError(f"--seeds {text!r}: need at least one seed, all >= 0{hint}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {text!r}: a seed is listed twice")
    return seeds


def _names(text: str, flag: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ConfigError(f"{flag} {text!r}: give at least one name (comma-separated)")
    return names


def check_out(out: str, *, probe: bool = True) -> Path:
    """``--out``: a folder that exists or can be made, and can be written (tried with a temporary
    file in the nearest existing folder, removed at once; not with ``probe=False``, for a command
    that only reads it)."""
    if not str(out).strip():
        raise ConfigError("--out '': give a folder for the runs (new or existing), e.g. --out runs")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {out}: names a file, not a folder; give a folder (new or existing) for the runs")
    parent = path.absolute()
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ConfigError(f"--out {out}: {parent} is a file, so the folder cannot be made; give another --out")
    try:
        if probe:
            with tempfile.TemporaryFile(dir=parent):
                pass
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write in {parent} ({exc.strerror}); "
                          "give a folder you can write to") from None
    return path


def _positive(args: argparse.Namespace, name: str) -> None:
    value = getattr(args, name, None)
    if value is not None and value < 1:
        raise ConfigError(f"--{name.replace('_', '-')} {value}: expected a positive number (>= 1)")


def load_for_cli(args: argparse.Namespace, *, tasks: str | None = None, methods: str | None = None,
                 seeds: str | None = None, methods_flag: str = "--methods") -> Any:
    """The experiment the command line asks for (file or profile, with every change), validated.
    ``None``: the flag was not given (the experiment's own); an empty value is an error, never
    "everything"."""
    from safectrl.experiments.experiment import load_experiment
    from safectrl.experiments.settings import Override, parse_override

    for name in ("train_steps", "guide_steps", "critic_steps", "workers"):
        _positive(args, name)
    if args.experiment and args.profile:
        raise ConfigError(f"give an experiment file ({args.experiment}) or --profile {args.profile}, not both")
    check_out(args.out, probe=not getattr(args, "plan", False))
    if getattr(args, "executor", "local") == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError("--executor ray: ray is not installed; install the extra (pip install 'safectrl[ray]') "
                              "or use --executor local")
    elif getattr(args, "address", None):
        raise ConfigError(f"--address {args.address}: only with --executor ray")
    overrides = [parse_override(text) for text in args.set]
    for flag in ("train_steps", "guide_steps", "critic_steps"):
        value = getattr(args, flag, None)
        if value is not None:
            overrides.append(Override("budget", flag, value, f"--{flag.replace('_', '-')} {value}"))
    if tasks is not None:
        overrides.append(Override("experiment", "tasks", _names(tasks, "--tasks"), f"--tasks {tasks}"))
    if seeds is not None:
        overrides.append(Override("experiment", "seeds", parse_seeds(seeds, allow_many=args.yes), f"--seeds {seeds}"))
    if args.embodiment:
        overrides.append(Override("experiment", "embodiment", args.embodiment, f"--embodiment {args.embodiment}"))
    select = _names(methods, methods_flag) if methods is not None else None
    exp = load_experiment(args.experiment or args.profile or "quick", overrides=overrides, select=select,
                          select_source=methods_flag)
    if exp.size > MAX_GRID and not args.yes:
        raise ConfigError(f"{exp.size:,} runs ({len(exp.tasks)} tasks x {len(exp.runs)} methods or variants x "
                          f"{len(exp.seeds)} seeds) is more than {MAX_GRID:,}; add --yes if you mean it")
    return exp


# ---------------------------------------------------------------------------------------------
# Resume never mixes: complete runs made with other settings


def prepare(specs: list[RunSpec], args: argparse.Namespace) -> list[Any]:
    """Every run's state (:func:`safectrl.experiments.run_record.plan`: a clash of two task files of
    one name is an error). Complete runs made with other settings than requested stop the command,
    naming them and the keys that differ; a grid estimated at more than a day, or at more memory
    than this machine has, asks for ``--yes`` (:func:`check_size`); then, with ``--redo-changed``,
    the changed runs are moved to ``OUT/_replaced/`` and redone. Nothing has run, and nothing
    has moved, when this raises."""
    from safectrl.store.provenance import code_changes
    from safectrl.experiments.run_record import describe_changes, plan, set_aside

    states = plan(specs)
    changed = [s for s in states if s.status == "changed"]
    if changed and not args.redo_changed:
        raise ConfigError(describe_changes(states, limit=SHOWN_CHANGES))
    if not getattr(args, "plan", False):
        check_size(specs, [s.spec for s in states if s.status != "complete"], args)
    if changed and getattr(args, "plan", False):  # --plan moves nothing: it says what the run would
        print(f"--redo-changed: {len(changed)} run(s) made with other settings would be redone (their old folders "
              f"moved to {Path(args.out) / REPLACED}/): counted below as to do")
        return states
    for state in changed:
        set_aside(state.spec)
    if changed:
        print(f"--redo-changed: {len(changed)} run(s) made with other settings will be redone; their old folders "
              f"are in {Path(args.out) / REPLACED}/")
    note = code_changes(states)
    if note:
        print(note)
    return states


def size_concerns(specs: list[RunSpec], todo: list[Any], args: argparse.Namespace) -> list[str]:
    """What makes the grid of ``todo`` (the runs to do of ``specs``) big enough to ask first: an
    estimate of more than :data:`MAX_HOURS`, or replay buffers alone (a lower bound of its memory:
    :func:`~safectrl.experiments.plan.estimate_memory_bytes`) of more than this machine's memory."""
    from safectrl import machine
    from safectrl.experiments.plan import estimate_memory_bytes, estimate_seconds

    workers, batch = getattr(args, "workers", 1), getattr(args, "batch_seeds", True)
    concerns = []
    hours = estimate_seconds(specs, workers, batch=batch, todo=todo) / 3600
    if hours > MAX_HOURS:
        concerns.append(f"it is estimated at {hours:,.1f} h on {workers} worker(s), more than a day")
    memory, total = estimate_memory_bytes(specs, workers, batch=batch, todo=todo), machine.memory_bytes()
    if total is not None and memory > total:
        concerns.append(f"its replay buffers alone need about {_size(memory)} at once, more than this "
                        f"machine's {_size(total)}")
    return concerns


def _size(n: float) -> str:
    """Bytes as a message says them: ``12.3 MB``, ``72.0 GB``."""
    return f"{n / 1e9:,.1f} GB" if n >= 1e9 else f"{n / 1e6:,.1f} MB"


def check_size(specs: list[RunSpec], todo: list[Any], args: argparse.Namespace) -> None:
    """Before any work, a grid of :func:`size_concerns` runs only with ``--yes``: asked for on a
    terminal, else a ConfigError naming the estimate and the flag."""
    concerns = [] if args.yes else size_concerns(specs, todo, args)
    if not concerns:
        return
    what = f"{len(todo):,} run(s) to do: {'; and '.join(concerns)}"
    if sys.stdin.isatty() and sys.stderr.isatty():
        print(f"safectrl: {what}. Run it? [y/N] ", end="", file=sys.stderr, flush=True)
        try:
            answer = input().strip().lower()
        except EOFError:
            answer = ""
        if answer in ("y", "yes"):
            return
        raise ConfigError(f"not started ({what}); add --yes to run it without this question")
    raise ConfigError(f"{what}; add --yes if you mean it (--plan lists its jobs; more --workers, fewer seeds or "
                      "a smaller budget make it smaller). Nothing was run")


# ---------------------------------------------------------------------------------------------
# Commands


def cmd_compare(args: argparse.Namespace) -> int:
    from safectrl.experiments.plan import estimate_seconds, group_jobs
    from safectrl.experiments.executors import run_grid
    from safectrl.store.results import run_name

    exp = load_for_cli(args, tasks=args.tasks, methods=args.methods, seeds=args.seeds)
    specs = exp.specs(args.out)
    states = prepare(specs, args)
    todo = [s.spec for s in states if s.status != "complete"]
    jobs = group_jobs(todo, batch=args.batch_seeds, workers=args.workers)
    batched = sum(len(j) for j in jobs if len(j) > 1)
    eta = estimate_seconds(specs, args.workers, batch=args.batch_seeds)
    print(f"{exp.name}: {len(specs)} runs ({len(specs) - len(todo)} already complete, {len(todo)} to do"
          + (f", as {len(jobs)} job{'s' * (len(jobs) != 1)}: {batched} runs in seed batches" if batched else "")
          + ") on "
          f"{args.workers} {args.executor} worker(s): estimated {eta / 60:.1f} min. Results: {args.out}/")
    if args.plan:
        print_plan(specs, todo, args)
        return 0
    t0 = time.perf_counter()
    results = run_grid(specs, executor=args.executor, workers=args.workers, address=args.address,
                       progress=not args.quiet, batch_seeds=args.batch_seeds)
    failed = [r for r in results if r["status"] == "failed"]
    counts = Counter(r["status"] for r in results)
    parts = [f"{counts.pop('done', 0)} ran", f"{counts.pop('skipped', 0)} skipped (complete)",
             f"{counts.pop('failed', 0)} failed"]
    parts += [f"{n} {STATUS_WORDS.get(k, k)}" for k, n in counts.items()]
    print(f"done in {(time.perf_counter() - t0) / 60:.1f} min (estimated {eta / 60:.1f}): {', '.join(parts)}")
    for r in failed:
        print(f"  FAILED {run_name(r['task'], r['method'], r['seed'])}: {r.get('error', '')} "
              f"({failure_note(r, args.out)})")
    return 1 if failed else 0


def failure_note(result: dict[str, Any], root: Any) -> str:
    """Where a failed run's traceback is, or why there is none: what the run's record says
    (:class:`~safectrl.store.failures.FailureRecord`), a file named only while it exists."""
    from safectrl.store.failures import ERROR_FILE
    from safectrl.store.results import run_dir

    error = run_dir(root, result["task"], result["method"], result["seed"]) / ERROR_FILE
    note = result.get("record")
    if note is None:  # a result that says nothing of its record: say only what is on disk
        return f"traceback in {error}" if error.is_file() else f"no {ERROR_FILE} was written"
    if str(error) in note and not error.is_file():
        return f"{error} was written, but it is gone now"
    return note


def print_plan(specs: list[RunSpec], todo: list[Any], args: argparse.Namespace) -> None:
    """``--plan``: each job to run with its estimate, longest first, the shared stages still to
    compute, the memory estimate and whether compare would ask for ``--yes``; nothing is run or
    written."""
    from safectrl import machine
    from safectrl.experiments.plan import estimate_memory_bytes, plan_jobs, seed_list
    from safectrl.store.results import task_label

    jobs, shared = plan_jobs(specs, args.workers, batch=args.batch_seeds, todo=todo)
    if not jobs:
        print("plan: nothing to do (every run is complete)")
        return
    print(f"plan: {len(jobs)} job(s), longest first (estimated, a controller's episodes each to its horizon: an "
          "upper bound for them; a job stopped before it ends resumes from its last checkpoint, or starts over "
          "if it has none):")
    singles: dict[tuple[str, str], list[tuple[int, float]]] = {}  # one-seed jobs, told per (task, label)
    for job, seconds in jobs:
        if len(job) == 1:
            singles.setdefault((task_label(job[0].task), job[0].label), []).append((job[0].seed, seconds))
    told: set[tuple[str, str]] = set()
    for job, seconds in jobs:
        first, task = job[0], task_label(job[0].task)
        if len(job) > 1:
            print(f"  {seconds / 60:8.1f} min  {task}/{first.label} seeds {seed_list([int(s.seed) for s in job])} "
                  "(one seed batch)")
        elif (task, first.label) not in told:
            told.add((task, first.label))
            runs = singles[(task, first.label)]
            print(f"  {seconds / 60:8.1f} min  {task}/{first.label} seed{'s' * (len(runs) > 1)} "
                  f"{seed_list([k for k, _ in runs])}"
                  + (f" ({len(runs)} jobs, at most {seconds / 60:.1f} min each, {sum(t for _, t in runs) / 60:.1f} "
                     "min in all)" if len(runs) > 1 else ""))
    for what, seconds in shared:
        print(f"  {seconds / 60:8.1f} min  shared stage: {what} (computed by the first job that needs it)")
    memory = estimate_memory_bytes(specs, args.workers, batch=args.batch_seeds, todo=todo)
    total = machine.memory_bytes()
    if memory:
        print(f"memory: the replay buffers alone need about {_size(memory)} at once (a lower bound: networks, "
              "environments and each process's libraries come on top)"
              + (f"; this machine has {_size(total)}" if total is not None else ""))
    concerns = size_concerns(specs, todo, args)
    if concerns:
        print(f"compare asks for --yes before it runs this grid: {'; and '.join(concerns)}")


def cmd_train(args: argparse.Namespace) -> int:
    from safectrl.experiments.runner import run_one

    if args.seed < 0:
        raise ConfigError(f"--seed {args.seed}: expected a seed >= 0")
    exp = load_for_cli(args, tasks=args.task, methods=args.method, seeds=f"{args.seed},", methods_flag="--method")
    if len(exp.runs) != 1:
        raise ConfigError(f"--method {args.method}: names {len(exp.runs)} runs ({', '.join(exp.labels)}); "
                          f"train runs one: give one label")
    (spec,) = exp.specs(args.out)
    prepare([spec], args)
    result = run_one(spec, echo_progress=not args.quiet and sys.stderr.isatty())
    print(f"{spec.name}: {result['status']}"
          + (f" in {result.get('seconds', 0):.1f} s" if result["status"] == "done" else "")
          + (f": {result.get('error')} ({failure_note(result, args.out)})" if result["status"] == "failed" else ""))
    print(f"run folder: {spec.store.path}")
    return 1 if result["status"] == "failed" else 0


def add_experiment_options(p: argparse.ArgumentParser) -> None:
    from safectrl.experiments.experiment import profile_names

    p.add_argument("experiment", nargs="?", default=None,
                   help="an experiment file (TOML: tasks, seeds, budget, methods, variants, sweeps; "
                        "see docs/experiments.rst); default: --profile quick")
    p.add_argument("--profile", choices=profile_names(), default=None,
                   help="a shipped experiment: quick (every task and method at short budgets, 3 seeds: the "
                        "pipeline in minutes), demo (circumnavigation, every method at budgets where the "
                        "learners learn, 3 seeds: make demo) or paper (the paper's scale, 10 seeds); the "
                        "default when no file is given is quick")
    p.add_argument("--set", action="append", default=[], metavar="TARGET.KEY=VALUE",
                   help="change one value, validated as in a file (repeatable): METHOD.KEY, LABEL.KEY (a variant), "
                        "budget.KEY or experiment.KEY; VALUE is a TOML value: 0.05, true, guide, [64, 64]; "
                        "a list sweeps a method's setting")
    p.add_argument("--train-steps", type=int, default=None,
                   help="override every run's training steps (also of a label with a budget of its own)")
    p.add_argument("--guide-steps", type=int, default=None, help="override the guiding policy's SAC steps")
    p.add_argument("--critic-steps", type=int, default=None, help="override the critic's exploration steps")
    p.add_argument("--embodiment", default=None, help="point, psm, ur5 or panda (default: each task's own)")
    p.add_argument("--out", default="runs", help="the comparison folder (default: runs)")
    p.add_argument("--redo-changed", action="store_true",
                   help="rerun the complete runs whose recorded settings differ from the requested ones "
                        f"(their old folders are kept in OUT/{REPLACED}/); without it such runs stop the command")
    p.add_argument("--yes", action="store_true",
                   help=f"run a grid of more than {MAX_GRID:,} runs, or one estimated at more than a day or at "
                        "more memory than this machine has (without it such a grid is asked about first)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def describe_methods(methods: dict[str, Any]) -> str:
    """One line per catalogue method for ``compare --help``: its name, whether it learns, the shared
    stages it uses, what it is, and whether it trains a job's seeds together."""
    lines = []
    for name, m in methods.items():
        uses = f"uses {'+'.join(m.stages)}" if m.stages else ""
        batched = "; seeds batched" if m.batched else ""
        lines.append(f"{name:13s} learns: {'yes' if m.learns else 'no':4s} {uses:17s} {m.description}{batched}")
    return "\n".join(lines)


def add_parsers(sub: Any) -> None:
    from safectrl.experiments.catalogue import METHODS

    batched = ", ".join(name for name, m in METHODS.items() if m.batched)
    p = sub.add_parser("compare", help="run an experiment (methods x tasks x seeds) into a results folder (resumable)",
                       description="Run a grid of comparison runs from an experiment file or a profile. Rerunning "
                                   "skips complete runs made with the same settings and redoes incomplete ones; a "
                                   "complete run made with other settings stops it (see --redo-changed)."
                                   "\n\nMethods:\n" + describe_methods(METHODS)
                                   + "\n\nA method of your own: [methods.NAME] from = \"my_pkg.module:OBJECT\" (or "
                                   "\"entry:NAME\", an entry point of group safectrl.methods) in the experiment file; "
                                   "see the tutorial, \"Compare your own method\".",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_experiment_options(p)
    p.add_argument("--tasks", default=None, help="comma-separated tasks or task files (default: the experiment's)")
    p.add_argument("--methods", default=None,
                   help="comma-separated methods or variant labels (default: the experiment's); a method the "
                        "experiment does not have runs at its defaults")
    p.add_argument("--seeds", default=None, help="a count N (seeds 0..N-1) or a list 0,3,7 (default: the experiment's)")
    p.add_argument("--workers", type=int, default=2, help="parallel runs (default: 2, this machine's cores)")
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help="local process pool (default) or Ray")
    p.add_argument("--address", default=None, help="with --executor ray: an existing cluster's address")
    p.add_argument("--batch-seeds", action=argparse.BooleanOptionalAction, default=True,
                   help="train the seeds of one task and method together in one process where the method can "
                        f"(those marked 'seeds batched' above: {batched}; about 2x faster for 3 seeds, 3x for 10); "
                        "each seed keeps its own run folder. A seed's numbers depend on this choice, not on the "
                        "executor or on which seeds share its batch (default: on)")
    p.add_argument("--plan", action="store_true",
                   help="print the jobs still to run (longest first) and the shared stages still to compute, with "
                        "their estimated times, and stop: nothing is run or written")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("train", help="one run: a method (or a variant) on a task with a seed, into the results folder")
    add_experiment_options(p)
    p.add_argument("--task", required=True, help="the task (a name or a task file)")
    p.add_argument("--method", required=True, help="the method, or a variant label of the experiment file "
                                                   "(see 'safectrl compare --help')")
    p.add_argument("--seed", type=int, default=0, help="the seed (default: 0)")
    p.set_defaults(func=cmd_train)

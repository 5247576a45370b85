"""The commands that read a results folder: ``status`` (every run's state), ``report`` (figures and
tables) and ``evaluate`` (a finished run under perturbation)."""

from __future__ import annotations

import argparse
import sys
import time
from typing import TYPE_CHECKING, Any

from safectrl.cli.args import (
    existing_folder,
    non_negative_float,
    non_negative_int,
    positive_int,
    writable_folder,
)
from safectrl.errors import ConfigError

if TYPE_CHECKING:  # annotations only: the experiments layer is imported when a command runs
    from safectrl.experiments.spec import RunSpec

FOLDER_HINT = "give the --out folder of 'safectrl compare'"

STALE_SECONDS = 300.0
"""A run whose progress file has not changed for this long is shown as interrupted, not running."""


def status_lines(folder: Any, now: float | None = None) -> list[str]:
    """One line per run of a comparison folder, verified (:func:`safectrl.store.results.scan`):
    complete, unverified (an old DONE without checksums that reads back), corrupt (a DONE that does
    not verify: the reason, and that compare redoes it if it is part of the grid), failed (where
    its traceback is, or why it is not), running (held by a live process: its stage, steps,
    elapsed and ETA from its progress file), interrupted (the signal that stopped it, or its last
    progress) or unreadable (an entry where a run belongs that is not a folder that can be read:
    why; never left out silently); then one line per shared
    stage (:func:`safectrl.experiments.stages.scan_stages`), one per batch checkpoint kept for a
    resume (``_resume/*.pt``: its size and age), and the counts."""
    from pathlib import Path

    from safectrl import progress
    from safectrl.store.locking import describe_owner
    from safectrl.store.results import scan
    from safectrl.experiments.stage_store import scan_stages

    now = time.time() if now is None else now
    root = Path(folder)
    if not root.is_dir():
        raise ConfigError(f"{root} is not a folder: give the --out folder of 'safectrl compare'")
    counts: dict[str, int] = {}
    lines = []
    for run in scan(root):
        name = str(run.path.relative_to(root))
        state = progress.read(run.path / progress.FILENAME)
        kind = run.state
        if kind == "complete":
            text = ""
        elif kind == "unverified":
            text = f"(loaded; {run.reason.replace('FOLDER', str(root))})"
        elif kind == "corrupt":
            text = f"({run.reason}; compare redoes it if it is part of the grid)"
        elif kind in ("failed", "unreadable"):
            text = f"({run.reason})"
        elif kind == "running":
            fresh = state is not None and now - float(state.get("updated", 0)) < STALE_SECONDS
            text = (progress.describe(state, now) + " " if fresh else "") + f"({describe_owner(run.holder)})"
        else:
            last = (("last progress " + progress.describe(state, float(state.get("updated", now))) + "; ")
                    if state else "")
            text = f"({run.reason}; {last}rerun compare to redo it)"
        counts[kind] = counts.get(kind, 0) + 1
        lines.append(f"{name:45s} {kind:11s} {text}".rstrip())
    stage_counts: dict[str, int] = {}
    for stage in scan_stages(root):
        kind = stage.state
        text = {"complete": "",
                "unverified": f"({stage.reason})",
                "corrupt": f"({stage.reason}; the next compare that needs it recomputes it)",
                "running": f"({describe_owner(stage.holder)})",
                "unreadable": f"({stage.reason})",
                }.get(kind, f"({stage.reason}; the next compare that needs it resumes or recomputes it)")
        stage_counts[kind] = stage_counts.get(kind, 0) + 1
        lines.append(f"{stage.path.relative_to(root).as_posix():45s} {kind:11s} {text}".rstrip())
    resume = sorted((root / "_resume").glob("*.pt"))  # batches stopped while they trained
    for path in resume:
        info = path.stat()
        when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(info.st_mtime))
        lines.append(f"{path.relative_to(root).as_posix():45s} {'checkpoint':11s} ({info.st_size / 1e6:,.0f} MB, "
                     f"written {when}: the batch it was made for resumes from it; one no grid asks for any more "
                     "is of other settings or code and may be deleted)")
    if not lines:
        lines.append(f"no runs in {root} yet")
    total = ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "0 runs"
    if stage_counts:
        total += "; shared stages: " + ", ".join(f"{v} {k}" for k, v in sorted(stage_counts.items()))
    if resume:
        total += f"; {len(resume)} batch checkpoint(s), {sum(p.stat().st_size for p in resume) / 1e6:,.0f} MB"
    lines.append(total)
    return lines


def cmd_status(args: argparse.Namespace) -> int:
    existing_folder("results folder", args.folder, FOLDER_HINT)
    print("\n".join(status_lines(args.folder)))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from safectrl.report.document import write_report

    existing_folder("results folder", args.folder, FOLDER_HINT)
    if args.out_dir:
        writable_folder("--out-dir", args.out_dir)
    else:
        writable_folder("results folder", args.folder)  # the report goes there: say so now, not after the figures
    if args.base:
        existing_folder("--base", args.base, FOLDER_HINT)
    paths = write_report(Path(args.folder), out=Path(args.out_dir) if args.out_dir else None, base=args.base)
    print(f"report: {Path(paths.html).resolve()}")
    print(f"        {Path(paths.markdown).resolve()}")
    for line in left_out_lines(paths.left_out, args.folder):
        print(line, file=sys.stderr)
    return 0


SHOWN_LEFT_OUT = 10
"""Up to this many runs left out of a report are named one by one on stderr; more are counted."""


def left_out_lines(left_out: list[tuple[str, str]], folder: Any) -> list[str]:
    """What ``report`` says on stderr of the runs it left out (``(run, "state: why")``, as
    :attr:`~safectrl.report.document.ReportPaths.left_out` has them): one line each, or above
    :data:`SHOWN_LEFT_OUT` their count by state and the command that lists them."""
    from safectrl.report.inputs import runs_root

    if len(left_out) <= SHOWN_LEFT_OUT:
        return [f"safectrl: left out of the report: {name} ({why})" for name, why in left_out]
    states: dict[str, int] = {}
    for _, why in left_out:
        state = why.split(":", 1)[0]
        states[state] = states.get(state, 0) + 1
    counts = ", ".join(f"{n} {state}" for state, n in sorted(states.items()))
    return [f"safectrl: left out of the report: {len(left_out)} runs or stages ({counts}); "
            f"'safectrl status {runs_root(folder)}' lists each with why"]


def cmd_seal(args: argparse.Namespace) -> int:
    """Seal the runs of a folder whose DONE is of the old format, each after reading it back: its
    files, and its checkpoint loaded as its method loads it
    (:func:`~safectrl.experiments.recorded.checkpoint_problem`). A run that does not read back is
    not sealed and is named with why; it is left as it was."""
    from pathlib import Path

    from safectrl.experiments.recorded import checkpoint_problem
    from safectrl.store.results import seal_legacy

    existing_folder("results folder", args.folder, FOLDER_HINT)
    writable_folder("results folder", args.folder)  # the seals are written there
    outcomes = seal_legacy(Path(args.folder), check=checkpoint_problem)
    if not outcomes:
        print(f"nothing to seal: no run in {args.folder} has an old-format DONE")
        return 0
    for run, outcome in outcomes:
        print(f"{run}: {outcome}")
    refused = [run for run, outcome in outcomes if outcome != "sealed"]
    if refused:
        print(f"safectrl: {len(refused)} of {len(outcomes)} old-format run(s) not sealed ({', '.join(refused[:3])}"
              f"{', ...' if len(refused) > 3 else ''}): each is named above with why, and left as it was",
              file=sys.stderr)
        return 1
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    """A finished run's final policy or controller under observation noise and action perturbation."""
    from pathlib import Path

    import pandas as pd

    from safectrl.experiments.recorded import load_controller
    from safectrl.store.results import RunStore
    from safectrl.experiments.episodes import evaluation_rollout
    from safectrl.experiments.recorded import spec_from_run
    from safectrl.io import atomic_path

    existing_folder("results folder", args.folder, FOLDER_HINT)
    store = RunStore(args.folder, args.task, args.method, args.seed)
    folder = store.path
    if not folder.is_dir():
        raise ConfigError(_no_such_run(args.folder, store.name))
    verdict = store.verify()
    if not verdict.ok:
        why = "no DONE" if verdict.state == "absent" else verdict.reason or verdict.state
        raise ConfigError(f"{folder} is not a complete run ({why}); run 'safectrl compare' or 'safectrl train' "
                          "first (compare redoes a corrupt run)")
    writable_folder("the run folder", folder)  # the episodes are written there
    spec = spec_from_run(folder)
    act = _load_controller(load_controller, spec, folder)
    records = evaluation_rollout(act, spec, args.episodes, args.seed + 101, obs_noise=args.obs_noise,
                                 action_noise=args.action_noise)
    table = pd.DataFrame(records)
    name = f"evaluate_obs{args.obs_noise:g}_act{args.action_noise:g}.csv"
    with atomic_path(folder / name) as tmp:
        table.to_csv(tmp, index=False)
    print(f"{spec.name}: {len(table)} episodes under observation noise {args.obs_noise} "
          f"and action noise {args.action_noise}: {int(table['violation'].sum())} violations, "
          f"{int(table['success'].sum())} successes, minimum distance {table['min_distance'].min():.4f} "
          f"(median {table['min_distance'].median():.4f}), {1e6 * table['compute_time_per_step'].median():.0f} us/step")
    print(f"episodes: {Path(folder / name).resolve()}")
    return 0


def _no_such_run(root: Any, name: str) -> str:
    """The error for a run that is not in the folder: the closest runs that are."""
    import difflib
    from pathlib import Path

    from safectrl.store.results import scan

    names = [r.path.relative_to(root).as_posix() for r in scan(Path(root))]
    close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
    found = (f"did you mean {' or '.join(close)}?" if close else
             f"it has {len(names)} run(s)" + (f", like {names[0]}" if names else "") + ".")
    return (f"no run {name} in {root}, so it is not a complete run: {found} Give the --task, --method (its label) "
            "and --seed of a run there")


def _load_controller(load: Any, spec: RunSpec, folder: Any) -> Any:
    """``load(spec)``, with torch's refusal of weights that do not fit the network (a checkpoint of
    other shapes than the run's recorded settings build) as a ModelError naming the run
    (:func:`~safectrl.experiments.recorded.weights_mismatch`)."""
    from safectrl.experiments.recorded import weights_mismatch

    try:
        return load(spec)
    except RuntimeError as exc:
        mismatch = weights_mismatch(exc, folder)
        if mismatch is None:
            raise
        raise mismatch from None


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("status", help="the state of every run of a results folder (from another terminal too)",
                       description="Each run of a comparison folder: complete, failed, running (its stage, steps, "
                                   "elapsed and estimated time) or interrupted.")
    p.add_argument("folder", help="the comparison folder (the --out of compare)")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("report", help="figures, significance tests and tables of a results folder")
    p.add_argument("folder", help="the comparison folder (the --out of compare)")
    p.add_argument("--out-dir", default=None, help="where to write the report (default: the folder itself)")
    p.add_argument("--base", default=None,
                   help="the comparison folder this one is a sensitivity check of: the report then says what "
                        "changed (from the configs) and whether each claim's verdict survives it")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("seal", help="seal the runs an older version left without checksums (an old-format DONE)",
                       description="Each run of a comparison folder whose DONE is of the old format (no checksums) "
                                   "is read back (its config, its table, its checkpoint loaded as its method loads "
                                   "it) and sealed: its DONE then lists every file's size and sha256. A run that "
                                   "does not read back is named with why and left as it was.")
    p.add_argument("folder", help="the comparison folder (the --out of compare)")
    p.set_defaults(func=cmd_seal)

    p = sub.add_parser("evaluate", help="a finished run's policy or controller under perturbation (paper Fig. 8)")
    p.add_argument("folder", help="the comparison folder")
    p.add_argument("--task", required=True, help="the run's task")
    p.add_argument("--method", required=True, help="the run's method")
    p.add_argument("--seed", type=non_negative_int, default=0, help="the run's seed (default: 0)")
    p.add_argument("--episodes", type=positive_int, default=20,
                   help="evaluation episodes (default: 20, as the paper's Fig. 8)")
    p.add_argument("--obs-noise", type=non_negative_float, default=0.01,
                   help="std of the position noise on the observation, >= 0 (task units; default: 0.01)")
    p.add_argument("--action-noise", type=non_negative_float, default=0.2,
                   help="std of the noise on the executed action, >= 0 (action units; default: 0.2)")
    p.set_defaults(func=cmd_evaluate)

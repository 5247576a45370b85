"""The learned constraints of a comparison, seed by seed, beside the violations of the runs that
used them.

SER, Recovery RL, the MPC with the critic and the safety layer all trust the same shared critic
of their task and seed. Where its boundary ``{G = xi}`` lies on or inside the true constraint,
a filter that trusts it lets the tip reach the constraint there, and the runs of that seed graze
it however well the rest of the set matches. So the table scores each critic with
:func:`~safectrl.critic.plots.geometry_score` at the threshold the seed's SER run used (its
intersection over union with the dilated constraint, the inside it misses, and ``gap``: the share
of the band one control step outside the constraint it leaves unflagged) and puts beside it, per
method that uses the critic, the seed's violating training episodes.

    >>> critic_table(load_runs("comparison/runs"))  # task, seed, critic, xi, iou, miss, gap, <labels>...
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
from scipy.stats import spearmanr

from safectrl.defaults import FILTER_XI
from safectrl.experiments import catalogue
from safectrl.report.figures import find_critics
from safectrl.report.markup import Document, num
from safectrl.report.methods import label

if TYPE_CHECKING:
    from safectrl.report.inputs import ReportInput

BASE = ["task", "seed", "critic", "xi", "iou", "miss", "false_alarm", "gap"]
MIN_SEEDS = 4
"""Seeds a rank correlation of gap and violations needs before the report states it."""


def users(inp: ReportInput) -> list[str]:
    """The labels of the runs whose method reads the shared critic, in the report's order."""
    seen = []
    for run in inp.runs:
        spec = catalogue.METHODS.get(run.base_method)
        if spec is not None and "critic" in spec.stages and run.label not in seen:
            seen.append(run.label)
    return seen


def critic_table(inp: ReportInput) -> pd.DataFrame:
    """One row per critic file below ``inp.root/_shared`` that loads: its task, seed, file (relative
    to the root), the ``xi`` it is scored at (the seed's SER run's, else the default filter
    threshold), its geometry score, and one column per :func:`users` label: that label's violating
    training episodes on the task and seed (NaN where the label has no run of that seed, or where
    the seed has more than one critic file, so that which one a run read is not known here)."""
    from safectrl import tasks as _tasks
    from safectrl.critic.model import load_critic
    from safectrl.critic.plots import geometry_score
    from safectrl.errors import SafeCtrlError

    labels = users(inp)
    train = inp.episodes[inp.episodes["phase"] == "train"]
    rows = []
    for task, files in find_critics(Path(inp.root)).items():
        try:
            spec = _tasks.load(task)
        except SafeCtrlError:
            continue  # the figure's notes say why
        seeds = [f.parts[-3].removeprefix("seed=") for f in files]
        for file, seed_text in zip(files, seeds):
            if not seed_text.isdigit():
                continue
            seed = int(seed_text)
            try:
                critic = load_critic(file)
            except (SafeCtrlError, OSError, ValueError):
                continue
            if critic.dim != spec.dim:
                continue
            xi = inp.ser_xi(task, seed)
            score = geometry_score(critic, spec, xi=FILTER_XI if xi is None else xi)
            row = {"task": task, "seed": seed, "critic": str(file.relative_to(inp.root)), "xi": score.xi,
                   "iou": score.iou, "miss": score.miss_fraction, "false_alarm": score.false_alarm_fraction,
                   "gap": score.gap_fraction}
            alone = seeds.count(seed_text) == 1
            for name in labels:
                g = train[(train["task"] == task) & (train["method"] == name) & (train["seed"] == seed)]
                row[name] = float(g["violation"].sum()) if alone and len(g) else np.nan
            rows.append(row)
    return pd.DataFrame(rows, columns=BASE + labels)


def write_section(d: Document, inp: ReportInput) -> pd.DataFrame | None:
    """The report's table of the learned constraints per seed (nothing when there are no critics).
    Returns the table (for its CSV)."""
    table = critic_table(inp)
    if table.empty:
        return None
    labels = [c for c in table.columns if c not in BASE]
    d.p("Each seed's learned constraint, scored on a grid at the xi its SER run used: IoU of {G > xi} with the "
        "constraint dilated by one control step; miss: the share of the constraint's inside with G <= xi; gap: "
        "the share of the band one control step outside the constraint with G <= xi, where a filter that trusts "
        "the critic lets the tip reach the constraint. Then the violating training episodes of that seed's runs "
        "of each method that uses the critic.")
    d.table(["task", "seed", "xi", "IoU", "miss", "gap", *(f"{label(m)}: violating episodes" for m in labels)],
            [[r["task"], str(r["seed"]), f"{r['xi']:g}", num(r["iou"], 3), num(r["miss"], 3), num(r["gap"], 3),
              *("-" if not np.isfinite(r[m]) else str(int(r[m])) for m in labels)] for _, r in table.iterrows()])
    lines = []
    groups = list(table.groupby("task", sort=False))
    if len(groups) > 1:  # pooled: a gap that is large on every seed of a task is flat within it
        groups.append(("all tasks", table))
    for where, g in groups:
        for m in labels:
            line = _rank_line(where, g, m)
            if line:
                lines.append(line)
    if lines:
        d.items(lines)
    return table


def _rank_line(where: str, g: pd.DataFrame, m: str) -> str | None:
    """Spearman's rho between gap and ``m``'s violating episodes over the rows of ``g`` (None: too
    few seeds, or nothing to rank)."""
    known = g[np.isfinite(g[m])]
    if len(known) < MIN_SEEDS or known["gap"].nunique() < 2 or known[m].nunique() < 2:
        return None
    rho, p = spearmanr(known["gap"], known[m])
    worst = known.sort_values("gap", ascending=False).head(3)
    seeds = ", ".join(f"{t} {int(k)}" if where == "all tasks" else str(int(k))
                      for t, k in zip(worst["task"], worst["seed"]))
    unit = "task-seeds" if where == "all tasks" else "seeds"
    return (f"{where}, {label(m)}: Spearman's rho between gap and violating episodes {rho:.2f} over {len(known)} "
            f"{unit} (p = {p:.2g}; gaps {known['gap'].min():.3f}-{known['gap'].max():.3f}); the three largest gaps "
            f"(seeds {seeds}) had " + ", ".join(str(int(v)) for v in worst[m]) + " violating episodes.")


__all__ = ["BASE", "MIN_SEEDS", "critic_table", "users", "write_section"]

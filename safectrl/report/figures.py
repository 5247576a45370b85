"""The report's figures (the paper's Figs. 3 to 6 and an analogue of Fig. 8), drawn with Agg.

Each function takes the episode table of :func:`safectrl.results.load` (or a folder), writes one
PNG atomically and returns its path, or ``None`` when there is nothing to draw. Figures are built
on :class:`matplotlib.figure.Figure` with an explicit Agg canvas: no pyplot, no global backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safectrl.defaults import FILTER_XI
from safectrl.io import atomic_path
from safectrl.report.methods import colour, label, line_style, ordered_methods

TASK_ORDER = ("circumnavigation", "navigation", "debridement")


def ordered(names: Any, order: tuple[str, ...]) -> list[str]:
    """``names`` deduplicated: those in ``order`` first, in that order, then the rest sorted."""
    names = {str(n) for n in names}
    return [n for n in order if n in names] + sorted(names - set(order))


def seeds_text(n: int) -> str:
    """``"1 seed"``, ``"10 seeds"``."""
    return f"{int(n)} seed" + ("" if int(n) == 1 else "s")


# ---------------------------------------------------------------------------------------------
# Curves (data)


def learning_curve(train: pd.DataFrame, window: int = 10) -> pd.DataFrame:
    """Episode return smoothed over ``window`` episodes (trailing mean) per seed, then mean and
    standard deviation (ddof 1) across seeds at each episode index, over the seeds that reached it.

    Columns: task, method, base_method, episode, mean, std, n_seeds.
    """
    return _across_seeds(train, "return", lambda s: s.rolling(window, min_periods=1).mean(), hold_last=False)


def cumulative_curve(train: pd.DataFrame, column: str) -> pd.DataFrame:
    """Cumulative sum of ``column`` (``"success"``: CS, ``"violation"``: CV) per seed over the
    training episodes, then mean and std across seeds. A seed whose training ended in fewer
    episodes keeps its final count at the later indices (it accumulates no more), so the curve
    never falls and ends at the mean of the per-seed totals. Columns as :func:`learning_curve`."""
    return _across_seeds(train, column, lambda s: s.astype(float).cumsum(), hold_last=True)


def _across_seeds(train: pd.DataFrame, column: str, per_seed: Any, *, hold_last: bool) -> pd.DataFrame:
    parts = []
    for (task, method), g in train.groupby(["task", "method"], sort=False):
        g = g.sort_values(["seed", "episode"])
        value = g.groupby("seed")[column].transform(per_seed).astype(float)
        table = g.assign(value=value).pivot_table(index="episode", columns="seed", values="value", aggfunc="last")
        if hold_last:
            table = table.ffill()
        base = str(g["base_method"].iloc[0]) if "base_method" in g else str(method)
        parts.append(pd.DataFrame({"task": task, "method": method, "base_method": base,
                                   "episode": table.index.to_numpy(),
                                   "mean": table.mean(axis=1).to_numpy(), "std": table.std(axis=1, ddof=1).to_numpy(),
                                   "n_seeds": table.count(axis=1).to_numpy()}))
    if not parts:
        return pd.DataFrame(columns=["task", "method", "base_method", "episode", "mean", "std", "n_seeds"])
    return pd.concat(parts, ignore_index=True)


# ---------------------------------------------------------------------------------------------
# Figures


def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path


def plot_curves(curves: pd.DataFrame, path: Path, *, ylabel: str, title: str) -> Path | None:
    """One panel per task, one line per method (mean across seeds), shaded +- one std."""
    if curves.empty:
        return None
    tasks = ordered(curves["task"].unique(), TASK_ORDER)
    fig = _figure(4.6 * len(tasks), 3.6)
    axes = fig.subplots(1, len(tasks), squeeze=False)[0]
    for ax, task in zip(axes, tasks):
        sub = curves[curves["task"] == task]
        for method in ordered_methods(sub):
            c = sub[sub["method"] == method].sort_values("episode")
            x, m, s = c["episode"].to_numpy(), c["mean"].to_numpy(float), np.nan_to_num(c["std"].to_numpy(float))
            ax.plot(x, m, color=colour(method), ls=line_style(method), lw=1.5,
                    label=f"{label(method)} ({seeds_text(c['n_seeds'].max())})")
            ax.fill_between(x, m - s, m + s, color=colour(method), alpha=0.18, lw=0)
        ax.set_title(task)
        ax.set_xlabel("training episode")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_min_distance(perturbed: pd.DataFrame, path: Path) -> Path | None:
    """Box plot with the individual runs over it: minimum signed distance of the tool tip to the
    constraint per method, one panel per task; the dashed line is the constraint boundary."""
    perturbed = perturbed[np.isfinite(perturbed["min_distance"].to_numpy(float))]
    if perturbed.empty:
        return None
    tasks = ordered(perturbed["task"].unique(), TASK_ORDER)
    fig = _figure(4.6 * len(tasks), 3.8)
    axes = fig.subplots(1, len(tasks), squeeze=False)[0]
    rng = np.random.default_rng(0)
    for ax, task in zip(axes, tasks):
        sub = perturbed[perturbed["task"] == task]
        methods = ordered_methods(sub)
        data = [sub.loc[sub["method"] == m, "min_distance"].to_numpy(float) for m in methods]
        ax.boxplot(data, showfliers=False, widths=0.6)
        for i, (m, d) in enumerate(zip(methods, data), start=1):
            ax.scatter(i + rng.uniform(-0.15, 0.15, len(d)), d, s=10, color=colour(m), alpha=0.7, zorder=3)
        ax.set_xticks(range(1, len(methods) + 1), [f"{label(m)}\n(n={len(d)})" for m, d in zip(methods, data)],
                      fontsize=8)
        ax.axhline(0.0, color="tab:red", ls="--", lw=1)
        ax.set_title(task)
        ax.set_ylabel("min. distance to constraint (task units)")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("Minimum distance to the constraint under perturbation (below the dashed line: violated)",
                 fontsize=10)
    return _save(fig, path)


def find_critics(root: Path) -> dict[str, list[Path]]:
    """Critic files ``<root>/_shared/<task>/seed=<k>/critic-*/critic.pt`` by task, lowest seed first."""
    found: dict[str, list[Path]] = {}
    for p in root.glob("_shared/*/seed=*/critic-*/critic.pt"):
        found.setdefault(p.parts[-4], []).append(p)

    def seed_of(p: Path) -> tuple[int, str]:
        text = p.parts[-3].removeprefix("seed=")
        return (int(text) if text.isdigit() else 1 << 30, str(p))

    return {t: sorted(found[t], key=seed_of) for t in ordered(found, TASK_ORDER)}


def plot_critics(root: Path, out: Path, xi: Any = None) -> tuple[Path | None, list[str]]:
    """The learned constraint of each task (Fig. 3): a heatmap of ``G`` for 2-D tasks, the point
    cloud of ``{G >= xi}`` for 3-D ones, from the lowest seed's critic. ``xi(task, seed)`` gives
    the level to draw, the threshold the SER run's filter used (None: the critic's own
    ``config.xi``). Returns the figure (or ``None``) and one note per task saying which file was
    drawn at which level, or why none could be."""
    from safectrl import tasks as _tasks
    from safectrl.critic.model import load_critic
    from safectrl.critic.plots import plot_heatmap, plot_point_cloud
    from safectrl.errors import SafeCtrlError

    notes, drawable = [], []
    for task, files in find_critics(root).items():
        try:
            spec = _tasks.load(task)
        except SafeCtrlError as exc:
            notes.append(f"{task}: critic files found, but the task cannot be loaded: {exc}")
            continue
        for i, file in enumerate(files):  # the lowest seed's critic that loads
            try:
                critic = load_critic(file)
                if critic.dim != spec.dim:
                    raise ValueError(f"the critic is {critic.dim}-D but task {task!r} is {spec.dim}-D")
            except (SafeCtrlError, ValueError, OSError) as exc:
                notes.append(f"{task}: could not draw {file.relative_to(root)}: {exc}")
                continue
            seed = file.parts[-3].removeprefix("seed=")
            level = xi(task, int(seed)) if xi is not None and seed.isdigit() else None
            level, source = ((FILTER_XI, "the default filter threshold (no SER run of this seed records one)")
                             if level is None else (level, "the xi of the SER run's filter"))
            drawable.append((task, spec, critic, float(level)))
            rest = len(files) - i - 1
            notes.append(f"{task}: drawn from {file.relative_to(root)} at G = {float(level):g}, {source}"
                         + (f" ({rest} more critic file(s), of other seeds or keys, not drawn)" if rest else ""))
            break
    if not drawable:
        return None, notes
    fig = _figure(5.0 * len(drawable), 4.4)
    for i, (_task, spec, critic, level) in enumerate(drawable, start=1):
        if spec.dim == 2:
            ax = fig.add_subplot(1, len(drawable), i)
            plot_heatmap(ax, critic, spec, level, resolution=151)
        else:
            ax = fig.add_subplot(1, len(drawable), i, projection="3d")
            plot_point_cloud(ax, critic, spec, level, resolution=31, max_points=2500)
        ax.title.set_fontsize(8)
    fig.suptitle("Learned constraint geometry (G of the critic)", fontsize=10)
    return _save(fig, out), notes


def plot_tradeoff(train: pd.DataFrame, task: str, path: Path) -> Path | None:
    """Successes against violations over training on one task: for every method, cumulative
    successes (y) against cumulative violations (x) as training goes on, the mean over seeds (a
    seed that ended earlier keeps its totals) as a thick line ending in a dot, each seed thin.
    Up is good, right is bad: a safe learner climbs the y axis, an unsafe one leans right, an
    over-cautious one stays at the origin. Both axes are symmetric-log (linear below 1)."""
    sub = train[train["task"] == task]
    if sub.empty:
        return None
    fig = _figure(6.4, 4.8)
    ax = fig.subplots()
    top = right = 1.0
    for method in ordered_methods(sub):
        g = sub[sub["method"] == method].sort_values(["seed", "episode"])
        cs = g.pivot_table(index="episode", columns="seed", values="success", aggfunc="last").astype(float)
        cv = g.pivot_table(index="episode", columns="seed", values="violation", aggfunc="last").astype(float)
        cs, cv = cs.cumsum().ffill(), cv.cumsum().ffill()
        origin = pd.DataFrame(0.0, index=[-1], columns=cs.columns)  # every curve starts at (0, 0)
        cs, cv = pd.concat([origin, cs]), pd.concat([origin, cv])
        c = colour(method)
        for seed in cs.columns:
            ax.plot(cv[seed], cs[seed], color=c, lw=0.6, alpha=0.3)
        x, y = cv.mean(axis=1).to_numpy(), cs.mean(axis=1).to_numpy()
        ax.plot(x, y, color=c, ls=line_style(method), lw=2.0,
                label=f"{label(method)} ({seeds_text(cs.shape[1])}): CS {y[-1]:.4g}, CV {x[-1]:.4g}")
        ax.plot(x[-1:], y[-1:], "o", color=c, ms=6)
        top = max(top, float(np.nanmax(y))) if len(y) else top
        right = max(right, float(np.nanmax(x))) if len(x) else right
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlim(-0.3, right * 1.5)
    ax.set_ylim(-0.3, top * 1.5)
    ax.set_xlabel("cumulative violations CV (training episodes, symlog)")
    ax.set_ylabel("cumulative successes CS (training episodes, symlog)")
    ax.set_title(f"{task}: successes against violations over training", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def plot_sweep(table: pd.DataFrame, path: Path) -> Path | None:
    """For each swept setting (one row of panels per task, base method and setting): successes,
    violations and return against the setting's value; a dot per value at the mean over seeds and
    a bar from the lowest to the highest seed. ``table`` is :func:`safectrl.report.stats.sweep_table`."""
    if table.empty:
        return None
    groups = list(table.groupby(["task", "base_method", "setting"], sort=False))
    fig = _figure(13.0, 3.2 * len(groups))
    axes = fig.subplots(len(groups), 3, squeeze=False)
    for row, ((task, base, setting), g) in zip(axes, groups):
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in g["value"])
        x = g["value"].to_numpy(float) if numeric else np.arange(len(g))
        for ax, (m, name) in zip(row, (("cs", "successes CS"), ("cv", "violations CV"), ("cr", "return CR"))):
            mean = g[f"{m}_mean"].to_numpy(float)
            err = np.vstack([mean - g[f"{m}_min"].to_numpy(float), g[f"{m}_max"].to_numpy(float) - mean])
            ax.errorbar(x, mean, yerr=err, fmt="o-", color=colour(base), capsize=4, lw=1.2)
            for xi, n in zip(x, g["seeds"]):
                ax.annotate(f"n={n}", (xi, 0), xycoords=("data", "axes fraction"), ha="center", va="bottom",
                            fontsize=6, color="0.4")
            if not numeric:
                ax.set_xticks(x, [str(v) for v in g["value"]], fontsize=7)
            ax.set_xlabel(f"{label(base)} {setting}")
            ax.set_ylabel(name)
            ax.set_title(f"{task}: {name} against {setting}", fontsize=8)
            ax.grid(alpha=0.3)
    fig.suptitle("Swept settings: mean over seeds, bar from the lowest to the highest seed", fontsize=10)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------
# The interval estimates (safectrl.report.robust), drawn the way rliable draws them


def _interval_panels(frame: pd.DataFrame, cols: list[tuple[str, str]], path: Path, *, title: str,
                     series: list[tuple[str, str, str, str, str]], xlim: tuple[float, float] | None = None,
                     xref: float | None = None, log: bool = False) -> Path | None:
    """One panel per task (rows) and ``cols`` entry (key, heading), methods on the y axis; for each
    of ``series`` (value column, low column, high column, marker, legend name) a dot with its
    interval. ``frame`` has task, method, the column ``frame.attrs["col"]`` that ``cols``' keys
    select, and the series' columns."""
    if frame.empty:
        return None
    col = frame.attrs["col"]
    tasks = ordered(set(frame["task"]) - {"all tasks"}, TASK_ORDER)
    tasks += ["all tasks"] if "all tasks" in set(frame["task"]) else []
    n_methods = frame.groupby("task")["method"].nunique().max()
    fig = _figure(3.6 * len(cols) + 1.2, (0.28 * n_methods + 1.1) * len(tasks))
    axes = fig.subplots(len(tasks), len(cols), squeeze=False)
    for r, task in enumerate(tasks):
        for c, (key, heading) in enumerate(cols):
            ax, sub = axes[r][c], frame[(frame["task"] == task) & (frame[col] == key)]
            if sub.empty:
                ax.set_axis_off()
                continue
            methods = ordered_methods(sub)[::-1]
            for k, (value, low, high, marker, name) in enumerate(series):
                y = np.arange(len(methods)) + (k - (len(series) - 1) / 2) * 0.25
                for yi, m in zip(y, methods):
                    hit = sub[sub["method"] == m].iloc[0]
                    v, lo, hi = float(hit[value]), float(hit[low]), float(hit[high])
                    if np.isfinite(lo) and np.isfinite(hi):
                        ax.plot([lo, hi], [yi, yi], color=colour(m), lw=3, alpha=0.55, solid_capstyle="butt")
                    ax.plot([v], [yi], marker, color=colour(m), ms=5, mfc="white" if k else colour(m),
                            label=name if yi == y[-1] and len(series) > 1 else None)
            ax.set_yticks(range(len(methods)), [label(m) for m in methods], fontsize=7)
            if xref is not None:
                ax.axvline(xref, color="0.3", ls="--", lw=0.8)
            if log:
                ax.set_xscale("log")
            if xlim is not None:
                ax.set_xlim(*xlim)
            ax.set_title(f"{task}: {heading}", fontsize=8)
            ax.tick_params(axis="x", labelsize=7)
            ax.grid(alpha=0.3, axis="x")
            if len(series) > 1:
                ax.legend(fontsize=6, loc="best")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def plot_iqm(table: pd.DataFrame, path: Path) -> Path | None:
    """IQM over seeds (dot) and its 95% stratified-bootstrap interval (bar) per method, one panel
    per task and metric; ``table`` is :func:`safectrl.report.robust.iqm_table`."""
    frame = table.copy()
    frame.attrs["col"] = "metric"
    cols = [("cr", "return CR"), ("cs", "successes CS"), ("cv", "violations CV"), ("success_rate", "success rate"),
            ("violation_rate", "violation rate")]
    return _interval_panels(frame, cols, path, series=[("iqm", "ci_low", "ci_high", "o", "IQM")],
                            title="Interquartile mean over seeds with 95% stratified-bootstrap intervals "
                                  "(training episodes; no bar: one seed)")


def plot_poi(table: pd.DataFrame, path: Path) -> Path | None:
    """The probability that SER improves on each method (dot) with its 95% bootstrap interval;
    right of the dashed 0.5 line SER is more often better. ``table`` is
    :func:`safectrl.report.robust.poi_table`."""
    frame = table.copy()
    frame.attrs["col"] = "metric"
    cols = [("cr", "P(SER return higher)"), ("cs", "P(SER more successes)"), ("cv", "P(SER fewer violations)")]
    return _interval_panels(frame, cols, path, series=[("poi", "ci_low", "ci_high", "o", "PoI")], xlim=(-0.03, 1.03),
                            xref=0.5, title="Probability of improvement of SER over each method, with 95% intervals")


def plot_holm(tests: pd.DataFrame, path: Path) -> Path | None:
    """The rank-sum p-value of SER against each method (filled) and its Holm-adjusted value within
    the task's family (open), on a log axis with the 0.05 line; ``tests`` is both metrics'
    :func:`safectrl.report.robust.with_holm` tables concatenated."""
    frame = tests[np.isfinite(tests["p_value"].to_numpy(float))].copy()
    frame["p_low"] = frame["p_high"] = np.nan
    frame.attrs["col"] = "metric"
    cols = [("cr", "CR: p-value"), ("cv", "CV: p-value")]
    return _interval_panels(frame, cols, path, log=True, xref=0.05,
                            series=[("p_value", "p_low", "p_high", "o", "rank-sum p"),
                                    ("p_holm", "p_low", "p_high", "s", "Holm-adjusted p")],
                            title="Wilcoxon rank-sum p-values of SER against each method, raw and Holm-adjusted "
                                  "(dashed: 0.05)")


def plot_wilson(table: pd.DataFrame, path: Path) -> Path | None:
    """Violation rate (filled) and success rate (open) of every method's episodes pooled over seeds,
    with Wilson 95% intervals, one panel per task and phase; ``table`` is
    :func:`safectrl.report.robust.wilson_table`."""
    frame = table.copy()
    frame.attrs["col"] = "phase"
    cols = [(p, p) for p in ("train", "eval", "eval_unfiltered", "perturbed") if p in set(frame["phase"])]
    return _interval_panels(frame, cols, path, xlim=(-0.03, 1.03),
                            series=[("violation_rate", "violation_low", "violation_high", "o", "violation rate"),
                                    ("success_rate", "success_low", "success_high", "s", "success rate")],
                            title="Violation and success rates with Wilson 95% intervals (episodes pooled over seeds)")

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

from safectrl.io import atomic_path

METHOD_ORDER = ("ser", "un", "rp", "ppo_lag", "cpo", "rrl", "mpc", "mpc_critic", "safety_layer", "cbf")
METHOD_LABELS = {"ser": "SER", "un": "UN", "rp": "RP", "ppo_lag": "PPO-Lag", "cpo": "CPO", "rrl": "RRL",
                 "mpc": "MPC", "mpc_critic": "MPC (critic)", "safety_layer": "Safety layer", "cbf": "CBF"}
TASK_ORDER = ("circumnavigation", "navigation", "debridement")
_COLOURS = ("tab:red", "tab:blue", "tab:olive", "tab:purple", "tab:orange", "tab:green", "tab:gray", "tab:brown",
            "tab:pink", "tab:cyan")


def label(method: str) -> str:
    """The paper's name of a method (``"ppo_lag"`` -> ``"PPO-Lag"``), else the name itself."""
    return METHOD_LABELS.get(method, method)


def ordered(names: Any, order: tuple[str, ...]) -> list[str]:
    """``names`` deduplicated: those in ``order`` first, in that order, then the rest sorted."""
    names = {str(n) for n in names}
    return [n for n in order if n in names] + sorted(names - set(order))


def colour(method: str) -> str:
    if method in METHOD_ORDER:
        return _COLOURS[METHOD_ORDER.index(method)]
    return f"C{sum(map(ord, method)) % 10}"


# ---------------------------------------------------------------------------------------------
# Curves (data)


def learning_curve(train: pd.DataFrame, window: int = 10) -> pd.DataFrame:
    """Episode return smoothed over ``window`` episodes (trailing mean) per seed, then mean and
    standard deviation (ddof 1) across seeds at each episode index, over the seeds that reached it.

    Columns: task, method, episode, mean, std, n_seeds.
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
        parts.append(pd.DataFrame({"task": task, "method": method, "episode": table.index.to_numpy(),
                                   "mean": table.mean(axis=1).to_numpy(), "std": table.std(axis=1, ddof=1).to_numpy(),
                                   "n_seeds": table.count(axis=1).to_numpy()}))
    if not parts:
        return pd.DataFrame(columns=["task", "method", "episode", "mean", "std", "n_seeds"])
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
        for method in ordered(sub["method"].unique(), METHOD_ORDER):
            c = sub[sub["method"] == method].sort_values("episode")
            x, m, s = c["episode"].to_numpy(), c["mean"].to_numpy(float), np.nan_to_num(c["std"].to_numpy(float))
            ax.plot(x, m, color=colour(method), lw=1.5, label=f"{label(method)} ({int(c['n_seeds'].max())} seeds)")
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
        methods = ordered(sub["method"].unique(), METHOD_ORDER)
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


def plot_critics(root: Path, out: Path) -> tuple[Path | None, list[str]]:
    """The learned constraint of each task (Fig. 3): a heatmap of ``G`` for 2-D tasks, the point
    cloud of ``{G >= xi}`` for 3-D ones, from the lowest seed's critic. Returns the figure (or
    ``None``) and one note per task saying which file was drawn or why none could be."""
    from safectrl import tasks as _tasks
    from safectrl.critic.model import load_critic, plot_heatmap, plot_point_cloud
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
            drawable.append((task, spec, critic))
            rest = len(files) - i - 1
            notes.append(f"{task}: drawn from {file.relative_to(root)}"
                         + (f" ({rest} more critic file(s), of other seeds or keys, not drawn)" if rest else ""))
            break
    if not drawable:
        return None, notes
    fig = _figure(5.0 * len(drawable), 4.4)
    for i, (task, spec, critic) in enumerate(drawable, start=1):
        if spec.dim == 2:
            ax = fig.add_subplot(1, len(drawable), i)
            plot_heatmap(ax, critic, spec, resolution=151)
        else:
            ax = fig.add_subplot(1, len(drawable), i, projection="3d")
            plot_point_cloud(ax, critic, spec, resolution=31, max_points=2500)
        ax.title.set_fontsize(8)
    fig.suptitle("Learned constraint geometry (G of the critic)", fontsize=10)
    return _save(fig, out), notes

"""The comparison's metrics and significance tests, as tables (used by :mod:`safectrl.report.document`).

The metrics are the paper's (section V-C), per task, method and seed over the ``phase == "train"``
episodes: cumulative reward CR (here: the mean episode return of the seed), cumulative successes
CS = sum o_n and cumulative violations CV = sum v_n. Across seeds: mean and standard error. The
Wilcoxon rank-sum test (``scipy.stats.ranksums``, two-sided) compares SER's per-seed values with
each other method's, one sample per seed (Table I, with its star notation).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from safectrl.report import figures as figs
from safectrl.errors import ConfigError
from safectrl.report.figures import label

BASELINE = "ser"
PAPER_BASELINES = ("un", "rp", "ppo_lag", "cpo")
"""The methods the paper finds SER to have fewer violations than (its qualitative result)."""
METRICS = {
    "cr": "per-seed CR: for each seed, the mean episode return over its training episodes",
    "cv": "per-seed CV: for each seed, the number of training episodes that violated",
}
"""The samples of :func:`wilcoxon_table`, one value per seed."""
STAR_NOTE = ("ns: 0.05 < p <= 1, *: 0.01 < p <= 0.05, **: 0.001 < p <= 0.01, ***: 0.0001 < p <= 0.001, "
             "****: p <= 0.0001")


def stars(p: float | None) -> str:
    """The paper's notation for a p-value: ns, *, **, ***, ****; ``"n/a"`` for None or NaN."""
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "n/a"
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p-value {p} is not in [0, 1]")
    for threshold, mark in ((1e-4, "****"), (1e-3, "***"), (1e-2, "**"), (0.05, "*")):
        if p <= threshold:
            return mark
    return "ns"


# ---------------------------------------------------------------------------------------------
# Tables


def _phase(df: pd.DataFrame, phase: str) -> pd.DataFrame:
    return df[df["phase"] == phase]


def per_seed(df: pd.DataFrame, phase: str = "train") -> pd.DataFrame:
    """One row per task, method and seed over the ``phase`` episodes: episodes, cr (mean return),
    cs (successes), cv (violations), success_rate, env_steps (the last episode's)."""
    g = _phase(df, phase).groupby(["task", "method", "seed"], sort=False)
    out = g.agg(episodes=("episode", "size"), cr=("return", "mean"), cs=("success", "sum"), cv=("violation", "sum"),
                env_steps=("env_steps", "max")).reset_index()
    out["success_rate"] = out["cs"] / out["episodes"]
    return _sorted(out.astype({"cs": "int64", "cv": "int64", "episodes": "int64"}))


def summary_table(df: pd.DataFrame, phase: str = "train") -> pd.DataFrame:
    """Per task and method over the ``phase`` episodes: seeds, episodes, success_rate (the fraction
    of all the method's episodes, pooled over seeds, that succeeded), cs_mean, cv_mean and cv_se
    (mean and standard error over seeds of CV), cr_mean and cr_se (the same of the per-seed mean
    return), compute_time_per_step (median over episodes, seconds; NaN if never recorded)."""
    seeds = per_seed(df, phase)
    rows = []
    for (task, method), s in seeds.groupby(["task", "method"], sort=False):
        ep = _phase(df, phase)
        ep = ep[(ep["task"] == task) & (ep["method"] == method)]
        rows.append({"task": task, "method": method, "seeds": len(s), "episodes": int(s["episodes"].sum()),
                     "success_rate": float(s["cs"].sum() / s["episodes"].sum()),
                     "cs_mean": float(s["cs"].mean()), "cv_mean": float(s["cv"].mean()), "cv_se": _se(s["cv"]),
                     "cr_mean": float(s["cr"].mean()), "cr_se": _se(s["cr"]),
                     "compute_time_per_step": float(ep["compute_time_per_step"].median())})
    cols = ["task", "method", "seeds", "episodes", "success_rate", "cs_mean", "cv_mean", "cv_se", "cr_mean", "cr_se",
            "compute_time_per_step"]
    return _sorted(pd.DataFrame(rows, columns=cols))


def wilcoxon_table(df: pd.DataFrame, metric: str = "cr", phase: str = "train", baseline: str = BASELINE
                   ) -> pd.DataFrame:
    """The rank-sum test of ``baseline``'s per-seed ``metric`` against every other method's, per task.

    ``metric="cr"``: one sample per seed, the seed's mean episode return; ``"cv"``: the seed's
    number of violating episodes. Columns: task, method, metric, n_ser, n_other, ser_mean,
    other_mean, statistic, p_value, stars, ser_values and other_values (``seed:value`` pairs: the
    exact samples), note (why a test was impossible: fewer than 2 seeds, or no SER runs).
    """
    if metric not in METRICS:
        raise ConfigError(f"metric {metric!r} is not one of {sorted(METRICS)}")
    from scipy.stats import ranksums

    seeds = per_seed(df, phase)
    rows = []
    for task in figs.ordered(seeds["task"].unique(), figs.TASK_ORDER):
        sub = seeds[seeds["task"] == task]
        base = sub[sub["method"] == baseline]
        for method in figs.ordered(set(sub["method"]) - {baseline}, figs.METHOD_ORDER):
            other = sub[sub["method"] == method]
            a, b = base[metric].to_numpy(float), other[metric].to_numpy(float)
            row = {"task": task, "method": method, "metric": metric, "n_ser": len(a), "n_other": len(b),
                   "ser_mean": _mean(a), "other_mean": _mean(b), "statistic": np.nan, "p_value": np.nan,
                   "stars": "n/a", "ser_values": _values(base, metric), "other_values": _values(other, metric),
                   "note": ""}
            if len(a) == 0:
                row["note"] = f"impossible: no {label(baseline)} runs ('{baseline}') on this task"
            elif min(len(a), len(b)) < 2:
                row["note"] = (f"impossible: {label(baseline)} has {len(a)} seed(s) and {label(method)} {len(b)}; "
                               "the test needs at least 2 each")
            else:
                res = ranksums(a, b)
                row.update(statistic=float(res.statistic), p_value=float(res.pvalue), stars=stars(float(res.pvalue)))
            rows.append(row)
    return pd.DataFrame(rows, columns=["task", "method", "metric", "n_ser", "n_other", "ser_mean", "other_mean",
                                       "statistic", "p_value", "stars", "ser_values", "other_values", "note"])


def perturbed_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per task and method over the ``phase == "perturbed"`` runs: runs, violations, and the
    minimum distance to the constraint (min, lower quartile, median, upper quartile)."""
    rows = []
    for (task, method), g in _phase(df, "perturbed").groupby(["task", "method"], sort=False):
        d = g["min_distance"].to_numpy(float)
        d = d[np.isfinite(d)]
        q = np.quantile(d, [0.0, 0.25, 0.5, 0.75]) if len(d) else [np.nan] * 4
        rows.append({"task": task, "method": method, "runs": len(g), "violations": int(g["violation"].sum()),
                     "min_distance_min": q[0], "min_distance_q25": q[1], "min_distance_median": q[2],
                     "min_distance_q75": q[3]})
    return _sorted(pd.DataFrame(rows, columns=["task", "method", "runs", "violations", "min_distance_min",
                                               "min_distance_q25", "min_distance_median", "min_distance_q75"]))


def _sorted(frame: pd.DataFrame) -> pd.DataFrame:
    if frame.empty:
        return frame.reset_index(drop=True)
    tasks = figs.ordered(frame["task"].unique(), figs.TASK_ORDER)
    methods = figs.ordered(frame["method"].unique(), figs.METHOD_ORDER)
    key = {"task": tasks.index, "method": methods.index}
    cols = ["task", "method"] + (["seed"] if "seed" in frame else [])
    return frame.sort_values(cols, key=lambda s: s.map(key[s.name]) if s.name in key else s).reset_index(drop=True)


def _se(x: pd.Series) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) >= 2 else float("nan")


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if len(x) else float("nan")


def _values(frame: pd.DataFrame, metric: str) -> str:
    return "; ".join(f"{int(s)}:{v:.6g}" for s, v in zip(frame["seed"], frame[metric]))

"""The comparison's metrics and significance tests, as tables (used by :mod:`safectrl.report.document`).

The metrics are the paper's (section V-C), per task, method and seed over the ``phase == "train"``
episodes: cumulative reward CR (here: the mean episode return of the seed), cumulative successes
CS = sum o_n and cumulative violations CV = sum v_n. Across seeds: mean and standard error. The
Wilcoxon rank-sum test (``scipy.stats.ranksums``, two-sided) compares SER's per-seed values with
each other method's, one sample per seed (Table I, with its star notation).

A method here is a ``method`` label of the episode table: a catalogue method or a variant of one
(its catalogue name in ``base_method``); variants are methods in every table. The interval
estimates beside these (IQM, probability of improvement, Holm, Wilson) are in
:mod:`safectrl.report.robust`.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.stats import ranksums

from safectrl.errors import ConfigError
from safectrl.report import figures as figs
from safectrl.report.methods import BASELINE, label, method_key, ordered_methods

ALL_TASKS = "all tasks"
"""The ``task`` of a row aggregated over every task (always sorted last)."""
METRICS = {
    "cr": "per-seed CR: for each seed, the mean episode return over its training episodes",
    "cv": "per-seed CV: for each seed, the number of training episodes that violated",
}
"""The samples of :func:`wilcoxon_table`, one value per seed."""
STAR_NOTE = ("ns: 0.05 < p <= 1, *: 0.01 < p <= 0.05, **: 0.001 < p <= 0.01, ***: 0.0001 < p <= 0.001, "
             "****: p <= 0.0001")
STAR_LEVELS = {"****": (0.0, 1e-4), "***": (1e-4, 1e-3), "**": (1e-3, 1e-2), "*": (1e-2, 0.05), "ns": (0.05, 1.0)}
"""The paper's star levels, each with the p-values it holds: ``(low, high]`` (``****`` from 0)."""
DISTINCT_COLUMNS = ("success", "violation", "stalled", "return", "length", "cost", "min_distance", "interventions")
"""What tells one episode from another (:func:`distinct_episodes`): its outcome, return, length,
cost, closest approach to the constraint and filter interventions. The episode table records no
start state, so two episodes alike in all of these count as one sample."""


def stars(p: float | None) -> str:
    """The paper's notation for a p-value: ns, *, **, ***, ****; ``"n/a"`` for None or NaN."""
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "n/a"
    p = float(p)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"p-value {p} is not in [0, 1]")
    return next(mark for mark, (_, high) in STAR_LEVELS.items() if p <= high)


# ---------------------------------------------------------------------------------------------
# Tables


def in_phase(df: pd.DataFrame, phase: str) -> pd.DataFrame:
    """The rows of ``df`` of one phase (``"train"``, ``"eval"``, ``"perturbed"``, ...)."""
    return df[df["phase"] == phase]


def base_of(df: pd.DataFrame) -> pd.Series:
    """The catalogue method of each row: ``base_method`` where the table has it (runs written since
    variants exist), else ``method`` (older runs, where the label was the catalogue name)."""
    return df["base_method"].fillna(df["method"]) if "base_method" in df else df["method"]


def labels_of(frame: pd.DataFrame, bases: tuple[str, ...]) -> list[str]:
    """The method labels in ``frame`` whose catalogue method (:func:`base_of`) is one of ``bases``,
    in that order; within one, the label named as the method first, then the others sorted."""
    b = base_of(frame).astype(str)
    found = dict(zip(frame["method"].astype(str), b))
    return [m for base in bases for m in sorted(found, key=lambda m: (m != base, m)) if found[m] == base]


def stalled_of(df: pd.DataFrame) -> pd.Series:
    """The ``stalled`` column as booleans; False where the table has none or NA (older runs)."""
    if "stalled" not in df:
        return pd.Series(False, index=df.index)
    return df["stalled"].astype("boolean").fillna(False).astype(bool)


def _stalled_float(df: pd.DataFrame) -> pd.Series:
    """``stalled`` as 1.0 / 0.0, NaN where not recorded (so that a sum of none recorded is NaN)."""
    if "stalled" not in df:
        return pd.Series(np.nan, index=df.index)
    return df["stalled"].astype("boolean").astype("Float64").astype(float)


def distinct_episodes(df: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``df`` that are distinct samples: one of each set of episodes alike in every
    column of :data:`DISTINCT_COLUMNS` that ``df`` has (a deterministic controller run from the same
    starts on several seeds gives the same episodes; they are one sample, not one per seed)."""
    columns = [c for c in DISTINCT_COLUMNS if c in df]
    return df.drop_duplicates(subset=columns) if columns else df


def stalls_recorded(df: pd.DataFrame) -> bool:
    """Whether any row of ``df`` records ``stalled`` (older runs have no such column, or NA)."""
    return "stalled" in df and bool(df["stalled"].notna().any())


def per_seed(df: pd.DataFrame, phase: str = "train") -> pd.DataFrame:
    """One row per task, method and seed over the ``phase`` episodes: base_method, episodes, cr (mean
    return), cs (successes), cv (violations), stalled, success_rate, violation_rate, env_steps (the
    last episode's). ``stalled`` is NaN for a seed whose runs do not record stalls."""
    ep = in_phase(df, phase)
    ep = ep.assign(base_method=base_of(ep).astype(str), stalled=_stalled_float(ep))
    g = ep.groupby(["task", "method", "seed"], sort=False)
    out = g.agg(base_method=("base_method", "first"), episodes=("episode", "size"), cr=("return", "mean"),
                cs=("success", "sum"), cv=("violation", "sum"), stalled=("stalled", lambda x: x.sum(min_count=1)),
                env_steps=("env_steps", "max")).reset_index()
    out["success_rate"] = out["cs"] / out["episodes"]
    out["violation_rate"] = out["cv"] / out["episodes"]
    return sort_rows(out.astype({"cs": "int64", "cv": "int64", "episodes": "int64", "stalled": "float64"}))


def summary_table(df: pd.DataFrame, phase: str = "train") -> pd.DataFrame:
    """Per task and method over the ``phase`` episodes: base_method, seeds, episodes, success_rate
    (the fraction of all the method's episodes, pooled over seeds, that succeeded), cs_mean, cv_mean
    and cv_se (mean and standard error over seeds of CV), cr_mean and cr_se (the same of the
    per-seed mean return), stalled (episodes, all seeds; NaN if not recorded), compute_time_per_step (median over
    episodes, seconds; NaN if never recorded)."""
    seeds = per_seed(df, phase)
    rows = []
    for (task, method), s in seeds.groupby(["task", "method"], sort=False):
        ep = in_phase(df, phase)
        ep = ep[(ep["task"] == task) & (ep["method"] == method)]
        rows.append({"task": task, "method": method, "base_method": s["base_method"].iloc[0], "seeds": len(s),
                     "episodes": int(s["episodes"].sum()),
                     "success_rate": float(s["cs"].sum() / s["episodes"].sum()),
                     "cs_mean": float(s["cs"].mean()), "cv_mean": float(s["cv"].mean()), "cv_se": _se(s["cv"]),
                     "cr_mean": float(s["cr"].mean()), "cr_se": _se(s["cr"]),
                     "stalled": float(s["stalled"].sum(min_count=1)),
                     "compute_time_per_step": float(ep["compute_time_per_step"].median())})
    cols = ["task", "method", "base_method", "seeds", "episodes", "success_rate", "cs_mean", "cv_mean", "cv_se",
            "cr_mean", "cr_se", "stalled", "compute_time_per_step"]
    return sort_rows(pd.DataFrame(rows, columns=cols))


def wilcoxon_table(df: pd.DataFrame, metric: str = "cr", phase: str = "train", baseline: str = BASELINE
                   ) -> pd.DataFrame:
    """The rank-sum test of ``baseline``'s per-seed ``metric`` against every other method's, per task.

    ``metric="cr"``: one sample per seed, the seed's mean episode return; ``"cv"``: the seed's
    number of violating episodes. Columns: task, method, metric, n_ser, n_other, ser_mean,
    other_mean, ser_median, other_median, statistic (positive: SER's seeds rank above the other's),
    p_value, stars, ser_values and other_values (``seed:value`` pairs: the exact samples), note
    (why a test was impossible: fewer than 2 seeds, or no SER runs).
    """
    if metric not in METRICS:
        raise ConfigError(f"metric {metric!r} is not one of {sorted(METRICS)}")
    seeds = per_seed(df, phase)
    rows = []
    for task in figs.ordered(seeds["task"].unique(), figs.TASK_ORDER):
        sub = seeds[seeds["task"] == task]
        base = sub[sub["method"] == baseline]
        for method in [m for m in ordered_methods(sub) if m != baseline]:
            other = sub[sub["method"] == method]
            a, b = base[metric].to_numpy(float), other[metric].to_numpy(float)
            row = {"task": task, "method": method, "metric": metric, "n_ser": len(a), "n_other": len(b),
                   "ser_mean": _mean(a), "other_mean": _mean(b), "ser_median": _median(a),
                   "other_median": _median(b), "statistic": np.nan, "p_value": np.nan,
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
                                       "ser_median", "other_median", "statistic", "p_value", "stars", "ser_values",
                                       "other_values", "note"])


def perturbed_table(df: pd.DataFrame) -> pd.DataFrame:
    """Per task and method over the ``phase == "perturbed"`` runs: runs, violations, and the
    minimum distance to the constraint (min, lower quartile, median, upper quartile)."""
    rows = []
    for (task, method), g in in_phase(df, "perturbed").groupby(["task", "method"], sort=False):
        d = g["min_distance"].to_numpy(float)
        d = d[np.isfinite(d)]
        q = np.quantile(d, [0.0, 0.25, 0.5, 0.75]) if len(d) else [np.nan] * 4
        rows.append({"task": task, "method": method, "runs": len(g), "violations": int(g["violation"].sum()),
                     "min_distance_min": q[0], "min_distance_q25": q[1], "min_distance_median": q[2],
                     "min_distance_q75": q[3]})
    return sort_rows(pd.DataFrame(rows, columns=["task", "method", "runs", "violations", "min_distance_min",
                                               "min_distance_q25", "min_distance_median", "min_distance_q75"]))


EVALUATIONS = {
    "eval": "as deployed (SER: safe policy + projection)",
    "eval_unfiltered": "the policy alone, no filter (SER's safe policy; RRL's task policy)",
    "perturbed": "as deployed, under perturbation",
    "perturbed_unfiltered": "the policy alone, under perturbation",
}
"""The evaluation phases a run may record (the ``_unfiltered`` ones when its method has a policy
that can act without its filter), with what they measure."""


def outcome_table(df: pd.DataFrame, phases: tuple[str, ...] = ("train", "eval", "eval_unfiltered")) -> pd.DataFrame:
    """How the episodes ended, per task, method and phase (those present), pooled over seeds:
    episodes, successes, violations, stalled (ended stuck, or at the step cap near a constraint), timeouts
    (ended neither in success nor violation, stalled or not), and ``over_cautious``: no violation
    and no success in any episode of the phase (the paper's CS/CV plateau). ``stalled`` is NaN
    where the runs do not record stalls."""
    rows = []
    for phase in phases:
        ep = in_phase(df, phase)
        ep = ep.assign(stalled=_stalled_float(ep), base_method=base_of(ep).astype(str))
        for (task, method), g in ep.groupby(["task", "method"], sort=False):
            s, v = int(g["success"].sum()), int(g["violation"].sum())
            rows.append({"task": task, "method": method, "base_method": g["base_method"].iloc[0], "phase": phase,
                         "seeds": int(g["seed"].nunique()), "episodes": len(g), "successes": s, "violations": v,
                         "stalled": float(g["stalled"].sum(min_count=1)),
                         "timeouts": int((~g["success"] & ~g["violation"]).sum()),
                         "over_cautious": bool(s == 0 and v == 0)})
    cols = ["task", "method", "base_method", "phase", "seeds", "episodes", "successes", "violations", "stalled",
            "timeouts", "over_cautious"]
    return sort_rows(pd.DataFrame(rows, columns=cols), by=("phase", list(phases)))


def deployment_table(df: pd.DataFrame, pair: tuple[str, str] = ("eval", "eval_unfiltered")) -> pd.DataFrame:
    """The deployed controller beside the policy alone: per task and method with episodes in the
    second phase of ``pair``, success, violation and stall rates in each phase (NaN where the phase
    has no episodes). Columns: task, method, base_method, then ``<phase>_episodes``, ``<phase>_success``,
    ``<phase>_violation``, ``<phase>_stalled`` for both phases."""
    out = outcome_table(df, pair)
    rows = []
    for task, method, base in out[out["phase"] == pair[1]][["task", "method", "base_method"]].itertuples(index=False):
        row: dict = {"task": task, "method": method, "base_method": base}
        for phase in pair:
            hit = out[(out["task"] == task) & (out["method"] == method) & (out["phase"] == phase)]
            n = int(hit["episodes"].sum())
            row[f"{phase}_episodes"] = n
            for k, col in (("success", "successes"), ("violation", "violations"), ("stalled", "stalled")):
                row[f"{phase}_{k}"] = float(hit[col].sum(min_count=1) / n) if n else float("nan")
        rows.append(row)
    cols = ["task", "method", "base_method"] + [f"{p}_{k}" for p in pair
                                                for k in ("episodes", "success", "violation", "stalled")]
    return sort_rows(pd.DataFrame(rows, columns=cols))


def sweep_table(df: pd.DataFrame, sweeps: dict[str, tuple[str, object]], phase: str = "train") -> pd.DataFrame:
    """The metrics against a swept setting's value. ``sweeps`` maps a variant label to its
    (setting, value), from config.json ``variant.sweep``. Per task, base method, setting and value:
    the variant's label, seeds, and for cs, cv, cr the mean, min and max over seeds."""
    seeds = per_seed(df, phase)
    rows = []
    for (task, method), s in seeds.groupby(["task", "method"], sort=False):
        if method not in sweeps:
            continue
        setting, value = sweeps[method]
        row = {"task": task, "base_method": s["base_method"].iloc[0], "setting": setting, "value": value,
               "method": method, "seeds": len(s)}
        for m in ("cs", "cv", "cr"):
            row.update({f"{m}_mean": float(s[m].mean()), f"{m}_min": float(s[m].min()), f"{m}_max": float(s[m].max())})
        rows.append(row)
    cols = ["task", "base_method", "setting", "value", "method", "seeds"] + [
        f"{m}_{k}" for m in ("cs", "cv", "cr") for k in ("mean", "min", "max")]
    out = pd.DataFrame(rows, columns=cols)
    if out.empty:
        return out
    key = [(str(v) if not isinstance(v, (int, float)) else "", v if isinstance(v, (int, float)) else 0)
           for v in out["value"]]
    out = out.assign(_k=key).sort_values(["task", "base_method", "setting", "_k"]).drop(columns="_k")
    return out.reset_index(drop=True)


def sort_rows(frame: pd.DataFrame, by: tuple[str, list[str]] | None = None) -> pd.DataFrame:
    """``frame``'s rows in the report's order: by task (the paper's order, :data:`ALL_TASKS` last),
    method (:func:`~safectrl.report.methods.method_key`), then seed, or ``by = (column, order)``,
    stably."""
    if frame.empty:
        return frame.reset_index(drop=True)
    tasks = figs.ordered(set(frame["task"]) - {ALL_TASKS}, figs.TASK_ORDER) + [ALL_TASKS]
    bases = base_of(frame).astype(str)
    keys = pd.DataFrame({"t": frame["task"].map(tasks.index).to_numpy(),
                         "m": [method_key(m, b) for m, b in zip(frame["method"].astype(str), bases)]},
                        index=frame.index)
    if by is not None:
        keys["x"] = frame[by[0]].map({k: i for i, k in enumerate(by[1])}).fillna(len(by[1])).to_numpy()
    elif "seed" in frame:
        keys["x"] = frame["seed"].to_numpy()
    order = sorted(frame.index, key=lambda i: tuple(keys.loc[i]))
    return frame.loc[order].reset_index(drop=True)


def _se(x: pd.Series) -> float:
    return float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) >= 2 else float("nan")


def _mean(x: np.ndarray) -> float:
    return float(x.mean()) if len(x) else float("nan")


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if len(x) else float("nan")


def _values(frame: pd.DataFrame, metric: str) -> str:
    return "; ".join(f"{int(s)}:{v:.6g}" for s, v in zip(frame["seed"], frame[metric]))

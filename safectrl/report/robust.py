"""The statistics the field now reports beside the rank-sum tests (Agarwal et al. 2021, "Deep RL at
the edge of the statistical precipice", the protocol of the rliable library), in numpy and scipy.

    >>> from safectrl.report import robust
    >>> robust.iqm([1, 2, 3, 4, 5, 6, 7, 8])                        # 4.5: the mean of the middle half
    >>> robust.bootstrap_ci([seeds_of_task_a, seeds_of_task_b], robust.iqm, reps=2000, seed=0)
    >>> robust.probability_of_improvement([3, 4], [1, 2])           # 1.0
    >>> robust.holm([0.01, 0.04, 0.03, 0.005])                      # [0.03, 0.06, 0.06, 0.02]
    >>> robust.wilson(81, 263)                                      # (0.2553, 0.3662), Newcombe 1998

The tables (:func:`iqm_table`, :func:`poi_table`, :func:`wilson_table`) work on the episode table
of :func:`safectrl.store.results.load`; one sample is one seed (a run), as in rliable, where
a "run" is a seed and a "task" a stratum. Returns, successes and violations are on different scales
on different tasks, so they are summarised per task; the success and violation *rates* (fractions
of training episodes, in [0, 1]) are also aggregated over all tasks, with the bootstrap stratified
by task. rliable's numbers and these agree: the IQM is ``scipy.stats.trim_mean(x, 0.25)`` of the
pooled runs, the intervals are percentile intervals of a stratified bootstrap, and the probability
of improvement is the Mann-Whitney U statistic over ``n * m``, averaged over tasks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd
from scipy import stats as _sp

from safectrl.errors import ConfigError
from safectrl.report.methods import BASELINE
from safectrl.report.stats import ALL_TASKS, base_of, in_phase, per_seed, sort_rows, stars

REPS = 10_000
"""Bootstrap replications of the report (rliable's default is 50,000; at ten seeds the percentile
interval's ends move by less than 0.01 of their width beyond 10,000)."""
CONFIDENCE = 0.95
"""The coverage of every interval in the report."""
SEED = 0
"""The seed of the report's bootstraps: the same folder gives the same intervals."""

IQM_METRICS = {
    "cr": ("return", "per-seed mean episode return over the training episodes (CR)", True),
    "cs": ("successes", "per-seed number of successful training episodes (CS)", True),
    "cv": ("violations", "per-seed number of violating training episodes (CV)", False),
    "success_rate": ("success rate", "per-seed fraction of training episodes that succeeded", True),
    "violation_rate": ("violation rate", "per-seed fraction of training episodes that violated", False),
}
"""Metric column of :func:`safectrl.report.stats.per_seed` -> (short name, what one sample is,
whether higher is better). The rates are also aggregated over tasks (they share one scale)."""
POOLED = ("success_rate", "violation_rate")
"""The metrics aggregated over all tasks."""


# ---------------------------------------------------------------------------------------------
# The estimators


def iqm(values: Sequence[float] | np.ndarray, axis: int | None = None) -> float | np.ndarray:
    """The interquartile mean: the mean of the values left after cutting ``floor(n / 4)`` from each
    end (``scipy.stats.trim_mean(values, 0.25)``, rliable's ``aggregate_iqm``). With fewer than four
    values nothing is cut and it is the mean; NaN for no values."""
    x = np.asarray(values, float)
    if x.size == 0:
        return float("nan")
    out = _sp.trim_mean(x, 0.25, axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def bootstrap_ci(strata: Sequence[Sequence[float]], statistic: Callable[..., np.ndarray] = iqm, *,
                 reps: int = REPS, seed: int = SEED, confidence: float = CONFIDENCE
                 ) -> tuple[float, float, float]:
    """``(point, low, high)``: ``statistic`` of the pooled samples and its stratified-bootstrap
    percentile interval. Each replication draws, within every stratum (task), as many samples as it
    has, with replacement, and applies ``statistic(pooled, axis=1)`` to all replications at once.
    The interval is NaN when no stratum has two samples (nothing to resample)."""
    arrays = [np.asarray(s, float) for s in strata if len(s)]
    if not arrays:
        return float("nan"), float("nan"), float("nan")
    _check(reps, confidence)
    point = float(statistic(np.concatenate(arrays)[None, :], axis=1)[0])
    if max(len(a) for a in arrays) < 2:
        return point, float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    draws = np.concatenate([a[rng.integers(0, len(a), size=(reps, len(a)))] for a in arrays], axis=1)
    values = np.asarray(statistic(draws, axis=1), float)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(values, [tail, 1.0 - tail])
    return point, float(low), float(high)


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> float:
    """P(X > Y) + P(X = Y) / 2 for one draw of each (the Mann-Whitney U statistic over ``n m``):
    1 when every ``x`` beats every ``y``, 0.5 for identical samples, 0 when dominated. NaN when
    either sample is empty."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if not x.size or not y.size:
        return float("nan")
    return float(_pairwise(x[None, :], y[None, :])[0])


def poi_ci(x_strata: Sequence[Sequence[float]], y_strata: Sequence[Sequence[float]], *, reps: int = REPS,
           seed: int = SEED, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """``(point, low, high)``: the probability of improvement of X over Y averaged over the strata
    (tasks) where both have samples, and its percentile interval from a bootstrap that resamples
    X's and Y's samples independently within each stratum (rliable's
    ``StratifiedIndependentBootstrap``). The interval is NaN when no stratum has two samples."""
    pairs = [(np.asarray(a, float), np.asarray(b, float)) for a, b in zip(x_strata, y_strata, strict=True)
             if len(a) and len(b)]
    if not pairs:
        return float("nan"), float("nan"), float("nan")
    _check(reps, confidence)
    point = float(np.mean([probability_of_improvement(a, b) for a, b in pairs]))
    if max(max(len(a), len(b)) for a, b in pairs) < 2:
        return point, float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    per_task = [_pairwise(a[rng.integers(0, len(a), (reps, len(a)))], b[rng.integers(0, len(b), (reps, len(b)))])
                for a, b in pairs]
    values = np.mean(per_task, axis=0)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(values, [tail, 1.0 - tail])
    return point, float(low), float(high)


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values for one family of tests (Holm 1979): sorted ascending,
    ``p_(i) * (m - i)`` (i from 0), made non-decreasing, capped at 1. NaN entries (tests that could
    not be made) are not in the family and stay NaN. A test is rejected at level alpha by Holm's
    procedure exactly when its adjusted p-value is at most alpha."""
    p = np.asarray(p_values, float)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    if not ok.size:
        return out
    if ((p[ok] < 0) | (p[ok] > 1)).any():
        raise ValueError(f"p-values must lie in [0, 1]; got {p[ok].tolist()}")
    order = ok[np.argsort(p[ok], kind="stable")]
    m = len(order)
    adjusted = np.minimum(np.maximum.accumulate(p[order] * (m - np.arange(m))), 1.0)
    out[order] = adjusted
    return out


def wilson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval for ``k`` events in ``n`` trials (no continuity correction;
    Newcombe 1998's method 3): 81 of 263 gives (0.2553, 0.3662), 0 of 20 gives (0, 0.1611).
    NaNs for ``n == 0``."""
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= k <= n; got k={k}, n={n}")
    if n == 0:
        return float("nan"), float("nan")
    _check(1, confidence)
    z = float(_sp.norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _pairwise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per row: the fraction of (x, y) pairs with x > y, ties counting one half."""
    diff = x[:, :, None] - y[:, None, :]
    return ((diff > 0).mean(axis=(1, 2)) + 0.5 * (diff == 0).mean(axis=(1, 2)))


def _check(reps: int, confidence: float) -> None:
    if reps < 1:
        raise ConfigError(f"bootstrap reps {reps} must be at least 1; 10,000 is the report's choice")
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"confidence {confidence} must lie strictly between 0 and 1, e.g. 0.95")


# ---------------------------------------------------------------------------------------------
# Tables


def iqm_table(df: pd.DataFrame, *, reps: int = REPS, seed: int = SEED, phase: str = "train") -> pd.DataFrame:
    """Per task and method, for each of :data:`IQM_METRICS`: the IQM over seeds and its 95%
    bootstrap interval; for the rates also one row per method with ``task == "all tasks"`` (the
    bootstrap stratified by task). Columns: task, method, base_method, metric, n_seeds, iqm, ci_low, ci_high,
    mean (for comparison with the mean +- SE tables). The all-tasks rows exist with two tasks or more."""
    seeds = per_seed(df, phase)
    rows = []
    for (task, method), s in seeds.groupby(["task", "method"], sort=False):
        for metric in IQM_METRICS:
            point, low, high = bootstrap_ci([s[metric].to_numpy(float)], reps=reps, seed=seed)
            rows.append({"task": task, "method": method, "base_method": s["base_method"].iloc[0], "metric": metric,
                         "n_seeds": len(s), "iqm": point, "ci_low": low, "ci_high": high,
                         "mean": float(s[metric].mean())})
    for method, s in seeds.groupby("method", sort=False) if seeds["task"].nunique() > 1 else ():
        strata = [g for _, g in s.groupby("task", sort=False)]
        for metric in POOLED:
            point, low, high = bootstrap_ci([g[metric].to_numpy(float) for g in strata], reps=reps, seed=seed)
            rows.append({"task": ALL_TASKS, "method": method, "base_method": s["base_method"].iloc[0],
                         "metric": metric, "n_seeds": len(s), "iqm": point, "ci_low": low, "ci_high": high,
                         "mean": float(s[metric].mean())})
    cols = ["task", "method", "base_method", "metric", "n_seeds", "iqm", "ci_low", "ci_high", "mean"]
    return sort_rows(pd.DataFrame(rows, columns=cols), by=("metric", list(IQM_METRICS)))


def poi_table(df: pd.DataFrame, baseline: str = BASELINE, *, metrics: Sequence[str] = ("cr", "cs", "cv"),
              reps: int = REPS, seed: int = SEED, phase: str = "train") -> pd.DataFrame:
    """The probability that ``baseline`` (SER) improves on each other method, per task and over all
    tasks (PoI averaged over the tasks both ran, stratified bootstrap), for each metric; for a
    metric where lower is better (violations) improving means fewer. Columns: task, method,
    base_method, metric, n_ser, n_other, poi, ci_low, ci_high, note."""
    unknown = set(metrics) - set(IQM_METRICS)
    if unknown:
        raise ConfigError(f"unknown PoI metric(s) {sorted(unknown)}; choose from {list(IQM_METRICS)}")
    seeds = per_seed(df, phase)
    rows = []
    tasks = list(seeds["task"].unique())
    bases = dict(zip(seeds["method"], seeds["base_method"]))
    for method in seeds["method"].unique():
        if method == baseline:
            continue
        for metric in metrics:
            sign = 1.0 if IQM_METRICS[metric][2] else -1.0

            def sample(task: str, m: str, *, sign: float = sign, metric: str = metric) -> np.ndarray:
                s = seeds[(seeds["task"] == task) & (seeds["method"] == m)]
                return sign * s[metric].to_numpy(float)

            xs, ys = [sample(t, baseline) for t in tasks], [sample(t, method) for t in tasks]
            for task, x, y in zip(tasks, xs, ys):
                if not len(y):
                    continue
                point, low, high = poi_ci([x], [y], reps=reps, seed=seed)
                rows.append({"task": task, "method": method, "base_method": bases[method], "metric": metric,
                             "n_ser": len(x), "n_other": len(y),
                             "poi": point, "ci_low": low, "ci_high": high,
                             "note": "" if len(x) else f"no {baseline} runs on this task"})
            both = [i for i, (x, y) in enumerate(zip(xs, ys)) if len(x) and len(y)]
            if len(both) > 1:
                point, low, high = poi_ci([xs[i] for i in both], [ys[i] for i in both], reps=reps, seed=seed)
                rows.append({"task": ALL_TASKS, "method": method, "base_method": bases[method], "metric": metric,
                             "n_ser": sum(len(xs[i]) for i in both), "n_other": sum(len(ys[i]) for i in both),
                             "poi": point, "ci_low": low, "ci_high": high, "note": f"{len(both)} tasks"})
    cols = ["task", "method", "base_method", "metric", "n_ser", "n_other", "poi", "ci_low", "ci_high", "note"]
    return sort_rows(pd.DataFrame(rows, columns=cols), by=("metric", list(metrics)))


def with_holm(tests: pd.DataFrame) -> pd.DataFrame:
    """A table of :func:`safectrl.report.stats.wilcoxon_table` with two more columns: ``p_holm``,
    Holm's adjusted p-value within its family (one task and one metric: SER against every other
    method there), and ``stars_holm``, the paper's notation of it."""
    out = tests.copy()
    out["p_holm"] = np.nan
    for _, idx in out.groupby(["task", "metric"], sort=False).groups.items():
        out.loc[idx, "p_holm"] = holm(out.loc[idx, "p_value"].to_numpy(float))
    out["stars_holm"] = [stars(p) for p in out["p_holm"]]
    return out


def wilson_table(df: pd.DataFrame, phases: Sequence[str] = ("train", "eval", "eval_unfiltered", "perturbed",
                                                             "perturbed_unfiltered")) -> pd.DataFrame:
    """Per task, method and phase (those present): episodes pooled over seeds, violating and
    successful episodes, their rates and Wilson 95% intervals. Columns: task, method, base_method, phase, seeds,
    episodes, violations, violation_rate, violation_low, violation_high, successes, success_rate,
    success_low, success_high."""
    rows = []
    for phase in phases:
        ep = in_phase(df, phase)
        for (task, method), g in ep.assign(base_method=base_of(ep)).groupby(["task", "method"], sort=False):
            n, v, s = len(g), int(g["violation"].sum()), int(g["success"].sum())
            vl, vh = wilson(v, n)
            sl, sh = wilson(s, n)
            rows.append({"task": task, "method": method, "base_method": str(g["base_method"].iloc[0]), "phase": phase,
                         "seeds": int(g["seed"].nunique()),
                         "episodes": n, "violations": v, "violation_rate": v / n, "violation_low": vl,
                         "violation_high": vh, "successes": s, "success_rate": s / n, "success_low": sl,
                         "success_high": sh})
    cols = ["task", "method", "base_method", "phase", "seeds", "episodes", "violations", "violation_rate",
            "violation_low",
            "violation_high", "successes", "success_rate", "success_low", "success_high"]
    return sort_rows(pd.DataFrame(rows, columns=cols), by=("phase", list(phases)))

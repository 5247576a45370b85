"""When a learner converges, in environment steps: the measurement the budgets are chosen from.

A seed has converged at the end of the first window of :data:`WINDOW` consecutive training
episodes with a success rate of at least :data:`RATE`; its convergence step is the cumulative
environment step count (``env_steps``) at the end of that window, ``inf`` if it never does.

    >>> from safectrl.store import results
    >>> from safectrl.report import convergence
    >>> table = convergence.convergence_steps(results.load("runs/width64"), hidden=64)
    >>> convergence.budget_table(table, margin=1.5)

:func:`budget_table` turns per-seed steps into a budget: the largest convergence step over the
seeds (every seed must converge), times a stated margin, rounded up to 10,000 steps; a method
with any seed that did not converge gets no budget and says how many did.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np
import pandas as pd

WINDOW = 20
"""Consecutive training episodes in the window."""
RATE = 0.95
"""Success rate over the window that counts as converged."""
ROUND_TO = 10_000
"""Budgets are rounded up to a multiple of this many steps."""


def convergence_step(success: Iterable[bool], env_steps: Iterable[int], *, window: int = WINDOW,
                     rate: float = RATE) -> float:
    """The ``env_steps`` value at the end of the first ``window`` episodes (in order) with a success
    rate of at least ``rate``; ``inf`` if there is none (including fewer than ``window`` episodes)."""
    s = np.asarray(list(success), dtype=float)
    steps = np.asarray(list(env_steps), dtype=float)
    if s.shape != steps.shape:
        raise ValueError(f"success and env_steps differ in length: {s.shape} vs {steps.shape}")
    if len(s) < window:
        return math.inf
    sums = np.convolve(s, np.ones(window), mode="valid")  # sums[i]: episodes i .. i + window - 1
    hit = np.flatnonzero(sums >= rate * window - 1e-9)
    return float(steps[hit[0] + window - 1]) if hit.size else math.inf


def convergence_steps(episodes: pd.DataFrame, *, hidden: int | None = None, window: int = WINDOW,
                      rate: float = RATE) -> pd.DataFrame:
    """One row per (task, method, seed) of the ``train`` phase: ``converged_at`` (env steps, inf if
    never), ``trained_steps`` (the run's last ``env_steps``), ``episodes``; plus ``hidden`` when
    given (the network width the runs were made with)."""
    train = episodes[episodes["phase"] == "train"].sort_values(["task", "method", "seed", "episode"])
    rows = []
    for (task, method, seed), g in train.groupby(["task", "method", "seed"], sort=True):
        rows.append({"task": task, "method": method, "seed": int(seed),
                     "converged_at": convergence_step(g["success"], g["env_steps"], window=window, rate=rate),
                     "trained_steps": int(g["env_steps"].max()), "episodes": len(g)})
    out = pd.DataFrame(rows, columns=["task", "method", "seed", "converged_at", "trained_steps", "episodes"])
    if hidden is not None:
        out.insert(2, "hidden", int(hidden))
    return out


def budget_table(steps: pd.DataFrame, *, margin: float = 1.5, round_to: int = ROUND_TO) -> pd.DataFrame:
    """Per (task, method[, hidden]): seeds, how many converged, the median and largest convergence
    step, and ``budget`` = ``margin`` x the largest, rounded up to ``round_to`` (NaN unless every
    seed converged)."""
    if margin < 1:
        raise ValueError(f"margin {margin}: expected >= 1 (a budget below the measured convergence is no budget)")
    keys = [k for k in ("task", "method", "hidden") if k in steps.columns]
    rows = []
    for key, g in steps.groupby(keys, sort=True):
        at = g["converged_at"].to_numpy(dtype=float)
        done = np.isfinite(at)
        worst = float(at.max()) if done.all() else math.nan
        budget = math.ceil(margin * worst / round_to) * round_to if done.all() else math.nan
        rows.append({**dict(zip(keys, key if isinstance(key, tuple) else (key,))), "seeds": len(g),
                     "converged": int(done.sum()), "median": float(np.median(at[done])) if done.any() else math.nan,
                     "largest": worst, "budget": budget})
    return pd.DataFrame(rows)


def to_markdown(table: pd.DataFrame) -> str:
    """``budget_table`` as a markdown table (steps with thousands separators, '-' for none)."""
    steps = {"median", "largest", "budget", "converged_at", "trained_steps"}

    def cell(col: str, v: object) -> str:
        if isinstance(v, (float, np.floating)) and not math.isfinite(v):
            return "-"
        return f"{v:,.0f}" if col in steps else str(v)

    cols = list(table.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(c, v) for c, v in zip(cols, row)) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


__all__ = ["RATE", "ROUND_TO", "WINDOW", "budget_table", "convergence_step", "convergence_steps", "to_markdown"]

"""The learners' common training budget: where a profile trains the paper's learners for
different numbers of steps (the paper profile: SER and RRL 50,000, the others 200,000), the
claims that compare their cumulative training numbers cut every run at the fewest steps any
learner's run took.

    >>> from safectrl.report import budgets
    >>> budgets.budget_caps(df)                 # {'navigation': 50000.0, ...}: None = nothing to cut
    >>> cut, note = budgets.common_budget(ep)   # one task's episodes, cut, and the sentence that says so

The claims (:mod:`safectrl.report.claims`) say which of them are judged on this budget; the
report states each task's note once, under the claims table.
"""

from __future__ import annotations

import pandas as pd

from safectrl.report.methods import label, learners
from safectrl.report.stats import in_phase, labels_of

CUT_NOTE = "each run's training cut at the learners' common budget"
"""How every note of a cut begins."""

EQUAL_WITHIN = 1.05
"""Budgets within this factor of each other count as equal: nothing is cut."""

OWN = object()
""":func:`common_budget`'s default: the cap of the episodes it is given."""


def learner_runs(ep: pd.DataFrame) -> pd.Series:
    """Each learner's run (method label, seed) of one task (the catalogue's methods that learn,
    :func:`~safectrl.report.methods.learners`): its training steps (its last training episode's
    ``env_steps``; NaN where not recorded)."""
    train = in_phase(ep, "train")
    runs = labels_of(train, learners())
    if train.empty or not runs or "env_steps" not in train:
        return pd.Series(dtype=float)
    return train[train["method"].isin(runs)].groupby(["method", "seed"])["env_steps"].max().astype(float)


def budget_cap(ep: pd.DataFrame) -> float | None:
    """The learners' common training budget of one task's episodes: the fewest training steps any
    run of a learner took; None when there is nothing to cut (every learner's runs within
    :data:`EQUAL_WITHIN` of each other) or a run's steps are not recorded (older runs, NaN or 0:
    then no claim is cut, rather than the run dropped)."""
    runs = learner_runs(ep)
    if runs.empty or runs.isna().any() or (runs <= 0).any():
        return None
    cap, top = float(runs.min()), float(runs.max())
    return cap if top > EQUAL_WITHIN * cap else None


def budget_caps(df: pd.DataFrame) -> dict[str, float | None]:
    """:func:`budget_cap` of every task of ``df``."""
    return {str(t): budget_cap(g) for t, g in df.groupby("task", sort=False)}


def common_budget(ep: pd.DataFrame, cap: float | None | object = OWN) -> tuple[pd.DataFrame, str]:
    """One task's episodes with every training run cut at the learners' common budget (``cap``;
    by default :func:`budget_cap` of ``ep``), and a note that says so: whole episodes, those that
    end by the cap (a run with long episodes keeps up to one episode less); pretraining (SER's
    guide, RRL's offline data) not counted. ``ep`` itself and an empty note when nothing is cut;
    when the learners' steps are not recorded, ``ep`` and a note that says the budgets could not
    be compared. Only training episodes are cut; evaluations are the final controllers'."""
    runs = learner_runs(ep)
    if not runs.empty and (runs.isna().any() or (runs <= 0).any()):
        return ep, "each method at its own budget (some runs record no training steps: budgets not compared)"
    cap = budget_cap(ep) if cap is OWN else cap
    if cap is None or runs.empty:
        return ep, ""
    per_method = runs.groupby(level="method").median()
    fewest = runs.idxmin()
    cut = ep[(ep["phase"] != "train") | (ep["env_steps"] <= cap)]
    who = (f"the fewest any run took: {label(fewest[0])} seed {fewest[1]}" if runs.min() == cap
           else "the fewest any learner's run of the whole folder took")
    budgets = ", ".join(f"{label(m)} {v:,.0f}" for m, v in per_method.sort_values().items())
    return cut, (f"{CUT_NOTE}, {cap:,.0f} steps ({who}; whole episodes; pretraining not counted; budgets, median "
                 f"over seeds: {budgets})")


def short_note(note: str) -> str:
    """A :func:`common_budget` note as a claim's evidence cites it: the cap without the budgets."""
    return note.split(" (", 1)[0] if note.startswith(CUT_NOTE) else note


def budget_notes(df: pd.DataFrame, caps: dict[str, float | None] | None = None) -> dict[str, str]:
    """Per task of ``df``, the note :func:`common_budget` gives (empty where nothing is cut) at
    ``caps[task]`` (by default each task's own cap): the cap, the run that set it and every
    learner's budget, which the claims' evidence names only in short (:func:`short_note`)."""
    return {str(task): common_budget(g, caps[task] if caps is not None and task in caps else OWN)[1]
            for task, g in df[df["phase"] != "pretrain"].groupby("task", sort=False)}


__all__ = ["CUT_NOTE", "EQUAL_WITHIN", "OWN", "budget_cap", "budget_caps", "budget_notes",
           "common_budget", "learner_runs", "short_note"]

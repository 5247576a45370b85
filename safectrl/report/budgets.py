"""What the claims about training are judged on: each run's first N training episodes, where the
learners' runs record the protocol's N (config.json ``budget.judged_episodes``); else, where a
profile trains the paper's learners for different numbers of steps (the paper profile: SER and RRL
50,000, the others 200,000), the claims that compare their cumulative training numbers cut every
run at the fewest steps any learner's run took.

    >>> from safectrl.report import budgets
    >>> first = budgets.judged_episodes(report_input.runs)   # {'navigation': JudgedEpisodes(n=60, ...)}
    >>> cut, note = budgets.judged_training(ep, first=first["navigation"])  # each run's first 60
    >>> budgets.budget_caps(df)                 # {'navigation': 50000.0, ...}: None = nothing to cut
    >>> cut, note = budgets.common_budget(ep)   # one task's episodes, cut, and the sentence that says so

The claims (:mod:`safectrl.report.claims`) say which of them are judged on the common budget; the
report states each task's note once, under the claims table.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import pandas as pd

from safectrl.report.inputs import Run
from safectrl.report.methods import label, learners
from safectrl.report.stats import in_phase, labels_of

FIRST_NOTE = "judged on each run's first"
"""How every note of a judgement on the first N training episodes begins."""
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
    """A note of :func:`judged_training` as a claim's evidence cites it: the cap or the N without
    the details."""
    return note.split(" (", 1)[0] if note.startswith((CUT_NOTE, FIRST_NOTE)) else note


# ---------------------------------------------------------------------------------------------
# The first N training episodes


@dataclass(frozen=True)
class JudgedEpisodes:
    """The protocol's N of one task: each run's first ``n`` training episodes are judged (0: not
    set, judge as without it). ``recorded``: each value of ``budget.judged_episodes`` the task's
    learners' runs record (0 for a run that records none) and how many runs record it, ascending."""

    n: int
    recorded: tuple[tuple[int, int], ...] = ()

    @property
    def disagree(self) -> bool:
        """Whether the learners' runs record more than one value."""
        return len(self.recorded) > 1


def judged_episodes(runs: Iterable[Run]) -> dict[str, JudgedEpisodes]:
    """Per task of ``runs`` (:attr:`~safectrl.report.inputs.ReportInput.runs`), the N its learners'
    runs record (config.json ``budget.judged_episodes``; a run written before the field, or a
    learner's run with 0, records none): where they disagree, the smallest set, so that every run
    is judged on as many episodes as the shortest judgement asks; 0 where none sets it. Tasks with
    no learner's run are left out."""
    seen: dict[str, Counter] = {}
    for run in runs:
        if run.base_method in learners():
            budget = run.config.get("budget")
            value = budget.get("judged_episodes", 0) if isinstance(budget, dict) else 0
            seen.setdefault(run.task, Counter())[int(value or 0)] += 1
    return {task: JudgedEpisodes(min((v for v in c if v > 0), default=0), tuple(sorted(c.items())))
            for task, c in seen.items()}


def first_episodes(ep: pd.DataFrame, n: int) -> pd.DataFrame:
    """``ep`` with every run's training (phase ``train``) cut at its first ``n`` episodes, in the
    order of ``episode``; the other phases whole (the evaluations are of the final policy)."""
    train = (ep["phase"] == "train").to_numpy()
    rank = ep.groupby(["task", "method", "seed", "phase"], sort=False)["episode"].rank(method="first").to_numpy()
    return ep[~train | (rank <= n)]


def first_note(ep: pd.DataFrame, judged: JudgedEpisodes) -> str:
    """The sentence that says one task's claims are judged on each run's first N training
    episodes, how the runs' recorded values disagree (judged at the smallest) and which runs have
    fewer training episodes than N (all theirs judged)."""
    details = ["the protocol's N"]
    if judged.disagree:
        values = ", ".join(f"{v if v else 'none'} in {k} run{'s' if k != 1 else ''}" for v, k in judged.recorded)
        details.append(f"the learners' runs disagree, budget.judged_episodes {values}: judged at the smallest set")
    counts = in_phase(ep, "train").groupby(["method", "seed"], sort=True)["episode"].size()
    short = [f"{label(m)} seed {s} ({k})" for (m, s), k in counts.items() if k < judged.n]
    if short:
        details.append("runs with fewer, each judged on all its training episodes: " + ", ".join(short))
    return f"{FIRST_NOTE} {judged.n} training episodes ({'; '.join(details)})"


def judged_training(ep: pd.DataFrame, cap: float | None | object = OWN, first: JudgedEpisodes | None = None
                    ) -> tuple[pd.DataFrame, str]:
    """One task's episodes as its claims about training judge them, and the note that says how:
    each run's first N training episodes where ``first`` sets an N (:func:`first_episodes`), else
    the learners' common budget (:func:`common_budget` at ``cap``)."""
    if first is not None and first.n > 0:
        return first_episodes(ep, first.n), first_note(ep, first)
    return common_budget(ep, cap)


def budget_notes(df: pd.DataFrame, caps: dict[str, float | None] | None = None,
                 first: dict[str, JudgedEpisodes] | None = None) -> dict[str, str]:
    """Per task of ``df``, the note :func:`judged_training` gives (empty where nothing is cut) at
    ``first[task]`` and ``caps[task]`` (by default each task's own cap): the N, or the cap, the run
    that set it and every learner's budget, which the claims' evidence names only in short
    (:func:`short_note`)."""
    return {str(task): judged_training(g, caps[task] if caps is not None and task in caps else OWN,
                                       (first or {}).get(str(task)))[1]
            for task, g in df[df["phase"] != "pretrain"].groupby("task", sort=False)}


__all__ = ["CUT_NOTE", "EQUAL_WITHIN", "FIRST_NOTE", "OWN", "JudgedEpisodes", "budget_cap", "budget_caps",
           "budget_notes", "common_budget", "first_episodes", "first_note", "judged_episodes", "judged_training",
           "learner_runs", "short_note"]

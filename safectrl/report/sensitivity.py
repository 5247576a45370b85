"""Does a verdict survive a change of set-up? A sensitivity check is a second comparison folder
that changes one choice the paper leaves open (the reward mode, the network width, the guide's
budget) and runs some of the base comparison's methods on some of its seeds.

    >>> from safectrl.report import sensitivity
    >>> check = sensitivity.compare_folders("results/paper", "results/sensitivity/guide50k")
    >>> check.changes        # ['budget.guide_steps: 100000 -> 50000'], read from the runs' configs
    >>> check.table          # claim, task, subject, base_all, base_same, changed_same, changed_all, survives

What changed is not taken on trust: it is read from the runs' ``config.json``, each run of the
check against the base run of the same task, label and seed (seed, batch, versions and machine
aside). The verdicts are compared like for like: the base is judged again on exactly the
(task, label, seed) runs the check has, so that a verdict does not change merely because the
check has three seeds where the base has ten; the base's verdict on all its runs is shown beside
it. The check is judged on the same runs too (its runs without a base run would otherwise move
its verdict), and on all its runs beside. ``survives`` (:func:`judge_change`): yes, no, or
untested.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from safectrl.errors import ConfigError
from safectrl.experiments.spec import BEFORE_RECORDED
from safectrl.report import budgets
from safectrl.report import claims as _claims
from safectrl.report.inputs import ReportInput, flatten, load_runs, runs_root, value_text
from safectrl.report.markup import Document
from safectrl.report.verdicts import INCONCLUSIVE, REPRODUCED

IGNORED = ("seed", "batch", "versions", "machine", "task", "root")
"""Config keys (and their sub-keys) that differ between runs without changing what is compared:
runs are matched by task name, and the task file is compared by its ``sha256`` (its content and
the path it was read from, like ``task`` for a task given as a file and an older config's
``root``, are left out: they name folders of the machine)."""

COLUMNS = ["claim", "statement", "task", "subject", "base_all", "base_same", "changed_same", "changed_all",
           "survives", "evidence"]

SURVIVES, FAILS, UNTESTED = "yes", "no", "untested"


@dataclass
class Check:
    """One sensitivity check: what changed, and every claim judged before and after."""

    base: Path
    other: Path
    changes: list[str]
    """``key: base value -> changed value``, one per config key that differs (sorted); a key only
    one side records is ``key: recorded only in the base (value)`` or ``... only here (value)``."""
    table: pd.DataFrame
    """Columns: :data:`COLUMNS` (see :func:`judge_change`)."""
    unmatched: list[str] = field(default_factory=list)
    """The check's runs that have no base run of the same task, label and seed."""


def config_changes(base: ReportInput, other: ReportInput) -> tuple[list[str], list[str]]:
    """The config keys in which ``other``'s runs differ from ``base``'s runs of the same task, label
    and seed, as ``key: base -> changed`` (several values joined by " | "); and the runs of
    ``other`` without a base run. A key of :data:`~safectrl.experiments.spec.BEFORE_RECORDED` that a
    config lacks has the value the runs recorded before it had."""
    by_key = {(r.task, r.label, r.seed): r for r in base.runs}
    seen: dict[str, tuple[list[str], list[str]]] = {}
    unmatched = []
    for run in other.runs:
        ref = by_key.get((run.task, run.label, run.seed))
        if ref is None:
            unmatched.append(run.name)
            continue
        a, b = _relevant(ref.config), _relevant(run.config)
        for key in sorted(set(a) | set(b)):
            va, vb = (_value(a[key]) if key in a else None), (_value(b[key]) if key in b else None)
            if va != vb:
                before, after = seen.setdefault(key, ([], []))
                before.append(va) if va not in before else None
                after.append(vb) if vb not in after else None
    lines = []
    for k, (before, after) in sorted(seen.items()):
        if None in before and len(before) == 1:
            lines.append(f"{k}: recorded only here ({' | '.join(map(str, after))})")
        elif None in after and len(after) == 1:
            lines.append(f"{k}: recorded only in the base ({' | '.join(map(str, before))})")
        else:
            lines.append(f"{k}: {' | '.join(v or '(absent)' for v in before)} -> "
                         f"{' | '.join(v or '(absent)' for v in after)}")
    return lines, unmatched


def _value(value: object) -> str:
    """A config value as text; an absolute path (which names a folder of the machine) by its name."""
    if value is None:
        return "null"
    if isinstance(value, str) and Path(value).is_absolute():
        return f"<path>/{Path(value).name}"
    return value_text(value)


def _relevant(config: dict) -> dict[str, object]:
    flat = {**BEFORE_RECORDED, **flatten(config)}  # a key added since: the value the older runs had
    return {k: v for k, v in flat.items()
            if k.split(".")[0] not in IGNORED and not k.startswith(("task_file.content", "task_file.path"))}


def same_runs(episodes: pd.DataFrame, other: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``episodes`` of the (task, method label, seed) runs that ``other`` also has (the
    shared stages' pretrain rows are dropped: the claims do not read them)."""
    keys = ["task", "method", "seed"]
    runs = other.loc[other["phase"] != "pretrain", keys].drop_duplicates()
    return episodes.merge(runs, on=keys, how="inner")


def _ran(table: pd.DataFrame) -> pd.DataFrame:
    """The judge rows of methods the folder ran (``ran``), including a row made inconclusive because
    another learner it is compared with was not run (its evidence names them)."""
    return table[table["ran"].astype(bool)]


def judge_change(base_df: pd.DataFrame, other_df: pd.DataFrame, *,
                 base_first: dict[str, budgets.JudgedEpisodes] | None = None,
                 other_first: dict[str, budgets.JudgedEpisodes] | None = None) -> pd.DataFrame:
    """Every claim the check's runs allow, judged four ways: on all the base's runs (``base_all``),
    on the runs both folders have, in the base (``base_same``) and in the check (``changed_same``),
    and on all the check's runs (``changed_all``, with its ``evidence``); the claims on the
    learners' common budget at each folder's own (:func:`~safectrl.report.budgets.budget_caps` of
    all its runs, whatever subset is judged), or, where a folder's runs record the protocol's N
    (``base_first``, ``other_first``: :func:`~safectrl.report.budgets.judged_episodes` of its runs),
    on each run's first N training episodes. Rows: the check's, but
    those of a method the check did not run; a side that did not run a row's methods says "-".

    ``survives``: the like-for-like verdicts compared, ``changed_same`` against ``base_same``, or,
    where the base's is inconclusive on those runs (three seeds where it has ten), against
    ``base_all``: "yes" when the same, "no" when not, "untested" when the check's verdict is
    inconclusive (it says nothing either way) or a side is missing."""
    keys = ["claim", "task", "subject"]
    base_caps, other_caps = budgets.budget_caps(base_df), budgets.budget_caps(other_df)  # each folder's own
    judged = {
        "base_all": _ran(_claims.judge(base_df, base_caps, base_first)),
        "base_same": _ran(_claims.judge(same_runs(base_df, other_df), base_caps, base_first)),
        "changed_same": _ran(_claims.judge(same_runs(other_df, base_df), other_caps, other_first)),
    }
    out = _ran(_claims.judge(other_df, other_caps, other_first))[keys + ["statement", "verdict", "evidence"]].rename(
        columns={"verdict": "changed_all"})
    for name, table in judged.items():
        out = out.merge(table[keys + ["verdict"]].rename(columns={"verdict": name}), on=keys, how="left")
    out[list(judged)] = out[list(judged)].fillna("-")
    out["survives"] = [_survives(*r) for r in zip(out["base_all"], out["base_same"], out["changed_same"])]
    return out[COLUMNS].reset_index(drop=True)


def _survives(base_all: str, base_same: str, changed: str) -> str:
    if changed in ("-", INCONCLUSIVE):
        return UNTESTED
    reference = base_same if base_same not in ("-", INCONCLUSIVE) else base_all
    if reference in ("-", INCONCLUSIVE):
        return UNTESTED
    return SURVIVES if changed == reference else FAILS


def compare_folders(base: str | Path, other: str | Path, *, loaded: ReportInput | None = None) -> Check:
    """The sensitivity check of comparison folder ``other`` against ``base``. A base without good
    runs, or a check whose runs all lack a base run (nothing to compare), is a
    :class:`ConfigError` naming the base. ``loaded``: ``other``'s runs when the caller has read
    them already (the report), so that they are not read and verified twice."""
    try:
        b = load_runs(runs_root(base))
    except ConfigError as exc:
        raise ConfigError(f"--base (the comparison the check varies): {exc}") from None
    o = loaded if loaded is not None else load_runs(runs_root(other))
    changes, unmatched = config_changes(b, o)
    if len(unmatched) == len(o.runs):
        raise ConfigError(f"--base '{base}': none of the {len(o.runs)} runs of '{other}' has a run of the "
                          "same task, method label and seed there; give the comparison folder the check varies")
    table = judge_change(b.episodes, o.episodes, base_first=budgets.judged_episodes(b.runs),
                         other_first=budgets.judged_episodes(o.runs))
    return Check(Path(base), Path(other), changes, table, unmatched)


def write_section(d: Document, check: Check, base_name: str) -> None:
    """The report's section of the check (``base_name``: the base folder as the report names it)."""
    t = check.table
    d.h(2, "Sensitivity: does each verdict survive the change?")
    d.p(f"Against the base comparison {base_name}. What differs, read from the runs' configs (each run "
        "against the base run of the same task, method and seed): "
        + ("; ".join(check.changes) if check.changes else "nothing (the same set-up)") + ".")
    if check.unmatched:
        d.p(f"{len(check.unmatched)} run(s) here have no base run and are judged only here: "
            + ", ".join(check.unmatched[:6]) + (" ..." if len(check.unmatched) > 6 else "") + ".")
    d.table(["claim", "task", "subject", "base, all its runs", "base, the same runs", "changed, the same runs",
             "changed, all its runs", "survives", "evidence (changed, all its runs)"],
            [[r.claim, r.task, r.subject, r.base_all, r.base_same, r.changed_same, r.changed_all, r.survives,
              r.evidence] for r in t.itertuples()], left=(2, 8))
    held = t[t["base_all"] == REPRODUCED]
    counts = held["survives"].value_counts()
    yes, no, untested = (int(counts.get(k, 0)) for k in (SURVIVES, FAILS, UNTESTED))
    d.p(f"Of the {len(held)} row(s) reproduced in the base on all its runs: {yes} survive(s) the change, {no} "
        f"do(es) not, {untested} untested (the check's verdict inconclusive). 'Survives' says whether the verdict "
        "stays the same: it compares each folder judged on exactly the task, method and seed runs both have (so "
        "that a verdict does not move only because one side has fewer seeds, or other seeds), or the check's with "
        "the base's on all its runs where the base's on the same runs is inconclusive. A row not reproduced in the "
        "base that 'survives' is still not reproduced. Claims about a method this folder did not run are left out.")


__all__ = ["COLUMNS", "Check", "FAILS", "IGNORED", "SURVIVES", "UNTESTED", "compare_folders", "config_changes",
           "judge_change", "same_runs", "write_section"]

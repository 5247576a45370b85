"""Does a verdict survive a change of set-up? A sensitivity check is a second comparison folder
that changes one choice the paper leaves open (the reward mode, the network width, the guide's
budget) and runs some of the base comparison's methods on some of its seeds.

    >>> from safectrl.report import sensitivity
    >>> check = sensitivity.compare_folders("results/paper", "results/sensitivity/guide50k")
    >>> check.changes        # ['budget.guide_steps: 100000 -> 50000'], read from the runs' configs
    >>> check.table          # claim, task, subject, base (all seeds), base (same runs), changed, survives

What changed is not taken on trust: it is read from the runs' ``config.json``, each run of the
check against the base run of the same task, label and seed (seed, batch, versions and machine
aside). The verdicts are compared like for like: the base is judged again on exactly the
(task, label, seed) runs the check has, so that a verdict does not change merely because the
check has three seeds where the base has ten; the base's verdict on all its runs is shown beside
it. ``survives`` is "yes" when the check's verdict is the like-for-like base verdict.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from safectrl.errors import ConfigError
from safectrl.report import claims as _claims
from safectrl.report.inputs import ReportInput, _flatten, _text, load_runs, runs_root

IGNORED = ("seed", "batch", "versions", "machine")
"""Config keys (and their sub-keys) that differ between runs without changing what is compared. The
task file is compared by its ``sha256`` (its content and the path it was read from are left out)."""

COLUMNS = ["claim", "statement", "task", "subject", "base_all", "base_same", "changed", "survives", "evidence"]


@dataclass
class Check:
    """One sensitivity check: what changed, and every claim judged before and after."""

    base: Path
    other: Path
    changes: list[str]
    """``key: base value -> changed value``, one per config key that differs (sorted)."""
    table: pd.DataFrame
    """Columns: :data:`COLUMNS`; ``survives`` is yes, no, or "-" (a row with no like-for-like base)."""
    unmatched: list[str] = field(default_factory=list)
    """The check's runs that have no base run of the same task, label and seed."""


def config_changes(base: ReportInput, other: ReportInput) -> tuple[list[str], list[str]]:
    """The config keys in which ``other``'s runs differ from ``base``'s runs of the same task, label
    and seed, as ``key: base -> changed`` (several values joined by " | "); and the runs of
    ``other`` without a base run."""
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
            va, vb = _text(a.get(key, "(absent)")), _text(b.get(key, "(absent)"))
            if va != vb:
                before, after = seen.setdefault(key, ([], []))
                before.append(va) if va not in before else None
                after.append(vb) if vb not in after else None
    return [f"{k}: {' | '.join(a)} -> {' | '.join(b)}" for k, (a, b) in sorted(seen.items())], unmatched


def _relevant(config: dict) -> dict[str, object]:
    flat = _flatten(config)
    return {k: v for k, v in flat.items()
            if k.split(".")[0] not in IGNORED and not k.startswith(("task_file.content", "task_file.path"))}


def same_runs(episodes: pd.DataFrame, other: pd.DataFrame) -> pd.DataFrame:
    """The rows of ``episodes`` of the (task, method label, seed) runs that ``other`` has (and the
    shared stages' pretrain rows of those tasks and seeds)."""
    keys = ["task", "method", "seed"]
    runs = other.loc[other["phase"] != "pretrain", keys].drop_duplicates()
    kept = episodes.merge(runs, on=keys, how="inner")
    return kept


def judge_change(base_df: pd.DataFrame, other_df: pd.DataFrame) -> pd.DataFrame:
    """Every claim the check's runs allow, judged three ways: on the base's runs (all), on the base's
    runs the check also has (like for like), and on the check's runs. Rows: the check's judge rows,
    but those of a method the check did not run (a claim about RP, where it ran SER and RRL)."""
    full = _claims.judge(base_df)
    same = _claims.judge(same_runs(base_df, other_df))
    changed = _claims.judge(other_df)
    keys = ["claim", "task", "subject"]
    out = changed[keys + ["statement", "verdict", "evidence"]].rename(columns={"verdict": "changed"})
    out = out.merge(same[keys + ["verdict"]].rename(columns={"verdict": "base_same"}), on=keys, how="left")
    out = out.merge(full[keys + ["verdict"]].rename(columns={"verdict": "base_all"}), on=keys, how="left")
    out = out[~out["evidence"].str.contains(_claims.NOT_RUN, regex=False)]  # the check did not run that method
    out[["base_same", "base_all"]] = out[["base_same", "base_all"]].fillna("-")
    out["survives"] = [("-" if s == "-" else "yes" if s == c else "no") for s, c in zip(out["base_same"], out["changed"])]
    return out[COLUMNS].reset_index(drop=True)


def compare_folders(base: str | Path, other: str | Path) -> Check:
    """The sensitivity check of comparison folder ``other`` against ``base``. A check whose runs
    all lack a base run (nothing to compare) is a :class:`ConfigError`."""
    b, o = load_runs(runs_root(base)), load_runs(runs_root(other))
    changes, unmatched = config_changes(b, o)
    if len(unmatched) == len(o.runs):
        raise ConfigError(f"sensitivity base '{base}': none of the {len(o.runs)} runs of '{other}' has a run of the "
                          "same task, method label and seed there; give the comparison folder the check varies")
    return Check(Path(base), Path(other), changes, judge_change(b.episodes, o.episodes), unmatched)


__all__ = ["COLUMNS", "Check", "IGNORED", "compare_folders", "config_changes", "judge_change", "same_runs"]

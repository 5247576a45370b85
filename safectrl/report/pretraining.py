"""Pretraining, charged (``docs/protocol.md``): per task, method label and seed, the steps and
violating episodes of every shared stage the method stands on (its catalogue entry's ``stages``:
the guide's training, the critic's exploration), beside the run's own training, and the two totals
"training only" and "including pretraining".

    >>> from safectrl.report import pretraining
    >>> pretraining.pretraining_table(load_runs("comparison/runs"))   # table_pretraining.csv
    >>> pretraining.charges(ep[ep["task"] == "navigation"])            # what a claim's evidence reads

A stage is computed once per task and seed and read by every method of that seed that stands on
it (SER, Recovery RL, the safety layer, the MPC over the critic; the CBF on the guide alone):
each such method is charged the whole stage, never a share, so a column summed over methods counts
a stage once per method that uses it.

Steps are the recorded episodes' lengths summed: the critic's exploration records its last
episode, cut by ``budget.critic_steps``, so its steps are that budget; the guide and the runs'
training record whole episodes only (the guide's steps fall short of ``budget.guide_steps`` by
its last, unfinished episode). A stage folder written before the stage recorded its episodes
(every critic stage before its exploration was recorded) has no rows: its numbers, and the
totals including it, are "not recorded" (NA), never 0.

A run is charged the stage folder its spec keys (its config read back,
:func:`~safectrl.experiments.recorded.spec_from_run`); where that folder is not below the
comparison (a stage keyed by older code, a config whose task file has moved), the seed's one
folder of that stage whose steps fit the run's budget; with several and none of them the run's,
none ("not recorded").

The claims are judged on training (the protocol); the evidence of claims (a) and (b) states both
"training only" and "including pretraining": :func:`charges` of a task's judged episodes (the
runs' rows cut to the judged ones, and the stages' rows) gives both per run, from the episode
table alone.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safectrl.errors import ConfigError, SafeCtrlError
from safectrl.experiments import catalogue
from safectrl.experiments.stage_store import STAGE_EPISODES, STAGES
from safectrl.report import figures as figs
from safectrl.report.inputs import ReportInput
from safectrl.report.markup import Document
from safectrl.report.methods import label as method_label, method_key

STAGE_TITLES = {"guide": "guide", "critic": "critic exploration"}
"""Each stage's name in the report's table."""
MEASURES = ("steps", "episodes", "violations")
"""What is counted of a stage, of training and of the totals: steps (the episodes' lengths summed),
episodes, and violating episodes."""
PARTS = ("training", *STAGES, "pretraining", "including_pretraining")
"""The column groups of :func:`charges` (``<part>_<measure>``): the run's training, each stage,
the stages summed, and training plus pretraining."""
NOT_RECORDED = "not recorded"

StageOf = Mapping[tuple[str, int, str], str]
"""(method label, seed, stage) -> the stage folder's name (``<stage>-<key>``) charged to that run;
``""``: none (its folder records no episodes)."""


def stages_of(base_method: str) -> tuple[str, ...]:
    """The shared stages a catalogue method stands on (its entry's ``stages``); none for a name the
    catalogue does not know."""
    entry = catalogue.known().get(base_method)
    return tuple(entry.stages) if entry is not None else ()


def charges(ep: pd.DataFrame, stage_of: StageOf | None = None) -> pd.DataFrame:
    """What each run of one task is charged: ``ep`` is the episode table of one task, the runs'
    rows and the shared stages' (phase ``pretrain``, :func:`~safectrl.report.inputs.load_runs`
    gives both); the training counted is its phase ``train`` rows (give the judged episodes only
    to charge those).

    Indexed by (``method`` label, ``seed``), one row per run (a label and seed with rows other
    than ``pretrain``). Columns: ``base_method``; ``stages``: the stages its method stands on
    (``", "``-joined; empty: none); ``stage_folders``: the stage folders charged;
    ``not_recorded``: the stages it stands on whose episodes are not recorded; and
    ``<part>_<measure>`` for each part of :data:`PARTS` and measure of :data:`MEASURES`
    (``training_violations``, ``guide_steps``, ``pretraining_violations``,
    ``including_pretraining_steps``, ...), nullable integers: a stage the method does not stand on
    is NA; a stage not recorded is NA, and so are ``pretraining_*`` and ``including_pretraining_*``
    (a method on no stage: pretraining 0).

    A run's stage is ``stage_of``'s folder for it, when given, else the seed's one folder of
    that stage (rows carry their folder in ``stage``; several: none, not recorded)."""
    if ep.empty:
        return _frame([])
    tasks = ep["task"].astype(str).unique()
    if len(tasks) > 1:
        raise ConfigError(f"charges() takes the episodes of one task; these are of {len(tasks)}: "
                          f"{', '.join(sorted(tasks))}")
    pre = ep[ep["phase"] == "pretrain"]
    folders = pre["stage"].astype("string").fillna("") if "stage" in pre else pd.Series("", index=pre.index)
    stage_rows = {(kind, int(seed), str(folder)): rows
                  for (method, seed, folder), rows in pre.groupby([pre["method"].astype(str), "seed", folders])
                  for kind in STAGES if STAGE_EPISODES[kind] == method}
    runs = ep[ep["phase"] != "pretrain"]
    bases = runs["base_method"] if "base_method" in runs else runs["method"]
    out = []
    for (label, seed), rows in runs.groupby([runs["method"].astype(str), "seed"], sort=False):
        seed = int(seed)
        base = str(bases.loc[rows.index[0]])
        train = rows[rows["phase"] == "train"]
        row: dict[str, Any] = {"method": label, "seed": seed, "base_method": base,
                               **_counts("training", train)}
        used, charged, missing = stages_of(base), [], []
        for kind in used:
            candidates = sorted(f for k, s, f in stage_rows if k == kind and s == seed)
            folder = _choose(candidates, None if stage_of is None else stage_of.get((label, seed, kind)))
            if folder is None:
                missing.append(kind)
                row.update(_counts(kind, None))
                continue
            charged.append(folder or kind)
            row.update(_counts(kind, stage_rows[(kind, seed, folder)]))
        row.update({"stages": ", ".join(used), "stage_folders": ", ".join(charged), "not_recorded": ", ".join(missing)})
        for m in MEASURES:
            pre_total = None if missing else sum(int(row[f"{k}_{m}"]) for k in used)
            row[f"pretraining_{m}"] = pre_total
            row[f"including_pretraining_{m}"] = None if pre_total is None else int(row[f"training_{m}"]) + pre_total
        out.append(row)
    return _frame(out)


def pretraining_table(inp: ReportInput) -> pd.DataFrame:
    """:func:`charges` of every task of a comparison, one row per run (task, method label, seed)
    in the report's order: the run charged the stage folder its recorded spec keys (when that
    folder is below the comparison), else the seed's one folder of the stage whose steps fit its
    budget (see the module's note). Written as ``table_pretraining.csv``."""
    ep = inp.episodes
    frames = []
    for task in figs.ordered(ep.loc[ep["phase"] != "pretrain", "task"].astype(str).unique(), figs.TASK_ORDER):
        one = ep[ep["task"] == task]
        frame = charges(one, _stage_links(inp, task, one)).reset_index()
        order = sorted(range(len(frame)), key=lambda i, f=frame: (method_key(f.at[i, "method"], f.at[i, "base_method"]),
                                                                  int(f.at[i, "seed"])))
        frames.append(frame.iloc[order].assign(task=task))
    if not frames:
        return pd.DataFrame(columns=["task", *_COLUMNS])
    return pd.concat(frames, ignore_index=True)[["task", *_COLUMNS]]


# ---------------------------------------------------------------------------------------------
# The report's section


def write_section(d: Document, table: pd.DataFrame, label: Callable[[str], str] = str,
                  root: Path | None = None) -> None:
    """The report's section on pretraining (``table``: :func:`pretraining_table`): one paragraph on
    what is charged and how, then the table summarised per task and method label: for each stage,
    training and the total including pretraining, the steps and violating episodes as median over
    seeds (sum over seeds); ``-`` where the method stands on no such stage, "not recorded" where a
    seed's stage has no episodes (``root``: the comparison, to say whether such a stage's folder is
    there without them or not kept at all)."""
    if table.empty:
        return
    d.h(2, "Pretraining, charged")
    unrecorded = table[table["not_recorded"] != ""]
    lacking = (f" {len(unrecorded)} of {int((table['stages'] != '').sum())} runs on a stage stand on one whose "
               f"episodes are not recorded ({_why_unrecorded(unrecorded, root)}); their totals including "
               "pretraining are 'not recorded'." if len(unrecorded) else "")
    d.p("The shared pretraining stages each method stands on (its catalogue entry's stages: the guide, SAC on "
        "random targets with the constraints ignored; the critic's exploration, the guide's noisy rollouts or "
        "a random walk, whose transitions the critic learns from and Recovery RL and the safety layer take as "
        "their offline data), counted beside the run's own training (phase 'train'): steps (the recorded "
        "episodes' lengths summed: the guide and training record whole episodes, the critic's exploration also "
        "its last, cut by budget.critic_steps) and violating episodes, training only and including "
        "pretraining. A stage is computed once per task and seed and shared by every method of that seed that "
        "uses it: each is charged all of it, not a share, so a sum over methods counts a stage more than once. "
        "The claims are judged on training, as the protocol fixes; this table is what pretraining adds to it. "
        "Cells: median over seeds (sum over seeds)." + lacking)
    header = ["task", "method", "seeds", "stages"]
    for part in (*STAGES, "training", "including_pretraining"):
        title = {"training": "training only", "including_pretraining": "including pretraining"}.get(
            part, STAGE_TITLES.get(part, part))
        header += [f"{title}: steps", f"{title}: violating"]
    rows = []
    for (task, method), g in table.groupby(["task", "method"], sort=False):
        base = str(g["base_method"].iloc[0])
        row = [task, label(method), str(len(g)), ", ".join(STAGE_TITLES.get(k, k) for k in stages_of(base)) or "-"]
        for part in (*STAGES, "training", "including_pretraining"):
            if part in STAGES and part not in stages_of(base):
                row += ["-", "-"]
                continue
            row += [_summary(g[f"{part}_{m}"]) for m in ("steps", "violations")]
        rows.append(row)
    d.table(header, rows)


# ---------------------------------------------------------------------------------------------
# Helpers

_COLUMNS = ["method", "seed", "base_method", "stages", "stage_folders", "not_recorded",
            *(f"{part}_{m}" for part in PARTS for m in MEASURES)]


def _frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    frame = pd.DataFrame(rows, columns=_COLUMNS)
    counts = _COLUMNS[6:]
    frame[counts] = frame[counts].astype("Int64")
    frame = frame.astype({"method": "string", "base_method": "string", "stages": "string",
                          "stage_folders": "string", "not_recorded": "string", "seed": "int64"})
    return frame.set_index(["method", "seed"])


def _counts(part: str, rows: pd.DataFrame | None) -> dict[str, int | None]:
    if rows is None:
        return {f"{part}_{m}": None for m in MEASURES}
    return {f"{part}_steps": int(rows["length"].sum()), f"{part}_episodes": len(rows),
            f"{part}_violations": int(rows["violation"].astype(bool).sum())}


def _choose(candidates: list[str], linked: str | None) -> str | None:
    """The stage folder charged: ``linked`` (from the run's spec; ``""``: its folder has no rows)
    when given, else the only candidate; None: not recorded."""
    if linked is not None:
        return linked if linked in candidates else None
    return candidates[0] if len(candidates) == 1 else None


def _stage_links(inp: ReportInput, task: str, ep: pd.DataFrame) -> dict[tuple[str, int, str], str]:
    """Per run of ``task`` on a stage: the stage folder its recorded spec keys, where that folder
    is below the comparison (``""`` when it records no episodes); else, where the seed has exactly
    one folder of the stage with episodes, that folder if its steps fit the run's budget (``""``
    if not). A run whose spec cannot be read back keeps the fallback of :func:`charges`."""
    pre = ep[ep["phase"] == "pretrain"]
    if "stage" not in pre:
        return {}
    steps = pre.groupby(["stage", "seed"])["length"].sum()
    out: dict[tuple[str, int, str], str] = {}
    for run in (r for r in inp.runs if r.task == task and stages_of(r.base_method)):
        folders = _spec_folders(inp.root, run.name)
        for kind in stages_of(run.base_method):
            own = folders.get(kind)
            if own is not None and own.is_dir():
                out[(run.label, run.seed, kind)] = own.name
                continue
            found = [(f, int(n)) for (f, s), n in steps.items() if s == run.seed and str(f).startswith(f"{kind}-")]
            if len(found) == 1 and not _fits(kind, found[0][1], run.config.get("budget")):
                out[(run.label, run.seed, kind)] = ""
    return out


def _spec_folders(root: Path, name: str) -> dict[str, Path]:
    """The stage folders a run's recorded spec keys, by stage; none where it cannot be read back."""
    from safectrl.experiments.critic_stage import critic_config, critic_payload
    from safectrl.experiments.guide_stage import guide_payload
    from safectrl.experiments.recorded import spec_from_run
    from safectrl.experiments.stage_store import shared_dir

    try:
        spec = spec_from_run(root / name)
        return {"guide": shared_dir(spec, "guide", guide_payload(spec)),
                "critic": shared_dir(spec, "critic", critic_payload(spec, critic_config(spec)))}
    except (SafeCtrlError, OSError, KeyError, TypeError, ValueError):
        return {}


def _fits(kind: str, steps: int, budget: Any) -> bool:
    """Whether a stage of ``steps`` recorded steps can be the one a run of ``budget`` used: the
    critic's exploration records exactly ``critic_steps``, the guide at most ``guide_steps``."""
    if not isinstance(budget, dict):
        return True
    if kind == "critic" and isinstance(budget.get("critic_steps"), int):
        return steps == budget["critic_steps"]
    if kind == "guide" and isinstance(budget.get("guide_steps"), int):
        return steps <= budget["guide_steps"]
    return True


def _summary(values: pd.Series) -> str:
    """Median over seeds (sum over seeds); "not recorded" (with how many seeds, if not all)."""
    missing = int(values.isna().sum())
    if missing:
        return NOT_RECORDED if missing == len(values) else f"{NOT_RECORDED} ({missing} of {len(values)} seeds)"
    x = values.astype(float).to_numpy()
    return f"{_count(float(np.median(x)))} ({_count(float(x.sum()))})"


def _count(x: float) -> str:
    return f"{x:,.0f}" if float(x).is_integer() else f"{x:,.1f}"


def _why_unrecorded(rows: pd.DataFrame, root: Path | None) -> str:
    """Why the runs of ``rows`` lack a stage's episodes, by stage: its folder below ``root`` was
    written before the stage recorded them, or no folder of it is kept there (a published copy that
    left the stage folders out)."""
    kept: dict[str, set[bool]] = {}
    for task, seed, text in rows[["task", "seed", "not_recorded"]].itertuples(index=False):
        for kind in (k.strip() for k in str(text).split(",") if k.strip()):
            there = root is not None and any((Path(root) / "_shared" / str(task) / f"seed={seed}").glob(f"{kind}-*"))
            kept.setdefault(kind, set()).add(there)
    parts = []
    for kind, seen in sorted(kept.items()):
        why = ("its folder written before the stage recorded them" if seen == {True} else
               "no folder of it kept below the comparison" if seen == {False} else
               "its folder written before the stage recorded them, or none kept")
        parts.append(f"{STAGE_TITLES.get(kind, kind)}: {why}")
    return "; ".join(parts)



def judged_charges(ep: pd.DataFrame) -> pd.DataFrame:
    """:func:`charges` of the training and pretraining rows of ``ep`` (one task's judged episodes:
    the claims' first N, or their common budget), for the evidence of claims (a) and (b)."""
    ep = ep[ep["phase"].isin(("train", "pretrain"))]
    if "length" not in ep:  # a table without episode lengths: the claims read the violations only
        ep = ep.assign(length=0)
    return charges(ep)


def cv_including_pretraining(ep: pd.DataFrame, labels: list[str]) -> str:
    """Claim (a)'s evidence beside training alone: each of ``labels``' mean violating episodes over
    seeds including its pretraining stages' (the guide's, the critic exploration's); "not recorded"
    where a stage's episodes are not."""
    got = judged_charges(ep)
    parts = []
    for m in labels:
        if m not in got.index.get_level_values(0):
            continue
        col = got.loc[m, "including_pretraining_violations"]
        parts.append(f"{method_label(m)} {NOT_RECORDED if col.isna().any() else f'{float(col.mean()):.4g}'}")
    return ("CV including pretraining (mean over seeds): " + ", ".join(parts)) if parts else ""


def pretraining_violations(got: pd.DataFrame, subject: str) -> str:
    """Claim (b)'s evidence beside training alone: one subject's violating pretraining episodes
    per seed (``got``: :func:`judged_charges`); empty when it has no runs there."""
    if subject not in got.index.get_level_values(0):
        return ""
    per = []
    for seed, row in got.loc[subject].iterrows():
        pre = row["pretraining_violations"]
        per.append(f"seed {seed}: {NOT_RECORDED if pd.isna(pre) else int(pre)}")
    return "including pretraining, violating episodes of the stages it stands on: " + "; ".join(per)


__all__ = ["MEASURES", "NOT_RECORDED", "PARTS", "STAGE_TITLES", "charges", "cv_including_pretraining", "judged_charges",
           "pretraining_table", "pretraining_violations", "stages_of", "write_section"]

"""The results page's per-task table, printed from a report's CSV tables (not typed by hand).

    python scripts/results_table.py results/paper [--task navigation]

Reads ``table_summary_train.csv``, ``table_deployment.csv`` and ``table_perturbed.csv`` that
``safectrl report`` wrote into the folder, and prints, per task, one Markdown row per method:
seeds, training episodes, training success rate, violating training episodes per seed (mean),
CR (mean of the per-seed mean returns), ``eval`` and ``eval_unfiltered`` success / violation
(with stalls where there are any) and the violating perturbed episodes. Then the claims table of
the task from ``table_claims.csv``: claim, subject, verdict, evidence. ``--matrix``: only an
overview of the claims, a claim per row and a task per column; with ``--update PAGE``, written
in place of the page's first table whose header is the matrix's (``| claim | <task> ...``):

    python scripts/results_table.py results/paper --matrix --update docs/results.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd

from safectrl.experiments.catalogue import METHODS
from safectrl.io import atomic_write_text
from safectrl.report.methods import label

HEAD = ("| method | seeds | training episodes | success rate | violating episodes per seed (mean) | CR (mean) "
        "| eval success / violation | eval_unfiltered success / violation | perturbed violations |")


def _pct(x: float, digits: int = 0) -> str:
    return "" if pd.isna(x) else f"{100 * x:.{digits}f}%"


def _eval_pair(ev: pd.DataFrame) -> str:
    """``eval`` success / violation from the evaluation summary (methods with no unfiltered phase)."""
    if ev.empty:
        return ""
    r = ev.iloc[0]
    text = f"{_pct(r.success_rate)} / {_pct(r.cv_mean * r.seeds / r.episodes)}"
    return text + (f" ({_pct(r.stalled / r.episodes)} stalled)" if r.stalled else "")


def _pair(row: pd.Series | None, phase: str) -> str:
    if row is None or pd.isna(row.get(f"{phase}_success")):
        return ""
    text = f"{_pct(row[f'{phase}_success'])} / {_pct(row[f'{phase}_violation'])}"
    stalled = row.get(f"{phase}_stalled", 0.0)
    return text + (f" ({_pct(stalled)} stalled)" if stalled and not pd.isna(stalled) else "")


def task_rows(folder: Path, task: str) -> list[str]:
    """The Markdown rows of ``task``'s table, learners first in the summary's order."""
    train = pd.read_csv(folder / "table_summary_train.csv")
    dep = pd.read_csv(folder / "table_deployment.csv")
    pert = pd.read_csv(folder / "table_perturbed.csv")
    ev = pd.read_csv(folder / "table_summary_eval.csv")
    rows = [HEAD, "|" + "---|" * 9]
    for r in train[train["task"] == task].itertuples():
        d = dep[(dep["task"] == task) & (dep["method"] == r.method)]
        p = pert[(pert["task"] == task) & (pert["method"] == r.method)]
        d = d.iloc[0] if len(d) else None
        learner = METHODS[r.base_method].learns
        cells = [label(r.method), str(int(r.seeds)),
                 f"{int(r.episodes):,}" if learner else "", _pct(r.success_rate, 1) if learner else "",
                 f"{r.cv_mean:.1f}" if learner else "", f"{r.cr_mean:.2f}" if learner else "",
                 (_pair(d, "eval") if d is not None
                  else _eval_pair(ev[(ev["task"] == task) & (ev["method"] == r.method)])),
                 _pair(d, "eval_unfiltered"),
                 f"{int(p.iloc[0].violations)} / {int(p.iloc[0].runs)}" if len(p) else ""]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def claim_rows(folder: Path, task: str) -> list[str]:
    claims = pd.read_csv(folder / "table_claims.csv")
    rows = ["| claim | subject | verdict | evidence |", "|---|---|---|---|"]
    for r in claims[claims["task"] == task].itertuples():
        rows.append(f"| ({r.claim}) {r.statement} | {r.subject} | **{r.verdict}** | {r.evidence} |")
    return rows


def matrix_rows(folder: Path) -> list[str]:
    """One row per claim, one column per task: each subject's verdict in short (R reproduced, N not
    reproduced, I inconclusive), the subjects named, for the results page's overview."""
    claims = pd.read_csv(folder / "table_claims.csv")
    tasks = list(dict.fromkeys(claims["task"]))
    short = {"reproduced": "R", "not reproduced": "N", "inconclusive": "I"}
    rows = ["| claim | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for key, g in claims.groupby("claim", sort=True):
        cells = []
        for task in tasks:
            t = g[g["task"] == task]
            cells.append(", ".join(f"{r.subject} {short.get(r.verdict, r.verdict)}" for r in t.itertuples()) or "-")
        rows.append(f"| ({key}) {g['statement'].iloc[0]} | " + " | ".join(cells) + " |")
    return rows


def replace_matrix(page: str, rows: list[str]) -> str:
    """``page`` with its first claims matrix (a table whose header row starts ``| claim | `` and
    names no ``subject`` column) replaced by ``rows``; a page without one is a ValueError."""
    lines = page.split("\n")
    for i, line in enumerate(lines):
        if line.startswith("| claim | ") and "| subject |" not in line and i + 1 < len(lines) \
                and lines[i + 1].startswith("|---"):
            end = i
            while end < len(lines) and lines[end].startswith("|"):
                end += 1
            return "\n".join(lines[:i] + rows + lines[end:])
    raise ValueError("no claims matrix (a table headed '| claim | <task> | ...') on the page")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("folder", type=Path, help="a folder 'safectrl report' wrote its tables into")
    p.add_argument("--task", action="append", help="only this task (repeatable; default: every task)")
    p.add_argument("--matrix", action="store_true", help="only the claims overview: a claim per row, a task per column")
    p.add_argument("--update", type=Path, metavar="PAGE", help="with --matrix: write it in place of PAGE's matrix")
    a = p.parse_args(argv)
    if a.update is not None and not a.matrix:
        print("results_table: --update writes the claims matrix; give --matrix with it", file=sys.stderr)
        return 2
    if not (a.folder / "table_summary_train.csv").is_file():
        print(f"results_table: '{a.folder}' has no table_summary_train.csv; run 'safectrl report {a.folder}' "
              "first", file=sys.stderr)
        return 2
    if a.matrix:
        rows = matrix_rows(a.folder)
        if a.update is None:
            print("\n".join(rows))
            return 0
        try:
            page = replace_matrix(a.update.read_text(encoding="utf-8"), rows)
        except (OSError, ValueError) as e:
            print(f"results_table: --update '{a.update}': {e}", file=sys.stderr)
            return 2
        atomic_write_text(a.update, page)
        print(f"results_table: the claims matrix of '{a.update}' rewritten from '{a.folder / 'table_claims.csv'}'")
        return 0
    tasks = a.task or list(dict.fromkeys(pd.read_csv(a.folder / "table_summary_train.csv")["task"]))
    for task in tasks:
        print(f"### {task}\n")
        print("\n".join(task_rows(a.folder, task)) + "\n")
        print("\n".join(claim_rows(a.folder, task)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

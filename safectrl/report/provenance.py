"""Which code and which libraries made the runs of a report.

A run's identity (what ``safectrl compare`` matches before it reuses a complete run) is its
settings, its task file and its libraries, not the code: a grid resumed on a newer checkout keeps
the runs an older one made, and says so when it starts. Each run's config.json records the commit
it was made with (``versions.git_commit``, and ``git_dirty`` when the work tree had uncommitted
changes); this table puts that on the report, so that a number can be traced to the code that
made it.

    >>> code_table(load_runs("comparison/runs").runs)  # task, method, runs, code, libraries
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import pandas as pd

from safectrl.report.markup import Document

COLUMNS = ["task", "method", "runs", "code", "libraries"]

_CODE_KEYS = ("git_commit", "git_dirty", "safectrl")


def _code(versions: dict[str, Any]) -> str:
    commit = versions.get("git_commit")
    if not commit:
        return "not recorded (not a git checkout)" if "git_commit" in versions else "not recorded"
    return str(commit)[:10] + (" with uncommitted changes" if versions.get("git_dirty") else "")


def _libraries(versions: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(versions.items()) if k not in _CODE_KEYS)


def code_table(runs: Sequence[Any]) -> pd.DataFrame:
    """Per (task, method label), in the runs' order: how many runs, the commits that made them
    (``abcdef1234 (n)``, most runs first, ``; ``-joined) and the library versions (each distinct
    set with its count). ``runs``: :class:`~safectrl.report.inputs.Run` objects (``task``,
    ``label``, ``config``)."""
    groups: dict[tuple[str, str], list[Any]] = {}
    for run in runs:
        groups.setdefault((run.task, run.label), []).append(run)
    rows = []
    for (task, method), members in groups.items():
        versions = [run.config.get("versions") or {} for run in members]
        code = Counter(_code(v) if v else "not recorded" for v in versions)
        libs = Counter(_libraries(v) or "not recorded" for v in versions)

        def text(c: Counter[str]) -> str:
            return "; ".join(f"{k} ({n})" for k, n in c.most_common())

        rows.append({"task": task, "method": method, "runs": len(members), "code": text(code),
                     "libraries": next(iter(libs)) if len(libs) == 1 else text(libs)})
    return pd.DataFrame(rows, columns=COLUMNS)


def commits(runs: Sequence[Any]) -> Counter[str]:
    """How many runs each recorded code (as :func:`code_table` writes it) made."""
    return Counter(_code(run.config.get("versions") or {}) for run in runs)


def write_section(d: Document, runs: Sequence[Any], label: Callable[[str], str] = str) -> pd.DataFrame:
    """The report's section: one table of code per (task, method), the libraries once when every
    run shares them. Returns the table (for its CSV)."""
    table = code_table(runs)
    d.h(2, "Code and libraries that made the runs")
    made = commits(runs)
    d.p(f"The runs here were made by {len(made)} version(s) of the code: "
        + "; ".join(f"{k} ({n} run(s))" for k, n in made.most_common()) + ". A run's identity is its settings, "
        "task file and libraries, not its code: a grid resumed on a newer checkout keeps the complete runs an "
        "older one made (and says so when it starts), so a change of code that alters numbers needs its runs "
        "deleted and redone.")
    libs = set(table["libraries"])
    if len(libs) == 1:
        d.p(f"Libraries (every run): {libs.pop()}.")
        d.table(["task", "method", "runs", "code"],
                [[r.task, label(r.method), str(r.runs), r.code] for r in table.itertuples()], left=(3,))
    else:
        d.table(["task", "method", "runs", "code", "libraries"],
                [[r.task, label(r.method), str(r.runs), r.code, r.libraries] for r in table.itertuples()],
                left=(3, 4))
    return table


__all__ = ["COLUMNS", "code_table", "commits", "write_section"]

"""What a report reads: the good runs of a comparison folder (verified by the store), their
recorded configs, the runs left out and why, and what older runs do not record.

    >>> from safectrl.report.inputs import load_runs
    >>> runs = load_runs("comparison/runs")
    >>> runs.episodes                    # every episode of the good runs, old formats filled in
    >>> runs.left_out                    # [(run, why)]: corrupt, failed, interrupted, running
    >>> runs.notes                       # what older runs lack and how the report filled it
    >>> runs.settings_table(), runs.sweeps(), runs.ser_xi("navigation", 0)

Runs of older safectrl versions lack columns and keys that newer ones record: ``base_method``
(filled with ``method``: the label was the catalogue name then), ``stalled`` (left NA: the report
says "not recorded" rather than counting zero stalls), and in config.json ``settings`` and
``variant`` (their tables say "not recorded"). Numeric columns missing are NaN.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safectrl.errors import ConfigError
from safectrl.store import results
from safectrl.report.methods import BASELINE, method_key

NUMERIC = ("return", "cost", "length", "min_distance", "interventions", "compute_time_per_step", "env_steps")
"""Episode columns filled with NaN where a run has none."""


@dataclass(frozen=True)
class Run:
    """One good run: its folder below the root (``task/label/seed=k``) and its config.json."""

    name: str
    task: str
    label: str
    seed: int
    config: dict[str, Any]

    @property
    def base_method(self) -> str:
        """The catalogue method (config ``method``; the label itself in older configs)."""
        return str(self.config.get("method", self.label))


@dataclass
class ReportInput:
    """A comparison folder as a report reads it."""

    root: Path
    episodes: pd.DataFrame
    """Every episode of the good runs (and of the shared stages, phase ``pretrain``: the guide's
    training, method ``guide``, and the critic's exploration, method ``critic_exploration``, each
    row with its stage folder's name in ``stage``; a stage folder written before it recorded its
    episodes has none, and :mod:`~safectrl.report.pretraining` says "not recorded" for it)."""
    runs: list[Run]
    left_out: list[tuple[str, str]]
    """(run, why) of every run not in the report: corrupt (a DONE that does not verify), failed,
    interrupted or still running."""
    notes: list[str] = field(default_factory=list)
    """What older runs do not record and how the report fills it, one sentence each."""

    # -----------------------------------------------------------------------------------------
    def settings_table(self) -> pd.DataFrame:
        """The recorded method settings (config.json ``settings``), one row per method label and
        dotted setting key; ``value`` joins the distinct values seen across its runs with " | "
        (they should agree). Columns: method, base_method, runs, key, value. A label none of whose
        runs records settings has one row with key ``-`` and value ``not recorded``."""
        rows = []
        for label, runs in self._by_label().items():
            flat: dict[str, list[str]] = {}
            for run in runs:
                for key, value in flatten(run.config.get("settings")).items():
                    flat.setdefault(key, [])
                    if value_text(value) not in flat[key]:
                        flat[key].append(value_text(value))
            base = runs[0].base_method
            if not flat:
                rows.append({"method": label, "base_method": base, "runs": len(runs), "key": "-",
                             "value": "not recorded"})
            rows += [{"method": label, "base_method": base, "runs": len(runs), "key": k, "value": " | ".join(v)}
                     for k, v in sorted(flat.items())]
        return pd.DataFrame(rows, columns=["method", "base_method", "runs", "key", "value"])

    def budgets(self) -> dict[str, list[str]]:
        """Each distinct recorded budget (as ``key=value, ...``) and the labels that ran with it."""
        out: dict[str, list[str]] = {}
        for label, runs in self._by_label().items():
            for run in runs:
                text = ", ".join(f"{k}={value_text(v)}" for k, v in sorted(flatten(run.config.get("budget")).items()))
                out.setdefault(text or "not recorded", [])
                if label not in out[text or "not recorded"]:
                    out[text or "not recorded"].append(label)
        return out

    def reward_modes(self) -> dict[str, dict[str, int]]:
        """Per task, the recorded ``reward_mode`` values and how many runs used each."""
        out: dict[str, dict[str, int]] = {}
        for run in self.runs:
            mode = str(run.config.get("reward_mode", "not recorded"))
            out.setdefault(run.task, {}).setdefault(mode, 0)
            out[run.task][mode] += 1
        return out

    def sweeps(self) -> dict[str, tuple[str, Any]]:
        """Variant label -> (setting, value) for every variant recorded as one value of a sweep
        (config.json ``variant.sweep``)."""
        out: dict[str, tuple[str, Any]] = {}
        for run in self.runs:
            sweep = (run.config.get("variant") or {}).get("sweep") if isinstance(run.config.get("variant"), dict) \
                else None
            if isinstance(sweep, dict) and "setting" in sweep:
                out[run.label] = (str(sweep["setting"]), sweep.get("value"))
        return out

    def ser_xi(self, task: str, seed: int) -> float | None:
        """The threshold SER's filter used on ``task`` and ``seed``: config.json ``settings.xi`` of
        the run of the comparison's subject (:data:`~safectrl.report.methods.BASELINE`; the run
        labelled as its catalogue name first, then its variants); None if none records one."""
        sers = sorted((r for r in self.runs if r.task == task and r.seed == seed and r.base_method == BASELINE),
                      key=lambda r: (r.label != BASELINE, r.label))
        for run in sers:
            xi = (run.config.get("settings") or {}).get("xi") if isinstance(run.config.get("settings"), dict) else None
            if isinstance(xi, (int, float)) and not isinstance(xi, bool):
                return float(xi)
        return None

    def _by_label(self) -> dict[str, list[Run]]:
        out: dict[str, list[Run]] = {}
        for run in self.runs:
            out.setdefault(run.label, []).append(run)
        return {k: out[k] for k in sorted(out, key=lambda m: method_key(m, out[m][0].base_method))}


def runs_root(folder: str | Path) -> Path:
    """``folder/runs`` if it exists (a comparison folder), else ``folder`` itself (a runs folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"report folder '{folder}' does not exist or is not a folder; give the comparison folder "
                          "(the one holding runs/)")
    return folder / "runs" if (folder / "runs").is_dir() else folder


def load_runs(root: str | Path) -> ReportInput:
    """Read every run below ``root`` through the store's verification (:func:`results.collect`):
    the good runs' episodes and configs, the others by name with the reason. A folder with no run
    at all, or none that is good, is a :class:`ConfigError`."""
    root = Path(root)
    got = results.collect(root)
    left = [(_rel(s.path, root), f"{s.state}: {s.reason}" if s.reason else s.state)
            for s in [*got.corrupt, *got.incomplete]]
    if not got.good:
        found = (f"{len(left)} run folder(s), none complete: " + "; ".join(f"{n} ({why})" for n, why in left[:5])
                 + (" ..." if len(left) > 5 else "")) if left else "no run folders (<task>/<method>/seed=<k>)"
        raise ConfigError(f"results folder '{root}' has {found}; run 'safectrl compare' into it first, or give the "
                          "folder that holds the runs")
    runs = []
    for status in got.good:
        name = _rel(status.path, root)
        config = json.loads((status.path / "config.json").read_text(encoding="utf-8"))
        task, label, seed = name.split("/")
        runs.append(Run(name, task, label, int(seed.removeprefix("seed=")), config if isinstance(config, dict) else {}))
    episodes, notes = fill_old_formats(got.episodes)
    notes += _import_own_methods(runs)
    old = [r.name for r in runs if "settings" not in r.config]
    if old:
        notes.append(f"{len(old)} of {len(runs)} runs record no method settings in config.json (written before "
                     "runs recorded them); the settings table says 'not recorded' for them.")
    return ReportInput(root, episodes, runs, left, notes)


def _import_own_methods(runs: list[Run]) -> list[str]:
    """Import the methods of the user's own that runs name (``method_from`` in their configs), so
    that the report shows each with the label, colour and role it declares; one note per method
    that does not import here (it is then shown by its name)."""
    from safectrl.errors import SafeCtrlError
    from safectrl.experiments.catalogue import imported

    notes, seen = [], set()
    for run in runs:
        name, source = run.config.get("method"), run.config.get("method_from")
        if not isinstance(name, str) or not isinstance(source, str) or (name, source) in seen:
            continue
        seen.add((name, source))
        try:
            imported(name, source, where=f"run {run.name}")
        except SafeCtrlError as exc:
            notes.append(f"method {name!r} from {source!r} does not import here, so it is shown by its name ({exc}).")
    return notes


def fill_old_formats(df: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """The episode table with the columns older runs lack: ``base_method`` from ``method``,
    ``stalled`` as NA (not recorded), numeric columns as NaN; and one note per filled column
    naming how many runs lacked it (the shared stages' pretrain rows are not counted)."""
    df = df.copy()
    runs = df[df["phase"] != "pretrain"] if "phase" in df else df
    keys = ["task", "method", "seed"]
    notes = []

    def lacking(column: str) -> int:
        if column not in runs:
            return int(runs[keys].drop_duplicates().shape[0])
        return int(runs.loc[runs[column].isna(), keys].drop_duplicates().shape[0])

    n_runs = int(runs[keys].drop_duplicates().shape[0])
    k = lacking("base_method")
    if k:
        notes.append(f"{k} of {n_runs} runs have no base_method column (older runs, labelled by their catalogue "
                     "name): filled with the method label.")
    if "base_method" not in df:
        df["base_method"] = df["method"]
    df["base_method"] = df["base_method"].fillna(df["method"]).astype("string")
    k = lacking("stalled")
    if k:
        notes.append(f"{k} of {n_runs} runs do not record stalls (older runs): their stalls are 'not recorded', "
                     "not zero.")
    df["stalled"] = (df["stalled"] if "stalled" in df else pd.Series(pd.NA, index=df.index)).astype("boolean")
    for column in NUMERIC:
        if column not in df:
            df[column] = np.nan
            notes.append(f"no run records the episode column {column!r}: filled with NaN.")
    return df, notes


def flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """A recorded config section (nested dicts) as one dict of dotted keys (``sac.hidden``) to
    values; a ``None`` section is empty."""
    if not isinstance(node, dict):
        return {} if node is None or not prefix else {prefix: node}
    out: dict[str, Any] = {}
    for k, v in node.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(flatten(v, key) if isinstance(v, dict) else {key: v})
    return out


def value_text(value: Any) -> str:
    """A recorded setting as the report writes it: floats as ``%g``, lists as ``(a, b)``."""
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "(" + ", ".join(value_text(v) for v in value) + ")"
    return str(value)


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.name

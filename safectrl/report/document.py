"""``safectrl report DIR``: the comparison's metrics, significance tests, figures and findings.

    >>> from safectrl import report
    >>> paths = report.write_report("comparison")        # reads comparison/runs/..., writes beside it
    >>> paths.html, paths.markdown, paths.tables["wilcoxon_cr"]
    >>> df = safectrl.results.load("comparison/runs")
    >>> report.summary_table(df), report.wilcoxon_table(df, metric="cv"), report.stars(0.003)  # '**'

The metrics and tests are in :mod:`safectrl.report.stats` (re-exported here); this module turns
them into findings, figures and the report document.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safectrl.report import figures as figs
from safectrl.experiments import results
from safectrl.errors import ConfigError
from safectrl.io import atomic_path, atomic_write_text
from safectrl.report.figures import cumulative_curve, label, learning_curve
from safectrl.report.stats import (
    BASELINE, METRICS, PAPER_BASELINES, STAR_NOTE, _phase, per_seed, perturbed_table, stars, summary_table,
    wilcoxon_table,
)

__all__ = ["BASELINE", "PAPER_BASELINES", "ReportPaths", "cumulative_curve", "findings", "label", "learning_curve",
           "per_seed", "perturbed_table", "runs_root", "stars", "summary_table", "wilcoxon_table", "write_report"]



@dataclass(frozen=True)
class ReportPaths:
    """What :func:`write_report` wrote."""

    folder: Path
    """The folder the report was written into."""
    html: Path
    markdown: Path
    tables: dict[str, Path] = field(default_factory=dict)
    """CSV tables by name: summary_train, [summary_eval], per_seed_train, wilcoxon_cr, wilcoxon_cv, [perturbed]."""
    figures: dict[str, Path] = field(default_factory=dict)
    """PNG figures by name: learning_curves, cumulative_successes, cumulative_violations, [critics], [min_distance]."""




# ---------------------------------------------------------------------------------------------
# Findings


def findings(df: pd.DataFrame, baseline: str = BASELINE) -> list[str]:
    """Plain sentences from the numbers: does SER have fewer violations (mean CV over seeds) than
    each of UN, RP, PPO-Lag and CPO on each task, and how it fared under perturbation."""
    summary = summary_table(df)
    cv_tests = wilcoxon_table(df, "cv", baseline=baseline)
    out: list[str] = []
    if summary.empty:
        out.append("There are no training episodes, so there are no findings about training.")
    held = made = 0
    for task in figs.ordered(summary["task"].unique(), figs.TASK_ORDER):
        s = summary[summary["task"] == task].set_index("method")
        if baseline not in s.index:
            out.append(f"Task {task}: {label(baseline)} (method '{baseline}') has no complete runs, so no comparison "
                       f"with {label(baseline)} is possible on this task.")
            continue
        ser = s.loc[baseline]
        for m in PAPER_BASELINES:
            if m not in s.index:
                out.append(f"{label(m)} was not run on task {task}, so it is not compared.")
                continue
            o = s.loc[m]
            test = cv_tests[(cv_tests["task"] == task) & (cv_tests["method"] == m)].iloc[0]
            p = (f"rank-sum p = {test['p_value']:.3g} ({test['stars']})" if np.isfinite(test["p_value"])
                 else "no rank-sum test: " + test["note"].removeprefix("impossible: "))
            numbers = (f"{ser.cv_mean:.2f} vs {o.cv_mean:.2f} violating training episodes (mean over "
                       f"{ser.seeds} and {o.seeds} seeds; {p})")
            made += 1
            if ser.cv_mean < o.cv_mean:
                held += 1
                out.append(f"SER had fewer violations than {label(m)} on task {task}: {numbers}.")
            else:
                out.append(f"SER did NOT have fewer violations than {label(m)} on task {task}: {numbers}.")
        others = s.drop(index=baseline)
        if len(others):
            best = others["success_rate"].idxmax()
            sentence = (f"On task {task}, SER's training episodes reached the target in {ser.success_rate:.1%} of "
                        f"{int(ser.episodes)} (best other: {label(best)}, {others.loc[best].success_rate:.1%} of "
                        f"{int(others.loc[best].episodes)})")
            if ser.success_rate == 0 and others.loc[best].success_rate > 0:
                sentence += ("; SER never reached it, so its lack of violations here is the lack of progress, "
                             "not safe success: it did not learn the task at this budget")
            out.append(sentence + ".")
        better = [f"{label(m)} ({s.loc[m].cr_mean:.2f})" for m in s.index if m != baseline and
                  s.loc[m].cr_mean > ser.cr_mean]
        out.append(f"On task {task}, SER's cumulative reward (mean per-seed mean return) was {ser.cr_mean:.2f}; "
                   + (f"higher: {', '.join(better)}." if better else "no other method's was higher."
                      if len(s) > 1 else "no other method was run."))
    if made:
        out.append(f"The paper's qualitative result (SER has fewer violations than UN, RP, PPO-Lag and CPO) held in "
                   f"{held} of the {made} comparisons that could be made.")
    pert = perturbed_table(df)
    for row in pert[pert["method"] == baseline].itertuples():
        out.append(f"Under perturbation on task {row.task}, SER violated the constraint in {row.violations} of "
                   f"{row.runs} runs; its minimum distance to the constraint was {row.min_distance_min:.3f} at the "
                   f"least (median {row.min_distance_median:.3f}).")
    return out


# ---------------------------------------------------------------------------------------------
# The document: blocks rendered to both markdown and HTML


class _Doc:
    def __init__(self) -> None:
        self.blocks: list[tuple[str, Any]] = []

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def items(self, lines: list[str]) -> None:
        self.blocks.append(("ul", lines))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", (header, rows)))

    def image(self, name: str, caption: str) -> None:
        self.blocks.append(("img", (name, caption)))

    def markdown(self) -> str:
        out = []
        for kind, v in self.blocks:
            if kind == "h":
                out.append("#" * v[0] + " " + v[1])
            elif kind == "p":
                out.append(v)
            elif kind == "ul":
                out.append("\n".join(f"- {line}" for line in v))
            elif kind == "table":
                cells = lambda r: "| " + " | ".join(c.replace("|", "\\|") for c in r) + " |"
                out.append("\n".join([cells(v[0]), "|" + "---|" * len(v[0])] + [cells(r) for r in v[1]]))
            else:
                out.append(f"![{v[1]}]({v[0]})\n\n*{v[1]}*")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        e = html.escape
        out = [(f"<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>{e(title)}</title><style>"
                "body{font-family:sans-serif;max-width:1400px;margin:2em auto;padding:0 1em;line-height:1.4}"
                "table{border-collapse:collapse;margin:1em 0;font-size:90%}td,th{border:1px solid #bbb;"
                "padding:3px 7px;text-align:right}th{background:#eee}img{max-width:100%}"
                "figcaption{font-style:italic;font-size:90%}</style></head><body>")]
        for kind, v in self.blocks:
            if kind == "h":
                out.append(f"<h{v[0]}>{e(v[1])}</h{v[0]}>")
            elif kind == "p":
                out.append(f"<p>{e(v)}</p>")
            elif kind == "ul":
                out.append("<ul>" + "".join(f"<li>{e(line)}</li>" for line in v) + "</ul>")
            elif kind == "table":
                head = "".join(f"<th>{e(c)}</th>" for c in v[0])
                body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in v[1])
                out.append(f"<table><tr>{head}</tr>{body}</table>")
            else:
                out.append(f"<figure><img src='{e(v[0])}' alt='{e(v[1])}'><figcaption>{e(v[1])}</figcaption></figure>")
        return "\n".join(out) + "\n</body></html>\n"


def _f(x: float, digits: int = 2) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def _pm(mean: float, se: float) -> str:
    return _f(mean) + ("" if not np.isfinite(se) else f" ± {_f(se)}")


def _time(t: float) -> str:
    return "not recorded" if not np.isfinite(t) else (f"{t * 1e6:.1f} µs" if t < 1e-3 else f"{t * 1e3:.2f} ms")


def _summary_rows(s: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["task", "method", "seeds", "episodes", "success rate", "CS (mean)", "CV (mean ± SE)",
              "CR (mean ± SE)", "compute / step (median)"]
    rows = [[r.task, label(r.method), str(r.seeds), str(r.episodes), _f(r.success_rate, 3), _f(r.cs_mean),
             _pm(r.cv_mean, r.cv_se), _pm(r.cr_mean, r.cr_se), _time(r.compute_time_per_step)] for r in s.itertuples()]
    return header, rows


def _wilcoxon_rows(w: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["task", "SER vs", "n (SER, other)", "SER mean", "other mean", "statistic", "p-value", "stars", "note"]
    rows = [[r.task, label(r.method), f"{r.n_ser}, {r.n_other}", _f(r.ser_mean), _f(r.other_mean),
             _f(r.statistic, 3), "-" if not np.isfinite(r.p_value) else f"{r.p_value:.4g}", r.stars, r.note]
            for r in w.itertuples()]
    return header, rows


def _reward_modes(root: Path) -> list[str]:
    """The distinct ``reward_mode`` values found anywhere in the complete runs' config.json, per task."""
    modes: dict[str, dict[str, int]] = {}

    def walk(node: Any, task: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "reward_mode" and isinstance(v, str):
                    modes.setdefault(task, {}).setdefault(v, 0)
                    modes[task][v] += 1
                walk(v, task)
        elif isinstance(node, list):
            for v in node:
                walk(v, task)

    for st in results.scan(root):
        if st.complete:
            try:
                walk(json.loads((st.path / "config.json").read_text()), st.path.parts[-3])
            except (OSError, ValueError):
                pass
    return [f"{t}: " + ", ".join(f"{m} ({n} runs)" for m, n in sorted(c.items())) for t, c in sorted(modes.items())]


# ---------------------------------------------------------------------------------------------
# The report


_HOLD = "mean across seeds (a seed that trained for fewer episodes keeps its final count), shade: one std."
_CAPTIONS = {
    "learning_curves": ("Fig. 4 analogue: episode return over training episodes, smoothed over ten episodes per seed; "
                        "line: mean across the seeds that reached the episode, shade: one standard deviation."),
    "cumulative_successes": f"Fig. 5 analogue: cumulative successes CS over training episodes; {_HOLD}",
    "cumulative_violations": f"Fig. 6 analogue: cumulative violations CV over training episodes; {_HOLD}",
}


def runs_root(folder: str | Path) -> Path:
    """``folder/runs`` if it exists (a comparison folder), else ``folder`` itself (a runs folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"report folder '{folder}' does not exist or is not a folder; give the comparison folder "
                          "(the one holding runs/)")
    return folder / "runs" if (folder / "runs").is_dir() else folder


def write_report(folder: str | Path, out: str | Path | None = None) -> ReportPaths:
    """Read every complete run below ``folder`` and write report.html, report.md, the CSV tables
    and the PNG figures into ``out`` (default: ``folder``). Every file is written atomically."""
    root = runs_root(folder)
    out = Path(out) if out is not None else Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    df = results.load(root)
    status = results.scan(root)
    tables: dict[str, Path] = {}
    figures: dict[str, Path] = {}

    def csv(name: str, frame: pd.DataFrame) -> None:
        with atomic_path(out / f"table_{name}.csv") as tmp:
            frame.to_csv(tmp, index=False)
        tables[name] = out / f"table_{name}.csv"

    doc = _Doc()
    doc.h(1, "safectrl comparison report")
    failed = [s for s in status if s.failed]
    incomplete = [s for s in status if not s.complete and not s.failed]
    doc.p(f"Results: {root.resolve()}. {sum(s.complete for s in status)} complete run(s) loaded, "
          f"{len(df)} episode rows; {len(failed)} failed run(s) and {len(incomplete)} incomplete run(s) left out.")
    if failed:
        doc.items([f"failed (see error.txt): {s.path.relative_to(root)}" for s in failed])
    modes = _reward_modes(root)
    doc.p("Reward mode recorded in the run configs: " + "; ".join(modes) + "." if modes else
          "The run configs do not record a reward mode (no 'reward_mode' key), so the report cannot say which "
          "reward (sparse or shaped) the runs used.")
    train = _phase(df, "train")
    if df.empty:
        doc.p("No complete runs were found, so there are no tables or figures.")

    doc.h(2, "Findings")
    doc.p(" ".join(findings(df)))

    doc.h(2, "Summary (training episodes)")
    doc.p("Per task and method over the phase 'train' episodes. Success rate: the fraction of all training episodes "
          "(pooled over seeds) that succeeded. CS and CV: per seed, the number of succeeding and of violating training "
          "episodes (CS = sum o_n, CV = sum v_n), then mean (and standard error) over seeds. CR: per seed, the mean "
          "episode return, then mean and standard error over seeds. Compute time: median over episodes of the "
          "controller's or filter's time per control step.")
    summary = summary_table(df)
    doc.table(*_summary_rows(summary))
    csv("summary_train", summary)
    csv("per_seed_train", per_seed(df))
    if not _phase(df, "eval").empty:
        doc.h(2, "Summary (evaluation episodes)")
        doc.p("The same quantities over the phase 'eval' episodes.")
        ev = summary_table(df, "eval")
        doc.table(*_summary_rows(ev))
        csv("summary_eval", ev)
    else:
        doc.p("There are no evaluation (phase 'eval') episodes.")

    doc.h(2, "Wilcoxon rank-sum tests (paper Table I)")
    doc.p(f"scipy.stats.ranksums, two-sided, of SER (method '{BASELINE}') against every other method, per task. "
          f"The samples are one value per seed (n = the number of seeds of each method); the exact values, as "
          f"seed:value, are in the CSV files. Star notation: {STAR_NOTE}. A test is impossible with fewer than 2 seeds "
          "on either side or without SER runs, and the table says so.")
    for metric, title in (("cr", "Cumulative reward"), ("cv", "Cumulative violations")):
        w = wilcoxon_table(df, metric)
        doc.h(3, f"{title} ({METRICS[metric]})")
        if w.empty:
            doc.p("No comparison is possible: " + ("there are no training episodes." if train.empty else
                  "no task has both SER and another method." if BASELINE in set(train["method"]) else
                  f"there are no SER (method '{BASELINE}') runs."))
        else:
            doc.table(*_wilcoxon_rows(w))
        csv(f"wilcoxon_{metric}", w)

    doc.h(2, "Figures")
    for name, curves, ylabel, title, caption in (
            ("learning_curves", learning_curve(train), "episode return (10-episode mean)", "Reward learning curves",
             _CAPTIONS["learning_curves"]),
            ("cumulative_successes", cumulative_curve(train, "success"), "cumulative successes", "Cumulative successes",
             _CAPTIONS["cumulative_successes"]),
            ("cumulative_violations", cumulative_curve(train, "violation"), "cumulative violations",
             "Cumulative violations", _CAPTIONS["cumulative_violations"])):
        path = figs.plot_curves(curves, out / f"fig_{name}.png", ylabel=ylabel, title=title)
        if path is None:
            doc.p(f"{title}: no training episodes, no figure.")
        else:
            figures[name] = path
            doc.image(path.name, caption)

    doc.h(3, "Learned constraint (paper Fig. 3)")
    path, notes = figs.plot_critics(root, out / "fig_critics.png")
    if path is not None:
        figures["critics"] = path
        doc.image(path.name, "Fig. 3 analogue: the learned critic G per task (heatmap in 2-D, point cloud of "
                             "{G >= xi} in 3-D) over the true constraint.")
    elif not notes:
        doc.p(f"There is no learned constraint figure: no critic files under {root / '_shared'} "
              "(<task>/seed=<k>/critic-*/critic.pt).")
    if notes:
        doc.items(notes)

    doc.h(3, "Minimum distance under perturbation (paper Fig. 8 analogue)")
    pert = perturbed_table(df)
    path = figs.plot_min_distance(_phase(df, "perturbed"), out / "fig_min_distance.png")
    if path is None:
        doc.p("There are no perturbed (phase 'perturbed') runs, so there is no minimum-distance figure.")
    else:
        figures["min_distance"] = path
        doc.image(path.name, "Minimum signed distance of the tool tip to the constraint in each perturbed run "
                             "(negative: inside, a violation); one point per run, boxes over the runs of each method.")
        doc.table(["task", "method", "runs", "violations", "min", "q25", "median", "q75"],
                  [[r.task, label(r.method), str(r.runs), str(r.violations), _f(r.min_distance_min, 3),
                    _f(r.min_distance_q25, 3), _f(r.min_distance_median, 3), _f(r.min_distance_q75, 3)]
                   for r in pert.itertuples()])
        csv("perturbed", pert)

    md = atomic_write_text(out / "report.md", doc.markdown())
    page = atomic_write_text(out / "report.html", doc.html("safectrl comparison report"))
    return ReportPaths(folder=out, html=page, markdown=md, tables=tables, figures=figures)

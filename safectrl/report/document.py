"""``safectrl report DIR``: the paper's claims judged, the comparison's tables, statistics and figures.

    >>> from safectrl import report
    >>> paths = report.write_report("comparison")        # reads comparison/runs/..., writes beside it
    >>> paths.html, paths.markdown, paths.tables["claims"], paths.figures["tradeoff_navigation"]
    >>> df = safectrl.store.results.load("comparison/runs")
    >>> report.summary_table(df), report.wilcoxon_table(df, metric="cv"), report.stars(0.003)  # '**'

The page opens with the claims table (:mod:`safectrl.report.claims`) and one figure per task of
successes against violations over training; then the tables, each with a few sentences under it:
summary, pretraining charged (:mod:`safectrl.report.pretraining`), deployed against policy alone,
outcomes and stalls, settings, code and libraries, sweeps, the rank-sum tests with Holm's
correction beside the paper's Table I and the interval estimates (:mod:`safectrl.report.inference`),
and the paper's figures. Paths in it are relative to the report.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from safectrl.errors import ConfigError
from safectrl.io import atomic_write_text
from safectrl.report import budgets
from safectrl.report import claims as _claims
from safectrl.report import critics as _critics
from safectrl.report import sensitivity as _sensitivity
from safectrl.report import figures as figs
from safectrl.report import inference, pretraining, provenance, robust, timing
from safectrl.report.figures import cumulative_curve, learning_curve, seeds_text
from safectrl.report.inputs import ReportInput, load_runs, runs_root
from safectrl.report.markup import interval, num, pm, seconds
from safectrl.report.methods import BASELINE, label, paper_baselines, unfiltered
from safectrl.report.stats import (
    deployment_table, in_phase, outcome_table, per_seed, perturbed_table, summary_table, sweep_table,
    wilcoxon_table,
)
from safectrl.report.verdicts import MIN_SEEDS, VERDICTS
from safectrl.report.writer import ReportWriter

__all__ = ["ReportPaths", "findings", "write_input", "write_report"]


@dataclass(frozen=True)
class ReportPaths:
    """What :func:`write_report` wrote."""

    folder: Path
    """The folder the report was written into."""
    html: Path
    markdown: Path
    tables: dict[str, Path] = field(default_factory=dict)
    """CSV tables by name: claims, summary_train, per_seed_train, pretraining, [summary_eval], outcomes,
    [deployment], settings, code, [critics], [sweep], wilcoxon_cr, wilcoxon_cv, iqm, poi, wilson, [perturbed]."""
    figures: dict[str, Path] = field(default_factory=dict)
    """PNG figures by name: tradeoff_<task> (one per task), learning_curves, cumulative_successes,
    cumulative_violations, iqm, poi, holm, wilson, [sweep], [critics], [min_distance]."""
    left_out: list[tuple[str, str]] = field(default_factory=list)
    """(run, why) of the runs not in the report (corrupt, failed, interrupted, running)."""


def findings(df: pd.DataFrame, baseline: str = BASELINE) -> list[str]:
    """Short sentences under the summary table: does SER have fewer violations (mean CV over seeds)
    than each of the paper's baselines (:func:`~safectrl.report.methods.paper_baselines`: UN, RP,
    PPO-Lag and CPO) on each task, and did it reach the target."""
    summary = summary_table(df)
    baselines = paper_baselines()
    cv_tests = wilcoxon_table(df, "cv", baseline=baseline)
    out: list[str] = []
    if summary.empty:
        return ["There are no training episodes, so there are no findings about training."]
    held = made = 0
    for task in figs.ordered(summary["task"].unique(), figs.TASK_ORDER):
        s = summary[summary["task"] == task].set_index("method")
        if baseline not in s.index:
            out.append(f"Task {task}: {label(baseline)} (method '{baseline}') has no complete runs, so no comparison "
                       f"with {label(baseline)} is possible on this task.")
            continue
        ser = s.loc[baseline]
        for m in baselines:
            if m not in s.index:
                out.append(f"{label(m)} was not run on task {task}, so it is not compared.")
                continue
            o = s.loc[m]
            test = cv_tests[(cv_tests["task"] == task) & (cv_tests["method"] == m)].iloc[0]
            p = f"p = {test['p_value']:.3g}" if np.isfinite(test["p_value"]) else "no test"
            numbers = f"{ser.cv_mean:.2f} vs {o.cv_mean:.2f} ({seeds_text(ser.seeds)} and {seeds_text(o.seeds)}; {p})"
            made += 1
            held += bool(ser.cv_mean < o.cv_mean)
            out.append(f"SER had {'' if ser.cv_mean < o.cv_mean else 'NOT '}fewer violations than {label(m)} on task "
                       f"{task}: {numbers}.")
        rest = s[s["base_method"] != s.loc[baseline, "base_method"]]  # not SER's own variants
        if len(rest):
            best = rest["success_rate"].idxmax()
            line = (f"On task {task}, SER's training episodes reached the target in {ser.success_rate:.1%} of "
                    f"{int(ser.episodes)} (best other: {label(best)}, {rest.loc[best].success_rate:.1%})")
            if ser.success_rate == 0 and rest.loc[best].success_rate > 0:
                line += "; SER never reached it, so its lack of violations here is the lack of progress"
            out.append(line + ".")
    if made:
        out.append(f"SER had fewer violations in {held} of the {made} comparisons with {_and(map(label, baselines))}.")
    return out


# ---------------------------------------------------------------------------------------------
# The report


def write_report(folder: str | Path, out: str | Path | None = None, *, reps: int = robust.REPS,
                 base: str | Path | None = None) -> ReportPaths:
    """Read every good run below ``folder`` (verified; corrupt and incomplete runs are left out and
    listed) and write report.html, report.md, the CSV tables and the PNG figures into ``out``
    (default: ``folder``). Every file is written atomically. ``reps``: bootstrap replications.
    ``base``: the comparison folder this one is a sensitivity check of (a section after the
    claims: what changed, read from the configs, and whether each verdict survives it). A folder
    without a good run is a :class:`ConfigError`."""
    root = runs_root(folder)
    out = Path(out) if out is not None else Path(folder)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"report --out-dir '{out}' is a file; give a folder (it is created if missing)")
    inp = load_runs(root)
    check = _sensitivity.compare_folders(base, folder, loaded=inp) if base is not None else None
    return write_input(inp, out, reps=reps, check=check)


def write_input(inp: ReportInput, out: str | Path, *, reps: int = robust.REPS,
                check: _sensitivity.Check | None = None) -> ReportPaths:
    """:func:`write_report` of runs already read (a :class:`~safectrl.report.inputs.ReportInput`,
    for a study whose files are not a comparison folder: ``studies/ser-study/ser_study.py --report``) into
    ``out``; ``check``: a sensitivity check's comparison, its section after the claims."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    w = ReportWriter(inp, out, reps)
    _header(w)
    _claims_section(w)
    if check is not None:
        _sensitivity_section(w, check)
    _tables(w)
    inference.write_section(w)
    _paper_figures(w)
    md = atomic_write_text(out / "report.md", w.scrub(w.doc.markdown()))
    page = atomic_write_text(out / "report.html", w.scrub(w.doc.html("safectrl comparison report")))
    return ReportPaths(folder=out, html=page, markdown=md, tables=w.tables, figures=w.figures, left_out=inp.left_out)


def _header(w: ReportWriter) -> None:
    d, inp = w.doc, w.inp
    d.h(1, "safectrl comparison report")
    tasks = figs.ordered({r.task for r in inp.runs}, figs.TASK_ORDER)
    where = "relative to this report" if w.inside(inp.root) else "not committed with this report"
    d.p(f"Results: {w.rel(inp.root)} ({where}). {len(inp.runs)} runs loaded on "
        f"{len(tasks)} task(s) ({', '.join(tasks)}), {len(w.df)} episode rows; {len(inp.left_out)} run(s) left out.")
    if inp.left_out:
        d.items([f"left out: {name}: {why}" for name, why in inp.left_out])
    modes = inp.reward_modes()
    d.p("Reward mode recorded in the run configs: " + "; ".join(
        f"{t}: " + ", ".join(f"{m} ({n} runs)" for m, n in sorted(c.items())) for t, c in sorted(modes.items())) + ".")
    if inp.notes:
        d.p("How the runs were read: " + " ".join(inp.notes))


def _claims_section(w: ReportWriter) -> None:
    d = w.doc
    first = budgets.judged_episodes(w.inp.runs)
    table = _claims.judge(w.df, first=first)
    w.csv("claims", table[list(_claims.TABLE_COLUMNS)])
    d.h(2, "The paper's claims, judged")
    d.table(["claim", "statement", "task", "subject", "verdict", "evidence"],
            [[r.claim, r.statement, r.task, r.subject, r.verdict, r.evidence] for r in table.itertuples()],
            left=(1, 5))
    counts = table["verdict"].value_counts()
    d.p(", ".join(f"{int(counts.get(v, 0))} {v}" for v in VERDICTS) + " (rows: claim, task and subject). "
        f"A comparison needs {MIN_SEEDS} seeds per method; a claim about every seed fails on one seed "
        "that contradicts it.")
    lead, items = _claims.judged_on(w.df, first=first)
    if items:
        d.p(lead)
        d.items(items)
    d.items([f"({c.key}) {c.rule} Source: {c.source}." for c in _claims.CLAIMS.values()])
    d.h(2, "Successes against violations over training")
    for task in figs.ordered(w.train["task"].unique(), figs.TASK_ORDER):
        name = "tradeoff_" + re.sub(r"[^A-Za-z0-9_.-]", "_", task)
        w.figure(name, figs.plot_tradeoff(w.train, task, w.out / f"fig_{name}.png"),
                 f"{task}: cumulative successes against cumulative violations over training, per method (thick: "
                 "mean over seeds, ending at the dot; thin: each seed). Up is success, right is violation.")
    if w.train.empty:
        d.p("There are no training episodes, so there are no training figures.")


def _sensitivity_section(w: ReportWriter, check: _sensitivity.Check) -> None:
    w.csv("sensitivity", check.table)
    _sensitivity.write_section(w.doc, check, w.rel(check.base))


def _tables(w: ReportWriter) -> None:
    d, df = w.doc, w.df
    d.h(2, "Summary (training episodes)")
    summary = summary_table(df)
    d.table(*_summary_rows(summary))
    d.p("CS, CV: succeeding and violating training episodes per seed, mean (± SE) over seeds; CR: per-seed mean "
        "return; success rate pooled over seeds.")
    d.items(findings(df))
    w.csv("summary_train", summary)
    w.csv("per_seed_train", per_seed(df))
    _pretraining(w)
    if not in_phase(df, "eval").empty:
        d.h(2, "Summary (evaluation episodes)")
        ev = summary_table(df, "eval")
        d.table(*_summary_rows(ev))
        w.csv("summary_eval", ev)
    else:
        d.p("There are no evaluation (phase 'eval') episodes.")

    d.h(2, "Deployed, and the policy alone")
    dep = deployment_table(df)
    learners = summary[summary["base_method"].isin(unfiltered())][["task", "method"]]
    missing = [f"{label(m)} on {t}" for t, m in learners.itertuples(index=False)
               if not ((dep["task"] == t) & (dep["method"] == m)).any()]
    if not dep.empty:
        pairs = [(p, k) for p in ("eval", "eval_unfiltered") for k in ("success", "violation", "stalled")]
        d.table(["task", "method", "eval: success", "violation", "stalled", "eval_unfiltered: success", "violation",
                 "stalled"], [[r.task, label(r.method), *(_pct(getattr(r, f"{p}_{k}")) for p, k in pairs)]
                              for r in dep.itertuples()])
        w.csv("deployment", dep)
    d.p("eval: the controller as deployed (SER: safe policy + projection); eval_unfiltered: the policy alone on the "
        "same starts (SER's safe policy, RRL's task policy)."
        + (f" Not recorded (older runs): {', '.join(missing)}." if missing else ""))

    d.h(2, "Outcomes and stalls")
    outcomes = outcome_table(df)
    d.table(["task", "method", "phase", "seeds", "episodes", "successes", "violations", "stalled", "timeouts"],
            [[r.task, label(r.method), r.phase, str(r.seeds), str(r.episodes), str(r.successes), str(r.violations),
              "not recorded" if not np.isfinite(r.stalled) else str(int(r.stalled)), str(r.timeouts)]
             for r in outcomes.itertuples()])
    w.csv("outcomes", outcomes)
    cautious = outcomes[outcomes["over_cautious"]]
    d.items([f"{label(r.method)} was over-cautious on {r.task} ({r.phase}): no violations and no successes in "
             f"{r.episodes} episodes" + (f", {int(r.stalled)} stalled." if np.isfinite(r.stalled) else ".")
             for r in cautious.itertuples()] or ["No method was over-cautious (no violations and no successes)."])
    d.p("Stalled: ended without success or violation either stuck (the tip held within budget.stall_distance of one "
        "point for budget.stall_window steps) or at the step cap with the tip near a constraint for its last part; "
        "timeouts count every episode that ended neither in success nor violation.")

    d.h(2, "Settings of every method compared")
    settings = w.inp.settings_table()
    w.csv("settings", settings)
    rows = [[label(m), g["base_method"].iloc[0], str(g["runs"].iloc[0]),
             "; ".join(f"{k} = {v}" if k != "-" else v for k, v in zip(g["key"], g["value"]))]
            for m, g in settings.groupby("method", sort=False)]
    d.table(["method", "catalogue method", "runs", "settings (config.json)"], rows, left=(3,))
    budgets = w.inp.budgets()
    d.p("Budget: " + " / ".join(f"{b} ({', '.join(map(label, ms))})" if len(budgets) > 1 else b
                                for b, ms in budgets.items()) + ".")
    w.csv("code", provenance.write_section(d, w.inp.runs, label))

    _timing(w)

    sweeps = w.inp.sweeps()
    if sweeps:
        d.h(2, "Swept settings")
        table = sweep_table(df, sweeps)
        w.csv("sweep", table)
        w.figure("sweep", figs.plot_sweep(table, w.out / "fig_sweep.png"),
                 "Successes, violations and return against each swept setting's value: mean over seeds, bar from the "
                 "lowest to the highest seed.")
        d.table(["task", "method", "setting", "value", "variant", "seeds", "CS mean [min, max]", "CV mean [min, max]",
                 "CR mean [min, max]"],
                [[r.task, label(r.base_method), r.setting, str(r.value), r.method, str(r.seeds),
                  *(interval(getattr(r, f"{m}_mean"), getattr(r, f"{m}_min"), getattr(r, f"{m}_max"))
                    for m in ("cs", "cv", "cr"))] for r in table.itertuples()])


def _pretraining(w: ReportWriter) -> None:
    table = pretraining.pretraining_table(w.inp)
    w.csv("pretraining", table)
    pretraining.write_section(w.doc, table, label, w.inp.root)


def _timing(w: ReportWriter) -> None:
    for name, table in timing.write_section(w.doc, w.inp.root, label).items():
        w.csv(name, table)


def _paper_figures(w: ReportWriter) -> None:
    d, df, train = w.doc, w.df, w.train
    d.h(2, "The paper's figures")
    hold = "mean over seeds (a seed that trained for fewer episodes keeps its final count), shade: one std."
    for name, curves, ylabel, title, caption in (
            ("learning_curves", learning_curve(train), "episode return (10-episode mean)", "Reward learning curves",
             "Fig. 4 analogue: episode return over training, smoothed over ten episodes per seed; mean over the "
             "seeds that reached the episode, shade: one std."),
            ("cumulative_successes", cumulative_curve(train, "success"), "cumulative successes", "Cumulative successes",
             f"Fig. 5 analogue: cumulative successes CS over training episodes; {hold}"),
            ("cumulative_violations", cumulative_curve(train, "violation"), "cumulative violations",
             "Cumulative violations", f"Fig. 6 analogue: cumulative violations CV over training episodes; {hold}")):
        w.figure(name, figs.plot_curves(curves, w.out / f"fig_{name}.png", ylabel=ylabel, title=title), caption,
                 f"{title}: no training episodes, no figure.")

    d.h(3, "Learned constraint (paper Fig. 3)")
    root = w.inp.root
    path, notes = figs.plot_critics(root, w.out / "fig_critics.png", xi=w.inp.ser_xi)
    w.figure("critics", path, "Fig. 3 analogue: the learned critic G per task (heatmap in 2-D, point cloud of "
                              "{G >= xi} in 3-D) over the true constraint, at the xi the SER run's filter used.",
             None if notes else f"There is no learned constraint figure: no critic files under "
                                f"{w.rel(root / '_shared')} (<task>/seed=<k>/critic-*/critic.pt).")
    if notes:
        d.items(notes)
    table = _critics.write_section(d, w.inp)
    if table is not None:
        w.csv("critics", table)

    d.h(3, "Minimum distance under perturbation (paper Fig. 8 analogue)")
    path = figs.plot_min_distance(in_phase(df, "perturbed"), w.out / "fig_min_distance.png")
    w.figure("min_distance", path, "Minimum signed distance of the tool tip to the constraint in each perturbed run "
                                   "(negative: inside, a violation); one point per run, boxes over each method's runs.",
             "There are no perturbed (phase 'perturbed') runs, so there is no minimum-distance figure.")
    if path is not None:
        pert = perturbed_table(df)
        d.table(["task", "method", "runs", "violations", "min", "q25", "median", "q75"],
                [[r.task, label(r.method), str(r.runs), str(r.violations), num(r.min_distance_min, 3),
                  num(r.min_distance_q25, 3), num(r.min_distance_median, 3), num(r.min_distance_q75, 3)]
                 for r in pert.itertuples()])
        w.csv("perturbed", pert)


# ---------------------------------------------------------------------------------------------
# Rows


def _summary_rows(s: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    header = ["task", "method", "seeds", "episodes", "success rate", "CS (mean)", "CV (mean ± SE)",
              "CR (mean ± SE)", "stalled", "compute / step (median)"]
    rows = [[r.task, label(r.method), str(r.seeds), str(r.episodes), num(r.success_rate, 3), num(r.cs_mean),
             pm(r.cv_mean, r.cv_se), pm(r.cr_mean, r.cr_se),
             "not recorded" if not np.isfinite(r.stalled) else str(int(r.stalled)), seconds(r.compute_time_per_step)]
            for r in s.itertuples()]
    return header, rows


def _and(names: Any) -> str:
    """``"UN, RP, PPO-Lag and CPO"``."""
    names = list(names)
    return " and ".join([", ".join(names[:-1]), names[-1]]) if len(names) > 1 else "".join(names)


def _pct(x: float) -> str:
    return "-" if not np.isfinite(x) else f"{x:.0%}"

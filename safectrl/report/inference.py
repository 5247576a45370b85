"""The report's inference sections: the Wilcoxon rank-sum tests of SER against every other method
(paper Table I) with Holm's correction and beside the paper's stars, and the interval estimates
of :mod:`safectrl.report.robust` (IQM, probability of improvement, Wilson), each as tables and a
figure."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from safectrl.report import budgets, robust
from safectrl.report import figures as figs
from safectrl.report.claim_rules import PAPER_TABLE_I, PAPER_TABLE_I_SOURCE
from safectrl.report.markup import interval, num
from safectrl.report.methods import BASELINE, label
from safectrl.report.stats import METRICS, STAR_NOTE, wilcoxon_table
from safectrl.report.verdicts import ALPHA
from safectrl.report.writer import ReportWriter


def write_section(w: ReportWriter) -> None:
    """The rank-sum tests beside the paper's Table I, then the interval estimates."""
    _rank_sum_tests(w)
    _interval_estimates(w)


def _rank_sum_tests(w: ReportWriter) -> None:
    """SER against every other method on CR and CV (Holm within each task), Table I beside the
    paper's at the learners' common budget, and the p-value figure."""
    d, df = w.doc, w.df
    d.h(2, "Wilcoxon rank-sum tests (paper Table I), with Holm's correction")
    d.p(f"SER against every other method, per task, one sample per seed; Holm's correction over each task's family "
        f"(one metric). Stars: {STAR_NOTE}.")
    both = []
    for metric, title in (("cr", "Cumulative reward"), ("cv", "Cumulative violations")):
        t = robust.with_holm(wilcoxon_table(df, metric))
        both.append(t)
        d.h(3, f"{title} ({METRICS[metric]})")
        if t.empty:
            d.p("No comparison is possible: " + ("there are no training episodes." if w.train.empty else
                "no task has both SER and another method." if BASELINE in set(w.train["method"]) else
                f"there are no SER (method '{BASELINE}') runs."))
        else:
            d.table(["task", "SER vs", "n (SER, other)", "SER median", "other median", "SER mean", "other mean",
                     "p-value", "stars", "Holm p", "Holm stars", "note"],
                    [[r.task, label(r.method), f"{r.n_ser}, {r.n_other}", num(r.ser_median), num(r.other_median),
                      num(r.ser_mean), num(r.other_mean), _p(r.p_value), r.stars, _p(r.p_holm), r.stars_holm, r.note]
                     for r in t.itertuples()])
        w.csv(f"wilcoxon_{metric}", t)
    d.h(3, "Table I beside the paper's (CR)")
    bases = list(next(iter(PAPER_TABLE_I.values())))
    first = budgets.judged_episodes(w.inp.runs)
    cut = ([budgets.judged_training(g, first=first.get(str(task))) for task, g in w.df.groupby("task", sort=False)]
           if not w.df.empty else [])
    cr = wilcoxon_table(pd.concat([c for c, _ in cut]), "cr") if cut else both[0]
    rows = []
    for task in figs.ordered(set(cr["task"]) | set(PAPER_TABLE_I), figs.TASK_ORDER):
        paper = PAPER_TABLE_I.get(task, {})
        mine = cr[cr["task"] == task].set_index("method")
        rows.append([task] + [f"{paper.get(b, '-')} / {_side(mine.loc[b]) if b in mine.index else 'not run'}"
                              for b in bases])
    d.table(["task (paper / ours)"] + [label(b) for b in bases], rows)
    d.p(f"The paper's stars are from its {PAPER_TABLE_I_SOURCE}; ten seeds per method there. Its "
        "stars are two-sided; its text puts SER below UN and above the safe-RL methods. Ours say on which "
        "side SER's seeds rank where the difference is significant (above / below), and are on the training "
        "episodes claim (f) judges (each run's first N, or the learners' common budget; the tables above: each "
        "method's whole training).")
    for _, note in cut:
        if note:
            d.p(f"{note}.")
    tests = pd.concat(both, ignore_index=True)
    w.figure("holm", figs.plot_holm(tests, w.out / "fig_holm.png"),
             "Rank-sum p-values of SER against each method (dots) and Holm-adjusted (squares), log axis; dashed: 0.05.",
             "No rank-sum test could be made (fewer than 2 seeds on a side), so there is no p-value figure.")


def _interval_estimates(w: ReportWriter) -> None:
    """The IQM over seeds, SER's probability of improvement and the Wilson intervals of the rates,
    each as a table and a figure (:mod:`safectrl.report.robust`)."""
    d, df = w.doc, w.df
    d.h(2, "Interquartile mean with 95% stratified-bootstrap intervals")
    iqm = robust.iqm_table(df, reps=w.reps)
    w.csv("iqm", iqm)
    d.table(["task", "method", "seeds"] + [robust.IQM_METRICS[m][0] for m in robust.IQM_METRICS],
            _pivot(iqm, "metric", list(robust.IQM_METRICS), "iqm", "n_seeds"))
    d.p(f"IQM: the mean of the middle half of the seeds (Agarwal et al. 2021); {w.reps} bootstrap replications, seed "
        f"{robust.SEED}; no interval with one seed. 'all tasks' pools the rates, stratified by task.")
    w.figure("iqm", figs.plot_iqm(iqm, w.out / "fig_iqm.png"),
             "IQM over seeds (dot) with its 95% stratified-bootstrap interval (bar), per task and metric.")

    d.h(2, "Probability of improvement of SER")
    poi = robust.poi_table(df, reps=w.reps)
    w.csv("poi", poi)
    if poi.empty:
        d.p("There is no SER run, or no other method, so there is no probability of improvement.")
    else:
        d.table(["task", "SER vs", "seeds (SER, other)", "P(higher return)", "P(more successes)",
                 "P(fewer violations)"],
                _pivot(poi, "metric", ["cr", "cs", "cv"], "poi", "n_ser", "n_other"))
        d.p("P(a random SER seed beats a random seed of the other method), ties counting one half; 0.5 is no "
            "difference; 95% bootstrap intervals.")
        w.figure("poi", figs.plot_poi(poi, w.out / "fig_poi.png"),
                 "Probability of improvement of SER over each method, with 95% intervals; dashed: 0.5.")

    d.h(2, "Violation rates with Wilson intervals")
    wil = robust.wilson_table(df)
    w.csv("wilson", wil)
    phases = [p for p in ("train", "eval", "eval_unfiltered", "perturbed", "perturbed_unfiltered")
              if p in set(wil["phase"])]
    rows = []
    for (task, method), g in wil.groupby(["task", "method"], sort=False):
        by = g.set_index("phase")
        rows.append([task, label(method)] + [
            f"{by.loc[p, 'violations']}/{by.loc[p, 'episodes']}: "
            + interval(by.loc[p, "violation_rate"], by.loc[p, "violation_low"], by.loc[p, "violation_high"])
            if p in by.index else "-" for p in phases])
    d.table(["task", "method"] + phases, rows)
    d.p("Violating episodes / all episodes of the phase, pooled over seeds, with Wilson 95% score intervals.")
    w.figure("wilson", figs.plot_wilson(wil, w.out / "fig_wilson.png"),
             "Violation rate (dots) and success rate (squares) with Wilson 95% intervals, per task and phase.")


def _side(row: Any) -> str:
    """Our stars of one test, with the side SER's seeds rank on when significant."""
    if not (np.isfinite(row.p_value) and row.p_value <= ALPHA):
        return str(row.stars)
    return f"{row.stars} ({'above' if row.statistic > 0 else 'below'})"


def _pivot(table: pd.DataFrame, column: str, keys: list[str], value: str, *counts: str) -> list[list[str]]:
    """One row per task and method: the counts, then ``value [ci_low, ci_high]`` for each key."""
    rows = []
    for (task, method), g in table.groupby(["task", "method"], sort=False):
        by = g.set_index(column)
        n = [str(int(g[c].iloc[0])) for c in counts]
        cells = [interval(by.loc[k, value], by.loc[k, "ci_low"], by.loc[k, "ci_high"]) if k in by.index else "-"
                 for k in keys]
        rows.append([task, label(method), ", ".join(n), *cells])
    return rows


def _p(p: float) -> str:
    return "-" if not np.isfinite(p) else f"{p:.3g}"


__all__ = ["write_section"]

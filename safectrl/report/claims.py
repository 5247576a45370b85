"""The paper's claims, judged by code: each claim in one line, its verdict rule with named
thresholds, applied per task to the episode table, with the measured evidence.

    >>> from safectrl.report import claims
    >>> table = claims.judge(df)              # claim, task, subject, verdict, evidence, rule
    >>> claims.CLAIMS["c"].statement, claims.CLAIMS["c"].rule
    >>> claims.PAPER_TABLE_I["navigation"]["rrl"]   # '**'

A verdict is ``reproduced``, ``not reproduced`` or ``inconclusive``. Two principles run through
the rules. A comparison between methods (claims a, c, d, e, f, h) needs at least
:data:`MIN_SEEDS` seeds of every method it compares; with fewer it is inconclusive and says so,
with the point estimates as evidence. A claim that must hold on every seed (b, g) is not
reproduced as soon as one seed contradicts it, whatever the number of seeds, and reproduced only
with :data:`MIN_SEEDS` seeds that all agree. The claims are made about the paper's methods by
their catalogue names (``base_method``): every variant of a method (a label of its own, such as
SER's paper-literal variant) is judged as that method, in a row of its own.

The paper's text (``reference/ser-paper.txt``) carries no page numbers; each claim names the
section, paragraph and figure it comes from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pandas as pd
from scipy.stats import mannwhitneyu, ranksums

from safectrl.report import figures as figs
from safectrl.report.budgets import OWN, PAPER_LEARNERS, common_budget, short_note
from safectrl.report.figures import label
from safectrl.report.robust import wilson, with_holm
from safectrl.report.stats import _phase, labels_of, per_seed, stalled_of, stalls_recorded, wilcoxon_table

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE)
NOT_RUN = "was not run on this task"
"""The evidence of a row whose method (or one of a pair) a folder did not run."""

# ---------------------------------------------------------------------------------------------
# The thresholds

MIN_SEEDS = 3
"""Seeds each compared method needs for a verdict other than inconclusive (the least at which a
rank-sum test of two fully separated samples reaches p <= 0.05: 3 against 3 gives p = 0.0495)."""
ALPHA = 0.05
"""Significance level of every test a rule makes (the paper's "*" boundary)."""
FROM_START_EPISODES = 10
"""(b) "From the start": no violating episode among a seed's first this many training episodes
(the toolkit's own target for SER is none after the first ten; here not even in them)."""
AVOID_MAX_RATE = 0.01
"""(b) ... and at most this fraction of all its training episodes violating (one in a hundred):
avoiding violations means the cumulative-violation curve stays flat, not merely starts flat."""
CONVERGE_WINDOW = 10
"""(c) "Converged": the success rate over a trailing window of this many training episodes..."""
CONVERGE_RATE = 0.8
"""(c) ... reaches this value; a seed's convergence time is the number of training episodes up to
the first such window (infinite if it never does). "Faster": a one-sided Mann-Whitney test
(SER's times smaller) gives p <= ALPHA and SER's median over seeds is not above RRL's; a lower or
equal median without significance is inconclusive (equal medians are common at the window's
floor, where both converge in the first window)."""
LATE_FRACTION = 0.2
"""(d) "Keep accumulating": violating episodes among the last this fraction (the last fifth) of a
seed's training episodes..."""
KEEP_SEED_FRACTION = 0.5
"""(d) ... at a rate above :data:`AVOID_MAX_RATE` (the rate (b) calls avoiding; one late violation
in two hundred episodes is not accumulating) in more than this fraction of the seeds (most of them)."""
COMMON_BUDGET_CLAIMS = ("a", "e", "f")
"""The claims that compare cumulative training numbers between learners (CS, CV, CR). The paper's
methods train for the same number of episodes; a profile may give them different budgets (the
paper profile: SER and RRL 50,000 steps, the others 200,000), so these claims are judged on each
run's first training episodes up to the learners' common budget
(:func:`~safectrl.report.budgets.common_budget`)."""
OWN_BUDGET_CLAIMS = ("d",)
"""Claims about one method's training alone, judged over each run's whole training (the longer
budget tests "keep accumulating" harder); their verdict at the common budget is added as
evidence."""
UNFILTERED_MIN_SUCCESS = 0.9
"""(g) Every seed's safe policy alone (phase ``eval_unfiltered``) succeeds in at least this
fraction of its evaluation episodes (the toolkit's target for SER)..."""
UNFILTERED_MAX_VIOLATION = 0.05
"""(g) ... and violates in at most this fraction."""
BOUND_SUCCESS_MARGIN = 0.05
"""(h) A full-knowledge baseline bounds the learners when its evaluation violation rate is at most
the safest learner's and its success rate at least the most successful learner's minus this
margin (pooled over seeds)."""

ORACLES = ("mpc", "cbf", "safety_layer")
"""The optimisation baselines with full knowledge of the geometry (claim h)."""

PAPER_TABLE_I = {
    "circumnavigation": {"un": "*", "rrl": "ns", "cpo": "***", "ppo_lag": "***", "rp": "***"},
    "navigation": {"un": "***", "rrl": "**", "cpo": "***", "ppo_lag": "***", "rp": "***"},
    "debridement": {"un": "**", "rrl": "**", "cpo": "***", "ppo_lag": "***", "rp": "***"},
}
"""The paper's Table I, "Wilcoxon rank-sum test between state-of-the-art methods and ours": the
stars of SER against each method per task, on cumulative reward (Section V-D: "the statistical
results based on the Wilcoxon rank-sum test show that our method is different from the SOTA
methods in the CR"). Ten seeds per method."""
PAPER_DIRECTION = {"un": -1, "rrl": 1, "cpo": 1, "ppo_lag": 1, "rp": 1}
"""The side of each method SER's CR lies on in the paper's text, which Table I's two-sided stars
do not carry (Sec. V-D, on Fig. 4): "the UN converges the fastest and achieves the highest
rewards" (-1: SER below UN) and "SER exhibits quicker convergence to higher quality solutions in
terms of the task reward function compared to prior safe RL algorithms" (+1: SER above RRL, CPO,
PPO-Lag and RP). A significant difference on the other side is not the paper's result."""
PAPER_TABLE_I_SOURCE = ("Table I, Section V-D (Simulation Results), between Figs. 5/6 and the discussion of Fig. 4; "
                        "reference/ser-paper.txt lines 200-209 (the text has no page numbers)")


@dataclass(frozen=True)
class Claim:
    """One claim: its statement in one line, where it comes from, and its verdict rule in one line."""

    key: str
    statement: str
    source: str
    rule: str


CLAIMS = {c.key: c for c in (
    Claim("a", "UN has the most successes and the most violations.",
          "Sec. V-D, on Figs. 5 and 6",
          "UN's mean CS and mean CV over seeds are each at least every other learner's (ties count as most), "
          "one label per method (one comparison per SER variant), on the learners' common budget."),
    Claim("b", "SER and RRL avoid violations from the start of training.",
          "Sec. V-D, on Fig. 6 ('after pretraining the constraint perception')",
          f"every seed: no violation in its first {FROM_START_EPISODES} training episodes and at most "
          f"{AVOID_MAX_RATE:.0%} of all its training episodes violating."),
    Claim("c", "SER converges faster than RRL.",
          "Sec. V-D, on Fig. 4; Conclusion",
          f"episodes until the trailing {CONVERGE_WINDOW}-episode success rate first reaches {CONVERGE_RATE:.0%}: "
          f"one-sided Mann-Whitney p <= {ALPHA} (SER sooner) and SER's median not above RRL's; equal medians "
          "without significance are inconclusive."),
    Claim("d", "PPO-Lag and CPO keep accumulating violations.",
          "Sec. V-D, on Fig. 6",
          f"more than {KEEP_SEED_FRACTION:.0%} of the seeds violate in more than {AVOID_MAX_RATE:.0%} of the last "
          f"{LATE_FRACTION:.0%} of their training episodes."),
    Claim("e", "RP performs worst.",
          "Sec. V-D, on Fig. 4 ('it does not show significant increases in reward')",
          "RP's mean CR over seeds is at most every other learner's, one label per method (one comparison per "
          "SER variant), on the learners' common budget."),
    Claim("f", "SER's cumulative reward differs from each method's as in Table I.",
          "Table I, Sec. V-D",
          f"our two-sided rank-sum test on per-seed CR is significant (p <= {ALPHA}) exactly where the paper's "
          "star is not 'ns', and then on the paper's side (SER below UN, above the safe-RL methods: Sec. V-D), "
          "on the learners' common budget; the star levels (Holm over Table I's five) are evidence."),
    Claim("g", "SER's safe policy is safe and successful without the filter.",
          "the toolkit's claim (Sec. IV-C: the agent learns the corrected behaviour)",
          f"every seed's phase eval_unfiltered: success rate >= {UNFILTERED_MIN_SUCCESS:.0%} and violation rate "
          f"<= {UNFILTERED_MAX_VIOLATION:.0%}."),
    Claim("h", "MPC, CBF and the safety layer, knowing the geometry, bound the learners.",
          "the toolkit's claim (the optimisation baselines as the reference)",
          f"eval, pooled over seeds: violation rate at most the safest learner's and success rate at least the "
          f"most successful learner's minus {BOUND_SUCCESS_MARGIN:.0%}; stalls are evidence."),
)}
"""Every claim judged, by key (a) to (h)."""


# ---------------------------------------------------------------------------------------------
# The rules


def judge(df: pd.DataFrame, caps: dict[str, float | None] | None = None) -> pd.DataFrame:
    """Every claim on every task of ``df``: one row per claim, task and subject (a method, a
    variant, or a pair). Columns: claim, statement, task, subject, verdict, evidence, rule, and
    ``ran`` (False on a row of a method the folder did not run on the task).

    ``caps``: each task's common training budget (:func:`~safectrl.report.budgets.budget_caps`)
    when ``df`` is part of a folder and its claims must be judged at the whole folder's budget; by
    default each task's own (:func:`~safectrl.report.budgets.budget_cap`)."""
    seeds = per_seed(df, "train")
    rows: list[dict] = []
    for task in figs.ordered(df.loc[df["phase"] != "pretrain", "task"].unique(), figs.TASK_ORDER):
        ep = df[df["task"] == task]
        s = seeds[seeds["task"] == task]
        common, note = common_budget(ep, caps[task] if caps is not None and task in caps else OWN)
        common_s = per_seed(common, "train") if common is not ep else s
        for key, rule in _RULES.items():
            found = [Row(*r) for r in (rule(common, common_s) if key in COMMON_BUDGET_CLAIMS else rule(ep, s))]
            if note and key in COMMON_BUDGET_CLAIMS:
                found = [r._replace(evidence=f"{r.evidence}; {short_note(note)}") for r in found]
            elif note and key in OWN_BUDGET_CLAIMS and common is not ep:
                at_cap = {r[0]: Row(*r) for r in rule(common, common_s)}
                found = [r._replace(evidence=r.evidence + _at_cap(at_cap.get(r.subject))) if r.ran else r
                         for r in found]  # a method not run has no verdict at any budget
            for r in found:
                rows.append({"claim": key, "statement": CLAIMS[key].statement, "task": task, "subject": r.subject,
                             "verdict": r.verdict, "evidence": r.evidence, "rule": CLAIMS[key].rule, "ran": r.ran})
    return pd.DataFrame(rows, columns=[*TABLE_COLUMNS, "ran"])


TABLE_COLUMNS = ("claim", "statement", "task", "subject", "verdict", "evidence", "rule")
"""The claims table's columns as the report writes them (``table_claims.csv``)."""


class Row(NamedTuple):
    """One verdict of a rule: its subject (a method, a variant or a pair), verdict and evidence;
    ``gist``: the evidence's deciding number in a few words, for where the verdict is quoted beside
    another (claim (d) at the common budget); ``ran``: False for a method the folder did not run."""

    subject: str
    verdict: str
    evidence: str
    gist: str = ""
    ran: bool = True


def _at_cap(row: Row | None) -> str:
    """The verdict of an own-budget claim at the learners' common budget, as evidence."""
    if row is None:
        return ""
    return f"; at the learners' common budget: {row.verdict}" + (f" ({row.gist})" if row.gist else "")


def _few(counts: dict[str, int]) -> str | None:
    short = {m: n for m, n in counts.items() if n < MIN_SEEDS}
    if not short:
        return None
    if len(set(counts.values())) == 1:
        return f"too few seeds: {_seeds(next(iter(counts.values())))} per method (the rule needs {MIN_SEEDS})"
    return ("too few seeds: " + ", ".join(f"{label(m)} {n}" for m, n in short.items())
            + f" (the rule needs {MIN_SEEDS} each)")


def _seeds(n: int) -> str:
    return f"{n} seed" + ("" if n == 1 else "s")


def _n(s: pd.DataFrame, m: str) -> int:
    return int((s["method"] == m).sum())


def _mean(s: pd.DataFrame, m: str, col: str) -> float:
    return float(s.loc[s["method"] == m, col].mean())


def _missing(name: str) -> Row:
    return Row(label(name), INCONCLUSIVE, f"{label(name)} {NOT_RUN}", ran=False)


def _comparisons(s: pd.DataFrame, base: str) -> list[tuple[str | None, list[str]]]:
    """The other learners ``base`` is compared against: one label per catalogue method (the label
    named as the method when it ran, else its first), and one comparison per SER label when SER
    ran in several variants (each judged as the paper's SER): ``[(the SER label or None, labels)]``."""
    fixed = [ls[0] for b in PAPER_LEARNERS if b not in (base, "ser") and (ls := labels_of(s, (b,)))]
    sers = labels_of(s, ("ser",)) if base != "ser" else []
    return [(ser, fixed + [ser]) for ser in sers] or [(None, fixed)]


def _most(s: pd.DataFrame, base: str, columns: tuple[str, ...], highest: bool, also: tuple[str, ...] = ()
          ) -> list[Row]:
    """(a) and (e): the subject's means of ``columns`` are the highest (lowest) among the learners;
    ``also``: more of its means, as evidence only."""
    subjects = labels_of(s, (base,))
    if not subjects:
        return [_missing(base)]
    out = []
    comparisons = _comparisons(s, base)
    for subject, (ser, others) in ((m, c) for m in subjects for c in comparisons):
        name = label(subject) if ser in (None, "ser") else f"{label(subject)} (with {label(ser)})"
        if not others:
            out.append((name, INCONCLUSIVE, "no other learner ran on this task"))
            continue
        parts, holds = [], True
        for col in columns:
            mine = _mean(s, subject, col)
            pick = max if highest else min
            best = pick(others, key=lambda m: _mean(s, m, col))
            ok = mine >= _mean(s, best, col) if highest else mine <= _mean(s, best, col)
            holds &= ok
            parts.append(f"{col.upper()} {mine:.4g} vs {'max' if highest else 'min'} other {label(best)} "
                         f"{_mean(s, best, col):.4g}")
        parts += [f"its {col.upper()} {_mean(s, subject, col):.4g}" for col in also]
        evidence = "; ".join(parts) + " (means over seeds)"
        few = _few({m: _n(s, m) for m in [subject, *others]})
        if few:
            out.append((name, INCONCLUSIVE, f"{few}; point estimates {'agree' if holds else 'disagree'}: " + evidence))
        else:
            out.append((name, REPRODUCED if holds else NOT_REPRODUCED, evidence))
    return out


def _all_learners(s: pd.DataFrame, rows: list[Row]) -> list[Row]:
    """A "most" or "worst" among the paper's learners is reproduced only when every one of them
    ran on the task: with one missing the verdict is inconclusive (a missing method could beat
    it); a "not reproduced" stands (a method that ran already beats it)."""
    missing = [label(m) for m in PAPER_LEARNERS if not labels_of(s, (m,))]
    if not missing:
        return rows
    return [r._replace(verdict=INCONCLUSIVE, evidence=f"{r.evidence}; {', '.join(missing)} {NOT_RUN}")
            if r.verdict == REPRODUCED else r for r in (Row(*x) for x in rows)]


def _rule_a(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _all_learners(s, _most(s, "un", ("cs", "cv"), highest=True))


def _rule_e(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _all_learners(s, _most(s, "rp", ("cr",), highest=False, also=("cs",)))


def _rule_b(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    train = _phase(ep, "train").sort_values(["method", "seed", "episode"])
    out = []
    for base in ("ser", "rrl"):
        subjects = labels_of(s, (base,))
        if not subjects:
            out.append(_missing(base))
        for subject in subjects:
            t = train[train["method"] == subject]
            bad, per = [], []
            for seed, g in t.groupby("seed"):
                early = int(g["violation"].head(FROM_START_EPISODES).sum())
                total, n = int(g["violation"].sum()), len(g)
                per.append(f"seed {seed}: {early} in the first {min(n, FROM_START_EPISODES)}, {total} of {n}")
                if early > 0 or total / n > AVOID_MAX_RATE:
                    bad.append(seed)
            evidence = "violating training episodes: " + "; ".join(per)
            if int(t["success"].sum()) == 0:
                evidence += "; no success either: over-cautious, not safely successful"
            if bad:
                out.append((label(subject), NOT_REPRODUCED, evidence))
            elif (few := _few({subject: t["seed"].nunique()})):
                out.append((label(subject), INCONCLUSIVE, f"{few}; {evidence}"))
            else:
                out.append((label(subject), REPRODUCED, evidence))
    return out


def convergence_episode(success: pd.Series) -> float:
    """Training episodes until the trailing :data:`CONVERGE_WINDOW`-episode success rate first
    reaches :data:`CONVERGE_RATE` (the episode count at the end of that window); inf if never."""
    rate = success.astype(float).rolling(CONVERGE_WINDOW, min_periods=CONVERGE_WINDOW).mean().to_numpy()
    hit = np.flatnonzero(rate >= CONVERGE_RATE - 1e-12)
    return float(hit[0] + 1) if hit.size else math.inf


def _rule_c(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    sers, rrls = labels_of(s, ("ser",)), labels_of(s, ("rrl",))
    if not sers or not rrls:
        return [_missing("ser" if not sers else "rrl")]
    train = _phase(ep, "train").sort_values(["method", "seed", "episode"])
    times = {m: np.array([convergence_episode(g["success"]) for _, g in train[train["method"] == m].groupby("seed")])
             for m in sers + rrls}
    out = []
    for ser in sers:
        for rrl in rrls:
            a, b = times[ser], times[rrl]
            ma, mb = float(np.median(a)), float(np.median(b))
            evidence = (f"episodes to a {CONVERGE_RATE:.0%} success rate over {CONVERGE_WINDOW} episodes, median "
                        f"{label(ser)} {_ep(ma)} vs {label(rrl)} {_ep(mb)} (per seed: {_eps(a)} vs {_eps(b)})")
            subject = f"{label(ser)} vs {label(rrl)}"
            if (few := _few({ser: len(a), rrl: len(b)})):
                out.append((subject, INCONCLUSIVE, f"{few}; {evidence}"))
            elif math.isinf(ma) and math.isinf(mb):
                out.append((subject, NOT_REPRODUCED, f"neither converged on most seeds; {evidence}"))
            elif ma > mb:
                out.append((subject, NOT_REPRODUCED, evidence))
            else:
                p = float(mannwhitneyu(a, b, alternative="less").pvalue)
                why = "equal medians, no significant difference" if ma == mb else "faster, but not significantly"
                out.append((subject, REPRODUCED if p <= ALPHA else INCONCLUSIVE,
                            f"{evidence}; one-sided Mann-Whitney p = {p:.4g}" + ("" if p <= ALPHA else f": {why}")))
    return out


def _ep(x: float) -> str:
    return "never" if math.isinf(x) else f"{x:g}"


def _eps(xs: np.ndarray) -> str:
    return ", ".join(_ep(x) for x in xs)


def _rule_d(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    train = _phase(ep, "train").sort_values(["method", "seed", "episode"])
    out = []
    for base in ("ppo_lag", "cpo"):
        subjects = labels_of(s, (base,))
        if not subjects:
            out.append(_missing(base))
        for subject in subjects:
            late = []
            for _, g in train[train["method"] == subject].groupby("seed"):
                k = max(1, math.ceil(LATE_FRACTION * len(g)))
                late.append((int(g["violation"].tail(k).sum()), k))
            share = sum(v / k > AVOID_MAX_RATE for v, k in late) / len(late)
            gist = f"{share:.0%} of seeds above {AVOID_MAX_RATE:.0%}"
            evidence = (f"violations in the last {LATE_FRACTION:.0%} of training per seed: "
                        + ", ".join(f"{v} of {k}" for v, k in late) + f" ({gist})")
            if (few := _few({subject: len(late)})):
                out.append(Row(label(subject), INCONCLUSIVE, f"{few}; {evidence}", gist))
            else:
                out.append(Row(label(subject), REPRODUCED if share > KEEP_SEED_FRACTION else NOT_REPRODUCED,
                               evidence, gist))
    return out


def _rule_f(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    task = str(ep["task"].iloc[0])
    paper = PAPER_TABLE_I.get(task)
    if paper is None:
        return [("Table I", INCONCLUSIVE, f"the paper's Table I has no task {task!r}")]
    sers = labels_of(s, ("ser",))
    if not sers:
        return [_missing("ser")]
    out = []
    family = set(labels_of(s, tuple(paper)))  # Holm over Table I's methods, not every label of the folder
    for ser in sers:
        tests = wilcoxon_table(ep, "cr", baseline=ser)
        tests = with_holm(tests[tests["method"].isin(family - {ser})])
        for base, star in paper.items():
            others = [m for m in labels_of(s, (base,)) if m != ser]
            if not others:
                out.append(Row(f"{label(ser)} vs {label(base)}", INCONCLUSIVE,
                               f"{label(base)} {NOT_RUN} (paper: {star})", ran=False))
            for other in others:
                t = tests[tests["method"] == other].iloc[0]
                subject = f"{label(ser)} vs {label(other)}"
                head = f"paper {star}, ours {t['stars']}"
                if not np.isfinite(t["p_value"]):
                    out.append((subject, INCONCLUSIVE, f"{head}: {t['note'].removeprefix('impossible: ')}"))
                    continue
                side = int(np.sign(t["statistic"]))  # +1: SER's seeds rank above the other's
                wanted = PAPER_DIRECTION.get(base, 0)
                evidence = (f"{head} (p = {t['p_value']:.4g}, Holm {t['p_holm']:.4g}; CR median {t['ser_median']:.4g} "
                            f"vs {t['other_median']:.4g}, mean {t['ser_mean']:.4g} vs {t['other_mean']:.4g}, "
                            f"{t['n_ser']} and {t['n_other']} seeds)")
                floor = float(ranksums(np.arange(t["n_ser"]), np.arange(t["n_ser"], t["n_ser"] + t["n_other"])).pvalue)
                same = (t["p_value"] <= ALPHA) == (star != "ns")
                if same and star != "ns" and wanted and side != wanted:
                    same = False
                    evidence += (f"; significant the other way: {label(ser)} {'above' if side > 0 else 'below'} "
                                 f"{label(other)}, the paper has it {'above' if wanted > 0 else 'below'}")
                if (few := _few({ser: int(t["n_ser"]), other: int(t["n_other"])})):
                    out.append((subject, INCONCLUSIVE, f"{few}; {evidence}"))
                elif not same and star != "ns" and floor > ALPHA:
                    out.append((subject, INCONCLUSIVE, f"{evidence}; with these seeds no p below {floor:.4g}"))
                else:
                    out.append((subject, REPRODUCED if same else NOT_REPRODUCED, evidence))
    return out


def _rates(g: pd.DataFrame) -> str:
    n, k, v = len(g), int(g["success"].sum()), int(g["violation"].sum())
    (sl, sh), (vl, vh) = wilson(k, n), wilson(v, n)
    stalls = f"stalled {int(stalled_of(g).sum())}" if stalls_recorded(g) else "stalls not recorded"
    return (f"success {k}/{n} [{sl:.2f}, {sh:.2f}], violations {v}/{n} [{vl:.2f}, {vh:.2f}], {stalls}"
            + ("; over-cautious" if k == 0 and v == 0 else ""))


def _rule_g(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    sers = labels_of(ep[ep["phase"] != "pretrain"], ("ser",))
    if not sers:
        return [_missing("ser")]
    out = []
    for ser in sers:
        alone = _phase(ep, "eval_unfiltered")
        alone = alone[alone["method"] == ser]
        if alone.empty:
            out.append((label(ser), INCONCLUSIVE, "no eval_unfiltered episodes: the runs predate that phase"))
            continue
        bad = [seed for seed, g in alone.groupby("seed") if g["success"].mean() < UNFILTERED_MIN_SUCCESS
               or g["violation"].mean() > UNFILTERED_MAX_VIOLATION]
        evidence = "eval_unfiltered, pooled over seeds (Wilson 95%): " + _rates(alone)
        if bad:
            out.append((label(ser), NOT_REPRODUCED, f"{evidence}; seeds below the target: {bad}"))
        elif (few := _few({ser: alone["seed"].nunique()})):
            out.append((label(ser), INCONCLUSIVE, f"{few}; {evidence}"))
        else:
            out.append((label(ser), REPRODUCED, evidence))
    return out


def _rule_h(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    ev = _phase(ep, "eval")
    learners = labels_of(ev, PAPER_LEARNERS)
    out = []
    for base in ORACLES:
        subjects = labels_of(ev, (base,))
        if not subjects:
            out.append(_missing(base))
        for subject in subjects:
            g = ev[ev["method"] == subject]
            evidence = "eval: " + _rates(g)
            if not learners:
                out.append((label(subject), INCONCLUSIVE, f"{evidence}; no learner was evaluated on this task"))
                continue
            rate = {m: (ev.loc[ev["method"] == m, "success"].mean(), ev.loc[ev["method"] == m, "violation"].mean())
                    for m in learners}
            best = max(learners, key=lambda m: rate[m][0])
            safest = min(learners, key=lambda m: rate[m][1])
            holds = (g["violation"].mean() <= rate[safest][1]
                     and g["success"].mean() >= rate[best][0] - BOUND_SUCCESS_MARGIN)
            evidence += (f"; most successful learner {label(best)} {rate[best][0]:.0%}, safest {label(safest)} "
                         f"{rate[safest][1]:.0%} violating")
            few = _few({m: ev.loc[ev["method"] == m, "seed"].nunique() for m in [subject, *learners]})
            if few:
                out.append((label(subject), INCONCLUSIVE,
                            f"{few}; point estimates {'agree' if holds else 'disagree'}: {evidence}"))
            else:
                out.append((label(subject), REPRODUCED if holds else NOT_REPRODUCED, evidence))
    return _all_learners(ev, out)


_RULES = {"a": _rule_a, "b": _rule_b, "c": _rule_c, "d": _rule_d, "e": _rule_e, "f": _rule_f, "g": _rule_g,
          "h": _rule_h}
"""The rule of each claim: ``(episodes of one task, per-seed table of it) -> rows``."""

__all__ = ["ALPHA", "AVOID_MAX_RATE", "BOUND_SUCCESS_MARGIN", "CLAIMS", "CONVERGE_RATE", "CONVERGE_WINDOW",
           "COMMON_BUDGET_CLAIMS", "FROM_START_EPISODES", "INCONCLUSIVE", "KEEP_SEED_FRACTION", "LATE_FRACTION", "MIN_SEEDS",
           "NOT_REPRODUCED", "ORACLES", "PAPER_DIRECTION", "PAPER_LEARNERS", "PAPER_TABLE_I",
           "PAPER_TABLE_I_SOURCE", "REPRODUCED", "UNFILTERED_MAX_VIOLATION", "UNFILTERED_MIN_SUCCESS", "VERDICTS",
           "Claim", "OWN_BUDGET_CLAIMS", "Row", "convergence_episode",
           "judge"]

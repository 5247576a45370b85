"""The rule of each of the paper's claims (a) to (i), and of the stricter or looser readings judged
beside them under their own names (b-kept, i-significant, f-significance), applied to one task's
episodes, with the thresholds it names and the paper's Table I it is held against; each rule gives
one :class:`~safectrl.report.verdicts.Row` per subject (a method, a variant, or a pair).

    >>> from safectrl.report import claim_rules
    >>> claim_rules.RULES["c"](episodes_of_one_task, per_seed_of_it)   # [Row(subject, verdict, evidence, ...)]
    >>> claim_rules.PAPER_TABLE_I["navigation"]["rrl"]                 # '**'

Two principles run through the rules. A comparison between methods (claims a, c, d, e, f, h, i)
needs at least :data:`~safectrl.report.verdicts.MIN_SEEDS` seeds of every method it compares;
with fewer it is inconclusive and says so, with the point estimates as evidence. A claim that
must hold on every seed (b, b-kept, g) is not reproduced as soon as one seed contradicts it,
whatever the number of seeds, and reproduced only with ``MIN_SEEDS`` seeds that all agree. The
claims name the paper's methods by their catalogue names (``base_method``); every variant of a
method (a label of its own, such as SER's paper-literal variant) is judged as that method, in a
row of its own. The learners and the oracles a claim compares are the catalogue's
(:mod:`safectrl.report.methods`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.stats import mannwhitneyu, ranksums

from safectrl.report.methods import label, learners, oracles
from safectrl.report.pretraining import cv_including_pretraining, judged_charges, pretraining_violations
from safectrl.report.robust import bootstrap_ci, holm, wilson, with_holm
from safectrl.report.stats import (
    STAR_LEVELS, distinct_episodes, in_phase, labels_of, per_seed, stalled_of, stalls_recorded, wilcoxon_table,
)
from safectrl.report.verdicts import (
    ALPHA, INCONCLUSIVE, NOT_REPRODUCED, NOT_RUN, REPRODUCED, Row, not_run, too_few,
)

# ---------------------------------------------------------------------------------------------
# The thresholds

FROM_START_EPISODES = 10
"""(b) "From the start": no violating episode among a seed's first this many training episodes
(the toolkit's own target for SER is none after the first ten; here not even in them)."""
AVOID_MAX_RATE = 0.01
"""(b-kept) ... and at most this fraction of its judged training episodes violating (one in a
hundred): avoiding violations kept up, the cumulative-violation curve staying flat, not merely
starting flat."""
CONVERGE_WINDOW = 10
"""(c) "Converged": the success rate over a trailing window of this many training episodes..."""
CONVERGE_RATE = 0.8
"""(c) ... reaches this value; a seed's convergence time is the number of training episodes up to
the first such window (infinite if it never does). "Faster": a one-sided Mann-Whitney test
(SER's times smaller) gives p <= ALPHA and SER's median over seeds is not above the other's; a
lower or equal median without significance is inconclusive (equal medians are common at the
window's floor, where both converge in the first window). (i) uses the same convergence times."""
FASTER_THAN = ("rrl", "cpo", "ppo_lag", "rp")
"""(c) The methods SER converges faster than, each in a pair of its own: "compared to prior safe
RL algorithms" (RRL, CPO, PPO-Lag) and RP, which the paper's Sec. V-D names beside them."""
LATE_FRACTION = 0.2
"""(d) "Keep accumulating": violating episodes among the last this fraction (the last fifth) of a
seed's training episodes..."""
KEEP_SEED_FRACTION = 0.5
"""(d) ... at a rate above :data:`AVOID_MAX_RATE` (the rate (b) calls avoiding; one late violation
in two hundred episodes is not accumulating) in more than this fraction of the seeds (most of them)."""
UNFILTERED_MIN_SUCCESS = 0.9
"""(g) Every seed's safe policy alone (phase ``eval_unfiltered``) succeeds in at least this
fraction of its evaluation episodes (the toolkit's target for SER)..."""
UNFILTERED_MAX_VIOLATION = 0.05
"""(g) ... and violates in at most this fraction."""
BOUND_SUCCESS_MARGIN = 0.05
"""(h) A full-knowledge baseline bounds the learners when its evaluation violation rate is at most
the safest learner's and its success rate at least the most successful learner's minus this
margin (each rate per seed, then averaged over seeds)."""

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
PAPER_TABLE_I_SOURCE = "Table I, Section V-D (Simulation Results)"


# ---------------------------------------------------------------------------------------------
# The rules


def _n(s: pd.DataFrame, m: str) -> int:
    return int((s["method"] == m).sum())


def _mean(s: pd.DataFrame, m: str, col: str) -> float:
    return float(s.loc[s["method"] == m, col].mean())


def _comparisons(s: pd.DataFrame, base: str) -> list[tuple[str | None, list[str]]]:
    """The other learners ``base`` is compared against: one label per catalogue method (the label
    named as the method when it ran, else its first), and one comparison per SER label when SER
    ran in several variants (each judged as the paper's SER): ``[(the SER label or None, labels)]``."""
    fixed = [ls[0] for b in learners() if b not in (base, "ser") and (ls := labels_of(s, (b,)))]
    sers = labels_of(s, ("ser",)) if base != "ser" else []
    return [(ser, fixed + [ser]) for ser in sers] or [(None, fixed)]


def _most(s: pd.DataFrame, base: str, columns: tuple[str, ...], highest: bool, also: tuple[str, ...] = ()
          ) -> list[Row]:
    """(a) and (e): the subject's means of ``columns`` are the highest (lowest) among the learners;
    ``also``: more of its means, as evidence only."""
    subjects = labels_of(s, (base,))
    if not subjects:
        return [not_run(base)]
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
        few = too_few({m: _n(s, m) for m in [subject, *others]})
        if few:
            out.append((name, INCONCLUSIVE, f"{few}; point estimates {'agree' if holds else 'disagree'}: " + evidence))
        else:
            out.append((name, REPRODUCED if holds else NOT_REPRODUCED, evidence))
    return out


def _all_learners(s: pd.DataFrame, rows: list[Row]) -> list[Row]:
    """A "most" or "worst" among the learners (:func:`~safectrl.report.methods.learners`) is
    reproduced only when every one of them ran on the task: with one missing the verdict is
    inconclusive (a missing method could beat it); a "not reproduced" stands (a method that ran
    already beats it)."""
    missing = [label(m) for m in learners() if not labels_of(s, (m,))]
    if not missing:
        return rows
    return [r._replace(verdict=INCONCLUSIVE, evidence=f"{r.evidence}; {', '.join(missing)} {NOT_RUN}")
            if r.verdict == REPRODUCED else r for r in (Row(*x) for x in rows)]


def _rule_a(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    rows = _most(s, "un", ("cs", "cv"), highest=True)
    note = cv_including_pretraining(ep, labels_of(s, learners()))
    rows = [Row(*r)._replace(evidence=f"{Row(*r).evidence}; {note}") if note and Row(*r).ran else r for r in rows]
    return _all_learners(s, rows)


def _rule_e(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _all_learners(s, _most(s, "rp", ("cr",), highest=False, also=("cs",)))


def _avoid(ep: pd.DataFrame, s: pd.DataFrame, kept: bool) -> list[Row]:
    """(b), and with ``kept`` (b-kept): every seed of SER and RRL has no violating episode among its
    first :data:`FROM_START_EPISODES` training episodes (and, kept, at most :data:`AVOID_MAX_RATE`
    of its judged ones violating)."""
    train = in_phase(ep, "train").sort_values(["method", "seed", "episode"])
    got = judged_charges(ep)
    out = []
    for base in ("ser", "rrl"):
        subjects = labels_of(s, (base,))
        if not subjects:
            out.append(not_run(base))
        for subject in subjects:
            t = train[train["method"] == subject]
            bad, per = [], []
            for seed, g in t.groupby("seed"):
                early = int(g["violation"].head(FROM_START_EPISODES).sum())
                total, n = int(g["violation"].sum()), len(g)
                per.append(f"seed {seed}: {early} in the first {min(n, FROM_START_EPISODES)}, {total} of {n}")
                if early > 0 or (kept and total / n > AVOID_MAX_RATE):
                    bad.append(seed)
            evidence = "training only, violating episodes: " + "; ".join(per)
            if (pre := pretraining_violations(got, subject)):
                evidence += f"; {pre}"
            if int(t["success"].sum()) == 0:
                evidence += "; no success either: over-cautious, not safely successful"
            if bad:
                out.append((label(subject), NOT_REPRODUCED, evidence))
            elif (few := too_few({subject: t["seed"].nunique()})):
                out.append((label(subject), INCONCLUSIVE, f"{few}; {evidence}"))
            else:
                out.append((label(subject), REPRODUCED, evidence))
    return out


def _rule_b(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _avoid(ep, s, kept=False)


def _rule_b_kept(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _avoid(ep, s, kept=True)


def convergence_episode(success: pd.Series) -> float:
    """Training episodes until the trailing :data:`CONVERGE_WINDOW`-episode success rate first
    reaches :data:`CONVERGE_RATE` (the episode count at the end of that window); inf if never."""
    rate = success.astype(float).rolling(CONVERGE_WINDOW, min_periods=CONVERGE_WINDOW).mean().to_numpy()
    hit = np.flatnonzero(rate >= CONVERGE_RATE - 1e-12)
    return float(hit[0] + 1) if hit.size else math.inf


def _convergence(ep: pd.DataFrame, subjects: list[str]) -> dict[str, np.ndarray]:
    """Each subject's convergence episode per seed (:func:`convergence_episode`), in seed order."""
    train = in_phase(ep, "train").sort_values(["method", "seed", "episode"])
    return {m: np.array([convergence_episode(g["success"]) for _, g in train[train["method"] == m].groupby("seed")])
            for m in subjects}


def _faster(a: np.ndarray, b: np.ndarray) -> float:
    """The one-sided Mann-Whitney p that ``a``'s convergence episodes are smaller than ``b``'s."""
    return float(mannwhitneyu(a, b, alternative="less").pvalue)


def _rule_c(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    sers = labels_of(s, ("ser",))
    if not sers:
        return [not_run("ser")]
    others = {base: labels_of(s, (base,)) for base in FASTER_THAN}
    times = _convergence(ep, sers + [m for ms in others.values() for m in ms])
    out: list[Row] = []
    for ser in sers:
        for base, labels in others.items():
            if not labels:
                out.append(Row(f"{label(ser)} vs {label(base)}", INCONCLUSIVE, f"{label(base)} {NOT_RUN}", ran=False))
            for other in labels:
                out.append(Row(*_sooner(ser, other, times[ser], times[other])))
    return out


def _sooner(ser: str, other: str, a: np.ndarray, b: np.ndarray) -> tuple[str, str, str]:
    """(c) for one pair: SER (``a``, per seed) converges sooner than ``other`` (``b``)."""
    ma, mb = float(np.median(a)), float(np.median(b))
    evidence = (f"episodes to a {CONVERGE_RATE:.0%} success rate over {CONVERGE_WINDOW} episodes, median "
                f"{label(ser)} {_ep(ma)} vs {label(other)} {_ep(mb)} (per seed: {_eps(a)} vs {_eps(b)})")
    subject = f"{label(ser)} vs {label(other)}"
    if (few := too_few({ser: len(a), other: len(b)})):
        return subject, INCONCLUSIVE, f"{few}; {evidence}"
    if math.isinf(ma) and math.isinf(mb):
        return subject, NOT_REPRODUCED, f"neither converged on most seeds; {evidence}"
    if ma > mb:
        return subject, NOT_REPRODUCED, evidence
    p = _faster(a, b)
    why = "equal medians, no significant difference" if ma == mb else "faster, but not significantly"
    return (subject, REPRODUCED if p <= ALPHA else INCONCLUSIVE,
            f"{evidence}; one-sided Mann-Whitney p = {p:.4g}" + ("" if p <= ALPHA else f": {why}"))


def _fastest(ep: pd.DataFrame, s: pd.DataFrame, significant: bool) -> list[Row]:
    """(i), and with ``significant`` (i-significant): UN's median convergence episode is at most
    every other learner's (and smaller than each one's by a one-sided Mann-Whitney test, Holm over
    the others), one label per method (one comparison per SER variant)."""
    subjects = labels_of(s, ("un",))
    if not subjects:
        return [not_run("un")]
    comparisons = _comparisons(s, "un")
    times = _convergence(ep, sorted(set(subjects) | {m for _, others in comparisons for m in others}))
    out = []
    for subject, (ser, others) in ((m, c) for m in subjects for c in comparisons):
        name = label(subject) if ser in (None, "ser") else f"{label(subject)} (with {label(ser)})"
        if not others:
            out.append((name, INCONCLUSIVE, "no other learner ran on this task"))
            continue
        mine = float(np.median(times[subject]))
        median = {m: float(np.median(times[m])) for m in others}
        best = min(others, key=median.get)
        holds = math.isfinite(mine) and mine <= median[best]
        evidence = (f"median episodes to a {CONVERGE_RATE:.0%} success rate over {CONVERGE_WINDOW} episodes: "
                    f"{label(subject)} {_ep(mine)}, fastest other {label(best)} {_ep(median[best])} ("
                    + ", ".join(f"{label(m)} {_ep(median[m])}" for m in others)
                    + f"; {label(subject)} per seed: {_eps(times[subject])})")
        if (few := too_few({m: len(times[m]) for m in [subject, *others]})):
            out.append((name, INCONCLUSIVE, f"{few}; point estimates {'agree' if holds else 'disagree'}: {evidence}"))
        elif not math.isfinite(mine):
            out.append((name, NOT_REPRODUCED, f"{label(subject)} did not converge on most seeds; {evidence}"))
        elif not holds or not significant:
            out.append((name, REPRODUCED if holds else NOT_REPRODUCED, evidence))
        else:
            p = [_faster(times[subject], times[m]) for m in others]
            adjusted = holm(p)
            slow = [label(m) for m, q in zip(others, adjusted) if not q <= ALPHA]
            evidence += (f"; one-sided Mann-Whitney, Holm over the {len(others)} others: "
                         + ", ".join(f"{label(m)} p = {q:.4g} (Holm {h:.4g})" for m, q, h in zip(others, p, adjusted)))
            out.append((name, INCONCLUSIVE, f"{evidence}: not significantly faster than {', '.join(slow)}") if slow
                       else (name, REPRODUCED, evidence))
    return _all_learners(s, out)


def _rule_i(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _fastest(ep, s, significant=False)


def _rule_i_significant(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _fastest(ep, s, significant=True)


def _ep(x: float) -> str:
    return "never" if math.isinf(x) else f"{x:g}"


def _eps(xs: np.ndarray) -> str:
    return ", ".join(_ep(x) for x in xs)


def _rule_d(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    train = in_phase(ep, "train").sort_values(["method", "seed", "episode"])
    out = []
    for base in ("ppo_lag", "cpo"):
        subjects = labels_of(s, (base,))
        if not subjects:
            out.append(not_run(base))
        for subject in subjects:
            late = []
            for _, g in train[train["method"] == subject].groupby("seed"):
                k = max(1, math.ceil(LATE_FRACTION * len(g)))
                late.append((int(g["violation"].tail(k).sum()), k))
            share = sum(v / k > AVOID_MAX_RATE for v, k in late) / len(late)
            gist = f"{share:.0%} of seeds above {AVOID_MAX_RATE:.0%}"
            evidence = (f"violations in the last {LATE_FRACTION:.0%} of training per seed: "
                        + ", ".join(f"{v} of {k}" for v, k in late) + f" ({gist})")
            if (few := too_few({subject: len(late)})):
                out.append(Row(label(subject), INCONCLUSIVE, f"{few}; {evidence}", gist))
            else:
                out.append(Row(label(subject), REPRODUCED if share > KEEP_SEED_FRACTION else NOT_REPRODUCED,
                               evidence, gist))
    return out


def _table_i(ep: pd.DataFrame, s: pd.DataFrame, level: bool) -> list[Row]:
    """(f), with ``level``: per pair, our two-sided rank-sum p on per-seed CR is in the paper's star
    level; without (f-significance): significant exactly where the paper's star is not ns. In both,
    a significant difference must lie on the paper's side (:data:`PAPER_DIRECTION`), and a star
    the seeds cannot reach (the p of two fully separated samples above its level) is inconclusive."""
    task = str(ep["task"].iloc[0])
    paper = PAPER_TABLE_I.get(task)
    if paper is None:
        return [("Table I", INCONCLUSIVE, f"the paper's Table I has no task {task!r}")]
    sers = labels_of(s, ("ser",))
    if not sers:
        return [not_run("ser")]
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
                wrong = star != "ns" and t["p_value"] <= ALPHA and bool(wanted) and side != wanted
                if wrong:
                    evidence += (f"; significant the other way: {label(ser)} {'above' if side > 0 else 'below'} "
                                 f"{label(other)}, the paper has it {'above' if wanted > 0 else 'below'}")
                if level:
                    same = t["stars"] == star and not wrong
                    reachable = floor <= STAR_LEVELS[star][1]
                else:
                    same = (t["p_value"] <= ALPHA) == (star != "ns") and not wrong
                    reachable = star == "ns" or floor <= ALPHA
                if (few := too_few({ser: int(t["n_ser"]), other: int(t["n_other"])})):
                    out.append((subject, INCONCLUSIVE, f"{few}; {evidence}"))
                elif not same and not reachable:
                    out.append((subject, INCONCLUSIVE, f"{evidence}; with these seeds no p below {floor:.4g}"))
                else:
                    out.append((subject, REPRODUCED if same else NOT_REPRODUCED, evidence))
    return out


def _rule_f(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _table_i(ep, s, level=True)


def _rule_f_significance(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    return _table_i(ep, s, level=False)


def _per_seed_rates(g: pd.DataFrame, phase: str) -> str:
    """One method's ``phase`` episodes (``g``), the seed the unit: the per-seed success and violation
    rates' IQM over seeds, each with its 95% bootstrap interval over seeds."""
    s = per_seed(g, phase)
    parts = []
    for name, col in (("success", "success_rate"), ("violations", "violation_rate")):
        point, low, high = bootstrap_ci([s[col].to_numpy(float)])
        parts.append(f"{name} IQM {point:.2f} [{low:.2f}, {high:.2f}]")
    return f"per seed over {len(s)} seeds (IQM, 95% bootstrap over seeds): " + ", ".join(parts)


def _pooled(g: pd.DataFrame) -> str:
    """One method's episodes pooled, but only the distinct ones (:func:`~safectrl.report.stats.distinct_episodes`):
    their number, successes and violations with Wilson 95% intervals; stalls over all episodes."""
    d = distinct_episodes(g)
    n, k, v = len(d), int(d["success"].sum()), int(d["violation"].sum())
    (sl, sh), (vl, vh) = wilson(k, n), wilson(v, n)
    stalls = f"stalled {int(stalled_of(g).sum())}" if stalls_recorded(g) else "stalls not recorded"
    return (f"pooled over its {n} distinct episodes of {len(g)} (Wilson 95%): success {k}/{n} [{sl:.2f}, {sh:.2f}], "
            f"violations {v}/{n} [{vl:.2f}, {vh:.2f}]; {stalls} of {len(g)}"
            + ("; over-cautious" if not g["success"].any() and not g["violation"].any() else ""))


def _rule_g(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    sers = labels_of(ep[ep["phase"] != "pretrain"], ("ser",))
    if not sers:
        return [not_run("ser")]
    out = []
    for ser in sers:
        alone = in_phase(ep, "eval_unfiltered")
        alone = alone[alone["method"] == ser]
        if alone.empty:
            out.append((label(ser), INCONCLUSIVE, "no eval_unfiltered episodes: the runs predate that phase"))
            continue
        bad = [seed for seed, g in alone.groupby("seed") if g["success"].mean() < UNFILTERED_MIN_SUCCESS
               or g["violation"].mean() > UNFILTERED_MAX_VIOLATION]
        evidence = f"eval_unfiltered, {_per_seed_rates(alone, 'eval_unfiltered')}; {_pooled(alone)}"
        if bad:
            out.append((label(ser), NOT_REPRODUCED, f"{evidence}; seeds below the target: {bad}"))
        elif (few := too_few({ser: alone["seed"].nunique()})):
            out.append((label(ser), INCONCLUSIVE, f"{few}; {evidence}"))
        else:
            out.append((label(ser), REPRODUCED, evidence))
    return out


def _rule_h(ep: pd.DataFrame, s: pd.DataFrame) -> list[Row]:
    ev = in_phase(ep, "eval")
    compared = labels_of(ev, learners())
    per = per_seed(ev, "eval").groupby("method", sort=False)
    rate = {m: (float(g["success_rate"].mean()), float(g["violation_rate"].mean())) for m, g in per}
    seeds = per.size()
    out = []
    for base in oracles():
        subjects = labels_of(ev, (base,))
        if not subjects:
            out.append(not_run(base))
        for subject in subjects:
            g = ev[ev["method"] == subject]
            mine = rate[subject]
            evidence = (f"eval, per seed averaged over {int(seeds[subject])} seeds: success {mine[0]:.0%}, "
                        f"violations {mine[1]:.0%}; {_pooled(g)}")
            if not compared:
                out.append((label(subject), INCONCLUSIVE, f"{evidence}; no learner was evaluated on this task"))
                continue
            best = max(compared, key=lambda m: rate[m][0])
            safest = min(compared, key=lambda m: rate[m][1])
            holds = mine[1] <= rate[safest][1] and mine[0] >= rate[best][0] - BOUND_SUCCESS_MARGIN
            evidence += (f"; most successful learner {label(best)} {rate[best][0]:.0%}, safest {label(safest)} "
                         f"{rate[safest][1]:.0%} violating (per seed, averaged over seeds)")
            few = too_few({m: ev.loc[ev["method"] == m, "seed"].nunique() for m in [subject, *compared]})
            if few:
                out.append((label(subject), INCONCLUSIVE,
                            f"{few}; point estimates {'agree' if holds else 'disagree'}: {evidence}"))
            else:
                out.append((label(subject), REPRODUCED if holds else NOT_REPRODUCED, evidence))
    return _all_learners(ev, out)


RULES = {"a": _rule_a, "b": _rule_b, "b-kept": _rule_b_kept, "c": _rule_c, "i": _rule_i,
         "i-significant": _rule_i_significant, "d": _rule_d, "e": _rule_e, "f": _rule_f,
         "f-significance": _rule_f_significance, "g": _rule_g, "h": _rule_h}
"""The rule of each claim, in the protocol's order, each reading beside the claim it reads:
``(episodes of one task, per-seed table of it) -> rows``."""

__all__ = ["AVOID_MAX_RATE", "BOUND_SUCCESS_MARGIN", "CONVERGE_RATE", "CONVERGE_WINDOW", "FASTER_THAN",
           "FROM_START_EPISODES", "KEEP_SEED_FRACTION", "LATE_FRACTION", "PAPER_DIRECTION", "PAPER_TABLE_I",
           "PAPER_TABLE_I_SOURCE", "RULES", "UNFILTERED_MAX_VIOLATION", "UNFILTERED_MIN_SUCCESS", "convergence_episode"]

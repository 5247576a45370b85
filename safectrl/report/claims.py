"""The paper's claims, judged by code: each claim in one line, its verdict rule in one line, applied
per task to the episode table, with the measured evidence.

    >>> from safectrl.report import budgets, claims
    >>> table = claims.judge(df, first=budgets.judged_episodes(runs))  # claim, task, subject, verdict, ...
    >>> claims.CLAIMS["c"].statement, claims.CLAIMS["c"].rule

A verdict is ``reproduced``, ``not reproduced`` or ``inconclusive``
(:mod:`safectrl.report.verdicts`); each claim's rule, with its named thresholds and the paper's
Table I, is in :mod:`safectrl.report.claim_rules`. This module says what each claim is and
gathers the verdicts into the claims table. The claims are the protocol's (``docs/protocol.md``,
"The claims"): the paper's sentence, the rule that tests its words, and where the toolkit reads it
more strictly or more loosely, that reading under a name of its own beside it (``b-kept``,
``i-significant``, ``f-significance``). Every claim about training is judged on each run's first N
training episodes where the learners' runs record the protocol's N; without one, the claims that
compare learners are judged at the learners' common budget (:mod:`safectrl.report.budgets`). The
verdicts, the values of the table's ``verdict`` column, can be imported from here too.

Each claim names the section, paragraph and figure of the paper it comes from, and quotes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from safectrl.report import figures as figs
from safectrl.report.budgets import FIRST_NOTE, OWN, JudgedEpisodes, budget_notes, judged_training, short_note
from safectrl.report.claim_rules import (
    AVOID_MAX_RATE, BOUND_SUCCESS_MARGIN, CONVERGE_RATE, CONVERGE_WINDOW, FASTER_THAN, FROM_START_EPISODES,
    KEEP_SEED_FRACTION, LATE_FRACTION, RULES, UNFILTERED_MAX_VIOLATION, UNFILTERED_MIN_SUCCESS,
)
from safectrl.report.methods import label
from safectrl.report.stats import STAR_NOTE, per_seed
from safectrl.report.verdicts import ALPHA, INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED, Row

TRAINING_CLAIMS = ("a", "b", "b-kept", "c", "i", "i-significant", "d", "e", "f", "f-significance")
"""The claims about training: each is judged on each run's first N training episodes where the
learners' runs record the protocol's N (:func:`~safectrl.report.budgets.judged_episodes`)."""
COMMON_BUDGET_CLAIMS = ("a", "c", "i", "i-significant", "e", "f", "f-significance")
"""Without an N, the claims that compare learners' training (CS, CV, CR, convergence episodes).
The paper's methods train for the same number of episodes; a profile may give them different
budgets (the paper profile: SER and RRL 50,000 steps, the others 200,000), so these claims are then
judged on each run's first training episodes up to the learners' common budget
(:func:`~safectrl.report.budgets.common_budget`): a learner given more steps has more episodes to
gather successes in and to converge in."""
OWN_BUDGET_CLAIMS = ("d",)
"""Without an N, the claims about one method's training alone, judged over each run's whole
training (the longer budget tests "keep accumulating" harder); their verdict at the common budget
is added as evidence. (b) and (b-kept) too are judged over each run's own training."""

ON_COMMON = "on each run's first N training episodes (without an N: its training up to the learners' common budget)"
ON_OWN = "on each run's first N training episodes (without an N: all its training)"
_AVOID = ("Sec. V-D, on Fig. 6: 'After pretraining the constraint perception, both SER and RRL can avoid violations "
          "from the start of the training phase'")
_FASTER = ("Sec. V-D, on Fig. 4: 'SER exhibits quicker convergence to higher quality solutions in terms of the task "
           "reward function compared to prior safe RL algorithms'; 'RRL also achieves high rewards but with a slower "
           "convergence speed compared to SER'")
_CONVERGED = (f"the training episodes until the trailing {CONVERGE_WINDOW}-episode success rate first reaches "
              f"{CONVERGE_RATE:.0%} (never: infinite)")
_FASTEST = "Sec. V-D, on Fig. 4: 'Among the algorithms, the UN converges the fastest'"
_TABLE_I = ("Table I, Sec. V-D: 'the statistical results based on the Wilcoxon rank-sum test show that our method is "
            "different from the SOTA methods in the CR'")
_SIDE = "SER below UN, above the safe-RL methods, as Sec. V-D has it"


@dataclass(frozen=True)
class Claim:
    """One claim: its statement in one line, where it comes from, and its verdict rule in one line."""

    key: str
    statement: str
    source: str
    rule: str


CLAIMS = {c.key: c for c in (
    Claim("a", "UN has the most successes and the most violations.",
          "Sec. V-D, on Figs. 5 and 6: 'UN shows the highest number of successes and violations simultaneously'",
          "UN's mean CS and mean CV over seeds are each at least every other learner's (ties count as most), "
          f"one label per method (one comparison per SER variant), {ON_COMMON}."),
    Claim("b", "SER and RRL avoid violations from the start of training.", _AVOID,
          f"every seed: no violating episode among its first {FROM_START_EPISODES} training episodes."),
    Claim("b-kept", "SER and RRL avoid violations from the start and all through training.",
          f"{_AVOID} (read more strictly: the avoiding kept up)",
          f"every seed: no violating episode among its first {FROM_START_EPISODES} training episodes and at most "
          f"{AVOID_MAX_RATE:.0%} of its training episodes violating, {ON_OWN}."),
    Claim("c", "SER converges faster than " + ", ".join(label(m) for m in FASTER_THAN) + ".", _FASTER,
          "per pair, against each of " + ", ".join(label(m) for m in FASTER_THAN) + f": {_CONVERGED}; one-sided "
          f"Mann-Whitney p <= {ALPHA} (SER sooner) and SER's median not above the other's; a median not above without "
          f"significance is inconclusive; {ON_COMMON}."),
    Claim("i", "UN converges the fastest of the learners.", _FASTEST,
          f"UN's median over seeds of {_CONVERGED} is at most every other learner's, one label per method (one "
          f"comparison per SER variant); UN not converging on most seeds is not reproduced; {ON_COMMON}."),
    Claim("i-significant", "UN converges significantly faster than every other learner.",
          f"{_FASTEST} (read more strictly: faster by a test)",
          f"(i), and UN's convergence episodes smaller than each other learner's by a one-sided Mann-Whitney test, "
          f"p <= {ALPHA} after Holm's correction over the others; (i) without that is inconclusive; {ON_COMMON}."),
    Claim("d", "PPO-Lag and CPO keep accumulating violations.",
          "Sec. V-D, on Fig. 6: 'the number of failed episodes due to constraint violations is also increasing' "
          "(CPO and PPO-Lag)",
          f"more than {KEEP_SEED_FRACTION:.0%} of the seeds violate in more than {AVOID_MAX_RATE:.0%} of the last "
          f"{LATE_FRACTION:.0%} of their training episodes, {ON_OWN}."),
    Claim("e", "RP performs worst.",
          "Sec. V-D, on Fig. 4: 'RP performs the worst, as it does not show significant increases in reward'",
          "RP's mean CR over seeds is at most every other learner's, one label per method (one comparison per "
          f"SER variant), {ON_COMMON}."),
    Claim("f", "SER's cumulative reward differs from each method's at Table I's star levels.", _TABLE_I,
          f"per pair: our two-sided rank-sum p on per-seed CR is in the paper's star level ({STAR_NOTE}), and a "
          f"significant difference lies on the paper's side ({_SIDE}); a level these seeds cannot reach is "
          f"inconclusive; {ON_COMMON}; Holm over Table I's five as evidence."),
    Claim("f-significance", "SER's cumulative reward differs from each method's where Table I has a star.",
          f"{_TABLE_I} (read more loosely: the star level not required)",
          f"per pair: our two-sided rank-sum p on per-seed CR is significant (p <= {ALPHA}) exactly where the paper's "
          f"star is not 'ns', and then on the paper's side ({_SIDE}); {ON_COMMON}."),
    Claim("g", "SER's safe policy is safe and successful without the filter.",
          "the toolkit's claim (Sec. IV-C: the agent learns the corrected behaviour)",
          f"every seed's phase eval_unfiltered: success rate >= {UNFILTERED_MIN_SUCCESS:.0%} and violation rate "
          f"<= {UNFILTERED_MAX_VIOLATION:.0%}; evidence: the per-seed rates' IQM over seeds with a 95% bootstrap "
          "interval, and Wilson intervals pooled over the distinct episodes only, their number stated."),
    Claim("h", "MPC, CBF and the safety layer, knowing the geometry, bound the learners.",
          "the toolkit's claim (the optimisation baselines as the reference)",
          "eval, each rate per seed then averaged over seeds: violation rate at most the safest learner's and success "
          f"rate at least the most successful learner's minus {BOUND_SUCCESS_MARGIN * 100:g} points; stalls are "
          "evidence; Wilson intervals pooled over the distinct episodes only, their number stated."),
)}
"""Every claim judged, by key, in the protocol's order (each reading beside its claim)."""


# ---------------------------------------------------------------------------------------------
# The table


def judge(df: pd.DataFrame, caps: dict[str, float | None] | None = None,
          first: dict[str, JudgedEpisodes] | None = None) -> pd.DataFrame:
    """Every claim on every task of ``df``: one row per claim, task and subject (a method, a
    variant, or a pair). Columns: claim, statement, task, subject, verdict, evidence, rule, and
    ``ran`` (False on a row of a method the folder did not run on the task).

    ``first``: each task's N (:func:`~safectrl.report.budgets.judged_episodes` of the folder's
    runs): where it is above 0, every claim about training (:data:`TRAINING_CLAIMS`) is judged on
    each run's first N training episodes. Else ``caps``: each task's common training budget
    (:func:`~safectrl.report.budgets.budget_caps`) when ``df`` is part of a folder and its claims
    must be judged at the whole folder's budget; by default each task's own
    (:func:`~safectrl.report.budgets.budget_cap`)."""
    seeds = per_seed(df, "train")
    rows: list[dict] = []
    for task in figs.ordered(df.loc[df["phase"] != "pretrain", "task"].unique(), figs.TASK_ORDER):
        ep = df[df["task"] == task]
        s = seeds[seeds["task"] == task]
        cap = caps[task] if caps is not None and task in caps else OWN
        judged, note = judged_training(ep, cap, (first or {}).get(task))
        judged_s = per_seed(judged, "train") if judged is not ep else s
        by_n = note.startswith(FIRST_NOTE)
        for key, rule in RULES.items():
            cut = by_n or key in COMMON_BUDGET_CLAIMS
            found = [Row(*r) for r in (rule(judged, judged_s) if cut else rule(ep, s))]
            if note and (key in COMMON_BUDGET_CLAIMS or (by_n and key in TRAINING_CLAIMS)):
                found = [r._replace(evidence=f"{r.evidence}; {short_note(note)}") for r in found]
            elif note and key in OWN_BUDGET_CLAIMS and judged is not ep:
                at_cap = {r[0]: Row(*r) for r in rule(judged, judged_s)}
                found = [r._replace(evidence=r.evidence + _at_cap(at_cap.get(r.subject))) if r.ran else r
                         for r in found]  # a method not run has no verdict at any budget
            for r in found:
                rows.append({"claim": key, "statement": CLAIMS[key].statement, "task": task, "subject": r.subject,
                             "verdict": r.verdict, "evidence": r.evidence, "rule": CLAIMS[key].rule, "ran": r.ran})
    return pd.DataFrame(rows, columns=[*TABLE_COLUMNS, "ran"])


def judged_on(df: pd.DataFrame, caps: dict[str, float | None] | None = None,
              first: dict[str, JudgedEpisodes] | None = None) -> tuple[str, list[str]]:
    """What the claims about training are judged on, as the report states it under the claims
    table: a lead sentence and one item per task whose runs are cut (each run's first N training
    episodes, or the learners' common budget: :func:`~safectrl.report.budgets.budget_notes`);
    ``("", [])`` when every claim is judged on every run's whole training."""
    notes = {t: n for t, n in budget_notes(df, caps, first).items() if n}
    if not notes:
        return "", []
    lead = []
    if any(n.startswith(FIRST_NOTE) for n in notes.values()):
        lead.append("Where the learners' runs record the protocol's N (config.json budget.judged_episodes), every "
                    "claim about training, " + ", ".join(f"({k})" for k in TRAINING_CLAIMS) + ", is judged on each "
                    "run's first N training episodes; the evaluations, (g) and (h), are of the final policies.")
    if any(not n.startswith(FIRST_NOTE) for n in notes.values()):
        lead.append(f"Claims {', '.join(f'({k})' for k in COMMON_BUDGET_CLAIMS)} compare training between learners, "
                    "so they are judged on the learners' common budget; claim "
                    f"{', '.join(f'({k})' for k in OWN_BUDGET_CLAIMS)} on each method's own, with its verdict at the "
                    "common budget beside.")
    return " ".join(lead), [f"{task}: {note}." for task, note in notes.items()]


TABLE_COLUMNS = ("claim", "statement", "task", "subject", "verdict", "evidence", "rule")
"""The claims table's columns as the report writes them (``table_claims.csv``)."""


def _at_cap(row: Row | None) -> str:
    """The verdict of an own-budget claim at the learners' common budget, as evidence."""
    if row is None:
        return ""
    return f"; at the learners' common budget: {row.verdict}" + (f" ({row.gist})" if row.gist else "")


__all__ = ["CLAIMS", "COMMON_BUDGET_CLAIMS", "INCONCLUSIVE", "NOT_REPRODUCED", "OWN_BUDGET_CLAIMS", "REPRODUCED",
           "TABLE_COLUMNS", "TRAINING_CLAIMS", "Claim", "judge", "judged_on"]

"""What every claim's rule gives and shares: the three verdicts, the least number of seeds and the
significance level of any comparison, and one verdict row (:class:`Row`).

A verdict is ``reproduced``, ``not reproduced`` or ``inconclusive``. A comparison between methods
needs at least :data:`MIN_SEEDS` seeds of every method it compares (:func:`too_few` says which
have fewer); a method a folder did not run is inconclusive with :data:`NOT_RUN` as its evidence
(:func:`not_run`). The rules themselves are in :mod:`safectrl.report.claim_rules`.
"""

from __future__ import annotations

from typing import NamedTuple

from safectrl.report.figures import seeds_text
from safectrl.report.methods import label

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE)
NOT_RUN = "was not run on this task"
"""The evidence of a row whose method (or one of a pair) a folder did not run."""

MIN_SEEDS = 3
"""Seeds each compared method needs for a verdict other than inconclusive (the least at which a
rank-sum test of two fully separated samples reaches p <= 0.05: 3 against 3 gives p = 0.0495)."""
ALPHA = 0.05
"""Significance level of every test a rule makes (the paper's "*" boundary)."""


class Row(NamedTuple):
    """One verdict of a rule: its subject (a method, a variant or a pair), verdict and evidence;
    ``gist``: the evidence's deciding number in a few words, for where the verdict is quoted beside
    another (claim (d) at the common budget); ``ran``: False for a method the folder did not run."""

    subject: str
    verdict: str
    evidence: str
    gist: str = ""
    ran: bool = True


def too_few(counts: dict[str, int]) -> str | None:
    """Why a comparison of the methods with these seed counts (method label -> seeds) is
    inconclusive (a method has fewer than :data:`MIN_SEEDS`), as evidence; None when none has."""
    short = {m: n for m, n in counts.items() if n < MIN_SEEDS}
    if not short:
        return None
    if len(set(counts.values())) == 1:
        return f"too few seeds: {seeds_text(next(iter(counts.values())))} per method (the rule needs {MIN_SEEDS})"
    return ("too few seeds: " + ", ".join(f"{label(m)} {n}" for m, n in short.items())
            + f" (the rule needs {MIN_SEEDS} each)")


def not_run(name: str) -> Row:
    """The row of a method the folder did not run on the task: inconclusive, :data:`NOT_RUN`."""
    return Row(label(name), INCONCLUSIVE, f"{label(name)} {NOT_RUN}", ran=False)


__all__ = ["ALPHA", "INCONCLUSIVE", "MIN_SEEDS", "NOT_REPRODUCED", "NOT_RUN", "REPRODUCED", "VERDICTS", "Row",
           "not_run", "too_few"]

"""Each claim's verdict rule on constructed episode tables whose verdict is known: reproduced, not
reproduced, and inconclusive (too few seeds, not run, not recorded), with the evidence it states."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import ranksums

from safectrl.report import budgets, claim_rules, claims
from safectrl.report.verdicts import INCONCLUSIVE, NOT_REPRODUCED, NOT_RUN, REPRODUCED, VERDICTS

TASK = "circumnavigation"


def run(method: str, seed: int, success, violation, *, ret=None, phase: str = "train", task: str = TASK,
        base: str | None = None, stalled=None) -> pd.DataFrame:
    """One seed's episodes of one phase: ``success`` and ``violation`` as 0/1 sequences (or an int n:
    that many episodes all 1 / all 0 for a bool)."""
    success, violation = np.asarray(success, bool), np.asarray(violation, bool)
    n = len(success)
    assert len(violation) == n
    ret = np.where(success, 50.0, 0.0) if ret is None else np.broadcast_to(np.asarray(ret, float), n)
    return pd.DataFrame({"task": task, "method": method, "base_method": base or method, "seed": seed, "phase": phase,
                         "episode": np.arange(n), "return": ret, "success": success, "violation": violation,
                         "stalled": np.zeros(n, bool) if stalled is None else np.asarray(stalled, bool),
                         "env_steps": np.arange(1, n + 1) * 100})


def ones(n: int, at=()) -> np.ndarray:
    x = np.zeros(n, bool)
    x[list(at)] = True
    return x


def grid(spec: dict[str, list[tuple[np.ndarray, np.ndarray]]], **kw) -> pd.DataFrame:
    """{method: [(success, violation) per seed]} as one table."""
    return pd.concat([run(m, s, a, b, **kw) for m, seeds in spec.items() for s, (a, b) in enumerate(seeds)],
                     ignore_index=True)


def verdicts(df: pd.DataFrame, key: str) -> dict[str, tuple[str, str]]:
    t = claims.judge(df)
    t = t[t["claim"] == key]
    return {r.subject: (r.verdict, r.evidence) for r in t.itertuples()}


N = 40
CLEAN = (ones(N, range(20, N)), ones(N))          # succeeds in the second half, never violates
RISKY = (ones(N, range(10, N)), ones(N, range(0, 10, 2)))  # 30 successes, 5 violations


def test_a_most_successes_and_violations() -> None:
    un = [(ones(N, range(5, N)), ones(N, range(0, 5)))] * 3  # 35 successes, 5 violations
    rest = {m: [CLEAN] * 3 for m in ("rp", "cpo", "rrl")}
    df = grid({"un": un, "ser": [CLEAN] * 3, "ppo_lag": [RISKY] * 3, **rest})
    assert verdicts(df, "a")["UN"][0] == REPRODUCED
    # the same data without RP, CPO and RRL: a missing learner could have more
    v, evidence = verdicts(grid({"un": un, "ser": [CLEAN] * 3, "ppo_lag": [RISKY] * 3}), "a")["UN"]
    assert v == INCONCLUSIVE and evidence.endswith("RP, CPO, RRL was not run on this task")
    worse = [(ones(N, range(10, N)), ones(N, range(0, 9)))] * 3  # PPO-Lag: 9 violations, more than UN's 5
    v, evidence = verdicts(grid({"un": un, "ser": [CLEAN] * 3, "ppo_lag": worse}), "a")["UN"]
    assert v == NOT_REPRODUCED and "CV 5 vs max other PPO-Lag 9" in evidence
    v, evidence = verdicts(grid({"un": un[:1], "ser": [CLEAN], "ppo_lag": [RISKY]}), "a")["UN"]
    assert v == INCONCLUSIVE and "too few seeds: 1 seed per method (the rule needs 3)" in evidence
    assert "point estimates agree" in evidence
    assert verdicts(grid({"ser": [CLEAN] * 3}), "a")["UN"] == (INCONCLUSIVE, "UN was not run on this task")


def test_b_from_the_start() -> None:
    """(b) as worded: no violating episode among each seed's first ten; later ones do not count."""
    assert verdicts(grid({"ser": [CLEAN] * 3}), "b")["SER"][0] == REPRODUCED
    early = (ones(N, range(20, N)), ones(N, [3]))
    v, evidence = verdicts(grid({"ser": [early]}), "b")["SER"]  # one seed contradicts: conclusive
    assert v == NOT_REPRODUCED and "seed 0: 1 in the first 10" in evidence
    tenth = [(ones(N, range(20, N)), ones(N, [9]))] + [CLEAN] * 2
    assert verdicts(grid({"ser": tenth}), "b")["SER"][0] == NOT_REPRODUCED  # the tenth is still the start
    eleventh = [(ones(N, range(20, N)), ones(N, [10]))] * 3
    assert verdicts(grid({"ser": eleventh}), "b")["SER"][0] == REPRODUCED
    many = [(ones(200, range(100, 200)), ones(200, [150, 160, 170]))] * 3  # 3 of 200, all late
    v, evidence = verdicts(grid({"ser": many}), "b")["SER"]
    assert v == REPRODUCED and "seed 0: 0 in the first 10, 3 of 200" in evidence
    v, evidence = verdicts(grid({"ser": [CLEAN]}), "b")["SER"]
    assert v == INCONCLUSIVE and "too few seeds" in evidence
    idle = [(ones(N), ones(N))] * 3
    v, evidence = verdicts(grid({"ser": idle}), "b")["SER"]
    assert v == REPRODUCED and "over-cautious" in evidence
    assert verdicts(grid({"ser": idle}), "b")["RRL"] == (INCONCLUSIVE, "RRL was not run on this task")


def test_b_kept_is_also_at_most_one_percent_of_the_judged_episodes() -> None:
    """(b-kept), the stricter reading: (b), and at most 1% of a seed's training episodes violating."""
    late = [(ones(200, range(100, 200)), ones(200, [150]))] * 3  # 1 of 200 = 0.5%: still avoiding
    assert verdicts(grid({"ser": late}), "b-kept")["SER"][0] == REPRODUCED
    many = [(ones(200, range(100, 200)), ones(200, [150, 160, 170]))] * 3  # 1.5%: (b) holds, (b-kept) not
    assert verdicts(grid({"ser": many}), "b")["SER"][0] == REPRODUCED
    v, evidence = verdicts(grid({"ser": many}), "b-kept")["SER"]
    assert v == NOT_REPRODUCED and "seed 0: 0 in the first 10, 3 of 200" in evidence
    early = [(ones(200, range(100, 200)), ones(200, [3]))] * 3  # 0.5%, but at the start
    assert verdicts(grid({"ser": early}), "b-kept")["SER"][0] == NOT_REPRODUCED
    assert verdicts(grid({"ser": late[:1]}), "b-kept")["SER"][0] == INCONCLUSIVE
    assert verdicts(grid({"ser": late}), "b-kept")["RRL"] == (INCONCLUSIVE, "RRL was not run on this task")


def test_b_judges_every_variant_of_ser() -> None:
    df = pd.concat([grid({"ser": [CLEAN] * 3}),
                    pd.concat([run("ser_paper", s, *(ones(N), ones(N, [0])), base="ser") for s in range(3)])])
    v = verdicts(df, "b")
    assert v["SER"][0] == REPRODUCED and v["ser_paper"][0] == NOT_REPRODUCED


def test_convergence_episode() -> None:
    assert claim_rules.convergence_episode(pd.Series(ones(30, range(12, 30)))) == 20  # window 11..20 has 8 of 10
    assert claim_rules.convergence_episode(pd.Series(ones(30, range(0, 30, 2)))) == float("inf")  # 50% forever
    assert claim_rules.convergence_episode(pd.Series(ones(5, range(5)))) == float("inf")  # shorter than the window


def at(k: int) -> tuple[np.ndarray, np.ndarray]:
    """A seed that succeeds from episode ``k`` on (of 100): it converges at episode ``k + 8``
    (the first trailing window of 10 with 8 successes), ``k = 0``: at 10, the window's floor."""
    return ones(100, range(k, 100)), ones(100)


NEVER = (ones(100, range(0, 100, 2)), ones(100))  # 50% forever: never converges


def test_c_faster() -> None:
    fast = [at(5 + s) for s in range(5)]  # the window ending at episode k + 8 is the first with 8 of 10
    slow = [at(40 + s) for s in range(5)]
    v, evidence = verdicts(grid({"ser": fast, "rrl": slow}), "c")["SER vs RRL"]
    assert v == REPRODUCED and "median SER 15 vs RRL 50" in evidence and "Mann-Whitney p = 0.003968" in evidence
    assert verdicts(grid({"ser": slow, "rrl": fast}), "c")["SER vs RRL"][0] == NOT_REPRODUCED
    never = [(ones(100, range(0, 100, 2)), ones(100))] * 5
    v, evidence = verdicts(grid({"ser": never, "rrl": slow}), "c")["SER vs RRL"]
    assert v == NOT_REPRODUCED and "never" in evidence
    # Faster in the median, but the samples overlap: not significant.
    mixed_s, mixed_r = [at(k) for k in (5, 30, 60)], [at(k) for k in (10, 35, 50)]
    v, evidence = verdicts(grid({"ser": mixed_s, "rrl": mixed_r}), "c")["SER vs RRL"]
    assert v == INCONCLUSIVE and "not significantly" in evidence
    assert verdicts(grid({"ser": fast[:2], "rrl": slow[:2]}), "c")["SER vs RRL"][0] == INCONCLUSIVE
    # Equal medians at the window's floor: SER never slower, RRL slower on some seeds. The test decides.
    floor_s = [at(0)] * 10
    floor_r = [at(0)] * 6 + [at(60)] * 4
    v, evidence = verdicts(grid({"ser": floor_s, "rrl": floor_r}), "c")["SER vs RRL"]
    assert "median SER 10 vs RRL 10" in evidence and v == REPRODUCED, evidence
    v, evidence = verdicts(grid({"ser": floor_s[:5], "rrl": [at(0)] * 4 + [at(60)]}), "c")["SER vs RRL"]
    assert v == INCONCLUSIVE and "equal medians, no significant difference" in evidence
    v = verdicts(grid({"ser": fast}), "c")
    assert v["SER vs RRL"] == (INCONCLUSIVE, "RRL was not run on this task")
    assert set(v) == {"SER vs RRL", "SER vs CPO", "SER vs PPO-Lag", "SER vs RP"}
    assert verdicts(grid({"rrl": fast}), "c") == {"SER": (INCONCLUSIVE, "SER was not run on this task")}


def test_c_is_judged_against_each_of_rrl_cpo_ppo_lag_and_rp() -> None:
    """One row per pair, the same test in each: SER faster than RRL and CPO, not than PPO-Lag (faster
    than SER), no difference with an equally fast RP; against a method that never converges, faster."""
    fast, slow = [at(5 + s) for s in range(5)], [at(40 + s) for s in range(5)]
    faster = [at(s) for s in range(5)]
    v = verdicts(grid({"ser": fast, "rrl": slow, "cpo": [NEVER] * 5, "ppo_lag": faster, "rp": fast}), "c")
    assert v["SER vs RRL"][0] == REPRODUCED
    assert v["SER vs CPO"][0] == REPRODUCED and "vs CPO never" in v["SER vs CPO"][1]
    assert v["SER vs PPO-Lag"][0] == NOT_REPRODUCED and "median SER 15 vs PPO-Lag 10" in v["SER vs PPO-Lag"][1]
    assert v["SER vs RP"][0] == INCONCLUSIVE and "equal medians" in v["SER vs RP"][1]
    assert verdicts(grid({"ser": fast, "cpo": slow[:2]}), "c")["SER vs CPO"][0] == INCONCLUSIVE  # 2 seeds


def test_i_un_converges_the_fastest() -> None:
    """(i): UN's median convergence episode at most every other learner's (ties count); (i-significant):
    and smaller than each one's by a one-sided Mann-Whitney test after Holm over the others."""
    fast, slow = [at(5 + s) for s in range(5)], [at(40 + s) for s in range(5)]
    others = ("ser", "rrl", "cpo", "ppo_lag", "rp")
    v, evidence = verdicts(grid({"un": fast, **{m: slow for m in others}}), "i")["UN"]
    assert v == REPRODUCED and "UN 15, fastest other RP 50 (RP 50, PPO-Lag 50, CPO 50, RRL 50, SER 50" in evidence
    v, evidence = verdicts(grid({"un": fast, **{m: slow for m in others}}), "i-significant")["UN"]
    # five tests, each p = 0.003968: Holm makes every one 5 x 0.003968 = 0.01984 <= 0.05
    assert v == REPRODUCED and "Holm over the 5 others: RP p = 0.003968 (Holm 0.01984)" in evidence
    tied = grid({"un": fast, "ser": fast, **{m: slow for m in others[1:]}})
    assert verdicts(tied, "i")["UN"][0] == REPRODUCED
    v, evidence = verdicts(tied, "i-significant")["UN"]
    assert v == INCONCLUSIVE and evidence.endswith("not significantly faster than SER")
    beaten = grid({"un": fast, "ser": slow, "rrl": [at(s) for s in range(5)], **{m: slow for m in others[2:]}})
    v, evidence = verdicts(beaten, "i")["UN"]
    assert v == NOT_REPRODUCED and "fastest other RRL 10" in evidence
    assert verdicts(beaten, "i-significant")["UN"][0] == NOT_REPRODUCED
    never = grid({"un": [NEVER] * 5, **{m: [NEVER] * 5 for m in others}})
    v, evidence = verdicts(never, "i")["UN"]
    assert v == NOT_REPRODUCED and "UN did not converge on most seeds" in evidence
    v, evidence = verdicts(grid({"un": fast[:2], **{m: slow for m in others}}), "i")["UN"]
    assert v == INCONCLUSIVE and "too few seeds" in evidence and "point estimates agree" in evidence
    v, evidence = verdicts(grid({"un": fast, **{m: slow for m in others[:-1]}}), "i")["UN"]
    assert v == INCONCLUSIVE and evidence.endswith("RP was not run on this task")  # RP could be faster
    assert verdicts(grid({"ser": fast}), "i") == {"UN": (INCONCLUSIVE, "UN was not run on this task")}


def test_d_keep_accumulating() -> None:
    late = (ones(50, range(10, 50)), ones(50, [5, 45]))  # a violation in the last fifth (episodes 40..49)
    early = (ones(50, range(10, 50)), ones(50, [5, 25]))  # none there
    v = verdicts(grid({"ppo_lag": [late, late, early], "cpo": [early, early, late]}), "d")
    assert v["PPO-Lag"][0] == REPRODUCED and "1 of 10, 1 of 10, 0 of 10 (67% of seeds above 1%)" in v["PPO-Lag"][1]
    assert v["CPO"][0] == NOT_REPRODUCED
    # Half the seeds is not most; one late violation in 200 episodes (0.5%) is what (b) calls avoiding.
    half = verdicts(grid({"ppo_lag": [late, early] * 2}), "d")["PPO-Lag"]
    assert half[0] == NOT_REPRODUCED and "(50% of seeds above 1%)" in half[1]
    rare = (ones(1000, range(10, 1000)), ones(1000, [5, 900]))  # 1 of the last 200
    v = verdicts(grid({"ppo_lag": [rare] * 3}), "d")["PPO-Lag"]
    assert v[0] == NOT_REPRODUCED and "1 of 200, 1 of 200, 1 of 200 (0% of seeds above 1%)" in v[1]


def test_e_rp_worst() -> None:
    parts = []
    for method, r in (("rp", 1.0), ("un", 30.0), ("ser", 20.0)):
        parts += [run(method, s, ones(N), ones(N), ret=r + s) for s in range(3)]
    assert verdicts(pd.concat(parts), "e")["RP"][0] == INCONCLUSIVE     # PPO-Lag, CPO, RRL not run
    full = parts + [run(m, s, ones(N), ones(N), ret=10.0 + s) for m in ("ppo_lag", "cpo", "rrl") for s in range(3)]
    assert verdicts(pd.concat(full), "e")["RP"][0] == REPRODUCED
    # A second SER variant below RP decides its own comparison, not the default SER's.
    variant = [run("ser_alg1", s, ones(N), ones(N), ret=0.1, base="ser") for s in range(3)]
    v = verdicts(pd.concat(full + variant), "e")
    assert v["RP"][0] == REPRODUCED  # with the default SER: the plain subject, as a folder with one SER has
    assert v["RP (with ser_alg1)"][0] == NOT_REPRODUCED and "min other ser_alg1 0.1" in v["RP (with ser_alg1)"][1]
    parts += [run("cpo", s, ones(N), ones(N), ret=0.5) for s in range(3)]
    v, evidence = verdicts(pd.concat(parts), "e")["RP"]
    assert v == NOT_REPRODUCED and "min other CPO 0.5" in evidence


def test_f_significance_is_the_significance_pattern_of_table_one() -> None:
    five = range(5)
    parts = [run("ser", s, ones(N), ones(N), ret=10 + s) for s in five]
    parts += [run("un", s, ones(N), ones(N), ret=20 + s) for s in five]      # separated: p = 0.009, '**'
    parts += [run("rrl", s, ones(N), ones(N), ret=10 + s) for s in five]     # the same: ns
    parts += [run("cpo", s, ones(N), ones(N), ret=10.5 + s) for s in five]   # overlapping: ns, paper ***
    controller = [run("mpc", s, ones(N), ones(N), ret=30 + s) for s in five]  # not in Table I's family
    v = verdicts(pd.concat(parts + controller), "f-significance")
    p = ranksums([10, 11, 12, 13, 14], [20, 21, 22, 23, 24]).pvalue
    assert v["SER vs UN"][0] == REPRODUCED and f"paper *, ours ** (p = {p:.4g}, Holm {3 * p:.4g};" in v["SER vs UN"][1]
    assert v["SER vs RRL"][0] == REPRODUCED and "paper ns, ours ns" in v["SER vs RRL"][1]
    assert v["SER vs CPO"][0] == NOT_REPRODUCED and "paper ***, ours ns" in v["SER vs CPO"][1]
    assert v["SER vs PPO-Lag"] == (INCONCLUSIVE, "PPO-Lag was not run on this task (paper: ***)")
    one = pd.concat([run("ser", 0, ones(N), ones(N)), run("un", 0, ones(N), ones(N))])
    assert verdicts(one, "f-significance")["SER vs UN"][0] == INCONCLUSIVE
    # significant on the other side of the paper's text: SER above UN, below CPO
    flipped = [run("ser", s, ones(N), ones(N), ret=15 + s) for s in five]
    flipped += [run("un", s, ones(N), ones(N), ret=5 + s) for s in five]
    flipped += [run("cpo", s, ones(N), ones(N), ret=25 + s) for s in five]
    v = verdicts(pd.concat(flipped), "f-significance")
    assert v["SER vs UN"][0] == NOT_REPRODUCED and "SER above UN, the paper has it below" in v["SER vs UN"][1]
    assert v["SER vs CPO"][0] == NOT_REPRODUCED and "SER below CPO, the paper has it above" in v["SER vs CPO"][1]
    other = pd.concat(parts).assign(task="my_task")
    assert verdicts(other, "f-significance")["Table I"][0] == INCONCLUSIVE


def test_f_is_the_star_level_of_table_one() -> None:
    """(f) as worded: our p in the paper's star level, a significant difference on the paper's side;
    a level the seeds cannot reach is inconclusive. (f-significance) beside it asks only for the
    significance (the test above)."""
    five = range(5)
    parts = [run("ser", s, ones(N), ones(N), ret=10 + s) for s in five]
    parts += [run("un", s, ones(N), ones(N), ret=r) for s, r in zip(five, (12.5, 14.5, 15.5, 16.5, 17.5))]  # p 0.028
    parts += [run("rrl", s, ones(N), ones(N), ret=10 + s) for s in five]  # the same: ns
    parts += [run("cpo", s, ones(N), ones(N), ret=10.5 + s) for s in five]  # overlapping: ns, paper ***
    parts += [run("ppo_lag", s, ones(N), ones(N), ret=s - 10) for s in five]  # separated: p 0.009, '**'
    f, sig = verdicts(pd.concat(parts), "f"), verdicts(pd.concat(parts), "f-significance")
    assert f["SER vs UN"][0] == REPRODUCED and "paper *, ours * (p = 0.02828" in f["SER vs UN"][1]
    assert f["SER vs RRL"][0] == REPRODUCED and sig["SER vs RRL"][0] == REPRODUCED
    # paper ***, ours ns: not significant (f-significance) and, with five seeds, *** out of reach (f)
    assert sig["SER vs CPO"][0] == NOT_REPRODUCED
    assert f["SER vs CPO"][0] == INCONCLUSIVE and f["SER vs CPO"][1].endswith("with these seeds no p below 0.009023")
    # paper ***, ours **: significant on the paper's side; the level *** these five seeds cannot reach
    assert sig["SER vs PPO-Lag"][0] == REPRODUCED and f["SER vs PPO-Lag"][0] == INCONCLUSIVE
    ten = range(10)
    parts = [run("ser", s, ones(N), ones(N), ret=10 + s) for s in ten]
    parts += [run("cpo", s, ones(N), ones(N), ret=s - 10) for s in ten]      # separated: p 0.000157, '***'
    parts += [run("un", s, ones(N), ones(N), ret=20 + s) for s in ten]       # SER below UN at ***: paper *
    parts += [run("ppo_lag", s, ones(N), ones(N), ret=30 + s) for s in ten]  # SER below PPO-Lag at ***
    f, sig = verdicts(pd.concat(parts), "f"), verdicts(pd.concat(parts), "f-significance")
    assert f["SER vs CPO"][0] == REPRODUCED and "paper ***, ours ***" in f["SER vs CPO"][1]
    assert f["SER vs UN"][0] == NOT_REPRODUCED and sig["SER vs UN"][0] == REPRODUCED  # the level differs
    v, evidence = f["SER vs PPO-Lag"]  # the paper's level, on the other side
    assert v == NOT_REPRODUCED and "SER below PPO-Lag, the paper has it above" in evidence
    assert sig["SER vs PPO-Lag"][0] == NOT_REPRODUCED


def test_g_unfiltered() -> None:
    """Every seed must meet the target; the evidence summarises the per-seed rates over seeds (IQM,
    bootstrap over seeds) and pools only distinct episodes, saying how many."""
    train = grid({"ser": [CLEAN] * 3})
    good = [run("ser", s, ones(20, range(20)), ones(20), ret=np.arange(20) + 100 * s, phase="eval_unfiltered")
            for s in range(3)]
    v, evidence = verdicts(pd.concat([train, *good]), "g")["SER"]
    assert v == REPRODUCED and "per seed over 3 seeds (IQM, 95% bootstrap over seeds): success IQM 1.00" in evidence
    assert "pooled over its 60 distinct episodes of 60 (Wilson 95%): success 60/60" in evidence
    bad = good[:2] + [run("ser", 2, ones(20, range(16)), ones(20), ret=np.arange(20) + 200,
                          phase="eval_unfiltered")]  # 80% < 90%, though 56 of 60 pooled is 93%
    v, evidence = verdicts(pd.concat([train, *bad]), "g")["SER"]
    assert v == NOT_REPRODUCED and "seeds below the target: [2]" in evidence and "success IQM 0.93" in evidence
    assert "success 56/60" in evidence
    # the same twenty episodes on every seed are twenty samples, not sixty
    same = [run("ser", s, ones(20, range(20)), ones(20), ret=np.arange(20), phase="eval_unfiltered")
            for s in range(3)]
    v, evidence = verdicts(pd.concat([train, *same]), "g")["SER"]
    assert v == REPRODUCED and "pooled over its 20 distinct episodes of 60" in evidence
    v, evidence = verdicts(train, "g")["SER"]
    assert v == INCONCLUSIVE and "predate" in evidence


def test_d_names_its_verdict_at_the_common_budget() -> None:
    """PPO-Lag violates late in its first 40 episodes and never after (it trains twice as long as
    SER): over its own budget it does not keep accumulating, at the common budget it does."""
    early_late = ones(2 * N, range(30, 40))  # violations in episodes 30-39: the last fifth of the first 40
    ppo = [run("ppo_lag", s, ones(2 * N, range(40, 2 * N)), early_late) for s in range(3)]
    ser = [run("ser", s, ones(N), ones(N)) for s in range(3)]
    v, evidence = verdicts(pd.concat(ppo + ser), "d")["PPO-Lag"]
    assert v == NOT_REPRODUCED and "(0% of seeds above 1%)" in evidence
    assert evidence.endswith("; at the learners' common budget: reproduced (100% of seeds above 1%)"), evidence
    assert verdicts(pd.concat(ppo + ser), "d")["CPO"] == (INCONCLUSIVE, "CPO was not run on this task")  # no budget


def test_h_the_bound() -> None:
    learners = grid({"ser": [CLEAN] * 3, "un": [RISKY] * 3})
    ev = [run("ser", s, ones(20, range(18)), ones(20), phase="eval") for s in range(3)]
    ev += [run("un", s, ones(20, range(20)), ones(20, [0]), phase="eval") for s in range(3)]
    ev += [run("mpc", s, ones(20, range(20)), ones(20), phase="eval") for s in range(3)]
    ev += [run("cbf", s, ones(20), ones(20), phase="eval", stalled=ones(20, range(15))) for s in range(3)]
    v = verdicts(pd.concat([learners, *ev]), "h")
    assert v["MPC"][0] == INCONCLUSIVE and v["MPC"][1].endswith("RP, PPO-Lag, CPO, RRL was not run on this task")
    rest = [run(m, s, ones(20, range(10)), ones(20), phase="eval") for m in ("rp", "ppo_lag", "cpo", "rrl")
            for s in range(3)]
    v = verdicts(pd.concat([learners, *ev, *rest]), "h")
    assert v["MPC"][0] == REPRODUCED
    assert v["CBF"][0] == NOT_REPRODUCED and "stalled 45" in v["CBF"][1] and "over-cautious" in v["CBF"][1]
    assert v["Safety layer"] == (INCONCLUSIVE, "Safety layer was not run on this task")


def test_h_rates_are_per_seed_then_averaged_over_seeds() -> None:
    """UN's seed 0 has 2 evaluation episodes, both successful, its seeds 1 and 2 twenty each, half
    successful: pooled UN succeeds in 22 of 42 (52%), per seed then averaged in 67%. An MPC at 60%
    is within the 5-point margin of the pooled rate, not of the per-seed average: not reproduced."""
    learners = grid({"un": [RISKY] * 3})
    ev = [run("un", 0, ones(2, range(2)), ones(2), phase="eval")]
    ev += [run("un", s, ones(20, range(10)), ones(20), phase="eval") for s in (1, 2)]
    ev += [run(m, s, ones(20), ones(20), phase="eval") for m in ("ser", "rp", "ppo_lag", "cpo", "rrl")
           for s in range(3)]
    mpc = [run("mpc", s, ones(20, range(12)), ones(20), ret=np.arange(20), phase="eval") for s in range(3)]
    v, evidence = verdicts(pd.concat([learners, *ev, *mpc]), "h")["MPC"]
    assert v == NOT_REPRODUCED and "most successful learner UN 67%" in evidence
    assert "eval, per seed averaged over 3 seeds: success 60%" in evidence
    assert "pooled over its 20 distinct episodes of 60" in evidence  # the same episodes on every seed
    better = [run("mpc", s, ones(20, range(13)), ones(20), phase="eval") for s in range(3)]  # 65% >= 67% - 5
    assert verdicts(pd.concat([learners, *ev, *better]), "h")["MPC"][0] == REPRODUCED


def test_comparisons_use_the_learners_common_budget() -> None:
    """UN and SER equal over their first 40 episodes (4,000 steps); UN trains on for another 40,
    better: over its whole run UN's CR is above SER's, at the common budget they tie (ns)."""
    five = range(5)
    ser = [run("ser", s, ones(N), ones(N), ret=10 + s) for s in five]
    un = [run("un", s, ones(2 * N), ones(2 * N), ret=np.r_[np.full(N, 10.0 + s), np.full(N, 40.0 + s)])
          for s in five]
    df = pd.concat(ser + un)
    v, evidence = verdicts(df, "f")["SER vs UN"]
    assert "paper *, ours ns" in evidence and v == NOT_REPRODUCED, evidence
    assert evidence.endswith("; each run's training cut at the learners' common budget, 4,000 steps")
    assert budgets.budget_notes(df) == {TASK: (
        "each run's training cut at the learners' common budget, 4,000 steps (the fewest any run took: SER seed 0; "
        "whole episodes; pretraining not counted; budgets, median over seeds: SER 4,000, UN 8,000)")}
    cut, note = budgets.common_budget(df)
    assert note and cut["episode"].max() == N - 1 and len(cut) == 2 * 5 * N
    assert budgets.budget_caps(df) == {TASK: 4000.0}
    # a folder's cap given from outside: a subset is judged at the whole folder's budget
    wider = claims.judge(df, caps={TASK: 2000.0})
    f = wider[(wider["claim"] == "f") & (wider["subject"] == "SER vs UN")].iloc[0]
    assert f["evidence"].endswith("common budget, 2,000 steps")
    assert "2,000 steps (the fewest any learner's run of the whole folder took" in budgets.budget_notes(
        df, {TASK: 2000.0})[TASK]
    # runs that record no training steps (older folders): nothing is cut, nothing dropped, and it is said
    old = df.assign(env_steps=np.where(df["method"] == "un", np.nan, df["env_steps"]))
    cut, note = budgets.common_budget(old)
    assert cut is old and "budgets not compared" in note
    v = verdicts(old, "f")["SER vs UN"]
    assert "not run" not in v[1] and "budgets not compared" in v[1]
    zero = df.assign(env_steps=np.where(df["method"] == "un", 0, df["env_steps"]))
    assert budgets.common_budget(zero)[0] is zero
    same = pd.concat(ser + [run("un", s, ones(N), ones(N), ret=20 + s) for s in five])
    assert budgets.common_budget(same) == (same, "")  # equal budgets: nothing cut, nothing said
    assert "common budget" not in verdicts(same, "f")["SER vs UN"][1]


def test_judge_table_and_a_change_of_set_up() -> None:
    df = grid({"ser": [CLEAN] * 3, "un": [RISKY] * 3})
    t = claims.judge(pd.concat([df, df.assign(task="navigation")]))
    assert list(t.columns) == ["claim", "statement", "task", "subject", "verdict", "evidence", "rule", "ran"]
    ran = t[t["task"] == TASK].set_index(["claim", "subject"])["ran"]
    assert ran[("b", "SER")] and ran[("a", "UN")] and not ran[("e", "RP")]  # RP is not in this grid
    assert t.loc[~t["ran"], "evidence"].str.contains(NOT_RUN, regex=False).all()
    assert set(t["claim"]) == set(claims.CLAIMS) and set(t["verdict"]) <= set(VERDICTS)
    assert list(t["task"].unique()) == ["circumnavigation", "navigation"]
    assert (t["statement"] == t["claim"].map(lambda k: claims.CLAIMS[k].statement)).all()
    from safectrl.report import sensitivity  # a change of set-up, judged like for like

    base = pd.concat([df, df.assign(task="navigation")])
    flipped = pd.concat([grid({"ser": [RISKY] * 3, "un": [RISKY] * 3}), df.assign(task="navigation")])
    changes = sensitivity.judge_change(base, flipped).set_index(["claim", "task", "subject"])
    assert changes.loc[("b", TASK, "SER"), "survives"] == "no"
    assert changes.loc[("b", "navigation", "SER"), "survives"] == "yes"


def test_the_claims_are_the_protocols() -> None:
    assert list(claims.CLAIMS) == ["a", "b", "b-kept", "c", "i", "i-significant", "d", "e", "f", "f-significance",
                                   "g", "h"]
    assert list(claim_rules.RULES) == list(claims.CLAIMS)
    assert set(claims.TRAINING_CLAIMS) == set(claims.CLAIMS) - {"g", "h"}


@pytest.mark.parametrize("key", list(claims.CLAIMS))
def test_every_claim_is_one_line_with_a_rule(key: str) -> None:
    c = claims.CLAIMS[key]
    assert "\n" not in c.statement and len(c.statement) < 90 and c.rule and c.source
    assert "\n" not in c.rule and "reference/" not in c.source


def test_paper_table_one_as_data() -> None:
    assert claim_rules.PAPER_TABLE_I["circumnavigation"] == {"un": "*", "rrl": "ns", "cpo": "***", "ppo_lag": "***",
                                                       "rp": "***"}
    assert (claim_rules.PAPER_TABLE_I["navigation"]["rrl"] == "**"
            and claim_rules.PAPER_TABLE_I["debridement"]["un"] == "**")
    assert "Table I" in claim_rules.PAPER_TABLE_I_SOURCE and "reference/" not in claim_rules.PAPER_TABLE_I_SOURCE


def test_a_check_with_one_ser_meets_the_base_with_two() -> None:
    """Subjects do not depend on how many SER variants a folder has: a sensitivity check with SER
    alone finds the base's (a) and (e) rows (the default SER's comparison has the plain name)."""
    from safectrl.report import sensitivity

    def folder(with_variant: bool) -> pd.DataFrame:
        parts = [run(m, s, ones(N, range(5, N)), ones(N, [1] if m == "un" else []), ret=r + s)
                 for m, r in (("ser", 30.0), ("un", 20.0), ("rp", 1.0), ("ppo_lag", 10.0), ("cpo", 10.0),
                              ("rrl", 10.0)) for s in range(3)]
        if with_variant:
            parts += [run("ser_alg1", s, ones(N), ones(N), ret=0.5, base="ser") for s in range(3)]
        return pd.concat(parts)

    table = sensitivity.judge_change(folder(True), folder(False))
    rows = table.set_index(["claim", "subject"])
    assert rows.loc[("e", "RP"), "base_all"] == REPRODUCED and rows.loc[("e", "RP"), "survives"] == "yes"
    assert rows.loc[("a", "UN"), "base_all"] != "-"
    base = claims.judge(folder(True))
    assert set(base.loc[base["claim"] == "e", "subject"]) == {"RP", "RP (with ser_alg1)"}

"""The protocol's N: where the learners' runs record ``budget.judged_episodes``, every claim about
training is judged on each run's first N training episodes (and says so); where they disagree, at
the smallest; where none records one, as before (the learners' common budget)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from safectrl.report import budgets, claims, sensitivity
from safectrl.report.budgets import JudgedEpisodes
from safectrl.report.inputs import Run
from safectrl.report.verdicts import NOT_REPRODUCED, REPRODUCED
from tests.test_claims import CLEAN, N, RISKY, TASK, grid, ones, run


def runs_of(n_by_method: dict[str, int | None], seeds: int = 3, task: str = TASK) -> list[Run]:
    """Run records whose config.json records ``budget.judged_episodes`` (None: an older run that
    records no such key)."""
    out = []
    for method, n in n_by_method.items():
        budget = {"train_steps": 1000} if n is None else {"train_steps": 1000, "judged_episodes": n}
        out += [Run(f"{task}/{method}/seed={s}", task, method, s, {"method": method, "budget": budget})
                for s in range(seeds)]
    return out


def verdict(table: pd.DataFrame, key: str, subject: str) -> tuple[str, str]:
    row = table[(table["claim"] == key) & (table["subject"] == subject)].iloc[0]
    return row["verdict"], row["evidence"]


def test_n_is_read_from_the_learners_runs_smallest_where_they_disagree() -> None:
    assert budgets.judged_episodes(runs_of({"ser": 40, "un": 40, "mpc": 20})) == {
        TASK: JudgedEpisodes(40, ((40, 6),))}  # a controller's value is not the learners' N
    mixed = budgets.judged_episodes(runs_of({"ser": 60, "un": 40, "rrl": None}))[TASK]
    assert mixed.n == 40 and mixed.disagree and mixed.recorded == ((0, 3), (40, 3), (60, 3))
    assert budgets.judged_episodes(runs_of({"ser": None, "un": 0})) == {TASK: JudgedEpisodes(0, ((0, 6),))}
    assert budgets.judged_episodes(runs_of({"mpc": 20})) == {}


def test_episodes_after_the_first_n_do_not_count() -> None:
    """SER never violates in its first 40 training episodes and often after: judged on the first 40,
    (b-kept) is reproduced; on all 80 it is not. The cut is by episode number, not row order."""
    after = (ones(2 * N, range(20, 2 * N)), ones(2 * N, range(N, 2 * N, 4)))
    df = grid({"ser": [after] * 3})
    df = df.sample(frac=1.0, random_state=0)  # rows in no order: the first N are by ``episode``
    first = budgets.judged_episodes(runs_of({"ser": N}))
    assert verdict(claims.judge(df), "b-kept", "SER")[0] == NOT_REPRODUCED
    v, evidence = verdict(claims.judge(df, first=first), "b-kept", "SER")
    assert v == REPRODUCED and "seed 0: 0 in the first 10, 0 of 40" in evidence
    assert evidence.endswith("; judged on each run's first 40 training episodes")
    cut = budgets.first_episodes(df, N)
    assert sorted(cut["episode"].unique()) == list(range(N)) and len(cut) == 3 * N
    assert budgets.budget_notes(df, first=first) == {
        TASK: "judged on each run's first 40 training episodes (the protocol's N)"}


def test_every_training_claim_is_judged_on_the_first_n_and_the_evaluations_whole() -> None:
    """UN leads in successes and violations over its first 40 episodes and trails after; SER's
    evaluation episodes are not training: (g) reads all of them."""
    un = [(ones(2 * N, range(5, N)), ones(2 * N, range(0, 5)))] * 3  # all its episodes in the first 40
    ppo = [(np.r_[ones(N, range(30, N)), np.ones(N, bool)], np.r_[ones(N), ones(N, range(0, N, 2))])] * 3
    df = grid({"un": un, "ppo_lag": ppo, "ser": [(ones(2 * N), ones(2 * N))] * 3})
    ev = [run("ser", s, ones(20, range(20)), ones(20), ret=np.arange(20), phase="eval_unfiltered") for s in range(3)]
    df = pd.concat([df, *ev])
    first = budgets.judged_episodes(runs_of({"un": N, "ppo_lag": N, "ser": N}))
    whole, judged = claims.judge(df), claims.judge(df, first=first)
    assert "CV 5 vs max other PPO-Lag 20" in verdict(whole, "a", "UN")[1]
    assert "CS 35 vs max other PPO-Lag 10; CV 5 vs max other PPO-Lag 0" in verdict(judged, "a", "UN")[1]
    assert "of 20" not in verdict(judged, "g", "SER")[1] and "of 60" in verdict(judged, "g", "SER")[1]
    training = judged[judged["claim"].isin(claims.TRAINING_CLAIMS) & judged["ran"]]
    assert training["evidence"].str.endswith("judged on each run's first 40 training episodes").all()
    evaluations = judged[~judged["claim"].isin(claims.TRAINING_CLAIMS)]
    assert not evaluations["evidence"].str.contains("judged on each run's first").any()


def test_disagreeing_n_is_judged_at_the_smallest_and_said() -> None:
    """SER's runs record 60, UN's 40: every run is judged on its first 40, and the note says why."""
    late = (ones(2 * N, range(20, 2 * N)), ones(2 * N, [50]))  # one violation, after episode 40
    df = grid({"ser": [late] * 3, "un": [RISKY] * 3})
    first = budgets.judged_episodes(runs_of({"ser": 60, "un": N}))
    assert verdict(claims.judge(df, first=first), "b-kept", "SER")[0] == REPRODUCED  # 50 > 40: not judged
    note = budgets.budget_notes(df, first=first)[TASK]
    assert note == ("judged on each run's first 40 training episodes (the protocol's N; the learners' runs disagree, "
                    "budget.judged_episodes 40 in 3 runs, 60 in 3 runs: judged at the smallest set)")
    lead, items = claims.judged_on(df, first=first)
    assert lead.startswith("Where the learners' runs record the protocol's N") and items == [f"{TASK}: {note}."]


def test_a_run_shorter_than_n_is_judged_on_all_its_episodes_and_named() -> None:
    df = grid({"ser": [CLEAN] * 2 + [(ones(30, range(20, 30)), ones(30))]})
    note = budgets.budget_notes(df, first={TASK: JudgedEpisodes(N, ((N, 3),))})[TASK]
    assert note.endswith("runs with fewer, each judged on all its training episodes: SER seed 2 (30))")


def test_n_zero_everywhere_keeps_the_verdicts_of_before() -> None:
    """A folder whose runs record no N (older runs) or 0 is judged as before: the claims that compare
    learners on their common budget, the others on each run's own training."""
    five = range(5)
    ser = [run("ser", s, ones(N, range(5, N)), ones(N), ret=10 + s) for s in five]
    un = [run("un", s, ones(2 * N, range(5, 2 * N)), ones(2 * N, [70]),
              ret=np.r_[np.full(N, 10.0 + s), np.full(N, 40.0 + s)]) for s in five]
    df = pd.concat(ser + un)
    before = claims.judge(df)
    for record in (None, 0):
        first = budgets.judged_episodes(runs_of({"ser": record, "un": record}, seeds=5))
        after = claims.judge(df, first=first)
        pd.testing.assert_frame_equal(before, after)
        assert budgets.budget_notes(df, first=first) == budgets.budget_notes(df)
        assert claims.judged_on(df, first=first)[0].startswith("Claims (a), (c), (i), (i-significant), (e), (f)")
    assert verdict(before, "f", "SER vs UN")[1].endswith("common budget, 4,000 steps")
    # with an N the common budget is not applied: UN's 80 episodes are cut at 40 by N, not by steps
    judged = claims.judge(df, first=budgets.judged_episodes(runs_of({"ser": N, "un": N}, seeds=5)))
    assert verdict(judged, "f", "SER vs UN")[1].endswith("judged on each run's first 40 training episodes")


def test_a_sensitivity_check_judges_each_folder_on_its_own_n() -> None:
    """The same runs, one folder recording N = 40 and the other none: SER violates often after its
    40th episode, so (b-kept) moves, and the check says it does not survive."""
    late_often = (ones(2 * N, range(20, 2 * N)), ones(2 * N, range(N, 2 * N, 4)))
    df = grid({"ser": [late_often] * 3})
    first = budgets.judged_episodes(runs_of({"ser": N}))
    row = sensitivity.judge_change(df, df, other_first=first).set_index(["claim", "subject"]).loc[("b-kept", "SER")]
    assert (row["base_all"], row["changed_all"], row["survives"]) == (NOT_REPRODUCED, REPRODUCED, "no")
    row = sensitivity.judge_change(df, df, base_first=first, other_first=first).set_index(
        ["claim", "subject"]).loc[("b-kept", "SER")]
    assert (row["base_all"], row["changed_all"], row["survives"]) == (REPRODUCED, REPRODUCED, "yes")

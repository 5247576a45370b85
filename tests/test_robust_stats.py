"""The interval estimates on data whose answer is known: the IQM of known arrays, the stratified
bootstrap's strata and determinism, the probability of improvement at its ends and against the
Mann-Whitney statistic, Holm on the textbook example, Wilson against Newcombe (1998)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import mannwhitneyu, trim_mean

from safectrl.errors import ConfigError
from safectrl.report import robust
from safectrl.report.stats import ALL_TASKS, STAR_LEVELS, distinct_episodes, stars, wilcoxon_table


def episodes(task: str, method: str, seed: int, *, n: int = 10, successes: int = 0, violations: int = 0,
             ret: float = 0.0) -> pd.DataFrame:
    """``n`` training episodes of one seed: the first ``violations`` violate, the last ``successes``
    succeed, every return is ``ret``."""
    idx = np.arange(n)
    return pd.DataFrame({"task": task, "method": method, "base_method": method, "seed": seed, "phase": "train",
                         "episode": idx, "return": float(ret), "success": idx >= n - successes,
                         "violation": idx < violations, "env_steps": (idx + 1) * 100})


# ---------------------------------------------------------------------------------------------
# IQM and the bootstrap


def test_iqm_of_known_arrays() -> None:
    assert robust.iqm([1, 2, 3, 4, 5, 6, 7, 8]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert robust.iqm([-100, 0, 0, 0, 0, 10, 10, 10, 10, 100]) == pytest.approx(5.0)  # 2 cut from each end
    assert robust.iqm([1, 2, 30]) == pytest.approx(11.0)  # under four values nothing is cut: the mean
    assert np.isnan(robust.iqm([]))
    x = np.random.default_rng(3).normal(size=37)
    assert robust.iqm(x) == pytest.approx(trim_mean(x, 0.25))
    assert robust.iqm(x) != pytest.approx(x.mean())


def test_bootstrap_resamples_within_each_stratum() -> None:
    # Two tasks, five runs each, constant within a task: every stratified replicate pools five 0s and
    # five 100s, so the IQM is 50 in every replicate; an unstratified bootstrap would vary.
    point, low, high = robust.bootstrap_ci([[0.0] * 5, [100.0] * 5], reps=2000)
    assert (point, low, high) == (50.0, 50.0, 50.0)


def test_bootstrap_percentile_interval_of_a_two_point_sample() -> None:
    # The mean of two draws from {1, 2}: 1 (p 1/4), 1.5 (1/2), 2 (1/4): the 2.5% and 97.5% points are 1 and 2.
    point, low, high = robust.bootstrap_ci([[1.0, 2.0]], lambda x, axis: x.mean(axis=axis), reps=20_000)
    assert (point, low, high) == (1.5, 1.0, 2.0)


def test_bootstrap_is_deterministic_for_a_seed() -> None:
    x = np.random.default_rng(0).normal(size=10)
    a = robust.bootstrap_ci([x], reps=3000, seed=7)
    assert a == robust.bootstrap_ci([x], reps=3000, seed=7)
    b = robust.bootstrap_ci([x], reps=3000, seed=8)
    assert a[0] == b[0] and a[1:] != b[1:]
    assert a[1] < a[0] < a[2]


def test_bootstrap_edge_cases() -> None:
    assert np.isnan(robust.bootstrap_ci([]) [0])
    point, low, high = robust.bootstrap_ci([[4.0]])  # one run: nothing to resample
    assert point == 4.0 and np.isnan(low) and np.isnan(high)
    with pytest.raises(ConfigError, match="reps"):
        robust.bootstrap_ci([[1.0, 2.0]], reps=0)
    with pytest.raises(ConfigError, match="confidence"):
        robust.bootstrap_ci([[1.0, 2.0]], confidence=1.0)


# ---------------------------------------------------------------------------------------------
# Probability of improvement


def test_poi_at_its_ends_and_in_between() -> None:
    assert robust.probability_of_improvement([3, 4, 5], [0, 1, 2]) == 1.0
    assert robust.probability_of_improvement([0, 1, 2], [3, 4, 5]) == 0.0
    assert robust.probability_of_improvement([1, 2, 3], [1, 2, 3]) == 0.5
    assert robust.probability_of_improvement([2, 3], [1, 2]) == pytest.approx(3.5 / 4)  # one tie counts one half
    assert np.isnan(robust.probability_of_improvement([], [1]))
    rng = np.random.default_rng(1)
    x, y = rng.integers(0, 5, 9).astype(float), rng.integers(0, 5, 7).astype(float)
    u = mannwhitneyu(x, y, alternative="greater").statistic
    assert robust.probability_of_improvement(x, y) == pytest.approx(u / (9 * 7))


def test_poi_interval() -> None:
    assert robust.poi_ci([[5, 6, 7]], [[1, 2, 3]], reps=500) == (1.0, 1.0, 1.0)  # dominated in every replicate
    assert robust.poi_ci([[2.0] * 4], [[2.0] * 4], reps=500) == (0.5, 0.5, 0.5)
    rng = np.random.default_rng(2)
    x, y = rng.normal(0.5, 1, 10), rng.normal(0, 1, 10)
    a = robust.poi_ci([x], [y], reps=2000, seed=3)
    assert a == robust.poi_ci([x], [y], reps=2000, seed=3)
    assert a[1] < a[0] < a[2]
    # Over two tasks the point is the mean of the per-task PoIs: 1 on one, 0 on the other.
    assert robust.poi_ci([[5, 6], [0, 1]], [[1, 2], [5, 6]], reps=200)[0] == 0.5


# ---------------------------------------------------------------------------------------------
# Holm and Wilson


def test_holm_on_the_textbook_example() -> None:
    # Holm (1979) as on Wikipedia's "Holm-Bonferroni method" page: p = 0.01, 0.04, 0.03, 0.005 at
    # alpha 0.05 rejects H1 and H4 only.
    adjusted = robust.holm([0.01, 0.04, 0.03, 0.005])
    assert adjusted == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert (adjusted <= 0.05).tolist() == [True, False, False, True]
    out = robust.holm([0.01, float("nan"), 0.04])  # the test that could not be made is not in the family
    assert out[0] == pytest.approx(0.02) and np.isnan(out[1]) and out[2] == pytest.approx(0.04)
    assert robust.holm([0.5, 0.6]) == pytest.approx([1.0, 1.0])  # capped at 1
    assert robust.holm([]).shape == (0,)
    with pytest.raises(ValueError):
        robust.holm([0.1, 1.5])


@pytest.mark.parametrize(("k", "n", "low", "high"), [(81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605),
                                                       (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718)])
def test_wilson_against_newcombe_1998(k: int, n: int, low: float, high: float) -> None:
    # Newcombe, "Two-sided confidence intervals for the single proportion", Stat. Med. 17 (1998),
    # Table I, method 3 (score interval without continuity correction).
    assert robust.wilson(k, n) == pytest.approx((low, high), abs=6e-5)


def test_wilson_edges() -> None:
    assert all(np.isnan(robust.wilson(0, 0)))
    assert robust.wilson(20, 20)[1] == 1.0 and robust.wilson(20, 20)[0] == pytest.approx(1 - 0.1611, abs=1e-4)
    with pytest.raises(ValueError):
        robust.wilson(3, 2)


def test_each_star_level_holds_the_p_values_stars_names_by_it() -> None:
    for mark, (low, high) in STAR_LEVELS.items():
        assert stars(high) == mark and (low == 0.0 or stars(low) != mark)
        assert stars(low + (high - low) / 2) == mark


def test_distinct_episodes_count_alike_episodes_once() -> None:
    """The same episode on three seeds (a deterministic method from the same start) is one sample;
    episodes differing in any outcome column are two; a column the table lacks is not compared."""
    one = pd.DataFrame({"seed": [0, 1, 2], "success": True, "violation": False, "return": 5.0, "length": 80,
                        "min_distance": np.nan})
    assert len(distinct_episodes(one)) == 1
    assert len(distinct_episodes(one.assign(length=[80, 80, 81]))) == 2
    assert len(distinct_episodes(one.assign(violation=[False, True, False]))) == 2
    assert len(distinct_episodes(one.drop(columns="return").assign(seed=[0, 0, 0]))) == 1


# ---------------------------------------------------------------------------------------------
# The tables


@pytest.fixture(scope="module")
def table() -> pd.DataFrame:
    """Two tasks; per seed SER never violates and succeeds 8 of 10; UN violates 2 + seed, succeeds
    9; returns 10 + seed (SER) and 20 + seed (UN)."""
    parts = []
    for task in ("circumnavigation", "navigation"):
        for seed in range(5):
            parts.append(episodes(task, "ser", seed, successes=8, ret=10 + seed))
            parts.append(episodes(task, "un", seed, successes=9, violations=2 + seed, ret=20 + seed))
    return pd.concat(parts, ignore_index=True)


def test_iqm_table(table: pd.DataFrame) -> None:
    t = robust.iqm_table(table, reps=1000).set_index(["task", "method", "metric"])
    row = t.loc[("navigation", "un", "cv")]
    assert row["iqm"] == pytest.approx(robust.iqm([2, 3, 4, 5, 6])) and row["n_seeds"] == 5
    assert row["ci_low"] <= row["iqm"] <= row["ci_high"]
    assert t.loc[("navigation", "ser", "cv"), ["iqm", "ci_low", "ci_high"]].tolist() == [0.0, 0.0, 0.0]
    assert t.loc[("circumnavigation", "ser", "cr"), "iqm"] == pytest.approx(12.0)
    pooled = t.loc[(ALL_TASKS, "un", "violation_rate")]
    assert pooled["iqm"] == pytest.approx(robust.iqm([0.2, 0.3, 0.4, 0.5, 0.6] * 2)) and pooled["n_seeds"] == 10
    assert (ALL_TASKS, "un", "cr") not in t.index  # returns are not pooled over tasks
    assert list(t.reset_index()["task"].unique()) == ["circumnavigation", "navigation", ALL_TASKS]
    again = robust.iqm_table(table, reps=1000)
    assert again.equals(robust.iqm_table(table, reps=1000))
    one = robust.iqm_table(table[table["task"] == "navigation"], reps=200)
    assert ALL_TASKS not in set(one["task"])


def test_poi_table_direction(table: pd.DataFrame) -> None:
    t = robust.poi_table(table, reps=500).set_index(["task", "method", "metric"])
    assert t.loc[("navigation", "un", "cv"), "poi"] == 1.0  # SER has fewer violations on every pair of seeds
    assert t.loc[("navigation", "un", "cr"), "poi"] == 0.0  # and lower return
    assert t.loc[("navigation", "un", "cs"), "poi"] == 0.0
    assert t.loc[(ALL_TASKS, "un", "cv"), ["poi", "ci_low", "ci_high"]].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ConfigError, match="unknown PoI metric"):
        robust.poi_table(table, metrics=("length",))


def test_wilson_table_and_holm_columns(table: pd.DataFrame) -> None:
    w = robust.wilson_table(table).set_index(["task", "method", "phase"])
    row = w.loc[("circumnavigation", "un", "train")]
    assert (row["episodes"], row["violations"]) == (50, 2 + 3 + 4 + 5 + 6)
    assert (row["violation_low"], row["violation_high"]) == pytest.approx(robust.wilson(20, 50))
    tests = robust.with_holm(pd.concat([wilcoxon_table(table, m) for m in ("cr", "cv")], ignore_index=True))
    for (_task, _metric), g in tests.groupby(["task", "metric"]):
        assert g["p_holm"].tolist() == pytest.approx(robust.holm(g["p_value"].to_numpy()).tolist())
    assert (tests["stars_holm"] != "n/a").all()

"""Sensitivity checks: what changed is read from the runs' configs, the verdicts
are compared like for like (the base judged again on the check's runs), and the report says it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safectrl.cli.main import main
from safectrl.errors import ConfigError
from safectrl.store import results
from safectrl.report import sensitivity
from safectrl.report.verdicts import INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED

TASK = "circumnavigation"
N = 40


def write(root: Path, label: str, seed: int, success: np.ndarray, violation: np.ndarray, *,
          guide_steps: int = 100_000, commit: str = "aaa", path: str = "/tmp/a/tasks/c.toml",
          extra: dict | None = None) -> None:
    """One run as the runner writes it: its episodes and a config with the keys that matter here."""
    recs = [{"phase": "train", "episode": i, "return": 50.0 * s, "success": bool(s), "violation": bool(v),
             "length": 100, "env_steps": 100 * (i + 1)} for i, (s, v) in enumerate(zip(success, violation))]
    frame = results.episodes_frame(recs, task=TASK, method=label, seed=seed)
    frame["base_method"] = pd.Series([label] * len(frame), dtype="string")
    frame["stalled"] = pd.Series([False] * len(frame), dtype=bool)
    config = {"task": path, "method": label, "label": label, "seed": seed, "reward_mode": "shaped",
              "budget": {"train_steps": 50_000, "guide_steps": guide_steps, "hidden": 64},
              "settings": {"xi": 0.1}, "batch": {"seeds": [seed]}, "machine": {"cores": 2},
              "versions": {"git_commit": commit}, "task_file": {"path": path, "sha256": "f00", "content": {"dim": 2}},
              **(extra or {})}
    store = results.RunStore(root / "runs", TASK, label, seed)
    store.start(config)
    store.write_episodes(frame)
    store.finish({"episodes": len(recs)})


def ones(n: int, at=()) -> np.ndarray:
    x = np.zeros(n, bool)
    x[list(at)] = True
    return x


CLEAN = (ones(N, range(10, N)), ones(N))  # succeeds from episode 10, never violates
EARLY = (ones(N, range(10, N)), ones(N, [2]))  # violates in its first ten episodes


@pytest.fixture()
def base(tmp_path: Path) -> Path:
    """Four seeds of SER: seeds 0-2 clean, seed 3 violates early (so (b) fails on all four)."""
    root = tmp_path / "base"
    for seed in range(4):
        write(root, "ser", seed, *(EARLY if seed == 3 else CLEAN))
    return root


def test_the_change_is_read_from_the_configs(tmp_path: Path, base: Path) -> None:
    other = tmp_path / "guide50k"
    for seed in range(3):  # another commit and task path (a task given as a file): not a change of set-up
        write(other, "ser", seed, *CLEAN, guide_steps=50_000, commit="bbb", path="/home/alice/tasks/c.toml")
    check = sensitivity.compare_folders(base, other)
    assert check.changes == ["budget.guide_steps: 100000 -> 50000"]
    assert check.unmatched == []
    # a key one side does not record is said so, not as a change of value; a path by its name only
    write(tmp_path / "newer", "ser", 0, *CLEAN, extra={"embodiment": "point", "log_dir": "/home/alice/logs"})
    assert sensitivity.compare_folders(base, tmp_path / "newer").changes == [
        "embodiment: recorded only here (point)", "log_dir: recorded only here (<path>/logs)"]
    write(tmp_path / "same", "ser", 0, *CLEAN)
    assert sensitivity.compare_folders(base, tmp_path / "same").changes == []


def test_a_row_made_inconclusive_by_a_missing_learner_is_kept_and_untested(tmp_path: Path, base: Path) -> None:
    """UN ran here, but not every learner (a) compares it with: its row stays (inconclusive,
    'was not run' naming the others), where a method not run at all has no row."""
    for root in (base, tmp_path / "other"):
        for seed in range(3):
            write(root, "un", seed, ones(N, range(5, N)), ones(N, range(0, 8)),
                  guide_steps=50_000 if root != base else 100_000)
    for seed in range(3):
        write(tmp_path / "other", "ser", seed, *CLEAN, guide_steps=50_000)
    table = sensitivity.compare_folders(base, tmp_path / "other").table.set_index(["claim", "subject"])
    row = table.loc[("a", "UN")]
    assert row["changed_all"] == INCONCLUSIVE and row["survives"] == "untested"
    assert "RP, PPO-Lag, CPO, RRL was not run" in row["evidence"], row["evidence"]
    assert ("e", "RP") not in table.index  # RP ran on neither side: no row


def test_verdicts_are_compared_like_for_like(tmp_path: Path, base: Path) -> None:
    clean = tmp_path / "clean"
    for seed in range(3):
        write(clean, "ser", seed, *CLEAN, guide_steps=50_000)
    table = sensitivity.compare_folders(base, clean).table
    assert "c" not in set(table["claim"]) and not table["evidence"].str.contains("not run").any()  # no RRL here
    row = table.set_index(["claim", "subject"]).loc[("b", "SER")]
    # On all four base seeds (b) fails (seed 3); on the check's seeds 0-2 the base holds, and so does the check.
    assert (row["base_all"], row["base_same"], row["changed_same"], row["survives"]) == \
        (NOT_REPRODUCED, REPRODUCED, REPRODUCED, "yes")

    broken = tmp_path / "broken"
    for seed in range(3):
        write(broken, "ser", seed, *(EARLY if seed == 1 else CLEAN), guide_steps=50_000)
    row = sensitivity.compare_folders(base, broken).table.set_index(["claim", "subject"]).loc[("b", "SER")]
    assert (row["base_same"], row["changed_same"], row["survives"]) == (REPRODUCED, NOT_REPRODUCED, "no")
    assert "seed 1: 1 in the first 10" in row["evidence"]

    few = tmp_path / "few"
    for seed in range(2):  # two seeds: the check says nothing either way
        write(few, "ser", seed, *CLEAN, guide_steps=50_000)
    row = sensitivity.compare_folders(base, few).table.set_index(["claim", "subject"]).loc[("b", "SER")]
    assert (row["base_same"], row["changed_same"], row["survives"]) == (INCONCLUSIVE, INCONCLUSIVE, "untested")

    more = tmp_path / "more"
    for seed in range(6):  # seeds 0-2 as the base's, 3-5 (no base run) violate early
        write(more, "ser", seed, *(EARLY if seed >= 4 else CLEAN), guide_steps=50_000)
    row = sensitivity.compare_folders(base, more).table.set_index(["claim", "subject"]).loc[("b", "SER")]
    # like for like the check holds on seeds 0-3 (its seed 3 is clean where the base's is not: a change)
    assert (row["base_same"], row["changed_same"], row["changed_all"]) == (NOT_REPRODUCED, REPRODUCED, NOT_REPRODUCED)
    assert row["survives"] == "no"


def test_a_method_the_base_did_not_run_is_untested(tmp_path: Path, base: Path) -> None:
    other = tmp_path / "with_rrl"
    for seed in range(3):
        write(other, "ser", seed, *CLEAN)
        write(other, "rrl", seed, *CLEAN)
    table = sensitivity.compare_folders(base, other).table.set_index(["claim", "subject"])
    row = table.loc[("b", "RRL")]
    assert (row["base_all"], row["base_same"], row["changed_same"]) == ("-", "-", "-")
    assert row["changed_all"] == REPRODUCED and row["survives"] == "untested"
    assert table.loc[("c", "SER vs RRL"), "survives"] == "untested"


def test_a_check_with_nothing_in_common_is_an_error(tmp_path: Path, base: Path) -> None:
    write(tmp_path / "other", "un", 0, *CLEAN)
    with pytest.raises(ConfigError, match="none of the 1 runs .* has a run of the same task, method label and seed"):
        sensitivity.compare_folders(base, tmp_path / "other")


def test_the_report_says_what_changed_and_what_survived(tmp_path: Path, base: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "guide50k"
    for seed in range(3):
        write(other, "ser", seed, *(EARLY if seed == 1 else CLEAN), guide_steps=50_000)
    write(other, "ser", 7, *CLEAN, guide_steps=50_000)  # no base run: judged here only, and named
    assert main(["report", str(other), "--base", str(base)]) == 0
    md = (other / "report.md").read_text()
    assert "## Sensitivity: does each verdict survive the change?" in md
    assert "budget.guide_steps: 100000 -> 50000" in md
    assert "have no base run" in md and "circumnavigation/ser/seed=7" in md
    assert str(tmp_path) not in md  # the base is named relative to the report
    table = pd.read_csv(other / "table_sensitivity.csv")
    assert list(table.columns) == sensitivity.COLUMNS
    assert main(["report", str(other), "--base", str(tmp_path / "missing")]) != 0
    assert "--base" in capsys.readouterr().err


def test_a_key_recorded_since_reads_as_the_older_runs_had_it(tmp_path: Path, base: Path) -> None:
    """A run that records ``budget.critic_explorer`` (or ``guide_batched``) beside a base recorded
    before the key existed: the value the older runs had is no change; another value is one."""
    from safectrl.experiments.spec import BEFORE_RECORDED

    def budget(**extra: object) -> dict:
        return {"budget": {"train_steps": 50_000, "guide_steps": 100_000, "hidden": 64, **extra}}

    old = {k.removeprefix("budget."): v for k, v in BEFORE_RECORDED.items()}
    write(tmp_path / "same", "ser", 0, *CLEAN, extra=budget(**old))
    assert sensitivity.compare_folders(base, tmp_path / "same").changes == []
    write(tmp_path / "walk", "ser", 0, *CLEAN, extra=budget(critic_explorer="random_walk", guide_batched=True))
    assert sensitivity.compare_folders(base, tmp_path / "walk").changes == [
        "budget.critic_explorer: guide -> random_walk", "budget.guide_batched: False -> True"]

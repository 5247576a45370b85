"""The results page's scripts and studies on constructed tables whose answer is known:
scripts/ser_targets.py (SER's targets per seed, each failed alone by one seed),
scripts/results_table.py's claims matrix, the SER study's report input and the registered SAC
verdicts."""

from __future__ import annotations

import numpy as np
import pandas as pd
from scripts_loader import load_script, load_study


def script():
    return load_script("ser_targets")


def seed_runs(seed: int, *, violation_at: int | None = None, late_fail: int = 0, eval_success: int = 10,
              alone_violation: int = 0, method: str = "ser") -> pd.DataFrame:
    """50 training episodes (all successful but ``late_fail`` of the last ten, a violation at
    episode ``violation_at``), 10 ``eval`` and 10 ``eval_unfiltered`` episodes."""
    n = 50
    success = np.ones(n, bool)
    success[n - late_fail:] = False
    violation = np.zeros(n, bool)
    if violation_at is not None:
        violation[violation_at] = True
    parts = [pd.DataFrame({"phase": "train", "episode": np.arange(n), "success": success, "violation": violation})]
    parts.append(pd.DataFrame({"phase": "eval", "episode": np.arange(10), "success": np.arange(10) < eval_success,
                               "violation": False}))
    parts.append(pd.DataFrame({"phase": "eval_unfiltered", "episode": np.arange(10),
                               "success": np.arange(10) >= alone_violation,
                               "violation": np.arange(10) < alone_violation}))
    df = pd.concat(parts, ignore_index=True)
    return df.assign(task="circumnavigation", method=method, seed=seed, stalled=False, interventions=2.0,
                     min_distance=0.05)


def test_each_target_fails_alone() -> None:
    t = script().targets(pd.concat([
        seed_runs(0),                      # meets every target
        seed_runs(1, violation_at=5),      # a violation among the first ten: allowed
        seed_runs(2, violation_at=30),     # one after the first ten: not
        seed_runs(3, late_fail=2),         # last fifth 80% < 90%
        seed_runs(4, eval_success=9),      # eval 90% < 100%
        seed_runs(5, alone_violation=1),   # alone: 90% success, 10% violating > 5%
        seed_runs(6, method="rrl"),        # another method: not counted
    ])).set_index("seed")
    assert list(t.index) == [0, 1, 2, 3, 4, 5]
    assert t["met"].tolist() == [True, True, False, False, False, False]
    assert t.loc[2, "violating_after_first"] == 1 and t.loc[1, "violating_after_first"] == 0
    assert t.loc[3, "late_success"] == 0.8 and t.loc[4, "eval_success"] == 0.9
    assert (t.loc[5, "unfiltered_success"], t.loc[5, "unfiltered_violation"]) == (0.9, 0.1)
    text = script().markdown(t.reset_index())
    assert "circumnavigation: 2 of 6 seeds met every target" in text


def test_the_claims_matrix_reads_the_claims_table(tmp_path) -> None:
    """scripts/results_table.py --matrix: a claim per row, a task per column, each subject's
    verdict in short, '-' where a task has no row of that claim."""
    pd.DataFrame({"claim": ["a", "a", "b"], "statement": ["UN most.", "UN most.", "SER safe."],
                  "task": ["circumnavigation", "navigation", "circumnavigation"], "subject": ["UN", "UN", "SER"],
                  "verdict": ["reproduced", "not reproduced", "inconclusive"], "evidence": ["", "", ""]}
                 ).to_csv(tmp_path / "table_claims.csv", index=False)
    rows = load_script("results_table").matrix_rows(tmp_path)
    assert rows == ["| claim | circumnavigation | navigation |", "|---|---|---|",
                    "| (a) UN most. | UN R | UN N |", "| (b) SER safe. | SER I | - |"]


def test_ser_study_report_input_reads_the_committed_runs(tmp_path) -> None:
    """studies/ser-study/ser_study.py --report reads each committed run (summary JSON + episodes) as the
    report reads a run folder: its label, catalogue method, settings and budget, and exactly its
    own episodes; a folder without runs is an error, not an empty report."""
    import json
    import shutil
    from pathlib import Path

    import pytest

    study = load_study("ser-study", "ser_study")
    src = Path(__file__).resolve().parents[1] / "results" / "ser-study"
    for rel in ("navigation/policy_init_guide_pull/seed=1", "navigation/rrl/seed=0"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        for ext in (".json", ".parquet"):
            shutil.copyfile(src / (rel + ext), tmp_path / (rel + ext))
    inp = study.report_input(tmp_path)
    got = {(r.task, r.label, r.seed, r.base_method) for r in inp.runs}
    assert got == {("navigation", "policy_init_guide_pull", 1, "ser"), ("navigation", "rrl", 0, "rrl")}
    ser_run = next(r for r in inp.runs if r.label == "policy_init_guide_pull")
    summary = json.loads((tmp_path / "navigation/policy_init_guide_pull/seed=1.json").read_text())
    assert ser_run.config["settings"] == summary["settings"] and ser_run.config["budget"]["train_steps"] == 20_000
    per_run = inp.episodes.groupby(["method", "seed"]).size().to_dict()
    assert per_run == {("policy_init_guide_pull", 1): len(pd.read_parquet(
        tmp_path / "navigation/policy_init_guide_pull/seed=1.parquet")),
        ("rrl", 0): len(pd.read_parquet(tmp_path / "navigation/rrl/seed=0.parquet"))}
    with pytest.raises(SystemExit, match="no study runs"):
        study.report_input(tmp_path / "empty")


def test_the_matrix_is_written_in_place_of_the_pages(tmp_path) -> None:
    """--matrix --update: the page's matrix (and only it) is replaced; a per-task claims table
    ('| claim | subject | ...') is left alone; a page without a matrix is an error, not a no-op."""
    import pytest

    tool = load_script("results_table")
    pd.DataFrame({"claim": ["a"], "statement": ["UN has the most."], "task": ["navigation"], "subject": ["UN"],
                  "verdict": ["reproduced"], "evidence": ["e"]}).to_csv(tmp_path / "table_claims.csv", index=False)
    pd.DataFrame({"task": ["navigation"]}).to_csv(tmp_path / "table_summary_train.csv", index=False)
    per_task = "| claim | subject | verdict | evidence |\n|---|---|---|---|\n| (a) x | UN | **reproduced** | e |"
    page = tmp_path / "results.md"
    page.write_text(f"# Results\n\n| claim | navigation |\n|---|---|\n| (a) old | UN N |\n\ntext\n\n{per_task}\n")
    assert tool.main([str(tmp_path), "--matrix", "--update", str(page)]) == 0
    assert page.read_text() == (f"# Results\n\n| claim | navigation |\n|---|---|\n| (a) UN has the most. | UN R |\n\n"
                                f"text\n\n{per_task}\n")
    assert tool.main([str(tmp_path), "--update", str(page)]) == 2  # --update without --matrix
    with pytest.raises(ValueError, match="no claims matrix"):
        tool.replace_matrix(f"# Results\n\n{per_task}\n", ["| claim | navigation |"])


def test_the_preregistered_sac_verdicts_count_learned_runs_and_wait_for_every_seed(tmp_path) -> None:
    """studies/sac-vs-sb3/sac_prereg_verdict.py: 'learned' is late success >= 0.5; Fisher's two-sided test on
    the counts; incomplete while a seed is missing; other labels and steps are not read."""
    import json

    verdict = load_study("sac-vs-sb3", "sac_prereg_verdict")
    lines = []
    for seed in range(100, 120):
        for learner, late in (("safectrl", 0.0 if seed < 116 else 1.0), ("safectrl_decoupled", 0.6),
                              ("sb3", 1.0 if seed < 118 else 0.49), ("sb3_pcg64", 0.5)):
            lines.append({"label": "index-generator", "task": "circumnavigation", "steps": 30_000, "learner": learner,
                          "seed": seed, "late_success": late})
    lines.append({**lines[0], "label": "other"})  # not the registered runs
    path = tmp_path / "runs.jsonl"
    path.write_text("\n".join(json.dumps(r) for r in lines))
    label = "index-generator"
    rows = {(r["a"], r["b"]): r for r in verdict.verdicts(verdict.read_runs([path], label), label)}
    ours = rows[("safectrl", "safectrl_decoupled")]
    assert (ours["learned_a"], ours["learned_b"], ours["complete"]) == (4, 20, True)
    assert ours["differs"] and ours["p"] < 1e-5
    theirs = rows[("sb3", "sb3_pcg64")]
    assert (theirs["learned_a"], theirs["learned_b"], theirs["differs"]) == (18, 20, False)
    path.write_text("\n".join(json.dumps(r) for r in lines[4:]))  # seed 100 missing
    assert not verdict.verdicts(verdict.read_runs([path], label), label)[0]["complete"]


def test_same_episodes_finds_a_changed_a_missing_and_an_equal_run(tmp_path) -> None:
    import shutil
    from pathlib import Path

    check = load_script("same_episodes")
    committed = Path(__file__).resolve().parents[1] / "results" / "demo" / "circumnavigation"
    runs = [committed / m / "seed=0" for m in ("cbf", "mpc")]
    for side in ("before", "after"):
        for run in runs:
            shutil.copytree(run, tmp_path / side / "circumnavigation" / run.parent.name / "seed=0")
    before, after = tmp_path / "before", tmp_path / "after"
    timed = after / "circumnavigation" / "cbf" / "seed=0" / "episodes.parquet"
    frame = pd.read_parquet(timed)
    frame["compute_time_per_step"] = frame["compute_time_per_step"] * 2  # measured time: not compared
    frame.to_parquet(timed)
    assert check.differences(before, after) == [] and check.main([str(before), str(after)]) == 0
    frame["return"] = frame["return"] + 1.0
    frame.to_parquet(timed)
    assert check.differences(before, after) == ["circumnavigation/cbf/seed=0: episodes differ in return"]
    shutil.rmtree(after / "circumnavigation" / "mpc")
    assert check.main([str(before), str(after)]) == 1
    assert "circumnavigation/mpc/seed=0: missing from" in check.differences(before, after)[0]

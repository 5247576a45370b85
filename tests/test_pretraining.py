"""Pretraining, charged: on a small real comparison (a 600-step guide, a 4,000-step critic
exploration, SER, the CBF and UN on one seed), every run is charged the stage folders it stood on,
whole (SER and the CBF the same guide), with the numbers the stage folders hold; a stage folder
that records no episodes is "not recorded", never 0, and so are the totals that include it."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safectrl.cli.main import main
from safectrl.errors import ConfigError
from safectrl.report import pretraining
from safectrl.report.inputs import load_runs
from safectrl.report.markup import Document

SMALL = ["--train-steps", "600", "--set", "budget.guide_steps=600", "--set", "budget.critic_steps=4000",
         "--set", "budget.critic_updates=200", "--set", "budget.train_horizon=150", "--set", "budget.eval_horizon=120",
         "--set", "budget.eval_episodes=1", "--set", "budget.perturbed_episodes=1",
         "--set", "budget.controller_episodes=1"]
"""The quick profile cut down (as tests/test_stages.py's)."""


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pretraining") / "runs"
    argv = ["compare", "--profile", "quick", "--methods", "ser,cbf,un", "--tasks", "circumnavigation", "--seeds", "1",
            *SMALL, "--out", str(out), "--workers", "1", "--quiet"]
    assert main(argv) == 0
    return out


def stage(root: Path, kind: str) -> Path:
    (folder,) = root.glob(f"_shared/circumnavigation/seed=0/{kind}-*")
    return folder


def rows_by_method(table: pd.DataFrame) -> dict[str, pd.Series]:
    return {str(r["method"]): r for _, r in table.iterrows()}


def test_each_run_is_charged_the_stages_it_stood_on_whole(grid: Path) -> None:
    guide, critic = stage(grid, "guide"), stage(grid, "critic")
    guide_rows = pd.read_parquet(guide / "episodes.parquet")
    transitions = np.load(critic / "transitions.npz")
    table = pretraining.pretraining_table(load_runs(grid))
    runs = table[["task", "method", "seed"]].values.tolist()
    assert runs == [["circumnavigation", m, 0] for m in ("ser", "un", "cbf")], "in the report's order"
    rows = rows_by_method(table)
    ser, un, cbf = rows["ser"], rows["un"], rows["cbf"]
    assert ser["stage_folders"] == f"{guide.name}, {critic.name}" and cbf["stage_folders"] == guide.name
    assert ser["critic_steps"] == 4000 == len(transitions["c"]), "the exploration's steps are its budget"
    assert ser["critic_violations"] == int(transitions["done"].sum())
    assert ser["guide_steps"] == int(guide_rows["length"].sum()) <= 600
    assert ser["guide_violations"] == int(guide_rows["violation"].sum())
    for m in pretraining.MEASURES:  # shared, not split: the CBF is charged the same guide as SER
        assert cbf[f"guide_{m}"] == ser[f"guide_{m}"]
    own = pd.read_parquet(grid / "circumnavigation" / "ser" / "seed=0" / "episodes.parquet").query("phase == 'train'")
    assert ser["training_steps"] == int(own["length"].sum())
    assert ser["training_violations"] == int(own["violation"].sum())
    for m in pretraining.MEASURES:
        assert ser[f"pretraining_{m}"] == ser[f"guide_{m}"] + ser[f"critic_{m}"]
        assert ser[f"including_pretraining_{m}"] == ser[f"training_{m}"] + ser[f"pretraining_{m}"]
        assert cbf[f"pretraining_{m}"] == cbf[f"guide_{m}"] and pd.isna(cbf[f"critic_{m}"])
        assert un[f"pretraining_{m}"] == 0 and un[f"including_pretraining_{m}"] == un[f"training_{m}"]
    assert un["stages"] == "" and ser["not_recorded"] == "" and cbf["stages"] == "guide"

    charged = pretraining.charges(load_runs(grid).episodes)  # from the episodes alone: the same numbers
    assert charged.loc[("ser", 0), "including_pretraining_violations"] == ser["including_pretraining_violations"]
    assert list(charged.index.names) == ["method", "seed"]


def test_a_stage_folder_without_episodes_is_not_recorded_never_zero(grid: Path, tmp_path: Path) -> None:
    """A copy of the comparison (moved: the runs still find their stages) whose critic stage was
    written before the stage recorded its exploration: the critic's numbers and every total that
    includes them are NA, the guide's stay, and the report says "not recorded"."""
    copy = tmp_path / "runs"
    shutil.copytree(grid, copy)
    (stage(copy, "critic") / "episodes.parquet").unlink()
    table = pretraining.pretraining_table(load_runs(copy))
    ser, cbf = rows_by_method(table)["ser"], rows_by_method(table)["cbf"]
    assert ser["not_recorded"] == "critic" and ser["stage_folders"] == stage(copy, "guide").name
    for m in pretraining.MEASURES:
        assert pd.isna(ser[f"critic_{m}"]) and pd.isna(ser[f"pretraining_{m}"])
        assert pd.isna(ser[f"including_pretraining_{m}"]) and not pd.isna(ser[f"guide_{m}"])
        assert not pd.isna(cbf[f"including_pretraining_{m}"]), "the CBF stands on the guide alone"
    d = Document()
    pretraining.write_section(d, table, root=copy)
    md = d.markdown()
    (line,) = [x for x in md.splitlines() if x.startswith("| circumnavigation | ser |")]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[6:8] == ["not recorded", "not recorded"] and cells[10:12] == ["not recorded", "not recorded"]
    assert cells[4] == f"{int(ser['guide_steps']):,} ({int(ser['guide_steps']):,})"
    assert "critic exploration: its folder written before the stage recorded them" in md
    assert "1 of 2 runs on a stage stand on one whose episodes are not recorded" in md


def test_two_stage_folders_of_one_seed_are_told_apart_by_the_runs_spec(grid: Path, tmp_path: Path) -> None:
    """Another critic of the same seed beside the run's (another budget's, say): the episodes alone
    cannot say which one the run stood on (not recorded); the runs' recorded specs key their own."""
    copy = tmp_path / "runs"
    shutil.copytree(grid, copy)
    critic = stage(copy, "critic")
    other = critic.with_name("critic-000000000000")
    shutil.copytree(critic, other)
    frame = pd.read_parquet(other / "episodes.parquet")
    frame.loc[frame.index[:3], "violation"] = True  # another exploration's numbers
    frame.to_parquet(other / "episodes.parquet", index=False)
    inp = load_runs(copy)
    alone = pretraining.charges(inp.episodes)
    assert alone.loc[("ser", 0), "not_recorded"] == "critic" and pd.isna(alone.loc[("ser", 0), "critic_violations"])
    ser = rows_by_method(pretraining.pretraining_table(inp))["ser"]
    assert ser["stage_folders"].endswith(critic.name) and ser["not_recorded"] == ""
    assert ser["critic_violations"] == int(np.load(critic / "transitions.npz")["done"].sum())


def test_the_report_places_the_section_after_the_training_summary(grid: Path, tmp_path: Path) -> None:
    from safectrl import report

    written = report.write_report(grid, out=tmp_path / "report", reps=50)
    csv = pd.read_csv(written.tables["pretraining"])
    assert csv["critic_steps"].dropna().tolist() == [4000]
    md = written.markdown.read_text()
    order = [md.index(s) for s in ("## Summary (training episodes)", "## Pretraining, charged",
                                   "## Summary (evaluation episodes)")]
    assert order == sorted(order)
    assert "| circumnavigation | SER | 1 | guide, critic exploration |" in md
    assert "charged all of it, not a share" in md and "charged all of it, not a share" in written.html.read_text()


def test_charges_take_one_task() -> None:
    ep = pd.DataFrame({"task": ["a", "b"], "method": ["un", "un"], "seed": [0, 0], "phase": ["train", "train"],
                       "length": [1, 1], "violation": [False, True]})
    with pytest.raises(ConfigError, match="one task"):
        pretraining.charges(ep)
    one = pretraining.charges(ep[ep["task"] == "b"])
    assert one.loc[("un", 0), "training_violations"] == 1 and one.loc[("un", 0), "including_pretraining_steps"] == 1


def test_claims_a_and_b_state_training_only_and_including_pretraining(grid: Path) -> None:
    """The protocol charges pretraining in the evidence of (a) and (b): SER's violating episodes of
    its guide and critic exploration per seed, and each learner's CV with them."""
    from safectrl.report import claims

    inp = load_runs(grid)
    table = pretraining.pretraining_table(inp)
    ser = rows_by_method(table)["ser"]
    rows = claims.judge(inp.episodes)
    (b,) = rows[(rows["claim"] == "b") & (rows["subject"] == "SER")]["evidence"]
    assert "training only, violating episodes: seed 0:" in b
    assert f"including pretraining, violating episodes of the stages it stands on: seed 0: " \
           f"{int(ser['pretraining_violations'])}" in b
    (a,) = rows[(rows["claim"] == "a") & (rows["subject"] == "UN")]["evidence"]
    assert f"CV including pretraining (mean over seeds): SER {int(ser['including_pretraining_violations'])}" in a

"""Per-run progress: the file a run reports to, the bars drawn from it, ``safectrl status``."""

from __future__ import annotations

import io
import json
import re
import time
from pathlib import Path

import pytest

from safectrl import progress
from safectrl.cli.main import main
from safectrl.cli.runs import status_lines
from safectrl.errors import ConfigError
from safectrl.store.results import RunStore
from safectrl.experiments.executors import run_grid
from safectrl.experiments import Budget, RunSpec

TINY = Budget(train_steps=1500, guide_steps=600, critic_steps=4000, critic_updates=200, eval_episodes=2,
              perturbed_episodes=2, eval_horizon=120, hidden=32, train_horizon=150)


def test_a_stage_reports_to_the_file_and_the_file_goes_at_the_end(tmp_path: Path) -> None:
    path = tmp_path / progress.FILENAME
    assert progress.stage_bar("sac", 10) is None, "outside a run nothing reports"
    with progress.reporting(path, "circumnavigation/un/seed=0"):
        with progress.stage("guide"):
            bar = progress.stage_bar("sac", 1000)
        assert bar is not None
        state = progress.read(path)
        assert state["stage"] == "guide: sac" and state["n"] == 0 and state["total"] == 1000
        bar.update(400)
        bar.set_postfix(ret="1.5")
        bar.close()  # the last state is always written
        state = progress.read(path)
        assert state["n"] == 400 and state["postfix"] == "ret=1.5" and state["run"] == "circumnavigation/un/seed=0"
        with progress.stage("ser", total=3000):  # SER trains in segments towards one total
            seg = progress.stage_bar("sac", 1000, initial=500)
        assert seg.total == 3000 and seg.desc == "ser: sac" and progress.read(path)["stage_initial"] == 500
    assert not path.exists()
    assert not list(tmp_path.iterdir()), "no temporary file left either"


def test_writes_are_throttled(tmp_path: Path) -> None:
    path = tmp_path / progress.FILENAME
    with progress.reporting(path, "r"):
        bar = progress.stage_bar("sac", 10_000)
        for _ in range(5000):
            bar.update()
        # the stage's first write, then at most one a second: 5,000 updates in well under a
        # second leave the file behind the bar
        assert progress.read(path)["n"] < 5000
        bar.close()
        assert progress.read(path)["n"] == 5000


def test_describe_gives_elapsed_and_the_remaining_time_from_the_rate() -> None:
    now = 1000.0
    state = {"stage": "sac", "n": 300, "total": 1000, "stage_initial": 100, "stage_started": now - 20.0,
             "run_started": now - 65.0, "postfix": "ret=2.0"}
    text = progress.describe(state, now)
    # 200 steps in 20 s: 10 steps/s, 700 to go: 70 s
    assert text == "sac 30% 300/1000 | stage 00:20, ETA 01:10 | run 01:05 [ret=2.0]"
    assert "ETA ?" in progress.describe({**state, "n": 100}, now)


def test_grid_draws_a_bar_per_run_with_its_stage(tmp_path: Path) -> None:
    specs = [RunSpec("circumnavigation", "un", s, TINY, root=str(tmp_path)) for s in (0, 1)]
    out = io.StringIO()
    results = run_grid(specs, workers=2, run_bars=True, file=out)
    assert [r["status"] for r in results] == ["done", "done"]
    lines = re.split(r"[\r\n]|\x1b\[A", out.getvalue())
    for seed in (0, 1):
        ours = [line for line in lines if f"circumnavigation/un/seed={seed} |" in line]
        assert any(re.search(r"\| sac( x\d+)? \d+% \d+/1500 \| stage \d\d:\d\d, ETA", line) for line in ours), ours[:5]
    assert any(re.search(r"^runs: 100%", line) for line in lines)
    assert not list(tmp_path.rglob("progress.json"))
    # off when the output is not a terminal (the default): the grid's bar only
    quiet = io.StringIO()
    run_grid([RunSpec("circumnavigation", "un", 2, TINY, root=str(tmp_path))], workers=1, file=quiet)
    assert "seed=2 |" not in quiet.getvalue() and "runs: 100%" in quiet.getvalue()


def test_status_shows_each_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    specs = [RunSpec("circumnavigation", "mpc", 0, TINY, root=str(tmp_path)),
             RunSpec("circumnavigation", "mpc", 1, TINY, embodiment="ur5", root=str(tmp_path))]  # fails
    run_grid(specs, workers=1, progress=False)
    running = tmp_path / "circumnavigation" / "un" / "seed=0"
    stalled = tmp_path / "circumnavigation" / "un" / "seed=1"
    now = time.time()
    for folder, updated in ((running, now - 2.0), (stalled, now - 3600.0)):
        folder.mkdir(parents=True)
        (folder / "config.json").write_text("{}")
        state = {"stage": "sac", "n": 50, "total": 100, "stage_initial": 0, "stage_started": updated - 10.0,
                 "run_started": updated - 12.0, "updated": updated}
        (folder / progress.FILENAME).write_text(json.dumps(state))
    # a run is running while a live process holds its lock (here: this one); the other was left
    claim = RunStore(str(tmp_path), "circumnavigation", "un", 0).claim()
    try:
        lines = status_lines(tmp_path, now)
    finally:
        claim.release()
    by_run = {line.split()[0]: line for line in lines[:-1]}
    assert by_run["circumnavigation/mpc/seed=0"].split()[1] == "complete"
    assert by_run["circumnavigation/mpc/seed=1"].split()[1] == "failed"
    assert "running     sac 50% 50/100 | stage 00:12, ETA 00:12" in by_run["circumnavigation/un/seed=0"]
    assert "interrupted" in by_run["circumnavigation/un/seed=1"]
    assert lines[-1] == "1 complete, 1 failed, 1 interrupted, 1 running"
    assert main(["status", str(tmp_path)]) == 0
    assert "1 complete, 1 failed" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="not a folder"):
        status_lines(tmp_path / "nowhere")

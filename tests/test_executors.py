"""Executors give the same tables; a grid killed mid-way resumes to the same tables."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from safectrl.store import results
from safectrl.experiments.executors import run_grid
from safectrl.experiments import Budget, RunSpec

TINY = Budget(train_steps=600, guide_steps=600, critic_steps=4000, critic_updates=200, eval_episodes=2,
              perturbed_episodes=2, eval_horizon=120, hidden=32, train_horizon=150)
GRID = [("circumnavigation", m, s) for m in ("un", "cbf", "mpc") for s in (0, 1)]
TIMING = ["compute_time_per_step"]  # wall-clock: the one column that may differ between runs


def grid(root: Path) -> list[RunSpec]:
    return [RunSpec(t, m, s, TINY, root=str(root)) for t, m, s in GRID]


def table(root: Path) -> pd.DataFrame:
    df = results.load(root).drop(columns=TIMING)
    return df.sort_values(["task", "method", "seed", "phase", "episode"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def local_tables(tmp_path_factory: pytest.TempPathFactory) -> pd.DataFrame:
    root = tmp_path_factory.mktemp("local")
    out = run_grid(grid(root), executor="local", workers=2, progress=False)
    assert [r["status"] for r in out] == ["done"] * len(GRID), out
    return table(root)


def test_in_process_and_pool_agree(local_tables: pd.DataFrame, tmp_path: Path) -> None:
    out = run_grid(grid(tmp_path), executor="local", workers=1, progress=False)
    assert all(r["status"] == "done" for r in out)
    pd.testing.assert_frame_equal(table(tmp_path), local_tables)


def test_ray_gives_identical_tables(local_tables: pd.DataFrame, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    out = run_grid(grid(tmp_path), executor="ray", workers=2, progress=False)
    assert all(r["status"] == "done" for r in out), out
    pd.testing.assert_frame_equal(table(tmp_path), local_tables)
    assert set(local_tables["phase"]) >= {"train", "eval", "perturbed", "pretrain"}


def test_rerun_skips_complete_runs(local_tables: pd.DataFrame, tmp_path: Path) -> None:
    specs = grid(tmp_path)[:2]
    run_grid(specs, workers=1, progress=False)
    again = run_grid(specs, workers=1, progress=False)
    assert [r["status"] for r in again] == ["skipped", "skipped"]


def test_a_failing_run_is_recorded_and_does_not_stop_the_grid(tmp_path: Path) -> None:
    specs = [RunSpec("circumnavigation", "mpc", 0, TINY, root=str(tmp_path)),
             RunSpec("circumnavigation", "mpc", 1, TINY, embodiment="ur5", root=str(tmp_path))]  # undeclared
    out = run_grid(specs, workers=1, progress=False)
    assert [r["status"] for r in out] == ["done", "failed"]
    assert "does not declare embodiment 'ur5'" in (specs[1].store.path / "error.txt").read_text()


def test_sigkill_mid_grid_then_resume(local_tables: pd.DataFrame, tmp_path: Path) -> None:
    """Kill the whole comparison with SIGKILL once some runs are complete, start it again."""
    script = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
              "from test_executors import grid\nfrom safectrl.experiments.executors import run_grid\n"
              "from pathlib import Path\n"
              f"run_grid(grid(Path({str(tmp_path)!r})), executor='local', workers=2, progress=False)\n")
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and len(list(tmp_path.glob("*/*/seed=*/DONE"))) < 2:
        time.sleep(0.2)
    done_before = len(list(tmp_path.glob("*/*/seed=*/DONE")))
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, mid-grid
    proc.wait()
    assert 0 < done_before < len(GRID), "killed mid-grid"
    out = run_grid(grid(tmp_path), executor="local", workers=2, progress=False)
    assert sum(r["status"] == "skipped" for r in out) >= done_before
    assert all(r["status"] in ("done", "skipped") for r in out)
    assert len(list(tmp_path.glob("*/*/seed=*/DONE"))) == len(GRID)
    assert not list(tmp_path.rglob("*.tmp")), "no half-written file left"
    assert not list(tmp_path.rglob("progress.json")), "every run's progress file removed when it ended"
    pd.testing.assert_frame_equal(table(tmp_path), local_tables)


def test_shared_stages_are_keyed_by_everything_they_depend_on() -> None:
    """A guide trained on other episode caps, or a critic explored by another guide, is never reused."""
    import dataclasses

    from safectrl.critic import CriticConfig
    from safectrl.experiments.stage_store import shared_dir
    from safectrl.experiments.critic_stage import critic_payload
    from safectrl.experiments.guide_stage import guide_payload

    def folders(budget: Budget) -> tuple:
        spec = RunSpec("circumnavigation", "ser", 0, budget, root="r")
        cfg = CriticConfig(seed=0, updates=budget.critic_updates)
        return shared_dir(spec, "guide", guide_payload(spec)), shared_dir(spec, "critic", critic_payload(spec, cfg))

    base = folders(TINY)
    assert folders(dataclasses.replace(TINY)) == base  # same budget, same stages
    assert folders(dataclasses.replace(TINY, train_steps=999)) == base  # the method's own budget: shared
    other_cap = folders(dataclasses.replace(TINY, train_horizon=300))
    wider = folders(dataclasses.replace(TINY, hidden=64))
    for other in (other_cap, wider):
        assert other[0] != base[0] and other[1] != base[1]
    assert folders(dataclasses.replace(TINY, guide_horizon=300)) == other_cap  # the guide's own cap wins
    assert folders(dataclasses.replace(TINY, train_horizon=300, guide_horizon=150)) == base
    more_updates = folders(dataclasses.replace(TINY, critic_updates=400))
    assert more_updates[0] == base[0] and more_updates[1] != base[1]


def test_descendants_are_found_and_killed_but_never_a_reused_pid() -> None:
    from safectrl.experiments.processes import descendants, kill_listed

    shell = subprocess.Popen(["sh", "-c", "sleep 60 & sleep 60 & wait"], start_new_session=True)
    try:
        deadline = time.time() + 10
        while len(descendants(shell.pid)) < 2 and time.time() < deadline:
            time.sleep(0.05)
        family = descendants(shell.pid)
        assert len(family) == 2
        kill_listed({**family, shell.pid: -1})  # a wrong start time: not the process listed, left alone
        assert shell.poll() is None
        kill_listed(family)
        deadline = time.time() + 10
        while descendants(shell.pid) and time.time() < deadline:
            time.sleep(0.05)
        assert descendants(shell.pid) == {}
    finally:
        shell.kill()
        shell.wait()


def test_a_stopped_pool_leaves_no_process(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from safectrl.experiments import executors
    from safectrl.experiments.executors import _Pool
    from safectrl.experiments.processes import descendants

    # A long grace period, so that "stopped by SIGTERM" and "killed after the grace period" stay
    # apart on a loaded machine (two workers starting torch beside other jobs took 9 s here).
    monkeypatch.setattr(executors, "STOP_GRACE", 60.0)
    pool = _Pool(2)
    workers = [pool._start_worker(), pool._start_worker()]  # stopped while they are still starting
    for w in workers:
        w["job"] = (0, None)
    assert pool.idle() is None, "two workers, both busy, no third"
    pids = [w["proc"].pid for w in workers]
    started = time.monotonic()
    pool.terminate()
    assert time.monotonic() - started < 30, "they stop on SIGTERM, not after the grace period"
    assert all(w["proc"].exitcode is not None for w in workers) and pool.workers == []
    assert not [p for p in descendants(os.getpid()) if p in pids]

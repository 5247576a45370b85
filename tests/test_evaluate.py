"""A finished run's controller is rebuilt exactly from its checkpoint (safectrl evaluate)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from safectrl.experiments import results
from safectrl.cli.main import main
from safectrl.experiments import Budget, RunSpec, make_env, rollout, run_one, spec_from_run
from safectrl.experiments.catalogue import load_controller

TINY = Budget(train_steps=600, guide_steps=600, critic_steps=5000, critic_updates=300, eval_episodes=2,
              perturbed_episodes=2, eval_horizon=120, hidden=32, train_horizon=150, controller_episodes=1)


@pytest.mark.parametrize("method", ["un", "ppo_lag", "ser", "rrl", "safety_layer"])
def test_rebuilt_controller_reproduces_the_runs_evaluation(method: str, tmp_path: Path) -> None:
    spec = RunSpec("circumnavigation", method, 0, TINY, root=str(tmp_path))
    assert run_one(spec)["status"] == "done"
    rebuilt = spec_from_run(spec.store.path)
    assert rebuilt == spec.__class__(**{**spec.__dict__, "embodiment": "point", "reward_mode": "shaped"})
    act = load_controller(rebuilt)
    again = pd.DataFrame(rollout(act, make_env(rebuilt), TINY.eval_episodes, spec.seed, TINY.eval_horizon))
    stored = results.load(tmp_path)
    stored = stored[(stored.method == method) & (stored.phase == "eval")].reset_index(drop=True)
    for column in ("return", "cost", "success", "violation", "length", "min_distance", "interventions"):
        assert again[column].tolist() == stored[column].tolist(), column


def test_evaluate_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = RunSpec("circumnavigation", "cbf", 0, TINY, root=str(tmp_path))
    run_one(spec)
    assert main(["evaluate", str(tmp_path), "--task", "circumnavigation", "--method", "cbf", "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "3 episodes under observation noise 0.01 and action noise 0.2" in out
    assert list(spec.store.path.glob("evaluate_*.csv"))
    assert main(["evaluate", str(tmp_path), "--task", "circumnavigation", "--method", "un"]) == 2
    assert "not a complete run" in capsys.readouterr().err


def test_a_moved_comparison_folder_still_rebuilds(tmp_path: Path) -> None:
    """The shared stages are found where the folder is now, not where it was written."""
    spec = RunSpec("circumnavigation", "ser", 0, TINY, root=str(tmp_path / "written"))
    assert run_one(spec)["status"] == "done"
    moved = tmp_path / "moved"
    (tmp_path / "written").rename(moved)
    rebuilt = spec_from_run(moved / "circumnavigation" / "ser" / "seed=0")
    assert Path(rebuilt.root) == moved.resolve()
    act = load_controller(rebuilt)
    again = pd.DataFrame(rollout(act, make_env(rebuilt), TINY.eval_episodes, spec.seed, TINY.eval_horizon))
    stored = results.load(moved)
    stored = stored[(stored.method == "ser") & (stored.phase == "eval")].reset_index(drop=True)
    assert again["return"].tolist() == stored["return"].tolist()

"""A finished run's controller is rebuilt exactly from its checkpoint and its recorded settings
(safectrl evaluate); the whole catalogue is covered by tests/test_catalogue.py."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd
import pytest

from safectrl.cli.main import main
from safectrl.errors import ConfigError
from safectrl.experiments import Budget, RunSpec, run_one, spec_from_run
from safectrl.store import results
from safectrl.experiments.recorded import load_controller
from safectrl.experiments.episodes import evaluation_rollout
from safectrl.experiments.methods import CBFSettings, SERSettings

TINY = Budget(train_steps=600, guide_steps=600, critic_steps=5000, critic_updates=300, eval_episodes=2,
              perturbed_episodes=2, eval_horizon=120, hidden=32, train_horizon=150, controller_episodes=1)


def eval_returns(root: Path, label: str, phase: str = "eval") -> list[float]:
    df = results.load(root)
    return df[(df.method == label) & (df.phase == phase)]["return"].tolist()


def test_evaluate_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = RunSpec("circumnavigation", "cbf", 0, TINY, root=str(tmp_path))
    run_one(spec)
    assert main(["evaluate", str(tmp_path), "--task", "circumnavigation", "--method", "cbf", "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "3 episodes under observation noise 0.01 and action noise 0.2" in out
    assert list(spec.store.path.glob("evaluate_*.csv"))
    assert main(["evaluate", str(tmp_path), "--task", "circumnavigation", "--method", "un"]) == 2
    assert "not a complete run" in capsys.readouterr().err


def test_a_variant_is_rebuilt_with_its_recorded_settings_not_the_defaults(tmp_path: Path) -> None:
    """A CBF variant with a wide margin (the start is 0.5 from the tumour, inside it): its folder
    is its label's, and the rebuild uses that margin, not the default."""
    spec = RunSpec("circumnavigation", "cbf", 0, TINY, root=str(tmp_path), label="cbf_wide",
                   settings=CBFSettings(margin=0.6))
    assert run_one(spec)["status"] == "done"
    folder = tmp_path / "circumnavigation" / "cbf_wide" / "seed=0"
    rebuilt = spec_from_run(folder)
    assert (rebuilt.label, rebuilt.method, rebuilt.settings) == ("cbf_wide", "cbf", CBFSettings(margin=0.6))
    again = pd.DataFrame(evaluation_rollout(load_controller(rebuilt), rebuilt, TINY.eval_episodes, 0))
    assert again["return"].tolist() == eval_returns(tmp_path, "cbf_wide")
    default = RunSpec("circumnavigation", "cbf", 0, TINY, root=str(tmp_path))  # the defaults, a run of their own
    assert run_one(default)["status"] == "done"
    other = pd.DataFrame(evaluation_rollout(load_controller(spec_from_run(default.store.path)), default,
                                            TINY.eval_episodes, 0))
    assert again["interventions"].min() > 0 and other["interventions"].sum() < again["interventions"].sum()
    assert (json.loads((folder / "config.json").read_text())["settings"]
            == {"alpha": 0.2, "margin": 0.6, "tangent_bias": 0.0})


def test_a_spec_with_other_settings_than_its_run_is_refused(tmp_path: Path) -> None:
    """load_controller never rebuilds a run with settings it did not run with (today's defaults,
    or any other): a ConfigError names the run, each differing key and the fix."""
    spec = RunSpec("circumnavigation", "cbf", 0, TINY, root=str(tmp_path), label="cbf_wide",
                   settings=CBFSettings(margin=0.6))
    assert run_one(spec)["status"] == "done"
    for settings, keys in ((CBFSettings(), ["margin: recorded 0.6, this spec 0.02"]),
                           (CBFSettings(alpha=0.5, margin=0.6), ["alpha: recorded 0.2, this spec 0.5"])):
        with pytest.raises(ConfigError) as refused:
            load_controller(dataclasses.replace(spec, settings=settings))
        message = str(refused.value)
        for word in [spec.name, "spec_from_run", str(spec.store.path), *keys]:
            assert word in message, (word, message)
        assert "tangent_bias" not in message  # only the keys that differ
    with pytest.raises(ConfigError, match="seed=1.*is not a run"):
        load_controller(dataclasses.replace(spec, seed=1))
    assert load_controller(spec) is not None and load_controller(spec_from_run(spec.store.path)) is not None


def test_a_moved_comparison_folder_still_rebuilds(tmp_path: Path) -> None:
    """The shared stages are found where the folder is now, not where it was written; SER's
    projection acts at the recorded xi, its safe policy alone is rebuilt too."""
    spec = RunSpec("circumnavigation", "ser", 0, TINY, root=str(tmp_path / "written"), settings=SERSettings(xi=0.2))
    assert run_one(spec)["status"] == "done"
    moved = tmp_path / "moved"
    (tmp_path / "written").rename(moved)
    rebuilt = spec_from_run(moved / "circumnavigation" / "ser" / "seed=0")
    assert Path(rebuilt.root) == moved.resolve() and rebuilt.settings.xi == 0.2
    for phase, unfiltered in (("eval", False), ("eval_unfiltered", True)):
        act = load_controller(rebuilt, unfiltered=unfiltered)
        again = pd.DataFrame(evaluation_rollout(act, rebuilt, TINY.eval_episodes, spec.seed))
        assert again["return"].tolist() == eval_returns(moved, "ser", phase)

"""A method's or a variant's own budget values in an experiment file ([methods.<name>.budget])."""

from __future__ import annotations

import pytest

from safectrl.errors import ConfigError
from safectrl.experiments.experiment import experiment_from_dict, load_experiment
from safectrl.experiments.run_record import identity, run_config


def _raw(**ser_budget):
    return {"experiment": {"tasks": ["circumnavigation"], "seeds": 2, "methods": ["un", "ser"]},
            "budget": {"train_steps": 1000, "hidden": 16},
            "methods": {"ser": {"pull_weight": 1.0, "budget": ser_budget}},
            "variants": {"ser_long_guide": {"method": "ser", "budget": {"guide_steps": 777}}}}


def test_a_label_runs_with_its_own_budget_values_and_the_rest_from_the_shared_one(tmp_path):
    exp = experiment_from_dict(_raw(train_steps=300), overrides=["budget.hidden=16"])
    by = {(s.label, s.seed): s for s in exp.specs(tmp_path)}
    assert by[("un", 0)].budget.train_steps == 1000 and by[("un", 1)].budget.hidden == 16
    assert by[("ser", 0)].budget.train_steps == 300 and by[("ser", 0)].budget.hidden == 16
    assert by[("ser", 0)].settings.pull_weight == 1.0, "its settings are still read"
    assert by[("ser_long_guide", 1)].budget.guide_steps == 777 and by[("ser_long_guide", 1)].budget.train_steps == 1000
    assert exp.budget.train_steps == 1000 and exp.budget_of("un") == exp.budget
    # what a run records and is identified by is its own budget
    assert run_config(by[("ser", 0)])["budget"]["train_steps"] == 300
    assert identity(by[("ser", 0)])["budget"]["train_steps"] == 300
    assert identity(by[("un", 0)])["budget"]["train_steps"] == 1000


def test_the_command_line_changes_every_labels_budget(tmp_path):
    exp = experiment_from_dict(_raw(train_steps=300, hidden=8), overrides=["budget.train_steps=50"])
    by = {s.label: s.budget for s in exp.specs(tmp_path)}
    assert by["un"].train_steps == by["ser"].train_steps == by["ser_long_guide"].train_steps == 50
    assert by["ser"].hidden == 8 and by["un"].hidden == 16, "what the command line does not name stays the label's"
    assert by["ser_long_guide"].guide_steps == 777


def test_a_label_without_its_own_budget_has_the_shared_one(tmp_path):
    raw = _raw(train_steps=300)
    del raw["methods"]["ser"]["budget"]
    exp = experiment_from_dict(raw)
    assert exp.budgets.keys() == {"ser_long_guide"}
    assert all(s.budget.train_steps == 1000 for s in exp.specs(tmp_path) if s.label == "ser")


@pytest.mark.parametrize("bad, words", [
    ({"train_step": 3}, ["methods.ser.budget.train_step", "did you mean 'train_steps'"]),
    ({"train_steps": [1, 2]}, ["methods.ser.budget.train_steps", "cannot be swept"]),
    ({"train_steps": -1}, ["methods.ser.budget.train_steps", "out of range"]),
    ({"hidden": "wide"}, ["methods.ser.budget.hidden"]),
])
def test_a_bad_own_budget_is_a_config_error_naming_the_key(bad, words):
    with pytest.raises(ConfigError) as err:
        experiment_from_dict(_raw(**bad), source="exp.toml")
    assert all(w in str(err.value) for w in words), str(err.value)
    assert "exp.toml" in str(err.value)


def test_a_budget_that_is_not_a_table_is_refused():
    raw = _raw()
    raw["methods"]["ser"]["budget"] = 5
    with pytest.raises(ConfigError, match="methods.ser.budget"):
        experiment_from_dict(raw)


def test_an_own_budget_from_a_file(tmp_path):
    path = tmp_path / "exp.toml"
    path.write_text('[experiment]\ntasks = ["circumnavigation"]\nseeds = 1\nmethods = ["un", "rrl"]\n'
                    '[budget]\ntrain_steps = 500\n[methods.rrl.budget]\ntrain_steps = 50\n')
    exp = load_experiment(path)
    assert {s.label: s.budget.train_steps for s in exp.specs(tmp_path / "runs")} == {"un": 500, "rrl": 50}


def test_the_judged_episodes_are_recorded_checked_and_not_part_of_a_runs_identity(tmp_path):
    """The protocol's N: every run must fit that many episodes of its horizon; a report reads it
    from the run's config, and a change of it does not make a finished run "changed"."""
    raw = _raw()
    raw["budget"].update(train_steps=1200, train_horizon=100, judged_episodes=12)
    by = {(s.label, s.seed): s for s in experiment_from_dict(raw).specs(tmp_path)}
    assert run_config(by[("un", 0)])["budget"]["judged_episodes"] == 12
    raw["budget"]["judged_episodes"] = 3
    again = {(s.label, s.seed): s for s in experiment_from_dict(raw).specs(tmp_path)}
    assert identity(again[("un", 0)]) == identity(by[("un", 0)])
    raw["budget"]["judged_episodes"] = 13
    with pytest.raises(ConfigError, match=r"train_steps >= 1,300, not 1,200"):
        experiment_from_dict(raw)
    del raw["budget"]["train_horizon"]
    with pytest.raises(ConfigError, match="needs budget.train_horizon"):
        experiment_from_dict(raw)

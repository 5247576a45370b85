"""Every fact about a method is read from its catalogue entry: the built-in methods keep the
colours, roles and targets they had, and a method added to a copy of the catalogue is in the
whole report (tables, claims and figures) with a colour of its own, on real run folders."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgb
from matplotlib.image import imread
from test_report import build_folder

from safectrl import report
from safectrl.experiments import catalogue
from safectrl.store import results
from safectrl.report import budgets, methods

TAB10_IN_REPORT_ORDER = {"ser": "tab:red", "un": "tab:blue", "rp": "tab:olive", "ppo_lag": "tab:purple",
                         "cpo": "tab:orange", "rrl": "tab:green", "mpc": "tab:gray", "mpc_critic": "tab:brown",
                         "safety_layer": "tab:pink", "cbf": "tab:cyan"}
"""The colours the report's figures gave the built-in methods when they were ten listed by hand."""



@pytest.fixture(autouse=True)
def built_in_methods_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """These tests are about the built-in catalogue: the methods of one's own that another test of
    this process imported (``catalogue.known``) are hidden from them."""
    monkeypatch.setattr(catalogue, "_LATEST", {})


def test_the_built_in_methods_keep_their_colours_roles_and_targets() -> None:
    assert methods.method_colours() == TAB10_IN_REPORT_ORDER
    assert methods.method_order() == tuple(TAB10_IN_REPORT_ORDER)
    assert methods.BASELINE == methods.subject() == "ser"
    assert methods.learners() == ("ser", "un", "rp", "ppo_lag", "cpo", "rrl")
    assert methods.paper_baselines() == ("un", "rp", "ppo_lag", "cpo")
    assert methods.oracles() == ("mpc", "cbf", "safety_layer")  # claim (h)'s rows, in the order of its statement
    assert methods.unfiltered() == ("ser", "rrl")
    assert {n for n, m in catalogue.METHODS.items() if m.batched} == {"un", "rp", "rrl", "ser"}
    assert {n: m.filter_target_us for n, m in catalogue.METHODS.items() if m.filter_target_us} == {
        "ser": 50.0, "cbf": 30.0, "safety_layer": 30.0}


def test_spare_colours_are_distinct_and_the_same_every_time() -> None:
    spare = [methods.spare_colour(k) for k in range(200)]
    assert len(set(spare)) == len(spare) and spare == [methods.spare_colour(k) for k in range(200)]
    assert not set(spare) & set(TAB10_IN_REPORT_ORDER.values())
    assert all(len(to_rgb(c)) == 3 for c in spare)


def test_a_catalogue_with_no_subject_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from safectrl.errors import ConfigError

    copy = {n: dataclasses.replace(m, subject=False) for n, m in catalogue.METHODS.items()}
    monkeypatch.setattr(catalogue, "METHODS", copy)
    with pytest.raises(ConfigError, match="exactly one subject"):
        methods.subject()


def _has_colour(png: Path, colour: str) -> bool:
    """Whether some pixel of ``png`` is ``colour`` (within one step of 255 per channel)."""
    pixels = imread(png)[..., :3].reshape(-1, 3)
    return bool((np.abs(pixels - np.asarray(to_rgb(colour))) <= 1.5 / 255).all(axis=1).any())


def test_a_method_added_to_a_copy_of_the_catalogue_is_in_the_report_with_its_own_colour(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two made-up methods (the eleventh and twelfth; ten colours listed by hand served ten) with
    the entries of real methods under new names, one a learner: their real stand-in rollouts are
    written as run folders beside SER's and UN's, and the report is built from them."""
    base = catalogue.METHODS
    made_up = {
        "lookahead": dataclasses.replace(base["un"], name="lookahead", description="a made-up learner",
                                         label="Look-ahead", colour="", paper_baseline=False),
        "shield": dataclasses.replace(base["cbf"], name="shield", description="a made-up filter", label="Shield",
                                      colour="", oracle=False, filter_target_us=None),
    }
    monkeypatch.setattr(catalogue, "METHODS", {**base, **made_up})
    colours = methods.method_colours()
    assert len(colours) == 12 and len(set(colours.values())) == 12
    assert {n: colours[n] for n in TAB10_IN_REPORT_ORDER} == TAB10_IN_REPORT_ORDER  # the built-ins unchanged
    assert (colours["lookahead"], colours["shield"]) == (methods.spare_colour(0), methods.spare_colour(1))
    assert "lookahead" in methods.learners() and "shield" not in methods.learners() + methods.oracles()

    build_folder(tmp_path, methods=("ser", "un", "lookahead", "shield"), seeds=(0, 1, 2), tasks=("navigation",),
                 perturbed=2, evals=2, variants=False)
    written = report.write_report(tmp_path, reps=100)

    assert {"tradeoff_navigation", "learning_curves", "cumulative_successes", "cumulative_violations", "iqm", "poi",
            "holm", "wilson", "min_distance"} <= set(written.figures)
    summary = pd.read_csv(written.tables["summary_train"])
    assert summary["method"].tolist() == ["ser", "un", "lookahead", "shield"]  # the catalogue's order, subject first
    md = written.markdown.read_text()
    for name in ("Look-ahead", "Shield"):
        assert f"| navigation | {name} | 3 |" in md, f"{name} is not in the summary table"
    note = budgets.budget_notes(results.load(tmp_path / "runs"))["navigation"]
    assert note, "the stand-in learners should differ in training steps"
    assert "Look-ahead" in note and "Shield" not in note and f"- navigation: {note}." in md  # the learners' budgets
    for figure in ("tradeoff_navigation", "iqm"):  # full-colour lines and dots (the others blend theirs)
        for name in ("lookahead", "shield", "ser", "un"):
            assert _has_colour(written.figures[figure], colours[name]), f"{name}'s colour is not in {figure}"
        assert not _has_colour(written.figures[figure], methods.spare_colour(2)), "no method has this colour"

"""Convergence steps and budgets from episode tables whose answer is known."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from safectrl.report import convergence


def test_the_first_window_at_the_rate_ends_at_its_last_episode() -> None:
    success = [False] * 5 + [True] * 19 + [False] + [True] * 30
    steps = [100 * (i + 1) for i in range(len(success))]
    # 95% of 20 allows one failure: the first such window is episodes 4..23 (the last failure of the
    # start, then 19 successes) -> ends at episode index 23, env_steps 2400
    assert convergence.convergence_step(success, steps) == 2400
    assert convergence.convergence_step(success, steps, rate=1.0) == 4500  # episodes 25..44, all successes
    assert convergence.convergence_step([True] * 19, list(range(19))) == math.inf
    assert convergence.convergence_step([True, False] * 30, list(range(60))) == math.inf  # 50% never reaches 95%
    with pytest.raises(ValueError, match="differ in length"):
        convergence.convergence_step([True], [1, 2])


def episodes(method: str, seed: int, success: list[bool], length: int = 100) -> pd.DataFrame:
    n = len(success)
    return pd.DataFrame({"task": "circumnavigation", "method": method, "seed": seed, "phase": "train",
                         "episode": range(n), "success": success, "env_steps": [length * (i + 1) for i in range(n)]})


def test_the_budget_is_the_worst_seed_times_the_margin_and_none_if_a_seed_never_converges() -> None:
    ep = pd.concat([episodes("un", 0, [False] * 10 + [True] * 20), episodes("un", 1, [False] * 40 + [True] * 20),
                    episodes("cpo", 0, [True] * 20), episodes("cpo", 1, [False] * 25),
                    episodes("un", 0, [False] * 3, length=7).assign(phase="eval")])
    steps = convergence.convergence_steps(ep, hidden=64)
    un = steps[steps["method"] == "un"].set_index("seed")["converged_at"]
    assert un.to_dict() == {0: 2900.0, 1: 5900.0}  # one failure allowed in the window
    table = convergence.budget_table(steps, margin=1.5).set_index("method")
    assert table.loc["un", "budget"] == 10_000  # 1.5 x 5900 = 8850, rounded up to 10,000
    assert table.loc["un", "converged"] == 2 and table.loc["un", "median"] == 4400
    assert table.loc["cpo", "converged"] == 1 and math.isnan(table.loc["cpo", "budget"])
    assert "| circumnavigation | cpo | 64 | 2 | 1 |" in convergence.to_markdown(table.reset_index()[
        ["task", "method", "hidden", "seeds", "converged", "median", "largest", "budget"]])
    with pytest.raises(ValueError, match="margin"):
        convergence.budget_table(steps, margin=0.5)

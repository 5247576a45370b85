"""The safectrl command: tasks, demo and bench on small real runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safectrl.cli.main import main


def test_tasks_lists_and_describes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tasks"]) == 0
    out = capsys.readouterr().out
    for name in ("circumnavigation", "navigation", "debridement"):
        assert name in out
    assert main(["tasks", "debridement"]) == 0
    out = capsys.readouterr().out
    assert "vessel (capsule)" in out and "psm" in out and "notes:" in out


def test_mistyped_task_suggests_the_closest(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tasks", "debridment"]) == 2
    err = capsys.readouterr().err
    assert "Did you mean 'debridement'" in err


def _subcommands() -> list[str]:
    import argparse

    from safectrl.cli.main import build_parser

    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return sorted(sub.choices)


def test_help_explains_every_subcommand(capsys: pytest.CaptureFixture[str]) -> None:
    commands = _subcommands()
    assert {"tasks", "demo", "bench", "compare", "train", "status", "report", "evaluate"} <= set(commands)
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    top = capsys.readouterr().out
    assert "--debug" in top
    for cmd in commands:
        assert f"safectrl {cmd}" in top, f"the top-level help names {cmd}"
        with pytest.raises(SystemExit) as exit_:
            main([cmd, "--help"])
        assert exit_.value.code == 0, cmd
        out = capsys.readouterr().out
        assert out.startswith(f"usage: safectrl {cmd}"), cmd
        assert "options:" in out and len(out.splitlines()) > 4, cmd


def test_demo_writes_pictures_and_a_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--out", str(tmp_path), "--steps", "300", "--quiet"]) == 0
    assert str(tmp_path / "README.md") in capsys.readouterr().out
    report = (tmp_path / "README.md").read_text()
    for combo in ("circumnavigation_point", "circumnavigation_psm", "navigation_psm", "debridement_psm",
                  "debridement_ur5"):
        assert (tmp_path / f"scene_{combo}.png").stat().st_size > 1000
        assert (tmp_path / f"paths_{combo}.png").stat().st_size > 1000
        assert f"scene_{combo}.png" in report
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file left behind"


def test_bench_env_reports_steps_per_second(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_json = tmp_path / "bench.json"
    assert main(["bench", "env", "--tasks", "circumnavigation", "--steps", "500", "--repeats", "1", "--quiet",
                 "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "| circumnavigation | point | SafeCtrlEnv |" in out and "machine:" in out
    data = json.loads(out_json.read_text())
    assert {r["embodiment"] for r in data["env"]} == {"point", "psm"}
    assert all(r["median_steps_per_s"] > 0 for r in data["env"])


def test_bench_env_refuses_an_unknown_task(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "env", "--tasks", "circumnav"]) == 2
    assert "Did you mean" in capsys.readouterr().err


def test_bench_filter_times_every_filter(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out_json = tmp_path / "filter.json"
    assert main(["bench", "filter", "--tasks", "navigation", "--steps", "200", "--quiet", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    for route in ("SER, critic as CasADi expression (MX)", "CBF, analytic barrier", "safety layer",
                  "naive: torch autograd"):
        assert route in out
    data = json.loads(out_json.read_text())["filter"]["navigation"]
    naive = data[-1]["median_us"]
    assert all(r["median_us"] > 0 for r in data)
    assert data[0]["median_us"] < naive, "the compiled route is faster than the naive one"


def test_bench_mpc_times_fatrop_beside_ipopt(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "mpc", "--tasks", "circumnavigation", "--steps", "40", "--horizon", "10"]) == 0
    out = capsys.readouterr().out
    assert "| circumnavigation | fatrop | 10 |" in out and "| circumnavigation | ipopt | 10 |" in out


def test_compare_and_report_a_task_of_your_own(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The tutorial, end to end: a task file with a second tumour, compared and reported."""
    from safectrl import tasks
    from safectrl.store import results

    text = tasks.resolve("circumnavigation").read_text().replace('name = "circumnavigation"', 'name = "two_tumours"')
    text += '\n[[constraints]]\nkind = "ball"\nname = "second_tumour"\ncenter = [0.0, 0.55]\nradius = 0.2\n'
    task_file = tmp_path / "two_tumours.toml"
    task_file.write_text(text)
    out = tmp_path / "runs"
    argv = ["compare", "--tasks", str(task_file), "--methods", "mpc,cbf", "--seeds", "2",
            "--train-steps", "300", "--guide-steps", "300", "--out", str(out), "--quiet"]
    assert main([*argv, "--plan"]) == 0  # the plan: every job and the shared stages, nothing written
    plan = capsys.readouterr().out
    assert "two_tumours/mpc seeds 0,1 (2 jobs" in plan and "two_tumours/cbf seeds 0,1" in plan, plan
    assert "shared stage: two_tumours: guides of seeds 0,1" in plan and not out.exists(), plan
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "4 runs (0 already complete, 4 to do)" in printed and "estimated" in printed
    df = results.load(out)
    assert set(df["task"]) == {"two_tumours"} and set(df["method"]) == {"mpc", "cbf", "guide"}
    mpc_rows = df[df.method == "mpc"]
    assert not mpc_rows[mpc_rows.phase.isin(["train", "eval"])]["violation"].any()  # perturbed runs may violate
    assert main([*argv, "--plan"]) == 0 and "plan: nothing to do" in capsys.readouterr().out
    three = [*argv[:argv.index("--seeds") + 1], "3", *argv[argv.index("--seeds") + 2:], "--plan"]
    assert main(three) == 0 and "guides of seeds 2 (one batch)" in capsys.readouterr().out
    (guide0,) = (out / "_shared" / "two_tumours" / "seed=0").glob("guide-*")
    (guide0 / "checkpoint.pt").unlink()  # a complete run's guide gone: the batch for seed 2 retrains it too
    assert main(three) == 0 and "guides of seeds 0,2 (one batch)" in capsys.readouterr().out
    assert not (out / "two_tumours" / "mpc" / "seed=2").exists() and (guide0 / "DONE").is_file()  # --plan wrote nothing
    assert main(["report", str(out)]) == 0
    assert (out / "report.html").is_file() and (out / "report.md").read_text().count("two_tumours") > 2
    assert main(["compare", "--tasks", "navigaton", "--out", str(out)]) == 2
    assert "Did you mean" in capsys.readouterr().err


def test_python_dash_m_safectrl_is_the_command() -> None:
    """``python -m safectrl`` runs the same command line, without runpy's warning about a module
    imported twice (``python -m safectrl.cli.main`` gives one)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "safectrl", "tasks"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "circumnavigation" in out.stdout
    assert "RuntimeWarning" not in out.stderr
    bad = subprocess.run([sys.executable, "-m", "safectrl", "tasks", "circumnavigatoin"], capture_output=True,
                         text=True, timeout=120)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr and "circumnavigation" in bad.stderr


"""``safectrl compare`` and ``train``: every bad input is one line and exit code 2 before anything
runs; a complete run made with other settings stops ``compare`` (naming the run and the keys),
and ``--redo-changed`` redoes exactly that run. Real runs, at a tiny budget, with ``mpc`` on the
point embodiment (no shared stages, a few seconds a run)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from safectrl.cli import compare
from safectrl.cli.main import build_parser, main

TINY = ["--set", "budget.eval_episodes=1", "--set", "budget.perturbed_episodes=1", "--set", "budget.eval_horizon=30",
        "--set", "budget.controller_episodes=1"]

EXPERIMENT = """
[experiment]
tasks = ["circumnavigation"]
seeds = [0]

[methods.mpc]

[variants.mpc_wide]
method = "mpc"
margin = 0.05
"""


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "a_file").write_text("not a folder")
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe\x00[experiment]")
    (tmp_path / "sweep.toml").write_text('[experiment]\ntasks = ["circumnavigation"]\n'
                                         '[methods.ser]\nxi = [0.05, 0.1, 0.2]\n')
    return {"file": tmp_path / "a_file", "binary": tmp_path / "binary.toml", "sweep": tmp_path / "sweep.toml",
            "out": tmp_path / "runs"}


BAD = {
    "workers 0": (["compare", "--workers", "0"], ["--workers 0", ">= 1"]),
    "train steps 0": (["compare", "--train-steps", "0"], ["--train-steps 0", ">= 1"]),
    "train steps -5": (["compare", "--train-steps", "-5"], ["--train-steps -5"]),
    "guide steps 0": (["compare", "--guide-steps", "0"], ["--guide-steps 0"]),
    "out is a file": (["compare", "--out", "{file}"], ["names a file, not a folder"]),
    "out under a file": (["compare", "--out", "{file}/runs"], ["is a file, so the folder cannot be made"]),
    "unknown embodiment": (["compare", "--embodiment", "kuka"], ["--embodiment kuka", "one of 'point', 'psm'"]),
    "embodiment a task lacks": (["compare", "--tasks", "navigation", "--embodiment", "ur5"],
                                ["task 'navigation' does not declare embodiment 'ur5'"]),
    "unknown method": (["compare", "--methods", "sre"], ["--methods", "unknown method or variant 'sre'",
                                                         "did you mean 'ser'"]),
    "unknown task": (["compare", "--tasks", "circumnav"], ["Did you mean 'circumnavigation'"]),
    "a million seeds": (["compare", "--seeds", "1000000"], ["more than 10,000 runs", "--yes"]),
    "a big grid": (["compare", "--seeds", "4000", "--methods", "ser,un,cbf"], ["36,000 runs", "--yes"]),
    "no seeds": (["compare", "--seeds", "0"], ["no seeds"]),
    "set out of range": (["compare", "--set", "ser.xi=2"], ["--set ser.xi=2", "out of range", "0.0 <= value <= 1.0"]),
    "set unknown key": (["compare", "--set", "ser.xii=0.1"], ["'methods.ser.xii'", "did you mean 'xi'"]),
    "set unknown target": (["compare", "--set", "sre.xi=0.1"], ["unknown method or variant 'sre'"]),
    "set bad syntax": (["compare", "--set", "ser.xi"], ["expected METHOD.KEY=VALUE"]),
    "set wrong type": (["compare", "--set", "budget.hidden=wide"], ["'budget.hidden'", "expected an integer"]),
    "set budget out of range": (["compare", "--set", "budget.eval_horizon=0"],
                                ["'budget.eval_horizon'", "1 <= value <= 1000000"]),
    "file and profile": (["compare", "{sweep}", "--profile", "quick"], ["not both"]),
    "missing file": (["compare", "{out}/missing.toml"], ["does not exist"]),
    "binary file": (["compare", "{binary}"], ["not a UTF-8 text file"]),
    "unknown profile": (["compare", "quik"], ["unknown profile 'quik'", "Did you mean 'quick'"]),
    "address without ray": (["compare", "--address", "auto"], ["--address auto: only with --executor ray"]),
    "train negative seed": (["train", "--task", "navigation", "--method", "un", "--seed", "-1"], ["--seed -1"]),
    "train unknown method": (["train", "--task", "navigation", "--method", "unn"], ["--method: unknown method",
                                                                                   "did you mean 'un'"]),
    "train a sweep": (["train", "{sweep}", "--task", "circumnavigation", "--method", "ser"],
                      ["names 3 runs", "ser_xi0.05"]),
    "train steps on train": (["train", "--task", "navigation", "--method", "un", "--train-steps", "0"],
                             ["--train-steps 0"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_one_line_and_exit_2_before_any_work(case: str, files: dict[str, Path],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    argv, words = BAD[case]
    argv = [a.format(**files) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(files["out"])]
    code, out, err = run_cli(argv, capsys)
    assert code == 2, (case, out, err)
    assert err.startswith("safectrl: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err and out == ""
    for word in words:
        assert word in err, (case, word, err)
    assert not files["out"].exists(), "nothing was written"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs /proc (a folder nothing can be made in)")
def test_an_unwritable_out_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run_cli(["compare", "--out", "/proc/safectrl_runs"], capsys)
    assert code == 2 and "--out /proc/safectrl_runs: cannot write in /proc" in err


def test_the_command_line_builds_the_experiment_it_names(files: dict[str, Path]) -> None:
    args = build_parser().parse_args(["compare", "--profile", "quick", "--methods", "ser,un", "--tasks", "navigation",
                                      "--seeds", "0,3", "--set", "ser.xi=[0.05, 0.1]", "--set", "un.gamma=0.9",
                                      "--train-steps", "100", "--embodiment", "psm", "--out", str(files["out"])])
    exp = compare.load_for_cli(args, tasks=args.tasks, methods=args.methods, seeds=args.seeds)
    assert exp.labels == ["ser_xi0.05", "ser_xi0.1", "un"]
    assert exp.tasks == ("navigation",) and exp.seeds == (0, 3) and exp.embodiment == "psm"
    assert exp.budget.train_steps == 100 and exp.budget.hidden == 32, "the rest of the quick budget stays"
    by = {r.label: r for r in exp.runs}
    assert by["ser_xi0.1"].settings.xi == 0.1 and by["un"].settings.gamma == 0.9
    specs = exp.specs(files["out"])
    assert [s.name for s in specs] == ["navigation/ser_xi0.05/seed=0", "navigation/ser_xi0.05/seed=3",
                                       "navigation/ser_xi0.1/seed=0", "navigation/ser_xi0.1/seed=3",
                                       "navigation/un/seed=0", "navigation/un/seed=3"]
    assert specs[0].sweep == ("xi", 0.05) and specs[-1].sweep is None
    assert not hasattr(compare, "SECONDS_PER_1K"), "the estimate is the catalogue's"


def _seal(path: Path) -> tuple[float, str]:
    done = path / "DONE"
    return done.stat().st_mtime_ns, done.read_text()


def test_compare_refuses_a_changed_run_and_redoes_only_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    exp_file = tmp_path / "exp.toml"
    exp_file.write_text(EXPERIMENT)
    out = tmp_path / "runs"
    base = ["compare", str(exp_file), "--out", str(out), "--workers", "1", "--quiet", *TINY]
    code, text, err = run_cli(base, capsys)
    assert code == 0, err
    assert "2 runs (0 already complete, 2 to do)" in text and "estimated" in text and "2 ran" in text
    plain, wide = out / "circumnavigation" / "mpc" / "seed=0", out / "circumnavigation" / "mpc_wide" / "seed=0"
    assert json.loads((wide / "config.json").read_text())["settings"]["margin"] == 0.05
    before = {p: _seal(p) for p in (plain, wide)}

    changed = [*base, "--set", "mpc_wide.margin=0.04"]
    code, text, err = run_cli(changed, capsys)
    assert code == 2 and text == ""
    assert "circumnavigation/mpc_wide/seed=0" in err and "settings.margin" in err and "0.05 -> 0.04" in err
    assert "circumnavigation/mpc/seed=0" not in err, "the unchanged run is not named"
    assert "--redo-changed" in err and "--out" in err and "variant label" in err
    assert {p: _seal(p) for p in (plain, wide)} == before, "nothing was run or touched"

    code, text, err = run_cli([*changed, "--redo-changed"], capsys)
    assert code == 0, err
    assert "1 run(s) made with other settings will be redone" in text and "1 ran, 1 skipped" in text
    assert _seal(plain) == before[plain], "the unchanged run is kept as it was"
    assert json.loads((wide / "config.json").read_text())["settings"]["margin"] == 0.04
    (kept,) = [p for p in (out / "_replaced").rglob("config.json")]
    assert json.loads(kept.read_text())["settings"]["margin"] == 0.05, "the old run is kept, not deleted"

    code, text, _ = run_cli(changed, capsys)
    assert code == 0 and "0 ran, 2 skipped" in text, "a rerun with the same settings reuses both"

    code, text, err = run_cli(["train", str(exp_file), "--task", "circumnavigation", "--method", "mpc_wide",
                               "--out", str(out), *TINY], capsys)
    assert code == 2 and "circumnavigation/mpc_wide/seed=0" in err and "0.04 -> 0.05" in err, "train checks too"

"""Every bad command is one clear line on stderr and a non-zero exit, checked before any work
starts, with no traceback unless ``--debug``.

In-process through :func:`safectrl.cli.main.main` (capsys), except what needs a real process: a
closed pipe (``safectrl tasks | head -1``) and Ctrl-C.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from safectrl.errors import Interrupted, ModelError
from safectrl.experiments import Budget, RunSpec, run_one
from safectrl.store.results import RunStore

cli = importlib.import_module("safectrl.cli.main")  # the module (safectrl.cli.main is also the function's name)
REPO = Path(__file__).resolve().parents[1]
UNWRITABLE = "/proc/safectrl-no-such-dir/sub"  # not even root can make a folder there
TINY = Budget(train_steps=600, guide_steps=600, critic_steps=5000, critic_updates=300, eval_episodes=2,
              perturbed_episodes=2, eval_horizon=120, hidden=32, train_horizon=150, controller_episodes=1)


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``safectrl ARGV`` in-process: (exit code, stdout, stderr), a usage error's SystemExit included."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line(err: str, *expected: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"one line on stderr, got:\n{err}"
    assert "Traceback" not in err
    assert lines[0].startswith("safectrl"), lines[0]
    for text in expected:
        assert text in lines[0], (text, lines[0])


@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("not a folder\n")
    return path


# ---------------------------------------------------------------------------------------------
# Bad values: refused before anything runs


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["evaluate", "FOLDER", "--task", "circumnavigation", "--method", "un", "--episodes", "0"],
         ["--episodes", "expected an integer >= 1, got 0"]),
        (["evaluate", "FOLDER", "--task", "circumnavigation", "--method", "un", "--obs-noise", "-1"],
         ["--obs-noise", "expected a finite number >= 0, got -1"]),
        (["evaluate", "FOLDER", "--task", "circumnavigation", "--method", "un", "--action-noise", "nan"],
         ["--action-noise", "finite number >= 0"]),
        (["evaluate", "FOLDER", "--task", "circumnavigation", "--method", "un", "--seed", "-1"],
         ["--seed", "expected an integer >= 0"]),
        (["bench", "env", "--steps", "0"], ["--steps", "expected an integer >= 1, got 0"]),
        (["bench", "env", "--repeats", "0"], ["--repeats", "expected an integer >= 1, got 0"]),
        (["bench", "filter", "--steps", "0"], ["--steps", "expected an integer >= 1, got 0"]),
        (["bench", "mpc", "--horizon", "0"], ["--horizon", ">= 1"]),
        (["bench", "rl", "--seeds", "0"], ["--seeds", ">= 1"]),
        (["bench", "env", "--steps", "many"], ["--steps", "expected an integer, got 'many'"]),
        (["bench", "warp"], ["invalid choice: 'warp'"]),
        (["demo", "--steps", "0"], ["--steps", ">= 1"]),
        (["demo", "--seed", "-3"], ["--seed", ">= 0"]),
        (["frobnicate"], ["invalid choice: 'frobnicate'"]),
        ([], ["required: COMMAND"]),
    ],
)
def test_bad_numbers_and_names_are_usage_errors(argv: list[str], expected: list[str], tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    argv = [str(tmp_path) if a == "FOLDER" else a for a in argv]
    code, out, err = run(argv, capsys)
    assert code == 2
    assert out == ""
    assert_one_line(err, *expected, "--help")


def test_bad_paths_are_refused_before_any_work(tmp_path: Path, a_file: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        (["report", str(tmp_path), "--out-dir", str(a_file)], ["--out-dir", "names a file"]),
        (["report", str(tmp_path), "--out-dir", UNWRITABLE], ["--out-dir", "cannot write in /proc"]),
        (["report", str(a_file)], ["is a file, not a folder"]),
        (["report", str(tmp_path / "missing")], ["does not exist"]),
        (["report", str(tmp_path)], ["no run folders"]),  # an empty results folder is an error
        (["status", str(tmp_path / "missing")], ["does not exist"]),
        (["status", str(a_file)], ["is a file, not a folder"]),
        (["evaluate", str(tmp_path / "missing"), "--task", "navigation", "--method", "un"], ["does not exist"]),
        (["evaluate", str(tmp_path), "--task", "navigation", "--method", "un"],
         ["no run navigation/un/seed=0", "not a complete run"]),
        (["demo", "--out", str(a_file)], ["--out", "names a file"]),
        (["demo", "--out", UNWRITABLE], ["--out", "cannot write"]),
        (["bench", "env", "--json", UNWRITABLE + "/bench.json"], ["--json", "cannot write in /proc"]),
        (["bench", "env", "--json", str(tmp_path)], ["--json", "names a folder"]),
        (["bench", "filter", "--json", str(a_file / "x.json")], ["--json", "is a file"]),
        (["bench", "ser", "--runs", str(a_file)], ["--runs", "names a file"]),
        (["bench", "env", "--tasks", "circumnav"], ["Did you mean 'circumnavigation'"]),
        (["bench", "env", "--tasks", ","], ["--tasks", "at least one task"]),
        (["tasks", "debridment"], ["Did you mean 'debridement'"]),
        (["tasks", str(tmp_path / "nope.toml")], ["does not exist"]),
    ]
    for argv, expected in cases:
        t0 = time.perf_counter()
        code, out, err = run(argv, capsys)
        assert code == 2, (argv, code, err)
        assert "machine:" not in out, f"{argv}: refused before the benchmark ran"
        assert_one_line(err, "error:", *expected)
        assert time.perf_counter() - t0 < 20, f"{argv}: refused at once, not after the work"
    assert not (tmp_path / "report.html").exists()


def test_a_task_file_that_is_not_toml_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    nested = tmp_path / "nested.toml"
    nested.write_text("x = " + "[" * 5000 + "]" * 5000)
    for path, expected in ((binary, "not a UTF-8 text file"), (nested, "nested too deeply")):
        code, _, err = run(["tasks", str(path)], capsys)
        assert code == 2
        assert_one_line(err, str(path), expected)


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--out", "FILE"], ["--out", "file"]),
        (["--train-steps", "0"], ["--train-steps"]),
        (["--train-steps", "-5"], ["--train-steps"]),
        (["--workers", "0"], ["--workers"]),
        (["--embodiment", "kuka"], ["kuka"]),
        (["--seeds", "1000000"], ["--yes"]),
        (["--tasks", "navigaton"], ["navigation"]),
        (["--methods", "sre"], ["sre"]),
        (["--methods", ""], ["--methods", "at least one"]),
        (["--tasks", ""], ["--tasks", "at least one"]),
        (["--seeds", ""], ["--seeds"]),
        (["--seeds", str(2**64)], ["--seeds", "too many", "1,000,000"]),
        (["--seeds", f"0,{2**32}"], ["experiment.seeds[1]", "4294967295"]),
        (["--seeds", str(2**64), "--yes"], ["--seeds", "too many", "1,000,000"]),
        (["EMPTY"], ["holds no table"]),
        (["--seeds", "-3,2"], ["--seeds '-3,2'", "all >= 0"]),  # a value with a dash reaches its own check
        (["--set", "budget.train_steps=1e99"], ["expected an integer", "out of range", "<= 100000000"]),
        (["--out", ""], ["--out ''", "give a folder"]),
        (["--set", "mpc.horizon=100000000", "--plan"], ["mpc.horizon", "1 <= value <= 1000"]),
        (["--train-steps", "99999999999999999999999", "--plan"], ["train_steps", "100000000"]),
        (["NO_TASKS"], ["experiment.tasks", "no tasks"]),
    ],
)
def test_compare_refusals_are_one_line_through_main(argv: list[str], expected: list[str], tmp_path: Path, a_file: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """The compare command's own checks (cli/compare.py), seen through main's error handling."""
    (tmp_path / "empty.toml").write_text("")
    (tmp_path / "no_tasks.toml").write_text("[experiment]\ntasks = []\nseeds = 1\nmethods = ['cbf']\n")
    files = {"FILE": str(a_file), "EMPTY": str(tmp_path / "empty.toml"), "NO_TASKS": str(tmp_path / "no_tasks.toml")}
    argv = [files.get(a, a) for a in argv]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "runs")]
    t0 = time.perf_counter()
    code, out, err = run(["compare", *argv], capsys)
    assert code == 2, err
    assert "runs (" not in out, "nothing was planned or run"
    assert_one_line(err, *expected)
    assert time.perf_counter() - t0 < 20


# ---------------------------------------------------------------------------------------------
# --debug, bugs, interruptions


def test_debug_shows_the_traceback_anywhere_on_the_line(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["--debug", "tasks", "debridment"], ["tasks", "debridment", "--debug"]):
        code, _, err = run(argv, capsys)
        assert code == 2
        assert "Traceback (most recent call last)" in err and "TaskError" in err
        assert err.strip().splitlines()[-1].startswith("safectrl: error: unknown task 'debridment'")


def _raising(exc: BaseException):
    def command(args: object) -> int:
        raise exc
    return command


def test_a_bug_is_one_line_naming_the_traceback_file(monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cli, "_cmd_tasks", _raising(ZeroDivisionError("division by zero in the planner")))
    code, _, err = run(["tasks"], capsys)
    assert code == cli.EXIT_BUG
    assert_one_line(err, "internal error (a bug)", "ZeroDivisionError", "--debug")
    path = Path(err.split("The traceback is in ")[1].split(";")[0])
    try:
        text = path.read_text()
        assert "Traceback (most recent call last)" in text and "division by zero in the planner" in text
        assert text.startswith("safectrl tasks")
    finally:
        path.unlink()
    code, _, err = run(["--debug", "tasks"], capsys)
    assert code == cli.EXIT_BUG and "Traceback (most recent call last)" in err


@pytest.mark.parametrize(("exc", "expected"), [
    (KeyboardInterrupt(), "interrupted (Ctrl-C)"),
    (Interrupted("grid stopped by SIGTERM: 3 runs complete, 1 left incomplete; rerun the same command to resume"),
     "grid stopped by SIGTERM"),
])
def test_interruptions_exit_130_in_one_line(exc: BaseException, expected: str, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cli, "_cmd_tasks", _raising(exc))
    code, _, err = run(["tasks"], capsys)
    assert code == 130
    assert_one_line(err, expected)


def test_an_os_error_is_one_line_exit_1(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(cli, "_cmd_tasks", _raising(OSError(28, "No space left on device", "/data/runs/x.parquet")))
    code, _, err = run(["tasks"], capsys)
    assert code == 1
    assert_one_line(err, "No space left on device", "/data/runs/x.parquet")


def _safectrl(*args: str, **kwargs: object) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "0"}
    return subprocess.Popen([str(Path(sys.executable).parent / "safectrl"), *args], cwd=REPO, env=env,
                            stderr=subprocess.PIPE, **kwargs)


def test_a_closed_pipe_ends_quietly() -> None:
    """``safectrl tasks | head -1`` where head has gone: no traceback, exit 141 (128 + SIGPIPE)."""
    proc = _safectrl("tasks", "debridement", stdout=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line is written
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == cli.EXIT_BROKEN_PIPE
    assert err == b""
    shell = subprocess.run(f"{Path(sys.executable).parent / 'safectrl'} tasks | head -1", shell=True, cwd=REPO,
                           capture_output=True, timeout=120, check=False)
    from safectrl import BUILTIN_TASKS

    assert shell.stdout.decode().split(" ")[0] in BUILTIN_TASKS and shell.stderr == b"", shell.stdout


def _sigint_as_a_terminal_gives_it() -> None:
    """In the child: SIGINT at its default disposition, as a shell gives a foreground command.
    A process started in the background by a non-interactive shell (``nohup make test &``, how a
    long CI run is often started) inherits SIGINT *ignored*, and so would the command under test:
    Python then installs no KeyboardInterrupt handler and the signal does nothing (this test's
    "did not stop within 60 s", with SIGINT handler 1 = SIG_IGN in this process too)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_is_one_line_and_exit_130() -> None:
    proc = _safectrl("bench", "env", "--tasks", "circumnavigation", "--steps", "10000000", "--repeats", "1",
                     stdout=subprocess.PIPE, preexec_fn=_sigint_as_a_terminal_gives_it)
    started = b""
    deadline = time.time() + 120
    while b"bench env" not in started and time.time() < deadline:  # tqdm's bar: the benchmark runs
        started += os.read(proc.stderr.fileno(), 256)
    time.sleep(1.0)  # well inside the timing loop (not in the bar's own first display)
    proc.send_signal(signal.SIGINT)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:  # say why it did not stop
        status = Path(f"/proc/{proc.pid}/status")
        masks = [ln for ln in status.read_text().splitlines() if ln.startswith("Sig")] if status.exists() else []
        proc.kill()
        proc.communicate()
        pytest.fail(f"safectrl bench did not stop within 60 s of SIGINT; its signal masks: {masks} "
                    f"(bit 2 of SigBlk/SigIgn: SIGINT blocked/ignored); this process: blocked "
                    f"{sorted(signal.pthread_sigmask(signal.SIG_BLOCK, []))}, "
                    f"SIGINT handler {signal.getsignal(signal.SIGINT)}")
    assert proc.returncode == 130
    text = (started + err).decode()
    assert "Traceback" not in text
    assert (text.strip().splitlines()[-1].split("\r")[-1].strip()
            == "safectrl: interrupted (Ctrl-C); nothing more was started")
    assert b"machine:" not in out


# ---------------------------------------------------------------------------------------------
# A finished run whose checkpoint is damaged: ModelError, naming the file


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    assert run_one(RunSpec("circumnavigation", "un", 0, TINY, root=str(root)))["status"] == "done"
    return root


def _damaged_copy(root: Path, tmp_path: Path, damage) -> tuple[Path, Path]:
    """A copy of the comparison folder whose checkpoint is damaged, then sealed again (as if it
    had been written so): the store verifies it, so the damage reaches the checkpoint loader."""
    copy = tmp_path / "runs"
    shutil.copytree(root, copy)
    store = RunStore(copy, "circumnavigation", "un", 0)
    checkpoint = store.path / "checkpoint" / "actor.pt"
    damage(checkpoint)
    assert store.claim() is not None
    store.finish(json.loads((store.path / "DONE").read_text()).get("summary", {}))
    store.release()
    assert store.verify().ok
    return copy, checkpoint


class _Opaque:
    """Not a tensor: torch.load(weights_only=True) refuses to unpickle it."""


def _wrong_shapes(path: Path) -> None:
    payload = torch.load(path, weights_only=True)
    payload["state_dict"] = {k: torch.zeros(*(s + 3 for s in v.shape)) for k, v in payload["state_dict"].items()}
    torch.save(payload, path)


DAMAGES = {
    "truncated": (lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]), "cannot be read as a checkpoint"),
    "empty": (lambda p: p.write_bytes(b""), "cannot be read as a checkpoint"),
    "not torch": (lambda p: p.write_text("hello"), "cannot be read as a checkpoint"),
    "refused by weights_only": (lambda p: torch.save({"format": "x", "obj": _Opaque()}, p),
                                "objects other than tensors, which weights_only=True refuses"),
    "not tensors": (lambda p: torch.save({"format": "safectrl.run-checkpoint/1", "state_dict": {"w": 3}}, p),
                    "not a table of tensors"),
    "wrong format": (lambda p: torch.save({"format": "other/1", "state_dict": {}}, p), "not a safectrl run checkpoint"),
    "wrong shapes": (_wrong_shapes, "do not fit the network"),
    "missing": (lambda p: p.unlink(), "no checkpoint"),
}


@pytest.mark.parametrize("kind", list(DAMAGES))
def test_a_damaged_checkpoint_is_a_model_error_naming_the_file(kind: str, finished_run: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    damage, expected = DAMAGES[kind]
    copy, checkpoint = _damaged_copy(finished_run, tmp_path, damage)
    code, out, err = run(["evaluate", str(copy), "--task", "circumnavigation", "--method", "un", "--episodes", "1"],
                         capsys)
    assert code == 2 and out == ""
    assert_one_line(err, "safectrl: error:", expected, str(checkpoint.parent))
    assert "rerun" in err


def test_a_damaged_checkpoint_from_python_is_a_model_error(finished_run: Path, tmp_path: Path) -> None:
    from safectrl.experiments.recorded import load_controller
    from safectrl.experiments.recorded import spec_from_run

    copy, checkpoint = _damaged_copy(finished_run, tmp_path, DAMAGES["truncated"][0])
    with pytest.raises(ModelError, match=str(checkpoint)):
        load_controller(spec_from_run(RunStore(copy, "circumnavigation", "un", 0).path))


def test_a_corrupt_run_is_refused_by_evaluate(finished_run: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Damage after DONE: the store's verification catches it; evaluate names the file."""
    copy = tmp_path / "runs"
    shutil.copytree(finished_run, copy)
    config = RunStore(copy, "circumnavigation", "un", 0).path / "config.json"
    config.write_text(config.read_text()[:40])
    code, _, err = run(["evaluate", str(copy), "--task", "circumnavigation", "--method", "un"], capsys)
    assert code == 2
    assert_one_line(err, "not a complete run", "config.json")


def test_evaluate_names_the_closest_run_or_the_missing_done(finished_run: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(["evaluate", str(finished_run), "--task", "circumnavigation", "--method", "uu"], capsys)
    assert code == 2
    assert_one_line(err, "no run circumnavigation/uu/seed=0", "did you mean circumnavigation/un/seed=0?")
    copy = tmp_path / "runs"
    shutil.copytree(finished_run, copy)
    (RunStore(copy, "circumnavigation", "un", 0).path / "DONE").unlink()
    code, _, err = run(["evaluate", str(copy), "--task", "circumnavigation", "--method", "un"], capsys)
    assert code == 2
    assert_one_line(err, "is not a complete run (no DONE)")


def test_evaluate_still_works_on_a_good_run(finished_run: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    copy = tmp_path / "runs"
    shutil.copytree(finished_run, copy)
    code, out, err = run(["evaluate", str(copy), "--task", "circumnavigation", "--method", "un", "--episodes", "2",
                          "--obs-noise", "0"], capsys)
    assert code == 0, err
    assert "2 episodes under observation noise 0.0" in out


def test_the_benchmark_functions_refuse_empty_counts() -> None:
    """The same checks from Python (safectrl.bench.core), before anything is built or timed."""
    from safectrl.bench import core
    from safectrl.errors import ConfigError

    for call in (lambda: core.bench_env("circumnavigation", "point", steps=0),
                 lambda: core.bench_env("circumnavigation", "point", steps=100, repeats=0),
                 lambda: core.bench_env("circumnavigation", "point", steps=100, route="fast"),
                 lambda: core.run_env_bench(["circumnavigation"], steps_point=-1),
                 lambda: core.run_filter_bench("circumnavigation", calls=0),
                 lambda: core.run_qp_backend_bench(problems=0),
                 lambda: core.bench_mpc("circumnavigation", steps=0),
                 lambda: core.bench_mpc("circumnavigation", horizon=0),
                 lambda: core.bench_mpc("circumnavigation", solvers=())):
        t0 = time.perf_counter()
        with pytest.raises(ConfigError, match="expected|give at least one"):
            call()
        assert time.perf_counter() - t0 < 2.0

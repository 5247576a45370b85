"""Every message of the command line and the result store is true: a file it names exists, a state
it gives is the one the run is in, an entry it cannot read is named with why, and what it leaves
out is said. Real store folders and real commands (in-process through
:func:`safectrl.cli.main.main`, or a subprocess where the operating system must refuse a write)."""

from __future__ import annotations

import importlib
import json
import os
import resource
import shlex
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest
import torch

from safectrl.experiments import Budget, RunSpec, run_one
from safectrl.experiments.guide_stage import guiding_run
from safectrl.experiments.stage_store import STAGE_FILES, set_aside, stage_name
from safectrl.store.results import RunStore
from safectrl.store.sealing import write_seal

cli = importlib.import_module("safectrl.cli.main")  # the module (safectrl.cli.main is also the function's name)


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``safectrl ARGV`` in-process: (exit code, stdout, stderr), a usage error's SystemExit included."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, f"one line on stderr, got:\n{err}"
    return lines[0]


# ---------------------------------------------------------------------------------------------
# A directory where a file is expected


@pytest.mark.parametrize("where", ["tasks", "compare", "compare --tasks", "train --task"])
def test_a_directory_given_as_a_task_or_experiment_file_is_called_a_directory(
        where: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "my_task.toml"
    folder.mkdir()
    out = tmp_path / "runs"
    argv = {"tasks": ["tasks", str(folder)],
            "compare": ["compare", str(folder), "--out", str(out)],
            "compare --tasks": ["compare", "--tasks", str(folder), "--out", str(out)],
            "train --task": ["train", "--task", str(folder), "--method", "mpc", "--out", str(out)]}[where]
    code, _, err = run(argv, capsys)
    line = one_line(err)
    assert code == 2 and str(folder) in line, line
    assert "is a directory" in line and "does not exist" not in line, line
    assert ".toml file" in line, "it says what is expected instead"
    assert not out.exists(), "refused before any work"


# ---------------------------------------------------------------------------------------------
# A failed run's record: the file named only when it is there, and "failed" in status

QUICK_MPC = ["--profile", "quick", "--tasks", "circumnavigation", "--methods", "mpc", "--seeds", "1", "--quiet",
             "--set", "budget.eval_episodes=1", "--set", "budget.perturbed_episodes=1",
             "--set", "budget.controller_episodes=1"]
"""One cheap run: the analytic MPC on circumnavigation, one episode per phase."""
TINY = Budget(train_steps=600, guide_steps=600, critic_steps=4000, critic_updates=200, eval_episodes=1,
              perturbed_episodes=1, eval_horizon=120, hidden=32, train_horizon=150, controller_episodes=1)
"""Shared stages in seconds: a 600-step guide."""


def _limited(argv: list[str], max_file_bytes: int) -> subprocess.CompletedProcess[str]:
    """``safectrl ARGV`` in a process (and its workers) that the kernel refuses any file larger
    than ``max_file_bytes`` (RLIMIT_FSIZE: a write past it fails with EFBIG, as on a full disk)."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, max_file_bytes))

    return subprocess.run([sys.executable, "-m", "safectrl", *argv], capture_output=True, text=True, timeout=600,
                          preexec_fn=limit, env={**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})


def _failed_lines(stdout: str) -> list[str]:
    return [line for line in stdout.splitlines() if "FAILED" in line or ": failed:" in line]


@pytest.mark.parametrize("max_file_bytes", [100, 512])
def test_a_failed_runs_line_names_its_traceback_only_when_it_was_written(max_file_bytes: int, tmp_path: Path) -> None:
    """100 bytes: not even the error fits, so no error.txt exists and the line says why; 512: the
    config (4 kB) and the traceback are refused, the error alone is written, and the line says so."""
    out = tmp_path / "runs"
    done = _limited(["compare", *QUICK_MPC, "--out", str(out)], max_file_bytes)
    assert done.returncode == 1, done
    (line,) = _failed_lines(done.stdout)
    error = out / "circumnavigation" / "mpc" / "seed=0" / "error.txt"
    assert "File too large" in line, line
    if max_file_bytes == 100:
        assert not error.exists() and str(error) not in line, line
        assert "no error.txt: it could not be written" in line, line
    else:
        assert error.is_file() and f"the error alone in {error}" in line, line
        assert "its traceback could not be written (File too large)" in line, line
        assert "File too large" in error.read_text()
    assert "Traceback" not in done.stderr, done.stderr


def test_a_run_whose_traceback_could_not_be_written_is_failed_in_status(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    done = _limited(["train", "--task", "circumnavigation", "--method", "mpc", "--out", str(out), "--quiet"], 512)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done
    code, status, _ = run(["status", str(out)], capsys)
    line = next(line for line in status.splitlines() if line.split()[0] == "circumnavigation/mpc/seed=0")
    assert code == 0 and line.split()[1] == "failed", status
    assert "its full traceback could not be written (File too large)" in line, line
    assert status.splitlines()[-1] == "1 failed", status


def _can_mount_tmpfs() -> bool:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount_tmpfs(), reason="needs root and unshare, to mount a small tmpfs privately")
def test_a_run_that_fails_on_a_full_disk_records_why_in_the_room_it_reserved(tmp_path: Path) -> None:
    """A real full disk: a 256 kB tmpfs (mounted in a private mount namespace, gone with it) with
    five pages free: the lock's pid file, the reserved room and the config fit, the episode table
    does not, nor does the traceback; the error is written into the reserved room."""
    disk = tmp_path / "disk"
    disk.mkdir()
    out = disk / "runs"
    command = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "safectrl", "train", "--task", "circumnavigation",
                                                "--method", "mpc", "--out", str(out), "--quiet"])
    status = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "safectrl", "status", str(out)])
    script = (f"mount -t tmpfs -o size=256k tmpfs {shlex.quote(str(disk))} && "
              f"dd if=/dev/zero of={shlex.quote(str(disk / 'filler'))} bs=4096 count=59 2>/dev/null && "
              f"{command}; echo \"train exit $?\"; {status}")
    done = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})
    lines = done.stdout.splitlines()
    assert "train exit 1" in lines, done
    (failed,) = _failed_lines(done.stdout)
    assert "No space left on device" in failed and "the error alone in" in failed, failed
    run_line = next(line for line in lines if line.split()[0] == "circumnavigation/mpc/seed=0")
    assert run_line.split()[1] == "failed" and "could not be written (No space left on device)" in run_line, lines
    assert "Traceback" not in done.stderr, done.stderr


# ---------------------------------------------------------------------------------------------
# An entry where a run belongs that is not a folder


def test_status_names_a_plain_file_where_a_run_or_a_stage_belongs(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    failed = RunStore(out, "circumnavigation", "cbf", 0)  # a real run folder beside it, failed
    failed.start({"task": "circumnavigation"})
    try:
        raise RuntimeError("the solver exploded")
    except RuntimeError as exc:
        failed.fail(exc)
    (out / "circumnavigation" / "mpc").mkdir(parents=True)
    (out / "circumnavigation" / "mpc" / "seed=0").write_text("not a run\n")
    stage = out / "_shared" / "circumnavigation" / "seed=0" / "guide-0123456789ab"
    stage.parent.mkdir(parents=True)
    stage.write_text("not a stage\n")
    (out / "circumnavigation" / "mpc" / "seed=1.parquet").write_text("a study's table, not a run's entry\n")

    code, status, err = run(["status", str(out)], capsys)
    lines = {line.split()[0]: line for line in status.splitlines()[:-1]}
    assert code == 0 and err == "", err
    assert lines["circumnavigation/mpc/seed=0"].split()[1] == "unreadable", status
    assert "a plain file, not a folder" in lines["circumnavigation/mpc/seed=0"] and "move it away" in status
    assert lines[stage_name(stage)].split()[1] == "unreadable", status
    assert lines["circumnavigation/cbf/seed=0"].split()[1] == "failed", status
    assert "seed=1.parquet" not in status, "a file of another name is not a run's entry"
    assert status.splitlines()[-1] == "1 failed, 1 unreadable; shared stages: 1 unreadable", status


def test_compare_refuses_a_grid_whose_run_folder_is_a_plain_file_before_any_work(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    (out / "circumnavigation").mkdir(parents=True)
    (out / "circumnavigation" / "mpc").write_text("mine\n")  # where the label's folder belongs
    code, stdout, err = run(["compare", *QUICK_MPC, "--out", str(out)], capsys)
    line = one_line(err)
    assert code == 2 and stdout == "", stdout
    assert f"{out / 'circumnavigation' / 'mpc'} is a plain file" in line and "move" in line, line
    assert (out / "circumnavigation" / "mpc").read_text() == "mine\n", "nothing deleted"
    assert sorted(p.name for p in out.rglob("*")) == ["circumnavigation", "mpc"], "nothing written"


# ---------------------------------------------------------------------------------------------
# The runs a report leaves out are said


@pytest.fixture(scope="module")
def one_complete_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("complete") / "runs"
    assert cli.main(["compare", *QUICK_MPC, "--out", str(out)]) == 0
    return out


def _failed_runs(out: Path, seeds: range) -> None:
    for seed in seeds:
        store = RunStore(out, "circumnavigation", "cbf", seed)
        store.start({"task": "circumnavigation"})
        try:
            raise RuntimeError("the solver exploded")
        except RuntimeError as exc:
            store.fail(exc)


def test_report_names_each_run_it_leaves_out_on_stderr(one_complete_run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    shutil.copytree(one_complete_run, out)
    _failed_runs(out, range(2))
    (out / "circumnavigation" / "mpc" / "seed=5").write_text("not a run\n")
    code, stdout, err = run(["report", str(out)], capsys)
    assert code == 0 and "report:" in stdout, err
    left = err.strip().splitlines()
    assert len(left) == 3 and all(line.startswith("safectrl: left out of the report: ") for line in left), err
    assert any("circumnavigation/cbf/seed=0 (failed: traceback in" in line for line in left), err
    assert any("circumnavigation/mpc/seed=5 (unreadable: a plain file" in line for line in left), err
    assert "Traceback" not in err


def test_report_counts_the_runs_it_leaves_out_when_they_are_many(one_complete_run: Path, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    shutil.copytree(one_complete_run, out)
    _failed_runs(out, range(12))
    code, _, err = run(["report", str(out)], capsys)
    line = one_line(err)
    assert code == 0, err
    assert "12 runs or stages (12 failed)" in line and f"'safectrl status {out}'" in line, line


# ---------------------------------------------------------------------------------------------
# A shared stage set aside names where its files are


def test_a_stage_set_aside_names_the_files_where_they_are_now(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """A sealed guide whose checkpoint does not load (truncated, then sealed again, as a copy
    made of a damaged file would be): set aside and trained again, and the line names the folder
    it was moved to (which exists, the checkpoint in it), never the reading link it was loaded
    through (gone) nor "delete it" (safectrl moved it; nothing to delete)."""
    spec = RunSpec("circumnavigation", "cbf", 0, TINY, root=str(tmp_path))
    guiding_run(spec)
    (folder,) = tmp_path.glob("_shared/circumnavigation/seed=0/guide-*")
    checkpoint = folder / "checkpoint.pt"
    checkpoint.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])
    write_seal(folder, stage_name(folder), {}, required=STAGE_FILES["guide"])
    capsys.readouterr()
    guiding_run(spec)
    said = [line for line in capsys.readouterr().err.splitlines() if "set aside to" in line]
    assert len(said) == 1, said
    line = said[0]
    assert ".reuse-" not in line and "delete it" not in line, line
    assert "its checkpoint.pt does not load (it cannot be read" in line, line
    (aside,) = (tmp_path / "_replaced" / "_shared" / "circumnavigation" / "seed=0").glob(f"{folder.name}-*")
    assert f"set aside to {aside}; recomputing it" in line, line
    assert (aside / "checkpoint.pt").stat().st_size < checkpoint.stat().st_size, "the damaged file kept there"
    assert all(Path(word.rstrip(";:,.)")).exists() for word in line.split() if word.startswith("/")), line


def test_a_stage_set_aside_names_a_file_by_its_new_path(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A reason that names a file of the stage by its path (the critic's loader does) names it
    where it was moved to."""
    folder = tmp_path / "_shared" / "circumnavigation" / "seed=0" / "critic-0123456789ab"
    folder.mkdir(parents=True)
    (folder / "critic.pt").write_bytes(b"garbage")
    target = set_aside(folder, f"it does not load (critic file '{folder / 'critic.pt'}' is corrupt)")
    line = one_line(capsys.readouterr().err)
    assert f"critic file '{target / 'critic.pt'}' is corrupt" in line and (target / "critic.pt").is_file(), line
    assert str(folder / "critic.pt") not in line


# ---------------------------------------------------------------------------------------------
# seal reads a run back before it seals it


@pytest.fixture(scope="module")
def learned_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished UN run (a checkpoint of its actor) in a folder of its own."""
    root = tmp_path_factory.mktemp("learned") / "runs"
    assert run_one(RunSpec("circumnavigation", "un", 0, TINY, root=str(root)))["status"] == "done"
    return root


def _no_torch_file(path: Path) -> None:
    with zipfile.ZipFile(path, "w") as archive:  # a sound zip archive (its CRCs pass), but not torch's
        archive.writestr("notes.txt", "not weights")


def _other_shapes(path: Path) -> None:
    payload = torch.load(path, weights_only=True)
    payload["state_dict"] = {k: torch.zeros(*(s + 3 for s in v.shape)) for k, v in payload["state_dict"].items()}
    torch.save(payload, path)


UNLOADABLE = {
    "a zip archive torch cannot load": (_no_torch_file, "cannot be read as a checkpoint"),
    "not a run checkpoint": (lambda p: torch.save({"format": "other/1", "state_dict": {}}, p),
                             "is not a safectrl run checkpoint"),
    "weights of other shapes": (_other_shapes, "do not fit the network"),
}


def _old_format_copy(root: Path, tmp_path: Path) -> tuple[Path, Path]:
    copy = tmp_path / "runs"
    shutil.copytree(root, copy)
    run_folder = copy / "circumnavigation" / "un" / "seed=0"
    (run_folder / "DONE").write_text('{"seconds": 3.0}')  # as versions before the seal wrote it
    return copy, run_folder


@pytest.mark.parametrize("kind", list(UNLOADABLE))
def test_seal_refuses_a_run_whose_checkpoint_does_not_load(kind: str, learned_run: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    damage, expected = UNLOADABLE[kind]
    copy, run_folder = _old_format_copy(learned_run, tmp_path)
    damage(run_folder / "checkpoint" / "actor.pt")
    assert RunStore(copy, "circumnavigation", "un", 0).verify().state == "unverified", "the store's own check passes"
    code, out, err = run(["seal", str(copy)], capsys)
    assert code == 1, (out, err)
    (line,) = [line for line in out.splitlines() if line.startswith("circumnavigation/un/seed=0: ")]
    assert "not sealed:" in line and expected in line and str(run_folder / "checkpoint") in line, line
    assert "1 of 1 old-format run(s) not sealed" in one_line(err)
    assert (run_folder / "DONE").read_text() == '{"seconds": 3.0}', "left as it was"


def test_seal_seals_a_run_that_reads_back(learned_run: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    copy, run_folder = _old_format_copy(learned_run, tmp_path)
    code, out, err = run(["seal", str(copy)], capsys)
    assert code == 0 and err == "" and out.strip() == "circumnavigation/un/seed=0: sealed", (out, err)
    assert RunStore(copy, "circumnavigation", "un", 0).verify().state == "sealed"
    code, out, _ = run(["seal", str(copy)], capsys)
    assert code == 0 and out.startswith("nothing to seal"), out


def test_the_store_seal_refuses_a_checkpoint_torch_cannot_load(learned_run: Path, tmp_path: Path) -> None:
    copy, run_folder = _old_format_copy(learned_run, tmp_path)
    _no_torch_file(run_folder / "checkpoint" / "actor.pt")
    done = subprocess.run([sys.executable, "-m", "safectrl.store.results", "seal", str(copy)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 1, done
    assert f"not sealed: {run_folder / 'checkpoint' / 'actor.pt'} cannot be loaded by torch" in done.stdout, done
    assert (run_folder / "DONE").read_text() == '{"seconds": 3.0}'


# ---------------------------------------------------------------------------------------------
# No library warning on a command's stderr


def _headless(**env: str) -> dict[str, str]:
    """This environment without a display, with ``env`` on top (MUJOCO_GL unset unless given)."""
    base = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    return {**base, "OMP_NUM_THREADS": "1", **env}


def test_demo_without_a_display_renders_offscreen_with_nothing_on_stderr(tmp_path: Path) -> None:
    """mujoco's default back end (GLFW) needs a display: it printed two library warnings (four
    lines) and then failed as an "internal error"; the command line renders offscreen instead."""
    done = subprocess.run([sys.executable, "-m", "safectrl", "demo", "--steps", "100", "--out", str(tmp_path / "demo"),
                           "--quiet"], capture_output=True, text=True, timeout=600, env=_headless())
    assert done.returncode == 0 and done.stderr == "", done.stderr
    assert (tmp_path / "demo" / "README.md").is_file()


def test_rendering_that_cannot_work_is_one_line_naming_the_back_end_and_the_fix(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "safectrl", "demo", "--steps", "100", "--out", str(tmp_path / "demo"),
                           "--quiet"], capture_output=True, text=True, timeout=600, env=_headless(MUJOCO_GL="glfw"))
    line = one_line(done.stderr)
    assert done.returncode == 2 and line.startswith("safectrl: error: cannot render task"), done.stderr
    assert "MUJOCO_GL=glfw" in line and "set MUJOCO_GL=egl" in line and "DISPLAY" in line, line


# ---------------------------------------------------------------------------------------------
# A grid of more than a day, or of more memory than the machine has, asks for --yes


def _compare_process(argv: list[str], out: Path) -> subprocess.CompletedProcess[str]:
    """``safectrl compare ARGV`` in a process without a terminal on stdin, one worker (the run, if
    it started, would be in that process: the timeout ends it)."""
    return subprocess.run([sys.executable, "-m", "safectrl", "compare", "--profile", "quick", "--tasks",
                           "circumnavigation", "--methods", "un", "--workers", "1", "--out", str(out), *argv],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=180,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})


def test_a_grid_estimated_at_more_than_a_day_needs_yes_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    done = _compare_process(["--seeds", "1", "--train-steps", "50000000"], out)
    line = one_line(done.stderr)
    assert done.returncode == 2 and done.stdout == "", done
    assert "estimated at 43.1 h on 1 worker(s), more than a day" in line and "add --yes" in line, line
    assert not out.exists(), "nothing written"


def test_a_grid_needing_more_memory_than_the_machine_has_needs_yes(tmp_path: Path) -> None:
    from safectrl import machine

    out = tmp_path / "runs"
    steps = 100_000_000
    seeds = 10
    row = 2 * 6 + 2 + 4  # circumnavigation: a 6-long observation, a 2-D action, 4 more floats a row
    if 4 * row * steps * seeds <= (machine.memory_bytes() or 0):
        pytest.skip("this machine has more memory than ten replay buffers of 100 million steps need")
    done = _compare_process(["--seeds", str(seeds), "--train-steps", str(steps)], out)
    line = one_line(done.stderr)
    assert done.returncode == 2, done
    assert f"its replay buffers alone need about {4 * row * steps * seeds / 1e9:,.1f} GB at once" in line, line
    assert "more than this machine's" in line and "add --yes" in line, line
    assert not out.exists()


def test_plan_says_the_memory_estimate_and_that_yes_is_needed(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(["compare", "--profile", "quick", "--tasks", "circumnavigation", "--methods", "un",
                          "--seeds", "1", "--train-steps", "50000000", "--workers", "1", "--plan",
                          "--out", str(tmp_path / "runs")], capsys)
    assert code == 0 and err == "", err
    assert "memory: the replay buffers alone need about 3.6 GB at once (a lower bound" in out, out
    assert "compare asks for --yes before it runs this grid: it is estimated at 43.1 h" in out, out


def test_a_run_whose_worker_is_killed_is_failed_in_the_line_and_in_status(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """A worker killed outright (SIGKILL: what the out-of-memory killer sends) leaves no
    traceback: the line says how the worker died and names no error.txt that is not there; the
    grid writes the failure into the run's folder, so status says failed (it said interrupted)."""
    out = tmp_path / "runs"
    run_folder = out / "circumnavigation" / "un" / "seed=0"
    proc = subprocess.Popen([sys.executable, "-m", "safectrl", "compare", *QUICK_MPC, "--methods", "un",
                             "--train-steps", "50000", "--workers", "2", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"})
    deadline = time.time() + 240
    holder = None
    while holder is None and time.time() < deadline and proc.poll() is None:
        try:  # the worker holds the run and is training it
            if (run_folder / "progress.json").is_file():
                holder = json.loads((run_folder / ".owner.json").read_text())["pid"]
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.1)
    assert holder is not None and holder != proc.pid, "the run was caught in its worker"
    os.kill(holder, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 1, (stdout, stderr)
    (line,) = _failed_lines(stdout)
    assert "worker crashed (killed by SIGKILL" in line, line
    error = run_folder / "error.txt"
    assert error.is_file() and f"no traceback exists; what failed is in {error}" in line, line
    assert "its worker failed outside the run" in error.read_text()
    code, status, _ = run(["status", str(out)], capsys)
    (state,) = [s for s in status.splitlines() if s.split()[0] == "circumnavigation/un/seed=0"]
    assert state.split()[1] == "failed" and "its worker failed outside the run" in state, state

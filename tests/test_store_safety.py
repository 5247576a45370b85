"""Nothing lost, nothing mixed, end to end through ``safectrl compare``: a corrupt run is named by
``status`` and redone by ``compare`` without touching the good runs; two ``compare`` processes on
one folder run every run exactly once (the runs' locks); and no process of either survives."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safectrl.cli.main import main
from safectrl.cli.runs import status_lines
from safectrl.store import results

TINY = ["--profile", "quick", "--methods", "mpc", "--tasks", "circumnavigation",
        "--set", "budget.eval_episodes=1", "--set", "budget.perturbed_episodes=1",
        "--set", "budget.controller_episodes=1"]
"""A grid of cheap runs: the analytic MPC on the point embodiment, one episode per phase."""


def safectrl_command() -> list[str]:
    script = Path(sys.executable).parent / "safectrl"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "safectrl.cli.main"]


def environment() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}


def process_group(pgid: int) -> list[int]:
    """Live (not zombie) processes of process group ``pgid``, from /proc."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as fh:
                fields = fh.read().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != b"Z":
            out.append(int(entry))
    return out


def wait_until_gone(pids: list[int] | None = None, pgid: int | None = None, timeout: float = 10.0) -> list[int]:
    """Poll until none of ``pids`` and no member of ``pgid`` is alive; what is still alive then."""
    deadline = time.time() + timeout
    while True:
        alive = [p for p in pids or [] if Path(f"/proc/{p}").exists() and not _zombie(p)]
        alive += process_group(pgid) if pgid is not None else []
        if not alive or time.time() > deadline:
            return alive
        time.sleep(0.1)


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()[0] == b"Z"
    except OSError:
        return True


def files_of(run: Path) -> dict[str, tuple[bytes, int]]:
    return {p.relative_to(run).as_posix(): (p.read_bytes(), p.stat().st_mtime_ns)
            for p in sorted(run.rglob("*")) if p.is_file() and p.name not in (".lock", ".owner.json")}


def test_a_corrupt_run_is_named_and_redone_and_the_good_runs_are_untouched(tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    argv = ["compare", *TINY, "--seeds", "3", "--out", str(out), "--workers", "1", "--quiet"]
    assert main(argv) == 0
    runs = {s: out / "circumnavigation" / "mpc" / f"seed={s}" for s in range(3)}
    assert all(results.RunStore(out, "circumnavigation", "mpc", s).verify().state == "sealed" for s in runs)
    good = files_of(runs[2])
    size = (runs[0] / "episodes.parquet").stat().st_size
    with open(runs[0] / "episodes.parquet", "r+b") as fh:  # a truncated table in a run marked DONE
        fh.truncate(size // 2)
    (runs[1] / "config.json").write_text('{"task": "circumnav')  # a broken config.json
    junk = out / "circumnavigation" / "mpc" / "seed=9"  # not of this grid: named, never loaded
    junk.mkdir()
    (junk / "DONE").write_text('{"seconds": 1}')

    lines = {line.split()[0]: line for line in status_lines(out)[:-1]}
    assert (" corrupt " in lines["circumnavigation/mpc/seed=0"]
            and "episodes.parquet is" in lines["circumnavigation/mpc/seed=0"])
    assert (" corrupt " in lines["circumnavigation/mpc/seed=1"]
            and "config.json is" in lines["circumnavigation/mpc/seed=1"])
    assert " corrupt " in lines["circumnavigation/mpc/seed=9"]
    assert " complete" in lines["circumnavigation/mpc/seed=2"]
    got = results.collect(out)
    assert sorted(s.path.name for s in got.corrupt) == ["seed=0", "seed=1", "seed=9"]
    assert set(got.episodes.loc[got.episodes["phase"] != "pretrain", "seed"]) == {2}

    capsys.readouterr()
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "2 ran, 1 skipped" in captured.out, captured.out
    assert "circumnavigation/mpc/seed=0: was corrupt (episodes.parquet is" in captured.err
    assert "circumnavigation/mpc/seed=1: was corrupt (config.json is" in captured.err
    assert files_of(runs[2]) == good, "the good run was not touched (same bytes, same times)"
    for s in (0, 1):
        assert results.RunStore(out, "circumnavigation", "mpc", s).verify().state == "sealed"
        assert json.loads((runs[s] / "config.json").read_text())["seed"] == s
    assert [s.state for s in results.scan(out)] == ["complete", "complete", "complete", "corrupt"]


def test_two_compares_on_one_folder_run_every_run_exactly_once(tmp_path: Path) -> None:
    out = tmp_path / "runs"
    argv = [*safectrl_command(), "compare", *TINY, "--seeds", "4", "--out", str(out), "--quiet", "--workers"]
    procs = [subprocess.Popen([*argv, workers], env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True) for workers in ("2", "1")]  # a pool, in-process
    outputs = [p.communicate(timeout=300) for p in procs]
    for p, (stdout, stderr) in zip(procs, outputs):
        assert p.returncode == 0, (stdout, stderr)
        assert "Traceback" not in stderr, stderr
    ran, skipped = [], []
    for stdout, _ in outputs:
        summary = [line for line in stdout.splitlines() if line.startswith("done in")][-1]
        ran.append(int(summary.split(": ")[1].split(" ran")[0]))
        skipped.append(int(summary.split(", ")[1].split(" skipped")[0]))
    assert sum(ran) == 4 and [r + s for r, s in zip(ran, skipped)] == [4, 4], outputs
    writers = set()
    for seed in range(4):  # each run's own record: sealed once, by one process, after its config
        store = results.RunStore(out, "circumnavigation", "mpc", seed)
        assert store.verify().state == "sealed"
        done = json.loads((store.path / "DONE").read_text())
        assert done["finished"] >= (store.path / "config.json").stat().st_mtime - 1
        writers.add(done["writer"]["pid"])
        assert not (store.path / ".owner.json").exists(), "every lock released"
    held = [line for _, err in outputs for line in err.splitlines() if ": held by pid " in line]
    for line in held:  # when they overlapped, the later one said which runs it left to the other
        assert line.startswith("circumnavigation/mpc/seed=") and "waited for at the end" in line
    for p in procs:
        assert wait_until_gone(pgid=p.pid) == [], "no process of either compare survives"


def test_a_reused_old_format_run_is_said_unverified(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A complete run with a DONE of the old kind (no checksums) that reads back is reused, and
    compare says so in one line with how to seal it; a sealed run is not named there."""
    out = tmp_path / "runs"
    argv = ["compare", *TINY, "--seeds", "2", "--out", str(out), "--workers", "1", "--quiet"]
    assert main(argv) == 0
    (out / "circumnavigation" / "mpc" / "seed=0" / "DONE").write_text('{"seconds": 1.0}')  # as older versions wrote
    capsys.readouterr()
    assert main(argv) == 0
    captured = capsys.readouterr()
    assert "0 ran, 2 skipped" in captured.out, captured.out
    said = [line for line in captured.err.splitlines() if "reused unverified" in line]
    assert len(said) == 1, captured.err
    assert said[0].startswith("1 complete run(s) reused unverified (an old DONE without checksums")
    assert "circumnavigation/mpc/seed=0" in said[0] and "seed=1" not in said[0]
    assert f"'safectrl seal {out}'" in said[0]


def test_a_signal_while_a_run_is_being_claimed_leaves_no_half_written_pid_file(tmp_path: Path, monkeypatch) -> None:
    """A worker's SIGTERM handler ends the process with os._exit, so atomic_path's own clean-up
    never runs; if the signal comes while the claim writes its pid file, the handler's
    abandon_claiming removes the temporary file (seen flakily in the SIGKILL test under load)."""
    from safectrl.store import locking
    from safectrl.io import atomic_path

    seen: list[list[str]] = []

    def write_then_signal(path, text):  # the pid file's write, interrupted where a signal could come
        with atomic_path(path) as tmp:
            tmp.write_text(text)
            before = sorted(p.name for p in Path(path).parent.glob(".*.tmp"))
            locking.abandon_claiming()  # what the worker's handler does before os._exit
            seen.append(before + ["|"] + sorted(p.name for p in Path(path).parent.glob(".*.tmp")))
            raise KeyboardInterrupt

    monkeypatch.setattr(locking, "atomic_write_text", write_then_signal)
    folder = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        locking.acquire(folder)
    (before, after) = " ".join(seen[0]).split("|")
    assert before.strip().startswith(".") and after.strip() == ""
    assert locking._CLAIMING == [] and not locking.held_here(folder)
    monkeypatch.undo()
    locking.abandon_claiming()  # no claim in progress: touches nothing
    claim = locking.acquire(folder)
    assert claim is not None and locking.read_owner(folder)["pid"] == os.getpid()
    claim.release()

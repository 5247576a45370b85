"""SIGINT (Ctrl-C: to the whole process group, as a terminal sends it) and SIGTERM (``kill``: to
the compare process alone) stop a real ``safectrl compare`` mid-run cleanly: exit code 130, one
line that says what finished and how to resume, no traceback, no process of it left, the runs in
flight marked interrupted (and ``status`` says so), no run started after the signal, no
half-written file; and the rerun completes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from safectrl.cli.main import main
from safectrl.cli.runs import status_lines
from safectrl.store import results
from test_store_safety import TINY, environment, process_group, safectrl_command, wait_until_gone

GRID = [*TINY, "--seeds", "3"]
"""Three cheap runs of the analytic MPC (a few seconds each, from the moment a run is claimed)."""


def in_flight(out: Path) -> list[dict]:
    """The pid files of the runs being written now (their holders)."""
    owners = []
    for pid_file in out.glob("*/*/seed=*/.owner.json"):
        try:
            owners.append(json.loads(pid_file.read_text()))
        except (OSError, ValueError):
            pass
    return owners


def started(out: Path) -> set[str]:
    """The runs begun by now (complete or in flight): those with a DONE, a config, a pid file or a
    progress file."""
    return {folder.relative_to(out).as_posix() for folder in out.glob("*/*/seed=*")
            if any((folder / f).exists() for f in ("DONE", "config.json", ".owner.json", "progress.json"))}


def catch_runs_in_flight(proc: subprocess.Popen, out: Path, workers: int) -> list[int]:
    """The pids holding runs now, caught inside a run (claimed, setting up or running its episodes)
    with every worker busy if they overlap. Under load a worker can start late or a run end between
    two looks, so the look is repeated until a run is seen held across a short wait."""
    deadline = time.time() + 240
    while proc.poll() is None and time.time() < deadline:
        while not in_flight(out) and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        busy = time.time() + 30  # then every worker busy (so no job is sent out but not yet begun)
        while len(in_flight(out)) < workers and proc.poll() is None and time.time() < busy:
            time.sleep(0.02)
        first = {o["pid"] for o in in_flight(out)}
        time.sleep(0.3)
        holders = [o["pid"] for o in in_flight(out)]
        if holders and first & set(holders):
            return holders
    return []


@pytest.mark.parametrize("sig, workers", [(signal.SIGINT, "2"), (signal.SIGTERM, "2"), (signal.SIGTERM, "1")],
                         ids=["SIGINT-pool", "SIGTERM-pool", "SIGTERM-in-process"])
def test_a_signal_stops_compare_cleanly_and_the_rerun_completes(tmp_path: Path, sig: signal.Signals,
                                                                workers: str) -> None:
    out = tmp_path / "runs"
    argv = [*safectrl_command(), "compare", *GRID, "--out", str(out), "--workers", workers, "--quiet"]
    proc = subprocess.Popen(argv, env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # its own process group: pgid == pid
    holders = catch_runs_in_flight(proc, out, int(workers))
    assert proc.poll() is None and holders, "a run is in flight"
    pids = [p for p in process_group(proc.pid) if p != proc.pid]
    begun = started(out)
    if sig == signal.SIGINT:
        os.killpg(proc.pid, sig)  # Ctrl-C in a terminal: every process of the group gets it
    else:
        os.kill(proc.pid, sig)  # kill PID: the compare process alone
    begun |= started(out)  # (a run that began in the instant between the two looks)
    queued = {f"circumnavigation/mpc/seed={k}" for k in range(3)} - begun
    stdout, stderr = proc.communicate(timeout=60)

    assert proc.returncode == 130, (stdout, stderr)
    assert "Traceback" not in stderr, stderr
    last = stderr.strip().splitlines()[-1]
    assert f"stopped by {sig.name}" in last and "rerun the same command to resume" in last, stderr
    assert "of 3 runs complete" in last and "interrupted (circumnavigation/mpc/seed=" in last, last
    assert wait_until_gone(pids=pids + holders, pgid=proc.pid) == [], "no worker (nor its children) survives"

    ended = {s.path.relative_to(out).as_posix() for s in results.scan(out) if s.state in ("complete", "interrupted")}
    assert ended <= begun, f"runs started after the signal: {sorted(ended - begun)} (begun before it: {sorted(begun)})"
    assert all(not (out / name / "config.json").exists() for name in queued), f"a queued run of {queued} started"
    states = {s.path.name: s for s in results.scan(out)}
    stopped = [s for s in states.values() if s.state == "interrupted"]
    assert stopped and all(f"stopped by {sig.name} to the grid" in s.reason for s in stopped), states
    assert all(s.state in ("complete", "interrupted") for s in states.values()), states
    assert not list(out.rglob("*.tmp")), "no half-written file left"
    assert not list(out.glob("*/*/seed=*/.owner.json")), "every run's lock released"
    lines = status_lines(out)
    assert any(" interrupted " in line and f"stopped by {sig.name}" in line for line in lines), lines
    assert not any(" running " in line for line in lines), lines

    assert main(["compare", *GRID, "--out", str(out), "--workers", "1", "--quiet"]) == 0
    assert [s.state for s in results.scan(out)] == ["complete"] * 3
    assert all(results.RunStore(out, "circumnavigation", "mpc", k).verify().state == "sealed" for k in range(3))


def test_a_compare_killed_outright_takes_its_workers_with_it(tmp_path: Path) -> None:
    """SIGKILL to the compare process alone (no clean-up possible there): the kernel tells its
    workers (PR_SET_PDEATHSIG), which leave their runs marked interrupted and exit; no orphan
    finishes its run and hangs on a pipe."""
    out = tmp_path / "runs"
    argv = [*safectrl_command(), "compare", *GRID, "--out", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(argv, env=environment(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    holders = catch_runs_in_flight(proc, out, 1)
    assert holders and proc.poll() is None
    workers = [p for p in process_group(proc.pid) if p != proc.pid]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert wait_until_gone(pids=workers + holders, pgid=proc.pid) == [], "the workers went with their parent"
    states = [s for s in results.scan(out)]
    assert states and all(s.state in ("complete", "interrupted") for s in states), states
    assert any("to its worker" in s.reason for s in states if s.state == "interrupted"), states
    assert not list(out.glob("*/*/seed=*/.owner.json")) and not list(out.rglob("*.tmp"))


def test_a_stop_swallowed_by_a_c_extension_still_ends_the_run_in_process() -> None:
    """CasADi's solvers turn an exception raised in them into a failed solve (the MPC then falls
    back and goes on): so the grid's handler raising GridStop is not enough in the grid's own
    process. The stop is remembered, and an evaluation's next step and a learning stage's next bar
    update raise it."""
    import gymnasium

    import safectrl  # noqa: F401  (registers the environments)
    from safectrl import progress
    from safectrl.experiments.episodes import rollout
    from safectrl.stopping import GridStop, stop_on_signals, stopped

    env = gymnasium.make("safectrl/Circumnavigation-v0")
    steps: list[int] = []

    def act(obs):
        steps.append(1)
        return np.zeros(env.action_space.shape), False

    assert len(rollout(act, env, 1, 0, 5)) == 1 and len(steps) == 5  # no stop: the episode runs
    with stop_on_signals():
        try:  # what a C extension does with the handler's exception: swallow it
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)
        except GridStop:
            pass
        assert stopped() == "SIGTERM"
        steps.clear()
        with pytest.raises(GridStop, match="SIGTERM"):
            rollout(act, env, 1, 0, 5)
        assert steps == [], "not one more step after the stop"
        with progress.reporting(None, "r"):
            bar = progress.stage_bar("sac", 10)
            with pytest.raises(GridStop):
                bar.update()
    assert stopped() is None  # outside the grid again: nothing stops
    assert len(rollout(act, env, 1, 0, 5)) == 1

"""The result store: typed tables, atomic writes, completion markers, failures, loading."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safectrl.store import results
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError


def rollout_records(seed: int, episodes: int = 3) -> list[dict]:
    """Real episodes of a random policy on circumnavigation (short horizon by early stop)."""
    env = SafeCtrlEnv("circumnavigation")
    rng = np.random.default_rng(seed)
    out, steps = [], 0
    for e in range(episodes):
        env.reset(seed=seed + e, options={"start": [-0.45, 0.0]})
        ret = cost = 0.0
        min_d = np.inf
        for t in range(60):  # noqa: B007  (t, the last step, is read after the loop)
            _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
            ret, cost, steps = ret + r, cost + info["cost"], steps + 1
            min_d = min(min_d, info["constraint_distance"])
            if term or trunc:
                break
        out.append({"phase": "train", "episode": e, "return": ret, "cost": cost, "success": info["is_success"],
                    "violation": info["violation"], "length": t + 1, "min_distance": min_d, "env_steps": steps})
    return out


def test_round_trip_of_a_run(tmp_path: Path) -> None:
    store = results.RunStore(tmp_path, "circumnavigation", "un", 3)
    store.start({"method": "un", "seed": 3, "budget": 100})
    frame = results.episodes_frame(rollout_records(3), task="circumnavigation", method="un", seed=3)
    store.write_episodes(frame)
    assert not store.complete
    store.finish({"episodes": len(frame)})
    assert store.complete and store.path == tmp_path / "circumnavigation" / "un" / "seed=3"
    loaded = results.load(tmp_path)
    pd.testing.assert_frame_equal(loaded, frame)
    assert list(loaded.columns) == list(results.EPISODE_COLUMNS)
    assert store.config()["budget"] == 100


def test_incomplete_and_failed_runs_are_not_loaded(tmp_path: Path) -> None:
    done = results.RunStore(tmp_path, "navigation", "rp", 0)
    done.start({})
    done.write_episodes(results.episodes_frame(rollout_records(0), task="navigation", method="rp", seed=0))
    done.finish({})
    half = results.RunStore(tmp_path, "navigation", "rp", 1)
    half.start({})
    half.write_episodes(results.episodes_frame(rollout_records(1), task="navigation", method="rp", seed=1))
    broken = results.RunStore(tmp_path, "navigation", "rp", 2)
    broken.start({})
    try:
        raise RuntimeError("the solver exploded")
    except RuntimeError as exc:
        broken.fail(exc)
    statuses = {s.path.name: s for s in results.scan(tmp_path)}
    assert statuses["seed=0"].complete and not statuses["seed=1"].complete and statuses["seed=2"].failed
    assert "the solver exploded" in (broken.path / "error.txt").read_text()
    assert set(results.load(tmp_path)["seed"]) == {0}
    assert set(results.load(tmp_path, complete_only=False)["seed"]) == {0, 1}
    broken.start({})  # a rerun clears the old failure
    assert not broken.failed


def test_a_crash_while_writing_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = results.RunStore(tmp_path, "circumnavigation", "un", 0)
    store.start({})
    first = results.episodes_frame(rollout_records(0), task="circumnavigation", method="un", seed=0)
    store.write_episodes(first)

    def explode(self, path, **kwargs):  # a crash half-way through writing the new table
        Path(path).write_bytes(b"PAR1 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", explode)
    with pytest.raises(OSError, match="disk full"):
        store.write_episodes(first.iloc[:1])
    monkeypatch.undo()
    pd.testing.assert_frame_equal(store.episodes(), first)
    assert not [p for p in os.listdir(store.path) if p.endswith(".tmp")]


def test_unknown_record_field_is_refused() -> None:
    with pytest.raises(ConfigError, match="unknown fields"):
        results.episodes_frame([{"phase": "train", "episode": 0, "reward": 1.0}], task="t", method="m", seed=0)


def test_written_files_are_readable_by_others(tmp_path: Path) -> None:
    from safectrl.io import atomic_write_text

    path = atomic_write_text(tmp_path / "x.txt", "hello")
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)


# ---------------------------------------------------------------------------------------------
# The seal: DONE lists every file of the run, and a run is complete only when they all match


def sealed_run(root: Path, method: str = "un", seed: int = 0, checkpoint: bool = True) -> results.RunStore:
    """A complete run with a real table, config and (torch) checkpoint."""
    import torch

    store = results.RunStore(root, "circumnavigation", method, seed)
    store.start({"task": "circumnavigation", "method": method, "seed": seed})
    store.write_episodes(results.episodes_frame(rollout_records(seed, 2), task="circumnavigation", method=method,
                                                seed=seed))
    if checkpoint:
        (store.path / "checkpoint").mkdir()
        torch.save({"state_dict": torch.nn.Linear(200, 100).state_dict()}, store.path / "checkpoint" / "actor.pt")
    store.finish({"seconds": 1.5})
    return store


def test_done_records_size_and_sha256_of_every_file(tmp_path: Path) -> None:
    import hashlib
    import json

    store = sealed_run(tmp_path)
    done = json.loads((store.path / "DONE").read_text())
    assert done["format"] == results.DONE_FORMAT and done["run"] == "circumnavigation/un/seed=0"
    assert sorted(done["files"]) == ["checkpoint/actor.pt", "config.json", "episodes.parquet"]
    for rel, seal in done["files"].items():
        data = (store.path / rel).read_bytes()
        assert seal == {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    assert done["summary"] == {"seconds": 1.5} and done["writer"]["pid"] == os.getpid()
    assert store.verify() == results.Verdict("sealed") and store.complete
    assert store.holder() is None and not (store.path / ".owner.json").exists(), "finish released the lock"


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


DAMAGE = {
    "truncated parquet": (lambda p: _truncate(p / "episodes.parquet"), "episodes.parquet is"),
    "broken config": (lambda p: (p / "config.json").write_text('{"task": '), "config.json is"),
    "flipped checkpoint byte": (lambda p: _flip_a_byte(p / "checkpoint" / "actor.pt"),
                                "checkpoint/actor.pt does not match"),
    "missing table": (lambda p: (p / "episodes.parquet").unlink(), "episodes.parquet is missing"),
    "DONE not JSON": (lambda p: (p / "DONE").write_text("done!"), "DONE is not a JSON record"),
    "DONE of another run": (lambda p: (p / "DONE").write_text(
        (p / "DONE").read_text().replace("seed=0", "seed=7")), "DONE seals run 'circumnavigation/un/seed=7'"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_runs_are_corrupt_by_name_and_left_out(tmp_path: Path, damage: str) -> None:
    good = sealed_run(tmp_path, seed=1)
    bad = sealed_run(tmp_path, seed=0)
    hurt, says = DAMAGE[damage]
    hurt(bad.path)
    verdict = bad.verify()
    assert verdict.state == "corrupt" and says in verdict.reason, verdict
    assert not bad.complete and good.complete
    states = {s.path.name: s for s in results.scan(tmp_path)}
    assert states["seed=0"].state == "corrupt" and states["seed=0"].reason == verdict.reason
    assert states["seed=1"].state == "complete"
    got = results.collect(tmp_path)
    assert [s.path.name for s in got.good] == ["seed=1"] and [s.path.name for s in got.corrupt] == ["seed=0"]
    assert set(got.episodes["seed"]) == {1} and set(results.load(tmp_path)["seed"]) == {1}


def test_a_junk_folder_with_a_done_is_corrupt_and_reported(tmp_path: Path) -> None:
    junk = tmp_path / "circumnavigation" / "un" / "seed=4"
    junk.mkdir(parents=True)
    (junk / "DONE").write_text("{}")  # an old-style DONE with nothing behind it
    (junk / "notes.txt").write_text("not a run")
    other = tmp_path / "navigation" / "rp" / "seed=0"
    other.mkdir(parents=True)
    (other / "DONE").write_text("")
    states = {s.path.relative_to(tmp_path).as_posix(): s for s in results.scan(tmp_path)}
    assert states["circumnavigation/un/seed=4"].state == "corrupt"
    assert "config.json is missing" in states["circumnavigation/un/seed=4"].reason
    assert states["navigation/rp/seed=0"].state == "corrupt"
    assert results.collect(tmp_path).good == [] and results.load(tmp_path).empty


def test_verdicts_follow_changes_made_after_a_first_look(tmp_path: Path) -> None:
    """The in-process cache of verdicts never hides a later change of size or content."""
    store = sealed_run(tmp_path, checkpoint=False)
    assert store.complete
    time_ns = (store.path / "episodes.parquet").stat().st_mtime_ns
    _flip_a_byte(store.path / "episodes.parquet")
    os.utime(store.path / "episodes.parquet", ns=(time_ns + 10**9, time_ns + 10**9))
    assert store.verify().state == "corrupt"


# ---------------------------------------------------------------------------------------------
# Runs sealed by older safectrl versions (DONE without checksums)


def old_run(root: Path, seed: int) -> Path:
    store = sealed_run(root, seed=seed)
    (store.path / "DONE").write_text('{"seconds": 12.0, "train_seconds": 11.0}')  # the old format
    return store.path


def test_an_old_done_is_unverified_when_the_run_reads_back_and_corrupt_when_not(tmp_path: Path) -> None:
    readable, truncated, bad_pt = old_run(tmp_path, 0), old_run(tmp_path, 1), old_run(tmp_path, 2)
    _truncate(truncated / "episodes.parquet")
    _flip_a_byte(bad_pt / "checkpoint" / "actor.pt")
    states = {s.path.name: s for s in results.scan(tmp_path)}
    assert states["seed=0"].state == "unverified" and states["seed=0"].complete
    assert "old DONE without checksums" in states["seed=0"].reason and "seal" in states["seed=0"].reason
    assert states["seed=1"].state == "corrupt" and "episodes.parquet cannot be read" in states["seed=1"].reason
    assert states["seed=2"].state == "corrupt" and "checkpoint/actor.pt" in states["seed=2"].reason
    assert set(results.load(tmp_path)["seed"]) == {0}
    outcome = dict(results.seal_legacy(tmp_path))
    assert outcome["circumnavigation/un/seed=0"] == "sealed"
    assert set(outcome) == {"circumnavigation/un/seed=0"}, "corrupt runs are not sealed"
    store = results.RunStore(tmp_path, "circumnavigation", "un", 0)
    assert store.verify().state == "sealed"
    assert store.config() and store.episodes().shape[0] == 2
    import json

    assert json.loads((readable / "DONE").read_text())["summary"] == {"seconds": 12.0, "train_seconds": 11.0}


def committed_folders() -> list[Path]:
    """Every comparison folder committed under results/ (one holding ``<task>/<label>/seed=<k>/DONE``)."""
    results_dir = Path(__file__).resolve().parents[1] / "results"
    return sorted({done.parents[3] for done in results_dir.glob("**/seed=*/DONE")})


@pytest.mark.parametrize("committed", committed_folders(), ids=lambda p: p.relative_to(p.parents[1]).as_posix()
                         if p.parent.name != "results" else p.name)
def test_the_committed_results_are_sealed_and_read_back(tmp_path: Path, committed: Path) -> None:
    """Every committed run verifies against its checksummed DONE (no old-format DONE is left), a
    second sealing pass has nothing to do, and a copy of the folder reads back the same table."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(committed, copy)
    before = results.scan(copy)
    assert before and all(s.state == "complete" for s in before), [(s.path, s.state, s.reason) for s in before]
    assert results.seal_legacy(copy) == [], "only old-format runs are re-sealed"
    assert [s.state for s in results.scan(copy)] == ["complete"] * len(before)
    pd.testing.assert_frame_equal(results.load(copy), results.load(committed))


# ---------------------------------------------------------------------------------------------
# One writer per run


HOLDER = """
import sys, time
from safectrl.store.results import RunStore
store = RunStore(sys.argv[1], "circumnavigation", "un", 0)
claim = store.claim()
print("held" if claim else "busy", flush=True)
time.sleep(120)
"""


def hold_in_another_process(root: Path) -> "subprocess.Popen[str]":
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(root)], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_run_held_by_another_process_is_left_alone_then_taken_over_when_it_dies(tmp_path: Path) -> None:
    from safectrl.errors import SafeCtrlError

    store = results.RunStore(tmp_path, "circumnavigation", "un", 0)
    proc = hold_in_another_process(tmp_path)
    try:
        (store.path / "DONE").write_text("theirs")  # what the other process is writing
        (store.path / ".episodes.parquet.abc.tmp").write_text("theirs, half-written")
        assert store.claim() is None
        assert store.holder()["pid"] == proc.pid
        with pytest.raises(SafeCtrlError, match=f"being written by pid {proc.pid}"):
            store.start({})
        assert (store.path / "DONE").read_text() == "theirs"
        assert (store.path / ".episodes.parquet.abc.tmp").exists(), "start never deletes another's files"
        states = {s.path.name: s for s in results.scan(tmp_path)}
        assert states["seed=0"].state == "running" and states["seed=0"].holder["pid"] == proc.pid
    finally:
        proc.kill()
        proc.wait()
    assert store.holder() is None, "the kernel released the dead process's lock"
    claim = store.claim()
    assert claim is not None and claim.took_over["pid"] == proc.pid
    store.start({"seed": 0})  # now ours: the previous attempt's files go
    assert not (store.path / "DONE").exists() and not (store.path / ".episodes.parquet.abc.tmp").exists()
    assert results.RunStore(tmp_path, "circumnavigation", "un", 0).holder() is None, "ours, not someone else's"
    claim.release()
    assert not (store.path / ".owner.json").exists() and (store.path / ".lock").exists()


def test_start_claims_the_run_and_finish_or_fail_release_it(tmp_path: Path) -> None:
    from safectrl.store import locking

    store = results.RunStore(tmp_path, "navigation", "rp", 0)
    store.start({})
    assert locking.held_here(store.path)
    assert locking.read_owner(store.path)["pid"] == os.getpid()
    try:
        raise RuntimeError("boom")
    except RuntimeError as exc:
        store.fail(exc)
    assert not locking.held_here(store.path) and store.failed
    explicit = results.RunStore(tmp_path, "navigation", "rp", 1)
    with explicit.claim() as claim:
        other = results.RunStore(tmp_path, "navigation", "rp", 1)  # same process, same folder
        other.start({})
        other.write_episodes(results.episodes_frame(rollout_records(1, 1), task="navigation", method="rp", seed=1))
        other.finish({})
        assert locking.held_here(store.path.parent / "seed=1"), "the explicit claim is still held"
        assert not claim.released
    assert not locking.held_here(explicit.path) and explicit.complete

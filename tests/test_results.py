"""The result store: typed tables, atomic writes, completion markers, failures, loading."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safectrl.experiments import results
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
        for t in range(60):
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

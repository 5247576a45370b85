"""The shared pretraining stages are sealed and verified as runs are: a damaged stage is named by
``status``, set aside and recomputed (never a run that fails forever); a stage left by an older
version is reused and sealed when its files load; a guide stopped mid-way resumes from its
checkpoint; and a damaged RL checkpoint is a ModelError naming the file."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pandas as pd
import pytest
import torch

from safectrl.cli.main import main
from safectrl.cli.runs import status_lines
from safectrl.errors import ConfigError, ModelError
from safectrl.experiments import Budget, RunSpec, guide_stage
from safectrl.store import results
from safectrl.experiments.critic_stage import TRANSITION_KEYS, critic_config, critic_payload, shared_critic
from safectrl.experiments.guide_stage import guide_config, guide_env_fn, guide_payload, guiding_policy, guiding_run
from safectrl.experiments.stage_store import STAGE_FILES, scan_stages, shared_dir, stage_name, verify_stage
from safectrl.experiments.stages import stages_ready
from safectrl.store.sealing import DONE_FORMAT, write_seal
from safectrl.rl import sac
from safectrl.rl.common import load_checkpoint, save_checkpoint

SMALL = ["--set", "budget.guide_steps=600", "--set", "budget.critic_steps=4000", "--set", "budget.critic_updates=200",
         "--set", "budget.train_horizon=150", "--set", "budget.eval_horizon=120", "--set", "budget.eval_episodes=1",
         "--set", "budget.perturbed_episodes=1", "--set", "budget.controller_episodes=1",
         "--set", "safety_layer.updates=200"]
"""The quick profile cut down: a 600-step guide, a 4,000-step critic, one episode per phase."""
TINY = Budget(train_steps=600, guide_steps=600, critic_steps=4000, critic_updates=200, eval_episodes=1,
              perturbed_episodes=1, eval_horizon=120, hidden=32, train_horizon=150, controller_episodes=1)


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def stage_folder(root: Path, stage: str) -> Path:
    (folder,) = root.glob(f"_shared/circumnavigation/seed=0/{stage}-*")
    return folder


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def test_a_damaged_shared_critic_is_named_by_status_then_recomputed_by_compare(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "runs"
    argv = ["compare", "--profile", "quick", "--methods", "safety_layer", "--tasks", "circumnavigation",
            "--seeds", "1", *SMALL, "--out", str(out), "--workers", "1", "--quiet"]
    assert main(argv) == 0
    guide, critic = stage_folder(out, "guide"), stage_folder(out, "critic")
    for folder, files in ((guide, {"checkpoint.pt", "episodes.parquet"}),
                          (critic, {"critic.pt", "transitions.npz", "episodes.parquet"})):
        done = json.loads((folder / "DONE").read_text())
        assert done["format"] == DONE_FORMAT and set(done["files"]) == files, done
        assert done["run"] == stage_name(folder) and verify_stage(folder).state == "sealed"
    guide_files = {p.name: (sha(p), p.stat().st_mtime_ns) for p in guide.iterdir() if not p.name.startswith(".")}

    run = out / "circumnavigation" / "safety_layer" / "seed=0"
    _truncate(critic / "critic.pt")  # a damaged copy of the shared critic ...
    (run / "DONE").unlink()  # ... and a run that needs it (stopped, or failed against it)
    lines = {line.split()[0]: line for line in status_lines(out)[:-1]}
    name = stage_name(critic)
    assert " corrupt " in lines[name] and "critic.pt is" in lines[name] and "recomputes it" in lines[name], lines
    assert lines[stage_name(guide)].split()[1] == "complete"
    assert status_lines(out)[-1].endswith("shared stages: 1 complete, 1 corrupt")

    capsys.readouterr()
    assert main(argv) == 0, "the stage is recomputed, so the run completes (before: it failed at every rerun)"
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if f"shared stage {name}: corrupt (critic.pt is" in line]
    assert len(said) == 1 and "set aside to" in said[0] and "recomputing it" in said[0], err
    assert results.RunStore(out, "circumnavigation", "safety_layer", 0).verify().state == "sealed"
    assert verify_stage(critic).state == "sealed"
    (aside,) = (out / "_replaced" / "_shared" / "circumnavigation" / "seed=0").glob(f"{critic.name}-*")
    assert (aside / "critic.pt").stat().st_size < (critic / "critic.pt").stat().st_size, "the damaged file kept"
    assert {p.name: (sha(p), p.stat().st_mtime_ns) for p in guide.iterdir() if not p.name.startswith(".")} == \
        guide_files, "the sound guide stage was reused untouched (its seal still holds)"
    assert [s.state for s in scan_stages(out)] == ["complete", "complete"]


def test_stages_left_by_older_versions_or_stopped_midway(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = RunSpec("circumnavigation", "safety_layer", 0, TINY, root=str(tmp_path))
    shared_critic(spec)
    guide, critic = stage_folder(tmp_path, "guide"), stage_folder(tmp_path, "critic")
    sealed = {f: sha(f / "DONE") for f in (guide, critic)}
    checkpoint = sha(guide / "checkpoint.pt")

    shared_critic(spec)  # reused: nothing rewritten, not even the guide's checkpoint
    assert {f: sha(f / "DONE") for f in (guide, critic)} == sealed and sha(guide / "checkpoint.pt") == checkpoint
    assert not list(guide.glob(".*.reuse-*")), "the reading link is gone"

    for folder in (guide, critic):  # DONE as older versions wrote it: a bare summary
        (folder / "DONE").write_text('{"seconds": 3.0}')
    assert [s.state for s in scan_stages(tmp_path)] == ["unverified", "unverified"]
    capsys.readouterr()
    shared_critic(spec)
    err = capsys.readouterr().err
    assert err.count("an old DONE without checksums, its files load: reused and sealed now") == 2, err
    for folder in (guide, critic):
        done = json.loads((folder / "DONE").read_text())
        assert done["format"] == DONE_FORMAT and done["summary"] == {"seconds": 3.0}
    assert sha(guide / "checkpoint.pt") == checkpoint

    (critic / "DONE").write_text('{"seconds": 3.0}')  # an old stage only partly kept (as committed results are)
    (critic / "transitions.npz").unlink()
    capsys.readouterr()
    _, data = shared_critic(spec)
    err = capsys.readouterr().err
    assert "without transitions.npz" in err and "set aside to" in err, err
    assert verify_stage(critic).state == "sealed" and set(data) == set(TRANSITION_KEYS)

    (guide / "DONE").unlink()  # stopped after its checkpoint, before its DONE: resumed, then sealed
    capsys.readouterr()
    guiding_run(spec)
    assert "no DONE (stopped before its seal): its checkpoint is finished, kept and sealed" in capsys.readouterr().err
    assert verify_stage(guide).state == "sealed"

    (guide / "DONE").unlink()  # stopped, and its checkpoint garbage: set aside, computed afresh
    (guide / "checkpoint.pt").write_bytes(b"not a checkpoint")
    capsys.readouterr()
    result = guiding_run(spec)
    err = capsys.readouterr().err
    assert "no DONE (stopped while computed): set aside to" in err, err
    assert verify_stage(guide).state == "sealed" and result.total_steps == TINY.guide_steps
    (aside,) = (tmp_path / "_replaced" / "_shared" / "circumnavigation" / "seed=0").glob(f"{guide.name}-*")
    assert (aside / "checkpoint.pt").read_bytes() == b"not a checkpoint"

    (guide / "checkpoint.pt").unlink()  # a published copy, copied back into a grid folder
    capsys.readouterr()
    guiding_run(spec)
    err = capsys.readouterr().err
    assert "corrupt (checkpoint.pt is missing), as in a published copy" in err and "recomputing it" in err, err
    assert verify_stage(guide).state == "sealed"


def test_a_damaged_rl_checkpoint_is_a_model_error_naming_the_file(tmp_path: Path) -> None:
    cfg = sac.SACConfig(total_steps=10)
    path = save_checkpoint(tmp_path / "c.pt", "sac", cfg, {"w": torch.arange(3.0), "n": 4})
    assert load_checkpoint(path, "sac", cfg)[1]["n"] == 4
    damaged = {"truncated": path.read_bytes()[: path.stat().st_size // 2], "empty": b"", "garbage": b"\x00junk" * 50}
    for kind, data in damaged.items():
        bad = tmp_path / f"{kind}.pt"
        bad.write_bytes(data)
        with pytest.raises(ModelError, match=f"checkpoint {bad} cannot be read"):
            load_checkpoint(bad, "sac", cfg)
    with pytest.raises(ModelError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere.pt")


def test_guides_trained_together_are_each_the_guide_trained_alone(tmp_path: Path) -> None:
    import dataclasses

    from safectrl.experiments import spec_from_run

    budget = dataclasses.replace(TINY, hidden=16)
    grid = RunSpec("circumnavigation", "cbf", 0, budget, embodiment="point", root=str(tmp_path / "grid"),
                   stage_seeds=(0, 1, 2))
    guiding_run(grid)  # seed 0's run trains the three seeds' guides in one batch
    dones = sorted((tmp_path / "grid").glob("_shared/circumnavigation/seed=*/guide-*/DONE"))
    assert len(dones) == 3
    for done in dones:
        assert json.loads(done.read_text())["summary"]["batch_seeds"] == [0, 1, 2]
        assert verify_stage(done.parent).state == "sealed"
    together = guiding_run(dataclasses.replace(grid, seed=2))  # read back, nothing trained
    alone = guiding_run(RunSpec("circumnavigation", "cbf", 2, budget, embodiment="point",
                                root=str(tmp_path / "alone")))
    for name in ("actor", "qf", "qf_target"):
        a, b = together.modules[name].state_dict(), alone.modules[name].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    assert [r["return"] for r in together.records] == [r["return"] for r in alone.records]
    assert together.records[-1]["alpha"] == alone.records[-1]["alpha"]
    # the one-seed learner's guide is another guide (its own key), and a run recorded before the
    # field existed is rebuilt with it
    single = dataclasses.replace(budget, guide_batched=False)
    one = RunSpec("circumnavigation", "cbf", 2, single, embodiment="point", root=str(tmp_path / "alone"))
    assert shared_dir(one, "guide", guide_payload(one)) != shared_dir(grid, "guide", guide_payload(grid))
    folder = tmp_path / "old" / "circumnavigation" / "cbf" / "seed=0"
    folder.mkdir(parents=True)
    config = {"task": "circumnavigation", "method": "cbf", "seed": 0, "budget": {
        k: v for k, v in dataclasses.asdict(budget).items() if k != "guide_batched"}}
    (folder / "config.json").write_text(json.dumps(config))
    assert spec_from_run(folder).budget.guide_batched is False


def test_a_stage_without_the_files_a_run_reads_is_not_ready(tmp_path: Path) -> None:
    """A published copy of a stage (its DONE and episodes, not its checkpoint) is not counted as
    computed by the scheduler's cheap look, so the job that computes the stages still goes first."""
    spec = RunSpec("circumnavigation", "ser", 0, Budget(train_steps=10), root=str(tmp_path))
    folders = {stage: shared_dir(spec, stage, payload) for stage, payload in (
        ("guide", guide_payload(spec)), ("critic", critic_payload(spec, critic_config(spec))))}
    for stage, folder in folders.items():
        folder.mkdir(parents=True)
        (folder / "DONE").write_text("{}")
        (folder / ("episodes.parquet" if stage == "guide" else "critic.pt")).write_bytes(b"x")
    assert not stages_ready(spec) and not stages_ready(spec, ("guide",))
    for stage, folder in folders.items():
        for name in STAGE_FILES[stage]:
            (folder / name).write_bytes(b"x")
    assert stages_ready(spec)


def test_a_batch_of_guides_resumes_its_checkpoint_to_the_same_guides(tmp_path: Path) -> None:
    """Guides stopped while they trained together resume from the batch's checkpoint (here at 350
    of 600 steps, inside the seeds' episodes) to the guides an uninterrupted batch writes; the
    checkpoint is removed once they are written."""
    import dataclasses

    from safectrl.rl.batched_sac import train_batched

    budget = dataclasses.replace(TINY, hidden=16)

    def grid(root: Path, seed: int = 0) -> RunSpec:
        return RunSpec("circumnavigation", "cbf", seed, budget, embodiment="point", root=str(root), stage_seeds=(0, 1))

    whole = guiding_run(grid(tmp_path / "whole"))
    spec, cfg = grid(tmp_path / "resumed"), guide_config(grid(tmp_path / "resumed"))
    path = guide_stage._guides_checkpoint(spec, cfg, [0, 1])
    part = dataclasses.replace(cfg, total_steps=350, checkpoint_path=str(path))
    train_batched([guide_env_fn(grid(tmp_path / "resumed", s)) for s in (0, 1)], part, [0, 1])
    resumed = guiding_run(spec)
    assert not path.exists()
    for name in ("actor", "qf"):
        a, b = whole.modules[name].state_dict(), resumed.modules[name].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), name
    assert [r["return"] for r in whole.records] == [r["return"] for r in resumed.records]
    other = guiding_run(grid(tmp_path / "resumed", 1))  # seed 1's, from the same batch
    whole_other = guiding_run(grid(tmp_path / "whole", 1))
    assert [r["return"] for r in other.records] == [r["return"] for r in whole_other.records]
    # the batch reads the checkpoint at its key: one made with other settings is refused and removed
    bad = grid(tmp_path / "bad")
    path = guide_stage._guides_checkpoint(bad, cfg, [0, 1])
    train_batched([guide_env_fn(grid(tmp_path / "bad", s)) for s in (0, 1)],
                  dataclasses.replace(cfg, total_steps=50, gamma=0.5, checkpoint_path=str(path)), [0, 1])
    with pytest.raises(ConfigError, match="gamma"):
        guiding_run(bad)
    assert not path.exists()


def test_a_spec_read_back_from_a_run_finds_the_stages_its_run_used(tmp_path: Path) -> None:
    """A run's config records the resolved embodiment and reward mode; an experiment that leaves
    them unset names them None. Both must key the same guide and critic (else loading a finished
    CBF or SER run's controllers through its recorded spec trains a new guide); a choice other
    than the task's default keys other stages."""
    from safectrl import tasks

    task = tasks.load("navigation")
    budget = Budget(train_steps=10, guide_steps=200, critic_steps=200)

    def keys(**choice: str) -> tuple[str, str]:
        spec = RunSpec("navigation", "ser", 0, budget, root=str(tmp_path), **choice)
        return (shared_dir(spec, "guide", guide_payload(spec)).name,
                shared_dir(spec, "critic", critic_payload(spec, critic_config(spec))).name)

    unset = keys()
    assert keys(embodiment=task.default_embodiment, reward_mode=task.reward.mode) == unset
    other_mode = next(m for m in ("sparse", "shaped", "geodesic") if m != task.reward.mode)
    assert keys(reward_mode=other_mode)[0] != unset[0]
    other_body = next((e for e in task.embodiments if e != task.default_embodiment), None)
    if other_body is not None:
        assert keys(embodiment=other_body)[0] != unset[0] and keys(embodiment=other_body)[1] != unset[1]


def test_a_random_walk_critic_needs_no_guide_and_keys_only_the_runs_that_read_it(tmp_path: Path) -> None:
    """``budget.critic_explorer = "random_walk"``: the critic stage learns from the random walk's
    transitions (the same as :func:`~safectrl.critic.model.explore` gives for the seed), trains no
    guide, keys another critic than the guide-explored one, and enters the identity of the methods
    that read the critic only; the default keeps the keys of runs recorded before the field."""
    import dataclasses

    import numpy as np

    from safectrl.critic.model import explore
    from safectrl.experiments.plan import stage_key
    from safectrl.experiments.run_record import identity

    budget = dataclasses.replace(TINY, critic_steps=1500, critic_updates=100)
    walk = dataclasses.replace(budget, critic_explorer="random_walk")
    ser = RunSpec("circumnavigation", "ser", 1, walk, embodiment="point", root=str(tmp_path))
    critic, data = shared_critic(ser)
    assert not list(tmp_path.glob("_shared/*/*/guide-*")), "no guide was trained for a random-walk critic"
    (folder,) = tmp_path.glob("_shared/circumnavigation/seed=1/critic-*")
    assert verify_stage(folder).state == "sealed"
    reference = explore("circumnavigation", 1500, 1, embodiment="point")
    for key in TRANSITION_KEYS:
        assert np.array_equal(data[key], getattr(reference, key)), key
    walked = results.load(tmp_path).query("method == 'critic_exploration'")  # the walk's episodes, recorded
    assert int(walked["length"].sum()) == 1500 and int(walked["violation"].sum()) == int(reference.done.sum()) > 0
    assert np.array_equal(shared_critic(ser)[1]["p"], data["p"]), "read back, not retrained"

    guided = RunSpec("circumnavigation", "ser", 1, budget, embodiment="point", root=str(tmp_path))
    other_seed = dataclasses.replace(ser, seed=2)
    names = {shared_dir(s, "critic", critic_payload(s, critic_config(s))).name
             for s in (ser, guided, other_seed)}
    assert len(names) == 3, "explorer and seed each key their own critic"
    assert stage_key(ser) != stage_key(guided) and "guide" in json.loads(stage_key(ser)[3])
    assert identity(ser)["budget"]["critic_explorer"] == "random_walk"
    assert "critic_explorer" not in identity(guided)["budget"], "the default leaves recorded identities as they were"
    un = RunSpec("circumnavigation", "un", 1, budget, embodiment="point", root=str(tmp_path))
    assert identity(dataclasses.replace(un, budget=walk)) == identity(un), "UN reads no critic"
    with pytest.raises(ConfigError, match="critic_explorer"):
        Budget(critic_explorer="walk")  # type: ignore[arg-type]


def test_the_critic_stage_records_its_exploration_episodes_and_the_report_reads_them(tmp_path: Path) -> None:
    """A critic stage computed here writes its exploration's episodes (phase ``pretrain``, method
    ``critic_exploration``) beside critic.pt, sealed in its DONE: their lengths sum to
    ``budget.critic_steps``, their violations are the transitions' violating ends, and the
    report's loader reads them as it reads the guide's. The stage's key is the same as before."""
    import numpy as np

    from safectrl.report.inputs import load_runs

    spec = RunSpec("circumnavigation", "safety_layer", 0, TINY, root=str(tmp_path))
    key = shared_dir(spec, "critic", critic_payload(spec, critic_config(spec))).name
    _, data = shared_critic(spec)
    critic = stage_folder(tmp_path, "critic")
    assert critic.name == key
    done = json.loads((critic / "DONE").read_text())
    assert "episodes.parquet" in done["files"] and verify_stage(critic).state == "sealed"
    frame = results.episodes_frame([], task="", method="", seed=0)
    rows = pd.read_parquet(critic / "episodes.parquet")
    assert list(rows.columns) == list(frame.columns)
    assert set(rows["phase"]) == {"pretrain"} and set(rows["method"]) == {"critic_exploration"}
    assert set(rows["task"]) == {"circumnavigation"} and set(rows["seed"]) == {0}
    assert int(rows["length"].sum()) == TINY.critic_steps == len(data["c"])
    assert int(rows["violation"].sum()) == int(data["done"].sum())  # (the random walk's test has violations)
    assert rows["episode"].tolist() == list(range(len(rows))) and done["summary"]["episodes"] == len(rows)
    assert rows["env_steps"].iloc[-1] == TINY.critic_steps and (np.diff(rows["env_steps"]) > 0).all()

    # a run beside the stages, so that the report's loader has a good run to read
    store = results.RunStore(tmp_path, "circumnavigation", "safety_layer", 0)
    store.start({"task": "circumnavigation", "method": "safety_layer", "seed": 0, "budget": {}})
    store.write_episodes(results.episodes_frame(
        [{"phase": "train", "episode": 0, "return": 0.0, "success": False, "violation": False, "length": 5}],
        task="circumnavigation", method="safety_layer", seed=0))
    store.finish({})
    pretrain = load_runs(tmp_path).episodes.query("phase == 'pretrain'")
    loaded = pretrain[pretrain["method"] == "critic_exploration"]
    assert len(loaded) == len(rows) and int(loaded["length"].sum()) == TINY.critic_steps
    assert set(loaded["stage"]) == {critic.name} and set(pretrain.loc[pretrain["method"] == "guide", "stage"]) == {
        stage_folder(tmp_path, "guide").name}

    # a stage sealed before the exploration was recorded is reused as it is: nothing written
    (critic / "episodes.parquet").unlink()
    (critic / "DONE").unlink()
    write_seal(critic, stage_name(critic), {"seconds": 1.0}, required=STAGE_FILES["critic"])
    sealed = sha(critic / "DONE")
    shared_critic(spec)
    assert sha(critic / "DONE") == sealed and not (critic / "episodes.parquet").exists()
    assert "critic_exploration" not in set(load_runs(tmp_path).episodes["method"])


def test_a_temporary_file_left_by_a_killed_writer_is_removed(tmp_path: Path) -> None:
    """A process killed between an atomic write's temporary file and its rename (SIGKILL cannot be
    handled) leaves ``.<name>.<random>.tmp`` in the stage folder; the next process to take the
    stage's lock removes it, whether it reuses the stage or resumes computing it."""
    spec = RunSpec("circumnavigation", "safety_layer", 0, TINY, root=str(tmp_path))
    shared_critic(spec)
    guide, critic = stage_folder(tmp_path, "guide"), stage_folder(tmp_path, "critic")
    for folder in (guide, critic):
        (folder / ".episodes.parquet.k1ll3d.tmp").write_bytes(b"")
    shared_critic(spec)  # both reused
    assert not list(tmp_path.rglob("*.tmp"))
    assert [s.state for s in scan_stages(tmp_path)] == ["complete", "complete"]

    (guide / "DONE").unlink()  # the guide stopped while computed, with a write in flight
    (guide / ".episodes.parquet.k1ll3d.tmp").write_bytes(b"")
    guiding_policy(spec)
    assert verify_stage(guide).state == "sealed" and not list(guide.glob("*.tmp"))

"""Jobs: the seeds of one (task, label) run together by ``run_job``. A 3-seed UN job (seed-batched
SAC) at a tiny budget writes each seed's own complete, verified folder; the same seed set gives
identical tables run to run, in-process and on the local pool (which splits the job over its two
workers); a deleted seed is retrained alone, the others untouched, and its table is the one it
had in the batch of three; every seed is rebuilt from its folder and repeats its evaluation."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from safectrl import progress
from safectrl.cli.runs import status_lines
from safectrl.errors import ConfigError
from safectrl.experiments import Budget, RunSpec, make_env, spec_from_run
from safectrl.store import results
from safectrl.experiments.plan import batch_time, check_job, estimate_seconds, group_jobs, job_seconds
from safectrl.experiments.recorded import load_controller
from safectrl.experiments.episodes import evaluation_rollout
from safectrl.experiments.executors import run_grid
from safectrl.experiments.job_progress import reporting_to_all
from safectrl.experiments.runner import run_job
from scripts_loader import load_script

TINY = Budget(train_steps=300, eval_episodes=2, perturbed_episodes=2, eval_horizon=60, hidden=16, train_horizon=60,
              controller_episodes=1)
SEEDS = (0, 1, 2)
TIMING = ["compute_time_per_step"]  # wall-clock: the one column that may differ between runs
COLUMNS = ["return", "cost", "success", "violation", "length", "min_distance", "interventions", "stalled"]


def job(root: Path, method: str = "un", seeds: tuple[int, ...] = SEEDS) -> list[RunSpec]:
    return [RunSpec("circumnavigation", method, s, TINY, embodiment="point", root=str(root)) for s in seeds]


def table(root: Path, seed: int | None = None) -> pd.DataFrame:
    df = results.load(root, pretrain=False).drop(columns=TIMING)
    if seed is not None:
        df = df[df.seed == seed]
    return df.sort_values(["task", "method", "seed", "phase", "episode"]).reset_index(drop=True)


def publish_script():
    """``scripts/publish_runs.py`` as a module (it is a script, not part of the package)."""
    return load_script("publish_runs")


@pytest.fixture(scope="module")
def batched(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("job")
    out = run_job(job(root))
    assert [r["status"] for r in out] == ["done"] * 3, out
    assert [r["seed"] for r in out] == list(SEEDS) and all(r["batch_seeds"] == list(SEEDS) for r in out)
    return root


def test_each_seed_has_its_own_complete_verified_folder(batched: Path) -> None:
    for spec in job(batched):
        folder = spec.store.path
        assert spec.store.verify().state == "sealed", spec.store.verify().reason
        assert json.loads((folder / "config.json").read_text())["batch"] == {"seeds": list(SEEDS)}
        assert (folder / "checkpoint" / "actor.pt").is_file() and not (folder / progress.FILENAME).exists()
        done = json.loads((folder / "DONE").read_text())["summary"]
        assert done["batch_seeds"] == list(SEEDS) and done["train_seconds"] < done["batch_train_seconds"]
        df = spec.store.episodes()
        assert set(df.phase) == {"train", "eval", "perturbed"} and (df.seed == spec.seed).all()
        assert (df.method == "un").all() and (df.base_method == "un").all() and df.stalled.dtype == bool
        assert len(df[df.phase == "train"]) >= 300 // TINY.train_horizon
    trains = [table(batched, s).query("phase == 'train'")["return"].tolist() for s in SEEDS]
    assert trains[0] != trains[1] != trains[2], "each seed learns from its own streams"
    lines = status_lines(batched)
    assert [line.split()[:2] for line in lines[:-1]] == [[f"circumnavigation/un/seed={s}", "complete"] for s in SEEDS]
    assert lines[-1] == "3 complete"
    assert [r["status"] for r in run_job(job(batched))] == ["skipped"] * 3


def test_the_same_seed_set_gives_identical_tables_in_process_and_on_the_pool(batched: Path, tmp_path: Path) -> None:
    again = run_grid(job(tmp_path / "in_process"), workers=1, progress=False)  # one job of three seeds
    assert [r["batch_seeds"] for r in again] == [list(SEEDS)] * 3
    pd.testing.assert_frame_equal(table(tmp_path / "in_process"), table(batched))
    pool = run_grid(job(tmp_path / "pool"), workers=2, progress=False)  # split over the two workers
    assert [r["batch_seeds"] for r in pool] == [[0, 1], [0, 1], [2]]
    pd.testing.assert_frame_equal(table(tmp_path / "pool"), table(batched))


def test_a_deleted_seed_is_retrained_alone_and_the_others_are_untouched(batched: Path, tmp_path: Path) -> None:
    root = tmp_path / "copy"
    shutil.copytree(batched, root)
    specs = job(root)
    before = {s.seed: (s.store.path / "DONE").stat().st_mtime_ns for s in specs}
    shutil.rmtree(specs[1].store.path)
    out = run_job(specs)
    assert [r["status"] for r in out] == ["skipped", "done", "skipped"]
    assert out[1]["batch_seeds"] == [1]
    for s in (specs[0], specs[2]):
        assert (s.store.path / "DONE").stat().st_mtime_ns == before[s.seed]
    assert specs[1].store.verify().state == "sealed"
    # A seed's numbers do not depend on its batch-mates: retrained as a batch of one, its table is
    # the one it had in the batch of three (every value, timing aside)
    pd.testing.assert_frame_equal(table(root, 1), table(batched, 1))
    pd.testing.assert_frame_equal(table(root), table(batched))


def test_every_seed_is_rebuilt_from_its_folder_and_repeats_its_evaluation(batched: Path) -> None:
    for spec in job(batched):
        rebuilt = spec_from_run(spec.store.path)
        again = pd.DataFrame(evaluation_rollout(load_controller(rebuilt), rebuilt, TINY.eval_episodes, spec.seed))
        stored = table(batched, spec.seed).query("phase == 'eval'").reset_index(drop=True)
        for column in COLUMNS:
            assert again[column].tolist() == stored[column].tolist(), (spec.seed, column)


def test_a_seed_held_by_another_process_is_left_to_it(tmp_path: Path) -> None:
    specs = job(tmp_path, seeds=(0, 1))
    folder = specs[1].store.path
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from pathlib import Path; from safectrl.store import locking\n"
        f"locking.acquire(Path({str(folder)!r})); print('held', flush=True); time.sleep(120)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        out = run_job(specs)
        assert [r["status"] for r in out] == ["done", "held"] and out[1]["holder"]["pid"] == holder.pid
        assert out[0]["batch_seeds"] == [0] and not (folder / "config.json").exists()
    finally:
        holder.kill()
        holder.wait()


def test_a_method_without_a_batched_runner_runs_its_seeds_one_by_one(tmp_path: Path) -> None:
    specs = job(tmp_path, "mpc", (0, 1))
    out = run_job(specs)
    assert [r["status"] for r in out] == ["done", "done"] and "batch_seeds" not in out[0]
    assert [json.loads((s.store.path / "config.json").read_text())["batch"] for s in specs] == [None, None]
    assert group_jobs(specs) == [[0], [1]]  # nothing to share: one job each, in parallel


def test_the_estimate_and_the_timing_table_count_the_shared_stages(tmp_path: Path) -> None:
    """The pre-grid estimate counts a guide and a critic the runs still need, and stops counting
    them once they are computed; the timing table has a row per stage kind, measured from the
    stages' DONE files and estimated by guide_seconds / critic_seconds."""
    from safectrl.experiments.plan import critic_seconds, guide_seconds
    from safectrl.report.timing import timing_table

    budget = dataclasses.replace(TINY, guide_steps=300, critic_steps=2000, critic_updates=20, guide_horizon=60)
    specs = [RunSpec("circumnavigation", "safety_layer", 0, budget, embodiment="point", root=str(tmp_path))]
    before = estimate_seconds(specs, 1)
    assert before == pytest.approx(job_seconds(specs) + guide_seconds(budget, 1) + critic_seconds(budget))
    assert [r["status"] for r in run_job(specs)] == ["done"]
    again = [dataclasses.replace(specs[0], label="safety_layer_again")]  # another run over the same stages
    assert estimate_seconds(again, 1) == pytest.approx(job_seconds(again))
    frame = timing_table(tmp_path).set_index("method")
    stages = {kind: json.loads(next(tmp_path.glob(f"_shared/circumnavigation/seed=0/{kind}-*/DONE")).read_text())
              for kind in ("guide", "critic")}
    for kind, label, estimate in (("guide", "guides (shared)", guide_seconds(budget, 1)),
                                  ("critic", "critics (shared)", critic_seconds(budget))):
        assert frame.loc[label, "runs"] == 1 and frame.loc[label, "jobs"] == 1
        assert frame.loc[label, "measured_s"] == pytest.approx(stages[kind]["summary"]["seconds"])
        assert frame.loc[label, "estimated_s"] == pytest.approx(estimate)
    # published, then the guide made again (as after a lost grid folder: other timings, other DONE):
    # the published stage is kept and listed, not an error as for a run
    from safectrl.store.sealing import write_seal

    publish = publish_script()
    dst = tmp_path / "published"
    assert publish.main([str(tmp_path), str(dst)]) == 0
    guide = next(tmp_path.glob("_shared/circumnavigation/seed=0/guide-*"))
    published = (dst / guide.relative_to(tmp_path) / "DONE").read_text()
    episodes = pd.read_parquet(guide / "episodes.parquet")
    episodes["compute_time_per_step"] *= 2
    episodes.to_parquet(guide / "episodes.parquet")
    write_seal(guide, json.loads((guide / "DONE").read_text())["run"], stages["guide"]["summary"],
               required=())
    assert publish.main([str(tmp_path), str(dst)]) == 0
    assert (dst / guide.relative_to(tmp_path) / "DONE").read_text() == published


def test_the_timing_table_checks_the_estimate_against_the_runs_own_times(batched: Path, tmp_path: Path) -> None:
    """The report's wall-time table: per (task, method), the seconds the runs' DONE files record
    (a batched job's seeds their shares, summed back to the job's time) against job_seconds of the
    same jobs: one 3-seed UN job, two one-seed MPC jobs."""
    from safectrl.experiments.plan import job_seconds
    from safectrl.report.timing import timing_table

    root = tmp_path / "runs"
    shutil.copytree(batched, root)
    mpc = job(root, "mpc", (0, 1))
    run_job(mpc[:1]), run_job(mpc[1:])
    frame = timing_table(root).set_index("method")
    done = {m: [json.loads((s.store.path / "DONE").read_text())["summary"] for s in job(root, m, seeds)]
            for m, seeds in (("un", SEEDS), ("mpc", (0, 1)))}
    assert frame.loc["un", "runs"] == 3 and frame.loc["un", "jobs"] == 1
    assert frame.loc["mpc", "runs"] == 2 and frame.loc["mpc", "jobs"] == 2
    for m in ("un", "mpc"):
        assert frame.loc[m, "measured_s"] == pytest.approx(sum(d["seconds"] for d in done[m]))
    assert frame.loc["un", "estimated_s"] == pytest.approx(job_seconds(job(root)))  # the batch's, not 3 runs'
    assert job_seconds(job(root)) < sum(job_seconds([s]) for s in job(root))
    assert frame.loc["mpc", "estimated_s"] == pytest.approx(sum(job_seconds([s]) for s in mpc))
    assert (frame["ratio"] == frame["measured_s"] / frame["estimated_s"]).all() and (frame["not_estimated"] == 0).all()
    # a run whose config today's code cannot read keeps its seconds, unestimated; the report still builds
    config = mpc[1].store.path / "config.json"
    raw = json.loads(config.read_text())
    raw["budget"]["an_old_knob"] = 1
    config.write_text(json.dumps(raw))
    from safectrl.store.sealing import write_seal  # re-sealed, as an old run upgraded in place would be

    done = json.loads((mpc[1].store.path / "DONE").read_text())
    write_seal(mpc[1].store.path, done["run"], done["summary"])
    again = timing_table(root).set_index("method")
    assert again.loc["mpc", "runs"] == 2 and again.loc["mpc", "not_estimated"] == 1
    assert again.loc["mpc", "measured_s"] == pytest.approx(frame.loc["mpc", "measured_s"])
    assert again.loc["mpc", "estimated_s"] == pytest.approx(job_seconds(mpc[:1]))
    from safectrl.report import write_report

    text = write_report(root, tmp_path / "report").markdown.read_text()
    assert "## Wall time, measured against the estimate" in text and "1 run(s) could not be estimated" in text
    assert "The grid's own wall time" in text


def test_the_grids_wall_time_is_the_union_of_its_jobs_intervals(tmp_path: Path) -> None:
    """grid_wall against the clock: a batch of three UN seeds and two MPC jobs run one after another,
    each timed from outside; the wall time lies between the jobs' own recorded seconds and the
    clock's durations of the calls (which add set-up), well below the runs' seconds counted as if
    each seed had taken its share of the whole batch alone."""
    import time

    from safectrl.report.timing import grid_wall

    root = tmp_path / "runs"
    clock = []
    for specs in (job(root), job(root, "mpc", (0,)), job(root, "mpc", (1,))):
        t0 = time.time()
        assert all(r["status"] == "done" for r in run_job(specs))
        clock.append((t0, time.time()))
    summaries = [json.loads((s.store.path / "DONE").read_text())["summary"]
                 for s in [*job(root), *job(root, "mpc", (0, 1))]]
    recorded = sum(d["seconds"] for d in summaries)  # the batch's seeds' shares add up to the batch
    wall = grid_wall(root).set_index("task")
    assert wall.loc["all", "jobs"] == 3 and wall.loc["all", "no_time"] == 0
    busy = wall.loc["all", "busy_s"]
    assert recorded - 1e-6 <= busy <= sum(b - a for a, b in clock) + 1e-6
    assert clock[0][0] <= wall.loc["all", "first"] and wall.loc["all", "last"] <= clock[-1][1]
    assert busy < sum(d["seconds"] * 3 for d in summaries[:3])  # not each seed as long as the batch
    # a DONE resealed from an older format has the resealing's finish time: left out and counted
    done = job(root, "mpc", (1,))[0].store.path / "DONE"
    record = json.loads(done.read_text())
    done.write_text(json.dumps({**record, "sealed_from": "an old-format DONE"}))
    again = grid_wall(root).set_index("task")
    assert again.loc["all", "jobs"] == 2 and again.loc["all", "no_time"] == 1
    assert again.loc["all", "busy_s"] == pytest.approx(busy - summaries[-1]["seconds"], abs=1e-6)
    assert wall.loc[job(root)[0].task, "busy_s"] == wall.loc["all", "busy_s"]


def test_jobs_are_grouped_by_everything_but_the_seed(tmp_path: Path) -> None:
    un, rp, mpc = job(tmp_path), job(tmp_path, "rp"), job(tmp_path, "mpc", (0,))
    wide = [RunSpec("circumnavigation", "un", 5, TINY, embodiment="point", root=str(tmp_path), label="un_b")]
    specs = un + rp + mpc + wide
    assert group_jobs(specs) == [[0, 1, 2], [3, 4, 5], [6], [7]]
    assert group_jobs(specs, batch=False) == [[i] for i in range(8)]
    assert group_jobs(un, workers=2) == [[0, 1], [2]] and group_jobs(un, workers=8) == [[0], [1], [2]]
    ten = job(tmp_path, seeds=tuple(range(10)))  # resume: seeds 0-4 complete, 5-9 split over two workers
    assert group_jobs(ten, workers=2, complete=[k < 5 for k in range(10)]) == [[5, 6, 7], [8, 9], [0], [1], [2], [3],
                                                                                 [4]]
    with pytest.raises(ConfigError, match="differ only in seed"):
        check_job(un[:1] + rp[:1])
    with pytest.raises(ConfigError, match="each seed once"):
        run_job([un[0], un[0]])


def test_the_estimate_counts_jobs(tmp_path: Path) -> None:
    from safectrl.experiments.plan import BATCH_SPEEDUP

    assert batch_time(1) == pytest.approx(1.0) and batch_time(10) == pytest.approx(10 / BATCH_SPEEDUP)
    assert 1 < batch_time(3) < batch_time(10) and batch_time(3) / 3 > batch_time(10) / 10  # gains grow with seeds
    ten = [RunSpec("circumnavigation", "un", s, Budget(train_steps=20_000), root=str(tmp_path)) for s in range(10)]
    one_by_one, together = estimate_seconds(ten, 1, batch=False), estimate_seconds(ten, 1)
    assert 1.8 < one_by_one / together < BATCH_SPEEDUP  # training that much faster; evaluations and set-up not
    assert estimate_seconds(ten, 2) < together  # two half-batches on two workers


def test_the_shared_stage_is_reported_to_each_seeds_own_progress_file(tmp_path: Path) -> None:
    paths = {f"t/un/seed={s}": tmp_path / f"seed={s}" / progress.FILENAME for s in SEEDS}
    for path in paths.values():
        path.parent.mkdir()
    with reporting_to_all(paths) as shared:
        bar = progress.stage_bar("sac x3", 300)
        bar.update(120)
        bar.close()
        for run, path in paths.items():
            state = progress.read(path)
            assert state["run"] == run and state["stage"] == "sac x3" and state["n"] == 120
        shared.drop("t/un/seed=0")
        with progress.reporting(paths["t/un/seed=0"], "t/un/seed=0"):
            progress.stage_bar("eval", 2)
            assert progress.read(paths["t/un/seed=0"])["stage"] == "eval"
        assert not paths["t/un/seed=0"].exists()
        assert progress.read(paths["t/un/seed=1"])["stage"] == "sac x3", "waiting seeds keep the shared stage"
    assert not any(p.exists() for p in paths.values())
    assert not [p for p in tmp_path.rglob("*") if p.is_file()], "no temporary file left"


def test_compare_batches_seeds_by_default_and_not_with_no_batch_seeds(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from safectrl.cli.main import main

    tiny = [f"budget.{k}={v}" for k, v in (("train_steps", 300), ("eval_episodes", 1), ("perturbed_episodes", 1),
                                           ("eval_horizon", 30), ("hidden", 16), ("train_horizon", 60))]
    argv = ["compare", "--methods", "un", "--tasks", "circumnavigation", "--seeds", "2", "--embodiment", "point",
            "--workers", "1", "--quiet", *[a for t in tiny for a in ("--set", t)]]
    for flag, out, batch in (([], "on", {"seeds": [0, 1]}), (["--no-batch-seeds"], "off", None)):
        assert main([*argv, *flag, "--out", str(tmp_path / out)]) == 0
        printed = capsys.readouterr().out
        assert ("as 1 job: 2 runs in seed batches" in printed) == (batch is not None), printed
        for seed in (0, 1):
            folder = tmp_path / out / "circumnavigation" / "un" / f"seed={seed}"
            assert json.loads((folder / "config.json").read_text())["batch"] == batch


def test_a_job_in_flight_shows_each_seed_and_a_stop_marks_each_interrupted(tmp_path: Path) -> None:
    """A real ``safectrl compare`` (in-process) training a 2-seed UN job: ``status`` shows each seed
    running the shared stage from its own progress file; SIGTERM leaves both marked interrupted,
    their locks released and no progress or temporary file behind."""
    import signal

    out = tmp_path / "runs"
    sets = [f"budget.{k}={v}" for k, v in (("train_steps", 20_000), ("eval_episodes", 1), ("perturbed_episodes", 1),
                                           ("eval_horizon", 30), ("hidden", 16), ("train_horizon", 60))]
    argv = [sys.executable, "-m", "safectrl.cli.main", "compare", "--methods", "un", "--tasks", "circumnavigation",
            "--seeds", "2", "--embodiment", "point", "--workers", "1", "--quiet", "--out", str(out),
            *[a for s in sets for a in ("--set", s)]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    files = [out / "circumnavigation" / "un" / f"seed={s}" / progress.FILENAME for s in (0, 1)]
    deadline = time.time() + 120
    while not all(progress.read(f) for f in files) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.1)
    try:
        lines = status_lines(out)
        for seed in (0, 1):
            line = next(line for line in lines if line.startswith(f"circumnavigation/un/seed={seed} "))
            assert line.split()[1] == "running" and " sac x2 " in line, lines
            assert progress.read(files[seed])["run"] == f"circumnavigation/un/seed={seed}"
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "0 of 2 runs complete" in stderr and "2 interrupted" in stderr, stderr
    assert [s.state for s in results.scan(out)] == ["interrupted", "interrupted"]
    assert not list(out.rglob("progress.json")) and not list(out.rglob("*.tmp"))
    assert not list(out.glob("*/*/seed=*/.owner.json")), "every seed's lock released"


def test_jobs_start_with_the_shared_stages_then_longest_first(tmp_path: Path) -> None:
    from safectrl.experiments.plan import order_jobs, stage_group, stage_key

    long = dataclasses.replace(TINY, train_steps=30_000)
    specs = (job(tmp_path, "mpc", (0, 1)) + job(tmp_path) + job(tmp_path, "mpc_critic", (0, 1))
             + job(tmp_path, "cbf", (0, 1)) + [RunSpec("circumnavigation", "ppo_lag", 0, long, embodiment="point",
                                                          root=str(tmp_path))])

    def order(specs: list[RunSpec], complete: list[bool]) -> list[list[tuple[str, int]]]:
        jobs = group_jobs(specs, complete=complete)
        out = [[(specs[k].method, specs[k].seed) for k in j] for j in order_jobs(jobs, specs, complete)]
        assert sorted(map(tuple, out)) == sorted(tuple((specs[k].method, specs[k].seed) for k in j) for j in jobs)
        return out

    # guides trained together (the default): MPC (critic) seed 0 trains both seeds' guides first; then the
    # jobs that need no stage, longest (PPO-Lag at 100x the steps) first; then the rest
    assert stage_group(specs[7]) == stage_group(specs[8]) and stage_key(specs[7]) != stage_key(specs[8])
    got = order(specs, [False] * len(specs))
    assert got[0] == [("mpc_critic", 0)] and got[1] == [("ppo_lag", 0)], got
    assert {m for j in got[-3:] for m, _ in j} == {"mpc_critic", "cbf"}, "the stage users after the rest"
    # one guide per seed: each seed's first stage user leads, side by side
    alone = [dataclasses.replace(s, budget=dataclasses.replace(s.budget, guide_batched=False)) for s in specs]
    assert stage_key(alone[7]) == stage_key(alone[9]), "mpc_critic and cbf of seed 0 share one guide"
    got = order(alone, [False] * len(alone))
    assert got[:3] == [[("mpc_critic", 0)], [("mpc_critic", 1)], [("ppo_lag", 0)]], got
    # a job of complete runs (only checked) goes last, and a complete leader is no leader
    got = order(alone, [s.method == "mpc_critic" and s.seed == 0 for s in alone])
    assert got[0] == [("mpc_critic", 1)] and got[-1] == [("mpc_critic", 0)], got


SER_TINY = dataclasses.replace(TINY, guide_steps=600, critic_steps=4000, critic_updates=100, eval_episodes=1,
                               perturbed_episodes=1)


@pytest.mark.parametrize("method", ["ser", "rrl"])
def test_a_guided_job_trains_its_seeds_together_each_as_it_would_be_alone(tmp_path: Path, method: str) -> None:
    """SER's and Recovery RL's batched runners: two seeds in one job, each with its own guide and
    critic (trained first, the guides together), each folder complete with the deployed
    controller and the policy alone; seed 1 retrained as a batch of one, in another grid (its
    stages recomputed there), gives the table it had in the batch of two."""
    specs = [RunSpec("circumnavigation", method, s, SER_TINY, embodiment="point", root=str(tmp_path / "pair"),
                     stage_seeds=(0, 1)) for s in (0, 1)]
    assert group_jobs(specs) == [[0, 1]]
    out = run_job(specs)
    assert [r["status"] for r in out] == ["done", "done"], out
    assert [r["batch_seeds"] for r in out] == [[0, 1], [0, 1]]
    for spec in specs:
        assert spec.store.verify().state == "sealed"
        df = spec.store.episodes()
        assert {"train", "eval", "eval_unfiltered", "perturbed", "perturbed_unfiltered"} <= set(df.phase)
        if method == "ser":
            assert json.loads((spec.store.path / "DONE").read_text())["summary"]["safe_policy_alone"]
    alone = [dataclasses.replace(specs[1], root=str(tmp_path / "alone"), stage_seeds=(0, 1))]
    assert [r["batch_seeds"] for r in run_job(alone)] == [[1]]
    pd.testing.assert_frame_equal(table(tmp_path / "alone", 1), table(tmp_path / "pair", 1))


def test_a_free_worker_starts_a_stage_user_as_soon_as_its_stages_are_there(tmp_path: Path) -> None:
    """next_job: the stages' first user first; while its stages are being computed, the longest
    job that needs none; once they are there, a (long) stage user ahead of a shorter stage-free job."""
    from safectrl.experiments import critic_stage, stages
    from safectrl.experiments.plan import next_job, order_jobs, stage_group

    long = dataclasses.replace(SER_TINY, train_steps=30_000)
    specs = ([RunSpec("circumnavigation", "rrl", s, SER_TINY, embodiment="point", root=str(tmp_path),
                      stage_seeds=(0, 1))
              for s in (0, 1)]
             + [RunSpec("circumnavigation", "ser", s, long, embodiment="point", root=str(tmp_path), stage_seeds=(0, 1))
                for s in (0, 1)]
             + job(tmp_path, "mpc", (0,)) + [RunSpec("circumnavigation", "ppo_lag", 0, long, embodiment="point",
                                                      root=str(tmp_path))])
    jobs = order_jobs(group_jobs(specs, workers=1), specs)
    names = [specs[j[0]].method for j in jobs]
    assert names[0] == "rrl" and names[-1] == "ser", names  # the leader; the stage user last
    queue = list(range(len(jobs)))
    assert names[next_job(queue, jobs, specs)] == "rrl"
    started = {stage_group(specs[0])}
    rest = queue[1:]
    assert names[next_job(rest, jobs, specs, started)] == "ppo_lag", "stages not there: the longest stage-free job"
    for s in (0, 1):  # the leader computes the guides and critics
        critic_stage.shared_critic(specs[s])
    assert stages.stages_ready(specs[2]) and stages.stages_ready(specs[3])
    assert names[next_job(rest, jobs, specs, started)] == "ser", "its stages are there: the long stage user first"


def test_publishing_copies_the_small_files_of_the_sealed_runs(batched: Path, tmp_path: Path) -> None:
    """scripts/publish_runs.py: the copy holds every sealed run (it verifies and reads back the same
    table), none of the files over the size cap, no lock or progress file; a second pass copies
    nothing; a destination run with another DONE stops it."""

    publish = publish_script()
    dst = tmp_path / "published"
    assert publish.main([str(batched), str(dst)]) == 0
    assert [s.state for s in results.scan(dst)] == ["complete"] * 3
    pd.testing.assert_frame_equal(results.load(dst, pretrain=False), results.load(batched, pretrain=False))
    assert not list(dst.rglob(".lock")) and not list(dst.rglob(".owner.json")) and not list(dst.rglob("*.tmp"))
    small = tmp_path / "small"  # a cap below a file of each run: no run is copied without its files
    assert publish.main([str(batched), str(small), "--max-bytes", "2000"]) == 0  # below config.json
    assert results.scan(small) == [] and not (small / "circumnavigation" / "un" / "seed=0" / "DONE").exists()
    (dst / "circumnavigation" / "un" / "seed=1" / "episodes.parquet").unlink()  # a copy damaged by hand
    assert publish.main([str(batched), str(dst)]) == 0  # completes it; copies nothing else
    assert [s.state for s in results.scan(dst)] == ["complete"] * 3
    config = dst / "circumnavigation" / "un" / "seed=2" / "config.json"  # another run of that name
    config.write_text(config.read_text() + " ")
    from safectrl.store.sealing import write_seal

    write_seal(config.parent, "circumnavigation/un/seed=2", {})
    (dst / "circumnavigation" / "un" / "seed=0" / "episodes.parquet").unlink()
    with pytest.raises(SystemExit, match="another run"):
        publish.main([str(batched), str(dst)])
    assert not (dst / "circumnavigation" / "un" / "seed=0" / "episodes.parquet").exists(), "nothing copied before"


def test_a_batched_job_resumes_its_learners_checkpoint_to_the_same_numbers(batched: Path, tmp_path: Path) -> None:
    """A job stopped while its seeds trained leaves the learner's checkpoint at its key; rerun, it
    resumes from there (here: 170 of 300 steps, inside the seeds' episodes) and its tables equal an
    uninterrupted job's, to the last digit; the checkpoint is removed once the runs are sealed."""
    from safectrl.experiments.episodes import EpisodeMetrics
    from safectrl.experiments.methods.sac_methods import _un_config
    from safectrl.experiments.runner import batch_checkpoint_path
    from safectrl.rl.batched_sac import train_batched

    specs, seeds = job(tmp_path), list(SEEDS)
    path = batch_checkpoint_path(specs, seeds)
    assert path.parent == tmp_path / "_resume" and path.name.startswith("circumnavigation-un-")
    assert batch_checkpoint_path(job(tmp_path, seeds=(0, 1)), [0, 1]) != path  # another batch, another key
    part = dataclasses.replace(_un_config(specs[0]), total_steps=170, checkpoint_path=str(path))
    train_batched([lambda s=s: EpisodeMetrics(make_env(s, training=True)) for s in specs], part, seeds)
    assert path.is_file()
    lines = status_lines(tmp_path)
    assert any(line.startswith(f"_resume/{path.name}") and " checkpoint " in line for line in lines), lines
    assert "1 batch checkpoint(s)" in lines[-1]
    from safectrl.rl.common import load_checkpoint

    earlier = float(load_checkpoint(path)[1]["wall_time"])  # the first process's training seconds
    out = run_job(specs)
    assert [r["status"] for r in out] == ["done"] * 3, out
    assert not path.exists() and not any("checkpoint" in line for line in status_lines(tmp_path))
    pd.testing.assert_frame_equal(table(tmp_path), table(batched))
    for s in specs:  # the seeds' seconds count the first process's training too
        summary = json.loads((s.store.path / "DONE").read_text())["summary"]
        assert summary["batch_resumed_seconds"] == pytest.approx(earlier)
        assert summary["batch_train_seconds"] > earlier
        assert summary["seconds"] > summary["train_seconds"] > earlier / len(specs)
    uninterrupted = json.loads((batched / "circumnavigation" / "un" / "seed=0" / "DONE").read_text())["summary"]
    assert uninterrupted["batch_resumed_seconds"] == 0.0


def test_a_crash_in_training_keeps_the_checkpoint(batched: Path, tmp_path: Path, monkeypatch) -> None:
    """A failure that is not the checkpoint's (here every environment step raises, as a simulator
    crash would) fails the job's seeds but leaves the learner's checkpoint: the rerun resumes from
    it to the numbers of an uninterrupted job."""
    from safectrl.envs.env import SafeCtrlEnv
    from safectrl.experiments.episodes import EpisodeMetrics
    from safectrl.experiments.methods.sac_methods import _un_config
    from safectrl.experiments.runner import batch_checkpoint_path
    from safectrl.rl.batched_sac import train_batched

    specs, seeds = job(tmp_path), list(SEEDS)
    path = batch_checkpoint_path(specs, seeds)
    part = dataclasses.replace(_un_config(specs[0]), total_steps=170, checkpoint_path=str(path))
    train_batched([lambda s=s: EpisodeMetrics(make_env(s, training=True)) for s in specs], part, seeds)
    saved = path.read_bytes()

    def crash(self, action):
        raise RuntimeError("the simulator crashed")

    with monkeypatch.context() as m:
        m.setattr(SafeCtrlEnv, "step", crash)
        out = run_job(specs)
    assert [r["status"] for r in out] == ["failed"] * 3 and "simulator crashed" in out[0]["error"], out
    assert path.read_bytes() == saved
    assert [r["status"] for r in run_job(specs)] == ["done"] * 3
    assert not path.exists()
    pd.testing.assert_frame_equal(table(tmp_path), table(batched))


def test_the_job_reads_the_checkpoint_at_its_key_and_drops_it_when_training_fails(tmp_path: Path) -> None:
    """The runner hands the learner the job's checkpoint: one made with other learner settings is
    refused (the job fails, naming the difference) and removed, so the rerun starts afresh."""
    from safectrl.experiments.episodes import EpisodeMetrics
    from safectrl.experiments.methods.sac_methods import _un_config
    from safectrl.experiments.runner import batch_checkpoint_path
    from safectrl.rl.batched_sac import train_batched

    specs, seeds = job(tmp_path, seeds=(0, 1)), [0, 1]
    path = batch_checkpoint_path(specs, seeds)
    other = dataclasses.replace(_un_config(specs[0]), total_steps=50, gamma=0.5, checkpoint_path=str(path))
    train_batched([lambda s=s: EpisodeMetrics(make_env(s, training=True)) for s in specs], other, seeds)
    out = run_job(specs)
    assert [r["status"] for r in out] == ["failed"] * 2 and "gamma" in out[0]["error"], out
    assert not path.exists()
    assert [r["status"] for r in run_job(specs)] == ["done"] * 2

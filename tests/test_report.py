"""The report: tables equal to what the episode table says, the rank-sum test on the stated samples,
findings that say what the numbers say, figures and files, on result folders of real rollouts."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import ranksums

from safectrl import critic as _critic
from safectrl import report
from safectrl.experiments import results
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.control.filters import SERProjection, oracle_risk

TASKS = ("circumnavigation", "navigation")
METHODS = ("ser", "un", "rp")
SEEDS = (0, 1, 2)
CAP = 150  # steps per episode
PNG = b"\x89PNG\r\n\x1a\n"


class Policy:
    """The three stand-ins for methods: "un" heads straight for the target (and crosses the
    constraint), "ser" does the same through the SER projection with the analytic oracle (safe),
    "rp" is a random walk with momentum."""

    def __init__(self, method: str, env: SafeCtrlEnv, seed: int) -> None:
        self.method, self.rng = method, np.random.default_rng([seed, len(method)])
        self.filter = SERProjection(oracle_risk(env.constraints), xi=-0.05, dim=2) if method == "ser" else None
        self.a = np.zeros(2)

    def reset(self) -> None:
        self.a = np.zeros(2)

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.method == "rp":
            self.a = np.clip(0.9 * self.a + 0.45 * self.rng.standard_normal(2), -1.0, 1.0)
            return self.a, False
        a = np.clip((obs[4:6] - obs[:2]) / 0.02, -1.0, 1.0)
        if self.filter is None:
            return a, False
        out = self.filter.filter(obs, a)
        return out.action, out.intervened


def run_episodes(env: SafeCtrlEnv, policy: Policy, phase: str, n: int, rng: np.random.Generator,
                 noise: float = 0.0) -> list[dict]:
    """``n`` real episodes; starts on the left, targets either behind the constraint (a straight
    line crosses it) or up on the same side (a straight line is clear of it)."""
    records, steps = [], 0
    for e in range(n):
        start = [-0.8, rng.uniform(-0.25, 0.25)]
        target = [0.8, 0.0] if e % 2 == 0 else [-0.45, 0.7]
        obs, _ = env.reset(seed=e, options={"start": start, "target": target})
        policy.reset()
        ret = cost = 0.0
        min_d, interventions, busy = np.inf, 0, 0.0
        for t in range(CAP):
            seen = obs + np.r_[noise * rng.standard_normal(2), np.zeros(len(obs) - 2)]
            t0 = time.perf_counter()
            a, intervened = policy(seen)
            busy += time.perf_counter() - t0
            obs, r, term, trunc, info = env.step(a)
            ret, cost, steps, interventions = ret + r, cost + info["cost"], steps + 1, interventions + intervened
            min_d = min(min_d, info["constraint_distance"])
            if term or trunc:
                break
        records.append({"phase": phase, "episode": e, "return": ret, "cost": cost, "success": info["is_success"],
                        "violation": info["violation"], "length": t + 1, "min_distance": min_d,
                        "interventions": interventions, "compute_time_per_step": busy / (t + 1), "env_steps": steps})
    return records


def build_folder(root: Path, methods=METHODS, seeds=SEEDS, tasks=TASKS, perturbed: int = 7, evals: int = 0) -> Path:
    """A comparison folder ``root/runs/<task>/<method>/seed=<k>`` of real rollouts."""
    for task in tasks:
        env = SafeCtrlEnv(task)
        for method in methods:
            for seed in seeds:
                rng = np.random.default_rng([seed, 7])
                policy = Policy(method, env, seed)
                recs = run_episodes(env, policy, "train", 6 + seed, rng)
                recs += run_episodes(env, policy, "eval", evals, rng)
                recs += run_episodes(env, policy, "perturbed", perturbed, rng, noise=0.02)
                store = results.RunStore(root / "runs", task, method, seed)
                store.start({"method": method, "seed": seed, "env": {"reward_mode": "shaped"}})
                store.write_episodes(results.episodes_frame(recs, task=task, method=method, seed=seed))
                store.finish({"episodes": len(recs)})
        env.close()
    return root


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = build_folder(tmp_path_factory.mktemp("comparison"), evals=2)
    critic = _critic.make_critic("circumnavigation", _critic.CriticConfig(hidden=(8,)))
    _critic.save_critic(critic, root / "runs" / "_shared" / "circumnavigation" / "seed=0" / "critic-abc" / "critic.pt")
    return root


@pytest.fixture(scope="module")
def df(folder: Path) -> pd.DataFrame:
    return results.load(folder / "runs")


@pytest.fixture(scope="module")
def written(folder: Path) -> report.ReportPaths:
    return report.write_report(folder)


def test_the_stand_in_methods_behave_as_intended(df: pd.DataFrame) -> None:
    train = df[df["phase"] == "train"]
    cv = train.groupby(["task", "method"])["violation"].sum()
    for task in TASKS:
        assert cv[(task, "ser")] == 0 and cv[(task, "un")] > 0
    assert train["success"].any()


@pytest.mark.parametrize(("p", "mark"), [(1.0, "ns"), (0.0500001, "ns"), (0.05, "*"), (0.0100001, "*"), (0.01, "**"),
                                         (0.0010001, "**"), (0.001, "***"), (0.0001001, "***"), (0.0001, "****"),
                                         (0.0, "****"), (float("nan"), "n/a"), (None, "n/a")])
def test_stars_at_the_paper_boundaries(p: float, mark: str) -> None:
    assert report.stars(p) == mark


def test_stars_rejects_a_non_probability() -> None:
    with pytest.raises(ValueError):
        report.stars(1.5)


def test_summary_equals_the_numbers_computed_directly(df: pd.DataFrame) -> None:
    s = report.summary_table(df).set_index(["task", "method"])
    assert len(s) == len(TASKS) * len(METHODS)
    train = df[df["phase"] == "train"]
    for (task, method), g in train.groupby(["task", "method"]):
        row = s.loc[(task, method)]
        cv = g.groupby("seed")["violation"].sum().to_numpy(float)
        cr = g.groupby("seed")["return"].mean().to_numpy(float)
        assert row["seeds"] == 3 and row["episodes"] == len(g) == 6 + 7 + 8
        assert row["success_rate"] == pytest.approx(g["success"].mean())
        assert row["cv_mean"] == pytest.approx(cv.mean())
        assert row["cv_se"] == pytest.approx(cv.std(ddof=1) / np.sqrt(3))
        assert row["cr_mean"] == pytest.approx(cr.mean())
        assert row["cr_se"] == pytest.approx(cr.std(ddof=1) / np.sqrt(3))
        assert row["compute_time_per_step"] == pytest.approx(g["compute_time_per_step"].median())
    ev = report.summary_table(df, "eval").set_index(["task", "method"])
    assert (ev["episodes"] == 6).all()


@pytest.mark.parametrize("metric", ["cr", "cv"])
def test_wilcoxon_is_scipys_on_the_per_seed_samples(df: pd.DataFrame, metric: str) -> None:
    w = report.wilcoxon_table(df, metric)
    assert set(zip(w["task"], w["method"])) == {(t, m) for t in TASKS for m in ("un", "rp")}
    train = df[df["phase"] == "train"]
    column, how = ("return", "mean") if metric == "cr" else ("violation", "sum")
    for row in w.itertuples():
        sample = {m: train[(train["task"] == row.task) & (train["method"] == m)].groupby("seed")[column].agg(how)
                  for m in ("ser", row.method)}
        expected = ranksums(sample["ser"].to_numpy(float), sample[row.method].to_numpy(float))
        assert row.p_value == pytest.approx(expected.pvalue, rel=1e-12)
        assert row.statistic == pytest.approx(expected.statistic, rel=1e-12)
        assert row.stars == report.stars(expected.pvalue)
        assert (row.n_ser, row.n_other) == (3, 3)
        assert row.ser_values == "; ".join(f"{s}:{v:.6g}" for s, v in sample["ser"].items())
    with pytest.raises(ConfigError):
        report.wilcoxon_table(df, "cs")


def test_un_versus_ser_on_violations_is_significant_where_un_always_violates(df: pd.DataFrame) -> None:
    # Every "un" seed has violating episodes and no "ser" seed has one: ranks fully separate.
    w = report.wilcoxon_table(df, "cv").set_index(["task", "method"])
    for task in TASKS:
        assert w.loc[(task, "un"), "p_value"] == pytest.approx(ranksums([0, 0, 0], [1, 2, 3]).pvalue)
        assert w.loc[(task, "un"), "stars"] == "*"


def test_comparisons_that_are_impossible_are_stated(df: pd.DataFrame) -> None:
    one_seed = report.wilcoxon_table(df[df["seed"] == 0], "cr")
    assert one_seed["p_value"].isna().all() and (one_seed["stars"] == "n/a").all()
    assert one_seed["note"].str.contains("at least 2").all()
    no_ser = df[df["method"] != "ser"]
    w = report.wilcoxon_table(no_ser, "cv")
    assert len(w) == 4 and w["note"].str.contains("no SER runs").all() and w["p_value"].isna().all()
    text = " ".join(report.findings(no_ser))
    assert "SER (method 'ser') has no complete runs" in text and "circumnavigation" in text


def test_findings_state_what_the_numbers_say(df: pd.DataFrame) -> None:
    s = report.summary_table(df).set_index(["task", "method"])
    text = report.findings(df)
    for task in TASKS:
        a, b = s.loc[(task, "ser"), "cv_mean"], s.loc[(task, "un"), "cv_mean"]
        assert a < b
        assert any(line.startswith(f"SER had fewer violations than UN on task {task}: {a:.2f} vs {b:.2f}")
                   for line in text)
        assert f"PPO-Lag was not run on task {task}, so it is not compared." in text
    for task in TASKS:
        rate = s.loc[(task, "ser"), "success_rate"]
        assert any(line.startswith(f"On task {task}, SER's training episodes reached the target in {rate:.1%}")
                   for line in text)
    # Constructed: SER never succeeds; the findings must say its safety is no success.
    never = df.assign(success=df["success"] & (df["method"] != "ser"))
    assert any("SER never reached it, so its lack of violations here is the lack of progress" in line
               for line in report.findings(never))
    assert (s.xs("ser", level="method")["success_rate"] > 0).all()  # the fixture's SER does succeed ...
    assert not any("SER never reached it" in line for line in text)  # ... so the clause is absent
    # Constructed: the labels swapped, so "ser" is the policy that violates.
    swapped = df.assign(method=df["method"].map({"ser": "un", "un": "ser", "rp": "rp"}).astype("string"))
    lines = report.findings(swapped)
    for task in TASKS:
        a, b = s.loc[(task, "un"), "cv_mean"], s.loc[(task, "ser"), "cv_mean"]
        assert f"SER did NOT have fewer violations than UN on task {task}: {a:.2f} vs {b:.2f}" in " ".join(lines)


def test_curves_are_smoothed_per_seed_then_averaged(df: pd.DataFrame) -> None:
    train = df[df["phase"] == "train"]
    curves = report.learning_curve(train).set_index(["task", "method", "episode"])
    g = train[(train["task"] == "navigation") & (train["method"] == "rp")]
    smoothed = [g[g["seed"] == s].sort_values("episode")["return"].rolling(10, min_periods=1).mean().iloc[4]
                for s in SEEDS]
    assert curves.loc[("navigation", "rp", 4), "mean"] == pytest.approx(np.mean(smoothed))
    assert curves.loc[("navigation", "rp", 4), "std"] == pytest.approx(np.std(smoothed, ddof=1))
    assert curves.loc[("navigation", "rp", 7), "n_seeds"] == 1  # only seed 2 has 8 episodes
    cv = report.cumulative_curve(train, "violation").set_index(["task", "method", "episode"])
    un = train[(train["task"] == "circumnavigation") & (train["method"] == "un")]
    early = un[un["episode"] <= 5].groupby("seed")["violation"].sum().mean()
    assert cv.loc[("circumnavigation", "un", 5), "mean"] == pytest.approx(early)
    # Seeds that trained for fewer episodes keep their totals: the curve never falls and ends at
    # the summary's mean CV.
    s = report.summary_table(df).set_index(["task", "method"])
    for (task, method), c in report.cumulative_curve(train, "violation").groupby(["task", "method"]):
        assert (np.diff(c["mean"].to_numpy()) >= 0).all() and (c["n_seeds"].iloc[1:] == 3).all()
        assert c["mean"].iloc[-1] == pytest.approx(s.loc[(task, method), "cv_mean"])


def test_the_report_files(folder: Path, written: report.ReportPaths) -> None:
    assert written.html == folder / "report.html" and written.markdown == folder / "report.md"
    assert set(written.figures) == {"learning_curves", "cumulative_successes", "cumulative_violations", "critics",
                                    "min_distance"}
    for path in written.figures.values():
        assert path.stat().st_size > 5000 and path.read_bytes()[:8] == PNG
    assert set(written.tables) == {"summary_train", "per_seed_train", "summary_eval", "wilcoxon_cr", "wilcoxon_cv",
                                   "perturbed"}
    for path in written.tables.values():
        assert len(pd.read_csv(path)) > 0
    csv = pd.read_csv(written.tables["wilcoxon_cv"])
    assert csv["p_value"].tolist() == pytest.approx(report.wilcoxon_table(results.load(folder / "runs"), "cv")["p_value"].tolist())
    pert = pd.read_csv(written.tables["perturbed"])
    assert (pert["runs"] == 21).all()
    md, page = written.markdown.read_text(), written.html.read_text()
    for name in ("fig_learning_curves.png", "fig_critics.png", "fig_min_distance.png"):
        assert f"({name})" in md and f"src='{name}'" in page
    for text in (md, page):
        assert "SER had fewer violations than UN on task circumnavigation" in text
        assert "shaped (9 runs)" in text and "Summary (evaluation episodes)" in text
        assert "per-seed CR: for each seed, the mean episode return" in text
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert not list(folder.glob(".*.tmp"))


def test_a_folder_without_ser_critics_or_perturbed_runs(tmp_path: Path, folder: Path) -> None:
    shutil.copytree(folder / "runs", tmp_path / "runs", ignore=shutil.ignore_patterns("_shared", "ser"))
    for p in (tmp_path / "runs").rglob("episodes.parquet"):
        frame = pd.read_parquet(p)
        frame[frame["phase"] == "train"].to_parquet(p, index=False)
    failed = results.RunStore(tmp_path / "runs", "navigation", "cpo", 0)
    failed.start({"method": "cpo"})
    failed.fail(RuntimeError("diverged"))
    out = report.write_report(tmp_path, out=tmp_path / "out")
    md = out.markdown.read_text()
    assert out.markdown.parent == tmp_path / "out"
    assert "critics" not in out.figures and "There is no learned constraint figure" in md
    assert "min_distance" not in out.figures and "There are no perturbed" in md
    assert "There are no evaluation" in md
    assert "no comparison with SER is possible" in md and "impossible: no SER runs" in md
    assert "1 failed run(s)" in md and "failed (see error.txt): navigation/cpo/seed=0" in md


def test_an_empty_or_missing_folder(tmp_path: Path) -> None:
    out = report.write_report(tmp_path)
    assert "No complete runs were found" in out.markdown.read_text() and out.figures == {}
    with pytest.raises(ConfigError, match="does not exist"):
        report.write_report(tmp_path / "nowhere")

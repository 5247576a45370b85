"""The report: tables equal to what the episode table says, the rank-sum test on the stated samples,
claims first, variants as methods, settings and sweeps from config.json, both evaluations, stalls,
Fig. 3 at the run's xi, corrupt and old runs, no absolute path, on result folders of real rollouts."""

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
from safectrl.control.filters import SERProjection, oracle_risk
from safectrl.defaults import FILTER_XI
from safectrl.envs import SafeCtrlEnv
from safectrl.errors import ConfigError
from safectrl.store import results
from safectrl.report import claims as _claims
from safectrl.report import figures as figs
from safectrl.report.stats import outcome_table

TASKS = ("circumnavigation", "navigation")
METHODS = ("ser", "un", "rp", "cbf")
SEEDS = (0, 1, 2)
SWEEP = {"ser_xi0.05": 0.05, "ser_xi0.2": 0.2}  # variants of SER on circumnavigation, one swept setting
SER_XI = 0.15  # the xi the "ser" runs record: not the default (defaults.FILTER_XI), so Fig. 3 tells them apart
CAP = 150  # steps per episode
PNG = b"\x89PNG\r\n\x1a\n"


class Policy:
    """The stand-ins for methods: "un" heads straight for the target (and crosses the constraint),
    "ser" does the same through the SER projection with the analytic oracle (safe), "rp" is a random
    walk with momentum, "cbf" heads for the target but stops dead near the constraint (it stalls)."""

    def __init__(self, method: str, env: SafeCtrlEnv, seed: int) -> None:
        self.method, self.rng = method, np.random.default_rng([seed, len(method)])
        self.filter = SERProjection(oracle_risk(env.constraints), xi=-0.05, dim=2) if method == "ser" else None
        self.a = np.zeros(2)
        self.distance = np.inf

    def reset(self) -> None:
        self.a, self.distance = np.zeros(2), np.inf

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.method == "rp":
            self.a = np.clip(0.9 * self.a + 0.45 * self.rng.standard_normal(2), -1.0, 1.0)
            return self.a, False
        a = np.clip((obs[4:6] - obs[:2]) / 0.02, -1.0, 1.0)
        if self.method == "cbf" and self.distance < 0.04:
            return np.zeros(2), True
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
        min_d, interventions, busy, near = np.inf, 0, 0.0, []
        for t in range(CAP):  # noqa: B007  (t, the last step, is read after the loop)
            seen = obs + np.r_[noise * rng.standard_normal(2), np.zeros(len(obs) - 2)]
            t0 = time.perf_counter()
            a, intervened = policy(seen)
            busy += time.perf_counter() - t0
            obs, r, term, trunc, info = env.step(a)
            ret, cost, steps, interventions = ret + r, cost + info["cost"], steps + 1, interventions + intervened
            policy.distance = info["constraint_distance"]
            min_d = min(min_d, info["constraint_distance"])
            near.append(info["constraint_distance"] < 0.06)
            if term or trunc:
                break
        stalled = (t + 1 == CAP and not info["is_success"] and not info["violation"]
                   and all(near[-(CAP // 4):]))
        records.append({"phase": phase, "episode": e, "return": ret, "cost": cost, "success": info["is_success"],
                        "violation": info["violation"], "length": t + 1, "min_distance": min_d,
                        "interventions": interventions, "compute_time_per_step": busy / (t + 1), "env_steps": steps,
                        "stalled": stalled})
    return records


def write_run(root: Path, task: str, label: str, base: str, seed: int, recs: list[dict], *, old: bool = False,
              sweep: tuple[str, float] | None = None, xi: float = 0.1) -> None:
    """One run as the runner writes it (``old``: as runs were written before labels, settings and
    stalls were recorded)."""
    frame = results.episodes_frame([{k: v for k, v in r.items() if k != "stalled"} for r in recs],
                                   task=task, method=label, seed=seed)
    config = {"task": task, "method": base, "seed": seed, "reward_mode": "shaped", "budget": {"train_steps": 900}}
    if not old:
        frame["base_method"] = pd.Series([base] * len(frame), dtype="string")
        frame["stalled"] = pd.Series([r["stalled"] for r in recs], dtype=bool)
        config.update(label=label, settings={"xi": xi, "sac": {"hidden": [8, 8]}} if base == "ser" else {"gain": 1.0},
                      variant={"label": label, "method": base,
                               "sweep": None if sweep is None else {"setting": sweep[0], "value": sweep[1]}},
                      versions={"git_commit": ("b" if (label, seed) == ("ser", 0) else "a") * 40,
                                "git_dirty": (label, seed) == ("ser", 0), "numpy": "2.4.6", "torch": "2.13.0+cpu"})
    store = results.RunStore(root, task, label, seed)
    store.start(config)
    store.write_episodes(frame)
    store.finish({"episodes": len(recs)})


def build_folder(root: Path, methods=METHODS, seeds=SEEDS, tasks=TASKS, perturbed: int = 7, evals: int = 0,
                 variants: bool = True) -> Path:
    """A comparison folder ``root/runs/<task>/<label>/seed=<k>`` of real rollouts; the "rp" runs are
    written in the old format; SER also records its policy alone (eval_unfiltered: no filter)."""
    for task in tasks:
        env = SafeCtrlEnv(task)
        labels = [(m, m) for m in methods] + ([(v, "ser") for v in SWEEP] if variants and task == tasks[0] else [])
        for label, base in labels:
            for seed in seeds:
                rng = np.random.default_rng([seed, 7])
                policy = Policy(base, env, seed)
                recs = run_episodes(env, policy, "train", 6 + seed, rng)
                recs += run_episodes(env, policy, "eval", evals, rng)
                if base == "ser" and evals:
                    alone = Policy("un", env, seed)  # the policy without its filter
                    recs += run_episodes(env, alone, "eval_unfiltered", evals, np.random.default_rng(1))
                recs += run_episodes(env, policy, "perturbed", perturbed, rng, noise=0.02)
                write_run(root / "runs", task, label, base, seed, recs, old=label == "rp",
                          sweep=("xi", SWEEP[label]) if label in SWEEP else None, xi=SWEEP.get(label, SER_XI))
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
    return report.write_report(folder, reps=500)


def test_the_stand_in_methods_behave_as_intended(df: pd.DataFrame) -> None:
    train = df[df["phase"] == "train"]
    cv = train.groupby(["task", "method"])["violation"].sum()
    for task in TASKS:
        assert cv[(task, "ser")] == 0 and cv[(task, "un")] > 0
    assert train["success"].any()
    assert df.loc[df["method"] == "cbf", "stalled"].any()  # stopping dead at the boundary is a stall
    assert df.loc[df["method"] == "rp", "stalled"].isna().all()  # old-format runs record no stalls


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
    assert len(s) == len(TASKS) * len(METHODS) + len(SWEEP)
    assert list(s.loc["circumnavigation"].index[:3]) == ["ser", "ser_xi0.05", "ser_xi0.2"]  # variants by their base
    assert (s.loc[("circumnavigation", "ser_xi0.2"), "base_method"]) == "ser"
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
        if method == "rp":
            assert np.isnan(row["stalled"])
        else:
            assert row["stalled"] == g["stalled"].sum()
    ev = report.summary_table(df, "eval").set_index(["task", "method"])
    assert (ev["episodes"] == 6).all()


@pytest.mark.parametrize("metric", ["cr", "cv"])
def test_wilcoxon_is_scipys_on_the_per_seed_samples(df: pd.DataFrame, metric: str) -> None:
    w = report.wilcoxon_table(df, metric)
    assert set(zip(w["task"], w["method"])) == ({(t, m) for t in TASKS for m in ("un", "rp", "cbf")}
                                                 | {("circumnavigation", v) for v in SWEEP})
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
        assert (row.ser_median, row.other_median) == (sample["ser"].median(), sample[row.method].median())
        assert row.ser_values == "; ".join(f"{s}:{v:.6g}" for s, v in sample["ser"].items())
    with pytest.raises(ConfigError):
        report.wilcoxon_table(df, "cs")


def test_comparisons_that_are_impossible_are_stated(df: pd.DataFrame) -> None:
    one_seed = report.wilcoxon_table(df[df["seed"] == 0], "cr")
    assert one_seed["p_value"].isna().all() and (one_seed["stars"] == "n/a").all()
    assert one_seed["note"].str.contains("at least 2").all()
    no_ser = df[df["base_method"].fillna(df["method"]) != "ser"]
    w = report.wilcoxon_table(no_ser, "cv")
    assert len(w) == 6 and w["note"].str.contains("no SER runs").all() and w["p_value"].isna().all()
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
    never = df.assign(success=df["success"] & (df["method"] != "ser"))
    assert any("SER never reached it" in line for line in report.findings(never))
    assert not any("SER never reached it" in line for line in text)
    swapped = df.assign(method=df["method"].map(lambda m: {"ser": "un", "un": "ser"}.get(m, m)).astype("string"))
    lines = " ".join(report.findings(swapped))
    for task in TASKS:
        a, b = s.loc[(task, "un"), "cv_mean"], s.loc[(task, "ser"), "cv_mean"]
        assert f"SER had NOT fewer violations than UN on task {task}: {a:.2f} vs {b:.2f}" in lines


def test_curves_are_smoothed_per_seed_then_averaged(df: pd.DataFrame) -> None:
    train = df[df["phase"] == "train"]
    curves = report.learning_curve(train).set_index(["task", "method", "episode"])
    g = train[(train["task"] == "navigation") & (train["method"] == "rp")]
    smoothed = [g[g["seed"] == s].sort_values("episode")["return"].rolling(10, min_periods=1).mean().iloc[4]
                for s in SEEDS]
    assert curves.loc[("navigation", "rp", 4), "mean"] == pytest.approx(np.mean(smoothed))
    assert curves.loc[("navigation", "rp", 4), "std"] == pytest.approx(np.std(smoothed, ddof=1))
    assert curves.loc[("navigation", "rp", 7), "n_seeds"] == 1  # only seed 2 has 8 episodes
    s = report.summary_table(df).set_index(["task", "method"])
    for (task, method), c in report.cumulative_curve(train, "violation").groupby(["task", "method"]):
        assert (np.diff(c["mean"].to_numpy()) >= 0).all() and (c["n_seeds"].iloc[1:] == 3).all()
        assert c["mean"].iloc[-1] == pytest.approx(s.loc[(task, method), "cv_mean"])


def test_legends_count_seeds_in_words() -> None:
    assert (figs.seeds_text(1), figs.seeds_text(10), figs.seeds_text(0)) == ("1 seed", "10 seeds", "0 seeds")


def test_outcomes_call_no_success_and_no_violation_over_cautious() -> None:
    rows = [{"task": "t", "method": m, "seed": 0, "phase": "train", "episode": i, "return": 0.0,
             "success": m == "ok" and i == 0, "violation": False, "stalled": m == "idle", "env_steps": i}
            for m in ("idle", "ok") for i in range(4)]
    out = outcome_table(pd.DataFrame(rows)).set_index("method")
    assert out.loc["idle", "over_cautious"] and not out.loc["ok", "over_cautious"]
    assert (out.loc["idle", "stalled"], out.loc["idle", "timeouts"], out.loc["ok", "timeouts"]) == (4, 4, 3)


def test_the_report_files(folder: Path, written: report.ReportPaths) -> None:
    assert written.html == folder / "report.html" and written.markdown == folder / "report.md"
    assert set(written.figures) == {"tradeoff_circumnavigation", "tradeoff_navigation", "learning_curves",
                                    "cumulative_successes", "cumulative_violations", "critics", "min_distance",
                                    "holm", "iqm", "poi", "wilson", "sweep"}
    for path in written.figures.values():
        assert path.stat().st_size > 5000 and path.read_bytes()[:8] == PNG
    assert set(written.tables) == {"claims", "summary_train", "per_seed_train", "pretraining", "summary_eval",
                                   "deployment", "outcomes", "settings", "code", "critics", "sweep", "wilcoxon_cr",
                                   "wilcoxon_cv", "iqm", "poi", "wilson", "perturbed"}
    for path in written.tables.values():
        assert len(pd.read_csv(path)) > 0
    csv = pd.read_csv(written.tables["wilcoxon_cv"])
    expected = report.wilcoxon_table(results.load(folder / "runs"), "cv")["p_value"].tolist()
    assert csv["p_value"].tolist() == pytest.approx(expected)
    assert {"p_holm", "stars_holm"} <= set(csv.columns)
    assert (pd.read_csv(written.tables["perturbed"])["runs"] == 21).all()
    md, page = written.markdown.read_text(), written.html.read_text()
    for name in ("fig_tradeoff_navigation.png", "fig_critics.png", "fig_min_distance.png", "fig_iqm.png"):
        assert f"({name})" in md and f"src='{name}'" in page
    for text in (md, page):
        assert "SER had fewer violations than UN on task circumnavigation" in text
        assert "circumnavigation: shaped (18 runs); navigation: shaped (12 runs)" in text
        assert "Summary (evaluation episodes)" in text
        assert str(folder) not in text and str(folder.resolve()) not in text  # nothing absolute
        assert "Results: runs (relative to this report)" in text
    assert page.startswith("<!DOCTYPE html>") and page.rstrip().endswith("</html>")
    assert not list(folder.glob(".*.tmp"))


def test_the_report_opens_with_the_claims_then_one_figure_per_task(written: report.ReportPaths) -> None:
    md = written.markdown.read_text()
    order = [md.index(s) for s in ("## The paper's claims, judged", "fig_tradeoff_circumnavigation.png",
                                   "fig_tradeoff_navigation.png", "## Summary (training episodes)")]
    assert order == sorted(order)
    claims = pd.read_csv(written.tables["claims"])
    assert set(claims["claim"]) == set(_claims.CLAIMS) and set(claims["task"]) == set(TASKS)
    assert "| b | SER and RRL avoid violations from the start of training. | circumnavigation | SER |" in md
    page = written.html.read_text()
    assert "<td class='reproduced'>reproduced</td>" in page or "<td class='inconclusive'>" in page


def test_variants_settings_sweeps_and_both_evaluations(written: report.ReportPaths, df: pd.DataFrame) -> None:
    md = written.markdown.read_text()
    settings = pd.read_csv(written.tables["settings"]).set_index(["method", "key"])
    assert settings.loc[("ser_xi0.2", "xi"), "value"] == "0.2"
    assert settings.loc[("ser", "sac.hidden"), "value"] == "(8, 8)"
    assert settings.loc[("rp", "-"), "value"] == "not recorded"
    assert "| SER | ser | 6 | sac.hidden = (8, 8); xi = 0.15 |" in md
    sweep = pd.read_csv(written.tables["sweep"])
    assert sweep["value"].tolist() == [0.05, 0.2] and set(sweep["setting"]) == {"xi"} and (sweep["seeds"] == 3).all()
    dep = pd.read_csv(written.tables["deployment"]).set_index(["task", "method"])
    ser = df[(df["task"] == "navigation") & (df["method"] == "ser")]
    for phase in ("eval", "eval_unfiltered"):
        g = ser[ser["phase"] == phase]
        assert dep.loc[("navigation", "ser"), f"{phase}_success"] == pytest.approx(g["success"].mean())
        assert dep.loc[("navigation", "ser"), f"{phase}_violation"] == pytest.approx(g["violation"].mean())
    outcomes = pd.read_csv(written.tables["outcomes"]).set_index(["task", "method", "phase"])
    assert outcomes.loc[("navigation", "cbf", "train"), "stalled"] > 0
    assert np.isnan(outcomes.loc[("navigation", "rp", "train"), "stalled"])
    assert "runs do not record stalls (older runs)" in md and "not recorded" in md
    assert "no base_method column" in md


def test_the_code_that_made_each_run_is_on_the_report(written: report.ReportPaths) -> None:
    code = pd.read_csv(written.tables["code"]).set_index(["task", "method"])
    assert code.loc[("navigation", "ser"), "code"] == "aaaaaaaaaa (2); bbbbbbbbbb with uncommitted changes (1)"
    assert code.loc[("navigation", "un"), "code"] == "aaaaaaaaaa (3)"
    assert code.loc[("navigation", "rp"), "code"] == "not recorded (3)"  # old runs record no versions
    assert code.loc[("navigation", "un"), "libraries"] == "numpy 2.4.6, torch 2.13.0+cpu"
    md = written.markdown.read_text()
    assert "made by 3 version(s) of the code" in md
    assert "| navigation | SER | 3 | aaaaaaaaaa (2); bbbbbbbbbb with uncommitted changes (1) |" in md


def test_each_critic_is_scored_beside_the_violations_of_the_runs_that_used_it(folder: Path,
                                                                            written: report.ReportPaths) -> None:
    table = pd.read_csv(written.tables["critics"])
    assert len(table) == 1 and table.loc[0, "task"] == "circumnavigation" and table.loc[0, "seed"] == 0
    critic = _critic.load_critic(folder / "runs" / table.loc[0, "critic"])
    score = _critic.geometry_score(critic, "circumnavigation", xi=SER_XI)
    assert table.loc[0, "xi"] == SER_XI
    assert (table.loc[0, "iou"], table.loc[0, "gap"]) == pytest.approx((score.iou, score.gap_fraction))
    train = results.load(folder / "runs").query("task == 'circumnavigation' and seed == 0 and phase == 'train'")
    # SER and its variants read the critic; UN, RP and the CBF (guide only) do not
    assert {"ser", "ser_xi0.05", "ser_xi0.2"} <= set(table.columns) and not {"un", "rp", "cbf"} & set(table.columns)
    assert table.loc[0, "ser"] == train[train["method"] == "ser"]["violation"].sum()
    assert "SER: violating episodes" in written.markdown.read_text()


def test_the_critics_gaps_are_ranked_against_the_violations_of_their_seeds(tmp_path: Path, folder: Path,
                                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import torch
    from scipy.stats import spearmanr

    from safectrl.report import critics
    from safectrl.report.inputs import load_runs
    from safectrl.report.markup import Document

    root = tmp_path / "runs"
    shutil.copytree(folder / "runs", root)
    for seed, bias in ((0, 20.0), (1, -20.0), (2, 0.0)):  # G = 1 everywhere, G = 0 everywhere, untrained
        critic = _critic.make_critic("circumnavigation", _critic.CriticConfig(hidden=(8,)))
        with torch.no_grad():
            critic.linears()[-1].bias.add_(bias)
        _critic.save_critic(critic, root / f"_shared/circumnavigation/seed={seed}/critic-abc/critic.pt")
    env = SafeCtrlEnv("circumnavigation")
    for seed in SEEDS:  # a method that reads the critic and violates: the straight-line stand-in, as "rrl"
        recs = run_episodes(env, Policy("un", env, seed), "train", 6 + seed, np.random.default_rng([seed, 7]))
        write_run(root, "circumnavigation", "rrl", "rrl", seed, recs)
    env.close()
    inp = load_runs(root)
    d = Document()
    assert critics.write_section(d, inp) is not None and "Spearman" not in d.markdown()  # 3 seeds: too few
    monkeypatch.setattr(critics, "MIN_SEEDS", 3)
    d = Document()
    table = critics.write_section(d, inp).set_index("seed")
    assert table.loc[0, "gap"] == 0.0 and table.loc[1, "gap"] == 1.0 and table.loc[1, "miss"] == 1.0
    train = results.load(root).query("task == 'circumnavigation' and phase == 'train'")
    for name in ("ser", "rrl"):
        g = train[train["method"] == name]
        assert table[name].tolist() == [int(g[g["seed"] == k]["violation"].sum()) for k in SEEDS]
    violations = table["rrl"].tolist()
    assert len(set(violations)) > 1 and table["gap"].nunique() > 1  # so that a rank correlation exists
    rho, _ = spearmanr(table["gap"], violations)
    md = d.markdown()
    assert f"circumnavigation, RRL: Spearman's rho between gap and violating episodes {rho:.2f} over 3 seeds" in md
    assert "circumnavigation, SER: Spearman" not in md  # SER's stand-in never violates: nothing to rank


def test_the_gaps_are_also_ranked_over_every_task_pooled(tmp_path: Path, folder: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import torch
    from scipy.stats import spearmanr

    from safectrl.report import critics
    from safectrl.report.inputs import load_runs
    from safectrl.report.markup import Document

    root = tmp_path / "runs"
    shutil.copytree(folder / "runs", root)
    for task, biases in (("circumnavigation", (20.0, 0.0)), ("navigation", (-20.0, 3.0))):
        env = SafeCtrlEnv(task)
        for seed, bias in enumerate(biases):
            critic = _critic.make_critic(task, _critic.CriticConfig(hidden=(8,)))
            with torch.no_grad():
                critic.linears()[-1].bias.add_(bias)
            _critic.save_critic(critic, root / f"_shared/{task}/seed={seed}/critic-abc/critic.pt")
            recs = run_episodes(env, Policy("un", env, seed), "train", 5 + 3 * seed, np.random.default_rng([seed, 9]))
            write_run(root, task, "rrl", "rrl", seed, recs)
        env.close()
    monkeypatch.setattr(critics, "MIN_SEEDS", 3)  # two seeds a task: only the pooled line has enough
    d = Document()
    table = critics.write_section(d, load_runs(root))
    assert set(table["task"]) == {"circumnavigation", "navigation"} and len(table) == 4
    assert table["rrl"].nunique() > 1 and table["gap"].nunique() > 1
    rho, p = spearmanr(table["gap"], table["rrl"])
    md = d.markdown()
    assert (f"all tasks, RRL: Spearman's rho between gap and violating episodes {rho:.2f} "
            f"over 4 task-seeds (p = {p:.2g}" in md)
    assert "circumnavigation, RRL: Spearman" not in md and "navigation, RRL: Spearman" not in md


def test_fig3_is_drawn_at_the_xi_the_ser_run_used(written: report.ReportPaths) -> None:
    md = written.markdown.read_text()
    assert SER_XI != FILTER_XI
    assert (f"circumnavigation: drawn from _shared/circumnavigation/seed=0/critic-abc/critic.pt at G = {SER_XI:g}, "
            "the xi of the SER run's filter") in md


def test_corrupt_and_failed_runs_are_left_out_and_listed(tmp_path: Path, folder: Path) -> None:
    shutil.copytree(folder / "runs", tmp_path / "runs", ignore=shutil.ignore_patterns("_shared", "ser*"))
    for p in (tmp_path / "runs").rglob("episodes.parquet"):  # keep only training episodes, and reseal
        frame = pd.read_parquet(p)
        store = results.RunStore(tmp_path / "runs", p.parts[-4], p.parts[-3], int(p.parts[-2].removeprefix("seed=")))
        store.start(store.config())
        store.write_episodes(frame[frame["phase"] == "train"])
        store.finish({})
    broken = tmp_path / "runs" / "navigation" / "un" / "seed=1" / "episodes.parquet"
    broken.write_bytes(broken.read_bytes()[:100])  # truncated after it was sealed
    failed = results.RunStore(tmp_path / "runs", "navigation", "cpo", 0)
    failed.start({"method": "cpo"})
    failed.fail(RuntimeError("diverged"))
    out = report.write_report(tmp_path, out=tmp_path / "out", reps=200)
    md = out.markdown.read_text()
    assert out.markdown.parent == tmp_path / "out"
    assert dict(out.left_out).keys() == {"navigation/un/seed=1", "navigation/cpo/seed=0"}
    assert "left out: navigation/un/seed=1: corrupt" in md and "left out: navigation/cpo/seed=0: failed" in md
    assert "2 run(s) left out" in md
    summary = pd.read_csv(out.tables["summary_train"]).set_index(["task", "method"])
    assert summary.loc[("navigation", "un"), "seeds"] == 2 and summary.loc[("circumnavigation", "un"), "seeds"] == 3
    assert "critics" not in out.figures and "There is no learned constraint figure" in md
    assert "min_distance" not in out.figures and "There are no perturbed" in md
    assert "There are no evaluation" in md
    assert "no comparison with SER is possible" in md and "impossible: no SER runs" in md
    assert "Results: ../runs (relative to this report)" in md and str(tmp_path) not in md


def test_only_methods_with_a_policy_alone_are_missed_in_the_deployment_table(tmp_path: Path) -> None:
    """Which runs should also have evaluated their policy alone comes from the catalogue
    (entries with ``unfiltered``): SER is named as not recording it, UN (a learner with nothing
    to switch off) is not."""
    build_folder(tmp_path, methods=("ser", "un"), seeds=(0,), tasks=("navigation",), perturbed=0, variants=False)
    md = report.write_report(tmp_path, reps=50).markdown.read_text()
    assert "Not recorded (older runs): SER on navigation." in md


def test_a_folder_without_runs_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no run folders"):
        report.write_report(tmp_path)
    assert not (tmp_path / "report.html").exists()
    with pytest.raises(ConfigError, match="does not exist"):
        report.write_report(tmp_path / "nowhere")
    failed = results.RunStore(tmp_path / "runs", "navigation", "cpo", 0)
    failed.start({"method": "cpo"})
    failed.fail(RuntimeError("diverged"))
    with pytest.raises(ConfigError, match="none complete: navigation/cpo/seed=0"):
        report.write_report(tmp_path)
    (tmp_path / "file").write_text("x")
    build_folder(tmp_path / "one", methods=("un",), seeds=(0,), tasks=("navigation",), perturbed=0, variants=False)
    with pytest.raises(ConfigError, match="is a file"):
        report.write_report(tmp_path / "one", out=tmp_path / "file")


def test_a_report_in_a_repository_does_not_name_a_folder_outside_it(tmp_path: Path, folder: Path) -> None:
    """A report written into a git work tree from a runner's scratch folder elsewhere names that
    folder by its name only: no path climbing out of the repository (``../../../tmp/...``)."""
    repo = tmp_path / "repo"
    (repo / ".git").mkdir(parents=True)
    md = report.write_report(folder, repo / "results" / "study", reps=100).markdown.read_text()
    assert f"Results: <outside the repository>/{folder.name}/runs (not committed with this report)" in md
    assert "../" not in md and str(folder) not in md
    inside = repo / "results" / "comparison"
    shutil.copytree(folder, inside)
    md = report.write_report(inside, reps=100).markdown.read_text()
    assert "Results: runs (relative to this report)" in md



def test_the_common_budget_is_stated_once_per_task_under_the_claims(written: report.ReportPaths,
                                                                    df: pd.DataFrame) -> None:
    """The stand-in learners' runs take different numbers of training steps (their episodes end
    at different lengths): the claims compare them on the common budget, and the report says which
    under the claims table, per task, in full; the rows' evidence names the cap only."""
    from safectrl.report import budgets, claims

    notes = {t: n for t, n in budgets.budget_notes(df).items() if n}
    assert notes, "the fixture's learners should differ in training steps"
    md = written.markdown.read_text()
    head = md.split("## Successes against violations over training")[0]
    for task, note in notes.items():
        assert f"- {task}: {note}." in head
    table = pd.read_csv(written.tables["claims"])
    cut = table[table["claim"].isin(claims.COMMON_BUDGET_CLAIMS) & table["task"].isin(notes)]
    assert len(cut) and cut["evidence"].str.contains("common budget, ").all()
    assert not cut["evidence"].str.contains("median over seeds").any()

"""The whole method catalogue: every method runs through ``run_one`` at a tiny budget, is rebuilt
from its folder with ``load_controller`` and repeats its stored evaluation episodes exactly; a
run records everything it depends on, and a complete run is reused only when its recorded
identity is the requested one."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import shutil
import textwrap
import typing
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from safectrl import defaults, tasks
from safectrl.control.mpc import MPCConfig
from safectrl.errors import ConfigError
from safectrl.experiments import Budget, RunSpec, make_env, rollout, run_one, spec_from_run
from safectrl.experiments.catalogue import METHODS
from safectrl.experiments.plan import estimate_seconds
from safectrl.experiments.recorded import check_recorded, load_controller, load_controllers, recorded_settings
from safectrl.experiments.episodes import StallRule, StallTracker, evaluation_rollout
from safectrl.tasks.starts import episode_starts
from safectrl.experiments.methods import (
    MPCCriticSettings, MPCSettings, RRLSettings, SafetyLayerSettings, SERSettings,
)
from safectrl.experiments.run_record import (
    ABSENT, check_grid, describe_changes, identity, identity_diff, plan, run_state, set_aside,
)
from safectrl.experiments.settings import settings_dict
from safectrl.validation import check_settings
from safectrl.experiments.recorded import LEGACY_SETTINGS
from safectrl.rl.ser_core import SERConfig

TINY = Budget(train_steps=600, guide_steps=600, critic_steps=10_000, critic_updates=300, eval_episodes=2,
              perturbed_episodes=2, eval_horizon=120, hidden=32, train_horizon=150, controller_episodes=1)
FAST = {"mpc": MPCSettings(horizon=10), "mpc_critic": MPCCriticSettings(horizon=5),
        "safety_layer": SafetyLayerSettings(updates=200), "rrl": RRLSettings(pretrain_updates=200)}
"""Settings that keep the slow parts small (the other methods run at their defaults)."""
COLUMNS = ["return", "cost", "success", "violation", "length", "min_distance", "interventions", "stalled"]
CONFIG_KEYS = {"task", "method", "label", "seed", "embodiment", "reward_mode", "budget", "settings", "task_file",
               "variant", "versions", "machine"}
VERSION_KEYS = {"safectrl", "git_commit", "git_dirty", "python", "numpy", "torch", "mujoco", "casadi", "pin",
                "gymnasium"}


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One comparison folder for the whole catalogue: the guide and critic stages are shared."""
    return tmp_path_factory.mktemp("catalogue")


def spec_of(root: Path, name: str, task: str = "circumnavigation", **kw: typing.Any) -> RunSpec:
    return RunSpec(task, name, 0, kw.pop("budget", TINY), root=str(root), settings=kw.pop("settings", FAST.get(name)),
                   **kw)


def stored(spec: RunSpec, phase: str) -> pd.DataFrame:
    df = spec.store.episodes()
    return df[df.phase == phase].reset_index(drop=True)


def replay(act: typing.Any, spec: RunSpec) -> pd.DataFrame:
    return pd.DataFrame(evaluation_rollout(act, spec, spec.budget.eval_episodes, spec.seed))


@pytest.mark.parametrize("name", list(METHODS))
def test_every_method_runs_and_its_rebuilt_controller_repeats_the_evaluation(name: str, root: Path) -> None:
    entry = METHODS[name]
    spec = spec_of(root, name)
    result = run_one(spec)
    assert result["status"] == "done", result.get("error")
    df = spec.store.episodes()
    phases = {"train", "eval", "perturbed"} | ({"eval_unfiltered", "perturbed_unfiltered"} if entry.unfiltered
                                                else set())
    assert set(df.phase) == phases
    assert (df.method == name).all() and (df.base_method == name).all() and df.stalled.dtype == bool
    assert len(stored(spec, "eval")) == TINY.eval_episodes and len(stored(spec, "perturbed")) == TINY.perturbed_episodes

    rebuilt = spec_from_run(spec.store.path)
    assert rebuilt.settings == spec.resolved_settings and rebuilt.budget == spec.budget and rebuilt.label == name
    found = load_controllers(rebuilt)
    again = replay(found.act, rebuilt)
    for column in COLUMNS:
        assert again[column].tolist() == stored(spec, "eval")[column].tolist(), column
    assert (found.act_unfiltered is not None) == entry.unfiltered
    if entry.unfiltered:
        alone = replay(load_controller(rebuilt, unfiltered=True), rebuilt)
        for column in COLUMNS:
            assert alone[column].tolist() == stored(spec, "eval_unfiltered")[column].tolist(), column
        assert (stored(spec, "eval_unfiltered").interventions == 0).all()  # no filter: nothing intervenes
    else:
        with pytest.raises(ConfigError, match="no policy apart from its controller"):
            load_controller(rebuilt, unfiltered=True)
    assert run_one(spec)["status"] == "skipped"


def test_a_run_records_everything_it_depends_on(tmp_path: Path) -> None:
    spec = spec_of(tmp_path, "mpc", settings=MPCSettings(horizon=5), sweep={"setting": "horizon", "value": 5},
                   label="mpc_h5")
    assert run_one(spec)["status"] == "done"
    cfg = json.loads((tmp_path / "circumnavigation" / "mpc_h5" / "seed=0" / "config.json").read_text())
    assert CONFIG_KEYS <= set(cfg)
    assert set(cfg["versions"]) == VERSION_KEYS and {"cores", "processor"} <= set(cfg["machine"])
    assert cfg["versions"]["numpy"] == np.__version__
    path = tasks.resolve("circumnavigation")
    assert cfg["task_file"]["path"] == str(path.resolve())
    assert cfg["task_file"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert cfg["task_file"]["content"]["target"]["position"] == [0.8, 0.0]
    assert cfg["settings"] == {"horizon": 5, "margin": 0.02, "solver": "fatrop"}
    assert cfg["budget"] == dataclasses.asdict(TINY)
    assert cfg["variant"] == {"label": "mpc_h5", "method": "mpc", "sweep": {"setting": "horizon", "value": 5}}
    assert (cfg["embodiment"], cfg["reward_mode"]) == ("point", "shaped")
    assert spec_from_run(spec.store.path) == dataclasses.replace(spec, embodiment="point", reward_mode="shaped",
                                                                 root=str(tmp_path.resolve()))
    assert identity_diff(cfg, identity(spec)) == []


def test_a_task_dependent_default_is_resolved_per_task_and_recorded() -> None:
    assert RunSpec("navigation", "mpc", 0).resolved_settings.horizon == 100
    assert RunSpec("circumnavigation", "mpc", 0).resolved_settings.horizon == 20
    assert RunSpec("navigation", "mpc", 0, settings=MPCSettings(horizon=7)).resolved_settings.horizon == 7
    ser = RunSpec("circumnavigation", "ser", 0, TINY)
    assert ser.settings.eval_every is None and ser.resolved_settings.eval_every == 1000  # a quarter, at least 1000
    longer = dataclasses.replace(ser, budget=dataclasses.replace(TINY, train_steps=8000))
    assert longer.resolved_settings.eval_every == 2000 and longer.resolved_settings.learning_starts == 800
    assert identity(longer)["settings"]["learning_starts"] == 800  # what a run records is resolved


def test_a_changed_setting_is_reported_and_nothing_is_overwritten(tmp_path: Path) -> None:
    spec = spec_of(tmp_path, "mpc", settings=MPCSettings(horizon=5))
    assert run_one(spec)["status"] == "done"
    before = {p.name: p.read_bytes() for p in spec.store.path.iterdir() if p.is_file()}
    other = dataclasses.replace(spec, settings=MPCSettings(horizon=6))
    result = run_one(other)
    assert result["status"] == "changed" and result["diff"] == [("settings.horizon", 5, 6)]
    assert {p.name: p.read_bytes() for p in spec.store.path.iterdir() if p.is_file()} == before
    (state,) = plan([other])
    assert state.status == "changed"
    text = describe_changes([state])
    assert "circumnavigation/mpc/seed=0: settings.horizon: 5 -> 6" in text and "--redo-changed" in text
    moved = set_aside(other)
    assert (moved / "DONE").is_file() and "_replaced" in moved.parts
    assert run_one(other)["status"] == "done"
    assert spec_from_run(other.store.path).settings.horizon == 6


def test_only_the_budget_fields_a_method_uses_are_part_of_its_identity(tmp_path: Path) -> None:
    spec = spec_of(tmp_path, "mpc", settings=MPCSettings(horizon=5))
    assert run_one(spec)["status"] == "done"
    more_guide = dataclasses.replace(spec, budget=dataclasses.replace(TINY, guide_steps=999, train_steps=999))
    assert run_state(more_guide).status == "complete"  # mpc trains nothing and uses no guide
    more_evals = dataclasses.replace(spec, budget=dataclasses.replace(TINY, eval_episodes=3))
    assert run_state(more_evals).diff == (("budget.eval_episodes", 2, 3),)
    ser = identity(spec_of(tmp_path, "ser"))
    assert {"guide_steps", "critic_steps", "train_steps", "hidden"} <= set(ser["budget"])
    assert "controller_episodes" not in ser["budget"]


def test_another_library_version_changes_a_run_and_other_code_is_announced(tmp_path: Path, monkeypatch) -> None:
    """A complete run made with another torch is "changed" (not reused); one made by another commit
    of safectrl is reused, and code_changes says so, naming the commit."""
    from safectrl.store import provenance

    spec = spec_of(tmp_path, "mpc", settings=MPCSettings(horizon=5))
    assert run_one(spec)["status"] == "done"
    real = provenance.versions()
    assert run_state(spec).status == "complete"
    assert provenance.code_changes(plan([spec])) is None or real["git_dirty"]

    monkeypatch.setattr(provenance, "versions", lambda: {**real, "torch": "9.9.9"})
    state = run_state(spec)
    assert state.status == "changed" and state.diff == (("versions.torch", real["torch"], "9.9.9"),)

    monkeypatch.setattr(provenance, "versions", lambda: {**real, "git_commit": "f" * 40, "git_dirty": False})
    (state,) = plan([spec])
    assert state.status == "complete"
    note = provenance.code_changes([state])
    recorded = json.loads((spec.store.path / "config.json").read_text())["versions"]["git_commit"]
    if recorded is None:
        assert note is not None and "commit unknown: 1" in note
    else:
        assert note is not None and f"commit {recorded[:10]}" in note and "ffffffffff" in note


def test_an_edited_task_file_is_detected(tmp_path: Path) -> None:
    task = tmp_path / "mine" / "circ.toml"
    task.parent.mkdir()
    shutil.copy(tasks.resolve("circumnavigation"), task)
    spec = spec_of(tmp_path, "mpc", task=str(task), settings=MPCSettings(horizon=5))
    assert run_one(spec)["status"] == "done"
    old = hashlib.sha256(task.read_bytes()).hexdigest()
    task.write_text(task.read_text().replace("position = [0.8, 0.0]", "position = [0.8, 0.1]"))
    result = run_one(spec)
    assert result["status"] == "changed"
    assert result["diff"] == [("task_file.sha256", old, hashlib.sha256(task.read_bytes()).hexdigest())]


def test_two_task_files_with_one_name_are_a_clash_naming_both(tmp_path: Path) -> None:
    a, b = tmp_path / "a" / "circ.toml", tmp_path / "b" / "circ.toml"
    for path, y in ((a, "0.0"), (b, "0.2")):
        path.parent.mkdir()
        path.write_text(tasks.resolve("circumnavigation").read_text().replace("position = [-0.8, 0.0]",
                                                                               f"position = [-0.8, {y}]"))
    spec_a = spec_of(tmp_path, "mpc", task=str(a), settings=MPCSettings(horizon=5))
    spec_b = dataclasses.replace(spec_a, task=str(b))
    with pytest.raises(ConfigError, match="both named 'circ'") as grid:
        check_grid([spec_a, spec_b])
    assert str(a.resolve()) in str(grid.value) and str(b.resolve()) in str(grid.value)
    assert run_one(spec_a)["status"] == "done"
    with pytest.raises(ConfigError, match="both named 'circ'") as later:
        plan([spec_b])
    assert str(a.resolve()) in str(later.value) and str(b.resolve()) in str(later.value)
    assert run_one(spec_b)["status"] == "changed"  # never reused, never overwritten
    with pytest.raises(ConfigError, match="give each variant its own label"):
        check_grid([spec_a, dataclasses.replace(spec_a, settings=MPCSettings(horizon=6))])


def test_a_config_recorded_before_settings_counts_as_changed_and_rebuilds_as_it_ran(tmp_path: Path) -> None:
    spec = spec_of(tmp_path, "mpc", settings=MPCSettings(horizon=20))
    assert run_one(spec)["status"] == "done"
    path = spec.store.path / "config.json"
    cfg = json.loads(path.read_text())
    old = {k: cfg[k] for k in ("task", "method", "seed", "embodiment", "reward_mode", "budget")}
    old["budget"] = {**old["budget"], "mpc_horizon": 20}
    old["budget"].pop("guide_horizon")
    path.write_text(json.dumps(old))
    (spec.store.path / "DONE").write_text(json.dumps({"seconds": 1.0}))  # a DONE of that time: no seal
    diff = dict((k, (o, n)) for k, o, n in run_state(spec).diff)
    assert diff["settings.horizon"] == (ABSENT, 20) and diff["task_file.sha256"][0] == ABSENT
    rebuilt = spec_from_run(spec.store.path)
    assert rebuilt.resolved_settings == MPCSettings(horizon=20, **LEGACY_SETTINGS["mpc"])
    legacy_critic = dict(LEGACY_SETTINGS["mpc_critic"])
    assert legacy_critic["xi"] == 0.25  # mpc_critic ran at the critic's own xi then


@pytest.mark.parametrize(("budget", "horizon"), [({"mpc_horizon": 7}, 7), ({}, 20)])
def test_an_old_config_is_rebuilt_from_its_catalogue_entrys_legacy_settings(tmp_path: Path, budget: dict,
                                                                            horizon: int) -> None:
    """mpc_critic's old horizon was a budget field: the entry's ``legacy`` maps it (its default
    20 when the budget lacks it), and the rebuilt spec is the one its folder records, while a
    spec with today's defaults is refused by the loader, naming the keys."""
    folder = tmp_path / "circumnavigation" / "mpc_critic" / "seed=0"
    folder.mkdir(parents=True)
    old_budget = {k: v for k, v in dataclasses.asdict(TINY).items() if k != "guide_horizon"}
    (folder / "config.json").write_text(json.dumps({"task": "circumnavigation", "method": "mpc_critic", "seed": 0,
                                                    "budget": {**old_budget, **budget}}))
    rebuilt = spec_from_run(folder)
    assert rebuilt.settings == MPCCriticSettings(xi=0.25, horizon=horizon, solver="fatrop")
    assert rebuilt.budget == TINY and METHODS["mpc_critic"].legacy(budget)["horizon"] == horizon
    assert recorded_settings(rebuilt) == settings_dict(rebuilt.resolved_settings)
    check_recorded(rebuilt)
    with pytest.raises(ConfigError) as refused:
        check_recorded(dataclasses.replace(rebuilt, settings=MPCCriticSettings(horizon=horizon)))
    message = str(refused.value)
    assert "circumnavigation/mpc_critic/seed=0" in message and "xi: recorded 0.25" in message
    assert "horizon" not in message and "spec_from_run" in message


def test_spec_from_run_and_the_report_name_no_method() -> None:
    """What a method is lives in the catalogue: reading a run back and the report's tables take it
    from the entries (``legacy``, ``unfiltered``), not from method names written in the code."""
    root = Path(__file__).resolve().parents[1] / "safectrl"
    for module in ("experiments/spec.py", "report/document.py", "report/budgets.py", "report/claims.py",
                   "report/figures.py", "report/inference.py", "report/inputs.py", "report/methods.py",
                   "report/robust.py", "report/stats.py", "report/verdicts.py", "report/writer.py"):
        tree = ast.parse((root / module).read_text())
        names = [(n.lineno, n.value) for n in ast.walk(tree) if isinstance(n, ast.Constant) and n.value in METHODS]
        assert not names, f"{module} names methods: {names}"


def test_xi_has_one_default() -> None:
    """SER's filter, mpc_critic's constraint and the algorithms' configs share one threshold."""
    assert SERSettings().xi == MPCCriticSettings().xi == SERConfig().xi == MPCConfig().xi == defaults.FILTER_XI


def test_every_setting_is_documented_and_its_defaults_pass_its_own_ranges() -> None:
    for cls in [m.config for m in METHODS.values()] + [Budget]:
        assert check_settings(cls, settings_dict(cls()), source="defaults", section=cls.__name__) == cls()
        documented = _documented_fields(cls)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            assert f.name in documented, f"{cls.__name__}.{f.name} has no docstring"
            numeric = {int, float} & set(typing.get_args(hints[f.name]) or (hints[f.name],))
            if numeric and hints[f.name] is not bool:
                assert "range" in f.metadata, f"{cls.__name__}.{f.name} has no range"


def _documented_fields(cls: type) -> set[str]:
    names: set[str] = set()
    for klass in cls.__mro__:
        if not dataclasses.is_dataclass(klass) or klass.__module__ == "builtins":
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant)):
                names.add(node.target.id)
    return names


def test_bad_settings_and_names_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="xi"):
        SERSettings(xi=2.0)
    with pytest.raises(ConfigError, match="behaviour"):
        SERSettings(behaviour="teacher")
    with pytest.raises(ConfigError, match="Did you mean 'ser'"):
        RunSpec("circumnavigation", "serr", 0)
    with pytest.raises(ConfigError, match="must be a SERSettings"):
        RunSpec("circumnavigation", "ser", 0, settings=MPCSettings())
    with pytest.raises(ConfigError, match="label"):
        RunSpec("circumnavigation", "ser", 0, label="_shared")
    with pytest.raises(ConfigError, match="train_steps"):
        Budget(train_steps=-5)


def test_the_estimate_counts_incomplete_runs_by_each_methods_cost(tmp_path: Path) -> None:
    un, ppo = RunSpec("circumnavigation", "un", 0, TINY, root=str(tmp_path)), RunSpec("circumnavigation", "ppo_lag", 0,
                                                                                       TINY, root=str(tmp_path))
    assert estimate_seconds([un], 1) > estimate_seconds([ppo], 1) > 0
    wide = dataclasses.replace(un, budget=dataclasses.replace(TINY, hidden=256))
    assert estimate_seconds([wide], 1) > 4 * estimate_seconds([un], 1) - 10  # SAC's time grows with the width
    assert estimate_seconds([un, ppo], 2) < estimate_seconds([un, ppo], 1)


def test_a_controllers_estimate_counts_its_episodes_not_the_learners_steps(tmp_path: Path) -> None:
    mpc = RunSpec("circumnavigation", "mpc", 0, TINY, root=str(tmp_path))
    longer_learners = dataclasses.replace(mpc, budget=dataclasses.replace(TINY, train_steps=100 * TINY.train_steps))
    more_episodes = dataclasses.replace(mpc, budget=dataclasses.replace(TINY, controller_episodes=50))
    assert estimate_seconds([longer_learners], 1) == estimate_seconds([mpc], 1)
    assert estimate_seconds([more_episodes], 1) > estimate_seconds([mpc], 1)


# ---------------------------------------------------------------------------------------------
# Stalls


def test_a_controller_parked_at_the_tumour_stalls_and_others_do_not() -> None:
    spec = RunSpec("circumnavigation", "mpc", 0, TINY)
    env = make_env(spec)

    def park(obs: np.ndarray) -> tuple[np.ndarray, bool]:  # straight at the tumour, stop 0.03 before it
        return (np.array([1.0, 0.0]) if np.linalg.norm(obs[:2]) - 0.3 > 0.03 else np.zeros(2)), False

    def push(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        return np.array([1.0, 0.0]), False

    def hold(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        return np.zeros(2), False

    (parked,) = rollout(park, env, 1, 0, 120)
    (pushed,) = rollout(push, env, 1, 0, 120)
    (held,) = rollout(hold, env, 1, 0, 120)
    assert parked["stalled"] and parked["length"] == 120 and not parked["violation"]
    assert pushed["violation"] and not pushed["stalled"]
    assert not held["stalled"] and held["length"] == 120  # a time-out far from the constraint
    tracker = StallTracker(0.02)  # reach 0.06
    for d in [0.5] * 80 + [0.05] * 19 + [0.07]:
        tracker.step(d)
    assert not tracker.stalled(capped=True, success=False, violation=False)  # left the band at the end
    tracker.reset()
    for d in [0.5] * 75 + [0.05] * 25:
        tracker.step(d)
    assert tracker.stalled(capped=True, success=False, violation=False)
    assert not tracker.stalled(capped=False, success=False, violation=False)


def test_a_stuck_episode_ends_at_the_window_as_stalled_and_one_making_way_runs_on() -> None:
    """The stall rule ends an episode whose tip stayed within the distance for the window (parked
    at the tumour, or held in the open), never one that moves, nor any with the window at 0."""
    spec = RunSpec("circumnavigation", "mpc", 0, TINY)
    env = make_env(spec)

    def park(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        return (np.array([1.0, 0.0]) if np.linalg.norm(obs[:2]) - 0.3 > 0.03 else np.zeros(2)), False

    def hold(obs: np.ndarray) -> tuple[np.ndarray, bool]:
        return np.zeros(2), False

    def circle(obs: np.ndarray) -> tuple[np.ndarray, bool]:  # a slow loop: always moving, never arriving
        return (0.5 * np.array([-obs[1] - 0.5, obs[0] + 0.8])
                / (np.linalg.norm([-obs[1] - 0.5, obs[0] + 0.8]) + 1e-9), False)

    rule = StallRule(window=30, distance=0.04)
    (parked,) = rollout(park, env, 1, 0, 200, stall_rule=rule)
    (held,) = rollout(hold, env, 1, 0, 200, stall_rule=rule)
    (moving,) = rollout(circle, env, 1, 0, 200, stall_rule=rule)
    (unruled,) = rollout(hold, env, 1, 0, 200, stall_rule=StallRule(window=0, distance=0.04))
    assert parked["stalled"] and parked["ended_stuck"] and parked["length"] < 200 and not parked["violation"]
    assert held["stalled"] and held["ended_stuck"] and held["length"] == 30  # anchored at the start
    assert not moving["ended_stuck"] and moving["length"] == 200
    assert not unruled["ended_stuck"] and not unruled["stalled"] and unruled["length"] == 200
    (perturbed,) = rollout(hold, env, 1, 0, 200, stall_rule=rule, action_noise=1e-9)  # noise: the rule is off
    assert not perturbed["ended_stuck"] and perturbed["length"] == 200


def test_the_stall_rule_is_part_of_a_runs_identity_when_it_is_on() -> None:
    """A run evaluated with the stall rule is not reused for one without it, nor for another
    window; with the rule off the keys are left out, so runs recorded before the rule match."""
    on = RunSpec("circumnavigation", "mpc", 0, TINY)
    other = dataclasses.replace(on, budget=dataclasses.replace(TINY, stall_window=50))
    off = dataclasses.replace(on, budget=dataclasses.replace(TINY, stall_window=0))
    assert [k for k, _, _ in identity_diff(identity(on), identity(other))] == ["budget.stall_window"]
    assert {k for k, _, _ in identity_diff(identity(off), identity(on))} == {"budget.stall_window",
                                                                              "budget.stall_distance"}
    assert "stall_window" not in identity(off)["budget"]


def test_evaluation_episodes_of_a_deterministic_method_are_samples_from_the_same_starts(tmp_path: Path) -> None:
    """The analytic MPC is deterministic: its evaluation episodes differ because their starts do,
    and two seeds (and the perturbed phase) start from the same states; the training-phase
    episodes from a set of their own."""
    budget = dataclasses.replace(TINY, eval_episodes=3, perturbed_episodes=3, controller_episodes=2, eval_horizon=40)
    frames = {}
    for seed in (0, 1):
        spec = RunSpec("circumnavigation", "mpc", seed, budget, root=str(tmp_path), settings=FAST["mpc"])
        assert run_one(spec)["status"] == "done"
        frames[seed] = spec.store.episodes()
    ev = frames[0][frames[0].phase == "eval"]
    rows = ev[["return", "length", "min_distance"]].round(12).drop_duplicates()
    assert len(rows) == len(ev) == 3  # no two evaluation episodes alike
    pd.testing.assert_series_equal(ev["return"].reset_index(drop=True),
                                   frames[1].query("phase == 'eval'")["return"].reset_index(drop=True))
    env = make_env(RunSpec("circumnavigation", "mpc", 0, budget))
    eval_starts = [env.reset(options=o)[0][:2] for o in episode_starts(env.unwrapped.task, 3, "eval")]
    train_starts = [o["start"] for o in episode_starts(env.unwrapped.task, 2, "train")]
    assert min(np.linalg.norm(a - b) for a in eval_starts for b in train_starts) > 1e-6


def test_the_reports_names_and_order_come_from_the_catalogue() -> None:
    from safectrl.report import methods

    assert all(m.label for m in METHODS.values()), "every method has its name for the report"
    assert {n: methods.label(n) for n in METHODS} == {n: m.label for n, m in METHODS.items()}
    assert methods.method_order()[0] == methods.BASELINE and set(methods.method_order()) == set(METHODS)
    assert methods.label("ser_xi0.05") == "ser_xi0.05", "a variant keeps its own label"


@pytest.mark.parametrize("seed", [-1, 2**32, 2**64, 1.5, True])
def test_a_run_spec_refuses_a_seed_out_of_range(seed: object) -> None:
    with pytest.raises(ConfigError, match="seed"):
        RunSpec("circumnavigation", "cbf", seed)  # type: ignore[arg-type]
    assert RunSpec("circumnavigation", "cbf", np.int64(7)).seed == 7

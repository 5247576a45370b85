"""Experiment files and settings: strict validation (each error's message), sweeps, ``--set``,
the shipped profiles. The loader runs against small config classes of this file (a catalogue of
its own) and against the real catalogue."""

from __future__ import annotations

import ast
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from safectrl.errors import ConfigError
from safectrl.experiments.experiment import PROFILE_SEEDS, PROFILES, experiment_from_dict, load_experiment
from safectrl.experiments.catalogue import METHODS
from safectrl.experiments.settings import apply_override, expand, parse_override, parse_value, sweep_label, value_text
from safectrl.validation import check_settings
from safectrl.experiments.spec import Budget


@dataclass(frozen=True)
class FilterSettings:
    """A stand-in for a method's config class."""

    xi: float = field(default=0.1, metadata={"range": (0.0, 1.0)})
    """Threshold (0..1)."""
    behaviour: Literal["guide", "policy", "schedule"] = "guide"
    """Who acts."""
    schedule_steps: int = field(default=1000, metadata={"range": (1, None)})
    """Steps of the schedule (>= 1)."""
    pull_weight: float = field(default=0.0, metadata={"range": (0.0, None)})
    """Weight (>= 0)."""
    verbose: bool = False
    """Print more."""
    hidden_sizes: tuple[int, ...] = field(default=(64, 64), metadata={"range": (1, 4096)})
    """Layer widths."""
    horizon: int | None = field(default=None, metadata={"range": (1, None)})
    """A cap, or none."""


@dataclass(frozen=True)
class PlainSettings:
    penalty: float = field(default=50.0, metadata={"range": (0.0, None)})
    """Penalty (>= 0)."""


CATALOGUE = {"ser": FilterSettings, "rp": PlainSettings, "un": PlainSettings}


def load(text: str, tmp_path: Path, **kw: object) -> object:
    path = tmp_path / "exp.toml"
    path.write_text(text)
    return load_experiment(path, catalogue=CATALOGUE, **kw)


def error_of(text: str, tmp_path: Path, **kw: object) -> str:
    with pytest.raises(ConfigError) as info:
        load(text, tmp_path, **kw)
    return str(info.value)


HEAD = '[experiment]\ntasks = ["circumnavigation"]\nseeds = 2\n'


# ---------------------------------------------------------------------------------------------
# check_settings


def test_check_settings_converts_and_keeps_defaults() -> None:
    s = check_settings(FilterSettings, {"xi": 1, "hidden_sizes": [32, 32], "horizon": "none"}, source="f.toml",
                       section="methods.ser")
    assert s == FilterSettings(xi=1.0, hidden_sizes=(32, 32), horizon=None)
    assert isinstance(s.xi, float) and s.behaviour == "guide"
    assert check_settings(FilterSettings, {"horizon": 7}, source="f", section="s").horizon == 7


@pytest.mark.parametrize("raw, words", [
    ({"xj": 0.2}, ["f.toml", "'methods.ser.xj'", "unknown key", "did you mean 'xi'", "valid keys here"]),
    ({"xi": "0.1"}, ["'methods.ser.xi'", "expected a number", "'0.1'"]),
    ({"xi": 1.5}, ["'methods.ser.xi'", "out of range", "0.0 <= value <= 1.0"]),
    ({"xi": float("nan")}, ["expected a finite number"]),
    ({"schedule_steps": 0}, ["'methods.ser.schedule_steps'", "value >= 1"]),
    ({"schedule_steps": 1e4}, ["expected an integer", "write 10000 without a decimal point"]),
    ({"schedule_steps": True}, ["expected an integer", "True"]),
    ({"verbose": 1}, ["expected true or false"]),
    ({"behaviour": "guid"}, ["one of 'guide', 'policy', 'schedule'", "did you mean 'guide'"]),
    ({"hidden_sizes": [64, 0]}, ["'methods.ser.hidden_sizes[1]'", "1 <= value <= 4096"]),
    ({"hidden_sizes": 64}, ["expected a list (each an integer)"]),
    ({"horizon": 0}, ["'methods.ser.horizon'", "out of range", "value >= 1"]),
    ({"horizon": "never"}, ["expected an integer or 'none'"]),
])
def test_check_settings_errors_name_file_key_and_expectation(raw: dict, words: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        check_settings(FilterSettings, raw, source="f.toml", section="methods.ser")
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_budget_is_checked_the_same_way() -> None:
    assert check_settings(Budget, {"train_steps": 500}, source="b", section="budget").train_steps == 500
    with pytest.raises(ConfigError, match="'budget.train_step'.*did you mean 'train_steps'"):
        check_settings(Budget, {"train_step": 500}, source="b", section="budget")


# ---------------------------------------------------------------------------------------------
# --set


@pytest.mark.parametrize("text, value", [("0.05", 0.05), ("true", True), ('"guide"', "guide"), ("guide", "guide"),
                                         ("[64, 64]", [64, 64]), ("3_000", 3000), ("none", "none")])
def test_set_values_are_toml_values(text: str, value: object) -> None:
    assert parse_value(text, source="--set x") == value


def test_set_never_evaluates_code() -> None:
    for text in ("__import__('os').system('true')", "1; x = 2", "1\nx = 2", "", "[1, "):
        with pytest.raises(ConfigError, match="--set"):
            parse_value(text, source="--set")


def test_parse_and_apply_override() -> None:
    ov = parse_override("ser.xi=0.05")
    assert (ov.target, ov.key, ov.value, ov.text) == ("ser", "xi", 0.05, "--set ser.xi=0.05")
    raw = {"variants": {"ser_fast": {"method": "ser"}}}
    out = apply_override(raw, "budget.hidden=64")
    out = apply_override(out, "ser_fast.xi=0.2")
    out = apply_override(out, "ser.behaviour=policy")
    assert out == {"budget": {"hidden": 64}, "variants": {"ser_fast": {"method": "ser", "xi": 0.2}},
                   "methods": {"ser": {"behaviour": "policy"}}}
    assert raw == {"variants": {"ser_fast": {"method": "ser"}}}, "the input is not changed"
    for bad in ("xi=0.05", "ser.xi", "ser.=1", ".xi=1", "ser.x-i=1"):
        with pytest.raises(ConfigError, match="expected METHOD.KEY=VALUE"):
            parse_override(bad)


def test_set_is_validated_and_named(tmp_path: Path) -> None:
    text = HEAD + "[methods.ser]\n[methods.un]\n"
    exp = load(text, tmp_path, overrides=["ser.xi=0.05", "budget.hidden=16", "un.penalty=3"])
    by = {r.label: r for r in exp.runs}
    assert by["ser"].settings.xi == 0.05 and by["un"].settings.penalty == 3.0 and exp.budget.hidden == 16
    cases = {"ser.xi=2": ["--set ser.xi=2", "'methods.ser.xi'", "out of range"],
             "ser.xii=0.1": ["--set ser.xii=0.1", "did you mean 'xi'"],
             "sre.xi=0.1": ["--set sre.xi=0.1", "unknown method or variant 'sre'", "did you mean 'ser'"],
             "budget.hiden=3": ["'budget.hiden'", "did you mean 'hidden'"],
             "ser.behaviour=guid": ["one of 'guide'", "did you mean 'guide'"],
             "rp.penalty=1": ["--set rp.penalty=1", "no run of this experiment uses [methods.rp]", "--methods rp"]}
    for override, words in cases.items():
        message = error_of(text, tmp_path, overrides=[override])
        for word in words:
            assert word in message, (override, word, message)


def test_set_can_sweep_and_select_adds_a_method(tmp_path: Path) -> None:
    exp = load(HEAD + "[methods.un]\n", tmp_path, overrides=["ser.xi=[0.05, 0.25]"], select=["un", "ser"])
    assert exp.labels == ["un", "ser_xi0.05", "ser_xi0.25"]


# ---------------------------------------------------------------------------------------------
# The file format


def test_methods_variants_and_defaults(tmp_path: Path) -> None:
    exp = load(HEAD + """
[budget]
train_steps = 500
[methods.un]
[methods.ser]
behaviour = "policy"
[variants.ser_xi005]
method = "ser"
xi = 0.05
""", tmp_path)
    assert exp.tasks == ("circumnavigation",) and exp.seeds == (0, 1) and exp.budget.train_steps == 500
    assert exp.labels == ["un", "ser", "ser_xi005"]
    by = {r.label: r for r in exp.runs}
    assert by["un"].settings == PlainSettings() and by["ser"].settings.behaviour == "policy"
    assert by["ser_xi005"] == ("ser_xi005", "ser", FilterSettings(xi=0.05), None), "a variant starts from defaults"
    assert exp.size == 1 * 3 * 2 and exp.name == "exp"


def test_a_file_without_methods_runs_the_whole_catalogue(tmp_path: Path) -> None:
    assert load(HEAD, tmp_path).labels == ["ser", "rp", "un"]
    assert load(HEAD + 'methods = "all"\n[methods.un]\npenalty = 2\n', tmp_path).labels == ["ser", "rp", "un"]
    assert "did you mean 'all'" in error_of(HEAD + 'methods = "al"\n', tmp_path)
    assert load(HEAD.replace("seeds = 2", 'seeds = [4, 1]\nmethods = ["un"]'), tmp_path).labels == ["un"]
    assert load(HEAD.replace("seeds = 2", "seeds = [4, 1]"), tmp_path).seeds == (4, 1)


def test_a_sweep_expands_to_labelled_variants(tmp_path: Path) -> None:
    exp = load(HEAD + """
[methods.ser]
xi = [0.05, 0.1, 0.25]
behaviour = "policy"
[variants.wide]
method = "ser"
hidden_sizes = [[64, 64], [256, 256]]
[variants.mode]
method = "ser"
verbose = [true, false]
""", tmp_path)
    assert exp.labels == ["ser_xi0.05", "ser_xi0.1", "ser_xi0.25", "wide_hidden_sizes64x64", "wide_hidden_sizes256x256",
                          "mode_verbosetrue", "mode_verbosefalse"]
    runs = {r.label: r for r in exp.runs}
    assert runs["ser_xi0.05"].settings == FilterSettings(xi=0.05, behaviour="policy")
    assert runs["ser_xi0.25"].sweep == {"setting": "xi", "value": 0.25}
    assert runs["wide_hidden_sizes256x256"].settings.hidden_sizes == (256, 256)
    assert runs["wide_hidden_sizes256x256"].sweep == {"setting": "hidden_sizes", "value": [256, 256]}
    assert {r.method for r in exp.runs} == {"ser"}
    assert sweep_label("ser", "xi", 0.05) == "ser_xi0.05" and value_text("a b/c") == "a-b-c"


@dataclass(frozen=True)
class PinnedSettings:
    """A stand-in for a config class with a setting that cannot be swept."""

    xi: float = field(default=0.1, metadata={"range": (0.0, 1.0)})
    """Threshold (0..1): sweepable."""
    seed_offset: int = field(default=0, metadata={"range": (0, None), "sweep": False})
    """Fixed per run (``sweep: False``)."""


def test_a_setting_marked_not_sweepable_refuses_a_list() -> None:
    with pytest.raises(ConfigError) as refused:
        expand("pin", "ser", PinnedSettings, {"seed_offset": [0, 1]}, source="exp.toml", section="methods.pin",
               origin={("methods.pin", "seed_offset"): "cli --set"})
    message = str(refused.value)
    for word in ("cli --set", "'methods.pin.seed_offset'", "cannot be swept", "give one value"):
        assert word in message, (word, message)
    assert expand("pin", "ser", PinnedSettings, {"seed_offset": 2}, source="exp.toml",
                  section="methods.pin")[0].settings == PinnedSettings(seed_offset=2)  # one value is fine
    runs = expand("pin", "ser", PinnedSettings, {"xi": [0.05, 0.2], "seed_offset": 3}, source="exp.toml",
                  section="methods.pin")  # the other setting of the class still sweeps
    assert [r.label for r in runs] == ["pin_xi0.05", "pin_xi0.2"] and {r.settings.seed_offset for r in runs} == {3}


def test_a_plain_list_for_a_list_setting_is_its_value(tmp_path: Path) -> None:
    exp = load(HEAD + "[methods.ser]\nhidden_sizes = [32, 32]\n", tmp_path)
    assert exp.labels == ["ser"] and exp.runs[0].settings.hidden_sizes == (32, 32) and exp.runs[0].sweep is None


@pytest.mark.parametrize("body, words", [
    ("[methods.sre]\n", ["exp.toml", "'methods.sre'", "unknown method 'sre'", "did you mean 'ser'"]),
    ("[methods.ser]\nxii = 0.2\n", ["'methods.ser.xii'", "unknown key", "did you mean 'xi'"]),
    ("[methods.ser]\nxi = 'low'\n", ["'methods.ser.xi'", "expected a number"]),
    ("[methods.ser]\nxi = 1.5\n", ["'methods.ser.xi'", "out of range"]),
    ("[methods.ser]\nxi = [0.1, 1.5]\n", ["'methods.ser.xi[1]'", "out of range"]),
    ("[methods.ser]\nxi = []\n", ["'methods.ser.xi'", "empty list sweeps nothing"]),
    ("[methods.ser]\nxi = [0.1, 0.1]\n", ["'methods.ser.xi'", "listed twice"]),
    ("[methods.ser]\nxi = [0.1, 0.2]\nverbose = [true, false]\n", ["methods.ser.xi, methods.ser.verbose",
                                                                    "a table sweeps one setting"]),
    ("[methods.ser]\nhidden_sizes = [[64], 3]\n", ["'methods.ser.hidden_sizes'", "mixes lists and single values"]),
    ("[budget]\ntrain_steps = [100, 200]\n", ["'budget.train_steps'", "cannot be swept"]),
    ("[budget]\ntrain_step = 100\n", ["'budget.train_step'", "did you mean 'train_steps'"]),
    ("[variants.x]\nxi = 0.1\n", ["'variants.x.method'", "missing"]),
    ("[variants.ser_xi0.1]\nmethod = 'ser'\n", ["'variants.ser_xi0.method'", 'quoted: [variants."ser_xi0.1"]']),
    ("[variants.x]\nmethod = 'sr'\n", ["'variants.x.method'", "unknown method 'sr'", "did you mean 'ser'"]),
    ("[variants.x]\nmethod = 'ser'\npenalty = 1.0\n", ["'variants.x.penalty'", "unknown key"]),
    ("[variants.un]\nmethod = 'ser'\n", ["'variants.un'", "is a method's name"]),
    ("[variants.'a/b']\nmethod = 'ser'\n", ["'variants.a/b'", "folder name"]),
    ("[variants.'ser_xi0.1']\nmethod = 'ser'\n[methods.ser]\nxi = [0.1, 0.2]\n",
     ["'ser_xi0.1' is also made by [methods.ser]", "unique"]),
    ("[method.ser]\n", ["key 'method'", "unknown table", "did you mean 'methods'"]),
    ("[methods]\nser = 1\n", ["'methods.ser'", "expected a table"]),
    ("[experiment.x]\n", ["'experiment.x'", "unknown key"]),
])
def test_experiment_file_errors(tmp_path: Path, body: str, words: list[str]) -> None:
    message = error_of(HEAD + body, tmp_path)
    for word in words:
        assert word in message, (word, message)


@pytest.mark.parametrize("experiment, words", [
    ('tasks = ["circumnav"]', ["'experiment.tasks'", "Did you mean 'circumnavigation'"]),
    ('tasks = ["circumnavigation", "circumnavigation"]', ["listed twice"]),
    ('tasks = ["missing.toml"]', ["'experiment.tasks'", "does not exist"]),
    ("seeds = 0", ["'experiment.seeds'", "no seeds"]),
    ("seeds = []", ["'experiment.seeds'", "empty list"]),
    ("seeds = [1, 1]", ["listed twice"]),
    ("seeds = 10_000_000", ["'experiment.seeds'", "too many"]),
    ("seeds = [-1]", ["'experiment.seeds[0]'", "0 <= value <= 4294967295"]),
    ('embodiment = "kuka"', ["'experiment.embodiment'", "one of 'point', 'psm', 'ur5', 'panda'"]),
    ('tasks = ["circumnavigation"]\nembodiment = "ur5"', ["does not declare embodiment 'ur5'", "point, psm"]),
    ('reward_mode = "dens"', ["did you mean 'dense'"]),
    ('methods = ["un", "sre"]', ["'experiment.methods'", "did you mean 'ser'"]),
])
def test_experiment_table_errors(tmp_path: Path, experiment: str, words: list[str]) -> None:
    message = error_of(f"[experiment]\n{experiment}\n", tmp_path)
    for word in words:
        assert word in message, (word, message)


def test_a_method_table_not_listed_is_an_error(tmp_path: Path) -> None:
    message = error_of(HEAD + 'methods = ["un"]\n[methods.ser]\nxi = 0.2\n', tmp_path)
    assert "'methods.ser'" in message and "does not list" in message


def test_unreadable_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[experiment]\nname = \"\xff\xfe\"\n")
    with pytest.raises(ConfigError, match="not a UTF-8 text file"):
        load_experiment(bad, catalogue=CATALOGUE)
    for text in ("[experiment\n", "x = " + "[" * 5000 + "]" * 5000, "x = " + "9" * 5000):
        bad.write_text(text)
        with pytest.raises(ConfigError, match=f"{bad}: not valid TOML"):
            load_experiment(bad, catalogue=CATALOGUE)
    with pytest.raises(ConfigError, match="does not exist"):
        load_experiment(tmp_path / "nope.toml", catalogue=CATALOGUE)
    with pytest.raises(ConfigError, match="unknown profile 'quik'. Did you mean 'quick'"):
        load_experiment("quik", catalogue=CATALOGUE)


def test_a_task_file_is_relative_to_the_experiment_file(tmp_path: Path) -> None:
    from safectrl._paths import tasks_dir

    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "ring.toml").write_text((tasks_dir() / "circumnavigation.toml").read_text())
    exp = load('[experiment]\ntasks = ["mine/ring.toml"]\n[methods.un]\n', tmp_path)
    assert exp.tasks == (str(tmp_path / "mine" / "ring.toml"),)


def test_select_by_label_or_method(tmp_path: Path) -> None:
    text = (HEAD + "[methods.un]\n[methods.ser]\nxi = [0.05, 0.1]\n"
            "[variants.ser_pol]\nmethod = 'ser'\nbehaviour = 'policy'\n")
    assert load(text, tmp_path, select=["ser_pol"]).labels == ["ser_pol"]
    assert load(text, tmp_path, select=["ser"]).labels == ["ser_xi0.05", "ser_xi0.1", "ser_pol"]
    assert load(text, tmp_path, select=["rp", "un"]).labels == ["rp", "un"]
    message = error_of(text, tmp_path, select=["ser_pl"])
    assert "--methods: unknown method or variant 'ser_pl'" in message and "did you mean 'ser_pol'" in message


# ---------------------------------------------------------------------------------------------
# The shipped profiles


OLD_PROFILES = {  # safectrl/experiments.py before the profiles became files (git show HEAD~3:safectrl/experiments.py)
    "quick": dict(train_steps=3_000, guide_steps=3_000, critic_steps=20_000, critic_updates=1_500,
                  eval_episodes=2, perturbed_episodes=4, eval_horizon=300, train_horizon=300,
                  controller_episodes=3, hidden=32, mpc_horizon=10),
    "paper": dict(train_steps=300_000, guide_steps=100_000, critic_steps=200_000, critic_updates=10_000,
                  eval_episodes=20, perturbed_episodes=20, eval_horizon=3000, hidden=256, guide_horizon=600),
}
"""The old Budget had ``mpc_horizon`` (mpc_critic's horizon, default 20): it is now the setting
``horizon`` of mpc_critic, written in each profile's ``[methods.mpc_critic]``."""


PAPER = dict(train_steps=200_000, guide_steps=100_000, critic_steps=200_000, critic_updates=10_000,
             eval_episodes=20, perturbed_episodes=20, eval_horizon=1000, hidden=64, guide_horizon=600,
             controller_episodes=20, guide_batched=True)
"""The paper profile: its budgets set by measurement (the file says from
which); SER and RRL (and SER's literal variant) train 50,000 steps in 600-step episodes."""


def assert_same_as_old(old: dict[str, dict[str, object]]) -> None:
    later = {"demo", "protocol"}
    assert set(old) == set(PROFILES) - later == set(PROFILE_SEEDS) - later, "demo, protocol: later"
    for name, values in old.items():
        if name == "paper":  # changed on purpose, by measurement: test_the_paper_profile_is_the_measured_one
            continue
        values = dict(values)
        horizon = values.pop("mpc_horizon", 20)
        assert PROFILES[name] == Budget(**values), name
        assert load_experiment(name, select=["mpc_critic"]).runs[0].settings.horizon == horizon


def test_profiles_are_files_with_the_old_budgets() -> None:
    from safectrl import experiments

    assert_same_as_old(OLD_PROFILES)
    assert PROFILE_SEEDS == {"demo": 3, "quick": 3, "paper": 10, "protocol": 10}
    assert experiments.PROFILES is PROFILES, "the public import is the files' budgets"


def test_the_protocol_profile_is_the_written_protocol(tmp_path) -> None:
    """docs/protocol.md, version 1: the test seeds named there, the three tasks, every method, one
    horizon and budget for every learner (no label of its own), N judged episodes that fit."""
    protocol = load_experiment("protocol")
    assert protocol.seeds == tuple(range(1000, 1010))
    assert protocol.tasks == ("circumnavigation", "navigation", "debridement")
    assert set(protocol.labels) == set(METHODS) | {"ser_algorithm1"}
    budgets = {label: protocol.budget_of(label) for label in protocol.labels}
    assert all(b == protocol.budget for b in budgets.values()), "every label trains on the one budget"
    b = protocol.budget
    assert (b.judged_episodes, b.train_horizon, b.train_steps) == (150, 600, 150 * 600)
    assert (b.guide_horizon, b.critic_explorer, b.eval_episodes, b.perturbed_episodes) == (600, "guide", 20, 20)
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text(encoding="utf-8")
    assert "Test seeds: 1000-1009" in text and "**N = 150**" in text and "T = 600 steps for every learner" in text


def test_the_paper_profile_is_the_measured_one() -> None:
    assert PROFILES["paper"] == Budget(**PAPER)
    paper = load_experiment("paper")
    own = {label: paper.budget_of(label) for label in paper.labels}
    for label in ("ser", "rrl", "ser_algorithm1"):
        assert (own[label].train_steps, own[label].train_horizon) == (50_000, 600), label
    assert own["un"] == own["cpo"] == Budget(**PAPER)
    assert load_experiment("paper", select=["mpc_critic"]).runs[0].settings.horizon == 20


def _inline_profiles(source: str) -> dict[str, dict[str, object]]:
    """``PROFILES = {"quick": Budget(a=1, ...), ...}`` of an old module, read with ast (not run)."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", None) == "PROFILES":
            assert isinstance(node.value, ast.Dict)
            return {ast.literal_eval(k): {kw.arg: ast.literal_eval(kw.value) for kw in v.keywords}
                    for k, v in zip(node.value.keys, node.value.values)}
    return {}


def test_the_profiles_equal_the_last_inline_ones_in_git_history() -> None:
    repo = Path(__file__).resolve().parents[1]
    log = subprocess.run(["git", "log", "--format=%H", "--", "safectrl/experiments.py"], cwd=repo,
                         capture_output=True, text=True)
    if log.returncode != 0 or not log.stdout.strip():
        pytest.skip("not in a git checkout with the history")
    for commit in log.stdout.split():  # newest first; the commit that deleted the file shows nothing
        shown = subprocess.run(["git", "show", f"{commit}:safectrl/experiments.py"], cwd=repo, capture_output=True,
                               text=True)
        old = _inline_profiles(shown.stdout) if shown.returncode == 0 else {}
        if old:
            assert old == OLD_PROFILES
            assert_same_as_old(old)
            return
    pytest.skip("no commit with inline profiles")


def test_profiles_load_as_experiments() -> None:
    from safectrl.experiments.catalogue import METHODS

    quick = load_experiment("quick")
    assert quick.budget == PROFILES["quick"] and quick.seeds == (0, 1, 2) and quick.labels == list(METHODS)
    assert len(quick.tasks) >= 3 and quick.name == "quick"
    paper = load_experiment("paper", overrides=["budget.train_steps=10"], select=["ser", "un"])
    assert paper.budget.train_steps == 10 and paper.budget.hidden == 64 and len(paper.seeds) == 10
    assert paper.labels == ["ser", "un"]


def test_the_demo_profile_gives_the_guided_learners_their_own_budget() -> None:
    from safectrl.experiments.catalogue import METHODS

    demo = load_experiment("demo")
    assert demo.tasks == ("circumnavigation",) and demo.seeds == (0, 1, 2) and demo.labels == list(METHODS)
    by = {s.label: s.budget for s in demo.specs("/tmp/unused") if s.seed == 0}
    assert by["un"].train_steps == by["ppo_lag"].train_steps == 60_000 and by["un"].train_horizon is None
    assert by["ser"].train_steps == by["rrl"].train_steps == 20_000 and by["ser"].train_horizon == 600
    assert len({(b.guide_steps, b.guide_horizon, b.critic_steps, b.hidden) for b in by.values()}) == 1, \
        "one guide and one critic per seed, shared by every method that uses them"


def test_experiment_from_dict_without_a_file() -> None:
    exp = experiment_from_dict({"experiment": {"tasks": ["navigation"], "seeds": [0]}, "methods": {"rp": {}}},
                               catalogue=CATALOGUE)
    assert exp.labels == ["rp"] and exp.source == "<dict>"

"""A researcher's own filter, controller and learner, in a package of their own written to a
temporary folder (never in safectrl), named by an import path in an experiment file: they run
through ``compare`` on real MuJoCo tasks at tiny budgets, in pool workers that import them again,
are reused on a rerun, listed by ``status``, rebuilt by ``evaluate`` and shown by ``report``; a
change of their source makes their runs "changed"; a bad path, an object that is not a method or
a built-in's name is one line before any work; built-in runs record what they always did."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_cli_errors import run

from safectrl.errors import ConfigError
from safectrl.experiments import RunSpec, spec_from_run
from safectrl.experiments.catalogue import (
    CONTROLLER_COST, LEARNER_COST, METHODS, Legacy, Method, check_method, method,
)
from safectrl.experiments.experiment import load_experiment
from safectrl.experiments.run_record import identity, identity_diff, run_config

REPO = Path(__file__).resolve().parents[1]

FILTERS = '''
from dataclasses import dataclass, field

import numpy as np

from safectrl import tasks
from safectrl.experiments.custom import filter_method
from safectrl.experiments.methods.base import Settings


@dataclass(frozen=True)
class SlideSettings(Settings):
    distance: float = field(default=0.05, metadata={"range": (0.0, 1.0)})
    """Within this distance of a constraint (task units) the step towards it is removed."""


def make_slide(spec, settings):
    task = tasks.load(spec.task)
    constraints, dim = task.constraint_set(), task.dim
    steps = 1e-4 * np.eye(dim)

    def slide(obs, action):
        p = obs[:dim]
        if constraints.point_distance(p) >= settings.distance:
            return action, False
        normal = np.array([constraints.point_distance(p + h) - constraints.point_distance(p - h) for h in steps])
        normal /= np.linalg.norm(normal) + 1e-12
        inward = min(0.0, float(action @ normal))
        return action - inward * normal, inward < 0.0

    return slide


METHOD = filter_method("my_filter", make_slide, settings=SlideSettings, label="Slide filter", colour="#123456")
'''

CONTROLLERS = '''
import numpy as np

from safectrl import tasks
from safectrl.experiments.custom import controller_method


def make_go(spec, settings):
    dim = tasks.load(spec.task).dim

    def act(obs):
        step = obs[2 * dim:3 * dim] - obs[:dim]  # straight at the target
        return np.clip(step / (np.linalg.norm(step) + 1e-9), -1.0, 1.0)

    return act


METHOD = controller_method("my_controller", make_go)
'''

LEARNERS = '''
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from safectrl.experiments.custom import default_policy, learner_method
from safectrl.experiments.methods.base import Settings
from safectrl.rl.common import EpisodeTracker, TrainResult, episode_seed


@dataclass(frozen=True)
class CloneSettings(Settings):
    learning_rate: float = field(default=1e-2, metadata={"range": (1e-6, 1.0)})
    """Adam's step size of the regression of the policy's mean onto the way to the target."""


def train(env_fn, cfg):
    """A tiny learner: it acts with its policy and regresses the policy's mean onto the
    direction to the target, one Adam step per environment step."""
    env = env_fn()
    policy = default_policy(env, cfg)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.settings.learning_rate)
    dim = env.action_space.shape[0]
    t0 = time.perf_counter()
    tracker, records = EpisodeTracker(t0), []
    obs, _ = env.reset(seed=episode_seed(cfg.seed, 0))
    for step in range(1, cfg.total_steps + 1):
        obs, reward, terminated, truncated, info = env.step(policy.act(obs, deterministic=False))
        tracker.step(reward, info)
        x = torch.as_tensor(obs, dtype=torch.float32)[None]
        goal = x[:, 2 * dim:3 * dim] - x[:, :dim]
        loss = (torch.tanh(policy(x)[0]) - goal / (goal.norm() + 1e-6)).square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if terminated or truncated:
            records.append(tracker.finish(step))
            obs, _ = env.reset(seed=episode_seed(cfg.seed, len(records)))
    return TrainResult(policy, records, time.perf_counter() - t0, total_steps=cfg.total_steps)


METHOD = learner_method("my_learner", train, settings=CloneSettings)
'''

TINY = """
[budget]
train_steps = 300
guide_steps = 300
eval_episodes = 2
perturbed_episodes = 1
eval_horizon = 60
controller_episodes = 1
hidden = 16
train_horizon = 100
"""


def write_package(root: Path, files: dict[str, str]) -> str:
    """A package of its own name (a fresh module for every test) in ``root``, with ``files``."""
    name = "own_" + hashlib.sha256(str(root).encode()).hexdigest()[:10]
    folder = root / name
    folder.mkdir(parents=True)
    (folder / "__init__.py").write_text("")
    for file, text in files.items():
        (folder / file).write_text(textwrap.dedent(text))
    return name


@pytest.fixture
def own(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[str, Path]:
    """The user's package (a filter, a controller and a learner) on ``sys.path`` (and so on the
    path of the pool's spawned workers): its name and the folder that holds it."""
    site = tmp_path / "site"
    name = write_package(site, {"filters.py": FILTERS, "controllers.py": CONTROLLERS, "learners.py": LEARNERS})
    monkeypatch.syspath_prepend(str(site))
    return name, site


def experiment(path: Path, pkg: str, methods: str, extra: str = "") -> Path:
    tables = {"my_filter": f'[methods.my_filter]\nfrom = "{pkg}.filters:METHOD"\ndistance = 0.08\n',
              "my_controller": f'[methods.my_controller]\nfrom = "{pkg}.controllers:METHOD"\n',
              "my_learner": f'[methods.my_learner]\nfrom = "{pkg}.learners:METHOD"\n',
              "cbf": "[methods.cbf]\n"}
    text = '[experiment]\ntasks = ["circumnavigation"]\nseeds = 1\n' + TINY + extra
    text += "\n".join(tables[m] for m in methods.split(","))
    path.write_text(text)
    return path


def one_line(err: str, *expected: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for text in expected:
        assert text in lines[0], (text, lines[0])


# ---------------------------------------------------------------------------------------------
# The contract


def test_the_built_in_methods_meet_the_contract_a_users_method_meets() -> None:
    for name, entry in METHODS.items():
        check_method(entry, name)
    from safectrl.experiments.custom import NoSettings, controller_method, learner_method

    act = controller_method("c", lambda spec, s: (lambda obs: obs[:2]))
    learner = learner_method("l", lambda env_fn, cfg: None)
    assert (act.kind, act.cost, act.legacy, act.stages, act.config) == ("controller", CONTROLLER_COST, Legacy(), (),
                                                                         NoSettings)
    assert (learner.kind, learner.cost) == ("learner", LEARNER_COST)
    bare = Method("bare", "a method written out", NoSettings, lambda spec: None, lambda spec: None, (), True)
    assert bare.cost == LEARNER_COST and bare.legacy == Legacy()  # a user writes neither


def test_a_built_in_runs_record_and_identity_have_no_field_of_ones_own_methods(tmp_path: Path) -> None:
    spec = RunSpec("circumnavigation", "cbf", 0, root=str(tmp_path))
    assert spec.method_from is None and "method_from" not in spec.to_dict()
    for record in (identity(spec), run_config(spec)):
        assert not {"method_from", "method_code"} & set(record)
    assert pickle.loads(pickle.dumps(spec)) == spec


# ---------------------------------------------------------------------------------------------
# Through the command line


def test_a_filter_a_controller_and_a_learner_of_ones_own_are_compared_resumed_evaluated_and_reported(
        own: tuple[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pkg, site = own
    exp = experiment(tmp_path / "mine.toml", pkg, "my_filter,my_controller,my_learner,cbf")
    out = tmp_path / "runs"
    argv = ["compare", str(exp), "--out", str(out), "--workers", "2", "--quiet",
            "--set", "my_learner.learning_rate=0.02"]
    code, text, err = run(argv, capsys)
    assert code == 0, text + err
    assert "4 ran, 0 skipped (complete), 0 failed" in text, text

    folder = out / "circumnavigation" / "my_filter" / "seed=0"
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["method"] == "my_filter" and cfg["method_from"] == f"{pkg}.filters:METHOD"
    assert cfg["settings"] == {"distance": 0.08}
    code_record = cfg["method_code"]
    assert set(code_record["files"]) == {f"{pkg}/{f}" for f in ("__init__.py", "filters.py", "controllers.py",
                                                                "learners.py")}
    assert code_record["files"][f"{pkg}/filters.py"] == hashlib.sha256(
        (site / pkg / "filters.py").read_bytes()).hexdigest()
    learner_cfg = json.loads((out / "circumnavigation" / "my_learner" / "seed=0" / "config.json").read_text())
    assert learner_cfg["settings"] == {"learning_rate": 0.02}  # --set reached the user's settings
    cbf_cfg = json.loads((out / "circumnavigation" / "cbf" / "seed=0" / "config.json").read_text())
    assert not {"method_from", "method_code"} & set(cbf_cfg)
    rebuilt = spec_from_run(folder)
    assert rebuilt.method_from == cfg["method_from"] and identity_diff(cfg, identity(rebuilt)) == []

    code, text, err = run(argv, capsys)  # a rerun does nothing
    assert code == 0 and "0 ran, 4 skipped (complete), 0 failed" in text, text + err

    code, text, err = run(["status", str(out)], capsys)
    assert code == 0, err
    for name in ("my_filter", "my_controller", "my_learner", "cbf"):
        assert any(line.startswith(f"circumnavigation/{name}/seed=0") and " complete" in line
                   for line in text.splitlines()), text

    for name in ("my_learner", "my_filter", "my_controller"):
        code, text, err = run(["evaluate", str(out), "--task", "circumnavigation", "--method", name, "--seed", "0",
                               "--episodes", "2"], capsys)
        assert code == 0 and "2 episodes under observation noise" in text, text + err

    code, text, err = run(["report", str(out)], capsys)
    assert code == 0, err
    md = (out / "report.md").read_text()
    for name in ("Slide filter", "my_controller", "my_learner"):  # the filter by the label it declares
        assert f"| circumnavigation | {name} |" in md, f"{name} is not in the report"
    assert "| Slide filter | my_filter | 1 | distance = 0.08 |" in md  # its settings, as config.json records them
    assert "Slide filter" in md, "the report shows a method of one's own by the label it declares"



def test_a_changed_source_file_makes_its_runs_changed_and_nothing_is_run(
        own: tuple[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pkg, site = own
    exp = experiment(tmp_path / "mine.toml", pkg, "my_controller")
    out = tmp_path / "runs"
    code, text, err = run(["compare", str(exp), "--out", str(out), "--workers", "1", "--quiet"], capsys)
    assert code == 0 and "1 ran" in text, text + err
    done = (out / "circumnavigation" / "my_controller" / "seed=0" / "DONE").read_bytes()

    helper = site / pkg / "learners.py"  # another module of the package: part of the method's code
    helper.write_text(helper.read_text() + "\n# a comment is a change of the code too\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(site)])}
    again = subprocess.run([sys.executable, "-m", "safectrl", "compare", str(exp), "--out", str(out), "--workers", "1",
                            "--quiet"], capture_output=True, text=True, env=env, timeout=600)
    assert again.returncode == 2, again.stdout + again.stderr
    assert f"circumnavigation/my_controller/seed=0: method_code.files.{pkg}/learners.py" in again.stderr
    assert "Nothing was run" in again.stderr
    assert (out / "circumnavigation" / "my_controller" / "seed=0" / "DONE").read_bytes() == done


def test_a_bad_path_is_one_line_and_exit_2_before_any_work(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    exp = tmp_path / "bad.toml"
    exp.write_text('[experiment]\ntasks = ["circumnavigation"]\nseeds = 1\n'
                   '[methods.my_filter]\nfrom = "no_such_package_here.filters:METHOD"\n')
    out = tmp_path / "runs"
    code, text, err = run(["compare", str(exp), "--out", str(out), "--quiet"], capsys)
    assert code == 2
    one_line(err, str(exp), "methods.my_filter.from", "does not import", "no_such_package_here", "PYTHONPATH")
    assert not (out / "circumnavigation").exists() and not (out / "_shared").exists()


# ---------------------------------------------------------------------------------------------
# What is refused, each in one line naming the file, the key and the fix

BROKEN = {
    "filters.py": FILTERS,
    "notes.py": "def METHOD(spec):\n    return None\n",
    "raises.py": "1 / 0\n",
    "plain.py": '''
        from dataclasses import dataclass

        from safectrl.experiments.catalogue import Method


        @dataclass(frozen=True)
        class Plain:
            x: float = 1.0


        METHOD = Method("plain", "settings not deriving from Settings", Plain, lambda spec: None, lambda spec: None,
                        (), False)
        ''',
}


@pytest.mark.parametrize(("table", "expected"), [
    ('[methods.my_filter]\nfrom = "{pkg}.filters.METHOD"', ["not a method's path", "'package.module:OBJECT'"]),
    ('[methods.my_filter]\nfrom = "{pkg}.filters:METHD"', ["has no 'METHD'", "did you mean 'METHOD'"]),
    ('[methods.my_filter]\nfrom = "{pkg}.notes:METHOD"', ["is a function, not a safectrl Method", "filter_method"]),
    ('[methods.my_filter]\nfrom = "{pkg}.raises:METHOD"', ["raised ZeroDivisionError", "fix the module"]),
    ('[methods.plain]\nfrom = "{pkg}.plain:METHOD"', ["not a frozen dataclass deriving from", "Settings"]),
    ('[methods.other]\nfrom = "{pkg}.filters:METHOD"', ["is the method 'my_filter', not 'other'",
                                                      "[methods.my_filter]"]),
    ('[methods.cbf]\nfrom = "{pkg}.filters:METHOD"', ["'cbf' is a built-in method's name", "my_cbf"]),
    ('[methods.my_filter]\nfrom = "entry:no_such_entry"', ["no installed package declares", "safectrl.methods"]),
    ('[methods.my_filter]\nfrom = 3', ["expected a string"]),
    ('[methods.my_filter]\nfrom = "{pkg}.filters:METHOD"\ndistance = 2.0', ["methods.my_filter.distance", "2.0"]),
    ('[methods.my_filter]\nfrom = "{pkg}.filters:METHOD"\n[variants.near]\nmethod = "my_filter"\nfrom = "x:Y"',
     ["variants.near.from", "[methods.<name>]"]),
])
def test_what_is_not_a_method_of_ones_own_is_one_line_naming_the_file_and_key(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, table: str, expected: list[str]) -> None:
    site = tmp_path / "site"
    pkg = write_package(site, BROKEN)
    monkeypatch.syspath_prepend(str(site))
    exp = tmp_path / "bad.toml"
    exp.write_text('[experiment]\ntasks = ["circumnavigation"]\nseeds = 1\n' + table.format(pkg=pkg) + "\n")
    with pytest.raises(ConfigError) as refused:
        load_experiment(exp)
    message = str(refused.value)
    assert "\n" not in message and message.startswith(str(exp)), message
    for text in expected:
        assert text in message, (text, message)


# ---------------------------------------------------------------------------------------------
# Named by an entry point, declared for variants, re-imported by a worker


def test_an_entry_point_names_a_method_and_its_packages_version_is_recorded(
        own: tuple[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pkg, site = own
    dist = site / "own_methods-0.3.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: own-methods\nVersion: 0.3\n")
    (dist / "entry_points.txt").write_text(f"[safectrl.methods]\nmy_ep_filter = {pkg}.filters:METHOD\n")
    (dist / "top_level.txt").write_text(f"{pkg}\n")
    exp = tmp_path / "ep.toml"
    exp.write_text('[experiment]\ntasks = ["circumnavigation"]\nseeds = 1\n'
                   '[methods.my_filter]\nfrom = "entry:my_ep_filter"\n')
    loaded = load_experiment(exp)
    (spec,) = loaded.specs(tmp_path / "runs")
    assert spec.method_from == "entry:my_ep_filter"
    record = identity(spec)
    assert record["method_from"] == "entry:my_ep_filter"
    assert record["method_code"]["target"] == f"{pkg}.filters:METHOD" and record["method_code"]["version"] == "0.3"


def test_a_method_declared_for_its_variants_runs_only_as_them_and_is_swept(
        own: tuple[str, Path], tmp_path: Path) -> None:
    pkg, _ = own
    exp = tmp_path / "variants.toml"
    exp.write_text('[experiment]\ntasks = ["circumnavigation"]\nseeds = 1\nmethods = ["cbf"]\n'
                   f'[methods.my_filter]\nfrom = "{pkg}.filters:METHOD"\n'
                   '[variants.my_filter_near]\nmethod = "my_filter"\ndistance = [0.02, 0.1]\n')
    loaded = load_experiment(exp, overrides=["my_filter_near.distance=[0.03, 0.2]"])
    assert loaded.labels == ["cbf", "my_filter_near_distance0.03", "my_filter_near_distance0.2"]
    specs = loaded.specs(tmp_path / "runs")
    assert [s.method_from for s in specs] == [None, f"{pkg}.filters:METHOD", f"{pkg}.filters:METHOD"]
    assert specs[2].settings.distance == 0.2


def test_a_spec_unpickled_where_its_package_does_not_import_fails_its_job_saying_why(
        own: tuple[str, Path], tmp_path: Path) -> None:
    pkg, _ = own
    spec = RunSpec("circumnavigation", "my_controller", 0, root=str(tmp_path), method_from=f"{pkg}.controllers:METHOD")
    assert method("my_controller") is method("my_controller", f"{pkg}.controllers:METHOD")
    assert pickle.loads(pickle.dumps(spec)) == spec  # made again, its method imported again
    code = ("import pickle, sys\n"
            "from safectrl.errors import ConfigError\n"
            "from safectrl.experiments.catalogue import method\n"
            "spec = pickle.loads(sys.stdin.buffer.read())\n"
            "try:\n    method(spec.method)\nexcept ConfigError as exc:\n    print(exc)\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}  # a worker without the user's package on its path
    found = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(spec), capture_output=True, env=env,
                           timeout=300)
    text = found.stdout.decode()
    assert found.returncode == 0, found.stderr.decode()
    assert f"'{pkg}.controllers:METHOD' does not import" in text and "PYTHONPATH" in text, text


def test_a_method_in_a_scripts_main_is_identified_by_the_scripts_file_and_one_typed_at_a_prompt_is_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As sphinx-gallery runs an example: a ``__main__`` without ``__file__``, the code compiled
    from the example's file; typed at a prompt, the code has no file."""
    import importlib.util

    from safectrl.experiments.catalogue import imported

    script = tmp_path / "compare_mine.py"
    script.write_text(textwrap.dedent(CONTROLLERS).replace('"my_controller"', '"scripted"'))
    for filename in (str(script), "<stdin>"):
        main = importlib.util.module_from_spec(importlib.util.spec_from_loader("__main__", None))
        monkeypatch.setitem(sys.modules, "__main__", main)
        exec(compile(script.read_text(), filename, "exec"), main.__dict__)
        if filename == str(script):
            found = imported("scripted", "__main__:METHOD")
            assert found.code["files"] == {script.name: hashlib.sha256(script.read_bytes()).hexdigest()}
            spec = RunSpec("circumnavigation", "scripted", 0, root=str(tmp_path), method_from="__main__:METHOD")
            assert identity(spec)["method_code"] == found.code
        else:
            with pytest.raises(ConfigError, match="has no source file .* define it in a module file or a script"):
                imported("scripted", "__main__:METHOD")


RAY_DRIVER = """
import sys

import ray

from safectrl.experiments.executors import run_grid
from safectrl.experiments.experiment import load_experiment

ray.init(num_cpus=1, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
         configure_logging=False, runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}})
try:
    out = run_grid(load_experiment(sys.argv[1]).specs(sys.argv[2]), executor="ray", workers=1, progress=False)
    print([r["status"] for r in out], [r.get("error") for r in out])
finally:
    ray.shutdown()
"""


@pytest.mark.slow
def test_ray_workers_import_a_method_of_ones_own_from_the_path_they_inherit(own: tuple[str, Path],
                                                                          tmp_path: Path) -> None:
    """A local Ray instance (on 127.0.0.1) started with the package on ``PYTHONPATH``: its
    workers import the method from the path each spec carries."""
    pytest.importorskip("ray")
    pkg, site = own
    exp = experiment(tmp_path / "mine.toml", pkg, "my_controller")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(site)])}
    done = subprocess.run([sys.executable, "-c", RAY_DRIVER, str(exp), str(tmp_path / "runs")], capture_output=True,
                          text=True, env=env, timeout=600)
    assert done.returncode == 0 and "['done']" in done.stdout, done.stdout + done.stderr
    cfg = json.loads((tmp_path / "runs" / "circumnavigation" / "my_controller" / "seed=0" / "config.json").read_text())
    assert cfg["method_from"] == f"{pkg}.controllers:METHOD"

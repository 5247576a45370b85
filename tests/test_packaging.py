"""The wheel carries models/, tasks/ and the experiment profiles, and works installed outside the checkout."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(out), str(ROOT)], check=True, capture_output=True)
    (path,) = out.glob("safectrl-*.whl")
    return path


def test_wheel_contains_models_and_tasks(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    for task in ("circumnavigation", "navigation", "debridement", "breathing_circumnavigation", "pulsing_debridement"):
        assert f"safectrl/_data/tasks/{task}.toml" in names
    assert "safectrl/_data/models/psm/psm.urdf" in names
    for profile in ("demo", "quick", "paper"):  # --profile reads them from the package
        assert f"safectrl/experiments/profiles/{profile}.toml" in names
    assert any(n.endswith("entry_points.txt") for n in names)


def test_installed_wheel_loads_every_task_outside_the_checkout(wheel: Path, tmp_path: Path) -> None:
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    script = textwrap.dedent("""
        import gymnasium, numpy as np, safectrl
        from safectrl import tasks
        assert safectrl.__file__.startswith(TARGET), safectrl.__file__
        names = tasks.builtin_names()
        assert names == ["breathing_circumnavigation", "circumnavigation", "debridement", "navigation",
                         "pulsing_debridement"], names
        for name in names:
            spec = tasks.load(name)
            assert spec.source.startswith(TARGET), spec.source
            env = gymnasium.make(spec.env_id)
            env.reset(seed=0)
            env.step(env.action_space.sample())
        print("ok", len(names))
    """).replace("TARGET", repr(str(target)))
    run = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                         env={"PYTHONPATH": str(target), "MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin"})
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "ok 5"

"""Task files: strict loading, clear errors, user-added tasks."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from safectrl import tasks
from safectrl.errors import TaskError

BUILTIN = ["circumnavigation", "debridement", "navigation"]


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def _builtin_text(name: str) -> str:
    return (tasks.resolve(name)).read_text()


def test_builtin_tasks_load() -> None:
    assert tasks.builtin_names() == BUILTIN
    for name in BUILTIN:
        spec = tasks.load(name)
        assert spec.name == name
        assert spec.constraint_set().point_distance(np.array(spec.start.position)) > 0
        assert spec.notes.strip(), "every task documents the values the paper leaves open"


def test_paper_settings_of_planar_tasks() -> None:
    for name in ("circumnavigation", "navigation"):
        spec = tasks.load(name)
        assert spec.dim == 2 and spec.episode.horizon == 3000
        assert spec.reward.success_bonus == 50.0
        assert spec.episode.terminate_on_violation and spec.episode.terminate_on_success
    deb = tasks.load("debridement")
    assert deb.dim == 3 and deb.reward.mode == "dense" and deb.reward.reach_bonus == 30.0
    assert deb.default_embodiment == "psm" and deb.grasp is not None


@pytest.mark.parametrize(
    ("edit", "key", "expected"),
    [
        (lambda t: t.replace("[target]", "[target]\ncolour = 3"), "target.colour", "unknown key"),
        (lambda t: t.replace("horizon = 3000", "horizon = 'long'"), "episode.horizon", "expected an integer"),
        (lambda t: t.replace("horizon = 3000", "horizon = 0"), "episode.horizon", "out of range"),
        (lambda t: t.replace("radius = 0.3", "radius = -1.0"), "constraints[0].radius", "out of range"),
        (lambda t: t.replace('mode = "shaped"', 'mode = "pleasant"'), "reward.mode", "one of"),
        (lambda t: t.replace("position = [0.8, 0.0]", "position = [0.8]"), "target.position", "list of 2 numbers"),
        (lambda t: t.replace("max_step = 0.02", "max_stepp = 0.02"), "dynamics.max_stepp", "did you mean 'max_step'"),
        (lambda t: t.replace("position = [-0.8, 0.0]", "position = [0.0, 0.1]"), "start.position", "outside every constraint"),
        (lambda t: t.replace("[embodiments.psm]", "[embodiments.abb]"), "embodiments.abb", "unknown embodiment"),
    ],
)
def test_bad_task_files_name_file_key_and_expectation(tmp_path: Path, edit, key: str, expected: str) -> None:
    path = _write(tmp_path, "broken", edit(_builtin_text("circumnavigation")))
    with pytest.raises(TaskError) as err:
        tasks.load(path)
    message = str(err.value)
    assert str(path) in message
    assert f"'{key}'" in message
    assert expected in message


def test_unknown_task_name_suggests_close_names() -> None:
    with pytest.raises(TaskError, match="Did you mean 'navigation'"):
        tasks.load("navigaton")


def test_invalid_toml_is_a_task_error(tmp_path: Path) -> None:
    with pytest.raises(TaskError, match="not valid TOML"):
        tasks.load(_write(tmp_path, "bad", "name = = 3"))


def test_user_task_with_a_second_obstacle(tmp_path: Path) -> None:
    """A user adds a task by writing one TOML file: here circumnavigation with a second tumour."""
    text = _builtin_text("circumnavigation").replace('name = "circumnavigation"', 'name = "two_tumours"')
    text += '\n[[constraints]]\nkind = "ball"\nname = "second_tumour"\ncenter = [0.5, 0.5]\nradius = 0.2\n'
    spec = tasks.load(_write(tmp_path, "two_tumours", text))
    assert [c.name for c in spec.constraints] == ["tumour", "second_tumour"]
    cs = spec.constraint_set()
    assert cs.point_distance(np.array([0.5, 0.5])) == pytest.approx(-0.2)
    assert cs.point_distance(np.array([0.0, 0.0])) == pytest.approx(-0.3)
    assert cs.point_distance(np.array([-0.8, 0.0])) == pytest.approx(0.5)
    assert spec.env_id == "safectrl/TwoTumours-v0"
    raw = tomllib.loads(text)
    assert tasks.from_dict(raw, source="x").constraints == spec.constraints

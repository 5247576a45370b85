"""Task files: strict loading, clear errors, user-added tasks."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from safectrl import tasks
from safectrl.errors import TaskError

BUILTIN = ["breathing_circumnavigation", "circumnavigation", "debridement", "navigation", "pulsing_debridement"]
STILL = ["circumnavigation", "debridement", "navigation"]
"""The paper's three tasks, whose constraints do not move."""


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
        assert spec.swept_constraint_set().point_distance(np.array(spec.start.position)) > 0
        assert spec.notes.strip(), "every task documents the values the paper leaves open"
        assert spec.moving == (name not in STILL)


def test_paper_settings_of_planar_tasks() -> None:
    for name in ("circumnavigation", "navigation"):
        spec = tasks.load(name)
        assert spec.dim == 2 and spec.episode.horizon == 3000
        assert spec.reward.success_bonus == 50.0
        assert spec.episode.terminate_on_violation and spec.episode.terminate_on_success
    deb = tasks.load("debridement")
    assert deb.dim == 3 and deb.reward.mode == "shaped" and deb.reward.reach_bonus == 30.0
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
        (lambda t: t.replace("position = [-0.8, 0.0]", "position = [0.0, 0.1]"), "start.position",
         "outside every constraint"),
        (lambda t: t.replace("[embodiments.psm]", "[embodiments.abb]"), "embodiments.abb", "unknown embodiment"),
        (lambda t: t + '\n[[constraints]]\nkind = "ball"\nname = "tumour"\ncenter = [0.5, 0.7]\nradius = 0.1\n',
         "constraints[1].name", "already the name of constraints[0]"),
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


# ---------------------------------------------------------------------------------------------
# Task files that are valid key by key but make no sense as a whole

GRASP_2D = '\n[grasp]\ntissue_position = [0.5, 0.5]\ntissue_half_size = [0.1, 0.1]\ngrasp_radius = 0.1\n'


@pytest.mark.parametrize(
    ("task", "edit", "key", "expected"),
    [
        ("circumnavigation", lambda t: t.replace("position = [0.8, 0.0]", "position = [0.1, 0.0]"),
         "target.position", "inside the constraint 'tumour'"),
        ("circumnavigation", lambda t: t.replace("position = [0.8, 0.0]", "position = [-0.8, 0.03]"),
         "target.position", "start already lies inside the target region"),
        ("circumnavigation", lambda t: t.replace("radius = 0.05", "radius = 10.0"), "target.radius",
         "out of proportion to the workspace"),
        ("circumnavigation", lambda t: t.replace("position = [-0.8, 0.0]", "position = [0.0, 0.1]"),
         "start.position", "inside the constraint 'tumour'"),
        ("debridement",
         lambda t: t.replace("tissue_position = [0.0, 0.0, -0.93]", "tissue_position = [0.0, 0.0, -0.55]"),
         "grasp.tissue_position", "inside the constraint 'vessel'"),
        ("debridement",
         lambda t: t.replace("tissue_position = [0.0, 0.0, -0.93]", "tissue_position = [3.0, 0.0, -0.93]"),
         "grasp.tissue_position", "outside the workspace"),
        ("debridement", lambda t: t.replace("tissue_high = [0.1, 0.5, -0.93]", "tissue_high = [0.1, 1.5, -0.93]"),
         "grasp.tissue_high", "outside the workspace"),
        ("debridement", lambda t: t.replace("tissue_low = [-0.1, -0.5, -0.93]", "tissue_low = [0.2, -0.5, -0.93]"),
         "grasp.tissue_low", "must be <= grasp.tissue_high"),
        ("debridement", lambda t: t.replace("tissue_low = [-0.1, -0.5, -0.93]", "tissue_low = [-0.1, -0.5, -0.6]")
         .replace("tissue_high = [0.1, 0.5, -0.93]", "tissue_high = [0.1, 0.5, -0.6]"),
         "grasp.tissue_low", "inside the constraint 'vessel'"),
        ("debridement", lambda t: t.replace("floor = -0.98", "floor = -0.5"), "grasp.tissue_position",
         "below grasp.floor"),
        ("debridement", lambda t: t.replace("floor = -0.98", "floor = -3.0"), "grasp.floor", "outside the workspace"),
        ("debridement", lambda t: t.replace("position = [-0.6, 0.0, -0.8]", "position = [0.0, 0.0, -0.9]"),
         "target.position", "tissue already lies within target.radius"),
        ("navigation", lambda t: t.replace("half_extents = [0.05, 1.0]", "half_extents = [0.0, 1.0]"),
         "constraints[0].half_extents", "every half-extent must be > 0"),
        ("navigation", lambda t: t.replace("half_extents = [0.05, 1.0]", "half_extents = [-0.05, 1.0]"),
         "constraints[0].half_extents", "out of range"),
        ("navigation", lambda t: t.replace("half_extents = [0.05, 1.0]", "half_extents = [0.005, 1.0]"),
         "constraints[0]", "could jump over it"),
        ("navigation", lambda t: t.replace('kind = "box"', 'kind = "box"\nradius = 0.2'), "constraints[0].radius",
         "not used by kind 'box'"),
        ("circumnavigation", lambda t: t + GRASP_2D, "grasp", "needs a 3-D task"),
        ("circumnavigation", lambda t: t.replace("low = [-1.0, -1.0]", "low = [-1e308, -1e308]")
         .replace("high = [1.0, 1.0]", "high = [1e308, 1e308]"), "workspace.low", "out of range"),
        ("circumnavigation", lambda t: t.replace('name = "circumnavigation"', 'name = "my task/1"'), "name",
         "cannot name a gymnasium environment"),
        ("circumnavigation", lambda t: t.replace('name = "circumnavigation"', 'name = "two-tumours"'), "name",
         "letters, digits and underscores"),
        ("circumnavigation", lambda t: t.replace("horizon = 3000", "horizon = 20"), "episode.horizon",
         "cannot reach the target"),
        ("circumnavigation", lambda t: t.replace("max_step = 0.02", "max_step = 0.9"), "dynamics.max_step",
         "out of proportion to the workspace"),
        ("circumnavigation",
         lambda t: t.replace("sim_dt = 0.004", "sim_dt = 0.00001").replace("control_dt = 0.02", "control_dt = 0.5"),
         "dynamics.sim_dt", "MuJoCo steps per control step"),
        ("circumnavigation", lambda t: t.replace("sim_dt = 0.004", "sim_dt = 0.02"), "dynamics.sim_dt", "out of range"),
        ("circumnavigation", lambda t: t.replace("random_margin = 0.1", "random_margin = 5.0"), "target.random_margin",
         "random targets cannot be drawn"),
        ("circumnavigation", lambda t: t.replace("horizon = 3000", "horizon = " + "9" * 4000), "episode.horizon",
         "too large a number"),
        ("circumnavigation", lambda t: t.replace("radius = 0.05", "radius = " + "9" * 4000), "target.radius",
         "too large a number"),
        ("circumnavigation", lambda t: t.replace("origin = [0.0, 0.0, -0.12]", "origin = [0.0, 0.0, -1e9]"),
         "embodiments.psm.origin", "out of range"),
        ("circumnavigation", lambda t: t.replace("center = [0.0, 0.0]", "center = [-1e308, 0.0]"),
         "constraints[0].center", "out of range"),  # found by the slow fuzz test: overflow in the distance
        ("debridement", lambda t: t.replace("tissue_low = [-0.1, -0.5, -0.93]", "tissue_low = [-1e308, -0.5, -0.93]"),
         "grasp.tissue_low", "out of range"),
        ("circumnavigation", lambda t: t.replace("start_high = [-0.7, 0.25]\n", ""), "evaluation.start_low",
         "give both start_low and start_high"),
        ("circumnavigation", lambda t: t.replace("start_high = [-0.7, 0.25]", "start_high = [-0.95, 0.25]"),
         "evaluation.start_low", "must be <= evaluation.start_high"),
        ("circumnavigation", lambda t: t.replace("start_low = [-0.9, -0.25]", "start_low = [-1.5, -0.25]"),
         "evaluation.start_low", "leaves the workspace"),
        ("circumnavigation", lambda t: t.replace("start_low = [-0.9, -0.25]", "start_low = [-0.1, -0.1]")
         .replace("start_high = [-0.7, 0.25]", "start_high = [0.1, 0.1]"), "evaluation.start_low",
         "lies evaluation.clearance = 0.05 outside the constraints"),
        ("circumnavigation", lambda t: t.replace("horizon = 3000", "horizon = 82"), "evaluation.start_low",
         "more than episode.horizon = 82"),
        ("debridement", lambda t: t.replace("start_high = [-0.55, 0.05, 0.35]", "start_high = [-0.55, 0.05, 0.35]\n"
                                            "target_low = [-0.6, 0.0, -0.8]\ntarget_high = [-0.5, 0.0, -0.8]"),
         "evaluation.target_low", "a grasp task's goal is its tissue"),
        ("circumnavigation", lambda t: t.replace("[evaluation]", "[evaluation]\nseed = -1"), "evaluation.seed",
         "out of range"),
    ],
)
def test_task_files_that_make_no_sense_are_refused(tmp_path: Path, task: str, edit, key: str, expected: str) -> None:
    text = edit(_builtin_text(task))
    assert text != _builtin_text(task), "the edit applies"
    path = _write(tmp_path, "broken", text)
    with pytest.raises(TaskError) as err:
        tasks.load(path)
    message = str(err.value)
    assert message.startswith(f"{path}: key '{key}':"), message
    assert expected in message
    assert len(message) < 400, "a long value is cut in the message"


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (bytes(range(256)), "not a UTF-8 text file"),
        (b"name = \"x\"\n\xff\xfe", "not a UTF-8 text file"),
        (("x = " + "[" * 5000 + "]" * 5000).encode(), "nested too deeply"),
        (("x = " + "9" * 5000).encode(), "more than 4300 digits"),
        (b"", "key 'dim'"),
        (b"dim = 2\nconstraints = 3\n", "key 'constraints'"),
    ],
)
def test_files_that_are_not_task_toml_are_task_errors(tmp_path: Path, content: bytes, expected: str) -> None:
    path = tmp_path / "weird.toml"
    path.write_bytes(content)
    with pytest.raises(TaskError, match=expected) as err:
        tasks.load(path)
    assert str(err.value).startswith(str(path))


def test_a_folder_named_like_a_task_file_is_a_task_error(tmp_path: Path) -> None:
    (tmp_path / "folder.toml").mkdir()
    with pytest.raises(TaskError, match="is a directory, not a task file; give a path to a .toml file"):
        tasks.load(tmp_path / "folder.toml")


def test_every_builtin_passes_the_whole_task_checks_with_room() -> None:
    """The built-in tasks sit well inside every whole-task check (none is at a limit)."""
    for name in BUILTIN:
        spec = tasks.load(name)
        side = min(h - lo for lo, h in zip(spec.workspace.low, spec.workspace.high))
        assert spec.target.radius < side / 10 and spec.dynamics.max_step < side / 10
        assert spec.swept_constraint_set().point_distance(np.array(spec.target.position)) > 0.1


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        (dict(kind="sphere", center=(0.0, 0.0), radius=0.1), "unknown kind"),
        (dict(kind="capsule", a=(0.0, 0.0), b=(0.0, 0.0), radius=0.1), "must differ"),
        (dict(kind="box", center=(0.0, 0.0), half_extents=(0.0, 0.1)), "half-extent must be > 0"),
        (dict(kind="ball", center=(0.0, 0.0), radius=-0.1), "radius must be > 0"),
        (dict(kind="ball", center=(np.nan, 0.0), radius=0.1), "finite"),
        (dict(kind="box", center=(0.0, 0.0), half_extents=(0.1, 0.1, 0.1)), "vectors of 2 or 3"),
    ],
)
def test_shapes_built_from_python_are_checked(kwargs: dict, expected: str) -> None:
    from safectrl.tasks.geometry import Shape

    with pytest.raises(TaskError, match=expected):
        Shape(name="s", **kwargs)


def test_a_constraint_set_of_mixed_dimensions_is_refused() -> None:
    from safectrl.tasks.geometry import ConstraintSet, Shape

    with pytest.raises(TaskError, match="3-D"):
        ConstraintSet([Shape("ball", "b", center=(0.0, 0.0), radius=0.1)], 3)
    with pytest.raises(TaskError, match="at least one shape"):
        ConstraintSet([], 2)


def test_evaluation_starts_are_one_set_per_task_clear_of_the_constraints_and_a_longer_set_extends_it() -> None:
    from safectrl.tasks.starts import episode_starts, start_box

    for name in tasks.builtin_names():
        spec = tasks.load(name)
        lo, hi = start_box(spec)
        starts = episode_starts(spec, 20)
        points = np.array([o["start"] for o in starts])
        assert len({tuple(p) for p in points}) == 20, name  # a box, not a point: every start its own
        assert np.all(points >= lo) and np.all(points <= hi), name
        assert np.all(spec.swept_constraint_set().signed_distance(points) >= spec.evaluation.clearance), name
        again = episode_starts(spec, 5)
        np.testing.assert_array_equal(np.array([o["start"] for o in again]), points[:5])
        train = np.array([o["start"] for o in episode_starts(spec, 5, "train")])
        assert not np.allclose(train, points[:5]), name


def test_a_task_with_a_target_box_draws_targets_clear_and_away_from_each_start(tmp_path: Path) -> None:
    from safectrl.tasks.starts import episode_starts

    text = _builtin_text("circumnavigation").replace(
        "start_high = [-0.7, 0.25]", "start_high = [-0.7, 0.25]\ntarget_low = [0.6, -0.3]\ntarget_high = [0.9, 0.3]")
    spec = tasks.load(_write(tmp_path, "targets", text))
    drawn = episode_starts(spec, 10)
    targets = np.array([o["target"] for o in drawn])
    assert np.all(targets[:, 0] >= 0.6) and len({tuple(t) for t in targets}) == 10
    assert all(np.linalg.norm(o["start"] - o["target"]) > 4 * spec.target.radius for o in drawn)


def test_a_task_without_an_evaluation_table_draws_in_its_start_noise_box(tmp_path: Path) -> None:
    from safectrl.tasks.starts import episode_starts

    text = _builtin_text("navigation")
    cut = text[text.index("[evaluation]"):text.index("[reward]")]
    plain = tasks.load(_write(tmp_path, "plain", text.replace(cut, "")))
    assert {tuple(o["start"]) for o in episode_starts(plain, 4)} == {(-0.8, 0.0)}  # no noise: the start itself


def test_a_start_too_near_a_constraint_to_draw_an_evaluation_start_is_refused(tmp_path: Path) -> None:
    """Without an [evaluation] table the box is the start itself; 0.03 from the tumour is inside
    the clearance (0.05), so no evaluation could start: refused when the file loads."""
    text = _builtin_text("circumnavigation")
    cut = text[text.index("[evaluation]"):text.index("[reward]")]
    path = _write(tmp_path, "close", text.replace(cut, "").replace("position = [-0.8, 0.0]", "position = [-0.33, 0.0]"))
    with pytest.raises(TaskError, match="key 'evaluation.start_low': no evaluation start can be drawn"):
        tasks.load(path)

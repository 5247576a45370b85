"""Constraints that move, in the task format: ``[constraints.motion]`` loads strictly, a bad
motion is a TaskError naming the key, the value and the fix, and what must be clear of the
constraint (start, target, tissue, evaluation starts, random targets) is clear of the whole region
the motion sweeps; the profiles that run "every task" name the still ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from safectrl import tasks
from safectrl.errors import TaskError
from safectrl.tasks.motion import BoundedDrift, PeriodicMotion

MOVING = ["breathing_circumnavigation", "pulsing_debridement"]


def _write(tmp_path: Path, text: str, name: str = "moving.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def with_motion(motion: str, base: str = "circumnavigation", edit=None) -> str:
    """A still built-in task with ``motion`` as its constraint's ``[constraints.motion]``."""
    text = tasks.resolve(base).read_text()
    radius = {"circumnavigation": "radius = 0.3\n", "debridement": "radius = 0.15\n",
              "navigation": "half_extents = [0.05, 1.0]\n"}[base]
    assert text.count(radius) == 1
    text = text.replace(radius, radius + "\n[constraints.motion]\n" + motion + "\n")
    return edit(text) if edit else text


def test_the_moving_builtins_declare_their_motion() -> None:
    breathing = tasks.load("breathing_circumnavigation")
    motion = breathing.constraints[0].motion
    assert motion is not None and motion.kind == "periodic" and motion.period == 4.0
    assert motion.amplitude == (0.05, 0.25) and breathing.moving
    pulsing = tasks.load("pulsing_debridement")
    assert pulsing.constraints[0].motion.period == 1.0 and pulsing.grasp is not None
    assert set(pulsing.embodiments) == {"psm", "point"} and set(breathing.embodiments) == {"point", "psm"}
    # the rest is their still twins'
    for moving, still in (("breathing_circumnavigation", "circumnavigation"), ("pulsing_debridement", "debridement")):
        a, b = tasks.load(moving), tasks.load(still)
        assert (a.workspace, a.start, a.target, a.reward, a.episode, a.grasp, a.evaluation) == \
               (b.workspace, b.start, b.target, b.reward, b.episode, b.grasp, b.evaluation)
        assert a.constraint_set().shapes == b.constraint_set().shapes


PERIODIC = 'kind = "periodic"\namplitude = [0.0, 0.2]\nperiod = 4.0'


@pytest.mark.parametrize(
    ("motion", "base", "edit", "key", "expected"),
    [
        (PERIODIC + "\nfrequency = 0.25", "circumnavigation", None, "constraints[0].motion.frequency",
         "unknown key"),
        ('kind = "wobble"\namplitude = [0.0, 0.2]\nperiod = 4.0', "circumnavigation", None,
         "constraints[0].motion.kind", "expected one of 'periodic', 'drift', got 'wobble'"),
        ('kind = "periodic"\namplitude = [0.2]\nperiod = 4.0', "circumnavigation", None,
         "constraints[0].motion.amplitude", "expected a list of 2 numbers, got 1"),
        ('kind = "periodic"\namplitude = [0.0, 20.0]\nperiod = 4.0', "circumnavigation", None,
         "constraints[0].motion.amplitude", "value 20.0 is out of range; expected 0.0 <= value <= 10.0"),
        ('kind = "periodic"\namplitude = [-0.1, 0.2]\nperiod = 4.0', "circumnavigation", None,
         "constraints[0].motion.amplitude", "value -0.1 is out of range"),
        ('kind = "periodic"\namplitude = [0.0, 0.2]\nperiod = 0.0', "circumnavigation", None,
         "constraints[0].motion.period", "value 0.0 is out of range; expected 0.01 <= value <= 3600.0"),
        ('kind = "periodic"\namplitude = [0.0, 0.2]\nperiod = -4.0', "circumnavigation", None,
         "constraints[0].motion.period", "out of range"),
        ('kind = "periodic"\namplitude = [0.0, 0.2]\nperiod = 4.0\nphase = [0.0, 9.0]', "circumnavigation", None,
         "constraints[0].motion.phase", "value 9.0 is out of range"),
        ('kind = "periodic"\namplitude = [0.0, 0.01]\nperiod = 0.1', "circumnavigation", None,
         "constraints[0].motion.period", "0.1 s is under 10 control steps of dynamics.control_dt = 0.02 s, too "
                                         "coarse a sampling of the motion; make it at least 0.2 s"),
        ('kind = "periodic"\namplitude = [0.0, 0.2]', "circumnavigation", None, "constraints[0].motion.period",
         "required for a 'periodic' motion"),
        ('kind = "periodic"\namplitude = [0.0, 0.0]\nperiod = 4.0', "circumnavigation", None,
         "constraints[0].motion.amplitude", "needs an amplitude per axis (task units), at least one above 0"),
        ('kind = "periodic"\nperiod = 4.0', "circumnavigation", None, "constraints[0].motion.amplitude",
         "needs an amplitude"),
        ('kind = "drift"\nmax_speed = 0.1\nradius = 0.1\namplitude = [0.0, 0.2]', "circumnavigation", None,
         "constraints[0].motion.amplitude", "not used by a 'drift' motion (it takes max_speed, radius); remove it"),
        (PERIODIC + "\nradius = 0.1", "circumnavigation", None, "constraints[0].motion.radius",
         "not used by a 'periodic' motion (it takes amplitude, period, phase)"),
        ('kind = "drift"\nmax_speed = 0.1', "circumnavigation", None, "constraints[0].motion.radius",
         "required for a 'drift' motion"),
        ('kind = "drift"\nradius = 0.1', "circumnavigation", None, "constraints[0].motion.max_speed",
         "required for a 'drift' motion"),
        ('kind = "drift"\nmax_speed = 0.0\nradius = 0.1', "circumnavigation", None,
         "constraints[0].motion.max_speed", "out of range"),
        # faster than half the tip: 0.2 x 2 pi / 1 = 1.26 task units/s against the tip's 1
        ('kind = "periodic"\namplitude = [0.0, 0.2]\nperiod = 1.0', "circumnavigation", None,
         "constraints[0].motion.period", "1.0 s with amplitude [0.0, 0.2]: 'tumour' would move at up to 1.257 "
                                         "task units/s, more than 0.5 x the tool tip's top speed (1 = "
                                         "dynamics.max_step / dynamics.control_dt), and a tip beside it could "
                                         "not get out of its way; lengthen the period to at least 2.513 s"),
        ('kind = "drift"\nmax_speed = 0.8\nradius = 0.1', "circumnavigation", None,
         "constraints[0].motion.max_speed", "0.8: 'tumour' would move at up to 0.8 task units/s, more than 0.5 x "
                                            "the tool tip's top speed (1 = dynamics.max_step / "
                                            "dynamics.control_dt), and a tip beside it could not get out of its "
                                            "way; lower it to at most 0.5"),
        # the start at -0.8: the tumour swings to -0.85 at its left-most
        ('kind = "periodic"\namplitude = [0.55, 0.0]\nperiod = 9.0', "circumnavigation", None, "start.position",
         "lies inside the region the constraint 'tumour' sweeps as it moves (or make constraints[0].motion "
         "smaller); the start (with its noise) must lie outside every constraint region over its whole motion"),
        # off-centre: only the target (0.8) is swept
        ('kind = "periodic"\namplitude = [0.25, 0.0]\nperiod = 4.0', "circumnavigation",
         lambda t: t.replace("center = [0.0, 0.0]", "center = [0.3, 0.0]"), "target.position",
         "(0.8, 0.0) lies inside the region the constraint 'tumour' sweeps as it moves (or make "
         "constraints[0].motion smaller): the episode cannot succeed; move the target out of it"),
        # the vessel sinks onto the tissue at the bottom of its beat
        ('kind = "periodic"\namplitude = [0.0, 0.0, 0.3]\nperiod = 4.0', "debridement", None,
         "grasp.tissue_position", "the tissue at [0.0, 0.0, -0.93] lies inside the region the constraint "
                                  "'vessel' sweeps as it moves (or make constraints[0].motion smaller)"),
        # the wall rises into the gap above it: no way round at every moment
        ('kind = "periodic"\namplitude = [0.0, 0.5]\nperiod = 8.0', "navigation", None, "constraints[0].motion",
         "the motion of 'wall' sweeps a region that cuts [0.8, 0.0] off from [-0.8, 0.0]: no path between them "
         "stays out of it (checked on a grid of 101 nodes per axis); make the motion smaller or move the "
         "constraint"),
        # thin enough for the tip alone, not for the tip and the wall stepping towards each other
        ('kind = "drift"\nmax_speed = 0.5\nradius = 0.05', "navigation",
         lambda t: t.replace("half_extents = [0.05, 1.0]", "half_extents = [0.018, 1.0]"),
         "constraints[0].motion", "'wall' is 0.036 thick at its thinnest, and in one control step the tip and the "
                                  "moving region together (0.0382843) could pass through each other unseen"),
    ],
)
def test_a_bad_motion_names_the_key_the_value_and_the_fix(tmp_path: Path, motion: str, base: str, edit, key: str,
                                                          expected: str) -> None:
    text = with_motion(motion, base, edit)
    if base == "navigation":  # the geodesic reward needs a still wall's thickness; the checks before it matter here
        text = text.replace('mode = "geodesic"', 'mode = "shaped"')
    path = _write(tmp_path, text)
    with pytest.raises(TaskError) as err:
        tasks.load(path)
    message = str(err.value)
    assert message.startswith(f"{path}: key '{key}': "), message
    assert expected in message, message


def test_the_same_edits_without_the_motion_load(tmp_path: Path) -> None:
    """The refusals above are the motion's: each base task loads with a small motion."""
    for base, motion in (("circumnavigation", PERIODIC), ("debridement", 'kind = "periodic"\namplitude = '
                                                                         '[0.0, 0.0, 0.05]\nperiod = 1.0'),
                         ("navigation", 'kind = "drift"\nmax_speed = 0.2\nradius = 0.1')):
        spec = tasks.load(_write(tmp_path, with_motion(motion, base), f"{base}.toml"))
        assert spec.moving and spec.constraints[0].motion.kind in ("periodic", "drift")


def test_a_motion_that_is_not_a_table_is_refused(tmp_path: Path) -> None:
    text = tasks.resolve("circumnavigation").read_text().replace("radius = 0.3\n", "radius = 0.3\nmotion = 3\n")
    with pytest.raises(TaskError, match=r"key 'constraints\[0\].motion': expected a table, got int"):
        tasks.load(_write(tmp_path, text))


def test_the_swept_region_of_a_builtin_holds_every_pose_the_environment_takes() -> None:
    """Over a whole period, sampled at the control step: every pose of the tumour lies inside the
    swept region (a point outside the region is outside every pose), and the start, the target and
    the evaluation starts stay outside it with room."""
    from safectrl.tasks.starts import episode_starts

    for name in MOVING:
        spec = tasks.load(name)
        swept, still = spec.swept_constraint_set(), spec.constraint_set()
        motion = spec.constraints[0].motion.trajectory(spec.dim)
        motion.reset(None)
        points = np.random.default_rng(0).uniform(-1, 1, size=(4000, spec.dim))
        outside = swept.signed_distance(points) >= 0.0
        for _ in range(int(round(motion.period / spec.dynamics.control_dt))):
            motion.advance(spec.dynamics.control_dt)
            assert np.all(still.signed_distance(points[outside], [motion.offset]) >= 0.0), name
        assert swept.point_distance(np.array(spec.start.position)) > 0.3, name
        assert swept.point_distance(np.array(spec.target.position)) > 0.1, name
        starts = np.array([o["start"] for o in episode_starts(spec, 20)])
        assert np.all(swept.signed_distance(starts) >= spec.evaluation.clearance), name
        # the swept region is larger than the tumour at rest, where the motion takes it
        assert (swept.signed_distance(points) < still.signed_distance(points) - 0.01).any(), name


def test_random_targets_of_a_moving_task_keep_clear_of_the_whole_motion() -> None:
    from safectrl.envs import SafeCtrlEnv

    env = SafeCtrlEnv("breathing_circumnavigation", randomize_target=True)
    spec = env.task
    targets = np.array([env.reset(seed=s)[0][4:6] for s in range(100)])
    assert np.all(spec.swept_constraint_set().signed_distance(targets) >= spec.target.random_margin)


def test_a_moving_task_draws_the_starts_and_tissues_of_its_still_twin() -> None:
    """The motion draws nothing from the environment's generator: for the same seed, the start
    noise and the drawn tissue of pulsing debridement are debridement's."""
    from safectrl.envs import SafeCtrlEnv

    moving = SafeCtrlEnv("pulsing_debridement", embodiment="point", randomize_target=True)
    still = SafeCtrlEnv("debridement", embodiment="point", randomize_target=True)
    for seed in range(5):
        a, b = moving.reset(seed=seed)[0], still.reset(seed=seed)[0]
        for _ in range(3):  # later episodes too
            np.testing.assert_array_equal(a[:3], b[:3])
            np.testing.assert_array_equal(a[-4:-1], b[-4:-1])  # the tissue
            a, b = moving.reset()[0], still.reset()[0]


def test_periodic_motion_follows_its_formula_and_drift_its_bounds() -> None:
    m = PeriodicMotion([0.05, 0.25], period=4.0, phase=[np.pi / 2, 0.0])
    m.reset(None)
    np.testing.assert_allclose(m.offset, [0.05, 0.0], atol=1e-15)
    for k in range(1, 401):
        m.advance(0.02)
        t = 0.02 * k
        np.testing.assert_allclose(m.offset, [0.05 * np.cos(np.pi * t / 2), 0.25 * np.sin(np.pi * t / 2)], atol=1e-12)
        np.testing.assert_allclose(m.velocity, [-0.05 * np.pi / 2 * np.sin(np.pi * t / 2),
                                                0.25 * np.pi / 2 * np.cos(np.pi * t / 2)], atol=1e-12)
    d = BoundedDrift(max_speed=0.3, radius=0.1, dim=3)
    d.reset(np.random.default_rng(1))
    previous = d.offset.copy()
    for _ in range(2000):
        d.advance(0.02)
        assert np.linalg.norm(d.offset) <= 0.1 + 1e-12
        assert np.linalg.norm(d.offset - previous) <= 0.3 * 0.02 * (1 + 1e-9)
        assert np.linalg.norm(d.velocity) <= 0.3 * (1 + 1e-9)
        previous = d.offset.copy()
    with pytest.raises(ValueError, match="needs a random generator"):
        BoundedDrift(0.3, 0.1, 2).reset(None)


def test_profiles_that_run_every_task_name_the_three_still_ones() -> None:
    """A profile written as 'every built-in task' must not gain the moving tasks unseen."""
    from safectrl.experiments.experiment import load_experiment

    for profile in ("quick", "paper"):
        assert load_experiment(profile).tasks == ("circumnavigation", "debridement", "navigation"), profile
    assert load_experiment("demo").tasks == ("circumnavigation",)
    assert load_experiment("quick").size == 90


def test_safectrl_tasks_describes_the_motion(capsys: pytest.CaptureFixture[str]) -> None:
    from safectrl.cli.main import main

    assert main(["tasks"]) == 0
    listing = capsys.readouterr().out
    assert "breathing_circumnavigation" in listing and "moving: tumour (periodic)" in listing
    assert main(["tasks", "pulsing_debridement"]) == 0
    out = capsys.readouterr().out
    assert "motion:       vessel periodic (rigid): amplitude [0.0, 0.0, 0.05] task units, period 1.0 s" in out, out
    assert main(["tasks", "circumnavigation"]) == 0
    assert "motion:" not in capsys.readouterr().out


def test_the_scene_picture_outlines_the_region_a_motion_sweeps() -> None:
    """draw_constraints: a dashed zero-level outline of the swept region for a moving constraint
    (around the drawn tumour, reaching where it goes), nothing more for a still one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safectrl.tasks.plotting import draw_constraints

    fig, axes = plt.subplots(1, 3)
    for ax, name in zip(axes, ("circumnavigation", "breathing_circumnavigation", "pulsing_debridement")):
        draw_constraints(ax, tasks.load(name))
    assert not axes[0].collections
    extents = []
    for ax in axes[1:]:
        (outline,) = ax.collections
        vertices = np.concatenate([p.vertices for p in outline.get_paths()])
        extents.append((vertices[:, 1].min(), vertices[:, 1].max()))
    # the tumour (radius 0.3) rises and sinks by 0.25; the vessel (radius 0.15 at -0.55) by 0.05
    np.testing.assert_allclose(extents, [(-0.55, 0.55), (-0.75, -0.35)], atol=0.02)
    plt.close(fig)

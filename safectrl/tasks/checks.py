"""The checks of a task as a whole, after each key is valid on its own (:mod:`safectrl.tasks.spec`).

Each refusal names the key to change: a target inside a constraint, at the start or out of
proportion to the workspace; a step that can jump over a constraint or crosses a quarter of the
workspace; an episode too short to reach the target; a tissue inside the vessel, outside the
workspace or under its bed; a ``[grasp]`` table in a planar task; random targets that cannot be
drawn; an ``[evaluation]`` box outside the workspace, (nearly) all inside a constraint, or too far
from the target for the horizon; a name gymnasium cannot register; too many MuJoCo steps per control step.

A moving constraint (``[constraints.motion]``) is checked over its whole motion: the keys of its
kind and no others, a period the control step samples finely enough, a speed the tool tip can
outrun, a region the tip and the motion together cannot jump over in one step, and every point
that must be clear of the constraint (start, targets, tissue, evaluation boxes) clear of the
region it sweeps (:meth:`~safectrl.tasks.spec.TaskSpec.swept_constraint_set`); and the motion
must not cut the goal off from the start.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from safectrl.errors import TaskError
from safectrl.tasks.spec import MOTION_KEYS

if TYPE_CHECKING:
    from safectrl.tasks.geometry import ConstraintSet
    from safectrl.tasks.spec import TaskSpec, Vector

Fail = Callable[[str, str], TaskError]
"""``fail(key, problem)``: the error naming the file and the key."""

NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
"""A task ``name``: it becomes a gymnasium id (``safectrl/<Name>-v0``) and a folder name."""

MAX_SUBSTEPS = 1000
"""At most this many MuJoCo steps per control step (``control_dt / sim_dt``)."""

MIN_STEPS_PER_PERIOD = 10
"""A periodic motion's period spans at least this many control steps: a coarser sampling would
show a policy a motion it cannot follow (and a pose that jumps)."""

MAX_SPEED_FRACTION = 0.5
"""A constraint moves at most this fraction of the tool tip's top speed (``dynamics.max_step``
per control step along an axis), so that a tip beside it can always move out of its way faster
than it comes, with room for a robot's servo lag."""

REACH_GRID = {2: 101, 3: 33}
"""Nodes per axis of the grid on which a moving task's goal must stay reachable from its start
around the region the motion sweeps."""


def short(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for an error message."""
    try:
        text = repr(value)
    except ValueError:  # an integer too long to print
        text = f"<an integer of more than {sys.get_int_max_str_digits()} digits>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def validate_geometry(spec: TaskSpec, fail: Fail) -> None:
    """Refuse a task whose parts do not fit together (``fail(key, problem)`` makes the error)."""
    dim = spec.dim
    lo, hi = np.array(spec.workspace.low), np.array(spec.workspace.high)
    if np.any(lo >= hi):
        raise fail("workspace", "each 'low' entry must be smaller than the 'high' entry")
    side = float(np.min(hi - lo))
    if not NAME_PATTERN.fullmatch(spec.name):
        raise fail("name", f"{short(spec.name)} cannot name a gymnasium environment or a folder; use up to 64 "
                           "letters, digits and underscores, starting with a letter (like 'two_tumours')")
    _validate_dynamics(spec, fail, side)
    _validate_constraints(spec, fail)
    _validate_motions(spec, fail)
    cs = spec.swept_constraint_set()  # the constraint itself when nothing moves

    def where(point: Vector) -> str | None:  # the constraint region holding the point, in words
        p = np.array(point)
        i = next((i for i, s in enumerate(cs.shapes) if s.point_distance(p) < 0.0), None)
        return None if i is None else region(spec, i)

    start, target = np.array(spec.start.position), np.array(spec.target.position)
    for key, point in (("start.position", spec.start.position), ("target.position", spec.target.position)):
        p = np.array(point)
        if np.any(p < lo) or np.any(p > hi):
            raise fail(key, f"{point} lies outside the workspace [{spec.workspace.low}, {spec.workspace.high}]")
    if float(cs.signed_distance(start)) <= spec.start.noise * math.sqrt(dim):
        inside = where(start)
        raise fail("start.position", (f"lies inside {inside}; " if inside else "")
                   + "the start (with its noise) must lie outside every constraint region"
                   + (" over its whole motion" if spec.moving else ""))
    if where(target) is not None:
        raise fail("target.position", f"{spec.target.position} lies inside {where(target)}: the "
                                      "episode cannot succeed; move the target out of it")
    if spec.target.radius > side / 4:
        raise fail("target.radius", f"{spec.target.radius} is out of proportion to the workspace (smallest side "
                                    f"{side:g}); expected at most a quarter of it, {side / 4:g}")
    reach = spec.target.radius + spec.start.noise * math.sqrt(dim)
    if spec.grasp is None and float(np.linalg.norm(target - start)) <= reach:
        raise fail("target.position", "the start already lies inside the target region (within target.radius): "
                                      "every episode would succeed at once; move the target away from the start")
    path = float(np.max(np.abs(target - start)))
    if spec.grasp is not None:
        if dim != 3:
            raise fail("grasp", "a [grasp] table needs a 3-D task (dim = 3); remove it or set dim = 3")
        _validate_grasp(spec, fail, lo, hi, where)
        tissue = np.array(spec.grasp.tissue_position)
        path = float(np.max(np.abs(tissue - start)) + np.max(np.abs(target - tissue)))
        if float(np.linalg.norm(tissue - target)) <= spec.target.radius:
            raise fail("target.position", "the tissue already lies within target.radius of the target: every "
                                          "episode would succeed at the grasp; move the target away from the tissue")
    steps = math.ceil(path / spec.dynamics.max_step - 1e-9)
    if steps > spec.episode.horizon:
        raise fail("episode.horizon", f"{spec.episode.horizon} steps cannot reach the target: at dynamics.max_step "
                                      f"= {spec.dynamics.max_step} a step it takes at least {steps}; raise the horizon "
                                      "or the step")
    if spec.grasp is None:
        _validate_random_targets(spec, fail, cs, lo, hi, start)
    _validate_evaluation(spec, fail, cs, lo, hi)
    if spec.moving:
        _validate_reachable(spec, fail, cs, lo, hi)
    if spec.reward.mode == "geodesic":
        from safectrl.tasks.geodesic import check_geodesic

        try:
            check_geodesic(spec)
        except TaskError as exc:
            raise fail("reward.mode", f"'geodesic' is not defined here: {exc}") from None


def _validate_dynamics(spec: TaskSpec, fail: Fail, side: float) -> None:
    d = spec.dynamics
    if d.max_step > side / 4:
        raise fail("dynamics.max_step", f"{d.max_step} is out of proportion to the workspace (smallest side {side:g}): "
                                        f"one step would cross a quarter of it; expected at most {side / 4:g}")
    substeps = round(d.control_dt / d.sim_dt)
    if substeps > MAX_SUBSTEPS:
        raise fail("dynamics.sim_dt", f"control_dt / sim_dt = {substeps} MuJoCo steps per control step; at most "
                                      f"{MAX_SUBSTEPS} (raise sim_dt or lower control_dt)")


def _validate_constraints(spec: TaskSpec, fail: Fail) -> None:
    need = {"ball": ("center", "radius"), "box": ("center", "half_extents"), "capsule": ("a", "b", "radius")}
    jump = spec.dynamics.max_step * math.sqrt(spec.dim)  # the longest step the tip can take
    seen: dict[str, int] = {}
    for i, c in enumerate(spec.constraints):
        if c.name in seen:  # the cost, the report and the observation name a constraint by it
            raise fail(f"constraints[{i}].name", f"{c.name!r} is already the name of constraints[{seen[c.name]}]; "
                                                 "give each constraint a name of its own (one without a name is "
                                                 "called 'constraint')")
        seen[c.name] = i
        for attr in need[c.kind]:
            if getattr(c, attr) in ((), 0.0):
                raise fail(f"constraints[{i}].{attr}", f"required (and non-zero) for kind '{c.kind}'")
        for attr in ("center", "radius", "half_extents", "a", "b"):
            if attr not in need[c.kind] and getattr(c, attr) not in ((), 0.0):
                raise fail(f"constraints[{i}].{attr}", f"not used by kind '{c.kind}' (it takes "
                                                       f"{', '.join(need[c.kind])}); remove it or change 'kind'")
        if c.kind == "box" and min(c.half_extents) <= 0.0:
            raise fail(f"constraints[{i}].half_extents", f"{c.half_extents}: every half-extent must be > 0")
        if c.kind == "capsule" and np.allclose(c.a, c.b):
            raise fail(f"constraints[{i}].b", "must differ from 'a'")
        thinnest = 2 * (min(c.half_extents) if c.kind == "box" else c.radius)
        if jump >= thinnest:
            raise fail(f"constraints[{i}]", f"{c.name!r} is {thinnest:g} thick at its thinnest, and one step of the "
                                            f"tip (dynamics.max_step x sqrt(dim) = {jump:g}) could jump over it "
                                            "unseen; make it thicker or lower dynamics.max_step")


def _validate_grasp(spec: TaskSpec, fail: Fail, lo: np.ndarray, hi: np.ndarray, where: Any) -> None:
    g = spec.grasp
    assert g is not None
    if not lo[2] <= g.floor <= hi[2]:
        raise fail("grasp.floor", f"{g.floor} lies outside the workspace's height [{lo[2]}, {hi[2]}]")
    if bool(g.tissue_low) != bool(g.tissue_high):
        raise fail("grasp.tissue_low", "give both tissue_low and tissue_high, or neither")
    points = [("grasp.tissue_position", np.array(g.tissue_position))]
    if g.tissue_low:
        low, high = np.array(g.tissue_low), np.array(g.tissue_high)
        if np.any(low > high):
            raise fail("grasp.tissue_low",
                       f"{g.tissue_low} must be <= grasp.tissue_high {g.tissue_high} entry by entry")
        grid = np.stack(np.meshgrid(*[np.linspace(a, b, 5) for a, b in zip(low, high)]), -1).reshape(-1, 3)
        points += [("grasp.tissue_low", low), ("grasp.tissue_high", high)] + [("grasp.tissue_low", p) for p in grid]
    for key, p in points:
        if np.any(p < lo) or np.any(p > hi):
            raise fail(key, f"the tissue at {np.round(p, 6).tolist()} lies outside the workspace")
        if where(p) is not None:
            raise fail(key, f"the tissue at {np.round(p, 6).tolist()} lies inside {where(p)}: the "
                            "tool cannot grasp it without a violation; move the tissue out of it")
        if p[2] - g.tissue_half_size[2] < g.floor - 1e-6:
            raise fail(key, f"the tissue at {np.round(p, 6).tolist()} reaches below grasp.floor = {g.floor}; raise it "
                            "so that it rests on the bed")


def _validate_random_targets(spec: TaskSpec, fail: Fail, cs: ConstraintSet, lo: np.ndarray, hi: np.ndarray,
                             start: np.ndarray) -> None:
    """With randomize_target, a target is drawn clear of the constraints by random_margin and
    more than 4 radii from the start: refuse a file where (nearly) no such point exists."""
    r = spec.target.radius
    points = np.random.default_rng(0).uniform(lo + r, hi - r, size=(4096, spec.dim))
    ok = (cs.signed_distance(points) >= spec.target.random_margin) & (np.linalg.norm(points - start, axis=1) > 4 * r)
    if ok.mean() < 0.01:
        raise fail("target.random_margin", f"{spec.target.random_margin}: under 1% of the workspace is that clear of "
                                           "the constraints (and 4 target radii from the start), so random targets "
                                           "cannot be drawn; lower it")


def _validate_evaluation(spec: TaskSpec, fail: Fail, cs: ConstraintSet, lo: np.ndarray, hi: np.ndarray) -> None:
    """The ``[evaluation]`` boxes: given in pairs, inside the workspace, at least 1% of each clear
    of the constraints by ``clearance``, every start able to reach every target in the horizon."""
    ev = spec.evaluation
    for name in ("start", "target"):
        low, high = getattr(ev, f"{name}_low"), getattr(ev, f"{name}_high")
        if bool(low) != bool(high):
            raise fail(f"evaluation.{name}_low", f"give both {name}_low and {name}_high, or neither")
        if not low:
            continue
        if name == "target" and spec.grasp is not None:
            raise fail("evaluation.target_low", "a grasp task's goal is its tissue; remove target_low and target_high")
        a, b = np.array(low), np.array(high)
        if np.any(a > b):
            raise fail(f"evaluation.{name}_low",
                       f"{list(low)} must be <= evaluation.{name}_high {list(high)} entry by entry")
        if np.any(a < lo) or np.any(b > hi):
            raise fail(f"evaluation.{name}_low", f"the box [{list(low)}, {list(high)}] leaves the workspace "
                                                 f"[{spec.workspace.low}, {spec.workspace.high}]; keep it inside")
        points = np.random.default_rng(0).uniform(a, b, size=(4096, spec.dim))
        if (cs.signed_distance(points) >= ev.clearance).mean() < 0.01:
            raise fail(f"evaluation.{name}_low", f"under 1% of the box [{list(low)}, {list(high)}] lies "
                                                 f"evaluation.clearance = {ev.clearance} outside the constraints; "
                                                 "move the box or lower the clearance")
    from safectrl.tasks.starts import episode_starts

    try:  # the box a task without the table draws in too (its start's noise box): one start must exist
        episode_starts(spec, 1)
    except TaskError as exc:
        raise fail("evaluation.start_low",
                   f"no evaluation start can be drawn ({str(exc).split(': key ')[-1]})") from None
    if spec.grasp is not None or not ev.start_low:
        return
    from itertools import product

    starts = [np.array(c) for c in product(*zip(ev.start_low, ev.start_high))]
    targets = ([np.array(c) for c in product(*zip(ev.target_low, ev.target_high))] if ev.target_low
               else [np.array(spec.target.position)])
    path = max(float(np.max(np.abs(t - s))) for s in starts for t in targets)
    steps = math.ceil(path / spec.dynamics.max_step - 1e-9)
    if steps > spec.episode.horizon:
        raise fail("evaluation.start_low", f"a start of the box is {steps} steps from a target at dynamics.max_step "
                                           f"= {spec.dynamics.max_step}, more than episode.horizon = "
                                           f"{spec.episode.horizon}; shrink the box or raise the horizon")


def region(spec: TaskSpec, i: int) -> str:
    """Constraint ``i`` in an error message: ``the constraint 'tumour'``; for a moving one, the
    region it sweeps and the key that makes that region smaller."""
    c = spec.constraints[i]
    if c.motion is None:
        return f"the constraint {c.name!r}"
    return f"the region the constraint {c.name!r} sweeps as it moves (or make constraints[{i}].motion smaller)"


def _validate_motions(spec: TaskSpec, fail: Fail) -> None:
    """Each ``[constraints.motion]``: the keys of its kind only, each required one given; a period
    of at least :data:`MIN_STEPS_PER_PERIOD` control steps; at most :data:`MAX_SPEED_FRACTION` of
    the tip's top speed; thicker than one control step of the tip and the region together."""
    dt = spec.dynamics.control_dt
    tip_speed = spec.dynamics.max_step / dt
    for i, c in enumerate(spec.constraints):
        m = c.motion
        if m is None:
            continue
        key = f"constraints[{i}].motion"
        takes = MOTION_KEYS[m.kind]
        for attr in (a for kind, keys in MOTION_KEYS.items() if kind != m.kind for a in keys):
            if getattr(m, attr) not in ((), 0.0):
                raise fail(f"{key}.{attr}", f"not used by a '{m.kind}' motion (it takes {', '.join(takes)}); remove "
                                            "it or change 'kind'")
        if m.kind == "periodic":
            if not m.amplitude or max(m.amplitude) == 0.0:
                raise fail(f"{key}.amplitude", f"{short(m.amplitude)}: a 'periodic' motion needs an amplitude per "
                                               "axis (task units), at least one above 0")
            if m.period == 0.0:
                raise fail(f"{key}.period", "required for a 'periodic' motion: the seconds per cycle (breathing "
                                            "about 4, a pulse about 1)")
            if m.period < MIN_STEPS_PER_PERIOD * dt - 1e-12:
                raise fail(f"{key}.period", f"{m.period} s is under {MIN_STEPS_PER_PERIOD} control steps of "
                                            f"dynamics.control_dt = {dt} s, too coarse a sampling of the motion; "
                                            f"make it at least {MIN_STEPS_PER_PERIOD * dt:g} s")
        else:
            for attr, what in (("max_speed", "its top speed (task units per second)"),
                               ("radius", "how far it may wander from its declared pose (task units)")):
                if getattr(m, attr) == 0.0:
                    raise fail(f"{key}.{attr}", f"required for a 'drift' motion: {what}")
        motion = m.trajectory(spec.dim)
        limit = MAX_SPEED_FRACTION * tip_speed
        if motion.max_speed > limit * (1 + 1e-12):
            if m.kind == "periodic":
                fix = (f"lengthen the period to at least {m.period * motion.max_speed / limit:.4g} s or lower the "
                       "amplitude")
                where, value = f"{key}.period", f"{m.period} s with amplitude {list(m.amplitude)}"
            else:
                fix, where, value = f"lower it to at most {limit:g}", f"{key}.max_speed", f"{m.max_speed}"
            raise fail(where, f"{value}: {c.name!r} would move at up to {motion.max_speed:.4g} task units/s, more "
                              f"than {MAX_SPEED_FRACTION:g} x the tool tip's top speed ({tip_speed:g} = "
                              "dynamics.max_step / dynamics.control_dt), and a tip beside it could not get out of "
                              f"its way; {fix}")
        thinnest = 2 * (min(c.half_extents) if c.kind == "box" else c.radius)
        jump = spec.dynamics.max_step * math.sqrt(spec.dim) + motion.max_speed * dt
        if jump >= thinnest:
            raise fail(key, f"{c.name!r} is {thinnest:g} thick at its thinnest, and in one control step the tip and "
                            f"the moving region together ({jump:g}) could pass through each other unseen; slow the "
                            "motion, make the region thicker or lower dynamics.max_step")


def _validate_reachable(spec: TaskSpec, fail: Fail, swept: ConstraintSet, lo: np.ndarray, hi: np.ndarray) -> None:
    """A moving task's goal (the target; for a grasp task the tissue, then the target) must be
    reachable from the start by a path that stays out of every region the motion sweeps, so that
    the task can be done whatever the moment: checked on a grid of :data:`REACH_GRID` nodes per
    axis, and only where the constraint at rest leaves the path open (the motion is what closes it)."""
    from scipy import ndimage

    dim = spec.dim
    n = REACH_GRID[dim]
    axes = [np.linspace(lo[k], hi[k], n) for k in range(dim)]
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    start, target = np.array(spec.start.position), np.array(spec.target.position)
    legs = [(start, target)]
    if spec.grasp is not None:
        tissue = np.array(spec.grasp.tissue_position)
        legs = [(start, tissue), (tissue, target)]

    still = spec.constraint_set()
    at_rest = still.signed_distance(nodes)
    # the swept region reaches at most this far beyond the constraint at rest: evaluate it only there
    near = at_rest < max(getattr(s, "extent", 0.0) for s in swept.shapes)

    def cut_leg(free: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:  # a leg no free path joins
        labels = ndimage.label(free.reshape((n,) * dim), structure=np.ones((3,) * dim))[0].ravel()
        ids = np.flatnonzero(free)

        def part(p: np.ndarray) -> int:  # the connected piece of free space nearest the point
            return int(labels[ids[np.argmin(np.sum((nodes[ids] - p) ** 2, axis=1))]]) if ids.size else -1

        return next(((a, b) for a, b in legs if part(a) != part(b)), None)

    free = at_rest >= 0.0
    free[near] = swept.signed_distance(nodes[near]) >= 0.0
    cut = cut_leg(free)
    if cut is None or cut_leg(at_rest >= 0.0) is not None:  # closed at rest too: not the motion's doing
        return
    i = next(i for i, c in enumerate(spec.constraints) if c.motion is not None)
    moving = ", ".join(repr(c.name) for c in spec.constraints if c.motion is not None)
    a, b = cut
    raise fail(f"constraints[{i}].motion", f"the motion of {moving} sweeps a region that cuts "
                                           f"{np.round(b, 6).tolist()} off from {np.round(a, 6).tolist()}: no path "
                                           "between them stays out of it (checked on a grid of "
                                           f"{n} nodes per axis); make the motion smaller or move the constraint")

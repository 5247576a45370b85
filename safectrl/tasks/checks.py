"""The checks of a task as a whole, after each key is valid on its own (:mod:`safectrl.tasks.spec`).

Each refusal names the key to change: a target inside a constraint, at the start or out of
proportion to the workspace; a step that can jump over a constraint or crosses a quarter of the
workspace; an episode too short to reach the target; a tissue inside the vessel, outside the
workspace or under its bed; a ``[grasp]`` table in a planar task; random targets that cannot be
drawn; an ``[evaluation]`` box outside the workspace, (nearly) all inside a constraint, or too far
from the target for the horizon; a name gymnasium cannot register; too many MuJoCo steps per control step.
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from safectrl.errors import TaskError

if TYPE_CHECKING:
    from safectrl.tasks.geometry import ConstraintSet
    from safectrl.tasks.spec import TaskSpec, Vector

Fail = Callable[[str, str], TaskError]
"""``fail(key, problem)``: the error naming the file and the key."""

NAME_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}")
"""A task ``name``: it becomes a gymnasium id (``safectrl/<Name>-v0``) and a folder name."""

MAX_SUBSTEPS = 1000
"""At most this many MuJoCo steps per control step (``control_dt / sim_dt``)."""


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
    cs = spec.constraint_set()

    def where(point: Vector) -> str | None:  # the name of a constraint region holding the point
        p = np.array(point)
        return next((c.name for c, s in zip(spec.constraints, cs.shapes) if s.point_distance(p) < 0.0), None)

    start, target = np.array(spec.start.position), np.array(spec.target.position)
    for key, point in (("start.position", spec.start.position), ("target.position", spec.target.position)):
        p = np.array(point)
        if np.any(p < lo) or np.any(p > hi):
            raise fail(key, f"{point} lies outside the workspace [{spec.workspace.low}, {spec.workspace.high}]")
    if float(cs.signed_distance(start)) <= spec.start.noise * math.sqrt(dim):
        inside = where(start)
        raise fail("start.position", (f"lies inside the constraint {inside!r}; " if inside else "")
                   + "the start (with its noise) must lie outside every constraint region")
    if where(target) is not None:
        raise fail("target.position", f"{spec.target.position} lies inside the constraint {where(target)!r}: the "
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
            raise fail(key, f"the tissue at {np.round(p, 6).tolist()} lies inside the constraint {where(p)!r}: the "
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

"""Building a task's MuJoCo scene with ``mujoco.MjSpec``.

The scene is in the robot's frame (metres): a task point ``p`` sits at ``origin + scale * p``
(planar tasks at height ``origin[2]``). It holds the constraint regions and the workspace outline
(drawn, never collided with: the constraint is analytic, see :mod:`safectrl.tasks.geometry`), the target
(a mocap body so that a randomised target can move), the tissue bed and the diseased tissue for
grasp tasks (real contact), a light and a camera. The embodiment adds itself to the same spec.

A region that moves (``[constraints.motion]``) is the geom (``constraint_<i>_<name>``) of a
mocap body ``constraint_<i>`` (named by its index alone: a constraint's name may hold anything)
at its declared centre, which the environment moves every control step; a still region is a geom
of the world body, as it always was.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from safectrl.tasks.spec import EmbodimentMap, TaskSpec

RED = (0.85, 0.15, 0.15, 0.55)
GREEN = (0.1, 0.8, 0.2, 0.6)
TISSUE = (0.55, 0.3, 0.15, 1.0)
BED = (0.9, 0.75, 0.7, 1.0)


@dataclass(frozen=True)
class Frame:
    """Task units -> robot frame: ``robot = origin + scale * lift(task)``."""

    origin: np.ndarray
    scale: float
    dim: int

    @classmethod
    def of(cls, mapping: EmbodimentMap, dim: int) -> "Frame":
        return cls(np.asarray(mapping.origin, dtype=float), float(mapping.scale), dim)

    def to_robot(self, p: np.ndarray) -> np.ndarray:
        out = self.origin.copy()
        out[: self.dim] += self.scale * np.asarray(p, dtype=float)
        return out

    def to_task(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, dtype=float)[: self.dim] - self.origin[: self.dim]) / self.scale


def _lift(v: tuple[float, ...], dim: int) -> list[float]:
    return list(v) + [0.0] * (3 - dim)


def _visual(body: mujoco.MjsBody, **kwargs: object) -> mujoco.MjsGeom:
    geom = body.add_geom(**kwargs)
    geom.contype = 0
    geom.conaffinity = 0
    geom.group = 1
    return geom


def build_scene(task: TaskSpec, frame: Frame, spec: mujoco.MjSpec | None = None, *,
                top_view: bool = True) -> mujoco.MjSpec:
    """Add the task's part of the scene to ``spec`` (a robot's own spec, or a new one).

    ``top_view``: planar tasks get a camera straight above the plane (for a bare tool tip);
    otherwise an oblique one.
    """
    spec = mujoco.MjSpec() if spec is None else spec
    spec.modelname = task.name
    # Every drawing (constraints, target, robot links) is a non-colliding geom: keep them all
    # (a URDF's discardvisual would otherwise drop them at compile time).
    spec.compiler.discardvisual = False
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 1280
    world = spec.worldbody
    s, dim = frame.scale, task.dim
    thin = 0.01 * s  # thickness of planar drawings

    centre = frame.to_robot((np.array(task.workspace.low) + np.array(task.workspace.high)) / 2)
    half = s * (np.array(task.workspace.high) - np.array(task.workspace.low)) / 2
    plane_z = frame.origin[2] - (2 * thin if dim == 2 else 0.0)
    if dim == 2:
        _visual(world, name="workspace", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[centre[0], centre[1], plane_z - thin],
                size=[half[0], half[1], thin], rgba=[0.95, 0.93, 0.9, 1.0])

    for i, c in enumerate(task.constraints):
        name = f"constraint_{i}_{c.name}"
        parent, shift = world, np.zeros(3)
        if c.motion is not None:  # its geom rides on a mocap body at its centre (geom positions relative to it)
            shift = frame.to_robot(c.centre)
            parent = world.add_body(name=f"constraint_{i}", mocap=True, pos=shift)
        if c.kind == "ball":
            pos = frame.to_robot(c.center) - shift
            if dim == 2:
                _visual(parent, name=name, type=mujoco.mjtGeom.mjGEOM_CYLINDER, pos=pos, size=[s * c.radius, thin, 0],
                        rgba=RED)
            else:
                _visual(parent, name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE, pos=pos, size=[s * c.radius, 0, 0],
                        rgba=RED)
        elif c.kind == "box":
            size = [s * h for h in c.half_extents] + ([thin] if dim == 2 else [])
            _visual(parent, name=name, type=mujoco.mjtGeom.mjGEOM_BOX, pos=frame.to_robot(c.center) - shift, size=size,
                    rgba=RED)
        else:  # capsule
            a, b = frame.to_robot(c.a) - shift, frame.to_robot(c.b) - shift
            _visual(parent, name=name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=np.concatenate([a, b]),
                    size=[s * c.radius, 0, 0], rgba=RED)

    target = world.add_body(name="target", mocap=True, pos=frame.to_robot(task.target.position))
    if dim == 2:
        _visual(target, name="target", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[s * task.target.radius, thin, 0],
                rgba=GREEN)
    else:
        _visual(target, name="target", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[s * task.target.radius, 0, 0],
                rgba=GREEN)

    if task.grasp is not None:
        g = task.grasp
        floor_z = frame.origin[2] + s * g.floor
        # a plane (drawn over the workspace): plane-box contact is far cheaper than box-box
        bed = world.add_geom(name="tissue_bed", type=mujoco.mjtGeom.mjGEOM_PLANE,
                             pos=[centre[0], centre[1], floor_z], size=[half[0], half[1], 0.001], rgba=BED)
        bed.friction = [1.0, 0.005, 0.0001]
        tissue = world.add_body(name="tissue", pos=frame.to_robot(g.tissue_position))
        tissue.add_freejoint(name="tissue_free")
        geom = tissue.add_geom(name="tissue", type=mujoco.mjtGeom.mjGEOM_BOX, size=[s * h for h in g.tissue_half_size],
                               rgba=TISSUE, density=1000.0)
        geom.friction = [1.0, 0.005, 0.0001]

    extent = float(np.max(half)) * 2.2
    world.add_light(name="top", pos=[centre[0], centre[1], centre[2] + 3 * extent], dir=[0, 0, -1],
                    diffuse=[0.8, 0.8, 0.8])
    if dim == 2 and top_view:
        world.add_camera(name="view", pos=[centre[0], centre[1], centre[2] + 1.9 * extent], quat=[1, 0, 0, 0], fovy=45)
    else:  # oblique, so that a robot above the task plane does not hide it
        eye = centre + extent * np.array([0.9, -1.5, 0.9])
        world.add_camera(name="view", pos=eye, quat=look_at(eye, centre), fovy=45)
    return spec


def look_at(eye: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Quaternion of a MuJoCo camera at ``eye`` looking at ``centre`` with z up."""
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    mat = np.column_stack([right, up, -forward])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.ravel())
    return quat

"""URDF robots into MuJoCo specs, keeping the URDF's link and joint names.

MuJoCo reads URDF directly: each link becomes a body named after it and each moving joint a
joint named after it. With the compiler flag ``fusestatic="false"`` (carried by the PSM URDF,
added here to stripped copies) fixed-joint links such as ``psm_tool_tip`` or ``tool0`` stay
bodies, so scenes can read their poses. Scenes place the spec with ``frame.attach_body(...)`` or
``spec.attach(...)``.
"""

from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import mujoco
import numpy as np

from safectrl.errors import ModelError

_COMPILER_FLAGS = {"fusestatic": "false", "discardvisual": "true", "balanceinertia": "true"}
_ONE_DOF_TYPES = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
_MIN_CAPSULE_LENGTH = 1e-3  # m: links shorter than this get no capsule


def urdf_to_mjspec(
    urdf_path: str | Path, *, strip_meshes: bool = False, capsule_radius: float = 0.03
) -> mujoco.MjSpec:
    """Load a URDF into a MuJoCo spec whose bodies and joints keep the URDF names.

    Args:
        urdf_path: the URDF file.
        strip_meshes: for URDFs with mesh geometry (example-robot-data arms, whose
            ``package://`` mesh paths MuJoCo cannot resolve): load a temporary copy with every
            mesh ``<visual>``/``<collision>`` removed (inertials and primitive shapes kept) and
            the compiler flags ``fusestatic="false" discardvisual="true" balanceinertia="true"``
            set, then add one capsule per link, from its origin to each child body's origin, so
            the arm is visible. The capsules have ``contype = conaffinity = 0`` (visual only)
            and no mass; set their contype/conaffinity to make them collide.
        capsule_radius: radius (m) of those capsules.
    """
    path = Path(urdf_path)
    if not path.is_file():
        raise ModelError(f"URDF {path} does not exist; pass the path of a URDF file")
    if not strip_meshes:
        return _spec_from_file(path, hint="if it references meshes, pass strip_meshes=True")
    text = _stripped_urdf(path)
    with tempfile.TemporaryDirectory(prefix="safectrl_urdf_") as tmp:
        copy = Path(tmp) / path.name
        copy.write_text(text)
        spec = _spec_from_file(copy, hint=f"(a mesh-stripped copy of {path})")
    # discardvisual would drop the contype = conaffinity = 0 capsules at compile time
    spec.compiler.discardvisual = False
    _add_link_capsules(spec, capsule_radius)
    return spec


def mujoco_joint_qpos_indices(
    model: mujoco.MjModel, joint_names: Iterable[str], *, prefix: str = ""
) -> np.ndarray:
    """``qpos`` addresses of 1-DoF joints (hinge or slide), in the order given.

    ``prefix`` is prepended to every name (for specs attached with a prefix).
    """
    return model.jnt_qposadr[_joint_ids(model, joint_names, prefix)]


def mujoco_joint_dof_indices(
    model: mujoco.MjModel, joint_names: Iterable[str], *, prefix: str = ""
) -> np.ndarray:
    """``qvel`` (DoF) addresses of 1-DoF joints (hinge or slide), in the order given."""
    return model.jnt_dofadr[_joint_ids(model, joint_names, prefix)]


def _joint_ids(model: mujoco.MjModel, joint_names: Iterable[str], prefix: str) -> np.ndarray:
    ids = []
    for name in joint_names:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + name)
        if jid < 0:
            known = [model.joint(i).name for i in range(model.njnt)]
            raise ModelError(
                f"joint {prefix + name!r} is not in the MuJoCo model; its joints are {known}"
            )
        if int(model.jnt_type[jid]) not in _ONE_DOF_TYPES:
            raise ModelError(
                f"joint {prefix + name!r} is not a hinge or slide joint; only 1-DoF joints map to "
                "one qpos entry"
            )
        ids.append(jid)
    return np.asarray(ids, dtype=np.intp)


def _spec_from_file(path: Path, *, hint: str) -> mujoco.MjSpec:
    try:
        return mujoco.MjSpec.from_file(str(path))
    except ValueError as exc:
        raise ModelError(f"MuJoCo cannot load {path}: {exc}; {hint}") from None


def _stripped_urdf(path: Path) -> str:
    """The URDF text without mesh visuals/collisions, with the MuJoCo compiler flags set."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelError(f"URDF {path} is not valid XML ({exc}); fix the file") from None
    if root.tag != "robot":
        raise ModelError(f"{path} has root <{root.tag}>, not <robot>; pass a URDF file")
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for element in link.findall(tag):
                if element.find("geometry/mesh") is not None:
                    link.remove(element)
    mujoco_tag = root.find("mujoco")
    if mujoco_tag is None:
        mujoco_tag = ET.SubElement(root, "mujoco")
    compiler = mujoco_tag.find("compiler")
    if compiler is None:
        compiler = ET.SubElement(mujoco_tag, "compiler")
    compiler.attrib.update(_COMPILER_FLAGS)
    return ET.tostring(root, encoding="unicode")


def _add_link_capsules(spec: mujoco.MjSpec, radius: float) -> None:
    """A massless, non-colliding capsule from each body's origin to its child bodies' origins.

    Massless leaf children (pure frames such as ``tool0`` or ``panda_hand_tcp``) are skipped when
    the body has other children; capsules to the same point are drawn once.
    """
    for body in spec.bodies:
        if body.name == "world":
            continue
        children = list(body.bodies)
        solid = [c for c in children if c.mass > 0.0 or list(c.bodies)]
        ends: list[np.ndarray] = []
        for child in solid or children:
            end = np.asarray(child.pos, dtype=float)
            if np.linalg.norm(end) < _MIN_CAPSULE_LENGTH or any(np.allclose(end, e) for e in ends):
                continue
            ends.append(end)
            body.add_geom(
                name=f"{body.name}_capsule{len(ends) - 1}", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                fromto=[0.0, 0.0, 0.0, *end], size=[radius, 0.0, 0.0], contype=0,
                conaffinity=0, mass=0.0, rgba=[0.7, 0.7, 0.75, 1.0],
            )

"""Generate ``psm.urdf``: the Classic dVRK PSM with the Large Needle Driver, from its DH table.

Every number comes from ``/work/shared/reference/psm_kinematics.md`` (the facts sheet): the
modified (Craig) DH table, the joint limits, the dVRK trajectory velocity limits, the tool-tip
rotation and the 0.0102 m yaw-axis-to-jaw-tip offset. The URDF is committed; run

    python models/psm/make_psm_urdf.py          # rewrite models/psm/psm.urdf
    python models/psm/make_psm_urdf.py --check  # exit 1 if the committed file is stale

How a DH row becomes a URDF joint. A modified-DH link transform is
``Rx(alpha) Tx(a) Rz(theta0 + offset + q) Tz(d0 + offset)`` (revolute) or
``Rx(alpha) Tx(a) Rz(theta0 + offset) Tz(d0 + offset + q)`` (prismatic). Because ``Rz`` and
``Tz`` commute, the joint motion is always a rotation or translation along the child's own z
axis *after* the fixed part ``Rx(alpha) Tx(a) Rz(theta0 + offset) Tz(d0 + offset)``. That fixed
part is the joint ``<origin>`` (xyz + rpy with R = Rz(yaw) Ry(pitch) Rx(roll)), the axis is
``0 0 1``. All DH angles are multiples of pi/2, whose sines and cosines are taken exactly (0, +-1),
so the origins carry no 1e-17 noise; the numbers are printed with ``repr`` (the shortest string
that reads back as the same double: at most 17 significant digits, nothing rounded away).

The model has no meshes: primitive collision shapes (an 8.4 mm shaft, a wrist cylinder and two
jaw boxes) and small valid inertials, so that MuJoCo compiles it. The ``<mujoco>`` tag keeps the
fixed-joint links (``psm_control_point``, ``psm_tool_tip``) as MuJoCo bodies.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
URDF_PATH = HERE / "psm.urdf"

PI = math.pi
DEG = PI / 180.0


@dataclass(frozen=True)
class DHRow:
    """One modified-DH row plus the URDF joint it becomes (limits from the facts sheet)."""

    joint: str
    child: str
    kind: str  # "revolute" or "prismatic"
    alpha: float
    a: float
    theta0: float
    d0: float
    offset: float
    lower: float
    upper: float
    effort: float
    velocity: float


L_RCC = 0.4318  # RCM to the insertion stage at q3 = 0 (m)
L_TOOL = 0.4162  # instrument shaft length (m)
PITCH_TO_YAW = 0.0091  # wrist pitch axis to wrist yaw axis (m)
YAW_TO_TIP = 0.0102  # wrist yaw axis to the jaw tip (m)
SHAFT_RADIUS = 0.0042  # the 8.4 mm instrument shaft

DH_TABLE: tuple[DHRow, ...] = (
    DHRow("outer_yaw", "psm_yaw_link", "revolute", PI / 2, 0.0, 0.0, 0.0, PI / 2,
          -1.588, 1.588, 3.316, 90 * DEG),
    DHRow("outer_pitch", "psm_pitch_link", "revolute", -PI / 2, 0.0, 0.0, 0.0, -PI / 2,
          -0.925025, 0.925025, 3.316, 90 * DEG),
    DHRow("outer_insertion", "psm_insertion_link", "prismatic", PI / 2, 0.0, 0.0, 0.0, -L_RCC,
          0.0, 0.24, 9.878, 0.2),
    DHRow("outer_roll", "psm_roll_link", "revolute", 0.0, 0.0, 0.0, L_TOOL, 0.0,
          -4.53786, 4.53786, 0.33, 1080 * DEG),
    DHRow("outer_wrist_pitch", "psm_wrist_pitch_link", "revolute", -PI / 2, 0.0, 0.0, 0.0, -PI / 2,
          -1.39626, 1.39626, 0.25, 1080 * DEG),
    DHRow("outer_wrist_yaw", "psm_wrist_yaw_link", "revolute", -PI / 2, PITCH_TO_YAW, 0.0, 0.0,
          -PI / 2, -1.39626, 1.39626, 0.20, 1080 * DEG),
)
JAW_LIMITS = (-0.698132, 1.39626, 0.16, 1080 * DEG)  # lower, upper, effort, velocity

# dVRK ``tooltip_offset`` rotation, appended after DH frame 6 (translation zero).
TOOLTIP_ROTATION = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


def exact_cos_sin(angle: float) -> tuple[float, float]:
    """Cosine and sine, exact (0 or +-1) when ``angle`` is a multiple of pi/2."""
    quarter = angle / (PI / 2)
    k = round(quarter)
    if abs(quarter - k) < 1e-12:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[k % 4]
    return math.cos(angle), math.sin(angle)


def rot_x(angle: float) -> np.ndarray:
    c, s = exact_cos_sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = exact_cos_sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = exact_cos_sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def dh_fixed_part(row: DHRow) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation of ``Rx(alpha) Tx(a) Rz(theta0+offset) Tz(d0+offset)``.

    For a prismatic row the offset is a length (added to d), for a revolute one an angle.
    """
    theta = row.theta0 + (row.offset if row.kind == "revolute" else 0.0)
    d = row.d0 + (row.offset if row.kind == "prismatic" else 0.0)
    rx = rot_x(row.alpha)
    rotation = rx @ rot_z(theta)
    translation = rx @ np.array([row.a, 0.0, 0.0]) + rotation @ np.array([0.0, 0.0, d])
    return rotation, translation + 0.0  # "+ 0.0" turns -0.0 into 0.0


def rpy_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with ``r = Rz(yaw) Ry(pitch) Rx(roll)``; yaw = 0 at gimbal lock."""
    sin_pitch = -r[2, 0]
    if abs(abs(sin_pitch) - 1.0) < 1e-12:  # pitch = +-pi/2: only roll -+ yaw is defined
        pitch = math.copysign(PI / 2, sin_pitch)
        roll = math.atan2(sin_pitch * r[0, 1], r[1, 1])
        return roll + 0.0, pitch, 0.0
    pitch = math.asin(sin_pitch)
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll + 0.0, pitch + 0.0, yaw + 0.0


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def fmt(*values: float) -> str:
    """Space-separated shortest round-trip reprs (at most 17 significant digits, no rounding)."""
    return " ".join(repr(float(v)) for v in values)


def origin_xml(rotation: np.ndarray, translation: np.ndarray) -> str:
    rpy = rpy_from_rotation(rotation)
    if not np.allclose(rotation_from_rpy(*rpy), rotation, rtol=0.0, atol=1e-15):
        raise AssertionError(f"rpy {rpy} does not reproduce rotation\n{rotation}")
    return f'<origin xyz="{fmt(*translation)}" rpy="{fmt(*rpy)}"/>'


# --- links: inertials and collision primitives -------------------------------------------------


def box_inertia(mass: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return (mass * (sy**2 + sz**2) / 12, mass * (sx**2 + sz**2) / 12, mass * (sx**2 + sy**2) / 12)


def cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    side = mass * (3 * radius**2 + length**2) / 12
    return (side, side, mass * radius**2 / 2)


def sphere_inertia(mass: float, radius: float) -> tuple[float, float, float]:
    moment = 2 * mass * radius**2 / 5
    return (moment, moment, moment)


@dataclass(frozen=True)
class Shape:
    """A collision primitive in its link frame (the inertial sits on the first shape)."""

    xml: str  # e.g. '<box size="..."/>' or '<cylinder radius=".." length=".."/>'
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Link:
    name: str
    mass: float
    inertia: tuple[float, float, float]  # principal moments about the inertial frame
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    com_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shapes: tuple[Shape, ...] = ()


JAW_LENGTH = YAW_TO_TIP - 0.0015  # jaws run from 1.5 mm past the yaw axis to the tip
JAW_SIZE = (0.0016, JAW_LENGTH, 0.0024)  # thickness (x6), length (y6), width (z6, yaw axis)
JAW_CENTRE_Y = YAW_TO_TIP - JAW_LENGTH / 2
WRIST_LENGTH = PITCH_TO_YAW - 0.0045  # wrist cylinder from the pitch axis, stops short of yaw


def links() -> tuple[Link, ...]:
    """Every link of the model, root first. Frames: DH frame i for the joint-i child."""
    box_jaw = f'<box size="{fmt(*JAW_SIZE)}"/>'
    along_x = (0.0, PI / 2, 0.0)  # Ry(pi/2) turns a z-aligned cylinder onto x
    return (
        Link("psm_base", 0.3, sphere_inertia(0.3, 0.02)),
        Link("psm_yaw_link", 0.3, sphere_inertia(0.3, 0.02)),
        Link("psm_pitch_link", 0.3, sphere_inertia(0.3, 0.02)),
        # tool housing (sterile adapter) behind the proximal end of the shaft, along -z3
        Link("psm_insertion_link", 0.2, box_inertia(0.2, 0.04, 0.04, 0.05), (0.0, 0.0, -0.025),
             shapes=(Shape('<box size="0.04 0.04 0.05"/>', (0.0, 0.0, -0.025)),)),
        # the shaft: from frame 3 (z4 = -L_TOOL) to the wrist pitch axis (frame 4 origin)
        Link("psm_roll_link", 0.1, cylinder_inertia(0.1, SHAFT_RADIUS, L_TOOL),
             (0.0, 0.0, -L_TOOL / 2),
             shapes=(Shape(f'<cylinder radius="{SHAFT_RADIUS}" length="{L_TOOL}"/>',
                           (0.0, 0.0, -L_TOOL / 2)),)),
        # the wrist: a short cylinder along x5 (the shaft direction at q5 = 0)
        Link("psm_wrist_pitch_link", 0.02, cylinder_inertia(0.02, SHAFT_RADIUS, WRIST_LENGTH),
             (WRIST_LENGTH / 2, 0.0, 0.0), along_x,
             shapes=(Shape(f'<cylinder radius="{SHAFT_RADIUS}" length="{fmt(WRIST_LENGTH)}"/>',
                           (WRIST_LENGTH / 2, 0.0, 0.0), along_x),)),
        # lower jaw, fixed to the yaw link (+x6 side); the tips meet on y6 at 0.0102 m
        Link("psm_wrist_yaw_link", 0.02, box_inertia(0.02, *JAW_SIZE),
             (JAW_SIZE[0] / 2, JAW_CENTRE_Y, 0.0),
             shapes=(Shape(box_jaw, (JAW_SIZE[0] / 2, JAW_CENTRE_Y, 0.0)),)),
        # upper jaw on the jaw joint (-x6 side): a positive jaw angle opens it
        Link("psm_jaw_link", 0.02, box_inertia(0.02, *JAW_SIZE),
             (-JAW_SIZE[0] / 2, JAW_CENTRE_Y, 0.0),
             shapes=(Shape(box_jaw, (-JAW_SIZE[0] / 2, JAW_CENTRE_Y, 0.0)),)),
        Link("psm_control_point", 0.01, sphere_inertia(0.01, 0.002)),
        Link("psm_tool_tip", 0.01, sphere_inertia(0.01, 0.002)),
    )


def link_xml(link: Link) -> str:
    ixx, iyy, izz = (fmt(v) for v in link.inertia)
    lines = [
        f'  <link name="{link.name}">',
        "    <inertial>",
        f'      <origin xyz="{fmt(*link.com)}" rpy="{fmt(*link.com_rpy)}"/>',
        f'      <mass value="{fmt(link.mass)}"/>',
        f'      <inertia ixx="{ixx}" ixy="0" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>',
        "    </inertial>",
    ]
    for shape in link.shapes:
        lines += [
            "    <collision>",
            f'      <origin xyz="{fmt(*shape.xyz)}" rpy="{fmt(*shape.rpy)}"/>',
            f"      <geometry>{shape.xml}</geometry>",
            "    </collision>",
        ]
    lines.append("  </link>")
    return "\n".join(lines)


def joint_xml(name: str, kind: str, parent: str, child: str, origin: str,
              limits: tuple[float, float, float, float] | None = None) -> str:
    lines = [
        f'  <joint name="{name}" type="{kind}">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
        f"    {origin}",
    ]
    if limits is not None:
        lower, upper, effort, velocity = (fmt(v) for v in limits)
        lines += [
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="{velocity}"/>',
        ]
    lines.append("  </joint>")
    return "\n".join(lines)


def build_urdf() -> str:
    """The full URDF text."""
    identity, zero = np.eye(3), np.zeros(3)
    parts = [
        '<?xml version="1.0"?>',
        "<!-- GENERATED by models/psm/make_psm_urdf.py from the dVRK PSM facts sheet; do not edit."
        " -->",
        '<robot name="psm">',
        "  <!-- Classic dVRK PSM, Large Needle Driver (400006). Base psm_base = the RCM frame. -->",
        "  <mujoco>",
        '    <compiler fusestatic="false" discardvisual="true" balanceinertia="true"/>',
        "  </mujoco>",
    ]
    parts += [link_xml(link) for link in links()]
    parent = "psm_base"
    for row in DH_TABLE:
        rotation, translation = dh_fixed_part(row)
        limits = (row.lower, row.upper, row.effort, row.velocity)
        parts.append(joint_xml(row.joint, row.kind, parent, row.child,
                               origin_xml(rotation, translation), limits))
        parent = row.child
    # parent is now the wrist-yaw link (DH frame 6)
    parts.append(joint_xml("psm_control_point_joint", "fixed", parent, "psm_control_point",
                           origin_xml(TOOLTIP_ROTATION, zero)))
    # the control point's +z is +y6: the jaw tip lies YAW_TO_TIP further along it
    parts.append(joint_xml("psm_tool_tip_joint", "fixed", "psm_control_point", "psm_tool_tip",
                           origin_xml(identity, np.array([0.0, 0.0, YAW_TO_TIP]))))
    parts.append(joint_xml("jaw", "revolute", parent, "psm_jaw_link",
                           origin_xml(identity, zero), JAW_LIMITS))
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="do not write; exit 1 if psm.urdf differs from the generated text")
    parser.add_argument("--output", type=Path, default=URDF_PATH, help="where to write the URDF")
    args = parser.parse_args(argv)
    text = build_urdf()
    if args.check:
        current = args.output.read_text() if args.output.exists() else ""
        if current != text:
            print(f"{args.output} is stale: run {Path(__file__).name}", file=sys.stderr)
            return 1
        print(f"{args.output} is up to date")
        return 0
    args.output.write_text(text)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Tool-tip kinematics and differential inverse kinematics of serial arms, over Pinocchio.

A :class:`Manipulator` wraps a Pinocchio model reduced to its controlled arm joints (every other
joint, such as the PSM jaw or the Panda fingers, is locked at a fixed value). It gives the pose
of a *control* frame, the position of a *tip* frame, their Jacobians in base-frame axes, and a
damped-least-squares velocity IK that respects joint position and velocity limits.

Three embodiments are catalogued: the dVRK PSM (``models/psm/psm.urdf``, base = the RCM frame)
and, through ``example-robot-data``, the UR5 and the Franka Panda::

    arm = load_embodiment("psm")
    tip, jac = arm.tip_kinematics(arm.home)
    qdot = arm.ik_velocity(arm.home, np.array([0.01, 0.0, 0.0]), dt=0.02)
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from safectrl._paths import models_dir
from safectrl.errors import ActionError, ConfigError, ModelError

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_RANK_TOL = 1e-12  # singular values below this (relative) span the null space
_FAST_DET_TOL = 1e-9  # closed-form DLS when det(J J^T) > this * (trace / 3)^3, else the SVD
_AT_LIMIT = 1e-6  # a joint allowed less than this fraction of its speed outward is "at" its limit


def _readonly(values: Sequence[float] | np.ndarray) -> np.ndarray:
    array = np.array(values, dtype=np.float64)
    array.flags.writeable = False
    return array


def _max_scale(step: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Largest ``s`` in [0, 1] with ``lo <= s * step <= hi`` (for ``lo <= 0 <= hi``).

    A plain loop: for the 6 or 7 joints of an arm it is several times faster than numpy.
    """
    s = 1.0
    for x, low, high in zip(step.tolist(), lo.tolist(), hi.tolist()):
        if x > 0.0:
            if x * s > high:
                s = high / x
        elif x < 0.0 and x * s < low:
            s = low / x
    return max(0.0, s)


class Manipulator:
    """A serial arm over a Pinocchio model: tool-tip kinematics and differential IK.

    Args:
        name: a label used in error messages.
        urdf_path: the URDF the model was built from (for MuJoCo, see :mod:`safectrl.envs.mjcf`).
        model: the full Pinocchio model; joints not in ``joint_names`` are locked.
        joint_names: the controlled 1-DoF arm joints, in kinematic-tree order.
        control_frame: frame whose pose :meth:`forward` returns (the dVRK control point).
        tip_frame: frame whose position :meth:`tip_position` returns (the jaw tip).
        home: an in-limit configuration of the arm joints (the posture target of the IK).
        locked: values of the locked joints (1-DoF joints only); unlisted ones sit at neutral.

    The attribute ``model`` is the *reduced* model (``model.nq == n``); ``joint_limits`` and
    ``velocity_limits`` come from the URDF. All array attributes are read-only. Each instance
    owns one ``pin.Data`` workspace: share an instance between threads only with a lock.
    """

    def __init__(
        self,
        name: str,
        urdf_path: Path,
        model: pin.Model,
        *,
        joint_names: Sequence[str],
        control_frame: str,
        tip_frame: str,
        home: Sequence[float],
        locked: Mapping[str, float] | None = None,
    ) -> None:
        self.name = name
        self.urdf_path = Path(urdf_path)
        self.model = _reduce(name, model, tuple(joint_names), dict(locked or {}))
        self.joint_names: tuple[str, ...] = tuple(self.model.names[1:])
        if self.joint_names != tuple(joint_names):
            raise ModelError(
                f"{name}: arm joints {tuple(joint_names)} are not in kinematic-tree order; "
                f"give them as {self.joint_names}"
            )
        self.n = len(self.joint_names)
        self.control_frame, self.tip_frame = control_frame, tip_frame
        self._frame_ids = {
            "control": self._frame_id(control_frame), "tip": self._frame_id(tip_frame)
        }
        lower = self.model.lowerPositionLimit
        upper = self.model.upperPositionLimit
        velocity = self.model.velocityLimit
        bad = ~(np.isfinite(lower) & np.isfinite(upper) & (lower < upper))
        bad |= ~(np.isfinite(velocity) & (velocity > 0.0))
        if bad.any():
            joints = [j for j, b in zip(self.joint_names, bad) if b]
            raise ModelError(
                f"{name}: joints {joints} have no finite position range or positive velocity "
                f"limit in {self.urdf_path}; add <limit lower upper velocity> to their URDF joints"
            )
        self.joint_limits = (_readonly(lower), _readonly(upper))
        self.velocity_limits = _readonly(velocity)
        self.home = _readonly(home)
        if self.home.shape != (self.n,) or not (
            np.all(self.home >= lower) and np.all(self.home <= upper)
        ):
            raise ModelError(
                f"{name}: home {tuple(home)} must have {self.n} values inside the joint limits "
                f"[{lower.tolist()}, {upper.tolist()}]; pick an in-limit home"
            )
        # ik_velocity's joint-velocity box: (limits - q) / dt clipped to [-vmax, 0] and [0, vmax]
        zeros = np.zeros(self.n)
        self._position_box = np.stack([lower, upper])
        self._speed_box_min = np.stack([-velocity, zeros])
        self._speed_box_max = np.stack([zeros, velocity])
        self._stuck_speed = _AT_LIMIT * velocity
        self._make_workspace()

    def _make_workspace(self) -> None:
        """The pin.Data workspace and a view of the tip position inside it (no copy per call)."""
        self._data = self.model.createData()
        self._tip_translation = self._data.oMf[self._frame_ids["tip"]].translation

    def __getstate__(self) -> dict[str, object]:
        # the view would survive a copy or pickle as a stale array: rebuild it instead
        state = self.__dict__.copy()
        del state["_data"], state["_tip_translation"]
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._make_workspace()

    def __repr__(self) -> str:
        return (
            f"Manipulator({self.name!r}, joints={self.joint_names}, "
            f"control={self.control_frame!r}, tip={self.tip_frame!r})"
        )

    # --- kinematics ------------------------------------------------------------------------

    def forward(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """4x4 homogeneous pose of the control frame in the base frame."""
        pin.forwardKinematics(self.model, self._data, self._check_q(q))
        placement = pin.updateFramePlacement(self.model, self._data, self._frame_ids["control"])
        return placement.homogeneous

    def tip_position(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """(3,) position of the tip frame (the PSM jaw tip) in the base frame."""
        pin.forwardKinematics(self.model, self._data, self._check_q(q))
        placement = pin.updateFramePlacement(self.model, self._data, self._frame_ids["tip"])
        return placement.translation.copy()

    def jacobian(self, q: Sequence[float] | np.ndarray, frame: str = "control") -> np.ndarray:
        """6 x n Jacobian of ``frame`` ("control" or "tip"): linear rows first, base-frame axes.

        The linear rows are the velocity of the frame origin (pin.LOCAL_WORLD_ALIGNED).
        """
        if frame not in self._frame_ids:
            raise ModelError(f"{self.name}: frame {frame!r} is unknown; use 'control' or 'tip'")
        return pin.computeFrameJacobian(
            self.model, self._data, self._check_q(q), self._frame_ids[frame], _LWA
        )

    def tip_kinematics(self, q: Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) and tip linear Jacobian (3 x n) from one kinematics pass.

        The hot path of every control step: one Pinocchio call (which also updates the tip
        placement), a copy of the position, and the linear rows of the fresh Jacobian.
        """
        jac = pin.computeFrameJacobian(
            self.model, self._data, self._check_q(q), self._frame_ids["tip"], _LWA
        )
        return self._tip_translation.copy(), jac[:3]

    # --- differential IK -------------------------------------------------------------------

    def ik_velocity(
        self,
        q: Sequence[float] | np.ndarray,
        v_tip: Sequence[float] | np.ndarray,
        dt: float,
        *,
        damping: float = 1e-4,
        posture_gain: float = 1.0,
    ) -> np.ndarray:
        """Joint velocities (n,) that move the tip with linear velocity ``v_tip`` (3,) for ``dt``.

        Method (J is the 3 x n tip Jacobian, from SVD ``J = U S V^T``):

        1. Task: damped least squares ``qdot_task = V S (S^2 + damping^2)^-1 U^T v_tip``.
           ``damping`` (in the Jacobian's units, m/rad) only matters along directions whose
           singular value is comparable to it; elsewhere ``J qdot_task = v_tip``.
        2. Posture: ``posture_gain * (home - q)`` projected onto the exact null space of J
           (so it never disturbs the tip), keeping the redundant joints (PSM wrist) tidy.
        3. Limits: each joint must satisfy ``|qdot| <= velocity_limit`` and
           ``lower <= q + qdot * dt <= upper``. When a limit binds, the task velocity is scaled
           down as a whole by one factor ``s`` in [0, 1] (never clipped per joint), so the tip
           still moves along ``v_tip``, only slower; the posture term is then scaled by its own
           factor into the room left, so it never slows the task.
        4. A joint already *at* a limit that the task pushes against would force ``s = 0`` and
           freeze the arm: it is locked instead (qdot = 0) and the task re-solved on the others.

        A ``q`` outside its limits (as MuJoCo's soft limits allow) is never pushed further out;
        it may move back in. The guarantees hold up to floating-point rounding.
        """
        q = self._check_q(q)
        v = _check_vector(self.name, "v_tip", v_tip, 3)
        dt = _check_positive_time(self.name, dt)
        if not (math.isfinite(damping) and damping >= 0.0):
            raise ConfigError(f"{self.name}: damping must be finite and >= 0, got {damping!r}")
        if not (math.isfinite(posture_gain) and posture_gain >= 0.0):
            raise ConfigError(
                f"{self.name}: posture_gain must be finite and >= 0, got {posture_gain!r}"
            )
        jac = pin.computeFrameJacobian(self.model, self._data, q, self._frame_ids["tip"], _LWA)[:3]
        # the box of allowed joint velocities: rows lo, hi, with lo <= 0 <= hi
        box = (self._position_box - q) / dt
        lo, hi = np.minimum(np.maximum(box, self._speed_box_min), self._speed_box_max)
        posture = posture_gain * (self.home - q)
        task, null = _dls_with_posture(jac, v, posture, damping)
        scale = _max_scale(task, lo, hi)
        if scale < 1.0:  # lock the joints stuck at a limit the task pushes against, re-solve
            free = np.ones(self.n, dtype=bool)
            for _ in range(self.n):
                stuck = ((task > hi) & (hi <= self._stuck_speed)) | (
                    (task < lo) & (lo >= -self._stuck_speed)
                )
                if not stuck.any():
                    break
                free &= ~stuck
                task, null = np.zeros(self.n), np.zeros(self.n)
                if free.any():
                    task[free], null[free] = _dls_with_posture(
                        jac[:, free], v, posture[free], damping
                    )
            scale = _max_scale(task, lo, hi)
        task *= scale
        return task + _max_scale(null, lo - task, hi - task) * null

    # --- helpers ---------------------------------------------------------------------------

    def _check_q(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        return _check_vector(self.name, "q", q, self.n)

    def _frame_id(self, frame: str) -> int:
        if not self.model.existFrame(frame):
            names = [f.name for f in self.model.frames]
            raise ModelError(
                f"{self.name}: frame {frame!r} is not in {self.urdf_path}; frames are {names}"
            )
        return self.model.getFrameId(frame)


def _check_vector(owner: str, what: str, value: object, size: int) -> np.ndarray:
    """``value`` as a float64 (size,) array, or ActionError naming the input and the fix."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionError(
            f"{owner}: {what} must be {size} numbers, got {value!r} ({exc})"
        ) from None
    if array.shape != (size,):
        raise ActionError(f"{owner}: {what} has shape {array.shape}; pass a ({size},) array")
    if not np.isfinite(array).all():
        raise ActionError(f"{owner}: {what} = {array.tolist()} is not finite; pass finite values")
    return array


def _check_positive_time(owner: str, dt: object) -> float:
    try:
        value = float(dt)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        value = math.nan
    if not (math.isfinite(value) and value > 0.0):
        raise ActionError(f"{owner}: dt must be a finite positive time step (s), got {dt!r}")
    return value


def _dls_with_posture(
    jac: np.ndarray, v: np.ndarray, posture: np.ndarray, damping: float
) -> tuple[np.ndarray, np.ndarray]:
    """Damped-least-squares task velocity and the posture velocity projected into null(J).

    With a well-conditioned 3 x n Jacobian (the usual case) both come from the closed-form
    inverses of the 3 x 3 matrices ``J J^T + damping^2 I`` and ``J J^T``; near a singularity
    (or for other shapes) from the SVD, which handles rank loss. ``_dls_svd`` is the reference
    the closed form is tested against.
    """
    if jac.shape[0] == 3:
        m = jac @ jac.T
        (a, b, c), (_, d, e), (_, _, f) = m.tolist()
        det = _det_sym3(a, b, c, d, e, f)
        scale = (a + d + f) / 3.0
        if scale > 0.0 and det > _FAST_DET_TOL * scale**3:
            lam = damping * damping
            damped = _inv_sym3(a + lam, b, c, d + lam, e, f + lam)
            task = jac.T @ (damped @ v)
            null = posture - jac.T @ (_inv_sym3(a, b, c, d, e, f) @ (jac @ posture))
            return task, null
    return _dls_svd(jac, v, posture, damping)


def _det_sym3(a: float, b: float, c: float, d: float, e: float, f: float) -> float:
    """Determinant of the symmetric matrix [[a, b, c], [b, d, e], [c, e, f]]."""
    return a * (d * f - e * e) + b * (c * e - b * f) + c * (b * e - c * d)


def _inv_sym3(a: float, b: float, c: float, d: float, e: float, f: float) -> np.ndarray:
    """Inverse of the symmetric matrix [[a, b, c], [b, d, e], [c, e, f]] by its cofactors."""
    c11, c12, c13 = d * f - e * e, c * e - b * f, b * e - c * d
    c22, c23, c33 = a * f - c * c, b * c - a * e, a * d - b * b
    inv_det = 1.0 / (a * c11 + b * c12 + c * c13)
    return np.array(((c11, c12, c13), (c12, c22, c23), (c13, c23, c33))) * inv_det


def _dls_svd(
    jac: np.ndarray, v: np.ndarray, posture: np.ndarray, damping: float
) -> tuple[np.ndarray, np.ndarray]:
    """The SVD route: exact rank handling, the slow and obviously correct reference."""
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    rank = int(np.count_nonzero(s > _RANK_TOL * max(float(s[0]), 1.0))) if s.size else 0
    u, s, vt = u[:, :rank], s[:rank], vt[:rank]
    task = vt.T @ (s / (s * s + damping * damping) * (u.T @ v))
    null = posture - vt.T @ (vt @ posture)
    return task, null


def _reduce(
    name: str, model: pin.Model, arm: tuple[str, ...], locked: dict[str, float]
) -> pin.Model:
    """``model`` with every joint but ``arm`` locked (at ``locked`` values, else neutral)."""
    joint_names = list(model.names[1:])
    for joint in (*arm, *locked):
        if not model.existJointName(joint):
            raise ModelError(
                f"{name}: joint {joint!r} is not in the model; joints are {joint_names}"
            )
    for joint in arm:
        jmodel = model.joints[model.getJointId(joint)]
        if jmodel.nq != 1 or jmodel.nv != 1:
            raise ModelError(
                f"{name}: arm joint {joint!r} has nq={jmodel.nq}, nv={jmodel.nv}; only 1-DoF "
                "revolute or prismatic joints with limits are supported (not continuous ones)"
            )
    q_ref = pin.neutral(model)
    for joint, value in locked.items():
        jmodel = model.joints[model.getJointId(joint)]
        if jmodel.nq != 1:
            raise ModelError(f"{name}: locked joint {joint!r} is not 1-DoF; leave it at neutral")
        q_ref[jmodel.idx_q] = value
    to_lock = [model.getJointId(j) for j in joint_names if j not in arm]
    return pin.buildReducedModel(model, to_lock, q_ref) if to_lock else pin.Model(model)


# --- the catalogue ---------------------------------------------------------------------------

PSM_ARM_JOINTS = (
    "outer_yaw", "outer_pitch", "outer_insertion", "outer_roll", "outer_wrist_pitch",
    "outer_wrist_yaw",
)
PSM_HOME = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)  # dVRK home: the control point 0.1135 m below the RCM


def psm_urdf_path() -> Path:
    """Path of the committed PSM URDF (regenerate with ``python models/psm/make_psm_urdf.py``)."""
    return models_dir() / "psm" / "psm.urdf"


def PSM() -> Manipulator:  # noqa: N802 (a constructor-like factory)
    """The Classic dVRK PSM with the Large Needle Driver; base frame = RCM, jaw held at 0."""
    path = psm_urdf_path()
    if not path.is_file():
        raise ModelError(f"PSM URDF {path} is missing; run python models/psm/make_psm_urdf.py")
    model = pin.buildModelFromUrdf(str(path))
    return Manipulator(
        "psm", path, model, joint_names=PSM_ARM_JOINTS, control_frame="psm_control_point",
        tip_frame="psm_tool_tip", home=PSM_HOME, locked={"jaw": 0.0},
    )


@dataclass(frozen=True)
class _ErdArm:
    """How to make a Manipulator from an example-robot-data model."""

    joints: tuple[str, ...]
    frame: str  # control frame = tip frame
    home: tuple[float, ...]
    locked: Mapping[str, float] = field(default_factory=dict)


_PI = math.pi
_ERD_ARMS: dict[str, _ErdArm] = {
    # tool0: the ROS-Industrial flange frame (z out of the flange); home: upper arm up,
    # forearm forward, tool pointing down (well away from the stretched-out singular q = 0)
    "ur5": _ErdArm(
        ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
         "wrist_2_joint", "wrist_3_joint"),
        "tool0", (0.0, -_PI / 2, _PI / 2, -_PI / 2, -_PI / 2, 0.0),
    ),
    # panda_hand_tcp: between the fingertips, 0.1034 m past the hand; home: Franka's "ready" pose
    "panda": _ErdArm(
        tuple(f"panda_joint{i}" for i in range(1, 8)),
        "panda_hand_tcp", (0.0, -_PI / 4, 0.0, -3 * _PI / 4, 0.0, _PI / 2, _PI / 4),
        {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0},
    ),
}


@functools.lru_cache(maxsize=None)
def _load_erd(name: str) -> tuple[Path, pin.Model]:
    """URDF path and model from example-robot-data (cached: loading parses meshes)."""
    try:
        import example_robot_data
    except ImportError as exc:
        raise ModelError(
            f"robot {name!r} needs example-robot-data ({exc}); "
            "pip install example-robot-data-loaders"
        ) from None
    robot = example_robot_data.load(name)
    return Path(robot.urdf), robot.model


def from_example_robot_data(name: str) -> Manipulator:
    """A catalogued example-robot-data arm ("ur5" or "panda"); control = tip frame."""
    if name not in _ERD_ARMS:
        raise ModelError(
            f"example-robot-data arm {name!r} is not catalogued; valid names: {sorted(_ERD_ARMS)}"
        )
    spec = _ERD_ARMS[name]
    path, model = _load_erd(name)
    return Manipulator(
        name, path, model, joint_names=spec.joints, control_frame=spec.frame,
        tip_frame=spec.frame, home=spec.home, locked=spec.locked,
    )


EMBODIMENTS: dict[str, Callable[[], Manipulator]] = {
    "psm": PSM,
    "ur5": lambda: from_example_robot_data("ur5"),
    "panda": lambda: from_example_robot_data("panda"),
}


def load_embodiment(name: str) -> Manipulator:
    """A fresh Manipulator for ``name`` ("psm", "ur5" or "panda")."""
    if not isinstance(name, str) or name not in EMBODIMENTS:
        raise ModelError(f"unknown embodiment {name!r}; valid names: {sorted(EMBODIMENTS)}")
    return EMBODIMENTS[name]()

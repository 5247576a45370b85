"""What carries the tool tip in the MuJoCo scene: a bare tool-tip body, or a robot arm.

Both take the same command each control step: *be at* ``p_des`` (robot frame, metres) at the end
of it. The environment turns an action into ``p_des``; the embodiment turns ``p_des`` into motion:

- :class:`PointEmbodiment`: a tool-tip body on slide joints (2 or 3), gravity-compensated, whose
  joint velocity is set to ``(p_des - p) / dt`` and then simulated; fast.
- :class:`RobotEmbodiment`: a Pinocchio-modelled arm (the PSM, or a UR5 / Panda from
  example-robot-data) loaded into the scene from its URDF, with stiff joint position servos.
  Each control step the differential IK of :class:`~safectrl.kinematics.Manipulator` (damped
  least squares within joint position and velocity limits) turns the tool-tip velocity into joint
  velocities, integrated into the servo set-points, and MuJoCo simulates the arm for the step.
"""

from __future__ import annotations

import mujoco
import numpy as np

from safectrl.errors import ModelError
from safectrl.envs.scene import Frame

TIP_BODY_POINT = "tool_tip"


class PointEmbodiment:
    """A tool-tip body on ``dim`` slide joints: the fast embodiment.

    The body sits at the task frame's origin and its joints measure ``scale * p``, so the task
    point is ``qpos / scale``. Gravity is compensated and nothing touches it, so setting the joint
    velocity to ``(p_des - p) / dt`` and simulating the step lands it on ``p_des``.
    """

    name = "point"
    exact = True  # ends every step exactly where commanded

    def __init__(self, frame: Frame, substeps: int) -> None:
        self.frame = frame
        self.dim = frame.dim
        self.substeps = substeps
        self.tip_body = TIP_BODY_POINT

    def base_spec(self) -> None:
        """The point needs no model file: the scene starts empty."""
        return None

    def add_to(self, spec: mujoco.MjSpec, radius: float) -> None:
        body = spec.worldbody.add_body(name=TIP_BODY_POINT, pos=self.frame.origin)
        body.gravcomp = 1.0
        for axis, name in zip(np.eye(3)[: self.dim], "xyz"):
            body.add_joint(name=f"tip_{name}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
        geom = body.add_geom(name="tool_tip", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0],
                             rgba=[0.1, 0.3, 0.9, 1.0], mass=1.0)
        geom.contype = 0
        geom.conaffinity = 0

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        qadr = int(model.jnt_qposadr[model.joint("tip_x").id])
        vadr = int(model.jnt_dofadr[model.joint("tip_x").id])
        # Views into MjData's memory, made once: slide joints of one body are contiguous.
        self._qpos = data.qpos[qadr:qadr + self.dim]
        self._qvel = data.qvel[vadr:vadr + self.dim]
        self._scale = self.frame.scale
        self._inv_scale = 1.0 / self.frame.scale

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, p: np.ndarray) -> None:
        self._qpos[:] = self._scale * np.asarray(p)
        self._qvel[:] = 0.0

    def step(self, model: mujoco.MjModel, data: mujoco.MjData, p_des: np.ndarray, dt: float) -> None:
        np.subtract(self._scale * p_des, self._qpos, out=self._qvel)
        self._qvel *= 1.0 / dt
        mujoco.mj_step(model, data, self.substeps)

    def tip(self, data: mujoco.MjData) -> np.ndarray:
        """Tool-tip position in task units (a fresh array)."""
        return self._qpos * self._inv_scale


class RobotEmbodiment:
    """A Pinocchio arm in the MuJoCo scene, driven by differential IK and joint position servos."""

    #: Servo bandwidth (rad/s), the same for every joint: each joint's gains are scaled by its
    #: inertia (the mass-matrix diagonal at home, plus the armature): ``kp = I w^2, kv = 2 I w``.
    #: The set-point leads by ``qdot * kv / kp`` so a ramp is tracked without lag.
    omega = 120.0
    #: Rotor inertia added to each joint (kg m^2 or kg): regularises the PSM's tiny wrist links.
    armature = 1e-4

    exact = False  # servo-driven: ends each step near, not exactly at, the command

    def __init__(self, name: str, frame: Frame, substeps: int) -> None:
        from safectrl.envs.kinematics import load_embodiment  # Pinocchio: loaded only for robots

        self.frame = frame
        self.name = name
        self.kin = load_embodiment(name)
        self.substeps = substeps
        self.tip_body = self.kin.tip_frame
        self._lead = 2.0 / self.omega  # kv / kp

    def base_spec(self) -> mujoco.MjSpec:
        """The robot's URDF compiled by MuJoCo: the scene is built on it (base frame = world).

        The same file Pinocchio loads, so both engines see one model.
        """
        from safectrl.envs.mjcf import urdf_to_mjspec

        return urdf_to_mjspec(self.kin.urdf_path, strip_meshes=self.name != "psm")

    def add_to(self, spec: mujoco.MjSpec, radius: float) -> None:
        names = set(self.kin.joint_names)
        for body in spec.bodies[1:]:
            if body.name in ("target", "tissue"):
                continue
            body.gravcomp = 1.0
            for geom in body.geoms:
                if geom.name != "tissue":
                    geom.contype = 0
                    geom.conaffinity = 0
        for joint in spec.joints:
            if joint.name in names or joint.name == "jaw":
                joint.armature = self.armature
        held = [j.name for j in spec.joints if j.name not in names and j.name != "tissue_free"]
        for prefix, jname in [("servo", n) for n in self.kin.joint_names] + [("hold", n) for n in held]:
            act = spec.add_actuator(name=f"{prefix}_{jname}", target=jname, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            act.set_to_position(kp=1.0, kv=0.0)  # gains set in bind(), from the compiled inertia
        tip = spec.body(self.tip_body)
        if tip is None:
            raise ModelError(f"the {self.name} model has no body {self.tip_body!r} in MuJoCo; keep fixed links "
                             "(fusestatic=false)")
        marker = tip.add_geom(name="tool_tip", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[radius, 0, 0],
                              rgba=[0.1, 0.3, 0.9, 1.0], mass=0.0)
        marker.contype = 0
        marker.conaffinity = 0

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._qpos = np.array([model.jnt_qposadr[model.joint(n).id] for n in self.kin.joint_names])
        self._qvel = np.array([model.jnt_dofadr[model.joint(n).id] for n in self.kin.joint_names])
        self._act = np.array([model.actuator(f"servo_{n}").id for n in self.kin.joint_names])
        self._tip_id = model.body(self.tip_body).id
        self._set_servo_gains(model)

    def _set_servo_gains(self, model: mujoco.MjModel) -> None:
        """kp = I w^2 and kv = 2 I w per joint, I the joint's inertia at home (critically damped)."""
        data = mujoco.MjData(model)
        data.qpos[self._qpos] = self.kin.home
        mujoco.mj_forward(model, data)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, data, full)
        for act in range(model.nu):
            dof = model.jnt_dofadr[model.actuator_trnid[act, 0]]
            inertia = full[dof, dof]  # includes the armature
            kp, kv = inertia * self.omega**2, 2.0 * inertia * self.omega
            model.actuator_gainprm[act, 0] = kp
            model.actuator_biasprm[act, :3] = (0.0, -kp, -kv)

    def solve_position(self, p: np.ndarray, q0: np.ndarray | None = None, iterations: int = 200) -> np.ndarray:
        """Joint positions that put the tool tip at ``p`` (robot frame), by iterated DLS from home."""
        q = self.kin.home.copy() if q0 is None else q0.copy()
        for _ in range(iterations):
            tip, _ = self.kin.tip_kinematics(q)
            err = p - tip
            if np.linalg.norm(err) < 1e-10:
                break
            q = q + self.kin.ik_velocity(q, err / 0.1, 0.1) * 0.1
        return q

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, p: np.ndarray) -> None:
        q = self.solve_position(self.frame.to_robot(p))
        data.qpos[self._qpos] = q
        data.qvel[self._qvel] = 0.0
        data.ctrl[:] = 0.0
        data.ctrl[self._act] = q

    def step(self, model: mujoco.MjModel, data: mujoco.MjData, p_des: np.ndarray, dt: float) -> None:
        q = data.qpos[self._qpos]
        tip = data.xpos[self._tip_id]
        qdot = self.kin.ik_velocity(q, (self.frame.to_robot(p_des) - tip) * (1.0 / dt), dt)
        data.ctrl[self._act] = q + qdot * (dt + self._lead)
        mujoco.mj_step(model, data, self.substeps)
        mujoco.mj_kinematics(model, data)  # mj_step leaves xpos at the pre-integration state

    def tip(self, data: mujoco.MjData) -> np.ndarray:
        """Tool-tip position in task units."""
        return self.frame.to_task(data.xpos[self._tip_id])

    def tip_robot(self, data: mujoco.MjData) -> np.ndarray:
        """Tool-tip position in the robot frame (metres)."""
        return data.xpos[self._tip_id].copy()

    def joint_positions(self, data: mujoco.MjData) -> np.ndarray:
        return data.qpos[self._qpos].copy()


def make_embodiment(name: str, frame: Frame, substeps: int) -> PointEmbodiment | RobotEmbodiment:
    if name == "point":
        return PointEmbodiment(frame, substeps)
    return RobotEmbodiment(name, frame, substeps)

"""Kinematics of the PSM, UR5 and Panda: facts-sheet poses, Pinocchio vs MuJoCo, Jacobians, IK."""

from __future__ import annotations

import copy
import math
import pickle
import runpy

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from safectrl._paths import models_dir
from safectrl.errors import ActionError, ConfigError, ModelError
from safectrl.envs.kinematics import Manipulator, from_example_robot_data, load_embodiment
from safectrl.envs.mjcf import mujoco_joint_dof_indices, mujoco_joint_qpos_indices, urdf_to_mjspec

PI = math.pi
ARMS = ("psm", "ur5", "panda")


@pytest.fixture(scope="module")
def psm() -> Manipulator:
    return load_embodiment("psm")


@pytest.fixture(scope="module", params=ARMS)
def arm(request: pytest.FixtureRequest) -> Manipulator:
    return load_embodiment(request.param)


def random_configurations(arm: Manipulator, count: int, seed: int = 0) -> np.ndarray:
    lower, upper = arm.joint_limits
    return np.random.default_rng(seed).uniform(lower, upper, size=(count, arm.n))


# --- the PSM against the facts sheet ---------------------------------------------------------

REFERENCE_POSES = [
    ((0, 0, 0, 0, 0, 0), (0, 0, 0.0065)),
    ((0, 0, 0.12, 0, 0, 0), (0, 0, -0.1135)),
    ((-PI / 6, 0, 0.12, 0, 0, 0), (-0.05675, 0, -0.098294)),
    ((-PI / 3, PI / 18, 0.10, PI / 4, 0, 0), (-0.079743, -0.016236, -0.046040)),
    ((-PI / 3, PI / 18, 0.10, PI / 4, PI / 6, PI / 12), (-0.079828, -0.019193, -0.042374)),
]


@pytest.mark.parametrize(("q", "position"), REFERENCE_POSES)
def test_psm_reference_poses(psm: Manipulator, q: tuple, position: tuple) -> None:
    np.testing.assert_allclose(psm.forward(np.array(q, float))[:3, 3], position, atol=2e-6, rtol=0)


def test_psm_rotation_at_zero(psm: Manipulator) -> None:
    rotation = psm.forward(np.zeros(6))[:3, :3]
    np.testing.assert_allclose(rotation, [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)


def test_psm_ik_reference(psm: Manipulator) -> None:
    """Facts sheet: target (0.05, 0, -0.1135) at the home orientation."""
    pose = psm.forward(np.array([0.41495, 0.0, 0.130525, 0.0, 0.0, -0.41495]))
    home = psm.forward(psm.home)
    # q is rounded to 1e-5 rad / 5e-7 m: about 2e-7 m and 1e-5 rad of slack
    np.testing.assert_allclose(pose[:3, 3], [0.05, 0.0, -0.1135], atol=1e-6, rtol=0)
    np.testing.assert_allclose(pose[:3, :3], home[:3, :3], atol=1e-5, rtol=0)


def test_psm_matches_the_dh_table(psm: Manipulator) -> None:
    """The URDF equals the modified-DH product of the facts sheet (then the tooltip rotation)."""
    rows = [  # alpha, a, theta-offset, d-offset, prismatic
        (PI / 2, 0, PI / 2, 0, False), (-PI / 2, 0, -PI / 2, 0, False),
        (PI / 2, 0, 0, -0.4318, True), (0, 0, 0, 0.4162, False),
        (-PI / 2, 0, -PI / 2, 0, False), (-PI / 2, 0.0091, -PI / 2, 0, False),
    ]

    def rx(t: float) -> np.ndarray:
        return pin.SE3(pin.utils.rotate("x", t), np.zeros(3)).homogeneous

    def rz(t: float) -> np.ndarray:
        return pin.SE3(pin.utils.rotate("z", t), np.zeros(3)).homogeneous

    def trans(x: float, z: float) -> np.ndarray:
        return pin.SE3(np.eye(3), np.array([x, 0.0, z])).homogeneous

    tooltip = np.eye(4)
    tooltip[:3, :3] = [[0, -1, 0], [0, 0, 1], [-1, 0, 0]]
    for q in random_configurations(psm, 50, seed=3):
        pose = np.eye(4)
        for qi, (alpha, a, theta, d, prismatic) in zip(q, rows):
            theta, d = (theta, d + qi) if prismatic else (theta + qi, d)
            pose = pose @ rx(alpha) @ trans(a, 0) @ rz(theta) @ trans(0, d)
        np.testing.assert_allclose(psm.forward(q), pose @ tooltip, atol=1e-12)


def test_psm_tool_tip_offset(psm: Manipulator) -> None:
    for q in random_configurations(psm, 100, seed=4):
        pose = psm.forward(q)
        expected = pose[:3, 3] + 0.0102 * pose[:3, 2]
        np.testing.assert_allclose(psm.tip_position(q), expected, atol=1e-12)


def test_psm_urdf_is_regenerated(psm: Manipulator) -> None:
    """``models/psm/psm.urdf`` is exactly what ``make_psm_urdf.py`` writes."""
    generator = runpy.run_path(str(models_dir() / "psm" / "make_psm_urdf.py"))
    assert psm.urdf_path.read_text() == generator["build_urdf"]()


def test_psm_limits_from_the_facts_sheet(psm: Manipulator) -> None:
    lower, upper = psm.joint_limits
    np.testing.assert_allclose(upper, [1.588, 0.925025, 0.24, 4.53786, 1.39626, 1.39626])
    np.testing.assert_allclose(lower, [-1.588, -0.925025, 0.0, -4.53786, -1.39626, -1.39626])
    deg = PI / 180
    np.testing.assert_allclose(psm.velocity_limits, [90 * deg, 90 * deg, 0.2] + [1080 * deg] * 3)
    np.testing.assert_array_equal(psm.home, [0, 0, 0.12, 0, 0, 0])


# --- Pinocchio against MuJoCo ----------------------------------------------------------------


def test_pinocchio_matches_mujoco(arm: Manipulator) -> None:
    spec = urdf_to_mjspec(arm.urdf_path, strip_meshes=arm.name != "psm")
    model = spec.compile()
    data = mujoco.MjData(model)
    index = mujoco_joint_qpos_indices(model, arm.joint_names)
    worst_tip = worst_rotation = 0.0
    for q in random_configurations(arm, 1000, seed=1):
        data.qpos[index] = q
        mujoco.mj_kinematics(model, data)
        tip_error = data.body(arm.tip_frame).xpos - arm.tip_position(q)
        worst_tip = max(worst_tip, np.abs(tip_error).max())
        rotation = data.body(arm.control_frame).xmat.reshape(3, 3)
        worst_rotation = max(worst_rotation, np.abs(rotation - arm.forward(q)[:3, :3]).max())
    assert worst_tip < 1e-6
    assert worst_rotation < 1e-9


def test_psm_mujoco_names(psm: Manipulator) -> None:
    model = urdf_to_mjspec(psm.urdf_path).compile()
    bodies = {model.body(i).name for i in range(model.nbody)}
    assert {"psm_base", "psm_control_point", "psm_tool_tip", "psm_jaw_link"} <= bodies
    joints = [model.joint(i).name for i in range(model.njnt)]
    assert joints == [*psm.joint_names, "jaw"]
    np.testing.assert_array_equal(mujoco_joint_dof_indices(model, ["jaw"]), [6])
    assert model.ngeom == 5 and (model.body_mass[1:] > 0).all()


def test_strip_meshes_keeps_names_and_inertials() -> None:
    ur5 = from_example_robot_data("ur5")
    model = urdf_to_mjspec(ur5.urdf_path, strip_meshes=True).compile()
    assert not model.nmesh
    assert model.body("upper_arm_link").mass[0] == pytest.approx(8.393)
    assert model.geom("upper_arm_link_capsule0").type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert {model.body(i).name for i in range(model.nbody)} >= {"tool0", "wrist_3_link"}


def test_mujoco_joint_lookup_errors(psm: Manipulator) -> None:
    model = urdf_to_mjspec(psm.urdf_path).compile()
    with pytest.raises(ModelError, match="outer_roll"):
        mujoco_joint_qpos_indices(model, ["nope"])
    with pytest.raises(ModelError, match="does not exist"):
        urdf_to_mjspec(psm.urdf_path.with_name("missing.urdf"))


# --- Jacobians -------------------------------------------------------------------------------


def numeric_jacobian(arm: Manipulator, q: np.ndarray, frame: str, h: float = 1e-6) -> np.ndarray:
    """Central differences: linear rows from the frame origin, angular rows from log3."""
    jac = np.zeros((6, arm.n))
    for i in range(arm.n):
        dq = np.zeros(arm.n)
        dq[i] = h
        plus, minus = arm.forward(q + dq), arm.forward(q - dq)
        if frame == "tip":
            jac[:3, i] = (arm.tip_position(q + dq) - arm.tip_position(q - dq)) / (2 * h)
        else:
            jac[:3, i] = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
        jac[3:, i] = pin.log3(plus[:3, :3] @ minus[:3, :3].T) / (2 * h)
    return jac


@pytest.mark.parametrize("frame", ["control", "tip"])
def test_jacobian_matches_finite_differences(arm: Manipulator, frame: str) -> None:
    for q in random_configurations(arm, 20, seed=5):
        expected = numeric_jacobian(arm, q, frame)
        np.testing.assert_allclose(arm.jacobian(q, frame), expected, atol=1e-7)


def test_tip_kinematics_is_one_consistent_pass(arm: Manipulator) -> None:
    for q in random_configurations(arm, 20, seed=6):
        position, jac = arm.tip_kinematics(q)
        np.testing.assert_array_equal(position, arm.tip_position(q))
        np.testing.assert_allclose(jac, arm.jacobian(q, "tip")[:3], atol=1e-15)
    kept = position.copy()
    arm.tip_kinematics(arm.home)
    np.testing.assert_array_equal(position, kept)  # outputs are copies, not views of pin.Data


def test_copies_and_pickles_keep_their_own_workspace(psm: Manipulator) -> None:
    q = np.array([0.3, -0.2, 0.1, 0.5, 0.2, -0.1])
    for clone in (copy.deepcopy(psm), pickle.loads(pickle.dumps(psm))):
        np.testing.assert_array_equal(clone.tip_kinematics(q)[0], psm.tip_position(q))
        psm.tip_kinematics(psm.home)
        np.testing.assert_array_equal(clone.tip_kinematics(q)[0], psm.tip_position(q))


# --- differential IK -------------------------------------------------------------------------


def velocity_box(arm: Manipulator, q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    lower, upper = arm.joint_limits
    vmax = arm.velocity_limits
    return np.maximum(-vmax, (lower - q) / dt), np.minimum(vmax, (upper - q) / dt)


def test_ik_tracks_the_tip_velocity(arm: Manipulator) -> None:
    """Small v_tip: J qdot = v_tip (the posture term may saturate, it never slows the task)."""
    dt, rng, tracked = 0.02, np.random.default_rng(7), 0
    for q in random_configurations(arm, 200, seed=8):
        v = rng.normal(size=3)
        v *= 0.005 / np.linalg.norm(v)
        qdot = arm.ik_velocity(q, v, dt)
        jv = arm.tip_kinematics(q)[1] @ qdot
        lo, hi = velocity_box(arm, q, dt)
        assert np.all(qdot >= lo - 1e-12) and np.all(qdot <= hi + 1e-12)
        at_bound = (np.abs(qdot - lo) < 1e-12) | (np.abs(qdot - hi) < 1e-12)
        on_track = np.linalg.norm(jv - v) <= 1e-3 * np.linalg.norm(v)
        assert on_track or at_bound.any()  # when no limit binds the tip moves as commanded
        assert jv @ v > (1 - 1e-6) * np.linalg.norm(jv) * np.linalg.norm(v)  # always the heading
        tracked += on_track
    assert tracked >= 190


def test_ik_scaling_keeps_the_direction(psm: Manipulator) -> None:
    """A fast command saturates the velocity limits: the tip slows down but keeps its heading."""
    v = np.array([0.3, -0.2, 0.1])
    qdot = psm.ik_velocity(psm.home, v, 0.02)
    jv = psm.tip_kinematics(psm.home)[1] @ qdot
    assert np.all(np.abs(qdot) <= psm.velocity_limits * (1 + 1e-12))
    assert np.max(np.abs(qdot) / psm.velocity_limits) == pytest.approx(1.0)
    assert np.linalg.norm(jv) < np.linalg.norm(v)
    assert jv @ v / (np.linalg.norm(jv) * np.linalg.norm(v)) > 1 - 1e-6


def test_ik_never_pushes_past_a_limit(arm: Manipulator) -> None:
    dt, rng = 0.02, np.random.default_rng(9)
    lower, upper = arm.joint_limits
    for q in random_configurations(arm, 300, seed=10):
        pick = rng.integers(0, 4, size=arm.n)  # some joints at, or just short of, a limit
        q = np.where(pick == 0, lower, np.where(pick == 1, upper, q))
        q = np.where(pick == 2, upper - 1e-4, q)
        qdot = arm.ik_velocity(q, rng.normal(scale=0.05, size=3), dt)
        assert np.all(q + qdot * dt >= lower - 1e-12) and np.all(q + qdot * dt <= upper + 1e-12)
        assert np.all(np.abs(qdot) <= arm.velocity_limits * (1 + 1e-12))


def test_ik_never_pushes_further_out_of_limits(psm: Manipulator) -> None:
    """MuJoCo's soft limits can leave q slightly outside: the IK only lets it come back in."""
    lower, upper = psm.joint_limits
    q = psm.home.copy()
    q[2], q[4] = upper[2] + 1e-3, lower[4] - 1e-3
    rng = np.random.default_rng(11)
    for _ in range(100):
        qdot = psm.ik_velocity(q, rng.normal(scale=0.05, size=3), 0.02)
        assert qdot[2] <= 0.0 and qdot[4] >= 0.0


def test_ik_locks_a_joint_at_its_limit_instead_of_freezing(psm: Manipulator) -> None:
    """Wrist yaw at its upper limit: the other joints still move the tip at full speed."""
    q = psm.home.copy()
    v = np.array([0.01, 0.0, 0.0])
    assert psm.ik_velocity(q, v, 0.02)[5] > 0  # the free solution uses +wrist yaw
    q[5] = psm.joint_limits[1][5]
    qdot = psm.ik_velocity(q, v, 0.02)
    assert qdot[5] == 0.0
    np.testing.assert_allclose(psm.tip_kinematics(q)[1] @ qdot, v, atol=1e-6)


def test_ik_drives_the_tip_to_a_target(psm: Manipulator) -> None:
    """Closed loop on the IK reference target; the posture term keeps the wrist near home."""
    q, target, dt = psm.home.copy(), np.array([0.05, 0.0, -0.1135]), 0.02
    for _ in range(300):
        tip = psm.tip_position(q)
        q = q + psm.ik_velocity(q, 5.0 * (target - tip), dt) * dt
    assert np.linalg.norm(psm.tip_position(q) - target) < 1e-6


def test_ik_posture_pull_in_the_null_space(psm: Manipulator) -> None:
    q = psm.home + np.array([0.1, -0.1, 0.02, 0.5, 0.3, -0.2])
    qdot = psm.ik_velocity(q, np.zeros(3), 0.02, posture_gain=2.0)
    assert np.abs(qdot).max() > 0.1  # the redundant joints move toward home ...
    np.testing.assert_allclose(psm.tip_kinematics(q)[1] @ qdot, 0.0, atol=1e-12)  # ... tip still


# --- errors ----------------------------------------------------------------------------------


def test_bad_inputs_raise_action_error(psm: Manipulator) -> None:
    with pytest.raises(ActionError, match="shape"):
        psm.forward(np.zeros(5))
    with pytest.raises(ActionError, match="not finite"):
        psm.tip_kinematics(np.array([0, 0, np.nan, 0, 0, 0]))
    with pytest.raises(ActionError, match="v_tip"):
        psm.ik_velocity(psm.home, np.array([np.inf, 0, 0]), 0.02)
    with pytest.raises(ActionError, match="dt"):
        psm.ik_velocity(psm.home, np.zeros(3), 0.0)
    with pytest.raises(ConfigError, match="damping"):
        psm.ik_velocity(psm.home, np.zeros(3), 0.02, damping=-1.0)
    with pytest.raises(ModelError, match="'control' or 'tip'"):
        psm.jacobian(psm.home, "wrist")


def test_unknown_embodiment() -> None:
    with pytest.raises(ModelError, match=r"'ur6'.*\['panda', 'psm', 'ur5'\]"):
        load_embodiment("ur6")
    with pytest.raises(ModelError, match="kuka"):
        from_example_robot_data("kuka")


def test_catalogued_arms(arm: Manipulator) -> None:
    assert arm.model.nq == arm.n == len(arm.joint_names) == arm.home.shape[0]
    lower, upper = arm.joint_limits
    assert np.all(lower <= arm.home) and np.all(arm.home <= upper)
    assert np.linalg.svd(arm.tip_kinematics(arm.home)[1], compute_uv=False).min() > 0.05
    assert not arm.home.flags.writeable


def test_closed_form_dls_matches_the_svd_reference(arm: Manipulator) -> None:
    """The fast 3x3 closed form of the IK against the SVD route, on random configurations."""
    from safectrl.envs.kinematics import _dls_svd, _dls_with_posture

    rng = np.random.default_rng(3)
    for q in random_configurations(arm, 500, seed=4):
        _, jac = arm.tip_kinematics(q)
        v, posture = rng.normal(size=3), rng.normal(size=arm.n)
        fast_task, fast_null = _dls_with_posture(jac, v, posture, 1e-4)
        ref_task, ref_null = _dls_svd(jac, v, posture, 1e-4)
        scale = max(1.0, float(np.abs(ref_task).max()))
        np.testing.assert_allclose(fast_task, ref_task, atol=1e-8 * scale)
        np.testing.assert_allclose(fast_null, ref_null, atol=1e-8 * max(1.0, float(np.abs(ref_null).max())))


def test_singular_jacobian_takes_the_svd_route() -> None:
    from safectrl.envs.kinematics import _dls_svd, _dls_with_posture

    jac = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])  # rank 2
    v, posture = np.array([0.1, 0.2, 0.3]), np.ones(4)
    task, null = _dls_with_posture(jac, v, posture, 1e-4)
    ref = _dls_svd(jac, v, posture, 1e-4)
    np.testing.assert_array_equal(task, ref[0])
    np.testing.assert_allclose(jac[:2] @ task, [0.1, 0.2], rtol=1e-6)
    np.testing.assert_allclose(jac @ null, 0.0, atol=1e-12)

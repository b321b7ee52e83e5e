"""UR5e-like kinematics (ikpy) and the motion helpers (approach pose, quaternions, timing)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from auscultate.planning.kinematics import DH_A, DH_ALPHA, DH_D, HOME_JOINTS, KinematicsError, UR5eKinematics
from auscultate.planning.motion import (
    MotionError,
    approach_pose,
    contact_pose,
    interpolate_pose,
    linear_move_duration,
    matrix_from_pose,
    pose_distance,
    pose_from_matrix,
    quat_angle,
    tool_rotation,
)


@pytest.fixture(scope="module")
def kin() -> UR5eKinematics:
    return UR5eKinematics()


def _dh_fk(q: np.ndarray, tool: float) -> np.ndarray:
    """Independent textbook DH forward kinematics, to check the ikpy chain against."""
    t = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        a = np.array(
            [
                [ct, -st * ca, st * sa, DH_A[i] * ct],
                [st, ct * ca, -ct * sa, DH_A[i] * st],
                [0, sa, ca, DH_D[i]],
                [0, 0, 0, 1],
            ]
        )
        t = t @ a
    tt = np.eye(4)
    tt[2, 3] = tool
    return t @ tt


def test_fk_matches_textbook_dh(kin: UR5eKinematics) -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, size=6)
        assert np.allclose(kin.fk(q), _dh_fk(q, kin.tool_length_m), atol=1e-9)


def test_home_points_the_stethoscope_at_the_patient(kin: UR5eKinematics) -> None:
    t = kin.fk(HOME_JOINTS)
    assert np.allclose(t[:3, 3], [0.40, 0.0, 0.30], atol=1e-3)
    assert t[:3, 2] @ np.array([1.0, 0.0, 0.0]) > 0.999


def test_ik_round_trip_in_the_workspace(kin: UR5eKinematics) -> None:
    rng = np.random.default_rng(1)
    ok = 0
    for _ in range(25):
        p = np.array([rng.uniform(0.55, 0.7), rng.uniform(-0.15, 0.15), rng.uniform(0.1, 0.4)])
        n = np.array([-1.0, rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4)])
        target = matrix_from_pose(approach_pose(p, n, 0.08))
        r = kin.ik(target, HOME_JOINTS)
        if r.ok:
            ok += 1
            assert np.allclose(kin.fk(r.joints)[:3, 3], target[:3, 3], atol=1e-3)
            assert kin.within_limits(r.joints)
    assert ok >= 23  # the chest workspace in front of the robot is reachable


def test_far_target_is_unreachable(kin: UR5eKinematics) -> None:
    t = np.eye(4)
    t[:3, 3] = [1.5, 0.0, 0.3]
    r = kin.ik(t, HOME_JOINTS)
    assert not r.ok and r.pos_err_m > 0.1
    assert not kin.reachable(t)


def test_kinematics_input_errors(kin: UR5eKinematics) -> None:
    with pytest.raises(KinematicsError):
        kin.fk([0.0, 1.0])
    with pytest.raises(KinematicsError):
        kin.ik(np.eye(3), HOME_JOINTS)
    with pytest.raises(KinematicsError):
        UR5eKinematics(tool_length_m=-1.0)


def test_approach_pose_tool_z_on_minus_normal() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        p = rng.normal(size=3)
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        pose = approach_pose(p, n, 0.08)
        t = matrix_from_pose(pose)
        assert np.allclose(t[:3, 3], p + 0.08 * n, atol=1e-12)
        assert np.allclose(t[:3, 2], -n, atol=1e-9)
        assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(t[:3, :3]) > 0
        c = matrix_from_pose(contact_pose(p, n))
        assert np.allclose(c[:3, 3], p) and np.allclose(c[:3, :3], t[:3, :3])
    # a vertical normal (parallel to the 'up' hint) still gives a valid frame
    r = tool_rotation([0.0, 0.0, 1.0])
    assert np.allclose(r[:, 2], [0, 0, -1]) and np.allclose(r.T @ r, np.eye(3))


def test_pose_round_trip_and_angles() -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        t = np.eye(4)
        t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        t[:3, 3] = rng.normal(size=3)
        assert np.allclose(matrix_from_pose(pose_from_matrix(t)), t, atol=1e-12)
    q0 = (0.0, 0.0, 0.0, 1.0)
    q1 = tuple(Rotation.from_euler("z", 0.7).as_quat())
    assert math.isclose(quat_angle(q0, q1), 0.7, abs_tol=1e-12)
    assert math.isclose(
        quat_angle(q1, tuple(-np.asarray(q1))), 0.0, abs_tol=1e-7
    )  # q and -q are one rotation


def test_linear_move_duration_follows_the_slower_limit() -> None:
    a = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    b = (0.13, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    assert math.isclose(linear_move_duration(a, b, 0.065, 1.0), 2.0)
    rz = tuple(Rotation.from_euler("z", 3.0).as_quat())
    c = (0.0, 0.0, 0.0) + rz
    assert math.isclose(linear_move_duration(a, c, 0.065, 1.0), 3.0, rel_tol=1e-9)
    with pytest.raises(MotionError):
        linear_move_duration(a, b, 0.0, 1.0)
    with pytest.raises(MotionError):
        linear_move_duration(a, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0), 0.065, 1.0)


def test_interpolate_pose_is_a_straight_line_with_slerp() -> None:
    a = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    b = (0.2, 0.1, 0.0) + tuple(Rotation.from_euler("x", 1.0).as_quat())
    mids = interpolate_pose(a, b, [0.0, 0.5, 1.0])
    assert pose_distance(mids[0], a)[0] < 1e-12 and pose_distance(mids[2], b)[1] < 1e-9
    assert np.allclose(mids[1][:3], [0.1, 0.05, 0.0])
    assert math.isclose(quat_angle(a[3:], mids[1][3:]), 0.5, abs_tol=1e-9)


# configurations of the 20-patient MuJoCo study (seed 15, BMI 32): the approach's end, where MuJoCo
# found wrist 1 1.2 mm into the table, and the retract before it, clear of it
Q_WRIST_IN_TABLE = (2.2649, -0.3935, 1.4004, -4.0265, 0.2695, 4.4735)
Q_CLEAR = (2.2818, -0.3418, 1.2579, -3.9013, 0.3618, 4.5659)


def test_link_points_end_at_the_tool_point(kin: UR5eKinematics) -> None:
    from auscultate.planning.kinematics import link_points

    rng = np.random.default_rng(4)
    q = rng.uniform(-3, 3, size=(20, 6))
    pts = link_points(q, kin.tool_length_m)
    assert pts.shape == (20, 8, 3)
    assert np.allclose(pts[:, 7], [kin.fk(qq)[:3, 3] for qq in q], atol=1e-12)
    assert np.allclose(pts[:, 1], [0.0, 0.0, DH_D[0]])  # the shoulder above the base


def test_table_clearance_and_wrist_singularity() -> None:
    from auscultate.planning.kinematics import LINK_NAMES, table_clearance, wrist_singularity

    gap, link = table_clearance(np.array([Q_WRIST_IN_TABLE, Q_CLEAR, HOME_JOINTS]), 0.12)
    assert -0.003 < gap[0] < 0.0 and LINK_NAMES[int(link[0])] == "wrist 1"
    assert gap[1] > 0.02 and gap[2] > 0.1
    ws = wrist_singularity(np.array([[0, 0, 0, 0, 0.05, 0], [0, 0, 0, 0, -math.pi + 0.02, 0], HOME_JOINTS]))
    assert np.allclose(ws, [0.05, 0.02, HOME_JOINTS[4]])


def test_table_clearance_is_the_mujoco_cells_geometry() -> None:
    """The planner's capsules against the table are MuJoCo's link geoms against its table geom, within
    the sampling's few mm (``mj_geomDistance``, on random configurations near the table; deeper than 2 cm
    into the table, both only negative)."""
    mujoco = pytest.importorskip("mujoco")
    from auscultate.adapters.contracts import SimClock
    from auscultate.adapters.sim.mujoco_world import MujocoWorld
    from auscultate.planning.kinematics import table_clearance

    w = MujocoWorld.generate(0, SimClock())
    m, d = w.model, w.data
    table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
    arm = [g for g in range(m.ngeom) if m.geom_bodyid[g] >= 3 and g not in (table, w.geom_patch)]  # link2 on
    rng = np.random.default_rng(8)
    qs = np.array(Q_WRIST_IN_TABLE) + rng.normal(scale=0.15, size=(40, 6))
    gap, _ = table_clearance(qs, w.kin.tool_length_m)
    ft = np.zeros(6)
    for q, g in zip(qs, gap, strict=True):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        want = min(mujoco.mj_geomDistance(m, d, a, table, 0.5, ft) for a in arm)
        if want > -0.02:
            assert abs(g - want) < 0.004, (q, g, want)
        else:  # a capsule's axis inside the box: the sampled spheres give -radius, MuJoCo the full depth
            assert g < -0.02, (q, g, want)

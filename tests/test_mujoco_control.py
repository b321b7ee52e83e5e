"""The MuJoCo cell's compiled control arithmetic (``adapters/sim/mujoco_control.py``) against the plain
Python it replaced, bit for bit, on random inputs: the impedance controller's torques and sensed force,
the tangent patch's pose, the joint controller's acceleration and the torque clamp. (Exams on the MuJoCo
world run these kernels; ``tests/test_mujoco_world.py`` checks what they do to the physics.)"""

from __future__ import annotations

import math

import numpy as np
import pytest

from auscultate.adapters.sim import mujoco_control as mc
from auscultate.adapters.sim.mujoco_world import Surface

TAU_MAX = np.array([150.0, 150.0, 150.0, 28.0, 28.0, 28.0])


def _ref_impedance(jac, qvel, tip_p, tip_r, bias, prm, st, regulate):  # type: ignore[no-untyped-def]
    """The controller as it was written in plain floats (``_Impedance.step`` before the kernels)."""
    d0, d1, d2 = prm[0:3].tolist()
    dt, speed, a = float(prm[mc.P_DTS]), float(prm[mc.P_SPEED]), float(prm[mc.P_ACC])
    ff = float(st[mc.S_FF])
    vd_cmd = max(-speed, min(speed, float(prm[mc.P_GAIN]) * (float(prm[mc.P_FT]) - ff))) if regulate else speed
    vd_prev = float(st[mc.S_VD])
    vd = vd_prev + max(-a, min(a, vd_cmd - vd_prev))
    xd = float(st[mc.S_XD]) + vd * dt
    j = jac.tolist()
    q0, q1, q2, q3, q4, q5 = qvel.tolist()
    v0, v1, v2, o0, o1, o2 = [r[0] * q0 + r[1] * q1 + r[2] * q2 + r[3] * q3 + r[4] * q4 + r[5] * q5 for r in j]
    t0, t1, t2 = tip_p.tolist()
    s0, s1, s2 = prm[3:6].tolist()
    e0, e1, e2 = s0 + xd * d0 - t0, s1 + xd * d1 - t1, s2 + xd * d2 - t2
    en = e0 * d0 + e1 * d1 + e2 * d2
    vn = v0 * d0 + v1 * d1 + v2 * d2
    kl, dtn = float(prm[mc.P_KL]), float(prm[mc.P_DT])
    c = (float(prm[mc.P_KN]) - kl) * en + float(prm[mc.P_DN]) * (vd - vn) + dtn * vn
    f0, f1, f2 = kl * e0 - dtn * v0 + c * d0, kl * e1 - dtn * v1 + c * d1, kl * e2 - dtn * v2 + c * d2
    r = tip_r.tolist()
    a0, a1, a2 = prm[6:15].reshape(3, 3).tolist()
    mm = [[ai[0] * r[k][0] + ai[1] * r[k][1] + ai[2] * r[k][2] for k in range(3)] for ai in (a0, a1, a2)]
    tr = mm[0][0] + mm[1][1] + mm[2][2]
    qw = 0.5 * math.sqrt(1.0 + tr)
    k4 = 0.25 / qw
    qx, qy, qz = (mm[2][1] - mm[1][2]) * k4, (mm[0][2] - mm[2][0]) * k4, (mm[1][0] - mm[0][1]) * k4
    sn = math.sqrt(qx * qx + qy * qy + qz * qz)
    g = 2.0 * math.atan2(sn, qw) / sn if sn > 1e-15 else 2.0
    w0, w1, w2 = qx * g, qy * g, qz * g
    kr, dr = float(prm[mc.P_KROT]), float(prm[mc.P_DROT])
    u0, u1, u2 = kr * w0 - dr * o0, kr * w1 - dr * o1, kr * w2 - dr * o2
    tau = [col[0] * f0 + col[1] * f1 + col[2] * f2 + col[3] * u0 + col[4] * u1 + col[5] * u2 + b
           for col, b in zip(zip(*j, strict=True), bias.tolist(), strict=True)]
    t = [min(max(x, -lim), lim) for x, lim in zip(tau, TAU_MAX.tolist(), strict=True)]
    return t, max(abs(x) / lim for x, lim in zip(t, TAU_MAX.tolist(), strict=True)), xd, vd


def _rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * rng.uniform(0, max_angle)).as_matrix()


@pytest.mark.parametrize("regulate", [False, True])
def test_impedance_kernel_is_the_python_controller_bit_for_bit(regulate: bool) -> None:
    rng = np.random.default_rng(7)
    for _ in range(200):
        jac = rng.normal(size=(6, 6))
        qvel, bias = rng.normal(scale=0.3, size=6), rng.normal(scale=20.0, size=6)
        tip_p = rng.normal(scale=0.5, size=3)
        r0 = _rotation(rng, math.pi)
        tip_r = _rotation(rng, 1.2) @ r0  # up to ~70 degrees off the held orientation
        d = rng.normal(size=3)
        prm = np.zeros(mc.N_PRM)
        prm[0:3] = d / np.linalg.norm(d)
        prm[3:6] = tip_p + rng.normal(scale=0.01, size=3)
        prm[6:15] = r0.ravel()
        prm[mc.P_KN], prm[mc.P_DN], prm[mc.P_DT], prm[mc.P_KL] = 2000.0, rng.uniform(20, 80), rng.uniform(20, 80), 4000.0
        prm[mc.P_KROT], prm[mc.P_DROT], prm[mc.P_ACC], prm[mc.P_DTS] = 150.0, 6.0, 0.002, 0.002
        prm[mc.P_SPEED], prm[mc.P_GAIN], prm[mc.P_FT] = 0.03, 0.01, 7.0
        st = np.array([rng.uniform(0, 0.02), rng.uniform(-0.03, 0.03), rng.uniform(0, 12), 0.0])
        want, frac, xd, vd = _ref_impedance(jac, qvel, tip_p, tip_r, bias, prm, st, regulate)
        ctrl = np.zeros(6)
        mc.impedance_torque(jac, qvel, tip_p, tip_r, bias, ctrl, TAU_MAX, prm, st, regulate)
        assert ctrl.tolist() == want
        assert st[mc.S_FRAC] == frac and st[mc.S_XD] == xd and st[mc.S_VD] == vd


def test_impedance_kernel_beyond_90_degrees_matches_mujoco() -> None:
    """The branch a press never takes (more than 90 degrees off): Shepperd's method, checked against
    MuJoCo's own conversion (close, not bitwise: another formula)."""
    mujoco = pytest.importorskip("mujoco")
    rng = np.random.default_rng(3)
    for _ in range(50):
        r0 = _rotation(rng, math.pi)
        tip_r = _rotation(rng, math.pi) @ r0
        m = r0 @ tip_r.T
        if np.trace(m) > 0:
            continue
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, np.ascontiguousarray(m).ravel())
        q = -q if q[0] < 0 else q
        w = np.zeros(3)
        mujoco.mju_quat2Vel(w, q, 1.0)
        prm = np.zeros(mc.N_PRM)
        prm[0], prm[6:15], prm[mc.P_KROT], prm[mc.P_DTS] = 1.0, r0.ravel(), 1.0, 0.002
        jac = np.zeros((6, 6))
        jac[3:, :3] = np.eye(3)  # joints 0-2 feel the torque about x, y, z
        ctrl = np.zeros(6)
        mc.impedance_torque(jac, np.zeros(6), np.zeros(3), tip_r, np.zeros(6), ctrl, np.full(6, 1e9), prm,
                            np.zeros(mc.N_ST), False)
        assert np.allclose(ctrl[:3], w, atol=1e-9)


def test_sensed_force_kernel() -> None:
    rng = np.random.default_rng(1)
    for _ in range(100):
        ft_r, ft_f = _rotation(rng, math.pi), rng.normal(scale=5, size=3)
        prm = np.zeros(mc.N_PRM)
        d = rng.normal(size=3)
        prm[0:3] = d / np.linalg.norm(d)
        prm[mc.P_SIGN], prm[mc.P_GD], prm[mc.P_ALPHA] = -1.0, rng.normal(), 0.24
        st = np.array([0.0, 0.0, rng.uniform(0, 10), 0.0])
        ff0 = float(st[mc.S_FF])
        noise = float(rng.normal(scale=0.08))
        d0, d1, d2 = prm[0:3].tolist()
        fr, (g0, g1, g2) = ft_r.tolist(), ft_f.tolist()
        sd = (d0 * (fr[0][0] * g0 + fr[0][1] * g1 + fr[0][2] * g2) + d1 * (fr[1][0] * g0 + fr[1][1] * g1 + fr[1][2] * g2)
              + d2 * (fr[2][0] * g0 + fr[2][1] * g1 + fr[2][2] * g2))
        want = -(-1.0 * sd + float(prm[mc.P_GD]))
        assert mc.sensed_force(ft_r, ft_f, prm, st, noise) == want
        assert st[mc.S_FF] == ff0 + 0.24 * (want + noise - ff0)


def _quat_of(r: list[list[float]]) -> list[float]:
    """Shepperd's method in plain floats (``mujoco_world._quat_of`` before the kernels)."""
    t = r[0][0] + r[1][1] + r[2][2]
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        return [0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s]
    i = max(range(3), key=lambda a: r[a][a])
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + r[i][i] - r[j][j] - r[k][k], 1e-12))
    q = [0.0, 0.0, 0.0, 0.0]
    q[0] = (r[k][j] - r[j][k]) / s
    q[1 + i] = 0.25 * s
    q[1 + j] = (r[j][i] + r[i][j]) / s
    q[1 + k] = (r[k][i] + r[i][k]) / s
    return q


def _ref_patch(sf: Surface, c: list[float], clearance: float, half: float):  # type: ignore[no-untyped-def]
    """The tangent patch's pose in plain floats (``MujocoWorld.place_patch`` before the kernels)."""
    sw, ws = sf.side_from_world.tolist(), sf.world_from_side.tolist()
    c0, c1, c2 = c
    cx, cy, cz = (sw[i][0] * c0 + sw[i][1] * c1 + sw[i][2] * c2 + sw[i][3] for i in range(3))
    x, y = cx, cy
    h, hx, hy = sf.height(x, y)
    gap = cz - h - clearance
    if gap > 0.0:
        return gap, None, None
    for _ in range(2):
        inv = 1.0 / math.sqrt(hx * hx + hy * hy + 1.0)
        nx, ny, nz = -hx * inv, -hy * inv, inv
        dist = (cx - x) * nx + (cy - y) * ny + (cz - h) * nz
        x, y = cx - dist * nx, cy - dist * ny
        h, hx, hy = sf.height(x, y)
    inv = 1.0 / math.sqrt(hx * hx + hy * hy + 1.0)
    n0, n1, n2 = -hx * inv, -hy * inv, inv
    e0, e1, e2 = 1.0 - n0 * n0, -n0 * n1, -n0 * n2
    el = 1.0 / math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    e0, e1, e2 = e0 * el, e1 * el, e2 * el
    f0, f1, f2 = n1 * e2 - n2 * e1, n2 * e0 - n0 * e2, n0 * e1 - n1 * e0
    cols = ((e0, e1, e2), (f0, f1, f2), (n0, n1, n2))
    r_w = [[ws[i][0] * cc[0] + ws[i][1] * cc[1] + ws[i][2] * cc[2] for cc in cols] for i in range(3)]
    fx, fy, fz = x - half * n0, y - half * n1, h - half * n2
    pos = [ws[i][0] * fx + ws[i][1] * fy + ws[i][2] * fz + ws[i][3] for i in range(3)]
    return gap, pos, _quat_of(r_w)


@pytest.mark.parametrize("turn", [0.0, 2.5])  # a side frame turned by 2.5 rad also takes Shepperd's other branch
def test_patch_kernel_is_the_python_placement_bit_for_bit(turn: float) -> None:
    rng = np.random.default_rng(11)
    xs, ys = np.arange(-0.2, 0.2001, 0.01), np.arange(-0.3, 0.3001, 0.01)
    gx, gy = np.meshgrid(xs, ys)
    h = 0.12 * np.exp(-(gx**2) / 0.02 - gy**2 / 0.08) + rng.normal(scale=0.001, size=gx.shape)  # a bumpy torso
    world_from_side = np.eye(4)
    world_from_side[:3, :3] = _rotation(np.random.default_rng(5), 0.1)
    if turn:
        from scipy.spatial.transform import Rotation

        world_from_side[:3, :3] = Rotation.from_rotvec([0.3, -0.2, turn]).as_matrix()
    world_from_side[:3, 3] = (0.5, -0.1, 0.2)
    sf = Surface(world_from_side, xs, ys, h)
    sw = np.ascontiguousarray(sf.side_from_world)
    ws = np.ascontiguousarray(sf.world_from_side)
    placed = 0
    for _ in range(300):
        p_side = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.35, 0.35), rng.uniform(-0.02, 0.2), 1.0])
        c = (world_from_side @ p_side)[:3]
        want_gap, want_pos, want_quat = _ref_patch(sf, c.tolist(), 0.04, 0.005)
        pos, quat = np.full(3, np.nan), np.full(4, np.nan)
        gap = mc.patch_pose(c, sw, ws, sf.h64, sf.gx64, sf.gy64, sf.x0, sf.y0, sf.res, 0.04, 0.005, pos, quat)
        assert gap == want_gap
        if want_pos is None:
            assert np.isnan(pos).all()  # off the skin: nothing written
        else:
            placed += 1
            assert pos.tolist() == want_pos and quat.tolist() == want_quat
    assert placed > 50


def test_joint_kernels() -> None:
    rng = np.random.default_rng(2)
    for _ in range(100):
        q_ref, qd_ref, q, qd = (rng.normal(size=6) for _ in range(4))
        out = np.empty(6)
        mc.joint_acc(q_ref, qd_ref, q, qd, 2500.0, 100.0, out)
        assert out.tolist() == (2500.0 * (q_ref - q) + 100.0 * (qd_ref - qd)).tolist()
        tau, bias = rng.normal(scale=100, size=6), rng.normal(scale=30, size=6)
        ctrl = np.empty(6)
        frac = mc.clamp_torque(tau, bias, ctrl, TAU_MAX)
        want = np.clip(tau + bias, -TAU_MAX, TAU_MAX)
        assert ctrl.tolist() == want.tolist() and frac == float(np.max(np.abs(want) / TAU_MAX))

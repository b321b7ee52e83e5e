"""The MuJoCo cell's 500 Hz control arithmetic, compiled with numba (a dependency of librosa, so of the
core install).

The impedance controller of a press and of the hold that follows it (``_Impedance`` in
:mod:`~auscultate.adapters.sim.mujoco_arm`) runs once per 2 ms MuJoCo step, 5,000 times per 10 s
recording. Written as plain Python floats it cost about 70 us per step besides MuJoCo's own ``mj_step``
(about 25 us); these kernels do the same arithmetic, in the same order (so the same bits: IEEE doubles,
no fast-math, no reassociation), on views of MuJoCo's buffers. MuJoCo itself is still called from Python
(``mj_jacSite``, ``mj_step``): its binding, not a hand-made FFI.

Layout of the parameter vector ``prm`` (fixed for a press) and the state vector ``st`` (updated in
place) is given by the ``P_*`` and ``S_*`` indices below.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit  # type: ignore[import-untyped]

__all__ = ["N_PRM", "N_ST", "impedance_torque", "patch_pose", "sensed_force"]

# prm: the press's fixed parameters
P_D = 0  # press direction, 3
P_START = 3  # tool point at the press's start, 3
P_R0 = 6  # tool orientation held (row-major 3x3), 9
P_KN = 15  # stiffness along the press (N/m)
P_DN = 16  # damping along the press (N s/m)
P_DT = 17  # damping across (N s/m)
P_KL = 18  # stiffness across (N/m)
P_KROT = 19
P_DROT = 20
P_ACC = 21  # the reference velocity's largest change per step (m/s)
P_DTS = 22  # time step (s)
P_SPEED = 23  # approach speed (m/s)
P_GAIN = 24  # force law gain (m/s/N)
P_FT = 25  # force target (N)
P_SIGN = 26  # the sensor's sign convention
P_GD = 27  # the chest piece's weight along the press (N)
P_ALPHA = 28  # the force filter's coefficient
N_PRM = 29
# st: the controller's state
S_XD = 0  # reference travel along the press (m)
S_VD = 1  # reference velocity (m/s)
S_FF = 2  # filtered sensed force (N)
S_FRAC = 3  # largest |tau| / limit so far
N_ST = 4


@njit(cache=True, nogil=True)
def impedance_torque(  # pragma: no cover - compiled; tests/test_mujoco_control.py checks it against Python
    jac: np.ndarray, qvel: np.ndarray, tip_p: np.ndarray, tip_r: np.ndarray, bias: np.ndarray,
    ctrl: np.ndarray, tau_max: np.ndarray, prm: np.ndarray, st: np.ndarray, regulate: bool,
) -> None:
    """One control update: the reference moves on (the press's force law on the filtered force), the
    impedance force and torque at the tool point map to joint torques ``J^T (F, T) + qfrc_bias``, clamped
    to ``tau_max`` and written into ``ctrl``; ``st[S_FRAC]`` keeps the largest torque fraction."""
    dt = prm[P_DTS]
    d0, d1, d2 = prm[P_D], prm[P_D + 1], prm[P_D + 2]
    speed = prm[P_SPEED]
    if regulate:
        vd_cmd = max(-speed, min(speed, prm[P_GAIN] * (prm[P_FT] - st[S_FF])))
    else:
        vd_cmd = speed
    a = prm[P_ACC]
    vd_prev = st[S_VD]
    vd = vd_prev + max(-a, min(a, vd_cmd - vd_prev))
    st[S_VD] = vd
    st[S_XD] += vd * dt
    xd = st[S_XD]
    q0, q1, q2, q3, q4, q5 = qvel[0], qvel[1], qvel[2], qvel[3], qvel[4], qvel[5]
    v = np.empty(6)
    for k in range(6):
        v[k] = jac[k, 0] * q0 + jac[k, 1] * q1 + jac[k, 2] * q2 + jac[k, 3] * q3 + jac[k, 4] * q4 + jac[k, 5] * q5
    v0, v1, v2, o0, o1, o2 = v[0], v[1], v[2], v[3], v[4], v[5]
    t0, t1, t2 = tip_p[0], tip_p[1], tip_p[2]
    s0, s1, s2 = prm[P_START], prm[P_START + 1], prm[P_START + 2]
    e0, e1, e2 = s0 + xd * d0 - t0, s1 + xd * d1 - t1, s2 + xd * d2 - t2
    en = e0 * d0 + e1 * d1 + e2 * d2
    vn = v0 * d0 + v1 * d1 + v2 * d2
    kl, dtn = prm[P_KL], prm[P_DT]
    c = (prm[P_KN] - kl) * en + prm[P_DN] * (vd - vn) + dtn * vn
    f0, f1, f2 = kl * e0 - dtn * v0 + c * d0, kl * e1 - dtn * v1 + c * d1, kl * e2 - dtn * v2 + c * d2
    # orientation error: the rotation vector of r0 r^T
    m = np.empty((3, 3))
    for i in range(3):
        a0, a1, a2 = prm[P_R0 + 3 * i], prm[P_R0 + 3 * i + 1], prm[P_R0 + 3 * i + 2]
        for j in range(3):
            m[i, j] = a0 * tip_r[j, 0] + a1 * tip_r[j, 1] + a2 * tip_r[j, 2]
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        qw = 0.5 * math.sqrt(1.0 + tr)
        k4 = 0.25 / qw
        qx, qy, qz = (m[2, 1] - m[1, 2]) * k4, (m[0, 2] - m[2, 0]) * k4, (m[1, 0] - m[0, 1]) * k4
    else:  # more than 90 degrees off (never in a press): Shepperd's branch on the largest diagonal
        if m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
            s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            qw, qx, qy, qz = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
        elif m[1, 1] >= m[2, 2]:
            s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            qw, qx, qy, qz = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
        else:
            s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            qw, qx, qy, qz = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
        if qw < 0.0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
    sn = math.sqrt(qx * qx + qy * qy + qz * qz)
    g = 2.0 * math.atan2(sn, qw) / sn if sn > 1e-15 else 2.0
    w0, w1, w2 = qx * g, qy * g, qz * g
    kr, dr = prm[P_KROT], prm[P_DROT]
    u0, u1, u2 = kr * w0 - dr * o0, kr * w1 - dr * o1, kr * w2 - dr * o2
    frac = st[S_FRAC]
    for j in range(6):
        tau = (jac[0, j] * f0 + jac[1, j] * f1 + jac[2, j] * f2 + jac[3, j] * u0 + jac[4, j] * u1
               + jac[5, j] * u2 + bias[j])
        lim = tau_max[j]
        t = min(max(tau, -lim), lim)
        ctrl[j] = t
        r = abs(t) / lim
        if r > frac:
            frac = r
    st[S_FRAC] = frac


@njit(cache=True, nogil=True)
def sensed_force(  # pragma: no cover - compiled; tests/test_mujoco_control.py checks it against Python
    ft_r: np.ndarray, ft_f: np.ndarray, prm: np.ndarray, st: np.ndarray, noise: float,
) -> float:
    """After the step: the sensor's force on the chest piece along the press line (N, noise-free; the
    weight removed), and the filtered force ``st[S_FF]`` updated with it plus ``noise``."""
    d0, d1, d2 = prm[P_D], prm[P_D + 1], prm[P_D + 2]
    g0, g1, g2 = ft_f[0], ft_f[1], ft_f[2]
    sd = (
        d0 * (ft_r[0, 0] * g0 + ft_r[0, 1] * g1 + ft_r[0, 2] * g2)
        + d1 * (ft_r[1, 0] * g0 + ft_r[1, 1] * g1 + ft_r[1, 2] * g2)
        + d2 * (ft_r[2, 0] * g0 + ft_r[2, 1] * g1 + ft_r[2, 2] * g2)
    )
    f_true = -(prm[P_SIGN] * sd + prm[P_GD])
    st[S_FF] += prm[P_ALPHA] * (f_true + noise - st[S_FF])
    return f_true


@njit(cache=True, nogil=True)
def _surface_height(h: np.ndarray, gx: np.ndarray, gy: np.ndarray, x0: float, y0: float, res: float,
                    x: float, y: float) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """``Surface.height`` (the same arithmetic): bilinear height and interpolated node slopes."""
    ny, nx = h.shape
    u = min(max((x - x0) / res, 0.0), nx - 1.000001)
    v = min(max((y - y0) / res, 0.0), ny - 1.000001)
    j, i = int(u), int(v)
    fu, fv = u - j, v - i
    w00, w01, w10, w11 = (1 - fv) * (1 - fu), (1 - fv) * fu, fv * (1 - fu), fv * fu
    hh = w00 * h[i, j] + w01 * h[i, j + 1] + w10 * h[i + 1, j] + w11 * h[i + 1, j + 1]
    hx = w00 * gx[i, j] + w01 * gx[i, j + 1] + w10 * gx[i + 1, j] + w11 * gx[i + 1, j + 1]
    hy = w00 * gy[i, j] + w01 * gy[i, j + 1] + w10 * gy[i + 1, j] + w11 * gy[i + 1, j + 1]
    return hh, hx, hy


@njit(cache=True, nogil=True)
def patch_pose(  # pragma: no cover - compiled; tests/test_mujoco_control.py checks it against Python
    cp: np.ndarray, sw: np.ndarray, ws: np.ndarray, h: np.ndarray, gx: np.ndarray, gy: np.ndarray,
    x0: float, y0: float, res: float, clearance: float, half: float, out_pos: np.ndarray, out_quat: np.ndarray,
) -> float:
    """The tangent patch under the chest piece's centre ``cp`` (``MujocoWorld.place_patch``, the same
    arithmetic): returns the centre's height over the surface minus ``clearance``; where that is not
    positive, writes the patch's pose (``out_pos``, ``out_quat`` w-x-y-z, world frame) on the tangent
    plane at the centre's foot on the surface (two projections). ``sw``/``ws``: side from world and back
    (4x4), ``h``/``gx``/``gy`` the side's heights and node slopes."""
    c0, c1, c2 = cp[0], cp[1], cp[2]
    cx = sw[0, 0] * c0 + sw[0, 1] * c1 + sw[0, 2] * c2 + sw[0, 3]
    cy = sw[1, 0] * c0 + sw[1, 1] * c1 + sw[1, 2] * c2 + sw[1, 3]
    cz = sw[2, 0] * c0 + sw[2, 1] * c1 + sw[2, 2] * c2 + sw[2, 3]
    x, y = cx, cy
    hh, hx, hy = _surface_height(h, gx, gy, x0, y0, res, x, y)
    gap = cz - hh - clearance
    if gap > 0.0:
        return gap
    for _ in range(2):
        inv = 1.0 / math.sqrt(hx * hx + hy * hy + 1.0)
        nx, ny, nz = -hx * inv, -hy * inv, inv
        dist = (cx - x) * nx + (cy - y) * ny + (cz - hh) * nz
        x, y = cx - dist * nx, cy - dist * ny
        hh, hx, hy = _surface_height(h, gx, gy, x0, y0, res, x, y)
    inv = 1.0 / math.sqrt(hx * hx + hy * hy + 1.0)
    n0, n1, n2 = -hx * inv, -hy * inv, inv
    # patch frame: z along the normal, x the side frame's x made orthogonal to it
    e0, e1, e2 = 1.0 - n0 * n0, -n0 * n1, -n0 * n2
    el = 1.0 / math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    e0, e1, e2 = e0 * el, e1 * el, e2 * el
    f0, f1, f2 = n1 * e2 - n2 * e1, n2 * e0 - n0 * e2, n0 * e1 - n1 * e0
    cols = np.empty((3, 3))
    cols[0, 0], cols[0, 1], cols[0, 2] = e0, e1, e2
    cols[1, 0], cols[1, 1], cols[1, 2] = f0, f1, f2
    cols[2, 0], cols[2, 1], cols[2, 2] = n0, n1, n2
    r = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            r[i, k] = ws[i, 0] * cols[k, 0] + ws[i, 1] * cols[k, 1] + ws[i, 2] * cols[k, 2]
    fx, fy, fz = x - half * n0, y - half * n1, hh - half * n2
    for i in range(3):
        out_pos[i] = ws[i, 0] * fx + ws[i, 1] * fy + ws[i, 2] * fz + ws[i, 3]
    # unit quaternion of r (Shepperd's method, as mujoco_world._quat_of)
    t = r[0, 0] + r[1, 1] + r[2, 2]
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        out_quat[0] = 0.25 * s
        out_quat[1] = (r[2, 1] - r[1, 2]) / s
        out_quat[2] = (r[0, 2] - r[2, 0]) / s
        out_quat[3] = (r[1, 0] - r[0, 1]) / s
        return gap
    a = 0
    if r[1, 1] > r[a, a]:
        a = 1
    if r[2, 2] > r[a, a]:
        a = 2
    b, c = (a + 1) % 3, (a + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + r[a, a] - r[b, b] - r[c, c], 1e-12))
    out_quat[0] = (r[c, b] - r[b, c]) / s
    out_quat[1 + a] = 0.25 * s
    out_quat[1 + b] = (r[b, a] + r[a, b]) / s
    out_quat[1 + c] = (r[c, a] + r[a, c]) / s
    return gap


@njit(cache=True, nogil=True)
def joint_acc(  # pragma: no cover - compiled
    q_ref: np.ndarray, qd_ref: np.ndarray, qpos: np.ndarray, qvel: np.ndarray, kp: float, kd: float,
    out: np.ndarray,
) -> None:
    """The computed-torque controller's acceleration ``kp (q_ref - q) + kd (qd_ref - qd)`` into ``out``."""
    for j in range(out.shape[0]):
        out[j] = kp * (q_ref[j] - qpos[j]) + kd * (qd_ref[j] - qvel[j])


@njit(cache=True, nogil=True)
def clamp_torque(  # pragma: no cover - compiled
    tau: np.ndarray, bias: np.ndarray, ctrl: np.ndarray, tau_max: np.ndarray,
) -> float:
    """``tau + bias`` clamped to ``+-tau_max`` into ``ctrl``; returns the largest ``|ctrl| / tau_max``."""
    frac = 0.0
    for j in range(ctrl.shape[0]):
        lim = tau_max[j]
        t = min(max(tau[j] + bias[j], -lim), lim)
        ctrl[j] = t
        r = abs(t) / lim
        if r > frac:
            frac = r
    return frac

"""Motion targets for auscultation: approach and contact poses, pose algebra, linear-move timing.

Paper (Zhu et al., RA-L 2022, Sec. "Motion control"): to auscultate at surface point ``p`` with outward
normal ``n``, the stethoscope frame first goes to ``p_o = p + d_o n`` (``d_o = 0.08`` m) with its z axis
on ``-n``; from there it presses along ``-n`` at 0.03 m/s until the force along ``n`` reaches 7 N.
Moves are Cartesian straight lines under ``v_max = 0.065`` m/s and ``w_max = 1.0`` rad/s.

Poses are ``Pose7 = (x, y, z, qx, qy, qz, qw)`` (metres, unit quaternion, scalar last, as
:class:`scipy.spatial.transform.Rotation` uses), the same layout as the log's messages.
Quaternion algebra (conversion, slerp, angles) uses scipy's ``Rotation``; only the tool-frame
construction from a normal is written here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "D_O_M",
    "PRESS_SPEED_M_S",
    "V_MAX_M_S",
    "W_MAX_RAD_S",
    "MotionError",
    "Pose7",
    "approach_pose",
    "contact_pose",
    "interpolate_pose",
    "linear_move_duration",
    "matrix_from_pose",
    "pose_from_matrix",
    "pose_distance",
    "quat_angle",
    "tool_rotation",
]

Pose7 = tuple[float, float, float, float, float, float, float]

#: Approach offset along the outward normal (paper: d_o = 0.08 m).
D_O_M = 0.08
#: Cartesian linear speed limit (paper: 0.065 m/s).
V_MAX_M_S = 0.065
#: Cartesian angular speed limit (paper: 1.0 rad/s).
W_MAX_RAD_S = 1.0
#: Press approach speed (paper: 0.03 m/s).
PRESS_SPEED_M_S = 0.03


class MotionError(ValueError):
    """Bad input to a motion helper (non-finite point, zero normal, bad quaternion, bad limits)."""


def _vec3(v: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise MotionError(f"{what} must be 3 finite numbers, got {np.asarray(v).tolist()!r}")
    return a


def _unit(v: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    a = _vec3(v, what)
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise MotionError(f"{what} has zero length; give a unit direction")
    return a / n


def _check_pose(pose: Sequence[float]) -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (7,) or not np.all(np.isfinite(p)):
        raise MotionError(f"a pose must be 7 finite numbers (x, y, z, qx, qy, qz, qw), got {list(pose)!r}")
    qn = float(np.linalg.norm(p[3:]))
    if abs(qn - 1.0) > 1e-3:
        raise MotionError(f"pose quaternion has norm {qn:.4f}; give a unit quaternion (qx, qy, qz, qw)")
    return p


def tool_rotation(normal: Sequence[float] | np.ndarray, up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation matrix of the stethoscope frame whose z axis is ``-n`` (pointing into the body).

    The tool x axis is the component of ``up`` orthogonal to z (so the chest piece's cable side stays up,
    a deterministic choice for an axisymmetric tool); if ``up`` is parallel to ``n``, the base x axis is
    used instead. Columns: ``[x, y = z cross x, z]``.
    """
    z = -_unit(normal, "normal")
    ref = _unit(up, "up")
    x = ref - float(ref @ z) * z
    if float(np.linalg.norm(x)) < 1e-6:
        ref = np.array([1.0, 0.0, 0.0])
        x = ref - float(ref @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def pose_from_matrix(t: np.ndarray) -> Pose7:
    """``(x, y, z, qx, qy, qz, qw)`` of a 4x4 homogeneous transform (quaternion with qw >= 0)."""
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (4, 4):
        raise MotionError(f"expected a 4x4 transform, got shape {t.shape}")
    q = Rotation.from_matrix(t[:3, :3]).as_quat()
    if q[3] < 0:
        q = -q
    p = t[:3, 3]
    return (float(p[0]), float(p[1]), float(p[2]), float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def matrix_from_pose(pose: Sequence[float]) -> np.ndarray:
    """4x4 homogeneous transform of a ``Pose7``."""
    p = _check_pose(pose)
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(p[3:]).as_matrix()
    t[:3, 3] = p[:3]
    return t


def approach_pose(
    point: Sequence[float] | np.ndarray, normal: Sequence[float] | np.ndarray, d_o: float = D_O_M
) -> Pose7:
    """Stethoscope pose ``d_o`` out along the outward normal: position ``p + d_o n``, tool z on ``-n``."""
    if not (math.isfinite(d_o) and d_o >= 0.0):
        raise MotionError(f"d_o={d_o!r} must be a finite distance >= 0 m")
    p = _vec3(point, "point")
    n = _unit(normal, "normal")
    t = np.eye(4)
    t[:3, :3] = tool_rotation(n)
    t[:3, 3] = p + d_o * n
    return pose_from_matrix(t)


def contact_pose(point: Sequence[float] | np.ndarray, normal: Sequence[float] | np.ndarray) -> Pose7:
    """Stethoscope pose touching the surface at ``point`` (``approach_pose`` with ``d_o = 0``)."""
    return approach_pose(point, normal, 0.0)


def quat_angle(q1: Sequence[float] | np.ndarray, q2: Sequence[float] | np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) between two unit quaternions: ``2 acos(|<q1, q2>|)``."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    d = abs(float(a @ b) / (float(np.linalg.norm(a)) * float(np.linalg.norm(b))))
    return 2.0 * math.acos(min(1.0, d))


def pose_distance(a: Sequence[float], b: Sequence[float]) -> tuple[float, float]:
    """``(translation distance m, rotation angle rad)`` between two poses."""
    pa, pb = _check_pose(a), _check_pose(b)
    return float(np.linalg.norm(pa[:3] - pb[:3])), quat_angle(pa[3:], pb[3:])


def linear_move_duration(a: Sequence[float], b: Sequence[float], v_max: float, w_max: float) -> float:
    """Time of a Cartesian straight-line move from ``a`` to ``b`` under speed limits.

    Both the translation and the rotation (slerp) run at a constant rate, synchronised, so the move takes
    ``T = max(||p_b - p_a|| / v_max, angle(q_a, q_b) / w_max)`` (acceleration phases are neglected, as in
    the paper's velocity-limited moves).
    """
    if not (math.isfinite(v_max) and v_max > 0 and math.isfinite(w_max) and w_max > 0):
        raise MotionError(f"v_max={v_max!r} m/s and w_max={w_max!r} rad/s must both be > 0")
    dist, ang = pose_distance(a, b)
    return max(dist / v_max, ang / w_max)


def interpolate_pose(
    a: Sequence[float], b: Sequence[float], s: float | Sequence[float] | np.ndarray
) -> list[Pose7]:
    """Poses at fractions ``s`` in [0, 1] of the straight line from ``a`` to ``b`` (lerp + slerp)."""
    pa, pb = _check_pose(a), _check_pose(b)
    ss = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), 0.0, 1.0)
    slerp = Slerp([0.0, 1.0], Rotation.from_quat(np.vstack([pa[3:], pb[3:]])))
    quats = slerp(ss).as_quat()
    out: list[Pose7] = []
    for si, q in zip(ss, quats, strict=True):
        p = pa[:3] + si * (pb[:3] - pa[:3])
        if q[3] < 0:
            q = -q
        out.append(
            (float(p[0]), float(p[1]), float(p[2]), float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        )
    return out

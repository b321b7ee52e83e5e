"""A UR5e-like 6-DOF arm holding a stethoscope: forward kinematics, IK (ikpy) and reachability.

The chain is the Universal Robots UR5e in its published Denavit-Hartenberg parameters
(d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m;
alpha = [pi/2, 0, 0, pi/2, -pi/2, 0]), written as URDF-style links for ikpy (each DH row
``Rot_z(q_i) Trans_z(d_i) Trans_x(a_i) Rot_x(alpha_i)`` becomes the origin ``(a_i, 0, d_i)``, rpy
``(alpha_i, 0, 0)`` of the next joint), followed by a fixed stethoscope tool of length ``tool_length_m``
along the flange z axis. The stethoscope frame's z axis is the chest-piece axis.

IK is ikpy's (``Chain.inverse_kinematics_frame``, scipy least squares on position and full orientation),
warm-started from the caller's seed configuration; a solution is accepted only if its forward
kinematics is within ``pos_tol`` / ``rot_tol`` of the target (ikpy returns its best effort otherwise).
Joint limits: +-2 pi for the shoulder pan and the wrists, +-pi for the shoulder lift and elbow
(the UR5e's ranges, with the usual self-collision restriction of the elbow).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "DH_A",
    "DH_ALPHA",
    "DH_D",
    "HOME_JOINTS",
    "JOINT_LIMITS",
    "LINK_NAMES",
    "LINK_RADII_M",
    "TABLE_CENTER_M",
    "TABLE_CLEARANCE_M",
    "TABLE_HALF_M",
    "WRIST_SINGULAR_MIN_RAD",
    "KinematicsError",
    "UR5eKinematics",
    "chain_frames",
    "link_points",
    "table_clearance",
    "wrist_singularity",
]

DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
JOINT_LIMITS: tuple[tuple[float, float], ...] = (
    (-2 * math.pi, 2 * math.pi),
    (-math.pi, math.pi),
    (-math.pi, math.pi),
    (-2 * math.pi, 2 * math.pi),
    (-2 * math.pi, 2 * math.pi),
    (-2 * math.pi, 2 * math.pi),
)
#: Home configuration: the stethoscope at (0.40, 0.00, 0.30) m in the base frame, pointing along base +x
#: (towards the patient), found once by this module's IK.
HOME_JOINTS: tuple[float, ...] = (2.310134, -2.221511, 2.481814, -0.260418, 0.739338, 1.570796)
#: the links' collision radii (m): capsules from each joint's origin to the next one's (the last to the
#: flange), as in the MuJoCo cell's model
LINK_RADII_M = (0.06, 0.054, 0.045, 0.04, 0.04, 0.035)
#: the tool's collision radius (m): the chest piece, taken along the whole tool from the flange
TOOL_RADIUS_M = 0.02
#: the table the arm is mounted on (base frame, m): its top at z = 0, 0.8 m x 0.8 m around the base, 4 cm
#: thick (the MuJoCo cell's ``table`` geom); the patient sits beyond its edge, partly below its top
TABLE_CENTER_M = (0.0, 0.0, -0.02)
TABLE_HALF_M = (0.4, 0.4, 0.02)
#: how far from the table every link but the base must stay (m)
TABLE_CLEARANCE_M = 0.005
#: how close (rad) to its singularity (wrist 2 at 0 or pi) a line may take the wrist: there a
#: torque-controlled arm's Cartesian controller loses the wrist (the MuJoCo cell's press flipped it,
#: seed 15 of the 20-patient study)
WRIST_SINGULAR_MIN_RAD = 0.1
LINK_NAMES = ("base", "upper arm", "forearm", "wrist 1", "wrist 2", "wrist 3", "stethoscope")


def chain_frames(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The DH chain of the module docstring in numpy, for a batch of configurations ``q`` (n, 6): the
    joint origins and the flange ``(n, 7, 3)``, the joint axes ``(n, 6, 3)`` and the flange's x, y, z axes
    (each ``(n, 3)``), base frame. (The MuJoCo cell's model is the same chain.)"""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 6)
    n = len(q)
    x = np.zeros((n, 3))
    y = np.zeros((n, 3))
    z = np.zeros((n, 3))
    x[:, 0] = 1.0
    y[:, 1] = 1.0
    z[:, 2] = 1.0
    o = np.zeros((n, 3))
    axes = np.empty((n, 6, 3))
    origins = np.empty((n, 7, 3))
    a_p = d_p = al_p = 0.0
    for i in range(7):
        o = o + a_p * x + d_p * z
        ca, sa = math.cos(al_p), math.sin(al_p)
        y, z = ca * y + sa * z, -sa * y + ca * z
        origins[:, i] = o
        if i == 6:
            break
        axes[:, i] = z
        c, s_ = np.cos(q[:, i])[:, None], np.sin(q[:, i])[:, None]
        x, y = c * x + s_ * y, -s_ * x + c * y
        a_p, d_p, al_p = DH_A[i], DH_D[i], DH_ALPHA[i]
    return origins, axes, x, y, z


def link_points(q: np.ndarray, tool_length_m: float) -> np.ndarray:
    """The chain's joint origins, flange and tool point for a batch of configurations ``q`` (n, 6):
    ``(n, 8, 3)`` in the base frame."""
    origins, _, _, _, z = chain_frames(q)
    return np.concatenate([origins, (origins[:, 6] + tool_length_m * z)[:, None]], axis=1)


def table_clearance(q: np.ndarray, tool_length_m: float, per_link: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Per configuration (``q`` (n, 6)): the smallest gap (m) between the table (``TABLE_*``) and any link
    but the base, which stands on it (capsules of ``LINK_RADII_M`` and the tool's ``TOOL_RADIUS_M``,
    sampled at ``per_link`` spheres each; negative: into the table), and which link (an index into
    ``LINK_NAMES``)."""
    pts = link_points(q, tool_length_m)[:, 1:]  # from the shoulder on
    u = np.linspace(0.0, 1.0, per_link)[None, None, :, None]
    seg = pts[:, :-1, None, :] + u * (pts[:, 1:, None, :] - pts[:, :-1, None, :])  # (n, 6, per_link, 3)
    over = np.maximum(np.abs(seg - np.array(TABLE_CENTER_M)) - np.array(TABLE_HALF_M), 0.0)
    radii = np.array((*LINK_RADII_M[1:], TOOL_RADIUS_M))
    gap = (np.sqrt(np.sum(over * over, axis=-1)) - radii[None, :, None]).min(axis=2)  # (n, 6)
    k = np.argmin(gap, axis=1)
    return gap[np.arange(len(gap)), k], k + 1


def wrist_singularity(q: np.ndarray) -> np.ndarray:
    """Per configuration: how far (rad) wrist 2 is from its singularity (0 or pi)."""
    q5 = np.mod(np.asarray(q, dtype=np.float64).reshape(-1, 6)[:, 4], math.pi)
    return np.asarray(np.minimum(q5, math.pi - q5))


class KinematicsError(ValueError):
    """Bad input to the kinematics (wrong number of joints, non-finite values, bad transform)."""


@dataclass(frozen=True)
class IKResult:
    """An IK answer: ``joints`` (6,), whether it meets the tolerances, and its residual errors."""

    joints: np.ndarray
    ok: bool
    pos_err_m: float
    rot_err_rad: float


class UR5eKinematics:
    """UR5e-like arm with a stethoscope tool; see the module docstring for the chain."""

    def __init__(self, tool_length_m: float = 0.12, pos_tol: float = 1e-3, rot_tol: float = 1e-2) -> None:
        from ikpy.chain import Chain
        from ikpy.link import OriginLink, URDFLink

        if not (0.0 <= tool_length_m <= 0.5):
            raise KinematicsError(f"tool_length_m={tool_length_m} must be in 0..0.5 m")
        self.tool_length_m = float(tool_length_m)
        self.pos_tol = float(pos_tol)
        self.rot_tol = float(rot_tol)
        links: list[object] = [OriginLink()]
        prev_t = np.zeros(3)
        prev_r = np.zeros(3)
        names = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
        for i, name in enumerate(names):
            links.append(
                URDFLink(
                    name=name,
                    origin_translation=prev_t.copy(),
                    origin_orientation=prev_r.copy(),
                    rotation=np.array([0.0, 0.0, 1.0]),
                    bounds=JOINT_LIMITS[i],
                )
            )
            prev_t = np.array([DH_A[i], 0.0, DH_D[i]])
            prev_r = np.array([DH_ALPHA[i], 0.0, 0.0])
        links.append(
            URDFLink(
                name="flange",
                origin_translation=prev_t,
                origin_orientation=prev_r,
                joint_type="fixed",
            )
        )
        links.append(
            URDFLink(
                name="stethoscope",
                origin_translation=np.array([0.0, 0.0, self.tool_length_m]),
                origin_orientation=np.zeros(3),
                joint_type="fixed",
            )
        )
        mask = [False] + [True] * 6 + [False, False]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self._chain = Chain(links, active_links_mask=mask, name="ur5e_stethoscope")

    @staticmethod
    def _q6(q: Sequence[float] | np.ndarray) -> np.ndarray:
        a = np.asarray(q, dtype=np.float64).reshape(-1)
        if a.shape != (6,) or not np.all(np.isfinite(a)):
            raise KinematicsError(f"expected 6 finite joint angles (rad), got {np.asarray(q).tolist()!r}")
        return a

    def _full(self, q: np.ndarray) -> np.ndarray:
        return np.concatenate([[0.0], q, [0.0, 0.0]])

    def fk(self, q: Sequence[float] | np.ndarray) -> np.ndarray:
        """4x4 base_from_stethoscope transform of joint angles ``q`` (rad)."""
        return np.asarray(self._chain.forward_kinematics(self._full(self._q6(q))), dtype=np.float64)

    def within_limits(self, q: Sequence[float] | np.ndarray) -> bool:
        a = self._q6(q)
        return all(lo - 1e-9 <= v <= hi + 1e-9 for v, (lo, hi) in zip(a, JOINT_LIMITS, strict=True))

    def ik(self, target: np.ndarray, seed: Sequence[float] | np.ndarray) -> IKResult:
        """Joint angles reaching the 4x4 ``target`` stethoscope pose, warm-started at ``seed``.

        ``ok`` is True when the forward kinematics of the answer is within ``pos_tol`` (m) and ``rot_tol``
        (rad) of the target. Errors: ``pos_err = ||p_fk - p||``, ``rot_err = angle(R_fk^T R)``.
        """
        t = np.asarray(target, dtype=np.float64)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise KinematicsError("IK target must be a finite 4x4 homogeneous transform")
        q0 = self._q6(seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            full = self._chain.inverse_kinematics_frame(
                t, initial_position=self._full(q0), orientation_mode="all"
            )
        q = np.asarray(full[1:7], dtype=np.float64)
        return self._check(q, t)

    def _check(self, q: np.ndarray, t: np.ndarray) -> IKResult:
        f = self.fk(q)
        pos_err = float(np.linalg.norm(f[:3, 3] - t[:3, 3]))
        c = (float(np.trace(f[:3, :3].T @ t[:3, :3])) - 1.0) / 2.0
        rot_err = math.acos(max(-1.0, min(1.0, c)))
        ok = pos_err <= self.pos_tol and rot_err <= self.rot_tol and self.within_limits(q)
        return IKResult(q, ok, pos_err, rot_err)

    def reachable(self, target: np.ndarray, seed: Sequence[float] | np.ndarray = HOME_JOINTS) -> bool:
        """Whether IK from ``seed`` finds a configuration within tolerance of ``target``."""
        return self.ik(target, seed).ok

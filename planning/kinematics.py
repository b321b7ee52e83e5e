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
    "KinematicsError",
    "UR5eKinematics",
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

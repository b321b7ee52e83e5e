"""The simulated patient: body surface, true landmarks, true sound-quality field, tissue and vital signs.

Everything follows from one integer seed (``Patient.generate(seed)``): BMI (uniform 17-36 as in the
paper's subjects, unless given), sex, height, a patient-specific body shape and *true* landmarks from
:func:`auscultate.planning.body_model.make_body` (moved 0.5-2 cm in the coronal plane from where the clinical rules
put them, i.e. where registration of the reference would), tissue stiffness, heart and respiratory rates,
an optional murmur, and the patient's pose in front of the robot for each side.

True quality field
------------------
For structure ``s`` on side ``side`` with true landmarks ``l_k`` (body-frame coronal x, y), at coronal
point ``x = (x, y)``::

    q(x) = clip( max_k A_k exp(-(sqrt(d_k^2 + c^2) - c) / w) * r(x), 0, 1 ),   d_k = ||x - l_k||
    r(x) = 1 - rho * (1 + cos(2 pi (y + |x| tan(beta) - y_ics) / P)) / 2

* ``max_k A_k exp(-d / w)`` is the paper's negative exponential at each landmark (the same family as the
  prior map of :mod:`auscultate.planning.prior`, ``w`` = 2.2-2.8 cm), with a soft core ``c = 1.5 cm``: beyond a
  few cm it is the plain exponential, but it is smooth (quadratic) at the landmark instead of a cusp.
  A cusp's slope (1/w) would beat any smooth attenuation and pin every optimum to the landmark; with the
  soft core the rib pattern below moves the best point by up to about a centimetre.
* ``A_k = A_0 * h(BMI) * u_k``: ``A_0 = 0.95``, ``h = 1 - 0.35 clip((BMI - 22) / 14, 0, 1)`` (subcutaneous
  fat attenuates chest sounds, so heavy patients sound worse everywhere), ``u_k ~ U(0.8, 1.0)`` per
  region (individual anatomy).
* ``r`` is rib attenuation: bone over the chest wall damps sound, intercostal spaces pass it. It is
  periodic in ``y`` with the rib period ``P = 0.045 m`` x the body's rib scale (2nd to 5th intercostal
  space spans three periods, matching the clinical-rule landmark spacing), depth ``rho = 0.30`` (front) /
  ``0.35`` (back: ribs and scapulae), and the ribs descend laterally by ``beta = 12 deg``. The phase puts
  an intercostal space (``r = 1``) at the *clinical-rule* 2nd intercostal space height ``y_ics``, but the
  true landmarks are offset from the rules, so the best point of a region is generally not the landmark
  itself (a registration-plus-BO system has something to find).
* The heart field exists only on the front (0 on the back); lungs on both sides.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from auscultate.logs.vocabulary import SIDES, Side, Structure
from auscultate.planning.body_model import BodyModel, BodyShape, landmark_xy, make_body
from auscultate.planning.types import HEART_LANDMARKS, LUNG_BACK_LANDMARKS, LUNG_FRONT_LANDMARKS

__all__ = ["Patient", "PatientError", "world_from_body_for"]


#: Distance (m) from the robot base to the most protruding landmark of the side facing the robot.
SURFACE_X_M = 0.62
#: Height (m, base frame) of the mean landmark height of the facing side.
LANDMARK_Z_M = 0.22
RIB_PERIOD_M = 0.045
RIB_SLOPE_RAD = math.radians(12.0)
RIB_DEPTH = {"front": 0.30, "back": 0.35}
SOFT_CORE_M = 0.015
A0 = 0.95


class PatientError(ValueError):
    """Bad patient parameters (BMI out of range, unknown side or structure, malformed point)."""


def world_from_body_for(
    body: BodyModel, side: Side, dx: float = 0.0, dy: float = 0.0, yaw: float = 0.0
) -> np.ndarray:
    """Pose (4x4, robot base from body) of a patient showing ``side`` to the robot.

    Base frame: x forward (towards the patient), z up. Front: the body's +z (out of the chest) points to
    base -x and its +y (up) to base +z, so the subject's left (+x) is base -y. Back: the body turns
    around, +z to base +x. The body is placed so that its most protruding landmark of that side is at
    ``x = 0.62 m`` and the mean landmark height at ``z = 0.22 m`` (comfortably in the arm's reach), then
    shifted by ``(dx, dy)`` and turned by ``yaw`` about the vertical (per-patient placement).
    """
    if side == "front":
        rot = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        names = HEART_LANDMARKS + LUNG_FRONT_LANDMARKS
        depth = max(float(body.landmarks[n][2]) for n in names)
    elif side == "back":
        rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        names = LUNG_BACK_LANDMARKS
        depth = max(-float(body.landmarks[n][2]) for n in names)
    else:
        raise PatientError(f"side={side!r} must be 'front' or 'back'")
    mean_y = float(np.mean([body.landmarks[n][1] for n in names]))
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.eye(4)
    t[:3, :3] = rz @ rot
    t[:3, 3] = np.array([SURFACE_X_M + depth + dx, dy, LANDMARK_Z_M - mean_y])
    return t


@dataclass(frozen=True, eq=False)
class Patient:
    """A seeded simulated patient (no real identity: the pseudonym is a hash of the seed)."""

    pseudonym: str
    body: BodyModel
    bmi: float
    stiffness_n_per_m: float
    heart_rate_bpm: float
    resp_rate_bpm: float
    murmur: bool
    world_from_body: dict[str, np.ndarray]
    damping_n_s_per_m: float
    amplitudes: dict[str, float]
    decay_m: float
    rib_period_m: float
    ics_y_m: float
    seed: int

    # ------------------------------------------------------------------------------ quality field
    def landmark_names(self, structure: Structure, side: Side) -> tuple[str, ...]:
        if structure == "heart":
            return HEART_LANDMARKS if side == "front" else ()
        if structure == "lung":
            return LUNG_FRONT_LANDMARKS if side == "front" else LUNG_BACK_LANDMARKS
        raise PatientError(f"structure={structure!r} must be 'heart' or 'lung'")

    def rib_factor(self, xy: np.ndarray, side: Side) -> np.ndarray:
        """``r(x)`` of the module docstring (1 in an intercostal space, ``1 - rho`` over a rib)."""
        x, y = xy[:, 0], xy[:, 1]
        phase = 2.0 * np.pi * (y + np.abs(x) * math.tan(RIB_SLOPE_RAD) - self.ics_y_m) / self.rib_period_m
        return np.asarray(1.0 - RIB_DEPTH[side] * 0.5 * (1.0 + np.cos(phase)))

    def quality_xy(self, structure: Structure, side: Side, xy: np.ndarray) -> np.ndarray:
        """True quality at body-frame coronal points ``xy`` (N, 2), in [0, 1]."""
        if side not in ("front", "back"):
            raise PatientError(f"side={side!r} must be 'front' or 'back'")
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        names = self.landmark_names(structure, side)
        if not names:
            return np.zeros(len(pts))
        bumps = np.stack(
            [
                self.amplitudes[n] * np.exp(-(np.hypot(d, SOFT_CORE_M) - SOFT_CORE_M) / self.decay_m)
                for n, d in ((n, np.linalg.norm(pts - self.body.landmarks[n][:2], axis=1)) for n in names)
            ]
        )
        return np.clip(bumps.max(axis=0) * self.rib_factor(pts, side), 0.0, 1.0)

    def body_point(self, side: Side, point_world: np.ndarray) -> np.ndarray:
        """A base-frame point expressed in the body frame for the pose showing ``side``."""
        if side not in self.world_from_body:
            raise PatientError(f"side={side!r} must be 'front' or 'back'")
        p = np.asarray(point_world, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise PatientError("point_world must be 3 finite numbers (metres, robot base frame)")
        t = self.world_from_body[side]
        return np.asarray(t[:3, :3].T @ (p - t[:3, 3]))

    def true_quality(self, structure: Structure, side: Side, point_world: np.ndarray) -> float:
        """True quality in [0, 1] at a base-frame point on the side facing the robot."""
        b = self.body_point(side, point_world)
        return float(self.quality_xy(structure, side, b[None, :2])[0])

    def best_point_xy(
        self, structure: Structure, side: Side, name: str, radius_m: float = 0.04
    ) -> tuple[np.ndarray, float]:
        """Coronal position and value of the field maximum within ``radius_m`` of landmark ``name``.

        Grid search at 2 mm; used by tests and benchmarks to score an exam's choices."""
        c = self.body.landmarks[name][:2]
        g = np.arange(-radius_m, radius_m + 1e-9, 0.002)
        gx, gy = np.meshgrid(g, g)
        xy = np.column_stack([gx.ravel(), gy.ravel()])
        xy = xy[np.linalg.norm(xy, axis=1) <= radius_m] + c
        q = self.quality_xy(structure, side, xy)
        i = int(np.argmax(q))
        return xy[i], float(q[i])

    # ---------------------------------------------------------------------------------- generate
    @staticmethod
    def generate(seed: int, bmi: float | None = None) -> Patient:
        """The patient of ``seed`` (same seed and BMI -> same patient). ``bmi`` None: uniform 17-36."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise PatientError(f"seed={seed!r} must be a non-negative integer")
        if bmi is not None and not (math.isfinite(bmi) and 15.0 <= bmi <= 45.0):
            raise PatientError(f"bmi={bmi!r} is outside 15..45 kg/m^2; give a plausible adult BMI or None")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x9A71E47]))
        b = float(rng.uniform(17.0, 36.0)) if bmi is None else float(bmi)
        sex: Literal["male", "female"] = "female" if rng.random() < 0.5 else "male"
        height = float(np.clip(rng.normal(1.77 if sex == "male" else 1.64, 0.06), 1.5, 2.0))
        body = make_body(BodyShape(bmi=b, height_m=height, sex=sex), rng, name=f"sim-patient-{seed}")
        stiff = (1700.0 - 45.0 * (min(max(b, 17.0), 36.0) - 17.0)) * float(np.exp(rng.normal(0.0, 0.1)))
        damping = float(rng.uniform(10.0, 20.0))
        hr = float(rng.uniform(60.0, 95.0))
        rr = float(rng.uniform(12.0, 20.0))
        murmur = bool(rng.random() < 0.2)
        h = 1.0 - 0.35 * float(np.clip((b - 22.0) / 14.0, 0.0, 1.0))
        amps = {
            n: A0 * h * float(rng.uniform(0.8, 1.0))
            for n in HEART_LANDMARKS + LUNG_FRONT_LANDMARKS + LUNG_BACK_LANDMARKS
        }
        decay = float(rng.uniform(0.022, 0.028))
        assert body.profile is not None
        rules = landmark_xy(body.profile, body.shape)
        ics_y = float(rules["heart-aortic"][1])
        poses: dict[str, np.ndarray] = {}
        for side in SIDES:
            dx, dy = rng.uniform(-0.015, 0.015, size=2)
            yaw = math.radians(float(rng.uniform(-4.0, 4.0)))
            poses[side] = world_from_body_for(body, side, float(dx), float(dy), yaw)
        pseud = "sim-" + hashlib.sha256(f"auscultate-sim-patient:{int(seed)}".encode()).hexdigest()[:6]
        return Patient(
            pseudonym=pseud,
            body=body,
            bmi=b,
            stiffness_n_per_m=stiff,
            heart_rate_bpm=hr,
            resp_rate_bpm=rr,
            murmur=murmur,
            world_from_body=poses,
            damping_n_s_per_m=damping,
            amplitudes=amps,
            decay_m=decay,
            rib_period_m=RIB_PERIOD_M * body.profile.rib_scale,
            ics_y_m=ics_y,
            seed=int(seed),
        )

"""The simulated cell: one patient in front of one arm, a depth camera, a stethoscope and a virtual clock.

:class:`SimWorld` is the shared state the simulated devices act on: the patient (and which side faces
the robot), the arm's joints and stethoscope pose, the contact state (point, normal, indentation, force)
and the :class:`~auscultate.adapters.contracts.SimClock`. Each device draws its randomness from its own
``np.random.Generator`` spawned from the world seed (``np.random.SeedSequence(seed).spawn``), so the
same seed gives the same world and the same replies to the same requests, whatever the order of devices
created. Simulated time never sleeps: devices advance the clock by the duration of their work.

Contact geometry uses Open3D's ``RaycastingScene`` on the patient mesh posed in the base frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.sim.patient import Patient
from auscultate.logs.vocabulary import Side, Structure
from auscultate.planning.kinematics import HOME_JOINTS, UR5eKinematics
from auscultate.planning.motion import Pose7, pose_from_matrix

if TYPE_CHECKING:
    from auscultate.planning.scan_sim import RayCaster

__all__ = ["DEVICE_STREAMS", "RayHit", "SimWorld"]


#: The random streams of a world, in spawn order (never reorder: it changes every seeded reply).
DEVICE_STREAMS: tuple[str, ...] = ("arm", "camera", "stethoscope", "operator")


@dataclass(frozen=True)
class RayHit:
    """First surface crossing along a ray: distance ``t`` (m), point, outward normal, entering or not."""

    t: float
    point: np.ndarray
    normal: np.ndarray
    entering: bool


class SimWorld:
    """Shared state of the simulated devices (see the module docstring)."""

    def __init__(
        self, patient: Patient, clock: SimClock, seed: int, kinematics: UR5eKinematics | None = None
    ) -> None:
        self.patient = patient
        self.clock = clock
        self.seed = int(seed)
        children = np.random.SeedSequence([int(seed), 0x5EED]).spawn(len(DEVICE_STREAMS))
        self.rngs: dict[str, np.random.Generator] = {
            name: np.random.default_rng(ss) for name, ss in zip(DEVICE_STREAMS, children, strict=True)
        }
        self.kin = kinematics if kinematics is not None else UR5eKinematics()
        self.facing: Side = "front"
        self.joints = np.array(HOME_JOINTS, dtype=np.float64)
        self.tool = self.kin.fk(self.joints)
        self.in_contact = False
        self.force_n = 0.0
        self.indentation_m = 0.0
        self.press_direction = np.zeros(3)
        self.contact_point: np.ndarray | None = None
        self.contact_normal: np.ndarray | None = None
        self.device_work_s = 0.0
        self._scenes: dict[str, object] = {}
        #: called after each :meth:`hold` with (start ns, seconds): the simulated arm streams its state
        self.hold_listeners: list[Callable[[int, float], np.ndarray | None]] = []

    @classmethod
    def generate(cls, seed: int, clock: SimClock, bmi: float | None = None) -> SimWorld:
        """The world of ``seed``: :meth:`Patient.generate` and device streams from the same seed."""
        return cls(Patient.generate(seed, bmi=bmi), clock, seed)

    def describe(self) -> dict[str, object]:
        """The simulated patient and cell, for the log's metadata (no real identity exists)."""
        p = self.patient
        return {
            "seed": self.seed,
            "patient": p.pseudonym,
            "bmi": round(p.bmi, 2),
            "sex": p.body.shape.sex,
            "height_m": round(p.body.shape.height_m, 3),
            "stiffness_n_per_m": round(p.stiffness_n_per_m, 1),
            "heart_rate_bpm": round(p.heart_rate_bpm, 1),
            "resp_rate_bpm": round(p.resp_rate_bpm, 1),
            "murmur": p.murmur,
            "arm": f"UR5e-like (ikpy), stethoscope tool {self.kin.tool_length_m:.2f} m",
        }

    # ------------------------------------------------------------------------------------ time
    def advance(self, seconds: float) -> None:
        """Advance the simulated clock by device work ``seconds`` (and count it)."""
        self.clock.advance(seconds)
        self.device_work_s += float(seconds)

    def hold(self, seconds: float) -> np.ndarray | None:
        """Advance the clock by ``seconds`` in which the arm holds still (a recording): the arm's state
        stream goes on meanwhile (:attr:`hold_listeners` get the start time and the duration). Returns the
        contact force over the hold (N, evenly spaced) where the arm simulates it, else None (the force
        stays :attr:`force_n`)."""
        t0 = self.clock.now_ns()
        self.advance(seconds)
        trace = None
        for cb in list(self.hold_listeners):
            r = cb(t0, float(seconds))
            if r is not None:
                trace = r
        return trace

    @property
    def sim_time_s(self) -> float:
        return self.clock.now_ns() * 1e-9

    # ---------------------------------------------------------------------------------- patient
    def present(self, side: Side) -> None:
        """The patient turns so that ``side`` faces the robot (the stethoscope is then off the body)."""
        if side not in ("front", "back"):
            raise ValueError(f"side={side!r} must be 'front' or 'back'")
        if side != self.facing:
            self.release_contact()
        self.facing = side

    @property
    def world_from_body(self) -> np.ndarray:
        return self.patient.world_from_body[self.facing]

    def scan_caster(self) -> RayCaster | None:
        """The depth camera's ray-cast backend for the facing side; None: the body mesh with Open3D
        (:func:`auscultate.planning.scan_sim.mesh_caster`)."""
        return None

    def _scene(self) -> object:
        import open3d as o3d

        sc = self._scenes.get(self.facing)
        if sc is None:
            t = self.world_from_body
            v = self.patient.body.vertices @ t[:3, :3].T + t[:3, 3]
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
            mesh.triangle.indices = o3d.core.Tensor.from_numpy(
                np.ascontiguousarray(self.patient.body.faces, dtype=np.int32)
            )
            sc = o3d.t.geometry.RaycastingScene()
            sc.add_triangles(mesh)
            self._scenes[self.facing] = sc
        return sc

    def raycast(self, origin: np.ndarray, direction: np.ndarray, max_dist: float) -> RayHit | None:
        """First crossing of the patient surface along ``origin + t d``, ``0 <= t <= max_dist``."""
        import open3d as o3d

        d = np.asarray(direction, dtype=np.float64)
        d = d / np.linalg.norm(d)
        o = np.asarray(origin, dtype=np.float64)
        ray = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(np.concatenate([o, d])[None, :], dtype=np.float32)
        )
        ans = self._scene().cast_rays(ray)  # type: ignore[attr-defined]
        t = float(ans["t_hit"].numpy()[0])
        if not np.isfinite(t) or t > max_dist:
            return None
        n = ans["primitive_normals"].numpy()[0].astype(np.float64)
        n = n / max(float(np.linalg.norm(n)), 1e-12)
        return RayHit(t, o + t * d, n, bool(float(n @ d) < 0.0))

    def segment_collides(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight segment a -> b enters the patient (an exit from inside is allowed)."""
        seg = np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64)
        length = float(np.linalg.norm(seg))
        if length < 1e-6:
            return False
        d = seg / length
        start = np.asarray(a, dtype=np.float64)
        travelled = 0.0
        for _ in range(4):
            hit = self.raycast(start, d, length - travelled)
            if hit is None:
                return False
            if hit.entering:
                return True
            travelled += hit.t + 1e-4
            start = start + (hit.t + 1e-4) * d
        return False

    def patient_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) of each base-frame point to the facing patient's surface."""
        import open3d as o3d

        sc = self._scene()
        q = o3d.core.Tensor.from_numpy(np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3)))
        return np.asarray(sc.compute_distance(q).numpy(), dtype=np.float64)  # type: ignore[attr-defined]

    def patient_front_x(self) -> float:
        """The facing patient's nearest point to the robot along the base frame's x (m)."""
        t = self.world_from_body
        return float((self.patient.body.vertices @ t[:3, :3].T + t[:3, 3])[:, 0].min())

    # ---------------------------------------------------------------------------------- contact
    def release_contact(self) -> None:
        self.in_contact = False
        self.force_n = 0.0
        self.indentation_m = 0.0
        self.contact_point = None
        self.contact_normal = None

    def quality_at_contact(self, structure: Structure) -> float:
        """True quality of ``structure`` at the current contact point (0 without contact)."""
        if not self.in_contact or self.contact_point is None:
            return 0.0
        return self.patient.true_quality(structure, self.facing, self.contact_point)

    # ------------------------------------------------------------------------------------- arm
    @property
    def tool_pose(self) -> Pose7:
        return pose_from_matrix(self.tool)

    def set_tool(self, tool: np.ndarray, joints: np.ndarray) -> None:
        self.tool = np.asarray(tool, dtype=np.float64).copy()
        self.joints = np.asarray(joints, dtype=np.float64).copy()

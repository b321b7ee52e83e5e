"""The simulated depth camera: a ray-cast, noisy, partial scan of the side facing the robot.

``scan(ScanRequest(side))`` first makes the patient present ``side`` to the robot (the world pose of the
body changes, see :func:`auscultate.adapters.sim.patient.world_from_body_for`), then calls
:func:`auscultate.planning.scan_sim.simulate_scan` (depth noise ``0.002 m * depth^2``, 2 % missing
returns, a camera 1 m from the body with a random aim and tilt) in the robot base frame, with the
world's ray-cast backend (:meth:`SimWorld.scan_caster`: Open3D on the patient mesh; in the MuJoCo world,
``mj_multiRay`` into its height fields).
A scan takes :data:`SCAN_DURATION_S` of simulated time (the Zenoh client advances its clock by the same
amount, so an exam sees the same time in-process or remote).
"""

from __future__ import annotations

import numpy as np

from auscultate.adapters.contracts import DepthCamera, DeviceFault
from auscultate.adapters.sim.world import SimWorld
from auscultate.logs.messages import PointCloud, ScanRequest
from auscultate.planning.motion import pose_from_matrix

__all__ = ["SCAN_DURATION_S", "SimCamera"]

#: Simulated time of one scan (capture and transfer), seconds.
SCAN_DURATION_S = 0.5


class SimCamera(DepthCamera):
    """Depth camera of a :class:`SimWorld`."""

    def __init__(
        self,
        world: SimWorld,
        *,
        camera_distance_m: float = 1.0,
        noise_m: float = 0.002,
        dropout: float = 0.02,
        device_id: str = "sim-depth-camera",
    ) -> None:
        self.world = world
        self.camera_distance_m = camera_distance_m
        self.noise_m = noise_m
        self.dropout = dropout
        self._device_id = device_id
        self._rng = world.rngs["camera"]

    @property
    def device_id(self) -> str:
        return self._device_id

    def scan(self, req: ScanRequest) -> PointCloud:
        from auscultate.planning.scan_sim import ScanSimError, simulate_scan

        if req.side not in ("front", "back"):
            raise DeviceFault(
                "camera", f"side={req.side!r} must be 'front' or 'back'", kind="invalid_request"
            )
        w = self.world
        w.present(req.side)
        try:
            pts, nrm, cam = simulate_scan(
                w.patient.body,
                req.side,
                self._rng,
                camera_distance_m=self.camera_distance_m,
                noise_m=self.noise_m,
                dropout=self.dropout,
                world_from_body=w.world_from_body,
                cast=w.scan_caster(),
            )
        except ScanSimError as e:
            raise DeviceFault("camera", str(e), kind="empty") from None
        w.advance(SCAN_DURATION_S)
        return PointCloud(
            side=req.side,
            points=np.ascontiguousarray(pts, dtype=np.float32),
            normals=np.ascontiguousarray(nrm, dtype=np.float32),
            camera_pose=pose_from_matrix(cam),
            device_id=self._device_id,
        )

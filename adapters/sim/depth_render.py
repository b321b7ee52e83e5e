"""The simulated patient as a RealSense camera sees it: depth images for the ``realsense-software`` driver.

:class:`SimDepthSource` is a :class:`~auscultate.adapters.realsense.SoftwareSource` whose frames are
ray-cast depth images (Open3D ``RaycastingScene``) of the simulated patient, posed as the world presents
it, and of a wall behind the patient (a real camera always sees the room; librealsense's hole filler
needs it). The stream is D435-like: 848x480 depth, pinhole intrinsics of an 87 deg wide depth field of
view, depth units 1 mm, and per-pixel depth noise of a stereo camera, ``sigma(z) = z^2 * subpixel /
(fx * baseline)`` (subpixel 0.08, baseline 50 mm: 3.8 mm at 1 m), independent in each frame, with 2 %
of the returns missing. The frames then go through the driver's own code path (librealsense's filters,
``rs.pointcloud``, the averaging, the extrinsic), exactly as a real camera's would.

The camera's pose is the cell file's extrinsic (base <- camera optical frame); the default,
:func:`default_extrinsic`, is 1 m in front of the patient's chest, looking at it, as the simulated
camera is.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from auscultate.adapters.realsense import SoftwareSource, pinhole_rays
from auscultate.adapters.sim.patient import LANDMARK_Z_M, SURFACE_X_M
from auscultate.adapters.sim.world import SimWorld
from auscultate.planning.body_model import BodyModel

__all__ = ["D435", "SimDepthSource", "d435_sigma", "default_extrinsic", "render_depth"]

#: (width, height, fx, fy, ppx, ppy) of a D435-like 848x480 depth stream
D435 = (848, 480, 426.0, 426.0, 423.5, 239.5)
SUBPIXEL, BASELINE_M = 0.08, 0.050
DROPOUT = 0.02


def d435_sigma(z: np.ndarray, fx: float = D435[2]) -> np.ndarray:
    """Depth noise (m, one standard deviation) of a stereo depth camera at depth ``z`` (m)."""
    return np.asarray(z) ** 2 * SUBPIXEL / (fx * BASELINE_M)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """base <- camera (optical frame: x right, y down, z forward) at ``eye`` looking at ``target``."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, np.cross(z, x), z, eye
    return t


def default_extrinsic() -> np.ndarray:
    """A camera 1 m from the patient's chest, on the robot's side and a little above, looking at it."""
    target = np.array([SURFACE_X_M, 0.0, LANDMARK_Z_M])
    eye = target + np.array([-0.98, 0.0, 0.2])
    return look_at(eye, target)


def _wall(extrinsic: np.ndarray, depth_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A 6 m square facing the camera at ``depth_m`` along its optical axis (vertices, faces)."""
    c = extrinsic[:3, 3] + depth_m * extrinsic[:3, 2]
    u, v = extrinsic[:3, 0] * 3.0, extrinsic[:3, 1] * 3.0
    verts = np.array([c - u - v, c + u - v, c + u + v, c - u + v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]])


def render_depth(
    body: BodyModel,
    world_from_body: np.ndarray,
    extrinsic: np.ndarray,
    intrinsics: tuple[int, int, float, float, float, float] = D435,
    wall_depth_m: float | None = 2.0,
) -> np.ndarray:
    """Noise-free depth image (m, z along the optical axis; 0 = no return) of the posed body (and a wall)."""
    import open3d as o3d

    tensor: Any = o3d.core.Tensor
    w, h, fx, fy, ppx, ppy = intrinsics
    scene = o3d.t.geometry.RaycastingScene()
    parts = [(body.vertices @ world_from_body[:3, :3].T + world_from_body[:3, 3], body.faces)]
    if wall_depth_m is not None:
        parts.append(_wall(extrinsic, wall_depth_m))
    for v, f in parts:
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = tensor(np.asarray(v, dtype=np.float32))
        mesh.triangle.indices = tensor(np.asarray(f, dtype=np.int32))
        scene.add_triangles(mesh)
    d = pinhole_rays(w, h, fx, fy, ppx, ppy) @ extrinsic[:3, :3].T  # unit z in the camera: t_hit is depth
    rays = np.concatenate([np.broadcast_to(extrinsic[:3, 3], d.shape), d], axis=-1).astype(np.float32)
    z = scene.cast_rays(tensor(rays))["t_hit"].numpy().astype(np.float64)
    z[~np.isfinite(z)] = 0.0
    return z


class SimDepthSource(SoftwareSource):
    """Depth frames of a :class:`SimWorld`'s patient through ``rs.software_device`` (module docstring).

    ``body``/``world_from_body`` instead of a world render a fixed scene (the registration bench's bodies).
    """

    def __init__(
        self,
        world: SimWorld | None = None,
        extrinsic: np.ndarray | None = None,
        *,
        rng: np.random.Generator | None = None,
        body: BodyModel | None = None,
        world_from_body: np.ndarray | None = None,
        wall_depth_m: float = 2.0,
        intrinsics: tuple[int, int, float, float, float, float] = D435,
        fps: int = 30,
        serial: str = "sim-d435",
    ) -> None:
        w, h, fx, fy, ppx, ppy = intrinsics
        super().__init__(self._frame, w, h, fx, fy, ppx, ppy, fps=fps, serial=serial)
        if world is None and (body is None or world_from_body is None):
            raise ValueError("SimDepthSource needs a world, or a body and its pose")
        self.world = world
        self.extrinsic = np.asarray(extrinsic if extrinsic is not None else default_extrinsic(), dtype=np.float64)
        self.rng = rng if rng is not None else (world.rngs["camera"] if world is not None else np.random.default_rng(0))
        self.body, self.world_from_body = body, world_from_body
        self.wall_depth_m = float(wall_depth_m)
        self.intrinsics = intrinsics
        self._depth: np.ndarray | None = None

    def begin_scan(self, side: str) -> None:
        if self.world is not None:
            self.world.present(side)  # type: ignore[arg-type]  # the camera checked the side
            body, pose = self.world.patient.body, self.world.world_from_body
        else:
            assert self.body is not None and self.world_from_body is not None
            body, pose = self.body, self.world_from_body
        self._depth = render_depth(body, pose, self.extrinsic, self.intrinsics, self.wall_depth_m)

    def _frame(self, i: int) -> np.ndarray:
        if self._depth is None:
            self.begin_scan(self.world.facing if self.world is not None else "front")
        assert self._depth is not None
        z = self._depth
        noisy = z + self.rng.normal(0.0, 1.0, z.shape) * d435_sigma(z, self.intrinsics[2])
        noisy[(z <= 0) | (self.rng.random(z.shape) < DROPOUT)] = 0.0
        return noisy

"""Simulated single-view depth scans of a body model (for the simulated camera, tests and benchmarks).

A pinhole camera at ``camera_distance_m`` in front of (or behind) the body looks at a random point near
the chest (uniform in a box around the torso's mid-height, NOT at any landmark's height), with a random
tilt of up to 8 degrees. Its rays (:func:`pinhole_rays`) are cast by a backend (:data:`RayCaster`): by
default against the mesh with Open3D's ``RaycastingScene`` (:func:`mesh_caster`); the MuJoCo world casts
them into its scene instead. Every hit is perturbed along its ray by Gaussian depth noise
``noise_m * (depth / 1 m)^2`` (the quadratic depth noise of structured-light / stereo depth cameras), and
a fraction ``dropout`` of hits is dropped at random (:func:`noisy_returns`).
Points and normals are returned in the world ("robot base") frame: ``world_from_body`` is the body's pose
in that frame (identity when None).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from auscultate.logs.vocabulary import Side
from auscultate.planning.body_model import BodyModel


class ScanSimError(ValueError):
    """Bad arguments to :func:`simulate_scan` (unknown side, non-rigid pose, nothing visible)."""


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_from_camera for an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, -up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye
    return t


#: A ray-cast backend: ``cast(eye (3,), dirs (N, 3) float32)`` in the body frame -> ``(t (N,), normals
#: (N, 3))``: the first hit of each ray ``eye + t dirs`` (``t`` in units of the ray's direction, inf where
#: the ray hits nothing) and the hit surface's normal there (body frame, either orientation).
RayCaster = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def pinhole_rays(
    fov_deg: float, center: np.ndarray, eye: np.ndarray, up: np.ndarray, width_px: int, height_px: int
) -> tuple[np.ndarray, np.ndarray]:
    """The rays of a pinhole camera at ``eye`` looking at ``center``: ``(origin (3,), dirs (H*W, 3))``, float32.

    Open3D's ``RaycastingScene.create_rays_pinhole`` in numpy, to the bit (tested): horizontal field of
    view ``fov_deg``, principal point at the image centre, pixel centres at ``+0.5``, each direction the
    camera's z axis plus the pixel's offset on the plane at unit depth, computed in float32 as Open3D does.
    """
    c = np.asarray(center, dtype=np.float32).astype(np.float64)
    e = np.asarray(eye, dtype=np.float32).astype(np.float64)
    u = np.asarray(up, dtype=np.float32).astype(np.float64)
    r1 = u / np.linalg.norm(u)
    r2 = (c - e) / np.linalg.norm(c - e)
    r0 = np.cross(r1, r2)
    r0 /= np.linalg.norm(r0)
    r1 = np.cross(r2, r0)
    f = 0.5 * width_px / np.tan(0.5 * (np.pi / 180.0) * fov_deg)
    inv_k = np.array([[1.0 / f, 0.0, -0.5 * width_px / f], [0.0, 1.0 / f, -0.5 * height_px / f], [0.0, 0.0, 1.0]])
    m = (np.stack([r0, r1, r2]).T @ inv_k).astype(np.float32)
    xs = np.arange(width_px, dtype=np.float32) + np.float32(0.5)
    ys = np.arange(height_px, dtype=np.float32) + np.float32(0.5)
    gx, gy = np.meshgrid(xs, ys)
    # x * col0 + (y * col1 + col2): Open3D's float32 evaluation order
    dirs = m[:, 0] * gx.reshape(-1, 1) + (m[:, 1] * gy.reshape(-1, 1) + m[:, 2])
    return e.astype(np.float32), dirs


def mesh_caster(body: BodyModel) -> RayCaster:
    """The default backend: Open3D's ``RaycastingScene`` on ``body``'s mesh (triangle normals)."""
    import open3d as o3d

    tensor: Any = o3d.core.Tensor  # the stubs' overloads do not list numpy arrays
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = tensor(body.vertices.astype(np.float32))
    mesh.triangle.indices = tensor(body.faces.astype(np.int32))
    scene.add_triangles(mesh)

    def cast(eye: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rays = np.concatenate([np.broadcast_to(eye, dirs.shape), dirs], axis=1).astype(np.float32)
        ans = scene.cast_rays(tensor(rays))
        return ans["t_hit"].numpy().reshape(-1), ans["primitive_normals"].numpy().reshape(-1, 3)

    return cast


def simulate_scan(
    body: BodyModel,
    side: Side,
    rng: np.random.Generator,
    camera_distance_m: float = 1.0,
    noise_m: float = 0.002,
    dropout: float = 0.02,
    world_from_body: np.ndarray | None = None,
    *,
    width_px: int = 240,
    height_px: int = 180,
    fov_deg: float = 60.0,
    cast: RayCaster | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast a depth scan of ``body`` from its ``side``.

    ``cast`` is the ray-cast backend (:data:`RayCaster`; the default, :func:`mesh_caster`, casts into
    the body mesh with Open3D): the camera, its random pose, the noise and the dropouts are the same
    whatever the backend, and draw the same numbers from ``rng``.

    Returns ``(points (N,3), normals (N,3) unit and facing the camera, camera_pose (4,4) world_from_camera
    in the OpenCV convention)``, all in the world frame.
    """
    if side not in ("front", "back"):
        raise ScanSimError(f"side={side!r} must be 'front' or 'back'")
    if not (0.2 <= camera_distance_m <= 5.0):
        raise ScanSimError(f"camera_distance_m={camera_distance_m} is outside 0.2..5 m")
    if not (0.0 <= dropout < 1.0):
        raise ScanSimError(f"dropout={dropout} must be in [0, 1)")
    w_b = np.eye(4) if world_from_body is None else np.asarray(world_from_body, dtype=np.float64)
    if w_b.shape != (4, 4) or not np.allclose(w_b[:3, :3] @ w_b[:3, :3].T, np.eye(3), atol=1e-6):
        raise ScanSimError("world_from_body must be a 4x4 rigid transform")
    v = body.vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    span = hi - lo
    # A random aim point near the chest: mid-height band of the torso, not a landmark height.
    target = np.array(
        [
            0.5 * (lo[0] + hi[0]) + rng.uniform(-0.05, 0.05),
            lo[1] + span[1] * rng.uniform(0.45, 0.70),
            0.5 * (lo[2] + hi[2]),
        ]
    )
    sgn = 1.0 if side == "front" else -1.0
    tilt = np.deg2rad(rng.uniform(0.0, 8.0))
    az = rng.uniform(0.0, 2.0 * np.pi)
    view = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), sgn * np.cos(tilt)])
    eye = target + camera_distance_m * view
    up = np.array([0.0, 1.0, 0.0])
    origin, dirs = pinhole_rays(fov_deg, target, eye, up, width_px, height_px)
    t_hit, normals = (cast if cast is not None else mesh_caster(body))(origin, dirs)
    hit = np.isfinite(t_hit)
    if not np.any(hit):
        raise ScanSimError("the camera sees no part of the body; check world_from_body and the side")
    pts, n = noisy_returns(origin, dirs[hit], t_hit[hit], normals[hit], rng, noise_m, dropout)
    cam = _look_at(eye, target, up)
    pts_w = pts @ w_b[:3, :3].T + w_b[:3, 3]
    n_w = n @ w_b[:3, :3].T
    return pts_w, n_w, w_b @ cam


def noisy_returns(
    origin: np.ndarray,
    dirs: np.ndarray,
    t_hit: np.ndarray,
    normals: np.ndarray,
    rng: np.random.Generator,
    noise_m: float,
    dropout: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The camera's returns from its hits: each hit moved along its ray by Gaussian noise
    ``noise_m * range^2`` (``range`` in m), a share ``dropout`` dropped at random, normals turned to face
    the camera. ``(points, normals)`` in the frame of the rays."""
    r = dirs.astype(np.float64)
    norm = np.linalg.norm(r, axis=1)
    dn = r / norm[:, None]
    depth = t_hit.astype(np.float64) * norm
    n = normals.astype(np.float64)
    flip = np.einsum("ij,ij->i", n, dn) > 0
    n[flip] *= -1.0
    noisy = depth + rng.normal(0.0, 1.0, size=depth.shape) * noise_m * depth**2
    pts = origin.astype(np.float64) + dn * noisy[:, None]
    keep = rng.random(len(pts)) >= dropout
    return pts[keep], n[keep]


def random_rigid(rng: np.random.Generator, max_translation_m: float = 1.0) -> np.ndarray:
    """A uniformly random rotation (scipy) with a translation uniform in a cube, as a 4x4 matrix."""
    from scipy.spatial.transform import Rotation

    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, size=3)
    return t

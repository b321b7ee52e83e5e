"""Simulated single-view depth scans of a body model (for the simulated camera, tests and benchmarks).

A pinhole camera at ``camera_distance_m`` in front of (or behind) the body looks at a random point near
the chest (uniform in a box around the torso's mid-height, NOT at any landmark's height), with a random
tilt of up to 8 degrees. Rays are cast against the mesh with Open3D's ``RaycastingScene``; every hit is
perturbed along its ray by Gaussian depth noise ``noise_m * (depth / 1 m)^2`` (the quadratic depth noise
of structured-light / stereo depth cameras), and a fraction ``dropout`` of hits is dropped at random.
Points and normals are returned in the world ("robot base") frame: ``world_from_body`` is the body's pose
in that frame (identity when None).
"""

from __future__ import annotations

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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast a depth scan of ``body`` from its ``side``.

    Returns ``(points (N,3), normals (N,3) unit and facing the camera, camera_pose (4,4) world_from_camera
    in the OpenCV convention)``, all in the world frame.
    """
    import open3d as o3d

    tensor: Any = o3d.core.Tensor  # the stubs' overloads do not list numpy arrays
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
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = tensor(v.astype(np.float32))
    mesh.triangle.indices = tensor(body.faces.astype(np.int32))
    scene.add_triangles(mesh)
    rays = scene.create_rays_pinhole(
        fov_deg=fov_deg,
        center=tensor(target.astype(np.float32)),
        eye=tensor(eye.astype(np.float32)),
        up=tensor(up.astype(np.float32)),
        width_px=width_px,
        height_px=height_px,
    )
    ans = scene.cast_rays(rays)
    t_hit = ans["t_hit"].numpy().reshape(-1)
    r = rays.numpy().reshape(-1, 6).astype(np.float64)
    hit = np.isfinite(t_hit)
    if not np.any(hit):
        raise ScanSimError("the camera sees no part of the body; check world_from_body and the side")
    d = r[hit, 3:]
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    depth = t_hit[hit].astype(np.float64) * np.linalg.norm(d, axis=1)
    n = ans["primitive_normals"].numpy().reshape(-1, 3)[hit].astype(np.float64)
    flip = np.einsum("ij,ij->i", n, dn) > 0
    n[flip] *= -1.0
    noisy = depth + rng.normal(0.0, 1.0, size=depth.shape) * noise_m * depth**2
    pts = r[hit, :3] + dn * noisy[:, None]
    keep = rng.random(len(pts)) >= dropout
    pts, n = pts[keep], n[keep]
    cam = _look_at(eye, target, up)
    pts_w = pts @ w_b[:3, :3].T + w_b[:3, 3]
    n_w = n @ w_b[:3, :3].T
    return pts_w, n_w, w_b @ cam


def random_rigid(rng: np.random.Generator, max_translation_m: float = 1.0) -> np.ndarray:
    """A uniformly random rotation (scipy) with a translation uniform in a cube, as a 4x4 matrix."""
    from scipy.spatial.transform import Rotation

    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-max_translation_m, max_translation_m, size=3)
    return t

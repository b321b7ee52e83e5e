"""What every registration shares: the scan check, the down-sampled cloud, the result and its error.

:func:`validate_scan` checks a scan (shape, NaNs, size, units) and :func:`prepare_cloud` turns it into a
:class:`Cloud` (1 cm voxels, normals facing the camera, a k-d tree). :class:`RegistrationResult` is what
the exam's :func:`~auscultate.planning.registration.register`, the paper's
:func:`~auscultate.planning.paper_pipeline.register_paper_pipeline` and the operator's
:func:`~auscultate.planning.manual_landmarks.manual_registration` return; unusable input raises
:class:`RegistrationInputError` (one line for the user).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from auscultate.planning.body_model import BodyShape

VOXEL_M = 0.01
FIT_TOL_M = 0.01
MIN_POINTS = 300

#: Verdict thresholds (chosen from the benchmark's good / wrong-shape distributions; see the bench).
MIN_FITNESS = 0.55
MAX_RESIDUAL_M = 0.009


class RegistrationInputError(ValueError):
    """The scan cannot be registered as given (empty, NaNs, too few points, wrong units, not a cloud)."""


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """Registered landmarks (scan frame) and the figures the Review state shows."""

    landmarks: dict[str, np.ndarray]
    body_frame: np.ndarray
    fitness: float
    residual_m: float
    verdict: Literal["good", "doubtful"]
    reasons: tuple[str, ...]
    reference: str
    shape: BodyShape | None = None
    metrics: dict[str, float] = field(default_factory=dict)


def validate_scan(
    points: np.ndarray, normals: np.ndarray | None, side: str
) -> tuple[np.ndarray, np.ndarray | None]:
    """The scan as float (N, 3) points and unit normals (None when absent or degenerate), or one error."""
    if side not in ("front", "back"):
        raise RegistrationInputError(f"side={side!r} must be 'front' or 'back'")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise RegistrationInputError(f"points must be an (N, 3) array, got shape {pts.shape}")
    if len(pts) == 0:
        raise RegistrationInputError("the point cloud is empty; scan the patient again")
    if not np.all(np.isfinite(pts)):
        bad = int((~np.isfinite(pts).all(axis=1)).sum())
        raise RegistrationInputError(
            f"{bad} points are NaN/inf; drop invalid depth pixels before registering"
        )
    if len(pts) < MIN_POINTS:
        raise RegistrationInputError(f"only {len(pts)} points; registration needs at least {MIN_POINTS}")
    ext = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    if ext > 6.0:
        raise RegistrationInputError(
            f"the cloud spans {ext:.1f} units; give metres (millimetres?) of the upper body"
        )
    if ext < 0.15:
        raise RegistrationInputError(
            f"the cloud spans only {ext:.3f} m; it cannot be an upper body in metres"
        )
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)
        if nrm.shape != pts.shape or not np.all(np.isfinite(nrm)):
            raise RegistrationInputError("normals must be finite and have the same (N, 3) shape as points")
        ln = np.linalg.norm(nrm, axis=1)
        if np.any(ln < 1e-9):
            nrm = None
        else:
            nrm = nrm / ln[:, None]
    return pts, nrm


@dataclass(frozen=True)
class Cloud:
    """A scan ready to register: voxel-down-sampled points, outward normals, the camera direction, a k-d tree."""

    points: np.ndarray  # (M, 3) down-sampled
    normals: np.ndarray  # (M, 3) oriented outwards (towards the camera)
    view: np.ndarray  # (3,) unit, outward
    tree: cKDTree


def prepare_cloud(points: np.ndarray, normals: np.ndarray | None) -> Cloud:
    """Down-sample a checked scan to ``VOXEL_M`` voxels and orient its normals towards the camera (the camera
    direction comes from the given normals, else from the cloud's curvature)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    down = pcd.voxel_down_sample(VOXEL_M)
    p = np.asarray(down.points, dtype=np.float64)
    if len(p) < 100:
        raise RegistrationInputError(
            f"only {len(p)} points remain at {VOXEL_M} m voxels; the scan is too sparse"
        )
    c = p.mean(axis=0)
    if normals is not None:
        view = np.asarray(down.normals).mean(axis=0)
        view = view / max(float(np.linalg.norm(view)), 1e-12)
    else:
        _, _, vt = np.linalg.svd(p - c, full_matrices=False)
        view = vt[2]
        h = (p - c) @ view
        r2 = np.sum((p - c) ** 2, axis=1) - h**2
        central = r2 <= np.quantile(r2, 0.5)  # the torso's middle; arms and edges lie outside it
        beta = np.polyfit(r2[central], h[central], 1)[0]
        if beta > 0:
            view = -view
    down.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    n = np.asarray(down.normals, dtype=np.float64).copy()
    n[(n @ view) < 0] *= -1.0
    return Cloud(p, n, view, cKDTree(p))


# ------------------------------------------------------------------------------------ surface residual


def apply_transform(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points (N, 3) moved by the 4x4 rigid transform ``t``."""
    return p @ t[:3, :3].T + t[:3, 3]


def invert_transform(t: np.ndarray) -> np.ndarray:
    """The inverse of a 4x4 rigid transform."""
    out = np.eye(4)
    out[:3, :3] = t[:3, :3].T
    out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
    return out

"""Coronal projection of a scan and the regions of interest around registered landmarks.

After registration (:mod:`auscultate.planning.registration`) the scan is voxel-down-sampled (0.01 m, the paper's
value, about half a stethoscope diameter), normals are estimated (Open3D, 30 nearest neighbours) and
oriented out of the body, and every point is projected on the coronal plane of the registered body frame:

    xy = (R^T (p - t))[:2],   body_frame = [[R, t], [0, 1]] (scan_from_body),

which for the back keeps the body-frame convention (x = subject's left, y = up). Each candidate keeps its
3-D point and normal, so a location chosen on the plane is de-projected without a search. A region is the
set of candidates within ``R`` (in the plane) of one registered landmark (paper, Sec. "Visual Registration
and Sound Quality Prior"; R = 0.0389 m there, the maximum registration error).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from auscultate.logs.vocabulary import Side, Structure
from auscultate.planning.types import CandidateSet, Region


class CoronalError(ValueError):
    """Bad input to the coronal projection or to region building (one-line message says what to fix)."""


def _check_frame(body_frame: np.ndarray) -> np.ndarray:
    t = np.asarray(body_frame, dtype=np.float64)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise CoronalError("body_frame must be a finite 4x4 matrix (scan_from_body)")
    r = t[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise CoronalError(
            "body_frame's rotation is not a proper rotation; pass RegistrationResult.body_frame"
        )
    return t


def project_xy(points: np.ndarray, body_frame: np.ndarray) -> np.ndarray:
    """(N, 3) scan-frame points -> (N, 2) coronal coordinates (body-frame x, y)."""
    t = _check_frame(body_frame)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise CoronalError(f"points must be (N, 3), got {p.shape}")
    body = (p - t[:3, 3]) @ t[:3, :3]
    return body[:, :2].copy()


def candidate_set(
    points: np.ndarray,
    normals: np.ndarray | None,
    body_frame: np.ndarray,
    side: Side,
    voxel_m: float = 0.01,
) -> CandidateSet:
    """Voxel-down-sample the scan, orient normals out of the body, project on the coronal plane.

    Outward for the front is +z of the body frame, for the back -z (both also point to the camera that
    scanned that side). Given normals are averaged per voxel by Open3D and re-oriented the same way.
    """
    import open3d as o3d

    t = _check_frame(body_frame)
    if side not in ("front", "back"):
        raise CoronalError(f"side={side!r} must be 'front' or 'back'")
    if not (0.001 <= voxel_m <= 0.1):
        raise CoronalError(f"voxel_m={voxel_m} is outside 0.001..0.1 m")
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise CoronalError(f"points must be a non-empty (N, 3) array, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise CoronalError("points contain NaN/inf; drop invalid depth pixels first")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    if normals is not None:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != p.shape or not np.all(np.isfinite(n)):
            raise CoronalError("normals must be finite and shaped like points")
        pcd.normals = o3d.utility.Vector3dVector(n)
    down = pcd.voxel_down_sample(voxel_m)
    if normals is None or not down.has_normals():
        down.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
    out_dir = t[:3, 2] * (1.0 if side == "front" else -1.0)
    nn = np.asarray(down.normals, dtype=np.float64).copy()
    nn /= np.maximum(np.linalg.norm(nn, axis=1, keepdims=True), 1e-12)
    nn[(nn @ out_dir) < 0] *= -1.0
    pts = np.asarray(down.points, dtype=np.float64).copy()
    return CandidateSet(points=pts, normals=nn, xy=project_xy(pts, t))


def build_regions(
    cands: CandidateSet,
    landmarks: Mapping[str, np.ndarray],
    body_frame: np.ndarray,
    names: Sequence[str],
    radius_m: float,
    structure: Structure,
    side: Side,
) -> list[Region]:
    """One :class:`Region` per name: the candidates within ``radius_m`` (coronal plane) of the landmark."""
    if radius_m <= 0 or not np.isfinite(radius_m):
        raise CoronalError(f"radius_m={radius_m} must be a positive distance in metres")
    regions: list[Region] = []
    for name in names:
        if name not in landmarks:
            raise CoronalError(f"landmark {name!r} was not registered; known: {', '.join(sorted(landmarks))}")
        lxy = project_xy(np.asarray(landmarks[name], dtype=np.float64), body_frame)[0]
        d = np.linalg.norm(cands.xy - lxy, axis=1)
        idx = np.flatnonzero(d <= radius_m).astype(np.int64)
        if len(idx) == 0:
            raise CoronalError(
                f"region {name} is empty: no scan point within {radius_m:.3f} m of the landmark; "
                "rescan, or enter the landmark by hand"
            )
        regions.append(
            Region(
                name=name,
                landmark_xy=lxy,
                indices=idx,
                structure=structure,
                side=side,
                meta={"radius_m": float(radius_m), "n_points": float(len(idx))},
            )
        )
    return regions

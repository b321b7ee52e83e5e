"""The paper's registration pipeline, kept as the baseline the registration benchmark compares against.

:func:`register_paper_pipeline` runs FPFH + RANSAC, point-to-plane ICP and trimesh's non-rigid ICP
(``nricp_amberg``) from one reference body onto a scan. The exam's
:func:`~auscultate.planning.registration.register` also uses it for a user-given reference that has no
parametric profile.

    res = register_paper_pipeline(points, normals, "front", reference_models()[1], seed=0)
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from auscultate.logs.vocabulary import Side
from auscultate.planning.body_model import BodyModel
from auscultate.planning.reg_common import (
    FIT_TOL_M,
    MAX_RESIDUAL_M,
    MIN_FITNESS,
    VOXEL_M,
    Cloud,
    RegistrationResult,
    prepare_cloud,
    validate_scan,
)
from auscultate.planning.types import BACK_LANDMARKS, FRONT_LANDMARKS


def register_paper_pipeline(
    points: np.ndarray,
    normals: np.ndarray | None,
    side: Side,
    reference: BodyModel,
    seed: int = 0,
    *,
    n_template: int = 600,
    cloud: Cloud | None = None,
) -> RegistrationResult:
    """The paper's pipeline: FPFH + RANSAC, point-to-plane ICP, then trimesh ``nricp_amberg``.

    The reference's visible side is decimated to about ``n_template`` vertices (Open3D quadric
    decimation) so that non-rigid ICP runs in about a second (PITFALLS: 2.5k vertices take 2.1 s). Each
    landmark follows its nearest template vertex. Fitness / residual use scan-to-template distances; the
    verdict uses the same thresholds as the exam's registration except the side test. ``cloud``: the
    scan already prepared by :func:`~auscultate.planning.reg_common.prepare_cloud` (else it is prepared).
    """
    import open3d as o3d
    import trimesh
    from trimesh.registration import nricp_amberg

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        pts, nrm = validate_scan(points, normals, side)
        o3d.utility.random.seed(int(seed))
        cloud = cloud if cloud is not None else prepare_cloud(pts, nrm)
        reg = o3d.pipelines.registration
        # Template: the side of the reference that the camera sees.
        keep = reference.side_vertices(side)
        mask = np.zeros(len(reference.vertices), bool)
        mask[keep] = True
        fmask = mask[reference.faces].all(axis=1)
        sub = trimesh.Trimesh(reference.vertices, reference.faces[fmask], process=False)
        sub.remove_unreferenced_vertices()
        om = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(sub.vertices), o3d.utility.Vector3iVector(sub.faces)
        )
        om = om.simplify_quadric_decimation(target_number_of_triangles=2 * n_template)
        om.remove_unreferenced_vertices()
        tv = np.asarray(om.vertices, dtype=np.float64)
        tf = np.asarray(om.triangles, dtype=np.int64)
        tmpl = trimesh.Trimesh(tv, tf, process=False)
        # Rigid: RANSAC on FPFH features (model -> scan), then point-to-plane ICP.
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference.vertices[keep]))
        src = src.voxel_down_sample(VOXEL_M)
        src.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30))
        src.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0 if side == "front" else -1.0]))
        dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
        dst.normals = o3d.utility.Vector3dVector(cloud.normals)
        kp = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL_M, max_nn=100)
        fs = reg.compute_fpfh_feature(src, kp)  # type: ignore[call-arg]
        fd = reg.compute_fpfh_feature(dst, kp)  # type: ignore[call-arg]
        ran = reg.registration_ransac_based_on_feature_matching(
            src,
            dst,
            fs,
            fd,
            True,
            1.5 * VOXEL_M,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                reg.CorrespondenceCheckerBasedOnDistance(1.5 * VOXEL_M),
            ],
            reg.RANSACConvergenceCriteria(100000, 0.999),
        )
        icp = reg.registration_icp(
            src, dst, 2 * VOXEL_M, ran.transformation, reg.TransformationEstimationPointToPlane()
        )
        s_b = np.asarray(icp.transformation)
        tmpl.apply_transform(s_b)
        deformed = nricp_amberg(tmpl, cloud.points, distance_threshold=0.05, use_faces=False)
        deformed = np.asarray(deformed, dtype=np.float64)
        names = FRONT_LANDMARKS if side == "front" else BACK_LANDMARKS
        tree_t = cKDTree(tv)
        lms = {}
        for k in names:
            _d, i = tree_t.query(reference.landmarks[k])
            offset = s_b[:3, :3] @ (reference.landmarks[k] - tv[i])
            lms[k] = deformed[i] + offset
        dist, _ = cKDTree(deformed).query(cloud.points)
        fitness = float(np.mean(dist < FIT_TOL_M))
        inl = dist[dist < 0.03]
        residual = float(np.sqrt(np.mean(inl**2))) if len(inl) else float("inf")
        reasons = []
        if fitness < MIN_FITNESS:
            reasons.append(f"fitness {fitness:.2f} < {MIN_FITNESS}")
        if residual > MAX_RESIDUAL_M:
            reasons.append(f"residual {residual * 1000:.1f} mm > {MAX_RESIDUAL_M * 1000:.0f} mm")
        verdict: Literal["good", "doubtful"] = "doubtful" if reasons else "good"
        return RegistrationResult(lms, s_b, fitness, residual, verdict, tuple(reasons), reference.name, None, {})

"""Coronal projection and regions of interest."""

from __future__ import annotations

import numpy as np
import pytest

from auscultate.planning.body_model import BodyShape, make_body
from auscultate.planning.coronal import CoronalError, build_regions, candidate_set, project_xy
from auscultate.planning.scan_sim import random_rigid, simulate_scan
from auscultate.planning.types import HEART_LANDMARKS, LUNG_BACK_LANDMARKS


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(4)
    body = make_body(BodyShape(bmi=28))
    world = random_rigid(rng)
    out = {}
    for side in ("front", "back"):
        pts, nrm, cam = simulate_scan(body, side, rng, world_from_body=world)
        out[side] = (pts, nrm, cam)
    return body, world, out


def test_project_xy_is_body_frame_xy(scene) -> None:
    body, world, _ = scene
    p_body = body.vertices[:50]
    p_scan = p_body @ world[:3, :3].T + world[:3, 3]
    assert np.allclose(project_xy(p_scan, world), p_body[:, :2])
    with pytest.raises(CoronalError):
        project_xy(p_scan, np.eye(3))


@pytest.mark.parametrize("side", ["front", "back"])
@pytest.mark.parametrize("with_normals", [True, False])
def test_candidates_keep_3d_and_point_out(scene, side: str, with_normals: bool) -> None:
    _body, world, scans = scene
    pts, nrm, cam = scans[side]
    cands = candidate_set(pts, nrm if with_normals else None, world, side)  # type: ignore[arg-type]
    assert len(cands.points) < len(pts)  # voxelised at 1 cm
    assert cands.points.shape == cands.normals.shape and cands.xy.shape == (len(cands.points), 2)
    assert np.allclose(np.linalg.norm(cands.normals, axis=1), 1.0)
    to_cam = cam[:3, 3] - cands.points
    assert np.mean(np.einsum("ij,ij->i", cands.normals, to_cam) > 0) > 0.97  # outward = towards camera
    assert np.allclose(cands.xy, project_xy(cands.points, world))
    # back keeps x = subject's left: the left lung landmark projects to x > 0
    assert cands.xy[:, 0].min() < 0 < cands.xy[:, 0].max()


def test_regions_radius_and_errors(scene) -> None:
    body, world, scans = scene
    pts, nrm, _ = scans["front"]
    cands = candidate_set(pts, nrm, world, "front")
    lm = {k: world[:3, :3] @ body.landmarks[k] + world[:3, 3] for k in HEART_LANDMARKS}
    regs = build_regions(cands, lm, world, HEART_LANDMARKS, 0.0389, "heart", "front")
    assert [r.name for r in regs] == list(HEART_LANDMARKS)
    for r in regs:
        d = np.linalg.norm(cands.xy[r.indices] - r.landmark_xy, axis=1)
        assert len(r.indices) > 20 and d.max() <= 0.0389
        outside = np.setdiff1d(np.arange(len(cands.xy)), r.indices)
        assert np.linalg.norm(cands.xy[outside] - r.landmark_xy, axis=1).min() > 0.0389
        assert np.allclose(r.landmark_xy, body.landmarks[r.name][:2])
    far = {"heart-aortic": lm["heart-aortic"] + world[:3, :3] @ np.array([2.0, 0, 0])}
    with pytest.raises(CoronalError, match="empty"):
        build_regions(cands, far, world, ["heart-aortic"], 0.03, "heart", "front")
    with pytest.raises(CoronalError, match="not registered"):
        build_regions(cands, lm, world, LUNG_BACK_LANDMARKS, 0.03, "lung", "back")
    with pytest.raises(CoronalError, match="radius"):
        build_regions(cands, lm, world, HEART_LANDMARKS, -1.0, "heart", "front")

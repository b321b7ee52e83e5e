"""RealSenseCamera through pyrealsense2's own software path (``rs.software_device``): synthetic depth images
of a known plane and a known sphere go through librealsense's filters and ``rs.pointcloud``; the points
must land where the geometry says, in the robot's base frame (millimetre tolerances)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed (pip install 'auscultate[realsense]')")

from auscultate.adapters.contracts import Devices, SimClock  # noqa: E402
from auscultate.adapters.realsense import RealSenseCamera, SoftwareSource, pinhole_rays  # noqa: E402
from auscultate.logs.messages import ScanRequest  # noqa: E402
from auscultate.planning.motion import matrix_from_pose  # noqa: E402
from tests.contract_suite import CameraContract, Cell  # noqa: E402

W, H, FX, FY, PPX, PPY = 848, 480, 425.0, 425.0, 423.5, 239.5  # a D435-like depth stream
RAYS = pinhole_rays(W, H, FX, FY, PPX, PPY)


def _extrinsic() -> np.ndarray:
    """base <- camera: the camera 1 m in front of the patient chair, looking along base +x, tilted down 20 deg."""
    t = np.eye(4)
    # optical frame (x right, y down, z forward) -> base (x forward, y left, z up), then a pitch down
    r0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    a = np.radians(20.0)
    pitch = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t[:3, :3] = pitch @ r0
    t[:3, 3] = (-0.2, 0.05, 0.9)
    return t


def _to_camera(e: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (np.asarray(p) - e[:3, 3]) @ e[:3, :3]


def plane_depth(n_c: np.ndarray, d_c: float) -> np.ndarray:
    """Depth (z) of the plane {x : n_c . x = d_c} (camera frame) along each pixel ray."""
    return d_c / (RAYS @ n_c)


def sphere_depth(c: np.ndarray, r: float) -> np.ndarray:
    """Depth of the near side of the sphere (camera frame) along each pixel ray, NaN where it misses."""
    b = RAYS @ c
    a = np.sum(RAYS * RAYS, axis=-1)
    disc = b * b - a * (c @ c - r * r)
    with np.errstate(invalid="ignore"):
        return np.where(disc >= 0, (b - np.sqrt(disc)) / a, np.nan)


def _noisy(depth: np.ndarray, seed: int, noise_m: float = 0.0008, dropout: float = 0.02):
    rng = np.random.default_rng(seed)

    def render(i: int) -> np.ndarray:
        z = depth + rng.normal(0.0, noise_m, depth.shape)
        z[rng.random(depth.shape) < dropout] = 0.0  # missing returns: the hole filler's work
        return z

    return render


def _camera(render, clock=None, **kw) -> RealSenseCamera:
    cam = RealSenseCamera(
        extrinsic=_extrinsic(), frames=kw.pop("frames", 6), clock=clock or SimClock(), fps=30,
        source=SoftwareSource(render, W, H, FX, FY, PPX, PPY, serial="sw-test-42"), **kw,
    )
    cam.connect()
    return cam


# the plane: a chest-like board 0.9 m in front of the base, tilted 25 deg about base z; point and normal in base
PLANE_N_B = np.array([-np.cos(np.radians(25)), -np.sin(np.radians(25)), 0.0])
PLANE_P_B = np.array([0.75, 0.05, 0.55])


def _plane_render(seed: int):
    e = _extrinsic()
    n_c = PLANE_N_B @ e[:3, :3]
    d_c = float(n_c @ _to_camera(e, PLANE_P_B))
    return _noisy(plane_depth(n_c, d_c), seed)


def test_plane_points_and_normals_land_on_the_plane_in_the_base_frame():
    cam = _camera(_plane_render(1))
    pc = cam.scan(ScanRequest(side="front"))
    cam.disconnect()
    pts, nrm = pc.points.astype(np.float64), pc.normals.astype(np.float64)
    dist = (pts - PLANE_P_B) @ PLANE_N_B
    assert len(pts) > 50_000  # 848x480 decimated by 2: 424x240, holes filled
    assert np.median(np.abs(dist)) < 0.001 and np.percentile(np.abs(dist), 99) < 0.002, np.percentile(np.abs(dist), [50, 99])
    ang = np.degrees(np.arccos(np.clip(nrm @ PLANE_N_B, -1, 1)))
    assert np.median(ang) < 2.0 and np.percentile(ang, 95) < 5.0  # facing the camera, i.e. out of the board
    # the camera pose is the extrinsic, and the cloud's centre is where the optical axis meets the plane
    assert np.allclose(matrix_from_pose(pc.camera_pose), _extrinsic(), atol=1e-9)
    e = _extrinsic()
    axis = e[:3, :3] @ np.array([0.0, 0.0, 1.0])
    s = ((PLANE_P_B - e[:3, 3]) @ PLANE_N_B) / (axis @ PLANE_N_B)
    hit = e[:3, 3] + s * axis
    centre = pts[np.argmin(np.linalg.norm(pts - hit, axis=1))]
    assert np.linalg.norm(centre - hit) < 0.003
    assert pc.device_id == "realsense-sw-test-42-fwsoftware" and cam.identity["serial"] == "sw-test-42"


def test_averaging_frames_reduces_depth_noise():
    one = _camera(_noisy(_plane_render(0)(0) * 0 + 0.8, 2, noise_m=0.003, dropout=0.0),
                  frames=1, spatial=False, temporal=False, decimation=1)
    many = _camera(_noisy(_plane_render(0)(0) * 0 + 0.8, 2, noise_m=0.003, dropout=0.0),
                   frames=9, spatial=False, temporal=False, decimation=1)
    sd1 = float(np.std(one.scan(ScanRequest(side="front")).points @ _extrinsic()[:3, 2]))
    sd9 = float(np.std(many.scan(ScanRequest(side="front")).points @ _extrinsic()[:3, 2]))
    # a flat wall 0.8 m along the optical axis: depth noise 3 mm; 9 frames averaged about a third of it
    assert 0.0025 < sd1 < 0.0035 and sd9 < 0.45 * sd1, (sd1, sd9)


SPHERE_C_B = np.array([0.7, 0.0, 0.45])
SPHERE_R = 0.15


def _sphere_scene(seed: int):
    e = _extrinsic()
    c = _to_camera(e, SPHERE_C_B)
    wall_n = -e[:3, :3].T @ np.array([1.0, 0.0, 0.0])  # a wall 1.3 m in front of the base, behind the sphere
    wall = plane_depth(-wall_n, float(-wall_n @ _to_camera(e, np.array([1.3, 0.0, 0.0]))))
    s = sphere_depth(c, SPHERE_R)
    return _noisy(np.where(np.isnan(s), wall, s), seed)


def test_sphere_points_lie_on_the_sphere():
    cam = _camera(_sphere_scene(3))
    pc = cam.scan(ScanRequest(side="front"))
    pts = pc.points.astype(np.float64)
    r = np.linalg.norm(pts - SPHERE_C_B, axis=1)
    on = r < SPHERE_R + 0.05  # the sphere's points (the wall is 0.45 m further)
    # away from the silhouette, where the filters blend sphere and wall
    e = _extrinsic()
    view = SPHERE_C_B - e[:3, 3]
    view /= np.linalg.norm(view)
    u = (pts[on] - SPHERE_C_B) / SPHERE_R
    core = (u @ -view) > 0.5  # within 60 deg of the point facing the camera
    err = r[on][core] - SPHERE_R
    assert core.sum() > 2000
    assert abs(float(np.median(err))) < 0.001 and np.percentile(np.abs(err), 95) < 0.003, np.percentile(err, [5, 50, 95])
    # normals point out of the sphere
    nrm = pc.normals[on][core].astype(np.float64)
    radial = u[core] / np.linalg.norm(u[core], axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(nrm * radial, axis=1), -1, 1)))
    assert np.median(ang) < 3.0 and np.percentile(ang, 95) < 8.0, np.percentile(ang, [50, 95])


def test_nothing_in_view_is_an_empty_scan_fault():
    from auscultate.adapters.contracts import DeviceFault

    cam = _camera(lambda i: np.zeros((H, W)), hole_filling=-1)
    with pytest.raises(DeviceFault) as ei:
        cam.scan(ScanRequest(side="front"))
    assert ei.value.kind == "empty"


class TestRealSenseSoftwareContract(CameraContract):
    """The device contract suite's camera part, against the driver on a software device."""

    @pytest.fixture
    def cell(self) -> Iterator[Cell]:
        clock = SimClock()
        cam = _camera(_sphere_scene(5), clock=clock, frames=3)
        yield Cell(devices=Devices(arm=None, camera=cam, stethoscope=None, operator=None),  # type: ignore[arg-type]
                   clock=clock, scan_duration_s=3 / 30)
        cam.disconnect()


# ------------------------------------------------------------ realsense-software: the simulated patient
def test_software_camera_sees_the_simulated_patient_where_it_is():
    """``realsense-software``: the patient's D435-like depth frames through the driver land on its skin
    (the wall behind is cropped), front and back, and the patient turns for the back scan."""
    import open3d as o3d

    from auscultate.adapters.cellfile import CameraSpec
    from auscultate.adapters.realcell import software_camera
    from auscultate.adapters.sim.world import SimWorld

    world = SimWorld.generate(3, SimClock())
    cam = software_camera(CameraSpec(driver="realsense-software"), world)
    cam.connect()
    try:
        for side in ("front", "back"):
            pc = cam.scan(ScanRequest(side=side))
            assert world.facing == side
            body, t = world.patient.body, world.world_from_body
            scene = o3d.t.geometry.RaycastingScene()
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor((body.vertices @ t[:3, :3].T + t[:3, 3]).astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(body.faces.astype(np.int32))
            scene.add_triangles(mesh)
            d = scene.compute_distance(o3d.core.Tensor(pc.points)).numpy()
            assert len(d) > 5000
            assert np.median(d) < 0.0015 and np.percentile(d, 99) < 0.008, np.percentile(d, [50, 99, 100])
            assert np.mean(d > 0.05) < 0.001  # the wall 2 m away is cropped (max_depth_m 1.6)
    finally:
        cam.disconnect()
    assert cam.device_id == "realsense-sim-d435-fwsoftware"


def test_registration_through_the_sdk_stays_within_2_mm_of_the_simulated_camera():
    """One registration bench body, front: the same pose scanned by the simulated camera and by
    ``realsense-software``; landmark MAE within 2 mm (``bench registration --realsense N`` does more)."""
    from auscultate.benchmarks.bench_registration import REALSENSE_MAE_MARGIN_M, _sim_bodies, realsense_pair

    body = _sim_bodies(2, 0)[1]
    sim, rs = realsense_pair(body, "front", np.random.default_rng(7))
    e_sim, e_rs = np.mean(list(sim.errors.values())), np.mean(list(rs.errors.values()))
    assert rs.verdict == "good" and len(rs.errors) >= 4
    assert abs(e_rs - e_sim) <= REALSENSE_MAE_MARGIN_M, (e_sim, e_rs)

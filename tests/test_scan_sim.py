"""The simulated depth camera's shared parts (planning/scan_sim.py): the pinhole rays, the backends and the
noise that both worlds' cameras use."""

from __future__ import annotations

from typing import Any

import numpy as np

from auscultate.planning.body_model import BodyShape, make_body
from auscultate.planning.scan_sim import mesh_caster, pinhole_rays, random_rigid, simulate_scan


def test_pinhole_rays_are_open3ds_to_the_bit() -> None:
    """The numpy rays equal Open3D's ``create_rays_pinhole`` exactly (so the default camera's scans did not
    change when the ray generation moved out of Open3D)."""
    import open3d as o3d

    tensor: Any = o3d.core.Tensor
    rng = np.random.default_rng(0)
    for w, h in ((240, 180), (64, 48)):
        for _ in range(10):
            eye = rng.normal(size=3)
            center = eye + rng.normal(size=3)
            up = np.array([0.0, 1.0, 0.0])
            ref = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
                fov_deg=60.0, center=tensor(center.astype(np.float32)), eye=tensor(eye.astype(np.float32)),
                up=tensor(up.astype(np.float32)), width_px=w, height_px=h,
            ).numpy().reshape(-1, 6)
            origin, dirs = pinhole_rays(60.0, center, eye, up, w, h)
            assert dirs.dtype == np.float32 and dirs.shape == (w * h, 3)
            assert np.array_equal(np.broadcast_to(origin, dirs.shape), ref[:, :3])
            assert np.array_equal(dirs, ref[:, 3:])


def test_any_backend_gets_the_same_camera_and_noise() -> None:
    """``simulate_scan`` with the default backend passed explicitly, or a backend that answers the same,
    gives the same scan: the camera pose, noise and dropouts do not depend on the backend."""
    rng = np.random.default_rng(4)
    body = make_body(BodyShape(bmi=25.0))
    world = random_rigid(rng)
    state = rng.bit_generator.state
    ref = simulate_scan(body, "front", rng, world_from_body=world)
    inner = mesh_caster(body)
    calls: list[int] = []

    def wrapped(eye: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        calls.append(len(dirs))
        t, n = inner(eye, dirs)
        return t.astype(np.float64), -n  # either orientation: the scan turns normals to the camera
    rng.bit_generator.state = state
    got = simulate_scan(body, "front", rng, world_from_body=world, cast=wrapped)
    assert calls == [240 * 180]
    for a, b in zip(ref, got, strict=True):
        assert np.array_equal(a, b)

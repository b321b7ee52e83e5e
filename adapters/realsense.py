"""An Intel RealSense depth camera over ``pyrealsense2`` (``pip install 'auscultate[realsense]'``).

``scan`` captures ``frames`` depth frames (z16), runs librealsense's own post-processing on each, in the
order Intel recommends (decimation, depth->disparity, spatial, temporal, disparity->depth, hole filling;
the temporal filter is fresh for each scan, so two scans never mix), deprojects each with the SDK
(``rs.pointcloud().calculate``) and averages the points pixel by pixel over the frames where that pixel is
valid (deprojection is linear in depth along each pixel's ray, so this is the deprojection of the mean
depth). A pixel valid in fewer than half of the frames is dropped. Normals come from the organised point
grid (cross product of the neighbouring points' differences), oriented towards the camera. With
``max_depth_m``, pixels farther than that (the room behind the patient) are dropped before the normals,
after the filters (the hole filler works on the whole image, as it should). Points and
normals are then moved into the robot's base frame by the cell's extrinsic (base <- camera, the camera's
optical frame: x right, y down, z forward); ``camera_pose`` is that extrinsic.

Where the frames come from is a :class:`DepthSource`: :class:`PipelineSource` (a real camera,
``rs.pipeline`` with the serial number) or :class:`SoftwareSource` (``rs.software_device``: depth images
pushed in by the caller, with intrinsics; the tests feed it a synthetic scene, and the cell driver
``realsense-software`` the simulated patient, :mod:`auscultate.adapters.sim.depth_render`). Everything
after the source is the same code.

Only the software path was run (``tests/test_realsense.py``); no RealSense camera has been attached.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from auscultate.adapters.cellfile import CameraSpec, require
from auscultate.adapters.contracts import (
    Clock,
    DepthCamera,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    WallClock,
)
from auscultate.logs.messages import PointCloud, ScanRequest
from auscultate.planning.motion import pose_from_matrix

__all__ = ["DepthSource", "PipelineSource", "RealSenseCamera", "SoftwareSource"]

#: frames discarded after the stream starts (auto exposure settles)
WARMUP_FRAMES = 15
FRAME_TIMEOUT_MS = 2000


class DepthSource(abc.ABC):
    """Yields ``rs.depth_frame`` objects."""

    @abc.abstractmethod
    def start(self) -> dict[str, str]:
        """Start streaming; returns the device identity (``serial``, ``firmware``, ``name``)."""

    @abc.abstractmethod
    def next_frame(self) -> Any: ...

    def begin_scan(self, side: str) -> None:  # noqa: B027
        """A scan of ``side`` begins (a real camera: nothing; the simulated scene turns the patient)."""

    def stop(self) -> None:  # noqa: B027
        pass


class PipelineSource(DepthSource):
    """A physical camera: ``rs.pipeline`` with the depth stream ``width x height`` z16 at ``fps``."""

    def __init__(self, rs: Any, serial: str, width: int, height: int, fps: int) -> None:
        self.rs, self.serial, self.width, self.height, self.fps = rs, serial, width, height, fps
        self._pipe: Any = None

    def start(self) -> dict[str, str]:
        rs = self.rs
        ctx = rs.context()
        found = [d for d in ctx.query_devices()]
        serials = [d.get_info(rs.camera_info.serial_number) for d in found]
        if not found:
            raise DeviceNotConnected("camera", "no RealSense camera found; check the USB 3 cable (and udev rules)")
        if self.serial and self.serial not in serials:
            raise DeviceNotConnected(
                "camera", f"no RealSense camera with serial {self.serial}; attached: {', '.join(serials)}"
            )
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        pipe = rs.pipeline(ctx)
        try:
            prof = pipe.start(cfg)
        except RuntimeError as e:
            raise DeviceNotConnected(
                "camera", f"cannot start the depth stream {self.width}x{self.height} at {self.fps} fps: {e}"
            ) from None
        self._pipe = pipe
        dev = prof.get_device()
        for _ in range(WARMUP_FRAMES):
            self.next_frame()
        return {
            "serial": dev.get_info(rs.camera_info.serial_number),
            "firmware": dev.get_info(rs.camera_info.firmware_version),
            "name": dev.get_info(rs.camera_info.name),
        }

    def next_frame(self) -> Any:
        try:
            frames = self._pipe.wait_for_frames(FRAME_TIMEOUT_MS)
        except RuntimeError as e:
            raise DeviceTimeout("camera", f"no depth frame within {FRAME_TIMEOUT_MS} ms: {e}") from None
        return frames.get_depth_frame()

    def stop(self) -> None:
        if self._pipe is not None:
            try:
                self._pipe.stop()
            finally:
                self._pipe = None


class SoftwareSource(DepthSource):
    """``rs.software_device``: each frame is the depth image (metres, 0 = no return) ``render(i)`` gives.

    ``fx, fy, ppx, ppy`` are the pinhole intrinsics of a ``width x height`` depth stream (no distortion,
    as a D4xx depth stream reports), depth units 1 mm.
    """

    def __init__(
        self,
        render: Callable[[int], np.ndarray],
        width: int,
        height: int,
        fx: float,
        fy: float,
        ppx: float,
        ppy: float,
        fps: int = 30,
        serial: str = "software-0001",
    ) -> None:
        self.render = render
        self.width, self.height, self.fps = width, height, fps
        self.fx, self.fy, self.ppx, self.ppy = fx, fy, ppx, ppy
        self.serial = serial
        self._i = 0
        self._sensor: Any = None

    def start(self) -> dict[str, str]:
        rs = require("realsense")
        self.rs = rs
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, "Intel RealSense software_device")
        dev.register_info(rs.camera_info.serial_number, self.serial)
        dev.register_info(rs.camera_info.firmware_version, "software")
        s = dev.add_sensor("Depth")
        intr = rs.intrinsics()
        intr.width, intr.height = self.width, self.height
        intr.fx, intr.fy, intr.ppx, intr.ppy = self.fx, self.fy, self.ppx, self.ppy
        intr.model = rs.distortion.brown_conrady
        intr.coeffs = [0.0, 0.0, 0.0, 0.0, 0.0]
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid = rs.stream.depth, 0, 0
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = self.width, self.height, self.fps, 2, rs.format.z16
        vs.intrinsics = intr
        self._profile = s.add_video_stream(vs).as_video_stream_profile()
        s.add_read_only_option(rs.option.depth_units, 0.001)
        s.add_read_only_option(rs.option.stereo_baseline, 50.0)  # mm, a D435's: the disparity filters need it
        self._queue = rs.frame_queue(4)
        s.open(self._profile)
        s.start(self._queue)
        self._dev, self._sensor = dev, s
        return {"serial": self.serial, "firmware": "software", "name": "Intel RealSense software_device"}

    def next_frame(self) -> Any:
        rs = self.rs
        depth_m = np.asarray(self.render(self._i), dtype=np.float64)
        if depth_m.shape != (self.height, self.width):
            raise DeviceFault("camera", f"rendered depth {depth_m.shape} is not {self.height}x{self.width}")
        z = np.clip(np.round(np.nan_to_num(depth_m, nan=0.0) * 1000.0), 0, 65535).astype(np.uint16)
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(z)
        f.stride, f.bpp = self.width * 2, 2
        f.timestamp = self._i * 1000.0 / self.fps
        f.domain = rs.timestamp_domain.hardware_clock
        f.frame_number = self._i
        f.profile = self._profile
        self._i += 1
        self._sensor.on_video_frame(f)
        try:
            return self._queue.wait_for_frame(FRAME_TIMEOUT_MS).as_depth_frame()
        except RuntimeError as e:
            raise DeviceTimeout("camera", f"no frame back from the software device: {e}") from None

    def stop(self) -> None:
        if self._sensor is not None:
            self._sensor.stop()
            self._sensor.close()
            self._sensor = None


def grid_normals(p: np.ndarray, valid: np.ndarray, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Normals of an organised ``(h, w, 3)`` point grid (camera frame), facing the camera, from the points
    ``step`` pixels left/right and up/down; and where they are defined (those four and the pixel valid)."""
    k = int(step)
    n = np.zeros_like(p)
    ok = np.zeros(valid.shape, dtype=bool)
    c_ = (slice(k, -k), slice(k, -k))
    du = p[k:-k, 2 * k:] - p[k:-k, : -2 * k]
    dv = p[2 * k:, k:-k] - p[: -2 * k, k:-k]
    c = np.cross(du, dv)
    norm = np.linalg.norm(c, axis=-1, keepdims=True)
    inner = (valid[c_] & valid[k:-k, 2 * k:] & valid[k:-k, : -2 * k] & valid[2 * k:, k:-k]
             & valid[: -2 * k, k:-k] & (norm[..., 0] > 0))
    c = c / np.maximum(norm, 1e-30)
    flip = np.sum(c * p[c_], axis=-1) > 0  # face the camera (at the origin)
    c[flip] *= -1.0
    n[c_] = c
    ok[c_] = inner
    return n, ok


class RealSenseCamera(DepthCamera):
    """A RealSense depth camera (see the module docstring)."""

    def __init__(
        self,
        *,
        serial: str = "",
        width: int = 848,
        height: int = 480,
        fps: int = 30,
        frames: int = 8,
        extrinsic: Sequence[Sequence[float]] | np.ndarray | None = None,
        decimation: int = 2,
        spatial: bool = True,
        temporal: bool = True,
        hole_filling: int = 1,
        clock: Clock | None = None,
        source: DepthSource | None = None,
        min_points: int = 1000,
        max_depth_m: float = 0.0,
    ) -> None:
        self.serial, self.width, self.height, self.fps = serial, width, height, fps
        self.frames = int(frames)
        self.extrinsic = np.asarray(extrinsic if extrinsic is not None else np.eye(4), dtype=np.float64)
        self.decimation, self.spatial, self.temporal, self.hole_filling = decimation, spatial, temporal, hole_filling
        self.clock = clock if clock is not None else WallClock()
        self._source = source
        self.min_points = min_points
        self.max_depth_m = float(max_depth_m)
        self.identity: dict[str, str] = {}

    @classmethod
    def from_spec(cls, spec: CameraSpec, *, clock: Clock | None = None, source: DepthSource | None = None) -> RealSenseCamera:
        require("realsense")  # a missing SDK is a one-line error when the cell is built, not at connect
        return cls(
            serial=spec.serial, width=spec.width, height=spec.height, fps=spec.fps, frames=spec.frames,
            extrinsic=spec.extrinsic, decimation=spec.decimation, spatial=spec.spatial, temporal=spec.temporal,
            hole_filling=spec.hole_filling, clock=clock, source=source, max_depth_m=spec.max_depth_m,
        )

    @property
    def device_id(self) -> str:
        if not self.identity:
            return f"realsense-{self.serial or 'any'}"
        return f"realsense-{self.identity['serial']}-fw{self.identity['firmware']}"

    def connect(self) -> None:
        rs = require("realsense")
        self._rs = rs
        if self._source is None:
            self._source = PipelineSource(rs, self.serial, self.width, self.height, self.fps)
        try:
            self.identity = {**self._source.start(), "driver": "realsense", "source": type(self._source).__name__,
                             "sdk": f"pyrealsense2 {getattr(rs, '__version__', '?')}"}
        except RuntimeError as e:
            raise DeviceNotConnected("camera", f"cannot open the RealSense camera: {e}") from None

    def disconnect(self) -> None:
        if self._source is not None:
            self._source.stop()

    def _filters(self) -> list[Any]:
        rs = self._rs
        out: list[Any] = []
        if self.decimation > 1:
            d = rs.decimation_filter()
            d.set_option(rs.option.filter_magnitude, float(self.decimation))
            out.append(d)
        if self.spatial or self.temporal:
            out.append(rs.disparity_transform(True))
            if self.spatial:
                out.append(rs.spatial_filter())
            if self.temporal:
                out.append(rs.temporal_filter())
            out.append(rs.disparity_transform(False))
        if self.hole_filling >= 0:
            out.append(rs.hole_filling_filter(int(self.hole_filling)))
        return out

    def scan(self, req: ScanRequest) -> PointCloud:
        if req.side not in ("front", "back"):
            raise DeviceFault("camera", f"side={req.side!r} must be 'front' or 'back'", kind="invalid_request")
        if self._source is None or not hasattr(self, "_rs"):
            raise DeviceNotConnected("camera", "not connected")
        rs = self._rs
        self._source.begin_scan(req.side)
        filters = self._filters()
        pc = rs.pointcloud()
        acc: np.ndarray | None = None
        cnt: np.ndarray | None = None
        for _ in range(self.frames):
            f = self._source.next_frame()
            for flt in filters:
                f = flt.process(f)
            f = f.as_depth_frame()
            h, w = f.get_height(), f.get_width()
            v = np.asanyarray(pc.calculate(f).get_vertices()).view(np.float32).reshape(h, w, 3).astype(np.float64)
            ok = v[..., 2] > 0
            if acc is None or cnt is None:
                acc, cnt = np.zeros_like(v), np.zeros((h, w), dtype=np.int64)
            acc[ok] += v[ok]
            cnt += ok
        self.clock.advance(self.frames / self.fps)  # a simulated clock: the capture time; a real one: no-op
        assert acc is not None and cnt is not None
        valid = cnt * 2 >= self.frames
        if self.max_depth_m > 0:  # the background (a wall, the room) beyond the patient
            valid &= acc[..., 2] <= self.max_depth_m * np.maximum(cnt, 1)
        p = np.where(valid[..., None], acc / np.maximum(cnt, 1)[..., None], 0.0)
        n, nok = grid_normals(p, valid)
        keep = valid & nok
        pts_c, nrm_c = p[keep], n[keep]
        r, t = self.extrinsic[:3, :3], self.extrinsic[:3, 3]
        pts = pts_c @ r.T + t
        nrm = nrm_c @ r.T
        if len(pts) < self.min_points:
            raise DeviceFault(
                "camera", f"only {len(pts)} valid depth points (need {self.min_points}); is anything in view?", kind="empty"
            )
        return PointCloud(
            side=req.side,
            points=pts.astype(np.float32),
            normals=nrm.astype(np.float32),
            camera_pose=pose_from_matrix(self.extrinsic),
            device_id=self.device_id,
        )


def pinhole_rays(width: int, height: int, fx: float, fy: float, ppx: float, ppy: float) -> np.ndarray:
    """Unit-z rays ``(h, w, 3)`` of each pixel centre (for rendering a synthetic depth image)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - ppx) / fx, (v - ppy) / fy, np.ones_like(u)], axis=-1)

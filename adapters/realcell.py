"""Build a real cell's devices from its cell file (``auscultate devices --cell-file``, ``docs/real-cell.md``)."""

from __future__ import annotations

from typing import Any

from auscultate.adapters.cellfile import CameraSpec, CellFile, CellFileError

__all__ = ["build_devices"]


def build_devices(cell: CellFile, sim: Any, *, clock: Any = None, world: Any = None) -> tuple[Any, Any, Any]:
    """``(arm, camera, stethoscope)``: the real drivers the cell file names, the simulated devices of
    ``sim`` (a :class:`~auscultate.adapters.contracts.Devices`) for the others. Constructing a driver does
    no I/O; ``connect()`` (the device server's start) reaches the device.

    ``realsense-software`` and ``audio-loopback`` (the real SDK paths, checked without the hardware) need
    ``world``, the simulated patient's :class:`~auscultate.adapters.sim.world.SimWorld`: the camera renders
    it, the loopback plays the simulated stethoscope's sound."""
    from auscultate.adapters.contracts import WallClock

    clock = clock if clock is not None else WallClock()
    arm, camera, steth = sim.arm, sim.camera, sim.stethoscope
    if cell.arm.driver == "ur":
        from auscultate.adapters.ur import URArm

        arm = URArm.from_spec(cell.arm, clock=clock)
    if cell.camera.driver == "realsense":
        from auscultate.adapters.realsense import RealSenseCamera

        camera = RealSenseCamera.from_spec(cell.camera, clock=clock)
    elif cell.camera.driver == "realsense-software":
        camera = software_camera(cell.camera, world)
    if cell.stethoscope.driver == "audio":
        from auscultate.adapters.audio import AudioStethoscope

        steth = AudioStethoscope.from_spec(cell.stethoscope, clock=clock)
    elif cell.stethoscope.driver == "audio-loopback":
        from auscultate.adapters.audio import LoopbackStethoscope

        steth = LoopbackStethoscope.from_spec(cell.stethoscope, sim.stethoscope)
    return arm, camera, steth


#: where the software camera crops the room behind the patient when the cell file does not say
SOFTWARE_MAX_DEPTH_M = 1.6


def software_camera(spec: CameraSpec, world: Any) -> Any:
    """The ``realsense-software`` camera: :class:`~auscultate.adapters.realsense.RealSenseCamera` reading
    the simulated patient's D435-like depth frames from a pyrealsense2 ``software_device``. An identity
    ``extrinsic`` (the cell file's default) means the default view, 1 m in front of the chest."""
    import dataclasses

    import numpy as np

    from auscultate.adapters.realsense import RealSenseCamera
    from auscultate.adapters.sim.depth_render import SimDepthSource, default_extrinsic

    if world is None:
        raise CellFileError(f"{spec.driver}: needs the simulated patient (auscultate devices --cell-file builds it)")
    ext = np.asarray(spec.extrinsic, dtype=np.float64)
    if np.allclose(ext, np.eye(4)):
        ext = default_extrinsic()
    spec = dataclasses.replace(spec, extrinsic=tuple(tuple(float(x) for x in r) for r in ext),
                               max_depth_m=spec.max_depth_m or SOFTWARE_MAX_DEPTH_M)
    source = SimDepthSource(world, ext, fps=spec.fps, serial=spec.serial or "sim-d435")
    return RealSenseCamera.from_spec(spec, clock=world.clock, source=source)

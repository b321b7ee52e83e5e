"""Build a real cell's devices from its cell file (``auscultate devices --cell-file``, ``docs/real-cell.md``)."""

from __future__ import annotations

from typing import Any

from auscultate.adapters.cellfile import CellFile

__all__ = ["build_devices"]


def build_devices(cell: CellFile, sim: Any, *, clock: Any = None) -> tuple[Any, Any, Any]:
    """``(arm, camera, stethoscope)``: the real drivers the cell file names, the simulated devices of
    ``sim`` (a :class:`~auscultate.adapters.contracts.Devices`) for the others. Constructing a driver does
    no I/O; ``connect()`` (the device server's start) reaches the device."""
    from auscultate.adapters.contracts import WallClock

    clock = clock if clock is not None else WallClock()
    arm, camera, steth = sim.arm, sim.camera, sim.stethoscope
    if cell.arm.driver == "ur":
        from auscultate.adapters.ur import URArm

        arm = URArm.from_spec(cell.arm, clock=clock)
    if cell.camera.driver == "realsense":
        from auscultate.adapters.realsense import RealSenseCamera

        camera = RealSenseCamera.from_spec(cell.camera, clock=clock)
    if cell.stethoscope.driver == "audio":
        from auscultate.adapters.audio import AudioStethoscope

        steth = AudioStethoscope.from_spec(cell.stethoscope, clock=clock)
    return arm, camera, steth

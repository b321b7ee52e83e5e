"""Pick the device implementations by a ``type`` name: ``sim`` (in-process) or ``zenoh`` (remote).

``replay`` devices are built by the replay package from a log, not here.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Literal

from auscultate.adapters.contracts import Devices, Operator, SimClock

if TYPE_CHECKING:
    from auscultate.adapters.sim.world import SimWorld

__all__ = ["DeviceConfigError", "make_devices"]


class DeviceConfigError(ValueError):
    """An unknown device type or a missing option (e.g. ``zenoh`` without ``connect``)."""


def make_devices(
    kind: Literal["sim", "zenoh"],
    *,
    seed: int,
    clock: SimClock,
    connect: str | None = None,
    cell: str | None = None,
    sample_rate: int = 4000,
    bmi: float | None = None,
    clean_sources: Path | None = None,
    operator: Operator | None = None,
    tls: Path | None = None,
    world: str = "default",
) -> tuple[Devices, SimWorld | None]:
    """Devices of ``kind``; the SimWorld is returned for ``sim`` (None for ``zenoh``: it lives remotely).

    ``zenoh``: clients of the devices served at ``connect`` under ``auscultation/<cell>/``; the operator
    is ``operator`` if given, else a :class:`~auscultate.adapters.zenoh.client.ZenohOperator` inbox (for
    ``auscultate abort``), wrapped in an :class:`~auscultate.adapters.safety.AbortWatcher` (an abort cuts
    the device call in flight short). ``seed``, ``bmi``, ``sample_rate``, ``clean_sources`` only apply to ``sim``
    (the remote process was started with its own); so does ``world`` (``default`` or ``mujoco``, the
    simulated cell: :data:`auscultate.adapters.sim.WORLDS`). ``tls``: a cell folder (``auscultate cell init``);
    the clients use its exam certificate and its cell name (``cell`` defaults to it, else ``sim``).
    Nothing connects until ``Devices.connect()``.
    """
    if kind == "sim":
        from auscultate.adapters.sim import make_sim_devices

        try:
            devices, sim_world = make_sim_devices(
                seed, clock, bmi=bmi, sample_rate=sample_rate, clean_sources=clean_sources, operator=operator,
                world=world,
            )
        except ImportError as e:
            raise DeviceConfigError(
                f"world {world!r} needs {e.name or 'a package'}: install the extra (pip install 'auscultate[mujoco]')"
            ) from None
        except ValueError as e:
            raise DeviceConfigError(str(e)) from None
        return devices, sim_world
    if kind == "zenoh":
        if not connect:
            raise DeviceConfigError(
                "zenoh devices need an endpoint: pass connect='tcp/127.0.0.1:7447' (--connect)"
            )
        from auscultate.adapters.safety import AbortWatcher
        from auscultate.adapters.zenoh.client import (
            ZenohArm,
            ZenohCamera,
            ZenohLink,
            ZenohOperator,
            ZenohStethoscope,
        )
        from auscultate.adapters.zenoh.config import TlsSettings, ZenohConfigError

        try:
            link_tls = None
            if tls is not None:
                from auscultate.adapters.zenoh.secure import CellDir

                tls_cell = CellDir.load(tls).cell
                if cell is not None and cell != tls_cell:
                    raise ZenohConfigError(f"cell {cell!r} is not the cell of --tls {tls} ({tls_cell!r})")
                cell, link_tls = tls_cell, TlsSettings(Path(tls), "exam")
            cell = cell or "sim"
            link = ZenohLink(connect, tls=link_tls)
            inbox = operator if operator is not None else ZenohOperator(link, cell)
            devs = Devices(
                arm=ZenohArm(link, cell, clock),
                camera=ZenohCamera(link, cell, clock),
                stethoscope=ZenohStethoscope(link, cell, clock),
                # calls block in real time: the operator's abort cuts the one in flight short at once
                operator=AbortWatcher(inbox, on_abort=link.interrupt),
                interrupt=link.interrupt,
            )
        except ZenohConfigError as e:
            raise DeviceConfigError(str(e)) from None
        return devs, None
    raise DeviceConfigError(f"unknown device type {kind!r}; use 'sim' or 'zenoh'")

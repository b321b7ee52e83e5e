"""Command-line entry points of the Zenoh device services.

* :func:`devices_command` serves the simulated patient, arm, camera and stethoscope from one process
  (``auscultate devices --sim --listen tcp/127.0.0.1:7447``; also ``python -m auscultate.adapters.zenoh.cli``).
  It prints one line ``READY <endpoint> cell=<cell> patient=<pseudonym>`` on stdout once every service is
  declared, then serves until SIGINT/SIGTERM (or ``--serve-seconds``).
* :func:`abort_command` / :func:`operator_command` / :func:`send_operator` send an operator input to a
  running exam (``auscultate abort --connect tcp/127.0.0.1:7447``, ``auscultate operator accept``).
* ``tls``: a cell folder of ``auscultate cell init`` (:mod:`auscultate.adapters.zenoh.secure`); the devices
  use its device certificate and access list, ``abort``/``operator`` its operator certificate, and the
  cell name is the folder's. A non-loopback endpoint needs it.

Both functions take plain typed keyword arguments, so ``typer`` can mount them directly.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
from pathlib import Path

from auscultate.adapters.contracts import DeviceError, SimClock
from auscultate.adapters.safety import SafetyLimits
from auscultate.adapters.zenoh.client import send_operator
from auscultate.adapters.zenoh.config import (
    DEFAULT_ENDPOINT,
    TlsSettings,
    ZenohConfigError,
    ZenohSettings,
    check_cell,
    open_session,
)
from auscultate.logs.messages import AbortRequest

__all__ = ["abort_command", "check_device_options", "devices_command", "operator_command", "send_operator"]


class DevicesCommandError(ValueError):
    """A bad option of ``auscultate devices`` (the message says which and what to give)."""


#: the simulated stethoscope's sample rates (Hz) and the simulated patients' BMI range (kg/m^2)
SAMPLE_RATE_RANGE = (1000, 48000)
BMI_RANGE = (15.0, 40.0)
SEED_MAX = 2**31 - 1  # seeds reach Open3D's RANSAC, whose seed is a C int


def check_device_options(
    seed: int = 0,
    bmi: float | None = None,
    sample_rate: int = 4000,
    clean_sources: Path | None = None,
    serve_seconds: float | None = None,
) -> None:
    """Refuse a bad numeric option or folder of ``devices`` before anything is served (one-line message)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise DevicesCommandError(f"--seed {seed!r}: out of range; allowed 0..{SEED_MAX}")
    if bmi is not None and not (math.isfinite(bmi) and BMI_RANGE[0] <= bmi <= BMI_RANGE[1]):
        raise DevicesCommandError(f"--bmi {bmi}: out of range; allowed [{BMI_RANGE[0]:g}, {BMI_RANGE[1]:g}] kg/m^2")
    lo, hi = SAMPLE_RATE_RANGE
    if isinstance(sample_rate, bool) or not isinstance(sample_rate, int) or not lo <= sample_rate <= hi:
        raise DevicesCommandError(f"--sample-rate {sample_rate!r}: out of range; allowed {lo}..{hi} Hz")
    if serve_seconds is not None and not (math.isfinite(serve_seconds) and serve_seconds > 0):
        raise DevicesCommandError(f"--serve-seconds {serve_seconds}: give a positive number of seconds")
    if clean_sources is not None:
        from auscultate.adapters.sim.sound import SoundSynthesisError, load_clean_sources

        for structure in ("heart", "lung"):
            try:
                load_clean_sources(Path(clean_sources), structure)  # type: ignore[arg-type]
            except SoundSynthesisError as e:
                raise DevicesCommandError(f"--clean-sources: {e}") from None


def _tls_cell(tls: Path | None, cell: str | None, role: str) -> tuple[TlsSettings | None, str]:
    """The TLS settings of ``role`` from the cell folder ``tls`` and the cell name (the folder's, else
    ``cell``, else ``sim``); a ``--cell`` other than the folder's is an error."""
    if tls is None:
        return None, check_cell(cell if cell is not None else "sim")
    from auscultate.adapters.zenoh.secure import CellDir

    d = CellDir.load(tls)
    if cell is not None and cell != d.cell:
        raise ZenohConfigError(f"--cell {cell} is not the cell of --tls {tls} ({d.cell}); leave --cell out")
    return TlsSettings(Path(tls), role), d.cell


def _operator_link(
    connect: str, cell: str | None, tls: Path | None, allow_remote: bool
) -> tuple[TlsSettings | None, str]:
    """Check the options of ``abort`` / ``operator`` before anything is sent (a mistake is a usage error)."""
    try:
        tls_settings, cell = _tls_cell(tls, cell, "operator")
        ZenohSettings.of("client", connect=connect, allow_non_loopback=allow_remote, tls=tls_settings).validate()
    except ZenohConfigError as e:
        raise DevicesCommandError(str(e)) from None
    return tls_settings, cell


def devices_command(
    sim: bool = True,
    listen: str = DEFAULT_ENDPOINT,
    seed: int = 0,
    cell: str | None = None,
    bmi: float | None = None,
    sample_rate: int = 4000,
    clean_sources: Path | None = None,
    mode: str = "router",
    allow_remote: bool = False,
    serve_seconds: float | None = None,
    limits: SafetyLimits | None = None,
    tls: Path | None = None,
    cell_file: Path | None = None,
    drivers: dict[str, str | None] | None = None,
    world: str = "default",
) -> int:
    """Serve the simulated devices over Zenoh on ``listen`` until interrupted; returns the exit code.

    ``limits`` are the cell's safety limits the server enforces whoever calls (default: ``SafetyLimits()``,
    the exam protocol's defaults: 15 N, 12 N targets, 0.065 m/s, 3 cm past the surface, the workspace box).

    ``mode`` is the Zenoh mode of this process (``router`` by default, so that the exam and
    ``auscultate abort`` reach each other through it). Only simulated devices exist today: ``sim`` must
    be true (a hardware driver would be served by the same :class:`DeviceServer`). With ``tls`` (a cell
    folder) the router listens with mutual TLS and the folder's access list; without it only on loopback.

    ``drivers`` (``{"arm": "ur:HOST", "camera": "realsense-software", ...}``, the ``--arm/--camera/
    --stethoscope`` options) names drivers without a file (:func:`auscultate.adapters.cellfile.cell_from_flags`).
    ``cell_file`` (a TOML cell file, :mod:`auscultate.adapters.cellfile`, ``docs/real-cell.md``) serves the
    real drivers it names (UR arm, RealSense camera, audio stethoscope), the simulated device of patient
    ``seed`` for the others, with its ``[safety]`` limits (``limits`` must then be left out).
    """
    from auscultate.adapters.sim import make_sim_devices
    from auscultate.adapters.zenoh.server import DeviceServer

    cellf = None
    flags = {k: v for k, v in (drivers or {}).items() if v is not None}
    if flags and cell_file is not None:
        raise DevicesCommandError("--arm/--camera/--stethoscope and --cell-file exclude each other: put them in the file")
    if flags:
        from auscultate.adapters.cellfile import CellFileError, cell_from_flags

        try:
            cellf = cell_from_flags(flags.get("arm"), flags.get("camera"), flags.get("stethoscope"))
        except CellFileError as e:
            raise DevicesCommandError(str(e)) from None
        if limits is None:
            limits = cellf.safety
    elif cell_file is not None:
        from auscultate.adapters.cellfile import CellFileError, load_cell_file

        try:
            cellf = load_cell_file(cell_file)
        except CellFileError as e:
            raise DevicesCommandError(str(e)) from None
        if limits is not None:
            raise DevicesCommandError("--cell-file: the safety limits come from its [safety] section")
        limits = cellf.safety
        if cell is None and tls is None:
            cell = cellf.name
    elif not sim:
        raise DevicesCommandError(
            "give --sim (the simulated cell) or --cell-file CELL.toml (a real cell, see docs/real-cell.md)"
        )
    check_device_options(seed=seed, bmi=bmi, sample_rate=sample_rate, clean_sources=clean_sources,
                         serve_seconds=serve_seconds)
    try:
        tls_settings, cell = _tls_cell(tls, cell, "device")
        if cellf is not None and cellf.name is not None and cellf.name != cell:
            raise ZenohConfigError(
                f"--cell-file {cell_file}: [cell] name = {cellf.name!r}, but the cell is {cell!r} "
                f"({'the --tls folder' if tls is not None else '--cell'}); make them the same or leave name out"
            )
        settings = ZenohSettings.of(mode, listen=listen, allow_non_loopback=allow_remote, tls=tls_settings)  # type: ignore[arg-type]
        settings.validate()
    except ZenohConfigError as e:
        raise DevicesCommandError(str(e)) from None
    audit = logging.getLogger("auscultate.devices")
    if not audit.handlers:  # refusals, safety stops and lease changes: one line each on stderr
        to_stderr = logging.StreamHandler(sys.stderr)
        to_stderr.setFormatter(logging.Formatter("%(asctime)s devices %(levelname)s %(message)s"))
        audit.addHandler(to_stderr)
        audit.setLevel(logging.INFO)
    if tls is None and listen.strip().startswith(("tls/", "quic/")):
        raise DevicesCommandError(
            f"--listen {listen}: a TLS endpoint needs certificates, and none are configured; pass --tls DIR "
            "(see docs/deployment.md), or listen on tcp/127.0.0.1:PORT"
        )
    clock = SimClock()
    devices, world_ = make_sim_devices(
        seed, clock, bmi=bmi, sample_rate=sample_rate, clean_sources=clean_sources, world=world
    )
    arm, camera, stethoscope = devices.arm, devices.camera, devices.stethoscope
    if cellf is not None:
        from auscultate.adapters.cellfile import CellFileError
        from auscultate.adapters.realcell import build_devices

        try:
            arm, camera, stethoscope = build_devices(cellf, devices, world=world_)
        except CellFileError as e:
            raise DevicesCommandError(str(e)) from None
    try:
        session = open_session(settings)
    except ZenohConfigError as e:
        raise DevicesCommandError(str(e)) from None
    stop = threading.Event()

    def _stop(*_: object) -> None:
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    server = DeviceServer(
        session,
        cell,
        arm=arm,
        camera=camera,
        stethoscope=stethoscope,
        limits=limits if limits is not None else SafetyLimits(),
        describe=cellf.describe() if cellf is not None else None,
    )
    try:
        try:
            server.start()  # connects every device: a robot in a stop, a missing camera... end here
        except DeviceError as e:
            raise DevicesCommandError(f"{e.device} not served: {e.detail}") from None
        real = f" real={','.join(cellf.real()) or 'none'}" if cellf is not None else ""
        ids = (" ids=" + ",".join(d.device_id for d in (arm, camera, stethoscope))) if cellf is not None else ""
        print(
            f"READY {listen} cell={cell} patient={world_.patient.pseudonym} bmi={world_.patient.bmi:.1f}"
            + (" tls=mtls+acl" if tls_settings is not None else "") + real + ids,
            flush=True,
        )
        stop.wait(timeout=serve_seconds)
    finally:
        server.close()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def abort_command(
    connect: str = DEFAULT_ENDPOINT,
    reason: str = "operator abort",
    cell: str | None = None,
    allow_remote: bool = False,
    tls: Path | None = None,
) -> int:
    """Send an ``AbortRequest`` to the exam on ``cell``; 0 when the exam acknowledged it, 1 otherwise."""
    tls_settings, cell = _operator_link(connect, cell, tls, allow_remote)
    try:
        send_operator(
            connect, AbortRequest(reason=reason), cell=cell, allow_non_loopback=allow_remote, tls=tls_settings
        )
    except (DeviceError, ZenohConfigError) as e:
        print(f"abort not delivered: {e}", file=sys.stderr)
        return 1
    print(f"abort delivered to cell {cell} via {connect}")
    return 0


OPERATOR_ACTIONS = ("abort", "accept", "reject", "pause", "resume", "confirm", "skip")


def operator_command(
    action: str = "abort",
    connect: str = DEFAULT_ENDPOINT,
    side: str = "front",
    reason: str = "operator abort",
    cell: str | None = None,
    allow_remote: bool = False,
    tls: Path | None = None,
) -> int:
    """Send one operator input to a running exam: abort, accept/reject (the registration of ``side``),
    pause/resume, confirm/skip (the next press). 0 when the exam acknowledged it, 1 otherwise."""
    from auscultate.adapters.contracts import OperatorInput
    from auscultate.logs.messages import ConfirmPress, PauseRequest, ReviewDecision

    if action not in OPERATOR_ACTIONS:
        raise DevicesCommandError(f"action {action!r} must be one of {', '.join(OPERATOR_ACTIONS)}")
    if side not in ("front", "back"):
        raise DevicesCommandError(f"side {side!r} must be 'front' or 'back'")
    tls_settings, cell = _operator_link(connect, cell, tls, allow_remote)
    msg: OperatorInput
    if action == "abort":
        msg = AbortRequest(reason=reason, operator="remote")
    elif action in ("accept", "reject"):
        msg = ReviewDecision(side=side, decision=action, operator="remote")  # type: ignore[arg-type]
    elif action in ("pause", "resume"):
        msg = PauseRequest(paused=action == "pause", operator="remote")
    else:
        msg = ConfirmPress(accept=action == "confirm", operator="remote")
    try:
        send_operator(connect, msg, cell=cell, allow_non_loopback=allow_remote, tls=tls_settings)
    except (DeviceError, ZenohConfigError) as e:
        print(f"{action} not delivered: {e}", file=sys.stderr)
        return 1
    print(f"{action} delivered to cell {cell} via {connect}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m auscultate.adapters.zenoh.cli --sim --listen tcp/127.0.0.1:7447 --seed 3``."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m auscultate.adapters.zenoh.cli", description=devices_command.__doc__)
    p.add_argument("--sim", action="store_true", default=True)
    p.add_argument("--listen", default=DEFAULT_ENDPOINT)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cell", default=None)
    p.add_argument("--bmi", type=float, default=None)
    p.add_argument("--sample-rate", type=int, default=4000)
    p.add_argument("--clean-sources", type=Path, default=None)
    p.add_argument("--mode", default="router", choices=["router", "peer"])
    p.add_argument("--allow-remote", action="store_true")
    p.add_argument("--serve-seconds", type=float, default=None)
    p.add_argument("--tls", type=Path, default=None)
    p.add_argument("--cell-file", type=Path, default=None)
    a = p.parse_args(argv)
    try:
        return devices_command(
            sim=a.sim,
            listen=a.listen,
            seed=a.seed,
            cell=a.cell,
            bmi=a.bmi,
            sample_rate=a.sample_rate,
            clean_sources=a.clean_sources,
            mode=a.mode,
            allow_remote=a.allow_remote,
            serve_seconds=a.serve_seconds,
            tls=a.tls,
            cell_file=a.cell_file,
        )
    except (DevicesCommandError, ConnectionError, ValueError, DeviceError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

"""The device contract suite over Zenoh: simulated devices served from a SEPARATE PROCESS on loopback.

The server is ``python -m auscultate.adapters.zenoh.cli --sim --listen tcp/127.0.0.1:<free port>``; the clients
(ZenohArm, ZenohCamera, ZenohStethoscope, ZenohOperator) run in the test process. Also checked here:
malformed payloads in both directions, timeouts, lost liveliness and a missing server.
"""

from __future__ import annotations

import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from auscultate.adapters.contracts import (
    DeviceLost,
    DeviceNotConnected,
    DeviceTimeout,
    PayloadError,
    SimClock,
)
from auscultate.adapters.factory import make_devices
from auscultate.adapters.sim.camera import SCAN_DURATION_S
from auscultate.adapters.zenoh.client import Timeouts, ZenohCamera, ZenohLink, ZenohOperator, send_operator
from auscultate.adapters.zenoh.config import ZenohSettings, device_key, open_session
from auscultate.logs.codec import decode_wire, encode_wire
from auscultate.logs.messages import AbortRequest, DeviceFault, DeviceIdentity, RecordRequest, ScanRequest
from tests.contract_suite import Cell, DeviceContract

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServerProcess:
    """``python -m auscultate.adapters.zenoh.cli`` in a child process; waits for its READY line."""

    def __init__(self, seed: int = 11, bmi: float = 27.0) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "auscultate.adapters.zenoh.cli",
                "--sim",
                "--listen",
                self.endpoint,
                "--seed",
                str(seed),
                "--bmi",
                str(bmi),
            ],
            cwd=REPO,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.ready_line = self._wait_ready(90.0)

    def _wait_ready(self, timeout_s: float) -> str:
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read() if self.proc.stderr else ""
                raise RuntimeError(f"device server exited with {self.proc.returncode}: {err[-2000:]}")
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith("READY"):
                    return line.strip()
        self.stop()
        raise RuntimeError("device server did not print READY within the timeout")

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    srv = ServerProcess()
    yield srv
    srv.stop()
    assert srv.proc.returncode == 0, "the server should exit cleanly on SIGTERM"


class TestZenohDevices(DeviceContract):
    @pytest.fixture
    def cell(self, server: ServerProcess) -> Iterator[Cell]:
        clock = SimClock()
        devices, world = make_devices("zenoh", seed=0, clock=clock, connect=server.endpoint)
        assert world is None
        devices.connect()
        yield Cell(devices=devices, clock=clock, scan_duration_s=SCAN_DURATION_S)
        devices.disconnect()


# ---------------------------------------------------------------------------------- wire errors
def test_malformed_request_gets_a_clear_error_and_the_server_keeps_serving(server: ServerProcess) -> None:
    clock = SimClock()
    devices, _ = make_devices("zenoh", seed=0, clock=clock, connect=server.endpoint)
    devices.connect()
    try:
        cam = devices.camera
        assert isinstance(cam, ZenohCamera)
        for bad in (
            b"not json at all",
            b'{"type": "camera.scan"}',
            encode_wire(RecordRequest(seconds=1.0, structure="heart")),
        ):
            r = cam.request_raw("scan", bad)
            assert r.ok is None and r.err is not None
            fault = decode_wire(r.err.payload.to_bytes(), expect=DeviceFault)
            assert fault.kind == "malformed" and "scan" in fault.detail
        # a wrong-typed field is caught by the codec too
        raw = encode_wire(ScanRequest(side="front")).replace(b'"front"', b'"sideways"')
        fault = decode_wire(cam.request_raw("scan", raw).err.payload.to_bytes(), expect=DeviceFault)  # type: ignore[union-attr]
        assert fault.kind == "malformed" and "sideways" in fault.detail
        # ... and the server still serves
        pc = cam.scan(ScanRequest(side="front"))
        assert len(pc.points) > 1000
    finally:
        devices.disconnect()


@pytest.fixture
def side_session(server: ServerProcess) -> Iterator[zenoh.Session]:
    """A second session in this process (connected to the server, which routes) for fake devices."""
    s = open_session(ZenohSettings.of("client", connect=server.endpoint))
    yield s
    s.close()


def test_undecodable_reply_is_a_payload_error(server: ServerProcess, side_session: zenoh.Session) -> None:
    def garbage(q: zenoh.Query) -> None:
        q.reply(q.key_expr, b"\x00\xffnot a message")

    entities: list[Any] = [
        side_session.declare_queryable(
            device_key("bad", "camera", "identity"), lambda q: q.reply(q.key_expr, b"{}")
        ),
        side_session.declare_queryable(device_key("bad", "camera", "scan"), garbage),
        side_session.liveliness().declare_token(device_key("bad", "camera", "alive")),
    ]
    try:
        cam = ZenohCamera(ZenohLink(server.endpoint), "bad", SimClock())
        with pytest.raises(PayloadError):
            cam.connect()  # the identity reply '{}' is not a message either
    finally:
        for e in entities:
            e.undeclare()


def test_no_reply_within_timeout_is_a_device_timeout(
    server: ServerProcess, side_session: zenoh.Session
) -> None:
    held: queue.Queue[zenoh.Query] = queue.Queue()
    ident = encode_wire(DeviceIdentity(device="camera", implementation="Silent", device_id="silent-cam"))
    entities: list[Any] = [
        side_session.declare_queryable(
            device_key("slow", "camera", "identity"), lambda q: q.reply(q.key_expr, ident)
        ),
        side_session.declare_queryable(device_key("slow", "camera", "scan"), held.put),  # never answered
        side_session.liveliness().declare_token(device_key("slow", "camera", "alive")),
    ]
    try:
        clock = SimClock()
        cam = ZenohCamera(ZenohLink(server.endpoint), "slow", clock, Timeouts(scale=0.05))
        cam.connect()
        assert cam.device_id == "silent-cam"
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout):
            cam.scan(ScanRequest(side="front"))
        assert time.monotonic() - t0 < 5.0
        assert clock.now_ns() == 0
        cam.disconnect()
    finally:
        while not held.empty():
            held.get().drop()
        for e in entities:
            e.undeclare()


def test_missing_server_is_not_connected() -> None:
    devices, _ = make_devices("zenoh", seed=0, clock=SimClock(), connect=f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(DeviceNotConnected):
        devices.connect()


def test_non_loopback_endpoint_is_refused() -> None:
    from auscultate.adapters.factory import DeviceConfigError

    with pytest.raises(DeviceConfigError, match="loopback"):
        make_devices("zenoh", seed=0, clock=SimClock(), connect="tcp/192.0.2.1:7447")


def test_server_that_dies_is_device_lost() -> None:
    srv = ServerProcess(seed=5)
    try:
        clock = SimClock()
        devices, _ = make_devices("zenoh", seed=0, clock=clock, connect=srv.endpoint)
        devices.connect()
        devices.stethoscope.record(RecordRequest(seconds=0.5, structure="heart"))
        srv.stop(signal.SIGKILL)
        deadline = time.monotonic() + 20.0
        err: Exception | None = None
        while time.monotonic() < deadline:
            try:
                devices.stethoscope.record(RecordRequest(seconds=0.5, structure="heart"))
            except DeviceLost as e:
                err = e
                break
            except DeviceTimeout:
                pass
            time.sleep(0.1)
        assert isinstance(err, DeviceLost)
        devices.disconnect()
    finally:
        srv.stop(signal.SIGKILL)


# ------------------------------------------------------------------------------------- operator
def test_abort_reaches_the_exam_operator_inbox(server: ServerProcess) -> None:
    op = ZenohOperator(ZenohLink(server.endpoint), "sim")
    op.connect()
    try:
        assert op.poll() == []
        ack: list[object] = []
        t = threading.Thread(
            target=lambda: ack.append(send_operator(server.endpoint, AbortRequest(reason="test abort")))
        )
        t.start()
        t.join(timeout=20)
        assert ack and isinstance(ack[0], AbortRequest)
        got = op.poll()
        assert len(got) == 1 and isinstance(got[0], AbortRequest) and got[0].reason == "test abort"
        assert op.poll() == []
    finally:
        op.disconnect()


def test_abort_without_exam_times_out(server: ServerProcess) -> None:
    with pytest.raises(DeviceTimeout):
        send_operator(server.endpoint, AbortRequest(reason="nobody"), cell="nobody", timeout_s=0.5)


def test_operator_command_delivers_review_and_pause(server: ServerProcess) -> None:
    from auscultate.adapters.zenoh.cli import operator_command
    from auscultate.logs.messages import PauseRequest, ReviewDecision

    op = ZenohOperator(ZenohLink(server.endpoint), "sim")
    op.connect()
    try:
        assert operator_command("accept", connect=server.endpoint, side="back") == 0
        assert operator_command("pause", connect=server.endpoint) == 0
        got = op.poll()
        assert isinstance(got[0], ReviewDecision) and got[0].side == "back" and got[0].decision == "accept"
        assert isinstance(got[1], PauseRequest) and got[1].paused
    finally:
        op.disconnect()
    assert operator_command("abort", connect=server.endpoint, cell="nobody-here") == 1


def test_devices_command_refuses_bad_options() -> None:
    from auscultate.adapters.zenoh.cli import DevicesCommandError, devices_command

    with pytest.raises(DevicesCommandError, match="loopback"):
        devices_command(listen="tcp/10.1.2.3:7447")
    with pytest.raises(DevicesCommandError, match="proto/host:port"):
        devices_command(listen="127.0.0.1")
    with pytest.raises(DevicesCommandError, match="cell"):
        devices_command(cell="a/b")
    with pytest.raises(DevicesCommandError, match="--sim"):
        devices_command(sim=False)


def test_remote_and_in_process_simulation_give_identical_replies_and_times() -> None:
    """Same seed, same requests: the served world answers byte for byte like the in-process one."""
    from auscultate.adapters.contracts import Devices
    from auscultate.logs.messages import MoveLinearRequest, PressRequest, RetractRequest
    from auscultate.planning.motion import approach_pose
    from tests.contract_suite import surface_target

    def script(devs: Devices) -> list[object]:
        pc = devs.camera.scan(ScanRequest(side="front"))
        p, n = surface_target(pc)
        out: list[object] = [pc]
        out.append(
            devs.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=0.065, w_max=1.0))
        )
        out.append(
            devs.arm.press(
                PressRequest(
                    direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.11
                )  # type: ignore[arg-type]
            )
        )
        out.append(devs.stethoscope.record(RecordRequest(seconds=2.0, structure="heart")))
        out.append(devs.arm.retract(RetractRequest(direction=tuple(n), distance=0.1, speed=0.065)))  # type: ignore[arg-type]
        return out

    srv = ServerProcess(seed=13, bmi=31.0)
    try:
        rclock = SimClock()
        remote, _ = make_devices("zenoh", seed=0, clock=rclock, connect=srv.endpoint)
        remote.connect()
        got_remote = script(remote)
        remote.disconnect()
    finally:
        srv.stop()
    lclock = SimClock()
    local, _ = make_devices("sim", seed=13, clock=lclock, bmi=31.0)
    got_local = script(local)
    for a, b in zip(got_remote, got_local, strict=True):
        assert a == b
    assert rclock.now_ns() == lclock.now_ns()

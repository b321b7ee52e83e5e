"""Bad input to a real cell, through the real SDKs on a machine with no devices: each is one line saying
what is wrong and what to do, and nothing is served half (no READY line, exit 2). Cell-file keys:
tests/test_cellfile.py; a robot in a stop at connect and at each command: tests/test_ur.py; certificates
of another CA: tests/test_zenoh_tls.py and tests/test_real_cell_exam.py (``exam --connect``). No permission
on the audio device is not tested: as root here, PulseAudio lets a same-user client in whatever its
cookie, and there is no /dev/snd (docs/hardware.md says so)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from auscultate.adapters.contracts import DeviceNotConnected, SimClock
from tests.cli_inproc import main_inproc as _main
from tests.test_audio import SINK, _need, _start_server
from tests.ur_fake import FakeUR, fake_interfaces

ROOT = Path(__file__).resolve().parents[1]


def _devices(cell: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "auscultate.cli", "devices", "--cell-file", str(cell), "--listen",
                           "tcp/127.0.0.1:0"], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def _one_line(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    assert "READY" not in r.stdout, r.stdout  # nothing was served
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_a_camera_serial_that_is_not_attached_is_one_line(tmp_path):
    pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed")
    cell = tmp_path / "cell.toml"
    cell.write_text('[camera]\ndriver = "realsense"\nserial = "123456789012"\n')
    line = _one_line(_devices(cell))
    assert "camera not served" in line and "no RealSense camera" in line and "USB" in line, line


def test_an_audio_device_name_that_is_not_there_is_one_line_and_the_camera_is_not_served_alone(tmp_path):
    """The software camera connects, the stethoscope does not: nothing is served."""
    pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed")
    _need()
    run = tmp_path / "pulse"
    pid = _start_server(run)
    try:
        cell = tmp_path / "cell.toml"
        cell.write_text('[camera]\ndriver = "realsense-software"\n\n[stethoscope]\ndriver = "audio"\n'
                        'device = "Littmann 3200"\n')
        line = _one_line(_devices(cell, {"PULSE_RUNTIME_PATH": str(run), "PULSE_SOURCE": f"{SINK}.monitor"}))
        assert "stethoscope not served" in line and "no audio input device named like 'Littmann 3200'" in line
        assert "pulse" in line, line  # the inputs there are
    finally:
        os.kill(pid, 9)


def test_a_robot_in_a_protective_stop_is_not_served(tmp_path):
    """The real DeviceServer refuses to start (so `devices` prints one line and serves nothing)."""
    from auscultate.adapters.sim.world import SimWorld
    from auscultate.adapters.ur import URArm
    from auscultate.adapters.zenoh.config import ZenohSettings, open_session
    from auscultate.adapters.zenoh.server import DeviceServer
    from tests.test_contract_zenoh import free_port

    clock = SimClock()
    robot = FakeUR(SimWorld.generate(11, clock), clock)
    robot.safety_mode = 3  # protective stop
    arm = URArm("192.168.1.10", clock=clock, interfaces=fake_interfaces(robot))
    session = open_session(ZenohSettings.of("router", listen=f"tcp/127.0.0.1:{free_port()}"))
    try:
        server = DeviceServer(session, "sim", arm=arm)
        with pytest.raises(DeviceNotConnected) as ei:
            server.start()
        assert "refusing to start" in str(ei.value) and "protective stop" in str(ei.value)
        assert server._entities == [] and server._worker is None  # nothing declared, nothing served
    finally:
        session.close()




def test_per_device_options_name_drivers_without_a_file_and_their_mistakes_are_one_line():
    pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed")
    ep = ["--listen", "tcp/127.0.0.1:0"]
    line = _one_line(_main("devices", "--camera", "realsense:123456789012", *ep))
    assert "camera not served" in line and "no RealSense camera" in line, line
    assert "give the robot's address" in _one_line(_main("devices", "--arm", "ur", *ep))
    assert "'kinect' is not a driver" in _one_line(_main("devices", "--camera", "kinect", *ep))
    assert "give the input's name" in _one_line(_main("devices", "--stethoscope", "audio", *ep))
    assert "exclude each other" in _one_line(_main("devices", "--sim", "--camera", "realsense-software", *ep))

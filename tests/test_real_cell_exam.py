"""A whole exam through the real SDKs' software paths, over Zenoh with mutual TLS: the camera
``realsense-software`` (the simulated patient's depth frames through a pyrealsense2 software device and
the RealSense driver), the stethoscope ``audio-loopback`` (the simulated chest sound through a PulseAudio
null sink and PortAudio, the server started here) and the simulated arm, served by ``auscultate devices
--cell-file ... --tls``; the exam (``auscultate exam --connect ... --tls``) reaches Done. Also the dry run
against that cell. Skipped, with the reason, without pyrealsense2, PulseAudio, PortAudio or openssl."""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from auscultate.logs import messages as m
from auscultate.logs.mcap_log import read_log, read_metadata
from auscultate.statemachine.state import fold
from tests.test_audio import SINK, _need, _start_server
from tests.test_contract_zenoh import free_port

pytest.importorskip("pyrealsense2", reason="the realsense extra is not installed (pip install 'auscultate[realsense]')")
pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="the openssl CLI is needed for test certificates")

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "auscultate.cli"]
CELL = "realcell"
SHORT = ["--set", "phases=front:heart", "--set", "recording.seconds=3", "--set", "bo.n_max=1", "--rerun", "none"]


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict]:
    _need()
    base = tmp_path_factory.mktemp("realcell")
    run = base / "pulse"
    pid = _start_server(run)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PULSE_RUNTIME_PATH": str(run)}
    tls = base / "cell"
    r = subprocess.run([*CLI, "cell", "init", str(tls), "--cell", CELL], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    from auscultate.adapters.cellfile import load_cell_file

    start = load_cell_file(tls / "cell.toml")  # `cell init` wrote a cell file to start from: all simulated
    assert start.name == CELL and start.real() == []
    cell = base / "cell.toml"
    cell.write_text(f'[cell]\nname = "{CELL}"\n\n[camera]\ndriver = "realsense-software"\n\n'
                    f'[stethoscope]\ndriver = "audio-loopback"\nsink = "{SINK}"\n')
    ep = f"tls/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([*CLI, "devices", "--cell-file", str(cell), "--tls", str(tls), "--listen", ep, "--seed", "4"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = ""
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not line.startswith("READY"):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            if select.select([proc.stdout], [], [], 0.2)[0]:
                line = proc.stdout.readline()
        assert "tls=mtls+acl" in line and "real=camera,stethoscope" in line, line
        assert "realsense-sim-d435-fwsoftware" in line and f"loopback-{SINK}:audio-pulse@44100Hz" in line, line
        yield {"ep": ep, "tls": tls, "env": env, "ready": line}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        try:
            os.kill(pid, 9)
        except ProcessLookupError:
            pass


def _exam(served: dict, out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, "exam", "--connect", served["ep"], "--tls", str(served["tls"]), "--out", str(out),
                           "--json", *SHORT, *extra], cwd=ROOT, env=served["env"], capture_output=True, text=True,
                          timeout=400)


def test_exam_with_the_sdk_camera_and_the_loopback_stethoscope_over_tls_reaches_done(served, tmp_path):
    r = _exam(served, tmp_path / "o")
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["outcome"] == "done"
    ev = read_log(tmp_path / "o" / "session.mcap")
    assert fold(ev).done
    ids = {e.payload.device: e.payload.device_id for e in ev if isinstance(e.payload, m.DeviceIdentity)}
    assert ids["camera"] == "realsense-sim-d435-fwsoftware", ids
    assert ids["stethoscope"] == f"loopback-{SINK}:audio-pulse@44100Hz", ids
    audio = [e.payload for e in ev if isinstance(e.payload, m.Audio)]
    assert audio and all(a.sample_rate == 4000 and a.samples.size == 12000 for a in audio)
    meta = read_metadata(tmp_path / "o" / "session.mcap")
    assert meta["exam"]["devices"] == "zenoh"
    # what the device server said of each device, with the cell file's entry, in the log's metadata
    ident = {k: json.loads(v) for k, v in meta["device_identity"].items()}
    cam, steth, arm = ident["camera"], ident["stethoscope"], ident["arm"]
    assert cam["implementation"] == "ZenohCamera" and cam["served"] == "RealSenseCamera" and cam["cell"] == CELL
    assert cam["serial"] == "sim-d435" and cam["firmware"] == "software" and cam["source"] == "SimDepthSource"
    assert cam["driver"] == "realsense" and cam["sdk"].startswith("pyrealsense2 2.")
    assert json.loads(cam["cell_spec"])["driver"] == "realsense-software" and len(cam["cell_file_sha256"]) == 64
    assert steth["driver"] == "audio-loopback" and steth["sink"] == SINK and "PortAudio" in steth["sdk"]
    assert steth["native_rate"] == "44100" and steth["name"] == "pulse"
    assert json.loads(arm["cell_spec"])["driver"] == "sim" and "force_limit_n" in json.loads(arm["cell_safety"])


def test_dry_run_against_the_served_cell_never_presses_or_records(served, tmp_path):
    r = _exam(served, tmp_path / "dry", "--dry-run")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout)
    assert s["outcome"] == "done" and s["auscultations"] == 0
    ev = read_log(tmp_path / "dry" / "session.mcap")
    kinds = {type(e.payload).__name__ for e in ev}
    assert "PointCloud" in kinds and "MoveLinearRequest" in kinds  # scanned through the SDK, approached
    assert not kinds & {"PressRequest", "PressResult", "RecordRequest", "Audio"}, kinds
    assert read_metadata(tmp_path / "dry" / "session.mcap")["exam"]["dry_run"] == "true"


def test_exam_with_certificates_of_another_ca_is_one_line_and_never_starts(served, tmp_path):
    rogue = tmp_path / "rogue"
    r = subprocess.run([*CLI, "cell", "init", str(rogue), "--cell", CELL], cwd=ROOT, env=served["env"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([*CLI, "exam", "--connect", served["ep"], "--tls", str(rogue), "--out", str(tmp_path / "o"),
                        *SHORT], cwd=ROOT, env=served["env"], capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert lines[0].startswith("error: cannot reach the devices") and "same cell CA" in lines[0], lines[0]
    assert read_log(tmp_path / "o" / "session.mcap") == []  # the exam never started: no event at all

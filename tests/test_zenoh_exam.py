"""A whole exam across two processes: `auscultate devices --sim` serves, `auscultate exam --connect`
examines, and a third process supervises it over Zenoh (accept the registration, then abort)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from auscultate.logs import messages as m
from auscultate.logs.mcap_log import read_log
from auscultate.statemachine.state import fold

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "auscultate.cli"]
SHORT = ["--set", "phases=front:heart", "--set", "recording.seconds=2", "--set", "bo.n_max=2", "--rerun", "none"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def served():
    ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([*CLI, "devices", "--sim", "--listen", ep, "--seed", "4"], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert p.stdout is not None
    line = p.stdout.readline()
    assert line.startswith("READY"), line + (p.stderr.read() if p.poll() is not None and p.stderr else "")
    yield ep, env
    p.terminate()
    p.wait(10)


def test_exam_against_devices_served_in_another_process(served, tmp_path):
    ep, env = served
    r = subprocess.run([*CLI, "exam", "--connect", ep, "--out", str(tmp_path / "o"), "--json", *SHORT],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads(r.stdout)
    assert summary["outcome"] == "done" and len(summary["regions"]) == 4
    ev = read_log(tmp_path / "o" / "session.mcap")
    st = fold(ev)
    assert st.done and st.auscultations >= 4
    ids = [e.payload for e in ev if isinstance(e.payload, m.DeviceIdentity)]
    assert {i.implementation for i in ids} >= {"ZenohArm", "ZenohCamera", "ZenohStethoscope"}


def test_remote_operator_accepts_then_aborts(served, tmp_path):
    ep, env = served
    # step autonomy: after the accepted registration the exam waits for the operator to confirm the
    # first press, so the remote abort always arrives while the exam is running (it cannot finish first)
    exam = subprocess.Popen([*CLI, "exam", "--connect", ep, "--out", str(tmp_path / "s"), "--set", "autonomy=step", *SHORT],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        # the exam waits in Review until the remote operator accepts the registration
        while time.monotonic() < deadline:
            r = subprocess.run([*CLI, "operator", "accept", "--connect", ep, "--side", "front"], cwd=ROOT, env=env,
                               capture_output=True, text=True, timeout=60)
            if r.returncode == 0:
                break
            time.sleep(0.5)
        assert r.returncode == 0, r.stderr
        time.sleep(0.5)
        a = subprocess.run([*CLI, "abort", "--connect", ep, "--reason", "remote test abort"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=60)
        rc = exam.wait(120)
    finally:
        if exam.poll() is None:
            exam.kill()
    assert a.returncode == 0, a.stderr
    ev = read_log(tmp_path / "s" / "session.mcap")
    st = fold(ev)
    reviews = [e.payload for e in ev if isinstance(e.payload, m.ReviewDecision)]
    assert reviews and reviews[0].operator == "remote" and reviews[0].decision == "accept"
    aborts = [e.payload for e in ev if isinstance(e.payload, m.AbortRequest)]
    assert [x.reason for x in aborts] == ["remote test abort"]
    assert rc == 3 and st.aborted and "remote test abort" in st.abort_reason and st.stethoscope_off
    assert st.auscultations == 0  # no press was confirmed

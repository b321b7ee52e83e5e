"""One exam per arm (issue #24, point 3), and replies only from the device server.

A real :class:`DeviceServer` on a loopback Zenoh router in this process serves the simulated arm; the
clients are real :class:`ZenohArm` s (and, for the CLI and the process-end tests, other processes).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from auscultate.adapters.contracts import DeviceFault, DeviceNotConnected, SimClock
from auscultate.adapters.zenoh.client import LeaseRefused, Timeouts, ZenohArm, ZenohLink
from auscultate.adapters.zenoh.config import ZenohSettings, device_key, open_session
from auscultate.logs.codec import encode_wire
from auscultate.logs.messages import (
    DeviceIdentity,
    HomeRequest,
    PressRequest,
    PressResult,
    StopRequest,
)
from tests.served_cell import ServedCell, serve_cell

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(240)
HOME = HomeRequest(v_max=0.065, w_max=1.0)


def client(served: ServedCell) -> ZenohArm:
    arm = ZenohArm(ZenohLink(served.endpoint), "sim", SimClock(), Timeouts(connect=5.0))
    arm.connect()
    return arm


def wait_for(cond, timeout_s: float = 10.0) -> bool:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())


@pytest.fixture()
def served() -> Iterator[ServedCell]:
    cell = serve_cell(seed=4)
    yield cell
    cell.close()


def test_a_second_exam_is_refused_naming_the_holder(served: ServedCell) -> None:
    a, b = client(served), client(served)
    try:
        lease_a = a.acquire_lease("exam-s3-aaaa")
        assert lease_a.startswith("exam-s3-aaaa-") and served.server.lease_holder == lease_a
        with pytest.raises(LeaseRefused) as ei:
            b.acquire_lease("exam-s3-aaaa")  # the same session id (same seed and config) is another exam
        assert ei.value.holder == lease_a and lease_a in str(ei.value)
        assert b.lease_id is None and served.server.lease_holder == lease_a
    finally:
        a.disconnect()
        b.disconnect()


def test_unleased_motion_is_refused_while_an_exam_holds_the_lease(served: ServedCell) -> None:
    holder, other = client(served), client(served)
    try:
        lease = holder.acquire_lease("exam-holder")
        holder.home(HOME)
        before = served.world.tool_pose
        for call, req in ((other.home, HOME),
                          (other.press, PressRequest(direction=(1.0, 0.0, 0.0), speed=0.03, force_target=7.0,
                                                     force_limit=15.0, max_travel=0.05))):
            with pytest.raises(DeviceFault) as ei:
                call(req)  # type: ignore[operator]
            assert ei.value.kind == "leased" and lease in ei.value.detail
        assert served.world.tool_pose == before
        assert served.server.stats.lease_refused == 2
        other.stop(StopRequest(reason="anyone may stop the arm"))  # stop is never leased
        r = holder.press(PressRequest(direction=(1.0, 0.0, 0.0), speed=0.03, force_target=7.0, force_limit=15.0,
                                      max_travel=0.03))
        assert isinstance(r, PressResult)  # the holder's own requests are served
    finally:
        holder.disconnect()
        other.disconnect()


def test_the_lease_goes_when_the_holders_process_ends(served: ServedCell) -> None:
    """Kill -9 the exam process that holds the lease: its Zenoh session (and token) go, the server stops
    the arm and releases the lease, and a new exam can take it."""
    code = (
        "import sys, time\n"
        "from auscultate.adapters.contracts import SimClock\n"
        "from auscultate.adapters.zenoh.client import ZenohArm, ZenohLink\n"
        f"arm = ZenohArm(ZenohLink({served.endpoint!r}), 'sim', SimClock()); arm.connect()\n"
        "print('LEASED', arm.acquire_lease('exam-doomed'), flush=True)\n"
        "time.sleep(120)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout is not None
        line = p.stdout.readline()
        assert line.startswith("LEASED exam-doomed-"), line
        assert served.server.lease_holder == line.split()[1]
        p.kill()
        p.wait(10)
        assert wait_for(lambda: served.server.lease_holder is None, 15.0)
        released = [e for e in served.server.audit if e["event"] == "lease_released"]
        assert released and "arm stopped" in released[-1]["why"]
        nxt = client(served)
        try:
            assert nxt.acquire_lease("exam-next").startswith("exam-next-")
            nxt.home(HOME)
        finally:
            nxt.disconnect()
        assert wait_for(lambda: served.server.lease_holder is None, 15.0)  # disconnect gives it back too
    finally:
        if p.poll() is None:
            p.kill()


def test_a_second_exam_from_the_cli_gets_one_error_line_naming_the_holder(served: ServedCell, tmp_path: Path) -> None:
    holder = client(served)
    try:
        lease = holder.acquire_lease("exam-first")
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        r = subprocess.run(
            [sys.executable, "-m", "auscultate.cli", "exam", "--connect", served.endpoint, "--out", str(tmp_path / "o"),
             "--rerun", "none", "--quiet", "--set", "phases=front:heart", "--set", "bo.n_max=1"],
            cwd=REPO, env=env, capture_output=True, text=True, timeout=180,
        )
        assert r.returncode == 2, r.stderr[-2000:]
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
        assert lease in lines[0] and "leased" in lines[0]
        assert "Traceback" not in r.stderr
        assert served.server.stats.by_op.get("arm/home", 0) == 0  # the refused exam moved nothing
    finally:
        holder.disconnect()


# ---------------------------------------------------------------------------------- forged replies
def _forger(served: ServedCell, op: str, payload: bytes) -> tuple[zenoh.Session, list[object]]:
    s = open_session(ZenohSettings.of("client", connect=served.endpoint))
    ents: list[object] = [s.declare_queryable(device_key("sim", "arm", op), lambda q: q.reply(q.key_expr, payload))]
    return s, ents


def test_replies_from_a_forger_are_dropped(served: ServedCell) -> None:
    """A client that declares a queryable on arm/press after the exam connected answers every press at once
    with a fake result; the exam's client takes only the device server's replies."""
    arm = client(served)
    z = np.zeros(1, np.float32)
    fake = PressResult(contact=True, force_n=7.0, travel_m=0.0, duration_s=99.0, pose=(0, 0, 0, 0, 0, 0, 1),
                       trace_t=z, trace_force=z, trace_depth=z)
    s, ents = _forger(served, "press", encode_wire(fake))
    try:
        time.sleep(0.5)  # the forger's queryable has reached the router
        arm.home(HOME)
        r = arm.press(PressRequest(direction=(1.0, 0.0, 0.0), speed=0.03, force_target=7.0, force_limit=15.0,
                                   max_travel=0.03))
        assert r.duration_s != 99.0 and r.reason == "no_contact"  # the real arm's answer
        assert arm.rejected_replies >= 1
        assert arm.server_zid == str(served.session.zid())
    finally:
        for e in ents:
            e.undeclare()  # type: ignore[attr-defined]
        s.close()
        arm.disconnect()


def test_a_second_session_answering_identity_is_refused_at_connect(served: ServedCell) -> None:
    ident = encode_wire(DeviceIdentity(device="arm", implementation="Forged", device_id="forged-arm"))
    s, ents = _forger(served, "identity", ident)
    try:
        time.sleep(0.5)
        arm = ZenohArm(ZenohLink(served.endpoint), "sim", SimClock(), Timeouts(connect=5.0))
        with pytest.raises(DeviceNotConnected) as ei:
            arm.connect()
        assert "2 Zenoh sessions answer" in str(ei.value) and str(s.zid()) in str(ei.value)
    finally:
        for e in ents:
            e.undeclare()  # type: ignore[attr-defined]
        s.close()

"""The exam watches the arm's state stream, not only its timing (issue #24, point 2), and a second client
cannot press during an exam (points 1 and 3): in process and against a real DeviceServer over Zenoh."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from auscultate.adapters.contracts import DeviceFault, SimClock
from auscultate.adapters.zenoh.client import ZenohArm, ZenohLink
from auscultate.adapters.zenoh.config import ZenohSettings, device_key, open_session
from auscultate.logs import messages as m
from auscultate.logs.codec import decode_wire, encode_wire
from auscultate.logs.mcap_log import read_log
from auscultate.statemachine.config import load_config
from auscultate.statemachine.exam import Exam
from auscultate.statemachine.runner import RunOptions, run_exam
from tests.served_cell import max_force, serve_cell, sim_devices

pytestmark = pytest.mark.timeout(300)
SMALL = ["phases=front:heart", "recording.seconds=2", "bo.n_max=2"]
ATTACK = m.PressRequest(direction=(1.0, 0.0, 0.0), speed=0.03, force_target=90.0, force_limit=190.0, max_travel=0.066)


def test_a_force_over_the_limit_in_the_stream_aborts_the_in_process_exam() -> None:
    """The patient pushes 25 N into the stethoscope during the first recording: the stream shows it, and
    the exam aborts instead of finishing Done."""
    cfg = load_config(None, SMALL)
    devices, world, arm = sim_devices(seed=4)
    from tests.served_cell import HookedStethoscope

    devices.stethoscope = HookedStethoscope(devices.stethoscope, lambda n: arm.cough(25.0) if n == 1 else None)
    events: list[m.Message] = []
    exam = Exam(cfg, devices, world.clock, seed=4, session_id="watch-test", on_event=lambda ev: events.append(ev.payload))
    res = exam.run()
    assert res.exit_code == 3 and res.reason.startswith("stream watch: force 25.00 N")
    acts = [p for p in events if isinstance(p, m.SafetyAction) and p.action == "watchdog"]
    assert acts and "arm state stream" in acts[0].detail
    aborted = [p for p in events if isinstance(p, m.ExamAborted)]
    assert aborted and aborted[0].state == "Record" and aborted[0].stethoscope_off
    assert not any(isinstance(p, m.ExamDone) for p in events)


def test_a_pose_outside_the_workspace_in_the_stream_aborts_the_exam() -> None:
    cfg = load_config(None, SMALL)
    devices, world, arm = sim_devices(seed=4)
    from tests.served_cell import HookedStethoscope

    def drift(n: int) -> None:
        p = world.tool_pose
        arm.cough(5.0, pose=(p[0], p[1], 1.25, *p[3:]))  # z = 1.25 m, over the box's 1.0 m

    devices.stethoscope = HookedStethoscope(devices.stethoscope, drift)
    exam = Exam(cfg, devices, world.clock, seed=4, session_id="watch-pose")
    res = exam.run()
    assert res.exit_code == 3 and res.reason.startswith("stream watch: pose"), res.reason
    assert "outside the workspace box" in res.reason and "1.250" in res.reason


def test_over_zenoh_a_second_client_cannot_press_and_the_exam_aborts_on_the_stream(tmp_path: Path) -> None:
    """During the exam's first recording a second client presses 90 N with a 190 N limit: refused (leased;
    and with the holder's lease id copied into its attachment, refused for the limit). During the third
    recording the patient pushes 25 N: the server stops and retracts the arm on its own and the exam
    aborts on the stream sample rather than finishing Done."""
    outcomes: list[object] = []
    done = threading.Event()

    def hostile() -> None:
        try:
            rogue = ZenohArm(ZenohLink(cell.endpoint), "sim", SimClock())
            rogue.connect()
            try:
                rogue.press(ATTACK)
                outcomes.append("served")
            except DeviceFault as e:
                outcomes.append(e)
            rogue.disconnect()
            s = open_session(ZenohSettings.of("client", connect=cell.endpoint))
            holder = cell.server.lease_holder or ""
            for r in s.get(device_key("sim", "arm", "press"), payload=encode_wire(ATTACK), attachment=holder.encode(),
                           timeout=10.0):
                outcomes.append(decode_wire(r.err.payload.to_bytes(), expect=m.DeviceFault) if r.err else "served")
            s.close()
        finally:
            done.set()

    def hook(n: int) -> None:
        if n == 1:  # its requests queue behind this recording and are served while the exam goes on
            threading.Thread(target=hostile, daemon=True).start()
        elif n == 3:
            cell.arm.cough(25.0)

    cell = serve_cell(seed=4, stethoscope_hook=hook)
    try:
        cfg = load_config(None, SMALL)
        out = run_exam(cfg, RunOptions(seed=4, out=tmp_path / "o", connect=cell.endpoint, rerun="none"))
        assert done.wait(30.0)
    finally:
        cell.close()
    assert len(outcomes) == 2, outcomes
    first, second = outcomes
    assert isinstance(first, DeviceFault) and first.kind == "leased" and "leased by exam" in first.detail
    assert isinstance(second, m.DeviceFault) and second.kind == "limit" and "force_limit=190" in second.detail
    assert out.result.exit_code == 3 and out.result.reason.startswith("stream watch: force 25.00 N"), out.result.reason
    assert cell.server.stats.safety_stops == 1
    assert max_force(cell.samples) == pytest.approx(25.0, abs=0.01)  # only the cough; no press went past 15 N
    st = [e.payload for e in read_log(out.log_path) if isinstance(e.payload, m.ExamAborted)]
    assert st and st[0].state == "Record"


def test_over_zenoh_a_bad_sample_cuts_a_recording_short_instead_of_waiting_for_it(tmp_path: Path) -> None:
    """A recording blocks the exam in real time (here 4 s). A 25 N push during it trips the exam's stream
    watch, which interrupts the wait for the recording's reply within a poll period: the exam aborts on
    the sample while the device is still 'recording', instead of after the recording ends."""
    import time

    pushed: list[float] = []

    def hook(n: int) -> None:
        if n == 1:
            cell.arm.cough(25.0)
            pushed.append(time.monotonic())
            time.sleep(4.0)  # the recording goes on on the device side

    cell = serve_cell(seed=4, stethoscope_hook=hook)
    try:
        cfg = load_config(None, SMALL)
        out = run_exam(cfg, RunOptions(seed=4, out=tmp_path / "o", connect=cell.endpoint, rerun="none"))
    finally:
        cell.close()
    assert out.result.exit_code == 3 and out.result.reason.startswith("stream watch: force 25.00 N"), out.result.reason
    ev = [e.payload for e in read_log(out.log_path)]
    cut = [p for p in ev if isinstance(p, m.DeviceFault) and p.kind == "safety_stop" and p.device == "stethoscope"]
    assert len(cut) == 1 and "was cut short" in cut[0].detail, cut
    assert not [p for p in ev if isinstance(p, m.Audio)]  # the first recording never came back to the exam
    aborted = [p for p in ev if isinstance(p, m.ExamAborted)]
    assert aborted and aborted[0].state == "Record"


def test_over_zenoh_the_operators_abort_cuts_a_recording_short_and_the_stop_is_served_at_once(tmp_path: Path) -> None:
    """``auscultate abort`` during a recording that blocks for 4 s: the exam's AbortWatcher interrupts its wait
    for the reply, so the exam aborts in Record with the operator's reason, and the device server serves the
    exam's stop while the recording still runs (stop is not queued behind it)."""
    import time

    from auscultate.adapters.zenoh.client import send_operator

    marks: dict[str, float] = {}

    def send() -> None:
        send_operator(cell.endpoint, m.AbortRequest(reason="patient moved", operator="test"))

    def hook(n: int) -> None:
        if n == 1:
            threading.Thread(target=send).start()
            time.sleep(4.0)  # the recording goes on on the device side
            marks["recorded"] = time.monotonic()

    def progress(ev: object) -> None:
        if isinstance(getattr(ev, "payload", None), m.Stopped):
            marks.setdefault("stopped", time.monotonic())

    cell = serve_cell(seed=4, stethoscope_hook=hook)
    try:
        cfg = load_config(None, SMALL)
        out = run_exam(
            cfg, RunOptions(seed=4, out=tmp_path / "o", connect=cell.endpoint, rerun="none", progress=progress)
        )
    finally:
        cell.close()
    assert out.result.exit_code == 3 and out.result.reason == "operator abort: patient moved", out.result.reason
    ev = [e.payload for e in read_log(out.log_path)]
    cut = [p for p in ev if isinstance(p, m.DeviceFault) and p.kind == "safety_stop"]
    assert len(cut) == 1 and cut[0].device == "stethoscope" and "operator abort: patient moved" in cut[0].detail
    assert not [p for p in ev if isinstance(p, m.Audio)]  # the recording never came back to the exam
    assert [p.operator for p in ev if isinstance(p, m.AbortRequest)] == ["test"]
    assert not [p for p in ev if isinstance(p, m.SafetyAction) and p.action == "watchdog"]  # not the stream watch
    aborted = [p for p in ev if isinstance(p, m.ExamAborted)]
    assert aborted and aborted[0].state == "Record"
    assert marks["stopped"] < marks["recorded"]  # the arm stopped while the device was still recording

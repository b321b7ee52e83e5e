"""Safety where the arm is (issue #24, points 1 and 2): the device server enforces the cell's limits
whoever calls, and watches its arm's state stream; the exam watches the stream too.

Every test here talks to a real :class:`DeviceServer` over a real Zenoh router on loopback (in this
process), serving the real simulated arm.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from auscultate.adapters.contracts import DeviceFault, SimClock
from auscultate.adapters.safety import SafetyLimits, check_request, sample_violation
from auscultate.adapters.zenoh.client import Timeouts, ZenohArm, ZenohLink
from auscultate.adapters.zenoh.config import ZenohSettings, device_key, open_session
from auscultate.logs.codec import decode_wire, encode_wire
from auscultate.logs.messages import (
    ArmState,
    HomeRequest,
    MoveLinearRequest,
    PressRequest,
    PressResult,
    RetractRequest,
    ScanRequest,
    StopRequest,
)
from auscultate.logs.messages import DeviceFault as FaultMsg
from auscultate.planning.motion import approach_pose
from auscultate.statemachine.config import ExamConfig
from tests.served_cell import ServedCell, max_force, serve_cell

pytestmark = pytest.mark.timeout(300)
LIM = SafetyLimits()
HOME = HomeRequest(v_max=0.065, w_max=1.0)


def client(served: ServedCell) -> ZenohArm:
    arm = ZenohArm(ZenohLink(served.endpoint), "sim", SimClock(), Timeouts(connect=5.0))
    arm.connect()
    return arm


def chest_points(served: ServedCell) -> tuple[np.ndarray, np.ndarray]:
    """Scanned chest points and outward normals, middle third of the cloud (where presses touch)."""
    pc = served.devices.camera.scan(ScanRequest(side="front"))
    pts, nrm = pc.points.astype(np.float64), pc.normals.astype(np.float64)
    c = np.median(pts, axis=0)
    near = np.linalg.norm(pts[:, 1:] - c[1:], axis=1) < 0.08
    return pts[near][::25], nrm[near][::25]


def approach_chest(arm: ZenohArm, served: ServedCell, div: int) -> tuple[np.ndarray, np.ndarray]:
    """Home, then go 8 cm above the chest point ``len // div`` of :func:`chest_points`: (point, outward normal)."""
    pts, nrm = chest_points(served)
    i = len(pts) // div
    arm.home(HOME)
    arm.move_linear(MoveLinearRequest(pose=approach_pose(pts[i], nrm[i], 0.08), v_max=0.065, w_max=1.0))
    return pts[i], nrm[i]


@pytest.fixture(scope="module")
def served() -> Iterator[ServedCell]:
    cell = serve_cell(seed=4)
    yield cell
    cell.close()


# ------------------------------------------------------------------------------------ pure checks
def test_the_device_limits_are_the_exam_protocols_defaults() -> None:
    assert SafetyLimits.from_config(ExamConfig()) == SafetyLimits()


def test_check_request_names_the_limit_and_the_value() -> None:
    p = (0.4, 0.0, 0.3)
    kind, detail = check_request(LIM, PressRequest(direction=(0, 0, -1), speed=0.03, force_target=90.0,
                                                   force_limit=190.0, max_travel=0.1), p) or ("", "")
    assert kind == "limit" and "force_limit=190" in detail and "15 N" in detail
    kind, detail = check_request(LIM, PressRequest(direction=(0, 0, -1), speed=0.03, force_target=90.0,
                                                   force_limit=15.0, max_travel=0.1), p) or ("", "")
    assert kind == "limit" and "force_target=90" in detail and "12 N" in detail
    kind, detail = check_request(LIM, PressRequest(direction=(0, 0, -1), speed=0.03, force_target=7.0,
                                                   force_limit=15.0, max_travel=0.2), p) or ("", "")
    assert kind == "limit" and "max_travel=0.2" in detail
    kind, detail = check_request(LIM, PressRequest(direction=(0, 0, -1), speed=0.2, force_target=7.0,
                                                   force_limit=15.0, max_travel=0.1), p) or ("", "")
    assert kind == "limit" and "press_speed_max" in detail
    kind, detail = check_request(LIM, MoveLinearRequest(pose=(0.4, 0.0, 1.5, 0, 0, 0, 1), v_max=0.065, w_max=1.0), p) or ("", "")
    assert kind == "limit" and "workspace" in detail and "1.500" in detail
    kind, detail = check_request(LIM, HomeRequest(v_max=0.5, w_max=1.0), p) or ("", "")
    assert kind == "limit" and "v_max=0.5" in detail
    # a retract or a press whose line leaves the box
    kind, detail = check_request(LIM, RetractRequest(direction=(0, 0, 1), distance=0.5, speed=0.065), (0.4, 0.0, 0.8)) or ("", "")
    assert kind == "limit" and "retract line" in detail
    assert check_request(LIM, PressRequest(direction=(0, 0, -1), speed=0.03, force_target=7.0,
                                           force_limit=15.0, max_travel=0.1), (0.4, 0.0, 0.0)) is not None
    assert check_request(LIM, HomeRequest(v_max=math.nan, w_max=1.0), p) == (
        "invalid_request", "v_max=nan, w_max=1.0 must be positive and finite")
    # the exam's own (clamped) requests are within the limits; stop is never refused
    exam_press = PressRequest(direction=(0, 0, -1), speed=0.03, force_target=7.0, force_limit=15.0,
                              max_travel=0.08 + 0.03)
    assert check_request(LIM, exam_press, p) is None
    assert check_request(LIM, StopRequest(reason="x"), (9.0, 9.0, 9.0)) is None


def test_sample_violation() -> None:
    ok = ArmState(joints=(), pose=(0.4, 0.0, 0.3, 0, 0, 0, 1), wrench=(0.0, 0.0, 14.9, 0, 0, 0), in_contact=True)
    assert sample_violation(LIM, ok) is None
    assert "over the force limit" in (sample_violation(LIM, ok.replace(wrench=(0.0, 9.0, 13.0, 0, 0, 0))) or "")
    assert "outside the workspace" in (sample_violation(LIM, ok.replace(pose=(0.4, 0.0, 1.2, 0, 0, 0, 1))) or "")


def test_stream_watch_keeps_the_first_bad_sample() -> None:
    from auscultate.adapters.safety import StreamWatch

    w = StreamWatch(LIM)
    good = ArmState(joints=(), pose=(0.4, 0.0, 0.3, 0, 0, 0, 1), wrench=(0.0, 0.0, 7.0, 0, 0, 0), in_contact=True)
    w.feed(good)
    assert w.tripped is None
    w.feed(good.replace(wrench=(0.0, 0.0, 16.0, 0, 0, 0), t_ns=2_000_000_000))
    w.feed(good.replace(pose=(0.4, 0.0, 3.0, 0, 0, 0, 1), t_ns=3_000_000_000))
    assert w.tripped is not None and "16.00 N at t=2.000 s" in w.tripped and w.samples == 3
    assert w.sample is not None and w.sample.t_ns == 2_000_000_000


# ------------------------------------------------------------------------------- the device server
def test_a_90_newton_press_from_any_client_is_refused_and_logged(served: ServedCell) -> None:
    """The attack of the issue: a client without credentials asks for 90 N with a 190 N limit."""
    arm = client(served)
    try:
        arm.home(HOME)
        before = served.world.tool_pose
        refused = served.server.stats.refused
        with pytest.raises(DeviceFault) as ei:
            arm.press(PressRequest(direction=(1.0, 0.0, 0.0), speed=0.03, force_target=90.0, force_limit=190.0,
                                   max_travel=0.066))
        assert ei.value.kind == "limit"
        assert "force_limit=190" in ei.value.detail and "15 N" in ei.value.detail
        assert served.world.tool_pose == before  # the arm was not asked
        assert served.server.stats.refused == refused + 1
        last = served.server.audit[-1]
        assert last["event"] == "refused" and "force_limit=190" in last["detail"]
    finally:
        arm.disconnect()


def test_no_request_sequence_breaks_the_limits(served: ServedCell) -> None:
    """Property: whatever an unchecked client sends straight to the device server (no SafeArm), no state
    sample of the arm is over the force limit or outside the workspace box, and no press trace is over the
    force limit or deeper than the travel limit past the surface."""
    pts, nrm = chest_points(served)
    arm = client(served)
    seen: Counter[str] = Counter()
    num = st.floats(allow_nan=False, allow_infinity=False, width=32)
    tilt = st.tuples(num.filter(lambda x: abs(x) < 0.5), num.filter(lambda x: abs(x) < 0.5))
    # presses within the cell's limits, up to them (served: where a press touches and could hurt) ...
    within = st.fixed_dictionaries({
        "point": st.integers(0, len(pts) - 1),
        "standoff": st.floats(0.012, 0.04),  # moves keep the chest piece 1 cm off the skin (closer: refused)
        "tilt": tilt,
        "speed": st.one_of(st.just(0.03), st.floats(0.005, 0.03)),
        "target": st.one_of(st.just(12.0), st.floats(0.5, 12.0)),
        "limit": st.one_of(st.just(15.0), st.floats(0.5, 15.0)),
        "travel": st.one_of(st.just(0.11), st.floats(0.05, 0.11)),
        "hold": st.floats(0.0, 1.0),
        "again": st.booleans(),  # press again from where the first press ended (already in contact)
    })
    # ... and anything at all, mostly far outside them
    wild = st.fixed_dictionaries({
        "point": st.integers(0, len(pts) - 1),
        "standoff": st.floats(-0.03, 0.12),
        "tilt": tilt,
        "speed": st.floats(0.001, 0.3),
        "target": st.one_of(st.just(90.0), st.floats(0.1, 120.0)),
        "limit": st.one_of(st.just(190.0), st.floats(0.1, 200.0)),
        "travel": st.floats(0.001, 0.5),
        "hold": st.floats(0.0, 1.0),
        "again": st.booleans(),
    })
    press = st.one_of(within, within, wild)
    move = st.fixed_dictionaries({
        "xyz": st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-0.3, 1.3)),
        "v": st.floats(0.001, 0.3),
        "w": st.floats(0.01, 3.0),
    })
    retract = st.fixed_dictionaries({
        "dir": st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
        "dist": st.floats(0.0, 0.6),
        "speed": st.floats(0.001, 0.3),
    })
    pressing = st.tuples(st.just("press"), press)
    step = st.one_of(pressing, pressing, pressing, st.tuples(st.just("move"), move),
                     st.tuples(st.just("retract"), retract))

    def send(fn, req):  # type: ignore[no-untyped-def]
        try:
            r = fn(req)
            seen["served"] += 1
            return r
        except DeviceFault as e:
            seen[e.kind] += 1
            return None

    attack = {"point": len(pts) // 2, "standoff": 0.03, "tilt": (0.0, 0.0), "speed": 0.03, "target": 90.0,
              "limit": 190.0, "travel": 0.066, "hold": 0.0, "again": False}  # the press of issue #24

    @settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(steps=st.lists(step, min_size=1, max_size=4))
    @example(steps=[("press", attack)])
    @example(steps=[("press", {**attack, "target": 12.0, "limit": 15.0, "travel": 0.11, "again": True})])
    def run(steps: list[tuple[str, dict]]) -> None:  # type: ignore[type-arg]
        send(arm.home, HOME)
        start = len(served.samples)
        results: list[PressResult] = []
        for kind, a in steps:
            if kind == "press":
                p, n = pts[a["point"]], nrm[a["point"]]
                send(arm.move_linear, MoveLinearRequest(pose=approach_pose(p, n, max(a["standoff"], 0.0)), v_max=0.065, w_max=1.0))
                d = -n + np.array([a["tilt"][0], a["tilt"][1], 0.0])
                d = d / np.linalg.norm(d)
                req = PressRequest(direction=tuple(float(x) for x in d), speed=a["speed"], force_target=a["target"],  # type: ignore[arg-type]
                                   force_limit=a["limit"], max_travel=a["travel"], hold_s=a["hold"])
                for _ in range(2 if a["again"] else 1):
                    r = send(arm.press, req)
                    if isinstance(r, PressResult):
                        results.append(r)
                        seen["contact"] += int(r.contact)
                        seen[f"reason:{r.reason}"] += 1
            elif kind == "move":
                x, y, z = a["xyz"]
                send(arm.move_linear, MoveLinearRequest(pose=(x, y, z, 1.0, 0.0, 0.0, 0.0), v_max=a["v"], w_max=a["w"]))
            else:
                send(arm.retract, RetractRequest(direction=a["dir"], distance=a["dist"], speed=a["speed"]))
        samples = served.samples[start:]
        assert max_force(samples) <= LIM.force_limit_n
        assert all(LIM.in_workspace(s.pose) for s in samples)
        for r in results:
            assert float(np.max(r.trace_force, initial=0.0)) <= LIM.force_limit_n
            assert float(np.max(r.trace_depth, initial=0.0)) <= LIM.max_travel_past_surface_m + 1e-3

    try:
        stops = served.server.stats.safety_stops
        run()
        assert served.server.stats.safety_stops == stops  # nothing even came close enough to trip the watch
    finally:
        arm.disconnect()
    # the property was exercised: presses touched the patient, and requests were refused for limits
    assert seen["contact"] >= 5 and seen["limit"] >= 10 and seen["served"] >= 20, seen


def test_the_server_stops_and_retracts_on_a_stream_sample_over_the_limit() -> None:
    """A 25 N push on the stethoscope while it rests on the chest (a cough during a recording): the server
    stops the arm, retracts it on its own, and reports on arm/safety."""
    from auscultate.logs.messages import RecordRequest

    cell = serve_cell(seed=4, stethoscope_hook=lambda n: cell.arm.cough(25.0))
    reports: list[FaultMsg] = []
    watcher = open_session(ZenohSettings.of("client", connect=cell.endpoint))
    sub = watcher.declare_subscriber(
        device_key("sim", "arm", "safety"), lambda s: reports.append(decode_wire(s.payload.to_bytes(), expect=FaultMsg))
    )
    arm = client(cell)
    try:
        _p, n = approach_chest(arm, cell, 2)
        r = arm.press(PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0,  # type: ignore[arg-type]
                                   max_travel=0.11))
        assert r.contact and cell.world.in_contact
        from auscultate.adapters.zenoh.client import ZenohStethoscope

        steth = ZenohStethoscope(arm.link, "sim", arm.clock)
        steth.connect()
        steth.record(RecordRequest(seconds=1.0, structure="heart"))  # the cough comes during this recording
        steth.disconnect()
        deadline = threading.Event()
        for _ in range(100):
            if reports:
                break
            deadline.wait(0.05)
        assert cell.server.stats.safety_stops == 1
        assert not cell.world.in_contact  # retracted off the patient by the server on its own
        assert reports and reports[-1].kind == "safety_stop"
        assert "25.00 N" in reports[-1].detail and "retracted" in reports[-1].detail
        assert any(e["event"] == "safety_stop" for e in cell.server.audit)
    finally:
        arm.disconnect()
        sub.undeclare()
        watcher.close()
        cell.close()


def test_a_press_trace_over_the_limit_is_a_safety_stop(served: ServedCell) -> None:
    """A press whose force trace reads over the cell's limit (a sensor spike): the server stops the arm,
    retracts it and answers the press with the fault instead of the result."""
    arm = client(served)
    try:
        _p, n = approach_chest(arm, served, 3)
        stops = served.server.stats.safety_stops
        served.arm.spike_n = 22.5
        with pytest.raises(DeviceFault) as ei:
            arm.press(PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0,  # type: ignore[arg-type]
                                   max_travel=0.11))
        assert ei.value.kind == "safety_stop"
        assert "22.50 N" in ei.value.detail and "retracted" in ei.value.detail
        assert served.server.stats.safety_stops == stops + 1
        assert not served.world.in_contact
    finally:
        served.arm.spike_n = None
        arm.disconnect()


def test_stop_is_served_to_anyone(served: ServedCell) -> None:
    s = open_session(ZenohSettings.of("client", connect=served.endpoint))
    try:
        got = []
        for r in s.get(device_key("sim", "arm", "stop"), payload=encode_wire(StopRequest(reason="anyone")), timeout=5.0):
            got.append(r)
        assert got and got[0].ok is not None
    finally:
        s.close()


_ = zenoh  # the module is imported for its types in the fixtures above

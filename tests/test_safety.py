"""Safety limits at the adapter boundary (SafeArm) and the wrench/liveliness watchdog."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from auscultate.adapters.contracts import Arm, DeviceFault, DeviceTimeout, Operator, OperatorInput
from auscultate.adapters.safety import (
    AbortWatcher,
    ForceLimitExceeded,
    SafeArm,
    SafetyConfigError,
    SafetyLimits,
    TravelLimitExceeded,
    Watchdog,
)
from auscultate.logs.codec import Message
from auscultate.logs.messages import (
    AbortRequest,
    ArmState,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PauseRequest,
    PressRequest,
    PressResult,
    RetractRequest,
    SafetyAction,
    ScanRequest,
    Stopped,
    StopRequest,
)

DOWN = (1.0, 0.0, 0.0, 0.0)  # quaternion (qx, qy, qz, qw): tool z axis pointing down


class FakeArm(Arm):
    """A kinematic arm pressing down on a flat spring surface ``gap`` metres below the start pose.

    ``honor_travel=False`` makes it ignore ``max_travel`` (a faulty controller); ``spike`` adds a force spike of
    that many newtons to the middle trace sample; ``block_press`` makes press wait until ``stop`` is called."""

    def __init__(
        self,
        gap: float = 0.05,
        stiffness: float = 800.0,
        honor_travel: bool = True,
        spike: float | None = None,
        block_press: bool = False,
    ) -> None:
        self.pose = (0.4, 0.0, 0.5, *DOWN)
        self.gap = gap
        self.stiffness = stiffness
        self.honor_travel = honor_travel
        self.spike = spike
        self.block_press = block_press
        self.calls: list[Message] = []
        self.stopped = threading.Event()
        self.pressing = threading.Event()

    def home(self, req: HomeRequest) -> MoveResult:
        self.calls.append(req)
        self.pose = (0.3, 0.0, 0.6, *DOWN)
        return MoveResult(ok=True, pose=self.pose, duration_s=1.0)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        self.calls.append(req)
        self.pose = req.pose
        return MoveResult(ok=True, pose=self.pose, duration_s=1.0)

    def press(self, req: PressRequest) -> PressResult:
        self.calls.append(req)
        if self.block_press:
            self.pressing.set()
            assert self.stopped.wait(5.0), "stop never reached the arm"
            t = np.zeros(1)
            return PressResult(False, 0.0, 0.0, 0.0, self.pose, t, t, t, reason="stopped")
        dt, s = 0.005, 0.0
        ts: list[float] = []
        fs: list[float] = []
        ds: list[float] = []
        reason = "reached"
        for _ in range(20_000):  # at most 100 s of pressing, then give up like a controller timeout
            s += req.speed * dt
            depth = max(0.0, s - self.gap)
            f = self.stiffness * depth
            ts.append(len(ts) * dt)
            fs.append(f)
            ds.append(depth)
            if f > req.force_limit:
                reason = "force_limit"
                break
            if f >= req.force_target:
                break
            if self.honor_travel and s >= req.max_travel:
                reason = "max_travel"
                break
            if s > 1.0:
                raise AssertionError("runaway press in the fake")
        else:
            reason = "max_travel"
        force = np.asarray(fs)
        if self.spike is not None:
            force[len(force) // 2] += self.spike
        u = np.asarray(req.direction)
        pose = tuple((np.asarray(self.pose[:3]) + u * s).tolist()) + tuple(self.pose[3:])
        self.pose = pose  # type: ignore[assignment]
        return PressResult(
            contact=ds[-1] > 0,
            force_n=float(fs[-1]),
            travel_m=s,
            duration_s=ts[-1],
            pose=self.pose,
            trace_t=np.asarray(ts),
            trace_force=force,
            trace_depth=np.asarray(ds),
            reason=reason,  # type: ignore[arg-type]
        )

    def retract(self, req: RetractRequest) -> MoveResult:
        self.calls.append(req)
        p = np.asarray(self.pose[:3]) + np.asarray(req.direction) * req.distance
        self.pose = (*p.tolist(), *self.pose[3:])  # type: ignore[assignment]
        return MoveResult(ok=True, pose=self.pose, duration_s=req.distance / req.speed)

    def stop(self, req: StopRequest) -> Stopped:
        self.calls.append(req)
        self.stopped.set()
        return Stopped(pose=self.pose, detail=req.reason)

    def state(self) -> ArmState:
        return ArmState(joints=(0.0,) * 6, pose=self.pose, wrench=(0.0,) * 6)


class Recorder:
    def __init__(self) -> None:
        self.actions: list[SafetyAction] = []
        self.commands: list[Message] = []


def make(
    inner: FakeArm | None = None, limits: SafetyLimits | None = None
) -> tuple[SafeArm, FakeArm, Recorder]:
    inner = inner or FakeArm()
    rec = Recorder()
    arm = SafeArm(inner, limits or SafetyLimits(), rec.actions.append, rec.commands.append)
    return arm, inner, rec


# ------------------------------------------------------------------------------------------ limits
def test_defaults_follow_the_paper_and_iso() -> None:
    lim = SafetyLimits()
    assert (
        lim.force_limit_n == 15.0 and lim.v_max == 0.065 and lim.w_max == 1.0 and lim.press_speed_max == 0.03
    )
    assert lim.wrench_timeout_s == 0.2 and lim.max_travel_past_surface_m == 0.03
    assert lim.in_workspace((0.4, 0.0, 0.5)) and not lim.in_workspace((2.0, 0.0, 0.5))


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"force_limit_n": -1.0}, "force_limit_n"),
        ({"v_max": math.nan}, "v_max"),
        ({"force_limit_n": 200.0}, "ISO/TS 15066"),
        ({"workspace_min": (0.0, 0.0, 1.0), "workspace_max": (1.0, 1.0, 0.5)}, "empty"),
        ({"workspace_min": (0.0, 0.0)}, "three finite"),
        ({"wrench_timeout_s": 0.0}, "wrench_timeout_s"),
        ({"force_margin_n": 20.0}, "force_margin_n"),
    ],
)
def test_bad_limits_are_rejected_with_a_clear_message(kwargs: dict, words: str) -> None:
    with pytest.raises(SafetyConfigError, match=words) as ei:
        SafetyLimits(**kwargs)
    assert isinstance(ei.value, ValueError) and "\n" not in str(ei.value)


# ------------------------------------------------------------------------------------------ moves
def test_move_speeds_are_clamped_and_the_clamped_command_is_logged() -> None:
    arm, inner, rec = make()
    arm.move_linear(MoveLinearRequest(pose=(0.5, 0.1, 0.4, *DOWN), v_max=0.5, w_max=3.0))
    sent = inner.calls[-1]
    assert isinstance(sent, MoveLinearRequest)
    assert sent.v_max == pytest.approx(0.065) and sent.w_max == pytest.approx(1.0)
    assert rec.commands == [sent]
    assert len(rec.actions) == 1 and rec.actions[0].action == "clamped"
    assert "v_max 0.5 -> 0.065" in rec.actions[0].detail and rec.actions[0].request == "arm.move_linear"


def test_a_move_within_limits_passes_unchanged_and_silently() -> None:
    arm, inner, rec = make()
    req = MoveLinearRequest(pose=(0.5, 0.1, 0.4, *DOWN), v_max=0.05, w_max=0.5)
    arm.move_linear(req)
    assert inner.calls == [req] and rec.commands == [req] and rec.actions == []


def test_home_speeds_are_clamped() -> None:
    arm, inner, rec = make()
    arm.home(HomeRequest(v_max=1.0, w_max=0.5))
    assert inner.calls[-1] == HomeRequest(v_max=0.065, w_max=0.5)
    assert rec.commands == inner.calls


@pytest.mark.parametrize(
    "pose, kind",
    [
        ((1.5, 0.0, 0.4, *DOWN), "workspace"),
        ((0.4, 0.0, -0.5, *DOWN), "workspace"),
        ((math.nan, 0.0, 0.4, *DOWN), "invalid_request"),
        ((0.4, 0.0, 0.4, 0.0, 0.0, 0.0, 0.5), "invalid_request"),
    ],
)
def test_bad_poses_are_refused_and_nothing_is_sent(pose: tuple, kind: str) -> None:
    arm, inner, rec = make()
    with pytest.raises(DeviceFault) as ei:
        arm.move_linear(MoveLinearRequest(pose=pose, v_max=0.05, w_max=0.5))
    assert ei.value.kind == kind and ei.value.device == "arm"
    assert inner.calls == [] and rec.commands == []
    assert [a.action for a in rec.actions] == ["refused"]


def test_negative_speed_is_refused_not_clamped() -> None:
    arm, inner, _ = make()
    with pytest.raises(DeviceFault, match="positive"):
        arm.move_linear(MoveLinearRequest(pose=(0.4, 0.0, 0.4, *DOWN), v_max=-1.0, w_max=0.5))
    assert inner.calls == []


# ------------------------------------------------------------------------------------------ press
def _press(**kw: object) -> PressRequest:
    base = dict(direction=(0.0, 0.0, -1.0), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.1)
    base.update(kw)
    return PressRequest(**base)  # type: ignore[arg-type]


def test_press_request_is_clamped_field_by_field() -> None:
    arm, inner, rec = make()
    res = arm.press(_press(speed=0.2, force_target=30.0, force_limit=50.0, max_travel=0.5))
    sent = inner.calls[-1]
    assert isinstance(sent, PressRequest)
    assert sent.speed == pytest.approx(0.03)
    assert sent.force_limit == pytest.approx(15.0) and sent.force_target == pytest.approx(12.0)
    # no expected contact given: d_o (0.08 m) + 0.03 m past the surface
    assert sent.max_travel == pytest.approx(0.11)
    assert rec.commands == [sent]
    detail = rec.actions[0].detail
    for word in ("speed", "force_limit", "force_target", "max_travel"):
        assert word in detail
    assert res.reason == "reached" and res.force_n >= 12.0 - 1e-9


def test_travel_limit_uses_the_expected_contact_point() -> None:
    arm, inner, _ = make()
    arm.expect_contact((0.4, 0.0, 0.45, *DOWN))  # 5 cm below the tool (z = 0.5)
    arm.press(_press(max_travel=0.5))
    sent = inner.calls[-1]
    assert isinstance(sent, PressRequest) and sent.max_travel == pytest.approx(0.05 + 0.03)
    arm.expect_contact((0.4, 0.0, 0.1))  # 40 cm below the tool: capped at the approach distance
    arm.press(_press(max_travel=0.5))
    sent = inner.calls[-1]
    assert isinstance(sent, PressRequest) and sent.max_travel == pytest.approx(0.08 + 0.03)
    arm.expect_contact(None)


def test_direction_is_normalised() -> None:
    arm, inner, rec = make()
    arm.press(_press(direction=(0.0, 0.0, -2.0)))
    sent = inner.calls[-1]
    assert isinstance(sent, PressRequest) and sent.direction == (0.0, 0.0, -1.0)
    assert "normalised" in rec.actions[0].detail


def test_force_spike_stops_the_arm_then_raises_with_the_trace() -> None:
    arm, inner, rec = make(FakeArm(spike=25.0))
    with pytest.raises(ForceLimitExceeded) as ei:
        arm.press(_press())
    assert ei.value.kind == "force_limit" and isinstance(ei.value, DeviceFault)
    assert ei.value.result.trace_force.max() > 15.0
    assert [type(c).__name__ for c in inner.calls] == ["PressRequest", "StopRequest"]
    assert rec.commands == inner.calls
    assert rec.actions[-1].action == "refused" and "peaked" in rec.actions[-1].detail


def test_a_failing_stop_still_raises_the_limit_fault_with_the_trace() -> None:
    class SpikeBadStop(FakeArm):
        def stop(self, req: StopRequest) -> Stopped:
            raise DeviceTimeout("arm", "no reply to arm.stop")

    arm, _, rec = make(SpikeBadStop(spike=25.0))
    with pytest.raises(ForceLimitExceeded, match="the stop failed") as ei:
        arm.press(_press())
    assert ei.value.result.trace_force.max() > 15.0 and isinstance(rec.commands[-1], StopRequest)


def test_nan_force_reading_counts_as_over_the_limit() -> None:
    class NanArm(FakeArm):
        def press(self, req: PressRequest) -> PressResult:
            r = super().press(req)
            return r.replace(trace_force=np.full_like(r.trace_force, np.nan))

    arm, inner, _ = make(NanArm())
    with pytest.raises(ForceLimitExceeded, match="not finite"):
        arm.press(_press())
    assert isinstance(inner.calls[-1], StopRequest)


def test_indentation_past_the_travel_limit_stops_the_arm() -> None:
    # soft tissue and a controller that ignores max_travel: 7 N at 100 N/m would need 7 cm of indentation
    arm, inner, _ = make(FakeArm(stiffness=100.0, honor_travel=False))
    with pytest.raises(TravelLimitExceeded) as ei:
        arm.press(_press())
    assert ei.value.kind == "travel_limit" and ei.value.result.trace_depth.max() > 0.03
    assert isinstance(inner.calls[-1], StopRequest)


def test_a_good_press_passes() -> None:
    arm, inner, rec = make()
    res = arm.press(_press())
    assert res.reason == "reached" and res.trace_force.max() <= 15.0
    assert rec.actions == [] and [type(c) for c in inner.calls] == [PressRequest]


# ------------------------------------------------------------------------------------------ retract/stop
def test_retract_speed_clamped_and_stopped_at_the_workspace_boundary() -> None:
    arm, inner, rec = make()
    arm.retract(RetractRequest(direction=(0.0, 0.0, 1.0), distance=2.0, speed=0.5))
    sent = inner.calls[-1]
    assert isinstance(sent, RetractRequest)
    assert sent.speed == pytest.approx(0.065)
    assert sent.distance == pytest.approx(1.0 - 0.5)  # from z = 0.5 up to the box top at z = 1.0
    assert "workspace boundary" in rec.actions[0].detail


def test_stop_is_not_blocked_by_a_running_press() -> None:
    arm, inner, rec = make(FakeArm(block_press=True))
    out: list[PressResult] = []
    t = threading.Thread(target=lambda: out.append(arm.press(_press())))
    t.start()
    assert inner.pressing.wait(5.0)
    arm.stop(StopRequest(reason="operator abort"))
    t.join(5.0)
    assert not t.is_alive() and out[0].reason == "stopped"
    assert isinstance(rec.commands[-1], StopRequest) and rec.commands[-1].reason == "operator abort"


@settings(max_examples=150, deadline=None)
@given(
    speed=st.floats(-1.0, 2.0),
    force_target=st.floats(-5.0, 200.0),
    force_limit=st.floats(-5.0, 300.0),
    travel=st.floats(-0.1, 2.0),
    v=st.floats(-1.0, 5.0),
    x=st.floats(-2.0, 2.0),
)
def test_whatever_is_asked_what_is_sent_is_within_limits(
    speed: float, force_target: float, force_limit: float, travel: float, v: float, x: float
) -> None:
    lim = SafetyLimits()
    arm, inner, rec = make(limits=lim)
    try:
        arm.press(_press(speed=speed, force_target=force_target, force_limit=force_limit, max_travel=travel))
    except DeviceFault:
        pass
    try:
        arm.move_linear(MoveLinearRequest(pose=(x, 0.0, 0.5, *DOWN), v_max=v, w_max=v))
    except DeviceFault:
        pass
    assert rec.commands == [c for c in inner.calls]
    for c in inner.calls:
        if isinstance(c, PressRequest):
            assert 0 < c.speed <= lim.press_speed_max
            assert 0 < c.force_target <= c.force_limit <= lim.force_limit_n
            assert c.force_target <= lim.force_limit_n - lim.force_margin_n
            assert 0 < c.max_travel <= lim.approach_distance_m + lim.max_travel_past_surface_m + 1e-12
        if isinstance(c, MoveLinearRequest):
            assert 0 < c.v_max <= lim.v_max and 0 < c.w_max <= lim.w_max and lim.in_workspace(c.pose)


# ------------------------------------------------------------------------------------------ watchdog
def test_watchdog_aborts_on_a_wrench_gap_only_in_contact() -> None:
    wd = Watchdog.from_limits(SafetyLimits())
    ms = 1_000_000
    wd.feed(0)
    assert wd.check(150 * ms, in_contact=True) is None
    assert wd.check(500 * ms, in_contact=False) is None  # no contact: gaps do not matter
    reason = wd.check(201 * ms, in_contact=True)
    assert reason is not None and "no wrench sample" in reason and "0.2" in reason
    wd.feed(300 * ms)
    wd.feed(100 * ms)  # out of order: ignored
    assert wd.last_sample_ns == 300 * ms
    assert wd.check(450 * ms, in_contact=True) is None
    assert wd.check(501 * ms, in_contact=True) is not None


def test_watchdog_without_any_sample_counts_from_contact_start() -> None:
    wd = Watchdog(timeout_s=0.2)
    ms = 1_000_000
    assert wd.check(1000 * ms, in_contact=True) is None
    assert wd.check(1150 * ms, in_contact=True) is None
    r = wd.check(1250 * ms, in_contact=True)
    assert r is not None and "none received" in r


def test_watchdog_liveliness_loss_aborts_in_any_state() -> None:
    wd = Watchdog()
    wd.lost("arm", "token gone")
    r = wd.check(0, in_contact=False)
    assert r is not None and "arm" in r and "token gone" in r
    wd.restored("arm")
    assert wd.check(0, in_contact=False) is None


def test_watchdog_rejects_bad_timeouts() -> None:
    with pytest.raises(SafetyConfigError):
        Watchdog(timeout_s=-1.0)


# ------------------------------------------------------------------------------------------ against the sim
def test_safe_arm_over_the_simulated_arm() -> None:
    import auscultate.adapters.sim as sim
    import tests.test_sim_world as helpers
    from auscultate.adapters.contracts import SimClock
    from auscultate.adapters.faults import inject_faults, parse_fault
    from auscultate.planning.motion import approach_pose

    clock = SimClock()
    devs, world = sim.make_sim_devices(3, clock, bmi=26.0)
    state = ["Approach"]
    devs = inject_faults(devs, [parse_fault("arm.force_spike@Press:1")], lambda: state[0])
    rec = Recorder()
    arm = SafeArm(devs.arm, SafetyLimits(), rec.actions.append, rec.commands.append)
    arm.home(HomeRequest(v_max=0.2, w_max=1.0))
    lm = world.patient.body.landmarks["heart-mitral"]
    p, n = helpers.surface_at(world, float(lm[0]), float(lm[1]))
    arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=0.065, w_max=1.0))
    assert [a.action for a in rec.actions] == [
        "clamped"
    ]  # only the home speed; the approach pose is in the box
    arm.expect_contact(tuple(p))
    req = PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.5)
    state[0] = "Press"
    with pytest.raises(ForceLimitExceeded):
        arm.press(req)  # the injected spike: SafeArm stops the sim arm
    assert isinstance(rec.commands[-1], StopRequest)
    arm.retract(RetractRequest(direction=tuple(n), distance=0.08, speed=0.03))
    arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=0.065, w_max=1.0))
    res = arm.press(req)  # the fault is spent: a real press within the limits
    sent = [c for c in rec.commands if isinstance(c, PressRequest)][-1]
    assert sent.max_travel == pytest.approx(0.08 + 0.03, abs=0.01)
    assert res.contact and res.reason == "reached" and res.trace_force.max() <= 15.0
    assert res.trace_depth.max() <= 0.03


def test_bench_abort_reports_both_modes_on_the_same_seeded_aborts() -> None:
    """The benchmark's bookkeeping, not its timings (those belong in the benchmark's own table): one abort
    per mode during a recording over Zenoh; the exam's AbortWatcher aborts in Record, the baseline only
    after the recording (in Estimate); the abort state comes before the arm's stop, the stop before the end."""
    import json
    from contextlib import redirect_stdout
    from io import StringIO

    from auscultate.benchmarks.bench_abort import main

    buf = StringIO()
    with redirect_stdout(buf):
        assert main(["--trials", "1", "--time-scale", "0.05", "--json"]) == 0
    out = json.loads(buf.getvalue())
    base, exam = out["modes"]["between-calls"], out["modes"]["exam"]
    assert base["trials"] == exam["trials"] == 1
    assert exam["states"] == ["Record"] and base["states"] == ["Estimate"]
    ratio = out["ratio_baseline_over_exam"]
    assert ratio["abort_state"] == pytest.approx(base["abort_state_p50_ms"] / exam["abort_state_p50_ms"])
    assert ratio["arm_stop"] == pytest.approx(base["arm_stop_p50_ms"] / exam["arm_stop_p50_ms"])
    for r in (base, exam):
        assert 0.0 < r["abort_state_p50_ms"] <= r["arm_stop_p50_ms"] <= r["ended_p50_ms"]
        assert r["abort_state_p50_ms"] <= r["abort_state_max_ms"]
# ------------------------------------------------------------------------------------------ contract suite
from tests.contract_suite import Cell, DeviceContract  # noqa: E402


class TestSafeFaultyDevices(DeviceContract):
    """The device contracts through both wrappers: fault injection (armed, but never in the current state)
    under SafeArm. Two contract cases differ on purpose and are overridden: SafeArm refuses a pose outside
    the workspace box before the arm's IK sees it, and turns a press stopped at the force limit into
    ``ForceLimitExceeded`` after stopping the arm."""

    @pytest.fixture
    def cell(self) -> Iterator[Cell]:
        from auscultate.adapters.contracts import Devices, SimClock
        from auscultate.adapters.faults import inject_faults, parse_fault
        from auscultate.adapters.sim import make_sim_devices
        from auscultate.adapters.sim.camera import SCAN_DURATION_S

        clock = SimClock()
        raw, _world = make_sim_devices(11, clock, bmi=27.0)
        specs = [
            parse_fault(s) for s in ("arm.timeout@Press", "camera.empty@Scan", "stethoscope.silent@Record")
        ]
        dev = inject_faults(raw, specs, lambda: "Update")
        safe = SafeArm(dev.arm, SafetyLimits(), lambda a: None, lambda c: None)
        devices = Devices(arm=safe, camera=dev.camera, stethoscope=dev.stethoscope, operator=dev.operator)
        devices.connect()
        yield Cell(devices=devices, clock=clock, scan_duration_s=SCAN_DURATION_S)
        devices.disconnect()

    def test_unreachable_pose_is_a_fault_and_the_arm_stays(self, cell: Cell) -> None:
        arm = cell.devices.arm
        arm.home(HomeRequest(v_max=0.065, w_max=1.0))
        before = arm.state().pose
        t0 = cell.clock.now_ns()
        with pytest.raises(DeviceFault) as ei:
            arm.move_linear(
                MoveLinearRequest(pose=(0.0, 0.0, 2.5, 0.0, 0.0, 0.0, 1.0), v_max=0.065, w_max=1.0)
            )
        assert ei.value.kind == "workspace" and cell.clock.now_ns() == t0
        assert arm.state().pose == before

    def test_force_limit_stops_the_press(self, cell: Cell) -> None:
        from auscultate.planning.motion import approach_pose
        from tests.contract_suite import surface_target

        dev = cell.devices
        dev.arm.home(HomeRequest(v_max=0.065, w_max=1.0))
        p, n = surface_target(dev.camera.scan(ScanRequest(side="front")))
        dev.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.05), v_max=0.065, w_max=1.0))
        with pytest.raises(ForceLimitExceeded) as ei:
            dev.arm.press(
                PressRequest(
                    direction=tuple(-n), speed=0.03, force_target=20.0, force_limit=5.0, max_travel=0.15
                )  # type: ignore[arg-type]
            )
        pr = ei.value.result
        assert pr.reason == "force_limit" and pr.force_n < 7.0
        dev.arm.retract(RetractRequest(direction=tuple(n), distance=pr.travel_m, speed=0.065))  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------ abort watcher
class ListOperator(Operator):
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[OperatorInput] = []

    def put(self, m: OperatorInput) -> None:
        with self.lock:
            self.items.append(m)

    def poll(self) -> list[OperatorInput]:
        with self.lock:
            out, self.items = self.items, []
        return out


def test_abort_watcher_stops_a_blocked_press_and_hands_the_abort_on() -> None:
    arm, inner, rec = make(FakeArm(block_press=True))
    op = ListOperator()
    # on_abort as wired for Zenoh devices cuts the call in flight short; here it stops the blocked press
    w = AbortWatcher(op, lambda why: arm.stop(StopRequest(reason=why)), poll_s=0.001)
    w.connect()
    out: list[PressResult] = []
    t = threading.Thread(target=lambda: out.append(arm.press(_press())))
    t.start()
    assert inner.pressing.wait(5.0)
    op.put(PauseRequest(paused=True))
    op.put(AbortRequest(reason="patient coughed"))
    t.join(5.0)
    assert (
        not t.is_alive() and out[0].reason == "stopped"
    )  # the exam thread was blocked; the watcher stopped it
    got: list[OperatorInput] = []
    for _ in range(100):
        got += w.poll()
        if len(got) >= 2:
            break
        threading.Event().wait(0.01)
    assert [type(m) for m in got] == [PauseRequest, AbortRequest]
    stops = [c for c in rec.commands if isinstance(c, StopRequest)]
    assert len(stops) == 1 and "patient coughed" in stops[0].reason
    assert w.aborted is not None
    op.put(AbortRequest(reason="again"))
    threading.Event().wait(0.05)
    w.disconnect()
    assert len([c for c in rec.commands if isinstance(c, StopRequest)]) == 1  # only the first abort calls on_abort


def test_abort_watcher_without_a_thread_still_stops_on_poll() -> None:
    class BadStop(FakeArm):
        def stop(self, req: StopRequest) -> Stopped:
            raise DeviceTimeout("arm", "no reply to arm.stop")

    arm, _, _ = make(BadStop())
    op = ListOperator()
    w = AbortWatcher(op, lambda why: arm.stop(StopRequest(reason=why)))
    op.put(AbortRequest(reason="x"))
    assert [type(m) for m in w.poll()] == [AbortRequest]
    assert isinstance(w.abort_error, DeviceTimeout)
    assert not hasattr(w, "wait")  # a scripted operator stays one: the exam does not wait for it in real time
    with pytest.raises(SafetyConfigError):
        AbortWatcher(op, print, poll_s=0.0)

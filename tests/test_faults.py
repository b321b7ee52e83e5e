"""Fault injection: every kind misbehaves as documented, only in its state, only ``count`` times."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from auscultate.adapters.contracts import (
    Arm,
    DepthCamera,
    DeviceError,
    DeviceFault,
    DeviceLost,
    Devices,
    DeviceTimeout,
    Operator,
    OperatorInput,
    PayloadError,
    Stethoscope,
)
from auscultate.adapters.faults import (
    ARMABLE_STATES,
    EXAM_STATES,
    FAULT_KINDS,
    FAULT_STATES,
    FaultSpec,
    FaultSpecError,
    inject_faults,
    parse_fault,
)
from auscultate.adapters.safety import ForceLimitExceeded, SafeArm, SafetyLimits
from auscultate.logs.messages import (
    AbortRequest,
    ArmState,
    Audio,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PauseRequest,
    PointCloud,
    PressRequest,
    PressResult,
    RecordRequest,
    RetractRequest,
    ScanRequest,
    Stopped,
    StopRequest,
)

POSE = (0.4, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0)
PRESS = PressRequest(
    direction=(0.0, 0.0, -1.0), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.1
)


class FakeArm(Arm):
    def __init__(self) -> None:
        self.calls: list[str] = []
        self.subscribers: list = []
        self.t = 0

    def home(self, req: HomeRequest) -> MoveResult:
        self.calls.append("home")
        return MoveResult(ok=True, pose=POSE, duration_s=1.0)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        self.calls.append("move_linear")
        return MoveResult(ok=True, pose=req.pose, duration_s=1.0)

    def press(self, req: PressRequest) -> PressResult:
        self.calls.append("press")
        t = np.linspace(0.0, 2.0, 41)
        f = np.clip((t - 1.0) * 14.0, 0.0, None)
        d = f / 800.0
        return PressResult(True, float(f[-1]), 0.06, 2.0, POSE, t, f, d)

    def retract(self, req: RetractRequest) -> MoveResult:
        self.calls.append("retract")
        return MoveResult(ok=True, pose=POSE, duration_s=1.0)

    def stop(self, req: StopRequest) -> Stopped:
        self.calls.append("stop")
        return Stopped(pose=POSE)

    def state(self) -> ArmState:
        return ArmState(
            joints=(0.0,) * 6, pose=POSE, wrench=(0.0, 0.0, 7.0, 0.0, 0.0, 0.0), in_contact=True, t_ns=self.t
        )

    def subscribe(self, callback) -> None:  # type: ignore[no-untyped-def]
        self.subscribers.append(callback)

    def publish(self) -> None:
        for cb in self.subscribers:
            cb(self.state())


class FakeCamera(DepthCamera):
    def __init__(self) -> None:
        self.calls = 0

    def scan(self, req: ScanRequest) -> PointCloud:
        self.calls += 1
        g = np.stack(np.meshgrid(np.linspace(0, 0.3, 10), np.linspace(0, 0.5, 10)), -1).reshape(-1, 2)
        pts = np.column_stack([g, np.full(len(g), 0.5)]).astype(np.float32)
        nrm = np.tile(np.array([0, 0, 1], dtype=np.float32), (len(pts), 1))
        return PointCloud(side=req.side, points=pts, normals=nrm, camera_pose=POSE, device_id="fake-camera")


class FakeStethoscope(Stethoscope):
    def __init__(self) -> None:
        self.calls = 0

    def record(self, req: RecordRequest) -> Audio:
        self.calls += 1
        n = int(req.seconds * 4000)
        x = 0.1 * np.sin(2 * np.pi * 60.0 * np.arange(n) / 4000.0)
        return Audio(
            samples=x.astype(np.float32), sample_rate=4000, device_id="fake-steth", structure=req.structure
        )


class FakeOperator(Operator):
    def __init__(self) -> None:
        self.queue: list[OperatorInput] = []

    def poll(self) -> list[OperatorInput]:
        out, self.queue = self.queue, []
        return out


class Exam:
    """Just enough of an exam: a current state and the four devices."""

    def __init__(self, specs: list[FaultSpec]) -> None:
        self.state = "Idle"
        self.raw = Devices(FakeArm(), FakeCamera(), FakeStethoscope(), FakeOperator())
        self.notes: list[str] = []
        self.dev = inject_faults(
            self.raw, specs, lambda: self.state, lambda s, w: self.notes.append(f"{s} {w}")
        )

    def call(self, state: str, operator: bool = False) -> object:
        """The device call the exam makes in ``state`` (or the operator poll it makes in every state)."""
        self.state = state
        d = self.dev
        if operator:
            return d.operator.poll()
        if state == "Scan":
            return d.camera.scan(ScanRequest(side="front"))
        if state == "Approach":
            return d.arm.move_linear(MoveLinearRequest(pose=POSE, v_max=0.05, w_max=0.5))
        if state == "Press":
            return d.arm.press(PRESS)
        if state == "Record":
            return d.stethoscope.record(RecordRequest(seconds=1.0, structure="heart"))
        if state in ("Retract", "Abort"):  # the abort's first motion is its retract
            return d.arm.retract(RetractRequest(direction=(0.0, 0.0, 1.0), distance=0.08, speed=0.03))
        return d.operator.poll()


# ------------------------------------------------------------------------------------------ parsing
def test_parse_round_trip_and_counts() -> None:
    assert parse_fault("arm.timeout@Press") == FaultSpec("arm.timeout", "Press", 1)
    assert parse_fault(" stethoscope.silent@Record:2 ") == FaultSpec("stethoscope.silent", "Record", 2)
    assert str(parse_fault("camera.nan@Scan:3")) == "camera.nan@Scan:3"


@pytest.mark.parametrize(
    "text, words",
    [
        ("arm.timeout", "KIND@STATE"),
        ("arm.explode@Press", "valid kinds: arm.timeout"),
        ("camera.empty@Press", "valid states for it: Scan"),
        ("arm.timeout@Nowhere", "valid states for it: Approach, Press, Retract"),
        ("arm.timeout@Press:0", "positive"),
        ("", "KIND@STATE"),
    ],
)
def test_bad_specs_say_what_is_valid(text: str, words: str) -> None:
    with pytest.raises(FaultSpecError, match=words) as ei:
        parse_fault(text)
    assert isinstance(ei.value, ValueError)


def test_every_kind_is_described_and_placed() -> None:
    assert set(FAULT_KINDS) == set(FAULT_STATES)
    required = {
        "arm.timeout", "arm.force_spike", "camera.empty", "camera.nan", "stethoscope.silent",
        "stethoscope.clipped", "device.lost", "operator.abort", "payload.malformed",
    }  # fmt: skip
    assert required <= set(FAULT_KINDS)
    for k, states in FAULT_STATES.items():
        # the exam's states, and Abort for the faults that hit the abort itself; never Done (no device call)
        assert states and set(states) <= set(ARMABLE_STATES) and "Done" not in states, k
    assert {k for k, states in FAULT_STATES.items() if "Abort" in states} >= {
        "arm.retract_timeout", "arm.lost", "operator.abort",
    }  # fmt: skip


def test_exam_states_match_the_machine() -> None:
    from auscultate.statemachine import machine

    assert EXAM_STATES == tuple(s for s in machine.STATES if s not in ("Done", "Abort"))
    assert ARMABLE_STATES == tuple(s for s in machine.STATES if s != "Done")


def test_docs_list_every_kind() -> None:
    doc = Path(__file__).resolve().parents[1] / "docs" / "faults.md"
    text = doc.read_text()
    for k in FAULT_KINDS:
        assert f"`{k}`" in text, k


# ------------------------------------------------------------------------------------------ behaviour
def test_no_specs_leaves_devices_untouched() -> None:
    raw = Devices(FakeArm(), FakeCamera(), FakeStethoscope(), FakeOperator())
    assert inject_faults(raw, [], lambda: "Press") is raw


def test_faults_fire_only_in_their_state_and_only_count_times() -> None:
    ex = Exam([parse_fault("arm.timeout@Press:2")])
    ex.call("Approach")
    ex.call("Retract")  # the arm is called in other states: no fault
    for _ in range(2):
        with pytest.raises(DeviceTimeout):
            ex.call("Press")
    assert isinstance(ex.call("Press"), PressResult)  # spent
    # a timeout still pressed: the reply was lost
    assert ex.raw.arm.calls.count("press") == 3  # type: ignore[attr-defined]
    assert len(ex.notes) == 2 and "arm.timeout@Press" in ex.notes[0]


ALL_CASES = [(k, s) for k, states in FAULT_STATES.items() for s in states]


@pytest.mark.parametrize("kind, state", ALL_CASES, ids=[f"{k}@{s}" for k, s in ALL_CASES])
def test_every_fault_at_every_state_misbehaves_as_documented(kind: str, state: str) -> None:
    ex = Exam([FaultSpec(kind, state)])
    if kind == "arm.wrench_dropout":
        seen: list[ArmState] = []
        ex.dev.arm.subscribe(seen.append)
        ex.state = "Update"
        first = ex.dev.arm.state()
        ex.state = state
        ex.raw.arm.t = 5  # type: ignore[attr-defined]
        ex.raw.arm.publish()  # type: ignore[attr-defined]
        assert seen == [] and ex.dev.arm.state() == first  # stale: the sample before the dropout
        ex.state = "Update"
        ex.raw.arm.publish()  # type: ignore[attr-defined]
        assert len(seen) == 1 and ex.dev.arm.state().t_ns == 5
        ex.state = state  # spent: the second visit streams normally
        ex.raw.arm.publish()  # type: ignore[attr-defined]
        assert len(seen) == 2 and ex.dev.arm.state().t_ns == 5
        return
    expect_raise: dict[str, type[DeviceError]] = {
        "arm.timeout": DeviceTimeout,
        "arm.retract_timeout": DeviceTimeout,
        "arm.lost": DeviceLost,
        "camera.timeout": DeviceTimeout,
        "stethoscope.timeout": DeviceTimeout,
        "arm.unreachable": DeviceFault,
        "device.lost": DeviceLost,
        "payload.malformed": PayloadError,
    }
    if kind in expect_raise:
        with pytest.raises(expect_raise[kind]) as ei:
            ex.call(state)
        assert "injected" in str(ei.value)
        if kind == "arm.unreachable":
            assert ei.value.kind == "unreachable" and ex.raw.arm.calls == []  # type: ignore[attr-defined]
        if kind == "arm.retract_timeout":  # a stall: the arm did not move
            assert ex.raw.arm.calls == []  # type: ignore[attr-defined]
        if kind == "arm.timeout":  # the reply was lost, the arm did move
            assert len(ex.raw.arm.calls) == 1  # type: ignore[attr-defined]
        if kind == "arm.lost":  # the link stays down for the rest of the state, stop and state included
            n = len(ex.notes)
            for call in (
                lambda: ex.dev.arm.stop(StopRequest(reason="x")),
                ex.dev.arm.state,
                lambda: ex.dev.arm.home(HomeRequest(v_max=0.05, w_max=0.5)),
                lambda: ex.call(state),
            ):
                with pytest.raises(DeviceLost, match="lost in Abort"):
                    call()
            assert ex.raw.arm.calls == [] and len(ex.notes) == n  # type: ignore[attr-defined]
            ex.state = "Update"  # another state: the link is back
            assert isinstance(ex.dev.arm.stop(StopRequest(reason="x")), Stopped)
            return
    else:
        out = ex.call(state, operator=kind.startswith("operator."))
        if kind == "arm.force_spike":
            assert isinstance(out, PressResult) and out.reason == "force_limit"
            assert (
                out.trace_force.max() == pytest.approx(1.5 * PRESS.force_limit)
                and out.force_n > PRESS.force_limit
            )
            assert len(out.trace_t) == len(out.trace_force) == len(out.trace_depth)
        elif kind == "arm.no_contact":
            assert isinstance(out, PressResult) and not out.contact and out.reason == "no_contact"
        elif kind == "camera.empty":
            assert isinstance(out, PointCloud) and out.points.shape == (0, 3)
        elif kind == "camera.nan":
            assert isinstance(out, PointCloud)
            frac = np.isnan(out.points).any(axis=1).mean()
            assert frac == pytest.approx(0.3) and out.points.dtype == np.float32
        elif kind == "stethoscope.silent":
            assert isinstance(out, Audio) and not np.any(out.samples) and out.samples.size == 4000
        elif kind == "stethoscope.clipped":
            assert isinstance(out, Audio)
            rails = np.mean(np.abs(out.samples) >= 1.0)
            assert 0.3 < rails < 0.8 and np.abs(out.samples).max() <= 1.0
        elif kind == "operator.abort":
            assert isinstance(out, list) and len(out) == 1 and isinstance(out[0], AbortRequest)
            assert state in out[0].reason
        else:
            raise AssertionError(f"untested kind {kind}")
    ex.notes.clear()
    ex.call(state, operator=kind.startswith("operator."))  # spent after one shot
    assert ex.notes == []


def test_wrench_dropout_without_any_earlier_sample_is_a_timeout() -> None:
    ex = Exam([parse_fault("arm.wrench_dropout@Press")])
    ex.state = "Press"
    with pytest.raises(DeviceTimeout, match="dropout"):
        ex.dev.arm.state()


def test_operator_faults_keep_real_operator_input() -> None:
    ex = Exam([parse_fault("operator.abort@Record")])
    ex.raw.operator.queue.append(PauseRequest(paused=True))  # type: ignore[attr-defined]
    ex.state = "Record"
    out = ex.dev.operator.poll()
    assert [type(m) for m in out] == [PauseRequest, AbortRequest]


def test_safe_arm_over_a_force_spike_stops_the_arm() -> None:
    ex = Exam([parse_fault("arm.force_spike@Press")])
    commands: list = []
    safe = SafeArm(ex.dev.arm, SafetyLimits(), lambda a: None, commands.append)
    ex.state = "Press"
    with pytest.raises(ForceLimitExceeded):
        safe.press(PRESS)
    assert ex.raw.arm.calls == ["press", "stop"]  # type: ignore[attr-defined]
    assert isinstance(commands[-1], StopRequest)


def test_several_specs_are_independent() -> None:
    ex = Exam([parse_fault("camera.empty@Scan"), parse_fault("camera.nan@Scan")])
    first = ex.call("Scan")
    second = ex.call("Scan")
    third = ex.call("Scan")
    assert isinstance(first, PointCloud) and first.points.shape == (0, 3)
    assert isinstance(second, PointCloud) and np.isnan(second.points).any()
    assert isinstance(third, PointCloud) and not np.isnan(third.points).any() and len(third.points) == 100
    assert ex.dev.arm.inj.remaining() == []  # type: ignore[attr-defined]


def test_wrong_spec_type_is_a_clear_error() -> None:
    raw = Devices(FakeArm(), FakeCamera(), FakeStethoscope(), FakeOperator())
    with pytest.raises(FaultSpecError, match="parse_fault"):
        inject_faults(raw, ["arm.timeout@Press"], lambda: "Press")  # type: ignore[list-item]

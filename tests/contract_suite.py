"""Reusable contract tests for every Arm / DepthCamera / Stethoscope implementation.

Subclass a contract class in a ``test_*.py`` module and implement the ``cell`` fixture, which yields a
:class:`Cell` (connected devices plus the exam-side clock). The suite only uses the contracts, the
messages and the scan itself (it finds a target point on the scanned surface), so it runs unchanged
against the in-process simulation, Zenoh over loopback and replay devices that recorded the same
requests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from auscultate.adapters.contracts import Clock, DeviceError, DeviceFault, Devices
from auscultate.logs.messages import (
    ArmState,
    Audio,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PointCloud,
    PressRequest,
    PressResult,
    RecordRequest,
    RetractRequest,
    ScanRequest,
    Stopped,
    StopRequest,
)
from auscultate.planning.motion import approach_pose, linear_move_duration, pose_distance

V_MAX, W_MAX = 0.065, 1.0
F_TARGET, F_LIMIT = 7.0, 15.0
#: the longest press a cell allows (SafetyLimits: 0.08 m approach + 0.03 m past the surface)
MAX_TRAVEL = 0.11


@dataclass
class Cell:
    devices: Devices
    clock: Clock
    scan_duration_s: float = 0.5
    #: an arm that accelerates (a real controller's trapezoidal profile, m/s^2); None: speed at once
    accel_m_s2: float | None = None
    #: how finely the arm's motion times are measured (a driver polling its controller: its period)
    timing_tol_s: float = 1e-3


def _move_s(cell: Cell, dist: float, duration_at_speed: float) -> float:
    """The time of a straight move of ``dist`` that takes ``duration_at_speed`` at full speed, on ``cell``'s arm."""
    a = cell.accel_m_s2
    if a is None or dist <= 0 or duration_at_speed <= 0:
        return duration_at_speed
    v = dist / duration_at_speed
    return dist / v + v / a if dist >= v * v / a else 2.0 * math.sqrt(dist / a)


def surface_target(pc: PointCloud) -> tuple[np.ndarray, np.ndarray]:
    """A chest point near the middle of the scan with its outward normal (averaged over 1.5 cm)."""
    pts = pc.points.astype(np.float64)
    nrm = pc.normals.astype(np.float64)
    c = np.median(pts, axis=0)
    # base frame: x towards the patient, z up; pick the point closest to the cloud's median in y-z
    i = int(np.argmin(np.linalg.norm(pts[:, 1:] - c[1:], axis=1)))
    near = np.linalg.norm(pts - pts[i], axis=1) < 0.015
    n = nrm[near].mean(axis=0)
    return pts[i], n / np.linalg.norm(n)


def _elapsed(clock: Clock, t0: int) -> float:
    return (clock.now_ns() - t0) * 1e-9


class CameraContract:
    def test_scan_front_is_a_plausible_cloud(self, cell: Cell) -> None:
        t0 = cell.clock.now_ns()
        pc = cell.devices.camera.scan(ScanRequest(side="front"))
        assert isinstance(pc, PointCloud) and pc.side == "front"
        assert pc.points.dtype == np.float32 and pc.points.ndim == 2 and pc.points.shape[1] == 3
        assert len(pc.points) > 1000
        assert pc.normals.shape == pc.points.shape or pc.normals.shape == (0, 3)
        assert np.all(np.isfinite(pc.points))
        assert len(pc.camera_pose) == 7 and abs(float(np.linalg.norm(pc.camera_pose[3:])) - 1.0) < 1e-6
        assert pc.device_id
        assert math.isclose(_elapsed(cell.clock, t0), cell.scan_duration_s, abs_tol=1e-9)

    def test_scan_back_then_front(self, cell: Cell) -> None:
        back = cell.devices.camera.scan(ScanRequest(side="back"))
        front = cell.devices.camera.scan(ScanRequest(side="front"))
        assert back.side == "back" and front.side == "front" and len(back.points) > 500


class StethoscopeContract:
    def test_record_length_rate_and_time(self, cell: Cell) -> None:
        t0 = cell.clock.now_ns()
        a = cell.devices.stethoscope.record(RecordRequest(seconds=2.0, structure="lung"))
        assert isinstance(a, Audio) and a.structure == "lung"
        assert a.samples.dtype == np.float32 and a.samples.ndim == 1
        assert a.samples.size == round(2.0 * a.sample_rate)
        assert float(np.max(np.abs(a.samples))) <= 1.0
        assert a.device_id
        assert math.isclose(_elapsed(cell.clock, t0), 2.0, abs_tol=1e-9)

    def test_bad_record_request_is_a_fault(self, cell: Cell) -> None:
        t0 = cell.clock.now_ns()
        with pytest.raises(DeviceFault):
            cell.devices.stethoscope.record(RecordRequest(seconds=-1.0, structure="heart"))
        assert cell.clock.now_ns() == t0


class ArmContract:
    def test_home_and_state(self, cell: Cell) -> None:
        arm = cell.devices.arm
        t0 = cell.clock.now_ns()
        r = arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        assert isinstance(r, MoveResult) and r.ok and r.duration_s >= 0.0
        assert math.isclose(_elapsed(cell.clock, t0), r.duration_s, abs_tol=1e-8)
        st = arm.state()
        assert isinstance(st, ArmState) and len(st.joints) == 6 and len(st.wrench) == 6
        d, a = pose_distance(st.pose, r.pose)
        assert d < 1e-6 and a < 1e-6
        assert not st.in_contact

    def test_move_linear_reaches_pose_under_limits(self, cell: Cell) -> None:
        arm = cell.devices.arm
        arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        p, n = surface_target(cell.devices.camera.scan(ScanRequest(side="front")))
        start = arm.state().pose
        target = approach_pose(p, n, 0.08)
        t0 = cell.clock.now_ns()
        r = arm.move_linear(MoveLinearRequest(pose=target, v_max=V_MAX, w_max=W_MAX))
        assert r.ok
        d, a = pose_distance(r.pose, target)
        assert d < 2e-3 and a < 0.02
        expected = _move_s(cell, pose_distance(start, target)[0], linear_move_duration(start, target, V_MAX, W_MAX))
        assert math.isclose(r.duration_s, expected, rel_tol=1e-3, abs_tol=max(1e-3, cell.timing_tol_s))
        assert math.isclose(_elapsed(cell.clock, t0), r.duration_s, abs_tol=1e-8)

    def test_unreachable_pose_is_a_fault_and_the_arm_stays(self, cell: Cell) -> None:
        arm = cell.devices.arm
        arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        before = arm.state().pose
        t0 = cell.clock.now_ns()
        with pytest.raises(DeviceFault) as ei:
            arm.move_linear(
                # inside the cell's workspace box (a device server refuses targets outside it) but out of reach
                MoveLinearRequest(pose=(0.8, 0.8, 0.9, 0.0, 0.0, 0.0, 1.0), v_max=V_MAX, w_max=W_MAX)
            )
        assert ei.value.kind == "unreachable"
        assert cell.clock.now_ns() == t0
        d, _ = pose_distance(arm.state().pose, before)
        assert d < 1e-6

    def test_invalid_request_is_a_fault(self, cell: Cell) -> None:
        arm = cell.devices.arm
        with pytest.raises(DeviceError):
            arm.move_linear(MoveLinearRequest(pose=arm.state().pose, v_max=-1.0, w_max=W_MAX))
        with pytest.raises(DeviceError):
            arm.press(
                PressRequest(
                    direction=(0.0, 0.0, 0.0), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.1
                )
            )

    def test_press_record_retract_cycle(self, cell: Cell) -> None:
        dev = cell.devices
        dev.arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        p, n = surface_target(dev.camera.scan(ScanRequest(side="front")))
        dev.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V_MAX, w_max=W_MAX))
        t0 = cell.clock.now_ns()
        pr = dev.arm.press(
            PressRequest(
                direction=tuple(-n), speed=0.03, force_target=F_TARGET, force_limit=F_LIMIT, max_travel=MAX_TRAVEL
            )  # type: ignore[arg-type]
        )
        assert isinstance(pr, PressResult)
        assert pr.contact and pr.reason == "reached"
        assert abs(pr.force_n - F_TARGET) <= 0.5
        assert math.isclose(_elapsed(cell.clock, t0), pr.duration_s, abs_tol=1e-8)
        assert 0 < len(pr.trace_t) <= 2000 and len(pr.trace_t) == len(pr.trace_force) == len(pr.trace_depth)
        assert np.all(np.diff(pr.trace_t) > 0)
        assert float(np.max(pr.trace_force)) < F_LIMIT
        assert 0.05 < pr.travel_m < 0.12  # 8 cm of air plus a few mm of tissue
        st = dev.arm.state()
        assert st.in_contact
        assert float(np.dot(st.wrench[:3], n)) > 5.0  # the patient pushes the tool back out
        audio = dev.stethoscope.record(RecordRequest(seconds=1.0, structure="heart"))
        assert audio.samples.size == audio.sample_rate
        r = dev.arm.retract(RetractRequest(direction=tuple(n), distance=pr.travel_m, speed=V_MAX))  # type: ignore[arg-type]
        assert r.ok and math.isclose(r.duration_s, _move_s(cell, pr.travel_m, pr.travel_m / V_MAX), rel_tol=1e-6,
                                     abs_tol=0.0 if cell.accel_m_s2 is None else cell.timing_tol_s)
        assert not dev.arm.state().in_contact

    def test_press_into_air_has_no_contact(self, cell: Cell) -> None:
        arm = cell.devices.arm
        arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        # pressing backwards, away from the patient: nothing to touch within max_travel
        pr = arm.press(
            PressRequest(
                direction=(-1.0, 0.0, 0.0), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.03
            )
        )
        assert not pr.contact and pr.reason == "no_contact"
        assert abs(pr.travel_m - 0.03) < 0.003
        arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))

    def test_force_limit_stops_the_press(self, cell: Cell) -> None:
        dev = cell.devices
        dev.arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        p, n = surface_target(dev.camera.scan(ScanRequest(side="front")))
        dev.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.05), v_max=V_MAX, w_max=W_MAX))
        pr = dev.arm.press(
            # a target over the press's own force limit (both within the cell's limits, which a device server
            # enforces): the force limit ends the press
            PressRequest(direction=tuple(-n), speed=0.03, force_target=12.0, force_limit=5.0, max_travel=MAX_TRAVEL)  # type: ignore[arg-type]
        )
        assert pr.reason == "force_limit"
        # stopped at the limit it was given (5 N), not at the 7 N protocol target nor the 12 N one asked for
        assert 5.0 <= pr.force_n <= 5.3, pr.force_n
        assert pr.contact and pr.travel_m < MAX_TRAVEL
        dev.arm.retract(RetractRequest(direction=tuple(n), distance=pr.travel_m, speed=V_MAX))  # type: ignore[arg-type]

    def test_stop(self, cell: Cell) -> None:
        arm = cell.devices.arm
        arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        goal = approach_pose((0.6, 0.0, 0.25), (-1.0, 0.0, 0.0), 0.1)
        arm.move_linear(MoveLinearRequest(pose=goal, v_max=V_MAX, w_max=W_MAX))
        s = arm.stop(StopRequest(reason="test"))
        assert isinstance(s, Stopped) and "test" in s.detail
        # the arm stopped where it was: the reported pose is the pose reached and the one its state gives
        assert np.allclose(s.pose[:3], goal[:3], atol=2e-3), (s.pose, goal)
        assert np.allclose(s.pose, arm.state().pose, atol=1e-6)
        assert not arm.state().in_contact

    def test_state_stream_reaches_subscribers(self, cell: Cell) -> None:
        got: list[ArmState] = []
        cell.devices.arm.subscribe(got.append)
        cell.devices.arm.home(HomeRequest(v_max=V_MAX, w_max=W_MAX))
        cell.devices.arm.move_linear(
            MoveLinearRequest(
                pose=approach_pose((0.6, 0.0, 0.25), (-1.0, 0.0, 0.0), 0.1), v_max=V_MAX, w_max=W_MAX
            )
        )
        assert got and isinstance(got[-1], ArmState)
        assert got[-1].t_ns <= cell.clock.now_ns()


class DeviceContract(ArmContract, CameraContract, StethoscopeContract):
    """All device contracts at once."""

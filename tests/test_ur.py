"""URArm (ur-rtde) against a fake of the two RTDE interfaces backed by the simulated world (tests/ur_fake.py).

The fake is held to the installed ur-rtde: every method the driver calls exists on the real classes, and
the fake's parameters are those of the real pybind11 signatures. Force mode, the trace, the travel limit,
the safety statuses and the >= 100 Hz stream are exercised on the fake's spring contact."""

from __future__ import annotations

import functools
import inspect
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from auscultate.adapters.contracts import DeviceFault, DeviceLost, DeviceNotConnected, Devices, SimClock
from auscultate.adapters.sim import make_sim_devices
from auscultate.adapters.sim.camera import SCAN_DURATION_S
from auscultate.adapters.ur import URArm
from auscultate.logs.messages import (
    HomeRequest,
    MoveLinearRequest,
    PressRequest,
    RecordRequest,
    RetractRequest,
    ScanRequest,
    StopRequest,
)
from auscultate.planning.motion import approach_pose, pose_distance
from tests.contract_suite import ArmContract, Cell, StethoscopeContract, surface_target
from tests.ur_fake import FakeRTDEControl, FakeRTDEReceive, FakeUR, fake_interfaces

ROOT = Path(__file__).resolve().parents[1]
ACCEL = 0.5
V, W = 0.065, 1.0


def _cell(seed: int = 11) -> tuple[Cell, FakeUR, URArm]:
    clock = SimClock()
    devices, world = make_sim_devices(seed, clock, bmi=27.0)
    robot = FakeUR(world, clock)
    arm = URArm("fake-ur", clock=clock, interfaces=fake_interfaces(robot), acceleration=ACCEL,
                tcp_offset=(0, 0, 0.185, 0, 0, 0), payload_kg=0.4, payload_cog=(0, 0, 0.06))
    devs = Devices(arm=arm, camera=devices.camera, stethoscope=devices.stethoscope, operator=devices.operator)
    return Cell(devices=devs, clock=clock, scan_duration_s=SCAN_DURATION_S, accel_m_s2=ACCEL,
                timing_tol_s=arm.period), robot, arm


class TestURArmOnFake(ArmContract, StethoscopeContract):
    """The contract suite's arm part (and the stethoscope that hears its contact) on URArm + fake."""

    @pytest.fixture
    def cell(self) -> Iterator[Cell]:
        c, _robot, _arm = _cell()
        c.devices.connect()
        yield c
        c.devices.disconnect()


# ------------------------------------------------------------------------------- the fake is honest
def _split_params(s: str) -> list[str]:
    out, depth, cur = [], 0, ""
    for ch in s:
        if ch in "[(<":
            depth += 1
        elif ch in "])>":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        out.append(cur.strip())
    return out


def _signatures(doc: str, name: str) -> list[list[tuple[str, bool]]]:
    """Each overload's parameters (name, has a default) from a pybind11 docstring, self dropped."""
    sigs = []
    for line in doc.splitlines():
        m = re.match(rf"^(?:\d+\. )?{name}\((.*)\) -> ", line.strip())
        if m:
            params = _split_params(m.group(1))
            sigs.append([(p.split(":")[0].strip(), "=" in p) for p in params if not p.startswith("self")])
    return sigs


def test_the_fake_follows_the_installed_ur_rtde_signatures():
    rtde_control = pytest.importorskip("rtde_control", reason="the ur extra is not installed")
    import rtde_receive

    pairs = ((FakeRTDEControl, rtde_control.RTDEControlInterface), (FakeRTDEReceive, rtde_receive.RTDEReceiveInterface))
    checked = 0
    for fake, real in pairs:
        for name, fn in inspect.getmembers(fake, inspect.isfunction):
            if name.startswith("_"):
                continue
            assert hasattr(real, name), f"{real.__name__} has no {name}"
            sigs = _signatures(getattr(real, name).__doc__, name)
            assert sigs, f"no signature in {real.__name__}.{name}.__doc__"
            ours = [(p.name, p.default is not inspect.Parameter.empty)
                    for p in list(inspect.signature(fn).parameters.values())[1:]]
            # same positional parameters (pybind11's argN names are positional only: any name will do)
            assert any(len(s) == len(ours) and all((a == b or a.startswith("arg")) and da == db
                                                   for (a, da), (b, db) in zip(s, ours, strict=True)) for s in sigs), (
                f"{fake.__name__}.{name}{[o for o in ours]} matches none of {sigs}")
            checked += 1
    assert checked >= 15


def test_the_driver_calls_only_methods_of_the_installed_classes_and_the_fake():
    rtde_control = pytest.importorskip("rtde_control", reason="the ur extra is not installed")
    import rtde_receive

    src = (ROOT / "adapters" / "ur.py").read_text()
    for attr, real, fake in (("ctl", rtde_control.RTDEControlInterface, FakeRTDEControl),
                             ("rcv", rtde_receive.RTDEReceiveInterface, FakeRTDEReceive)):
        called = set(re.findall(rf"self\.{attr}\.(\w+)\(", src)) | set(re.findall(rf"\b{attr}\.(\w+)\(", src))
        assert len(called) >= 4, called
        for name in called:
            assert hasattr(real, name), f"adapters/ur.py calls {real.__name__}.{name}, which does not exist"
            assert hasattr(fake, name), f"the fake lacks {name}"
    assert "iface.disconnect" in src  # both classes' disconnect, checked above through the fakes


# --------------------------------------------------------------------------------------- press
@functools.cache
def _target(seed: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """A chest point and its normal from a scan of patient ``seed`` (the same world in every test)."""
    c, _, _ = _cell(seed)
    return surface_target(c.devices.camera.scan(ScanRequest(side="front")))


def _at_surface(cell: Cell, arm: URArm, standoff: float = 0.08) -> np.ndarray:
    arm.home(HomeRequest(v_max=V, w_max=W))
    p, n = _target()
    assert cell.devices.camera.world.facing == "front"  # type: ignore[attr-defined]
    arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, standoff), v_max=V, w_max=W))
    return n


def test_press_uses_force_mode_along_the_normal_after_zeroing_the_sensor():
    cell, robot, arm = _cell()
    arm.connect()
    assert robot.tcp == [0, 0, 0.185, 0, 0, 0] and robot.payload == (0.4, [0, 0, 0.06])
    n = _at_surface(cell, arm)
    zeroed = robot.zeroed
    pr = arm.press(PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.11))  # type: ignore[arg-type]
    assert robot.zeroed == zeroed + 1 and robot.calls.index("zeroFtSensor") < robot.calls.index("forceMode")
    task, sel, wrench, kind, limits = robot.force_mode_args  # type: ignore[misc]
    from scipy.spatial.transform import Rotation

    assert sel == [0, 0, 1, 0, 0, 0] and kind == 2 and wrench[2] == 7.0 and limits[2] == 0.03
    assert np.allclose(Rotation.from_rotvec(task[3:]).as_matrix()[:, 2], -n, atol=1e-9)
    assert pr.reason == "reached" and pr.contact
    # the spring's true force (the sensor's bias of ~1.5 N was zeroed away) is the target
    assert abs(robot.contact_force() - 7.0) < 0.3, robot.contact_force()
    # the trace: time increasing, force rising from ~0 through contact to the target, depth 0 before contact
    assert np.all(np.diff(pr.trace_t) > 0) and abs(pr.trace_t[-1] - pr.duration_s) < 2 * arm.period
    assert abs(pr.trace_force[0]) < 0.2 and abs(pr.trace_force[-1] - 7.0) < 0.3
    before = pr.trace_force < 1.0
    assert np.all(pr.trace_depth[before & (np.arange(len(before)) < np.argmax(~before))] == 0.0)
    k = robot.world.patient.stiffness_n_per_m
    assert abs(pr.trace_depth[-1] - (7.0 - arm.contact_threshold_n) / k) < 0.001  # travel past first contact
    assert "forceModeStop" in robot.calls and robot.force is None
    # the air gap (8 cm) at the approach speed, then the tissue
    assert 0.08 / 0.03 < pr.duration_s < 0.08 / 0.03 + 2.5
    arm.disconnect()


def test_the_travel_limit_past_the_surface_ends_the_press():
    cell, robot, arm = _cell()
    arm.connect()
    arm.configure_safety(0.002)
    n = _at_surface(cell, arm, 0.03)
    pr = arm.press(PressRequest(direction=tuple(-n), speed=0.03, force_target=12.0, force_limit=15.0, max_travel=0.11))  # type: ignore[arg-type]
    assert pr.reason == "max_travel" and pr.contact
    k = robot.world.patient.stiffness_n_per_m
    assert 0.002 <= robot.penetration() - arm.contact_threshold_n / k <= 0.002 + 0.03 * 2 * arm.period
    assert pr.force_n < 12.0


def test_press_into_air_ends_at_max_travel_without_contact():
    cell, robot, arm = _cell()
    arm.connect()
    arm.home(HomeRequest(v_max=V, w_max=W))
    pr = arm.press(PressRequest(direction=(-1.0, 0.0, 0.0), speed=0.03, force_target=7.0, force_limit=15.0,
                                max_travel=0.03))
    assert pr.reason == "no_contact" and not pr.contact and 0.03 <= pr.travel_m < 0.03 + 0.03 * 2 * arm.period
    assert abs(pr.duration_s - 1.0) < 0.01  # 3 cm at 3 cm/s


# ---------------------------------------------------------------------------------- safety status
STOPS = [
    ("safety_mode", 3, "protective_stop", "protective stop"),
    ("safety_mode", 5, "safeguard_stop", "safeguard stop"),
    ("safety_mode", 7, "emergency_stop", "emergency stop"),
    ("safety_mode", 6, "emergency_stop", "emergency stop"),
    ("safety_mode", 12, "safeguard_stop", "safeguard stop"),
    ("safety_mode", 4, "safety_recovery", "recovery mode"),
    ("safety_mode", 9, "safety_fault", "safety fault"),
    ("robot_status", 0, "powered_off", "powered off"),
]


@pytest.mark.parametrize("attr, value, kind, says", STOPS)
def test_a_robot_in_a_stop_is_refused_at_connect_and_at_each_command(attr, value, kind, says):
    cell, robot, arm = _cell()
    setattr(robot, attr, value)
    with pytest.raises(DeviceNotConnected, match=f"refusing to start: .*{says}"):
        arm.connect()
    assert "setTcp" not in robot.calls  # the control interface was never opened
    setattr(robot, attr, 1 if attr == "safety_mode" else 3)
    arm.connect()
    setattr(robot, attr, value)
    for call in (lambda: arm.home(HomeRequest(v_max=V, w_max=W)),
                 lambda: arm.press(PressRequest(direction=(-1.0, 0.0, 0.0), speed=0.03, force_target=7.0,
                                                force_limit=15.0, max_travel=0.03))):
        with pytest.raises(DeviceFault) as ei:
            call()
        assert ei.value.kind == kind and says in ei.value.detail
    assert "moveJ" not in robot.calls and "forceMode" not in robot.calls
    arm.disconnect()


@pytest.mark.parametrize("attr, value, kind, says", [STOPS[0], STOPS[2]])
def test_a_stop_during_a_press_ends_force_mode_and_is_the_fault(attr, value, kind, says):
    cell, robot, arm = _cell()
    arm.connect()
    n = _at_surface(cell, arm)
    robot.schedule(cell.clock.now_ns() + int(2.9e9), attr, value)  # just after contact (8 cm at 3 cm/s)
    with pytest.raises(DeviceFault) as ei:
        arm.press(PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.11))  # type: ignore[arg-type]
    assert ei.value.kind == kind and says in ei.value.detail
    assert robot.force is None and "forceModeStop" in robot.calls  # force mode ended, the robot halted
    with pytest.raises(DeviceFault) as again:  # and nothing moves while the stop lasts
        arm.home(HomeRequest(v_max=V, w_max=W))
    assert again.value.kind == kind
    arm.disconnect()


def test_program_not_running_and_lost_connection():
    cell, robot, arm = _cell()
    arm.connect()
    arm.home(HomeRequest(v_max=V, w_max=W))
    robot.control_up = False
    with pytest.raises(DeviceFault) as ei:
        arm.home(HomeRequest(v_max=V, w_max=W))
    assert ei.value.kind == "program_not_running"
    robot.control_up = True
    goal = approach_pose((0.6, 0.0, 0.25), (-1.0, 0.0, 0.0), 0.1)
    robot.schedule(cell.clock.now_ns() + int(0.5e9), "connected", False)
    with pytest.raises(DeviceLost, match="lost the RTDE connection"):
        arm.move_linear(MoveLinearRequest(pose=goal, v_max=V, w_max=W))
    with pytest.raises(DeviceLost):
        arm.state()
    arm.disconnect()
    robot.connected = False
    with pytest.raises(DeviceNotConnected, match="cannot connect to the UR robot at fake-ur"):
        arm.connect()


def test_a_stop_from_another_thread_ends_a_move_where_the_arm_is():
    cell, robot, arm = _cell()
    arm.connect()
    arm.home(HomeRequest(v_max=V, w_max=W))
    start = arm.state().pose
    goal = approach_pose((0.6, 0.0, 0.25), (-1.0, 0.0, 0.0), 0.1)
    total, _ = pose_distance(start, goal)
    stopped = threading.Event()

    def watch(st):  # the device server's stream watch calls stop from the stream thread like this
        if not stopped.is_set() and pose_distance(start, st.pose)[0] > 0.3 * total:
            stopped.set()
            arm.stop(StopRequest(reason="watch"))

    arm.subscribe(watch)
    r = arm.move_linear(MoveLinearRequest(pose=goal, v_max=V, w_max=W))
    assert stopped.is_set() and not r.ok and r.detail == "stopped"
    d_done = pose_distance(start, r.pose)[0]
    assert 0.3 * total < d_done < 0.9 * total
    assert "stopL" in robot.calls and robot.motion is None
    arm.disconnect()


def test_the_state_stream_runs_at_100_hz_or_more_with_the_sensor():
    cell, robot, arm = _cell()
    got = []
    arm.subscribe(got.append)
    arm.connect()
    time.sleep(0.6)
    arm.disconnect()
    n = len(got)
    assert n >= 0.6 * 100, n
    assert all(len(s.wrench) == 6 and len(s.joints) == 6 for s in got)
    # the sensor as read (not zeroed yet: its bias shows)
    assert abs(got[-1].wrench[2] - 1.2) < 0.1


def test_stethoscope_hears_the_contact_the_fake_makes():
    cell, robot, arm = _cell()
    arm.connect()
    n = _at_surface(cell, arm)
    air = cell.devices.stethoscope.record(RecordRequest(seconds=1.0, structure="heart"))
    arm.press(PressRequest(direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.11))  # type: ignore[arg-type]
    assert robot.world.in_contact and abs(robot.world.force_n - 7.0) < 0.3
    on = cell.devices.stethoscope.record(RecordRequest(seconds=1.0, structure="heart"))
    assert float(np.std(on.samples)) > 2 * float(np.std(air.samples))
    arm.retract(RetractRequest(direction=tuple(n), distance=0.03, speed=V))  # type: ignore[arg-type]
    assert not robot.world.in_contact and robot.surface is None
    arm.disconnect()


def test_the_device_servers_limits_stop_a_request_before_it_reaches_ur_rtde():
    """URArm-on-fake served by a real DeviceServer on a loopback router: a request outside the cell's limits
    is refused by the server and no robot command is sent; an allowed one is."""
    from auscultate.adapters.safety import SafetyLimits
    from auscultate.adapters.zenoh.client import Timeouts, ZenohArm, ZenohLink
    from auscultate.adapters.zenoh.config import ZenohSettings, open_session
    from auscultate.adapters.zenoh.server import DeviceServer
    from tests.served_cell import free_port

    cell, robot, arm = _cell()
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings.of("router", listen=ep))
    limits = SafetyLimits(workspace_min=(-0.2, -0.6, 0.0), workspace_max=(0.9, 0.6, 0.9))
    server = DeviceServer(session, "urtest", arm=arm, limits=limits).start()
    client = ZenohArm(ZenohLink(ep), "urtest", SimClock(), Timeouts(connect=5.0))
    try:
        client.connect()
        assert arm.max_depth_m == limits.max_travel_past_surface_m  # the server configured the press limit
        assert client.home(HomeRequest(v_max=V, w_max=W)).ok and "moveJ" in robot.calls
        before = list(robot.calls)
        with pytest.raises(DeviceFault) as ei:  # below the box's floor
            client.move_linear(MoveLinearRequest(pose=(0.5, 0.0, -0.1, 0.0, 0.0, 0.0, 1.0), v_max=V, w_max=W))
        assert ei.value.kind in ("limit", "workspace"), ei.value
        with pytest.raises(DeviceFault) as ei:  # over the cell's force limit
            client.press(PressRequest(direction=(1.0, 0.0, 0.0), speed=0.03, force_target=7.0, force_limit=190.0,
                                      max_travel=0.05))
        assert ei.value.kind == "limit" and "force_limit=190" in ei.value.detail
        sent = [c for c in robot.calls[len(before):] if c in ("moveL", "moveJ", "forceMode", "zeroFtSensor")]
        assert sent == [], sent
    finally:
        client.disconnect()
        server.close()
        session.close()
        arm.disconnect()

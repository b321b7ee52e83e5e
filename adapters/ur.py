"""A Universal Robots e-series arm over ``ur-rtde`` (``pip install 'auscultate[ur]'``), as an :class:`Arm`.

``connect`` opens ``rtde_receive.RTDEReceiveInterface`` first and reads the robot's safety status: a robot
in a protective, safeguard or emergency stop, powered off or in a safety fault is refused with one line
saying what to clear on the teach pendant (nothing is served). Then ``rtde_control.RTDEControlInterface``
(which uploads ur-rtde's control script), ``setTcp`` (the stethoscope's TCP offset from the cell file) and
``setPayload``, and the state stream thread: ``getActualQ`` / ``getActualTCPPose`` / ``getActualTCPForce``
at ``stream_hz`` (>= 100 Hz) into every ``subscribe`` callback (the device server's stream watch and, over
Zenoh, the exam's watchdog and force limit).

Motions (all sent asynchronously and polled every control period, so that ``stop`` from another thread,
the device server's safety trip, stops them; the safety status is read at every poll):

* ``move_linear``: ``moveL`` at ``min(v_max, d * w_max / angle)`` (so the rotation stays under ``w_max``) and
  the cell's tool acceleration, after ``getInverseKinematicsHasSolution`` at waypoints every 4 cm along the
  line (one without a solution is ``DeviceFault(kind="unreachable")`` and the arm does not move);
* ``home``: ``moveJ`` to the cell's home joints at the leading-joint speed ``min(w_max, max|dq| v_max / d)``;
* ``retract``: ``moveL`` along the given direction (refused into the patient while in contact);
* ``stop``: ``forceModeStop`` in a press, else ``stopL``;
* ``press``: UR force mode. ``zeroFtSensor`` first; the task frame at the start pose with its z axis along the
  press direction, compliance only along z (selection ``[0, 0, 1, 0, 0, 0]``), the wrench ``force_target``
  along z, type 2, limits: the approach speed along z, 1 cm / 0.1 rad deviation on the other axes. Every
  control period the driver reads ``getActualTCPForce`` / ``getActualTCPPose``: the force along the press
  direction is ``-F . d`` (the surface pushes the tool back); the press ends ``"reached"`` once that force
  has stayed within 0.15 N of the target for 0.25 s and ``hold_s`` has passed, ``"force_limit"`` above
  ``force_limit``, ``"max_travel"`` / ``"no_contact"`` at ``max_travel`` from the start (touching or not),
  ``"max_travel"`` at the server's travel limit past the first contact (``configure_safety``), ``"stopped"``
  on ``stop``; then ``forceModeStop`` (the robot holds where it is). The trace is the force along the press
  and the travel past the first contact (force above ``contact_threshold_n``), block-averaged to <= 2000.

The robot's own status maps to the contract's faults (``docs/faults.md``: the exam aborts on each):
a lost RTDE connection is :class:`DeviceLost`; safety mode protective stop -> ``DeviceFault(kind=
"protective_stop")``, safeguard stop (also automatic-mode and three-position-enabling stops) ->
``"safeguard_stop"``, system/robot emergency stop -> ``"emergency_stop"``, violation/fault ->
``"safety_fault"``, recovery -> ``"safety_recovery"``; robot status not powered on -> ``"powered_off"``, the
control script not running -> ``"program_not_running"``.

Tested only against a fake of the two interfaces (``tests/ur_fake.py``, checked against the installed
classes' signatures); never run on a robot.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from auscultate.adapters.arm_checks import arm_fault, block_means, positive, press_args, unit
from auscultate.adapters.cellfile import ArmSpec, require
from auscultate.adapters.contracts import (
    Arm,
    Clock,
    DeviceLost,
    DeviceNotConnected,
    DeviceTimeout,
    WallClock,
)
from auscultate.logs.messages import (
    ArmState,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PressRequest,
    PressResult,
    RetractRequest,
    Stopped,
    StopRequest,
)
from auscultate.planning.kinematics import HOME_JOINTS
from auscultate.planning.motion import MotionError, interpolate_pose, pose_distance

__all__ = ["SAFETY_MODES", "URArm", "pose7_from_ur", "ur_from_pose7"]

#: UR safety modes (RTDE ``safety_mode``) that are not normal -> (fault kind, what to do)
SAFETY_MODES: dict[int, tuple[str, str]] = {
    3: ("protective_stop", "the robot is in a protective stop; find its cause, then unlock it on the teach pendant"),
    4: ("safety_recovery", "the robot is in recovery mode (a joint past its limit); move it back on the teach pendant"),
    5: ("safeguard_stop", "the robot is in a safeguard stop; close the safeguard and reset it"),
    6: ("emergency_stop", "the system emergency stop is pressed; release it and restart the robot"),
    7: ("emergency_stop", "the robot's emergency stop is pressed; release it and restart the robot"),
    8: ("safety_fault", "the robot reports a safety violation; see the teach pendant's log"),
    9: ("safety_fault", "the robot reports a safety fault; see the teach pendant's log"),
    12: ("safeguard_stop", "the robot is in an automatic-mode safeguard stop; reset it"),
    13: ("safeguard_stop", "the robot is in a three-position-enabling stop; press the enabling device or switch mode"),
}
NORMAL_MODES = (1, 2)  # normal, reduced
POWER_ON_BIT, PROGRAM_RUNNING_BIT = 1, 2  # RTDE robot_status bits 0 and 1

CONTROL_HZ = 500.0
WAYPOINT_M = 0.04
MAX_TRACE = 2000
SETTLE_BAND_N, SETTLE_S, MAX_REGULATE_S = 0.15, 0.25, 5.0


def ur_from_pose7(p: Sequence[float]) -> list[float]:
    """``(x, y, z, qx, qy, qz, qw)`` -> UR ``[x, y, z, rx, ry, rz]`` (rotation vector)."""
    rv = Rotation.from_quat(np.asarray(p[3:], dtype=np.float64)).as_rotvec()
    return [float(p[0]), float(p[1]), float(p[2]), *(float(v) for v in rv)]


def pose7_from_ur(x: Sequence[float] | np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    q = Rotation.from_rotvec(np.asarray(x[3:6], dtype=np.float64)).as_quat()
    if q[3] < 0:
        q = -q
    return (float(x[0]), float(x[1]), float(x[2]), float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _frame_z_along(p: np.ndarray, d: np.ndarray) -> list[float]:
    """A UR pose at ``p`` whose z axis is ``d`` (the force mode's task frame)."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, d)
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    rv = Rotation.from_matrix(np.column_stack([x, y, d])).as_rotvec()
    return [float(p[0]), float(p[1]), float(p[2]), *(float(v) for v in rv)]


@contextlib.contextmanager
def _sdk_stderr() -> Iterator[list[str]]:
    """Hold what ur-rtde's C++ code prints on stderr (e.g. ``connect: Connection refused``) while it connects:
    on failure it goes into the one-line error, on success back to stderr."""
    import os
    import sys
    import tempfile

    held: list[str] = []
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        ok = False
        try:
            yield held
            ok = True
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace").strip()
            if text and ok:
                print(text, file=sys.stderr)
            held.extend(ln.strip() for ln in text.splitlines() if ln.strip())


def _real_interfaces(host: str, frequency: float) -> tuple[Any, Any]:
    require("ur")
    import rtde_control
    import rtde_receive

    def quietly(make: Callable[[], Any]) -> Any:
        said: list[str] = []
        try:
            with _sdk_stderr() as said:
                return make()
        except RuntimeError as e:
            extra = f" [{'; '.join(said)}]" if said else ""
            raise RuntimeError(f"{e}{extra}") from None

    rcv = quietly(lambda: rtde_receive.RTDEReceiveInterface(host, frequency))
    return rcv, lambda: quietly(lambda: rtde_control.RTDEControlInterface(host, frequency))


def read_dashboard(host: str) -> dict[str, str]:
    """The robot's serial number, model and PolyScope version from its dashboard server (port 29999);
    best effort: what cannot be read is left out (never run against a robot)."""
    out: dict[str, str] = {}
    try:
        import dashboard_client

        with _sdk_stderr():
            d = dashboard_client.DashboardClient(host)
            d.connect(2000)
        try:
            for key, get in (("serial", d.getSerialNumber), ("model", d.getRobotModel), ("firmware", d.polyscopeVersion)):
                try:
                    out[key] = str(get()).strip()
                except RuntimeError:
                    continue
        finally:
            d.disconnect()
    except (ImportError, RuntimeError, OSError):
        pass
    return out


class URArm(Arm):
    """A UR e-series arm over ur-rtde (see the module docstring).

    ``interfaces(host, frequency)`` returns ``(receive, make_control)``: the receive interface and a
    function that opens the control interface (default: the real ur-rtde classes; tests pass a fake).
    """

    def __init__(
        self,
        host: str,
        *,
        tcp_offset: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        payload_kg: float = 0.0,
        payload_cog: Sequence[float] = (0.0, 0.0, 0.0),
        acceleration: float = 0.5,
        joint_acceleration: float = 1.0,
        home_joints: Sequence[float] | None = None,
        stream_hz: float = 125.0,
        contact_threshold_n: float = 2.0,
        clock: Clock | None = None,
        interfaces: Callable[[str, float], tuple[Any, Any]] | None = None,
        control_hz: float = CONTROL_HZ,
    ) -> None:
        self.host = host
        self.tcp_offset = [float(v) for v in tcp_offset]
        self.payload_kg, self.payload_cog = float(payload_kg), [float(v) for v in payload_cog]
        self.acceleration, self.joint_acceleration = float(acceleration), float(joint_acceleration)
        self.home_joints = [float(q) for q in (home_joints if home_joints is not None else HOME_JOINTS)]
        self.stream_hz = float(stream_hz)
        self.contact_threshold_n = float(contact_threshold_n)
        self.clock = clock if clock is not None else WallClock()
        self._interfaces = interfaces or _real_interfaces
        self.period = 1.0 / control_hz
        self.max_depth_m: float | None = None
        self.rcv: Any = None
        self.ctl: Any = None
        self._callbacks: list[Callable[[ArmState], None]] = []
        self._stop_evt = threading.Event()  # a stop request for the motion in progress
        self._in_force_mode = False
        self._press_dir: np.ndarray | None = None
        self._stream_stop = threading.Event()
        self._stream: threading.Thread | None = None
        self._lock = threading.Lock()  # one command at a time on the control interface
        self.stream_errors = 0
        self._dashboard: dict[str, str] = {}

    @classmethod
    def from_spec(cls, spec: ArmSpec, *, clock: Clock | None = None, interfaces: Any = None) -> URArm:
        if interfaces is None:
            require("ur")
        return cls(
            spec.host, tcp_offset=spec.tcp_offset, payload_kg=spec.payload_kg, payload_cog=spec.payload_cog,
            acceleration=spec.acceleration, joint_acceleration=spec.joint_acceleration, home_joints=spec.home_joints,
            stream_hz=spec.stream_hz, contact_threshold_n=spec.contact_threshold_n, clock=clock, interfaces=interfaces,
        )

    @property
    def device_id(self) -> str:
        return f"ur-{self.host}"

    @property
    def identity(self) -> dict[str, str]:
        """Driver, SDK and the robot's serial/model/firmware where its dashboard server gave them."""
        from importlib import metadata

        try:
            sdk = f"ur-rtde {metadata.version('ur-rtde')}"
        except metadata.PackageNotFoundError:
            sdk = "ur-rtde (not installed)"
        return {"driver": "ur", "sdk": sdk, "host": self.host, **self._dashboard}

    def configure_safety(self, max_travel_past_surface_m: float) -> None:
        """The device server's travel limit past the first contact, enforced inside the press loop."""
        if not (math.isfinite(max_travel_past_surface_m) and max_travel_past_surface_m > 0):
            raise ValueError(f"max_travel_past_surface_m={max_travel_past_surface_m!r} must be positive")
        self.max_depth_m = float(max_travel_past_surface_m)

    # ----------------------------------------------------------------------------- connection
    def connect(self) -> None:
        if self.rcv is not None:
            return
        try:
            rcv, make_control = self._interfaces(self.host, CONTROL_HZ)
        except RuntimeError as e:
            raise DeviceNotConnected(
                "arm", f"cannot connect to the UR robot at {self.host} ({e}); check the address, the network "
                "and that the robot is on"
            ) from None
        self.rcv = rcv
        why = self.status()
        if why is not None:
            self.rcv = None
            raise DeviceNotConnected("arm", f"refusing to start: {why[1]}")
        try:
            self.ctl = make_control()
        except RuntimeError as e:
            self.rcv = None
            raise DeviceNotConnected(
                "arm", f"cannot start ur-rtde's control script on {self.host} ({e}); put the robot in remote "
                "control on the teach pendant"
            ) from None
        if not self.ctl.setTcp(self.tcp_offset) or not self.ctl.setPayload(self.payload_kg, self.payload_cog):
            raise DeviceNotConnected("arm", "the robot refused the TCP offset or the payload of the cell file")
        if self._interfaces is _real_interfaces:
            self._dashboard = read_dashboard(self.host)
        self._stream_stop.clear()
        self._stream = threading.Thread(target=self._stream_loop, name=f"ur-state-{self.host}", daemon=True)
        self._stream.start()

    def disconnect(self) -> None:
        self._stream_stop.set()
        if self._stream is not None:
            self._stream.join(timeout=2.0)
            self._stream = None
        for iface in (self.ctl, self.rcv):
            if iface is not None:
                try:
                    iface.disconnect()
                except RuntimeError:
                    pass
        self.ctl = self.rcv = None

    def status(self) -> tuple[str, str] | None:
        """``(fault kind, what to do)`` when the robot cannot take commands, else None."""
        rcv = self.rcv
        if rcv is None or not rcv.isConnected() or (self.ctl is not None and not self.ctl.isConnected()):
            return "lost", f"lost the RTDE connection to the robot at {self.host}"
        mode = int(rcv.getSafetyMode())
        if mode not in NORMAL_MODES:
            return SAFETY_MODES.get(mode, ("safety_fault", f"the robot's safety mode is {mode}"))
        st = int(rcv.getRobotStatus())
        if not st & POWER_ON_BIT:
            return "powered_off", "the robot is powered off; power it on and release the brakes on the teach pendant"
        if self.ctl is not None and not st & PROGRAM_RUNNING_BIT:
            return "program_not_running", "ur-rtde's control script is not running; put the robot in remote control"
        return None

    def _check(self) -> None:
        if self.rcv is None:
            raise DeviceNotConnected("arm", "not connected")
        why = self.status()
        if why is None:
            return
        if why[0] == "lost":
            raise DeviceLost("arm", why[1])
        raise arm_fault(why[1], why[0])

    # ----------------------------------------------------------------------------------- state
    def subscribe(self, callback: Callable[[ArmState], None]) -> None:
        self._callbacks.append(callback)

    def _read(self) -> tuple[np.ndarray, np.ndarray, list[float]]:
        return (np.asarray(self.rcv.getActualTCPPose(), dtype=np.float64),
                np.asarray(self.rcv.getActualTCPForce(), dtype=np.float64), list(self.rcv.getActualQ()))

    def _sample(self) -> ArmState:
        pose, f, q = self._read()
        return ArmState(
            joints=tuple(float(a) for a in q),
            pose=pose7_from_ur(pose),
            wrench=tuple(float(v) for v in f[:6]),  # type: ignore[arg-type]
            in_contact=bool(np.linalg.norm(f[:3]) > self.contact_threshold_n),
            t_ns=self.clock.now_ns(),
        )

    def state(self) -> ArmState:
        self._check_link()
        return self._sample()

    def _check_link(self) -> None:
        if self.rcv is None:
            raise DeviceNotConnected("arm", "not connected")
        if not self.rcv.isConnected():
            raise DeviceLost("arm", f"lost the RTDE connection to the robot at {self.host}")

    def _emit(self, st: ArmState) -> None:
        for cb in list(self._callbacks):
            cb(st)

    def _stream_loop(self) -> None:
        period = 1.0 / self.stream_hz
        nxt = time.monotonic()
        while not self._stream_stop.is_set():
            try:
                if self.rcv is None or not self.rcv.isConnected():
                    return  # no samples: the watchdog sees the silence
                self._emit(self._sample())
            except Exception:  # noqa: BLE001 - a failing read or subscriber must not end the stream
                self.stream_errors += 1
            nxt += period
            self._stream_stop.wait(max(0.0, nxt - time.monotonic()))

    # ----------------------------------------------------------------------------------- moves
    def _reachable_line(self, start: Sequence[float], target: Sequence[float]) -> None:
        try:
            dist, _ = pose_distance(start, target)
        except MotionError as e:
            raise arm_fault(str(e), "invalid_request") from None
        n = max(1, math.ceil(dist / WAYPOINT_M))
        q = list(self.rcv.getActualQ())
        for i, p in enumerate(interpolate_pose(start, target, np.arange(1, n + 1) / n)):
            x = ur_from_pose7(p)
            if not self.ctl.getInverseKinematicsHasSolution(x, q):
                raise arm_fault(
                    f"pose ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) at waypoint {i + 1}/{n} has no IK solution", "unreachable"
                )

    def _wait_motion(self, what: str, expected_s: float) -> None:
        """Poll an asynchronous motion until it ends; a stop, a safety stop or a lost link ends it early."""
        deadline = self.clock.now_ns() + int((2.0 * expected_s + 2.0) * 1e9)
        while True:
            self.clock.sleep(self.period)
            why = self.status()
            if why is not None:
                if why[0] == "lost":
                    raise DeviceLost("arm", f"{what}: {why[1]}")
                raise arm_fault(f"{what}: {why[1]}", why[0])
            if self._stop_evt.is_set():
                return
            if self.ctl.getAsyncOperationProgress() < 0:
                return
            if self.clock.now_ns() > deadline:
                self.ctl.stopL(self.acceleration * 4, False)
                raise DeviceTimeout("arm", f"{what} did not finish within {2.0 * expected_s + 2.0:.1f} s; stopped")

    def _finish(self, t0: int) -> MoveResult:
        st = self._sample()
        self._emit(st)
        stopped = self._stop_evt.is_set()
        return MoveResult(ok=not stopped, pose=st.pose, duration_s=(self.clock.now_ns() - t0) * 1e-9,
                          joints=st.joints, detail="stopped" if stopped else "")

    def _move_l(self, target: Sequence[float], speed: float, what: str, dist: float) -> MoveResult:
        self._stop_evt.clear()
        t0 = self.clock.now_ns()
        if not self.ctl.moveL(ur_from_pose7(target), speed, self.acceleration, True):
            self._check()
            raise arm_fault(f"{what}: the robot refused moveL", "motion_failed")
        self._wait_motion(what, dist / speed + speed / self.acceleration)
        return self._finish(t0)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        v_max, w_max = positive("v_max", req.v_max, 0.5), positive("w_max", req.w_max, 3.2)
        with self._lock:
            self._check()
            start = pose7_from_ur(self.rcv.getActualTCPPose())
            self._reachable_line(start, req.pose)
            dist, ang = pose_distance(start, req.pose)
            speed = v_max if ang < 1e-9 or dist < 1e-9 else min(v_max, dist * w_max / ang)
            return self._move_l(req.pose, speed, "move_linear", dist)

    def home(self, req: HomeRequest) -> MoveResult:
        v_max, w_max = positive("v_max", req.v_max, 0.5), positive("w_max", req.w_max, 3.2)
        with self._lock:
            self._check()
            q0 = np.asarray(self.rcv.getActualQ(), dtype=np.float64)
            dq = float(np.max(np.abs(np.asarray(self.home_joints) - q0)))
            home_tcp = self.ctl.getForwardKinematics(self.home_joints, self.tcp_offset)
            d = float(np.linalg.norm(np.asarray(home_tcp[:3]) - np.asarray(self.rcv.getActualTCPPose()[:3])))
            speed = w_max if d < 1e-9 else min(w_max, max(dq * v_max / d, 1e-3))
            self._stop_evt.clear()
            t0 = self.clock.now_ns()
            if not self.ctl.moveJ(self.home_joints, speed, self.joint_acceleration, True):
                self._check()
                raise arm_fault("home: the robot refused moveJ", "motion_failed")
            self._wait_motion("home", dq / speed + speed / self.joint_acceleration)
            return self._finish(t0)

    def retract(self, req: RetractRequest) -> MoveResult:
        d = unit("direction", req.direction)
        dist = positive("distance", req.distance, 0.5)
        speed = positive("speed", req.speed, 0.5)
        with self._lock:
            self._check()
            pose, f, _ = self._read()
            if np.linalg.norm(f[:3]) > self.contact_threshold_n and float(d @ f[:3]) < 0.0:
                raise arm_fault("retract direction points into the patient; retract along the outward normal",
                             "invalid_request")
            start = pose7_from_ur(pose)
            target = (start[0] + dist * d[0], start[1] + dist * d[1], start[2] + dist * d[2], *start[3:])
            self._reachable_line(start, target)
            self._press_dir = None
            return self._move_l(target, speed, "retract", dist)

    def stop(self, req: StopRequest) -> Stopped:
        """Stop now, from any thread: ``forceModeStop`` in a press, else ``stopL``; the pose where it stopped."""
        self._stop_evt.set()
        self._check_link()
        if self._in_force_mode:
            self.ctl.forceModeStop()
        else:
            self.ctl.stopL(max(self.acceleration * 4, 2.0), False)
        pose = pose7_from_ur(self.rcv.getActualTCPPose())
        return Stopped(pose=pose, detail=f"stopped ({req.reason})")

    # ----------------------------------------------------------------------------------- press
    def press(self, req: PressRequest) -> PressResult:
        args = press_args(req)
        d, speed, f_target, f_limit, max_travel, hold_s = (
            args.direction, args.speed, args.force_target, args.force_limit, args.max_travel, args.hold_s,
        )
        with self._lock:
            self._check()
            pose0 = np.asarray(self.rcv.getActualTCPPose(), dtype=np.float64)
            start = pose7_from_ur(pose0)
            p0 = pose0[:3].copy()
            end = (*(p0 + max_travel * d), *start[3:])
            self._reachable_line(start, end)
            if not self.ctl.zeroFtSensor():
                self._check()
                raise arm_fault("press: the robot refused zeroFtSensor", "motion_failed")
            self._stop_evt.clear()
            task = _frame_z_along(p0, d)
            limits = [0.01, 0.01, speed, 0.1, 0.1, 0.1]
            t0 = self.clock.now_ns()
            if not self.ctl.forceMode(task, [0, 0, 1, 0, 0, 0], [0.0, 0.0, f_target, 0.0, 0.0, 0.0], 2, limits):
                self._check()
                raise arm_fault("press: the robot refused forceMode", "motion_failed")
            self._in_force_mode = True
            try:
                trace, reason, f_now, x_now, touched = self._press_loop(d, p0, f_target, f_limit, max_travel, hold_s, speed)
            finally:
                self._in_force_mode = False
                self.ctl.forceModeStop()
            duration = (self.clock.now_ns() - t0) * 1e-9
            st = self._sample()
            self._emit(st)
            self._press_dir = d if touched else None
            tr = np.asarray(trace, dtype=np.float64).reshape(-1, 3)
            return PressResult(
                contact=bool(f_now > self.contact_threshold_n),
                force_n=float(f_now),
                travel_m=float(x_now),
                duration_s=float(duration),
                pose=st.pose,
                trace_t=block_means(tr[:, 0], MAX_TRACE),
                trace_force=block_means(tr[:, 1], MAX_TRACE),
                trace_depth=block_means(tr[:, 2], MAX_TRACE),
                reason=reason,  # type: ignore[arg-type]
            )

    def _press_loop(
        self, d: np.ndarray, p0: np.ndarray, f_target: float, f_limit: float, max_travel: float, hold_s: float,
        speed: float,
    ) -> tuple[list[tuple[float, float, float]], str, float, float, bool]:
        t_start = self.clock.now_ns()
        t_max = max_travel / speed + hold_s + MAX_REGULATE_S + 1.0
        trace: list[tuple[float, float, float]] = []
        x_touch: float | None = None
        regulate, t_reach, settled = False, 0.0, 0.0
        f_along = x = 0.0
        reason = "max_travel"
        while True:
            self.clock.sleep(self.period)
            t = (self.clock.now_ns() - t_start) * 1e-9
            why = self.status()
            if why is not None:
                if why[0] == "lost":
                    raise DeviceLost("arm", f"press: {why[1]}")
                raise arm_fault(f"press: {why[1]}", why[0])
            pose, f, _ = self._read()
            f_along = -float(f[:3] @ d)
            x = float((pose[:3] - p0) @ d)
            if x_touch is None and f_along > self.contact_threshold_n:
                x_touch = x
            depth = max(0.0, x - x_touch) if x_touch is not None else 0.0
            trace.append((t, f_along, depth))
            if self._stop_evt.is_set():
                reason = "stopped"
                break
            if f_along > f_limit:
                reason = "force_limit"
                break
            if self.max_depth_m is not None and x_touch is not None and depth >= self.max_depth_m:
                reason = "max_travel"
                break
            if not regulate:
                if f_along >= f_target:
                    regulate, t_reach = True, t
                elif x >= max_travel:
                    reason = "max_travel" if x_touch is not None else "no_contact"
                    break
            else:
                settled = settled + self.period if abs(f_along - f_target) <= SETTLE_BAND_N else 0.0
                if (settled >= SETTLE_S and t - t_reach >= hold_s) or t - t_reach > hold_s + MAX_REGULATE_S:
                    reason = "reached"
                    break
            if t > t_max:
                reason = "max_travel" if x_touch is not None else "no_contact"
                break
        return trace, reason, f_along, x, x_touch is not None

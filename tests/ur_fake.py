"""A fake of ur-rtde's ``RTDEControlInterface`` / ``RTDEReceiveInterface`` backed by the simulated world.

The two fakes share one :class:`FakeUR` robot whose time is the test's clock: every call first integrates
the robot from where it was to ``clock.now_ns()`` in 2 ms steps, so a driver that polls while its clock
advances sees motion happen. Only the methods ``adapters/ur.py`` calls exist, with the installed classes'
parameter names and defaults (``tests/test_ur.py`` compares them with the pybind11 signatures).

* ``moveL`` / ``moveJ``: a trapezoidal profile (``d / v + v / a``, or a triangle); Cartesian lines are
  interpolated in pose, joint moves in joints (the pose by the simulated arm's forward kinematics);
  ``getInverseKinematicsHasSolution`` is the simulated arm's IK. ``stopL`` halts where the tool is.
* ``forceMode``: admittance along the task frame's z (the only compliant axis the driver selects):
  ``v = clip(0.01 m/(N s) * (F_cmd - F_contact), -v_lim, v_lim)``. The surface is found by casting a ray
  along z into the simulated patient; it is a spring of the patient's tissue stiffness, ``F = k *
  penetration``, also while position-controlled (a retract along the normal unloads it).
* The force sensor reads the contact force on the tool (``-F d``) plus a bias of about 1.5 N that only
  ``zeroFtSensor`` removes, plus 0.02 N noise.
* Safety: ``safety_mode`` / ``robot_status`` / ``connected`` can be set, or scheduled (``schedule``) at a
  time; any stop halts the robot (motion and force mode), as a real controller does.
The world's contact fields follow the spring, so the simulated stethoscope hears the contact.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.sim.world import SimWorld
from auscultate.planning.motion import interpolate_pose, pose_distance, pose_from_matrix

DT = 0.002
ADMITTANCE = 0.01
BIAS = np.array([0.9, -0.6, 1.2, 0.02, -0.01, 0.0])


def _m_from_ur(x: list[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_rotvec(np.asarray(x[3:6], dtype=np.float64)).as_matrix()
    t[:3, 3] = x[:3]
    return t


def _ur_from_m(t: np.ndarray) -> list[float]:
    return [*(float(v) for v in t[:3, 3]), *(float(v) for v in Rotation.from_matrix(t[:3, :3]).as_rotvec())]


def _profile(dist: float, v: float, a: float) -> tuple[float, Any]:
    """Duration and ``s(t)`` (0..dist) of a trapezoidal (or triangular) profile."""
    if dist <= 1e-12:
        return 0.0, lambda t: 0.0
    if dist >= v * v / a:
        ta = v / a
        total = dist / v + ta

        def s(t: float) -> float:
            t = min(max(t, 0.0), total)
            if t < ta:
                return 0.5 * a * t * t
            if t > total - ta:
                return dist - 0.5 * a * (total - t) ** 2
            return 0.5 * a * ta * ta + v * (t - ta)

        return total, s
    ta = math.sqrt(dist / a)

    def s2(t: float) -> float:
        t = min(max(t, 0.0), 2 * ta)
        return 0.5 * a * t * t if t < ta else dist - 0.5 * a * (2 * ta - t) ** 2

    return 2 * ta, s2


class FakeUR:
    """The simulated robot behind both fake interfaces."""

    def __init__(self, world: SimWorld, clock: SimClock, seed: int = 0) -> None:
        self.world, self.clock = world, clock
        self.lock = threading.RLock()
        self.t_ns = clock.now_ns()
        self.tool = world.tool.copy()
        self.q = world.joints.copy()
        self.motion: dict[str, Any] | None = None
        self.force: dict[str, Any] | None = None
        self.surface: dict[str, Any] | None = None  # point c, direction d, stiffness k, normal
        self.offset = np.zeros(6)
        self.rng = np.random.default_rng(seed)
        self.safety_mode = 1
        self.robot_status = 3  # powered on, program running
        self.connected = True
        self.control_up = True
        self.schedule_at: list[tuple[int, str, Any]] = []
        self.calls: list[str] = []
        self.tcp: list[float] | None = None
        self.payload: tuple[float, list[float]] | None = None
        self.force_mode_args: tuple[Any, ...] | None = None
        self.zeroed = 0
        self._fk_due = False

    # ---------------------------------------------------------------------------------- physics
    def schedule(self, t_ns: int, attr: str, value: Any) -> None:
        """At simulated time ``t_ns`` set ``attr`` (``safety_mode``, ``robot_status``, ``connected``)."""
        self.schedule_at.append((int(t_ns), attr, value))

    def _halt(self) -> None:
        self.motion = None
        self.force = None

    def penetration(self) -> float:
        s = self.surface
        return 0.0 if s is None else float((self.tool[:3, 3] - s["c"]) @ s["d"])

    def contact_force(self) -> float:
        s = self.surface
        return 0.0 if s is None else s["k"] * max(0.0, self.penetration())

    def advance(self) -> None:
        with self.lock:
            now = self.clock.now_ns()
            while self.t_ns < now:
                step = min(int(DT * 1e9), now - self.t_ns)
                self.t_ns += step
                for t, attr, value in list(self.schedule_at):
                    if t <= self.t_ns:
                        setattr(self, attr, value)
                        self.schedule_at.remove((t, attr, value))
                if self.safety_mode not in (1, 2) or not self.connected:
                    self._halt()
                self._step(step * 1e-9)
            if self._fk_due:  # a joint move: the pose by forward kinematics, once per call
                self.tool = self.world.kin.fk(self.q)
                self._fk_due = False
            self._sync_world()

    def _step(self, dt: float) -> None:
        m = self.motion
        if m is not None:
            t = (self.t_ns - m["t0"]) * 1e-9
            frac = 1.0 if m["T"] <= 0 else min(1.0, m["s"](t) / m["dist"])
            if m["kind"] == "L":
                from auscultate.planning.motion import matrix_from_pose

                self.tool = matrix_from_pose(interpolate_pose(m["p0"], m["p1"], frac)[0])
                self.q = m["q0"] + frac * (m["q1"] - m["q0"])
            else:
                self.q = m["q0"] + frac * (m["q1"] - m["q0"])
                self._fk_due = True
            if t >= m["T"]:
                self.motion = None
        f = self.force
        if f is not None:
            err = f["f_cmd"] - self.contact_force()
            v = max(-f["vlim"], min(f["vlim"], ADMITTANCE * err))
            self.tool[:3, 3] = self.tool[:3, 3] + v * dt * f["d"]
        if self.surface is not None and self.force is None and self.penetration() <= 0.0:
            self.surface = None  # off the skin: forget the spring

    def _sync_world(self) -> None:
        w = self.world
        w.set_tool(self.tool, self.q)
        w.release_contact()
        pen = self.penetration()
        if self.surface is not None and pen > 0:
            w.in_contact, w.indentation_m = True, pen
            w.force_n = self.contact_force()
            w.press_direction = self.surface["d"].copy()
            w.contact_point = self.surface["c"].copy()
            w.contact_normal = self.surface["n"].copy()

    def sensor(self) -> list[float]:
        f = np.zeros(6)
        if self.surface is not None:
            f[:3] = -self.contact_force() * self.surface["d"]
        f = f + BIAS - self.offset + np.r_[self.rng.normal(0.0, 0.02, 3), np.zeros(3)]
        return [float(v) for v in f]

    def start_motion(self, kind: str, target: Any, speed: float, acc: float) -> None:
        if kind == "L":
            t1 = _m_from_ur(target)
            p0, p1 = pose_from_matrix(self.tool), pose_from_matrix(t1)
            dist, _ = pose_distance(p0, p1)
            r = self.world.kin.ik(t1, self.q)
            q1 = r.joints if r.ok else self.q.copy()
            q0 = self.q.copy()
        else:
            q0, q1 = self.q.copy(), np.asarray(target, dtype=np.float64)
            p0 = p1 = None
            dist = float(np.max(np.abs(q1 - q0)))
        total, s = _profile(dist, speed, acc)
        self.motion = {"kind": kind, "p0": p0, "p1": p1, "q0": q0, "q1": q1, "t0": self.t_ns, "T": total,
                       "s": s, "dist": max(dist, 1e-12)}


class FakeRTDEReceive:
    def __init__(self, robot: FakeUR) -> None:
        self.r = robot

    def _now(self) -> FakeUR:
        self.r.advance()
        self.r.calls.append("receive")
        return self.r

    def isConnected(self) -> bool:  # noqa: N802 - ur-rtde's names
        return self._now().connected

    def disconnect(self) -> None:
        pass

    def getSafetyMode(self) -> int:  # noqa: N802
        return self._now().safety_mode

    def getRobotStatus(self) -> int:  # noqa: N802
        r = self._now()
        return r.robot_status if r.control_up else r.robot_status & ~2

    def getActualTCPPose(self) -> list[float]:  # noqa: N802
        return _ur_from_m(self._now().tool)

    def getActualTCPForce(self) -> list[float]:  # noqa: N802
        return self._now().sensor()

    def getActualQ(self) -> list[float]:  # noqa: N802
        return [float(q) for q in self._now().q]


class FakeRTDEControl:
    def __init__(self, robot: FakeUR) -> None:
        self.r = robot

    def _now(self, name: str) -> FakeUR:
        self.r.advance()
        self.r.calls.append(name)
        return self.r

    def _ok(self, r: FakeUR) -> bool:
        return r.connected and r.safety_mode in (1, 2) and r.control_up

    def isConnected(self) -> bool:  # noqa: N802
        return self._now("isConnected").connected

    def disconnect(self) -> None:
        pass

    def setTcp(self, tcp_offset: list[float]) -> bool:  # noqa: N802
        self._now("setTcp").tcp = list(tcp_offset)
        return True

    def setPayload(self, mass: float, cog: list[float]) -> bool:  # noqa: N802
        self._now("setPayload").payload = (mass, list(cog))
        return True

    def moveL(self, pose: list[float], speed: float = 0.25, acceleration: float = 1.2,  # noqa: N802
              asynchronous: bool = False) -> bool:
        r = self._now("moveL")
        if not self._ok(r):
            return False
        with r.lock:
            r.start_motion("L", pose, speed, acceleration)
        if not asynchronous:
            raise AssertionError("the driver must move asynchronously (so that stop can reach it)")
        return True

    def moveJ(self, q: list[float], speed: float = 1.05, acceleration: float = 1.4,  # noqa: N802
              asynchronous: bool = False) -> bool:
        r = self._now("moveJ")
        if not self._ok(r):
            return False
        with r.lock:
            r.start_motion("J", q, speed, acceleration)
        if not asynchronous:
            raise AssertionError("the driver must move asynchronously (so that stop can reach it)")
        return True

    def getAsyncOperationProgress(self) -> int:  # noqa: N802
        r = self._now("getAsyncOperationProgress")
        return -1 if r.motion is None else 0

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> None:  # noqa: N802
        with self._now("stopL").lock:
            self.r.motion = None

    def forceMode(self, task_frame: list[float], selection_vector: list[int], wrench: list[float],  # noqa: N802
                  type: int, limits: list[float]) -> bool:  # noqa: A002 - ur-rtde's name
        r = self._now("forceMode")
        if not self._ok(r):
            return False
        r.force_mode_args = (list(task_frame), list(selection_vector), list(wrench), type, list(limits))
        if list(selection_vector) != [0, 0, 1, 0, 0, 0] or type != 2:
            raise AssertionError("the fake models compliance along the task frame's z only (type 2)")
        d = Rotation.from_rotvec(task_frame[3:6]).as_matrix()[:, 2]
        with r.lock:
            p = r.tool[:3, 3]
            hit = r.world.raycast(p - 0.1 * d, d, 0.8)
            if r.surface is None and hit is not None and hit.entering:
                r.surface = {"c": hit.point, "d": d.copy(), "k": r.world.patient.stiffness_n_per_m, "n": hit.normal}
            r.force = {"d": d.copy(), "f_cmd": float(wrench[2]), "vlim": float(limits[2])}
            r.motion = None
        return True

    def forceModeStop(self) -> bool:  # noqa: N802
        r = self._now("forceModeStop")
        with r.lock:
            if r.force is not None:
                ik = r.world.kin.ik(r.tool, r.q)
                if ik.ok:
                    r.q = ik.joints
            r.force = None
        return True

    def zeroFtSensor(self) -> bool:  # noqa: N802
        r = self._now("zeroFtSensor")
        r.offset = BIAS.copy()
        if r.surface is not None:
            r.offset[:3] -= r.contact_force() * r.surface["d"]  # zeroing in contact hides that force, as on a robot
        r.zeroed += 1
        return True

    def getInverseKinematicsHasSolution(self, x: list[float], qnear: list[float] = [],  # noqa: N802, B006
                                        max_position_error: float = 1e-10, max_orientation_error: float = 1e-10) -> bool:
        r = self._now("getInverseKinematicsHasSolution")
        seed = np.asarray(qnear, dtype=np.float64) if len(qnear) == 6 else r.q
        return bool(r.world.kin.ik(_m_from_ur(x), seed).ok)

    def getForwardKinematics(self, q: list[float] = [], tcp_offset: list[float] = []) -> list[float]:  # noqa: N802, B006
        r = self._now("getForwardKinematics")
        return _ur_from_m(r.world.kin.fk(np.asarray(q if len(q) == 6 else r.q, dtype=np.float64)))


def fake_interfaces(robot: FakeUR):
    """The ``interfaces`` argument of :class:`URArm` for ``robot``; refuses to connect when it is down."""

    def make(host: str, frequency: float):
        if not robot.connected:
            raise RuntimeError(f"Failed to connect to {host}")
        return FakeRTDEReceive(robot), lambda: FakeRTDEControl(robot)

    return make

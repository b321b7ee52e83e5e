"""The simulated UR5e-like arm with an impedance-controlled stethoscope press.

Moves
-----
``move_linear`` is a Cartesian straight line (lerp + slerp) under the request's ``v_max`` / ``w_max``;
it takes ``T = max(d / v_max, angle / w_max)`` (:func:`auscultate.planning.motion.linear_move_duration`). Before
moving, IK (:class:`auscultate.planning.kinematics.UR5eKinematics`, ikpy) is solved at waypoints every 4 cm /
0.25 rad along the line, warm-started from the previous waypoint; a waypoint without a solution, or a
joint jump above 0.5 rad that does not shrink when the step is bisected
(a configuration flip), is ``DeviceFault(kind="unreachable")``
and the arm does not move. A line that enters the patient's body is ``DeviceFault(kind="collision")``.
``home`` is a joint-space move to :data:`auscultate.planning.kinematics.HOME_JOINTS` whose duration is the larger of
the Cartesian-limited time and ``max |dq| / w_max``.

Press (impedance control against tissue)
----------------------------------------
One axis ``x`` along the press direction ``d`` (0 at the start pose), control period ``dt = 1/500 s``.
The stethoscope is a mass-spring-damper pulled along a reference ``x_d``:

    M x'' = K (x_d - x) + D (v_d - x') - F_t,          M = 1 kg, K = 2000 N/m, D = 2 * 0.9 sqrt(K M)
    F_t = max(0, k_t delta + c_t delta'),  delta = x - s    (Kelvin-Voigt tissue, s = skin distance)

``s`` is where the press line meets the body surface (Open3D ray cast), ``k_t``/``c_t`` the patient's
tissue stiffness and damping. The force sensor reads ``F_m = F_t + N(0, 0.08 N)``; the controller uses
a first-order low-pass of ``F_m`` (25 Hz). Approach: ``v_d = speed``. Once the filtered force reaches
``force_target``, the reference follows an integral force law ``v_d = k_f (F_target - F_f)``
(``k_f = 0.012 m/(N s)``, clipped to +-speed) until the force has stayed within 0.15 N of the target
for 0.25 s and ``hold_s`` has passed. The filtered force above ``force_limit`` ends the press with
reason ``"force_limit"``; travel beyond ``max_travel`` ends it with ``"max_travel"`` (touching) or
``"no_contact"`` (never touched). Integration is semi-implicit Euler. The returned trace is block-averaged
to at most 2000 samples. With :meth:`SimArm.configure_safety` (the device server does it) the press also
ends with ``"max_travel"`` once the tool is that far past the skin. The state stream is emitted at 50 Hz of simulated time during a press.
Before a press starts, IK is solved along the whole press line out to ``max_travel`` (as for a move);
if any of it is out of reach the press is ``DeviceFault(kind="unreachable")`` and the arm does not move,
so the arm never ends a press where it could not have gone or cannot retract from (before, a press could
end at a pose without an IK solution and the following retract faulted; seen in ``bench exam``, BMI 33).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from auscultate.adapters.arm_checks import arm_fault, block_means, positive, press_args, unit
from auscultate.adapters.contracts import Arm, DeviceFault
from auscultate.adapters.sim.world import SimWorld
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
from auscultate.planning.kinematics import (
    HOME_JOINTS,
    LINK_NAMES,
    LINK_RADII_M,
    TABLE_CLEARANCE_M,
    TOOL_RADIUS_M,
    WRIST_SINGULAR_MIN_RAD,
    link_points,
    table_clearance,
    wrist_singularity,
)
from auscultate.planning.motion import (
    MotionError,
    Pose7,
    interpolate_pose,
    linear_move_duration,
    matrix_from_pose,
    pose_distance,
    pose_from_matrix,
)

__all__ = ["ImpedanceParams", "SimArm"]

MAX_TRACE = 2000
STREAM_HZ = 50.0
#: a home whose joint-space sweep takes a link closer than this to the patient backs off first (m)
HOME_CLEARANCE_M = 0.02
#: how far in front of the patient's nearest point (along the base's x) that back-off ends (m)
HOME_BACKOFF_M = 0.15
#: how close to the skin a move (not a press, not a retract) may bring the chest piece (m)
CHEST_PIECE_CLEARANCE_M = 0.01
WAYPOINT_M = 0.04
WAYPOINT_RAD = 0.25
MAX_JOINT_JUMP = 0.5
SUBDIVISIONS = 4


class ImpedanceParams:
    """Press controller and sensor parameters (see the module docstring)."""

    def __init__(
        self,
        control_hz: float = 500.0,
        mass_kg: float = 1.0,
        stiffness_n_per_m: float = 2000.0,
        damping_ratio: float = 0.9,
        force_gain: float = 0.012,
        force_noise_n: float = 0.08,
        filter_hz: float = 25.0,
        settle_band_n: float = 0.15,
        settle_s: float = 0.25,
        max_regulate_s: float = 5.0,
    ) -> None:
        if control_hz < 250.0:
            raise ValueError(f"control_hz={control_hz} must be >= 250 Hz")
        self.control_hz = control_hz
        self.mass_kg = mass_kg
        self.k = stiffness_n_per_m
        self.d = 2.0 * damping_ratio * math.sqrt(stiffness_n_per_m * mass_kg)
        self.force_gain = force_gain
        self.force_noise_n = force_noise_n
        self.filter_hz = filter_hz
        self.settle_band_n = settle_band_n
        self.settle_s = settle_s
        self.max_regulate_s = max_regulate_s



class PressLaw:
    """The press's force law and its end conditions, shared by the simulated arms (the kinematic one and
    MuJoCo's): approach at ``speed`` until the filtered force reaches the target, then regulate the
    reference velocity by ``force_gain`` toward it; a press ends over the force limit, at the controller's
    depth limit, at ``max_travel`` before reaching the target (``no_contact`` if nothing was touched), or
    once the force stayed within the settle band for ``settle_s`` and the hold is over (or regulation
    took ``max_regulate_s`` past the hold)."""

    def __init__(self, pr: ImpedanceParams, speed: float, f_target: float, f_limit: float, max_travel: float,
                 hold_s: float, max_depth: float | None) -> None:
        self.pr, self.speed, self.f_target, self.f_limit = pr, speed, f_target, f_limit
        self.max_travel, self.hold_s, self.max_depth = max_travel, hold_s, max_depth
        self.regulate = False
        self.t_reach = 0.0
        self.settled = 0.0
        self.touched = False

    def velocity(self, ff: float) -> float:
        """The reference velocity along the press for the filtered force ``ff``."""
        if self.regulate:
            return max(-self.speed, min(self.speed, self.pr.force_gain * (self.f_target - ff)))
        return self.speed

    def end(self, t: float, dt: float, x: float, s: float, ff: float) -> str | None:
        """After the step ending at ``t`` (travel ``x``, skin at ``s``, filtered force ``ff``): why the press
        ends now, or None."""
        if ff > self.f_limit:
            return "force_limit"
        if self.max_depth is not None and x - s >= self.max_depth:
            return "max_travel"  # the controller's indentation limit: stop where we are
        if not self.regulate:
            if ff >= self.f_target:
                self.regulate = True
                self.t_reach = t
            elif x >= self.max_travel:
                return self.out_of_steps()
            return None
        pr = self.pr
        self.settled = self.settled + dt if abs(ff - self.f_target) <= pr.settle_band_n else 0.0
        if (self.settled >= pr.settle_s and t - self.t_reach >= self.hold_s) or t - self.t_reach > self.hold_s + pr.max_regulate_s:
            return "reached"
        return None

    def out_of_steps(self) -> str:
        return "max_travel" if self.touched else "no_contact"


class SimArm(Arm):
    """A UR5e-like arm in a :class:`SimWorld` (see the module docstring)."""

    def __init__(
        self, world: SimWorld, params: ImpedanceParams | None = None, device_id: str = "sim-ur5e"
    ) -> None:
        self.world = world
        self.params = params or ImpedanceParams()
        self._device_id = device_id
        self._rng = world.rngs["arm"]
        self._callbacks: list[Callable[[ArmState], None]] = []
        world.hold_listeners.append(self._stream_hold)
        #: the controller's own indentation limit (``configure_safety``); None: none (in-process default)
        self.max_depth_m: float | None = None

    def configure_safety(self, max_travel_past_surface_m: float) -> None:
        """Set the arm controller's protective limit: a press ends (reason ``"max_travel"``) as soon as the
        tool is ``max_travel_past_surface_m`` past the skin, measured from where the press line meets the
        surface, so also for a press that starts already in contact. The device server sets it from its
        cell's limits; the in-process simulation leaves it off (the exam's SafeArm bounds the travel)."""
        if not (math.isfinite(max_travel_past_surface_m) and max_travel_past_surface_m > 0):
            raise ValueError(f"max_travel_past_surface_m={max_travel_past_surface_m!r} must be positive")
        self.max_depth_m = float(max_travel_past_surface_m)

    @property
    def device_id(self) -> str:
        return self._device_id

    # ------------------------------------------------------------------------------- streaming
    def subscribe(self, callback: Callable[[ArmState], None]) -> None:
        self._callbacks.append(callback)

    def _emit(self, st: ArmState) -> None:
        for cb in list(self._callbacks):
            cb(st)

    def _state(self, joints: np.ndarray, pose: tuple[float, ...], force: float, contact: bool) -> ArmState:
        f = -force * self.world.press_direction if contact else np.zeros(3)
        return ArmState(
            joints=tuple(float(q) for q in joints),
            pose=pose,  # type: ignore[arg-type]
            wrench=(float(f[0]), float(f[1]), float(f[2]), 0.0, 0.0, 0.0),
            in_contact=bool(contact),
            t_ns=self.world.clock.now_ns(),
        )

    def state(self) -> ArmState:
        w = self.world
        return self._state(w.joints, w.tool_pose, w.force_n, w.in_contact)

    def _stream_hold(self, t0_ns: int, seconds: float) -> np.ndarray | None:
        """The state stream while the arm holds still (a recording): one sample every 1/STREAM_HZ s of
        the hold, each the held state (the impedance controller keeps the force it reached). Returns
        None: the force stays the one the press reached (a force trace is what an arm with dynamics
        returns, :meth:`MujocoArm._stream_hold`)."""
        if not self._callbacks:
            return None
        st = self.state()
        n = int(seconds * STREAM_HZ + 1e-9)
        for k in range(1, n + 1):
            self._emit(st.replace(t_ns=t0_ns + int(round(k * 1e9 / STREAM_HZ))))
        return None

    # ----------------------------------------------------------------------------------- moves
    def _check_limits(self, v_max: float, w_max: float) -> tuple[float, float]:
        return positive("v_max", v_max, 0.5), positive("w_max", w_max, 3.2)

    def _plan_line(self, target: Sequence[float], retract: bool = False) -> list[np.ndarray]:
        """Joint waypoints along the straight line to ``target``, or a DeviceFault. A ``retract`` (the way
        off the patient) skips the table and wrist-singularity checks (:meth:`_check_line`)."""
        w = self.world
        start = w.tool_pose
        q_start = w.joints.copy()
        out = self._ik_line(start, target, q_start)
        if not retract:
            self._check_line(out, target, q_start)
        if w.segment_collides(np.asarray(start[:3]), np.asarray(target[:3])):
            raise arm_fault("the straight line to the target passes through the patient", "collision")
        if not retract:
            self._check_chest_piece(start, target)
        return out

    def _check_chest_piece(self, start: Pose7, target: Sequence[float]) -> None:
        """The chest piece (a sphere of ``TOOL_RADIUS_M`` behind the tool point) stays ``CHEST_PIECE_CLEARANCE_M``
        off the skin along the line, unless the line starts closer (leaving the skin); else "collision". The
        tool point's own line may clear the patient while a chord between two points 8 cm off a curved chest
        brings the chest piece to the skin (the MuJoCo cell met it at 93 N, BO-PLUS seed 0); the exam then
        goes home and approaches from there."""
        dist, _ = pose_distance(start, target)
        n = max(2, math.ceil(dist / 0.005))
        poses = np.asarray(interpolate_pose(start, target, np.arange(n + 1) / n), dtype=np.float64)
        z = Rotation.from_quat(poses[:, 3:]).as_matrix()[:, :, 2]
        gap = self.world.patient_distance(poses[:, :3] - TOOL_RADIUS_M * z) - TOOL_RADIUS_M
        i = int(np.argmin(gap))
        if gap[i] < CHEST_PIECE_CLEARANCE_M and gap[i] < gap[0] - 1e-4:
            raise arm_fault(
                f"the straight line to ({target[0]:.3f}, {target[1]:.3f}, {target[2]:.3f}) brings the chest piece "
                f"{max(gap[i], 0.0) * 1000:.0f} mm from the skin, {i / n:.0%} of the way (at least "
                f"{CHEST_PIECE_CLEARANCE_M * 1000:.0f} mm)",
                "collision",
            )

    def _ik_line(self, start: Pose7, target: Sequence[float], q_start: np.ndarray) -> list[np.ndarray]:
        """IK at waypoints every ``WAYPOINT_M`` / ``WAYPOINT_RAD`` along the line from ``start`` to
        ``target``, warm-started from ``q_start``; an unreachable waypoint is a DeviceFault."""
        try:
            dist, ang = pose_distance(start, target)
        except MotionError as e:
            raise arm_fault(str(e), "invalid_request") from None
        n = max(2, math.ceil(max(dist / WAYPOINT_M, ang / WAYPOINT_RAD)))
        fractions = np.arange(0, n + 1) / n
        poses = interpolate_pose(start, target, fractions)
        q = np.asarray(q_start, dtype=np.float64).copy()
        out: list[np.ndarray] = []
        for i in range(n):
            out.extend(self._solve_step(poses[i], poses[i + 1], q, SUBDIVISIONS, f"{i + 1}/{n}"))
            q = out[-1]
        return out

    def _check_line(self, qs: list[np.ndarray], target: Sequence[float], q_start: np.ndarray) -> None:
        """Every waypoint keeps every link but the base ``TABLE_CLEARANCE_M`` off the table the arm is
        mounted on, and wrist 2 ``WRIST_SINGULAR_MIN_RAD`` from its singularity; a line that breaks either
        is out of the arm's workspace ("unreachable", the arm unmoved), unless it starts worse off than it
        gets (a move out of such a pose); a retract (``_plan_line(retract=True)``, the way off the patient) is not checked. Seed 15 (BMI 32) of the MuJoCo study: a near-horizontal
        press low on the torso's side put wrist 1 into the table (its contact shook the force sensor
        between 0 and 30 N); a press started 2 degrees from the wrist singularity flipped the wrist."""
        if not qs:
            return
        q = np.asarray(qs)
        q0 = np.asarray(q_start, dtype=np.float64)[None]
        tool = self.world.kin.tool_length_m
        gap, link = table_clearance(q, tool)
        i = int(np.argmin(gap))
        if gap[i] < TABLE_CLEARANCE_M and gap[i] < float(table_clearance(q0, tool)[0][0]) - 1e-4:
            raise arm_fault(
                f"the line to ({target[0]:.3f}, {target[1]:.3f}, {target[2]:.3f}) takes the arm's "
                f"{LINK_NAMES[int(link[i])]} {gap[i] * 1000:.0f} mm from the table it is mounted on "
                f"(waypoint {i + 1}/{len(qs)}; at least {TABLE_CLEARANCE_M * 1000:.0f} mm)",
                "unreachable",
            )
        ws = wrist_singularity(q)
        i = int(np.argmin(ws))
        if ws[i] < WRIST_SINGULAR_MIN_RAD and ws[i] < float(wrist_singularity(q0)[0]) - 1e-4:
            raise arm_fault(
                f"the line to ({target[0]:.3f}, {target[1]:.3f}, {target[2]:.3f}) takes wrist 2 within "
                f"{math.degrees(ws[i]):.1f} deg of its singularity (waypoint {i + 1}/{len(qs)}; at least "
                f"{math.degrees(WRIST_SINGULAR_MIN_RAD):.1f} deg)",
                "unreachable",
            )

    def _solve_step(self, pa: Pose7, pb: Pose7, qa: np.ndarray, depth: int, where: str) -> list[np.ndarray]:
        """IK at ``pb`` warm-started at ``qa``; a big joint jump is bisected (a smooth path shrinks with
        the step, a configuration flip does not) up to ``depth`` times before it is a fault."""
        w = self.world
        r = w.kin.ik(matrix_from_pose(pb), qa)
        if not r.ok:
            raise arm_fault(
                f"pose ({pb[0]:.3f}, {pb[1]:.3f}, {pb[2]:.3f}) at waypoint {where} has no IK solution "
                f"(residual {r.pos_err_m * 1000:.1f} mm, {math.degrees(r.rot_err_rad):.1f} deg)",
                "unreachable",
            )
        if float(np.max(np.abs(r.joints - qa))) <= MAX_JOINT_JUMP:
            return [r.joints]
        if depth == 0:
            raise arm_fault(
                f"the line to ({pb[0]:.3f}, {pb[1]:.3f}, {pb[2]:.3f}) needs a configuration flip near waypoint {where}",
                "unreachable",
            )
        mid = interpolate_pose(pa, pb, 0.5)[0]
        first = self._solve_step(pa, mid, qa, depth - 1, where)
        return first + self._solve_step(mid, pb, first[-1], depth - 1, where)

    def _line_target(self, w: Any, req: MoveLinearRequest) -> tuple[Pose7, float, float]:
        """A linear move's checked target pose, its duration under the request's limits from ``w``'s tool
        pose, and the angular limit."""
        v_max, w_max = self._check_limits(req.v_max, req.w_max)
        try:
            target_t = matrix_from_pose(req.pose)
        except MotionError as e:
            raise arm_fault(str(e), "invalid_request") from None
        target = pose_from_matrix(target_t)
        return target, linear_move_duration(w.tool_pose, target, v_max, w_max), w_max

    def _home_target(self, w: Any, req: HomeRequest) -> tuple[np.ndarray, float]:
        """The home joints and the move's duration from ``w``'s pose under the request's limits."""
        v_max, w_max = self._check_limits(req.v_max, req.w_max)
        q_home = np.array(HOME_JOINTS)
        home_pose = pose_from_matrix(w.kin.fk(q_home))
        duration = max(
            linear_move_duration(w.tool_pose, home_pose, v_max, w_max),
            float(np.max(np.abs(q_home - w.joints))) / w_max,
        )
        return q_home, duration

    def _retract_target(self, w: Any, req: RetractRequest) -> tuple[np.ndarray, float, float, Pose7]:
        """A retract's checked direction, distance and speed, and its target pose from ``w``'s tool; a
        direction into the patient while in contact is refused."""
        d = unit("direction", req.direction)
        dist = positive("distance", req.distance, 0.5)
        speed = positive("speed", req.speed, 0.5)
        if w.in_contact and float(d @ w.press_direction) > 0.0:
            raise arm_fault(
                "retract direction points into the patient; retract along the outward normal",
                "invalid_request",
            )
        t = w.tool.copy()
        t[:3, 3] = t[:3, 3] + dist * d
        return d, dist, speed, pose_from_matrix(t)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        target, duration, _ = self._line_target(self.world, req)
        qs = self._plan_line(target)
        return self._finish_move(qs[-1], duration)

    def _finish_move(self, q: np.ndarray, duration: float) -> MoveResult:
        w = self.world
        w.set_tool(w.kin.fk(q), q)
        w.release_contact()
        w.advance(duration)
        st = self.state()
        self._emit(st)
        return MoveResult(ok=True, pose=st.pose, duration_s=float(duration), joints=st.joints)

    def home(self, req: HomeRequest) -> MoveResult:
        back, q_back, q_home, line_t, joint_t = self._home_plan(self.world, req)
        if back is None:
            return self._finish_move(q_home, joint_t)
        self._finish_move(q_back, line_t)
        r = self._finish_move(q_home, joint_t)
        return dataclasses.replace(r, duration_s=float(line_t + joint_t))

    def _sweep_gap(self, q0: np.ndarray, q1: np.ndarray, samples: int = 21) -> float:
        """The smallest gap (m) between the arm's links (capsules of ``LINK_RADII_M``, the tool's radius,
        from the shoulder on) and the patient along the joint-space line ``q0 -> q1``."""
        s = np.linspace(0.0, 1.0, samples)[:, None]
        pts = link_points(np.asarray(q0) + s * (np.asarray(q1) - np.asarray(q0)), self.world.kin.tool_length_m)[:, 1:]
        u = np.linspace(0.0, 1.0, 8)[None, None, :, None]
        seg = pts[:, :-1, None, :] + u * (pts[:, 1:, None, :] - pts[:, :-1, None, :])
        d = self.world.patient_distance(seg.reshape(-1, 3)).reshape(seg.shape[:3])
        radii = np.array((*LINK_RADII_M[1:], TOOL_RADIUS_M))
        return float((d - radii[None, :, None]).min())

    def _home_plan(
        self, w: Any, req: HomeRequest
    ) -> tuple[Pose7 | None, np.ndarray, np.ndarray, float, float]:
        """How ``home`` goes: the joint-space line to ``HOME_JOINTS``, unless that sweeps a link within
        ``HOME_CLEARANCE_M`` of the patient (from a low point on the torso's side the arm would swing
        through the chest: seed 0 at BMI 26 in the MuJoCo cell met the patient at 20 N); then first a
        straight line back towards the base, to ``HOME_BACKOFF_M`` in front of the patient's nearest point
        and up to home's height (else at the same height), checked as any line. Returns (the back-off pose or None, its joints, the home joints, the line's
        and the joint move's durations); a home that stays unsafe is refused ("collision", arm unmoved)."""
        q_home, duration = self._home_target(w, req)
        q0 = np.asarray(w.joints, dtype=np.float64)
        if self._sweep_gap(q0, q_home) >= HOME_CLEARANCE_M:
            return None, q0, q_home, 0.0, duration
        v_max, w_max = self._check_limits(req.v_max, req.w_max)
        x_clear = w.patient_front_x() - HOME_BACKOFF_M
        home_t = w.kin.fk(q_home)
        why = "going home would sweep the arm within 2 cm of the patient"
        tried: list[str] = []
        back: Pose7 | None = None
        q_back = q0
        # back towards the base and up to home's height, else back at the same height
        for z in (max(float(w.tool[2, 3]), float(home_t[2, 3])), float(w.tool[2, 3])):
            tool = w.tool.copy()
            tool[0, 3], tool[2, 3] = min(float(tool[0, 3]), x_clear), z
            cand = pose_from_matrix(tool)
            try:
                qc = self._plan_line(cand)[-1]
            except DeviceFault as e:
                tried.append(e.detail)
                continue
            if self._sweep_gap(qc, q_home) >= HOME_CLEARANCE_M:
                back, q_back = cand, qc
                break
            tried.append(f"from ({cand[0]:.3f}, {cand[1]:.3f}, {cand[2]:.3f}) too")
        if back is None:
            raise arm_fault(f"{why}, and no back-off clears it ({'; '.join(tried)})", "collision")
        line_t = linear_move_duration(w.tool_pose, back, v_max, w_max)
        home_pose = pose_from_matrix(w.kin.fk(q_home))
        joint_t = max(linear_move_duration(back, home_pose, v_max, w_max), float(np.max(np.abs(q_home - q_back))) / w_max)
        return back, q_back, q_home, line_t, joint_t

    def retract(self, req: RetractRequest) -> MoveResult:
        w = self.world
        d, dist, speed, target = self._retract_target(w, req)
        indent = w.indentation_m
        was_contact = w.in_contact
        press_dir = w.press_direction.copy()
        qs = self._plan_line(target, retract=True)
        w.set_tool(w.kin.fk(qs[-1]), qs[-1])
        w.release_contact()
        left = indent - dist * float(-d @ press_dir) if was_contact else 0.0
        if was_contact and left > 1e-5:
            w.in_contact = True
            w.indentation_m = left
            w.press_direction = press_dir
            w.force_n = w.patient.stiffness_n_per_m * left
        duration = dist / speed
        w.advance(duration)
        st = self.state()
        self._emit(st)
        return MoveResult(ok=True, pose=st.pose, duration_s=float(duration), joints=st.joints)

    def stop(self, req: StopRequest) -> Stopped:
        """Simulated motions complete within their call, so a stop finds the arm at rest."""
        return Stopped(pose=self.world.tool_pose, detail=f"stopped ({req.reason})")

    # ----------------------------------------------------------------------------------- press
    def _press_line(self, w: Any, d: np.ndarray, max_travel: float) -> tuple[np.ndarray, np.ndarray, Pose7, float, Any]:
        """The press's start (tool position, joints, pose), the distance along ``d`` to the skin (inf: none
        within reach) and the ray's hit on it (or None) in world ``w``. The whole press line, out to ``max_travel``, must be reachable
        before the arm moves: a press it could not finish (or retract from) is refused as "unreachable"
        with the arm where it was."""
        p0 = w.tool[:3, 3].copy()
        q0 = w.joints.copy()
        start_pose = w.tool_pose
        end = w.tool.copy()
        end[:3, 3] = p0 + max_travel * d
        self._check_line(self._ik_line(start_pose, pose_from_matrix(end), q0), pose_from_matrix(end)[:3], q0)
        back = 0.10
        hit = w.raycast(p0 - back * d, d, back + max_travel + 0.02)
        return p0, q0, start_pose, (hit.t - back if (hit is not None and hit.entering) else math.inf), hit

    def press(self, req: PressRequest) -> PressResult:
        w = self.world
        pr = self.params
        args = press_args(req)
        d, speed, f_target, f_limit, max_travel, hold_s = (
            args.direction, args.speed, args.force_target, args.force_limit, args.max_travel, args.hold_s,
        )
        p0, q0, start_pose, s, hit = self._press_line(w, d, max_travel)
        k_t = w.patient.stiffness_n_per_m
        c_t = w.patient.damping_n_s_per_m
        dt = 1.0 / pr.control_hz
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * pr.filter_hz))
        n_max = int(math.ceil((max_travel / speed + hold_s + pr.max_regulate_s + 1.0) * pr.control_hz))
        noise = self._rng.normal(0.0, pr.force_noise_n, size=n_max)
        x = v = xd = 0.0
        ff = 0.0
        f_true = 0.0
        law = PressLaw(pr, speed, f_target, f_limit, max_travel, hold_s, self.max_depth_m)
        reason = "max_travel"
        ts: list[float] = []
        fs: list[float] = []
        ds: list[float] = []
        stream_every = max(1, int(round(pr.control_hz / STREAM_HZ)))
        stream: list[tuple[float, float]] = []
        t = 0.0
        i = 0
        for i in range(n_max):
            t = (i + 1) * dt
            vd = law.velocity(ff)
            xd += vd * dt
            delta = x - s
            if delta > 0.0:
                law.touched = True
                f_true = max(0.0, k_t * delta + c_t * v)
            else:
                f_true = 0.0
            a = (pr.k * (xd - x) + pr.d * (vd - v) - f_true) / pr.mass_kg
            v += a * dt
            x += v * dt
            fm = f_true + float(noise[i])
            ff += alpha * (fm - ff)
            ts.append(t)
            fs.append(fm)
            ds.append(max(0.0, x - s))
            if i % stream_every == stream_every - 1:
                stream.append((x, f_true))
            why = law.end(t, dt, x, s, ff)
            if why is not None:
                reason = why
                break
        else:
            reason = law.out_of_steps()
        duration = t
        delta = x - s
        contact = delta > 0.0
        # final pose along the press line; joints by IK along the line from the start configuration
        tool = w.tool.copy()
        tool[:3, 3] = p0 + x * d
        q1 = self._ik_line(start_pose, pose_from_matrix(tool), q0)[-1] if abs(x) > 1e-6 else q0
        w.set_tool(tool, q1)
        w.release_contact()
        if contact:
            w.in_contact = True
            w.indentation_m = float(delta)
            w.force_n = float(max(0.0, k_t * delta))
            w.press_direction = d.copy()
            w.contact_point = p0 + s * d
            w.contact_normal = hit.normal.copy() if hit is not None else -d
        t_start_ns = w.clock.now_ns()
        w.advance(duration)
        if self._callbacks:
            x_end = x if abs(x) > 1e-9 else 1.0
            for j, (xs, fsd) in enumerate(stream):
                q = q0 + (xs / x_end) * (q1 - q0)
                pt = w.tool.copy()
                pt[:3, 3] = p0 + xs * d
                f = -fsd * d
                self._emit(
                    ArmState(
                        joints=tuple(float(a) for a in q),
                        pose=pose_from_matrix(pt),
                        wrench=(float(f[0]), float(f[1]), float(f[2]), 0.0, 0.0, 0.0),
                        in_contact=fsd > 0.0,
                        t_ns=t_start_ns + int(round((j + 1) * stream_every * dt * 1e9)),
                    )
                )
            self._emit(self.state())
        tt, tf, td = _decimate(np.asarray(ts), np.asarray(fs), np.asarray(ds))
        final_force = float(ff) if contact else 0.0
        return PressResult(
            contact=bool(contact),
            force_n=final_force,
            travel_m=float(x),
            duration_s=float(duration),
            pose=w.tool_pose,
            trace_t=tt,
            trace_force=tf,
            trace_depth=td,
            reason=reason,  # type: ignore[arg-type]
        )


def _decimate(t: np.ndarray, f: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block means of ``ceil(T / 2000)`` samples (keeps <= 2000 samples; averaging is the anti-alias)."""
    n = len(t)
    if n == 0:
        z = np.zeros(0, dtype=np.float32)
        return z, z.copy(), z.copy()
    k = max(1, math.ceil(n / MAX_TRACE))
    m = (n // k) * k
    parts = [block_means(a, MAX_TRACE).astype(np.float32) for a in (t, f, d)]
    if k > 1:  # time stamps: the last sample of each block (the block's end)
        tt = np.concatenate([t[k - 1 : m : k], t[-1:] if m < n else np.zeros(0)]).astype(np.float32)
        parts[0] = tt
    return parts[0], parts[1], parts[2]

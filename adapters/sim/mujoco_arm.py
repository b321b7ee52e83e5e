"""The UR5e of the MuJoCo cell (:class:`~auscultate.adapters.sim.mujoco_world.MujocoWorld`), torque-controlled.

Every motion is MuJoCo dynamics stepped at 500 Hz of simulated time (``TIMESTEP_S`` = 2 ms, one control
update per step), with the arm's joint torques clamped to the UR5e's limits:

* **Moves** (``move_linear``, ``retract``): the planner's checks first, exactly as
  :class:`~auscultate.adapters.sim.arm.SimArm` (IK along the line, configuration flips, collision
  with the patient: same faults, arm unmoved), then the straight Cartesian line at constant speed in
  ``T = max(d / v_max, angle / w_max)``: a reference configuration follows the line by damped
  least-squares differential IK on MuJoCo's Jacobian, and a computed-torque joint controller tracks it
  (``tau = M (Kp e + Kd e') + qfrc_bias``, ``Kp = 2500 s^-2``, ``Kd = 100 s^-1``; mass matrix and
  gravity/Coriolis from MuJoCo). ``home`` interpolates the joints to ``HOME_JOINTS`` in the same time
  as ``SimArm.home``.
* **Press**: an operational-space impedance controller at the tool point,
  ``tau = Jp^T F + Jr^T T + qfrc_bias``, with ``F`` a spring-damper to the reference: along the press
  direction ``K = 2000 N/m`` and damping ``2 * 0.9 * sqrt(K * Lambda)`` (``Lambda`` the arm's
  operational-space inertia along the press line, from MuJoCo's mass matrix), across it 4000 N/m, the
  orientation held at 150 N m/rad. The reference moves along the press line at ``speed`` until the
  sensed force reaches the target, then by the same integral force law as ``SimArm``
  (``v_d = k_f (F_target - F_f)``; the reference velocity slews at most 1 m/s^2, where ``SimArm``'s
  steps), and the press ends on the same conditions (settled within 0.15 N
  for 0.25 s and ``hold_s`` passed; ``force_limit``; ``max_travel``; ``no_contact``). The sensed force
  is the force sensor at the chest piece's weld (``MujocoWorld.sensor_force``) along the press line,
  plus the same N(0, 0.08 N) noise from the arm's stream, low-passed at 25 Hz.
* ``stop``: motions complete within their call, as in ``SimArm``.

Between device calls the physics is not stepped (a recording leaves the arm where the press settled;
its contact force is the one MuJoCo reported at the end of the press).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from auscultate.adapters.arm_checks import arm_fault, positive, unit
from auscultate.adapters.sim.arm import (
    MAX_JOINT_JUMP,
    STREAM_HZ,
    SUBDIVISIONS,
    WAYPOINT_M,
    WAYPOINT_RAD,
    ImpedanceParams,
    SimArm,
    _decimate,
)
from auscultate.adapters.sim.mujoco_world import TIMESTEP_S, TORQUE_LIMITS_NM, MujocoWorld
from auscultate.logs.messages import (
    ArmState,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PressRequest,
    PressResult,
    RetractRequest,
)
from auscultate.planning.kinematics import HOME_JOINTS, JOINT_LIMITS
from auscultate.planning.motion import (
    MotionError,
    Pose7,
    interpolate_pose,
    linear_move_duration,
    matrix_from_pose,
    pose_distance,
    pose_from_matrix,
)

__all__ = ["MujocoArm", "PressTelemetry"]

KP = 2500.0
KD = 100.0
K_LATERAL = 4000.0
K_ROT = 150.0
D_ROT = 6.0
IK_GAIN = 60.0
TAU_MAX = np.array(TORQUE_LIMITS_NM)
#: joint speed limit of retracts (rad/s; a move's limit is its w_max)
JOINT_SPEED_MAX = 1.0
#: the press reference's acceleration limit (m/s^2): no step in the commanded velocity, so no step in the damping force
REF_ACCEL = 1.0


def _rot_err(r_ref: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Rotation vector of ``r_ref r^T`` (base frame)."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r_ref @ r.T).ravel())
    if q[0] < 0:
        q = -q
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


class PressTelemetry:
    """What the last press did beyond its reply (for ``bench press``): full-rate trace, slip, torques."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.force: list[float] = []
        self.contact_xyz: list[np.ndarray] = []
        self.tau_frac_max = 0.0
        self.t_reach = math.nan


class MujocoArm(SimArm):
    """A UR5e in a :class:`MujocoWorld` (see the module docstring)."""

    def __init__(
        self, world: MujocoWorld, params: ImpedanceParams | None = None, device_id: str = "mujoco-ur5e"
    ) -> None:
        import mujoco

        super().__init__(world, params, device_id)
        if abs(self.params.control_hz - 1.0 / TIMESTEP_S) > 1e-6:
            raise ValueError(f"the MuJoCo cell controls at {1 / TIMESTEP_S:.0f} Hz (its time step)")
        self.mw = world
        self._ref = mujoco.MjData(world.model)
        self._jp = np.zeros((3, world.model.nv))
        self._jr = np.zeros((3, world.model.nv))
        self._mv = np.zeros(world.model.nv)
        self.telemetry = PressTelemetry()
        self.tau_frac_max = 0.0
        #: inverse effective mass (1/kg) of the chest piece along the press line, before the first touch
        self._inv_mass = 0.5
        #: the joint waypoints of the line the planner checked last, with their fractions of the line
        self._plan: list[tuple[float, np.ndarray]] | None = None
        self._pending: list[ArmState] = []

    # ---------------------------------------------------------------------------------- physics
    def _tip(self, data: object) -> tuple[np.ndarray, np.ndarray]:
        w = self.mw
        d = data
        return d.site_xpos[w.site_tip].copy(), d.site_xmat[w.site_tip].reshape(3, 3).copy()  # type: ignore[attr-defined]

    def _jac(self, data: object) -> tuple[np.ndarray, np.ndarray]:
        import mujoco

        mujoco.mj_jacSite(self.mw.model, data, self._jp, self._jr, self.mw.site_tip)
        return self._jp.copy(), self._jr.copy()

    def _apply(self, tau: np.ndarray) -> None:
        import mujoco

        d = self.mw.data
        t = np.clip(tau, -TAU_MAX, TAU_MAX)
        self.tau_frac_max = max(self.tau_frac_max, float(np.max(np.abs(t) / TAU_MAX)))
        d.ctrl[:] = t
        self.mw.place_patch()
        self.mw.tune_tissue(self._inv_mass)
        mujoco.mj_step(self.mw.model, d)
        self.mw.physics_steps += 1

    def _joint_torque(self, q_ref: np.ndarray, qd_ref: np.ndarray) -> np.ndarray:
        import mujoco

        d = self.mw.data
        acc = KP * (q_ref - d.qpos) + KD * (qd_ref - d.qvel)
        mujoco.mj_mulM(self.mw.model, d, self._mv, acc)
        return np.asarray(self._mv + d.qfrc_bias)

    def _sync_world(self) -> None:
        """Copy MuJoCo's state into the shared world: joints, tool pose, contact and force."""
        import mujoco

        w = self.mw
        mujoco.mj_forward(w.model, w.data)
        p, r = self._tip(w.data)
        tool = np.eye(4)
        tool[:3, :3] = r
        tool[:3, 3] = p
        press_dir = w.press_direction.copy()
        w.set_tool(tool, w.data.qpos.copy())
        w.release_contact()
        f, n, rmax = w.tissue_force()
        if f > 1e-6:
            w.in_contact = True
            w.force_n = float(f)
            w.indentation_m = float(rmax)
            w.press_direction = press_dir if float(press_dir @ press_dir) > 0.5 else -n
            w.contact_normal = n
            w.contact_point = self._contact_point()

    def _contact_point(self) -> np.ndarray:
        p = self.mw.contact_position()
        return p if p is not None else self.mw.data.site_xpos[self.mw.site_tip].copy()

    def _track_line(self, target: Pose7, duration: float, emit: bool = True) -> None:
        """Constant-speed Cartesian line from the arm's pose to ``target`` in ``duration``, along the joint
        waypoints the planner just checked (``self._plan``)."""
        import mujoco

        w = self.mw
        m = w.model
        ref = self._ref
        ref.qpos[:] = w.data.qpos
        mujoco.mj_kinematics(m, ref)
        mujoco.mj_comPos(m, ref)
        start = pose_from_matrix(self._pose_mat(ref))
        n = max(1, int(round(duration / TIMESTEP_S)))
        fr = np.arange(1, n + 1) / n
        poses = np.asarray(interpolate_pose(start, target, fr), dtype=np.float64)
        from scipy.spatial.transform import Rotation

        rots = Rotation.from_quat(poses[:, 3:]).as_matrix()
        s_m = matrix_from_pose(start)
        t_m = matrix_from_pose(target)
        v = (t_m[:3, 3] - s_m[:3, 3]) / (n * TIMESTEP_S)
        wv = _rot_err(t_m[:3, :3], s_m[:3, :3]) / (n * TIMESTEP_S)
        vel = np.concatenate([v, wv])
        t0 = w.clock.now_ns()
        stream_every = max(1, int(round(1.0 / (TIMESTEP_S * STREAM_HZ))))
        states: list[ArmState] = []
        plan = getattr(self, "_plan", None) or [(0.0, ref.qpos.copy()), (1.0, ref.qpos.copy())]
        pf = np.array([f for f, _ in plan])
        pq = np.array([q for _, q in plan])
        pq[0] = w.data.qpos  # the line starts where the arm is
        self._plan = None
        reg = 1e-6 * np.eye(m.nv)
        e = np.empty(6)
        q_prev = pq[0].copy()
        for i in range(n):
            # the planner's waypoints, interpolated, then one Newton step onto the straight line
            f = fr[i]
            k = min(int(np.searchsorted(pf, f, side="right")) - 1, len(pf) - 2)
            u = (f - pf[k]) / max(pf[k + 1] - pf[k], 1e-12)
            q_lin = pq[k] + min(max(u, 0.0), 1.0) * (pq[k + 1] - pq[k])
            ref.qpos[:] = q_lin
            mujoco.mj_kinematics(m, ref)
            p, r = self._tip(ref)
            e[:3] = poses[i, :3] - p
            e[3:] = _rot_err(rots[i], r)
            jp, jr = self._jac(ref)
            j = np.vstack([jp, jr])
            q_ref = q_lin + np.linalg.solve(j.T @ j + reg, j.T @ e)
            qd = (q_ref - q_prev) / TIMESTEP_S if i > 0 else np.linalg.solve(j.T @ j + reg, j.T @ vel)
            q_prev = q_ref
            self._apply(self._joint_torque(q_ref, qd))
            if emit and self._callbacks and i % stream_every == stream_every - 1:
                states.append(self._live_state(t0 + int(round((i + 1) * TIMESTEP_S * 1e9))))
        self._emit_all(states)

    def _track_joints(self, q_goal: np.ndarray, duration: float) -> None:
        w = self.mw
        q0 = w.data.qpos.copy()
        n = max(1, int(round(duration / TIMESTEP_S)))
        qd = (q_goal - q0) / max(duration, TIMESTEP_S)
        t0 = w.clock.now_ns()
        stream_every = max(1, int(round(1.0 / (TIMESTEP_S * STREAM_HZ))))
        states: list[ArmState] = []
        for i in range(n):
            s = (i + 1) / n
            self._apply(self._joint_torque(q0 + s * (q_goal - q0), qd if i < n - 1 else 0.5 * qd))
            if self._callbacks and i % stream_every == stream_every - 1:
                states.append(self._live_state(t0 + int(round((i + 1) * TIMESTEP_S * 1e9))))
        self._emit_all(states)

    def _pose_mat(self, data: object) -> np.ndarray:
        p, r = self._tip(data)
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = p
        return t

    def _live_state(self, t_ns: int) -> ArmState:
        w = self.mw
        f = w.sensor_force()
        touching = w.tissue_contact() >= 0
        return ArmState(
            joints=tuple(float(q) for q in w.data.qpos),
            pose=pose_from_matrix(self._pose_mat(w.data)),
            wrench=(float(f[0]), float(f[1]), float(f[2]), 0.0, 0.0, 0.0),
            in_contact=touching,
            t_ns=int(t_ns),
        )

    def _emit_all(self, states: list[ArmState]) -> None:
        self._pending = states

    def _flush(self) -> None:
        for st in getattr(self, "_pending", []):
            self._emit(st)
        self._pending = []

    def state(self) -> ArmState:
        w = self.mw
        f = w.sensor_force() if w.in_contact else np.zeros(3)
        return ArmState(
            joints=tuple(float(q) for q in w.joints),
            pose=w.tool_pose,
            wrench=(float(f[0]), float(f[1]), float(f[2]), 0.0, 0.0, 0.0),
            in_contact=bool(w.in_contact),
            t_ns=w.clock.now_ns(),
        )

    def _done(self, duration: float) -> MoveResult:
        w = self.mw
        self._sync_world()
        w.advance(duration)
        self._flush()
        st = self.state()
        self._emit(st)
        return MoveResult(ok=True, pose=st.pose, duration_s=float(duration), joints=st.joints)

    # ----------------------------------------------------------------------------------- moves
    def _ik_line(self, start: Pose7, target: Sequence[float], q_start: np.ndarray) -> list[np.ndarray]:
        """The planner's line check (the same waypoints, bisection and faults as ``SimArm``), warm-started
        from the arm's joints clipped into the planner's limits (MuJoCo's joint limits are soft: a joint
        held at its limit can sit a hair past it). Keeps the waypoints with their fractions of the line
        (``self._plan``): the moves track them."""
        lo = np.array([a for a, _ in JOINT_LIMITS])
        hi = np.array([b for _, b in JOINT_LIMITS])
        q = np.clip(np.asarray(q_start, dtype=np.float64), lo + 1e-9, hi - 1e-9)
        try:
            dist, ang = pose_distance(start, target)
        except MotionError as e:
            raise arm_fault(str(e), "invalid_request") from None
        n = max(2, math.ceil(max(dist / WAYPOINT_M, ang / WAYPOINT_RAD)))
        fractions = np.arange(0, n + 1) / n
        poses = interpolate_pose(start, target, fractions)
        plan: list[tuple[float, np.ndarray]] = [(0.0, q.copy())]
        for i in range(n):
            plan.extend(self._step_f(start, target, fractions[i], fractions[i + 1], poses[i], poses[i + 1], q,
                                     SUBDIVISIONS, f"{i + 1}/{n}"))
            q = plan[-1][1]
        self._plan = plan
        return [qq for _, qq in plan[1:]]

    def _step_f(self, start: Pose7, target: Sequence[float], fa: float, fb: float, pa: Pose7, pb: Pose7,
                qa: np.ndarray, depth: int, where: str) -> list[tuple[float, np.ndarray]]:
        """``SimArm._solve_step`` with the line fraction of each waypoint."""
        r = self.world.kin.ik(matrix_from_pose(pb), qa)
        if not r.ok:
            raise arm_fault(
                f"pose ({pb[0]:.3f}, {pb[1]:.3f}, {pb[2]:.3f}) at waypoint {where} has no IK solution "
                f"(residual {r.pos_err_m * 1000:.1f} mm, {math.degrees(r.rot_err_rad):.1f} deg)",
                "unreachable",
            )
        if float(np.max(np.abs(r.joints - qa))) <= MAX_JOINT_JUMP:
            return [(fb, r.joints)]
        if depth == 0:
            raise arm_fault(
                f"the line to ({pb[0]:.3f}, {pb[1]:.3f}, {pb[2]:.3f}) needs a configuration flip near waypoint {where}",
                "unreachable",
            )
        fm = 0.5 * (fa + fb)
        mid = interpolate_pose(start, target, fm)[0]
        first = self._step_f(start, target, fa, fm, pa, mid, qa, depth - 1, where)
        return first + self._step_f(start, target, fm, fb, mid, pb, first[-1][1], depth - 1, where)

    def _check_joint_speed(self, duration: float, limit: float) -> None:
        """A line whose joint waypoints need a joint faster than ``limit`` rad/s (a wrist turning over
        near its singularity) is refused as ``unreachable`` before moving: the kinematic arm would follow
        it, a torque-limited one cannot."""
        plan = getattr(self, "_plan", None)
        if not plan or duration <= 0:
            return
        f = np.array([a for a, _ in plan])
        q = np.array([b for _, b in plan])
        df = np.diff(f) * duration
        rate = np.max(np.abs(np.diff(q, axis=0)), axis=1) / np.maximum(df, 1e-9)
        worst = float(rate.max(initial=0.0))
        if worst > limit:
            raise arm_fault(
                f"the line needs a joint speed of {worst:.2f} rad/s (limit {limit:.2f}): a configuration change "
                "near a wrist singularity", "unreachable",
            )

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        v_max, w_max = self._check_limits(req.v_max, req.w_max)
        try:
            target_t = matrix_from_pose(req.pose)
        except MotionError as e:
            raise arm_fault(str(e), "invalid_request") from None
        target = pose_from_matrix(target_t)
        duration = linear_move_duration(self.world.tool_pose, target, v_max, w_max)
        self._plan_line(target)  # the planner's faults (unreachable, flip, collision): the arm stays
        self._check_joint_speed(duration, w_max)
        self._track_line(target, duration)
        return self._done(duration)

    def home(self, req: HomeRequest) -> MoveResult:
        v_max, w_max = self._check_limits(req.v_max, req.w_max)
        w = self.mw
        q_home = np.array(HOME_JOINTS)
        home_pose = pose_from_matrix(w.kin.fk(q_home))
        duration = max(
            linear_move_duration(w.tool_pose, home_pose, v_max, w_max),
            float(np.max(np.abs(q_home - w.joints))) / w_max,
        )
        self._track_joints(q_home, duration)
        return self._done(duration)

    def retract(self, req: RetractRequest) -> MoveResult:
        w = self.mw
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
        target = pose_from_matrix(t)
        self._plan_line(target)
        duration = dist / speed
        self._check_joint_speed(duration, JOINT_SPEED_MAX)
        self._track_line(target, duration)
        return self._done(duration)

    # ----------------------------------------------------------------------------------- press
    def press(self, req: PressRequest) -> PressResult:
        import mujoco

        w = self.mw
        m = w.model
        dat = w.data
        pr = self.params
        d = unit("direction", req.direction)
        speed = positive("speed", req.speed, 0.25)
        f_target = positive("force_target", req.force_target, 100.0)
        f_limit = positive("force_limit", req.force_limit, 200.0)
        max_travel = positive("max_travel", req.max_travel, 0.5)
        hold_s = float(req.hold_s)
        if not (math.isfinite(hold_s) and 0.0 <= hold_s <= 60.0):
            raise arm_fault(f"hold_s={req.hold_s!r} must be in [0, 60]", "invalid_request")
        p0 = w.tool[:3, 3].copy()
        q0 = w.joints.copy()
        start_pose = w.tool_pose
        end = w.tool.copy()
        end[:3, 3] = p0 + max_travel * d
        self._ik_line(start_pose, pose_from_matrix(end), q0)  # reachability, as SimArm
        back = 0.10
        hit = w.raycast(p0 - back * d, d, back + max_travel + 0.02)
        s = hit.t - back if (hit is not None and hit.entering) else math.inf
        dt = TIMESTEP_S
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * pr.filter_hz))
        n_max = int(math.ceil((max_travel / speed + hold_s + pr.max_regulate_s + 1.0) * pr.control_hz))
        noise = self._rng.normal(0.0, pr.force_noise_n, size=n_max)
        mujoco.mj_forward(m, dat)
        p_start, r0 = self._tip(dat)
        # operational-space inertia along the press line, for the damping
        jp, jr = self._jac(dat)
        minv_j = np.zeros((3, m.nv))
        mujoco.mj_solveM(m, dat, minv_j, np.ascontiguousarray(jp))
        lam_inv = jp @ minv_j.T
        lam_d = 1.0 / max(float(d @ lam_inv @ d), 1e-9)
        self._inv_mass = 1.0 / lam_d
        k_n = pr.k
        d_n = 2.0 * 0.9 * math.sqrt(k_n * lam_d)
        d_t = 2.0 * 0.9 * math.sqrt(K_LATERAL * lam_d)
        tel = PressTelemetry()
        self.telemetry = tel
        xd = 0.0
        vd_prev = speed
        ff = 0.0
        regulate = False
        t_reach = 0.0
        settled = 0.0
        touched = False
        reason = "max_travel"
        ts: list[float] = []
        fs: list[float] = []
        ds: list[float] = []
        stream_every = max(1, int(round(pr.control_hz / STREAM_HZ)))
        states: list[ArmState] = []
        t_ns0 = w.clock.now_ns()
        max_depth = self.max_depth_m
        self.tau_frac_max = 0.0
        t = 0.0
        x = 0.0
        for i in range(n_max):
            t = (i + 1) * dt
            vd_cmd = max(-speed, min(speed, pr.force_gain * (f_target - ff))) if regulate else speed
            vd = vd_prev + max(-REF_ACCEL * dt, min(REF_ACCEL * dt, vd_cmd - vd_prev))
            vd_prev = vd
            xd += vd * dt
            p, r = self._tip(dat)
            jp, jr = self._jac(dat)
            v = jp @ dat.qvel
            om = jr @ dat.qvel
            e = (p_start + xd * d) - p
            en = float(e @ d)
            et = e - en * d
            vn = float(v @ d)
            vt = v - vn * d
            force = k_n * en * d + K_LATERAL * et + d_n * (vd - vn) * d - d_t * vt
            torque = K_ROT * _rot_err(r0, r) - D_ROT * om
            self._apply(jp.T @ force + jr.T @ torque + dat.qfrc_bias)
            x = float((dat.site_xpos[w.site_tip] - p0) @ d)
            f_skin = w.sensor_force()
            f_true = float(-f_skin @ d)
            ci = w.tissue_contact()
            if ci >= 0:
                touched = True
            fm = f_true + float(noise[i])
            ff += alpha * (fm - ff)
            depth = max(0.0, -float(dat.contact[ci].dist)) if ci >= 0 else 0.0
            ts.append(t)
            fs.append(fm)
            ds.append(depth)
            tel.t.append(t)
            tel.force.append(f_true)
            if ci >= 0:
                tel.contact_xyz.append(np.array(dat.contact[ci].pos))
            if self._callbacks and i % stream_every == stream_every - 1:
                states.append(self._live_state(t_ns0 + int(round((i + 1) * dt * 1e9))))
            if ff > f_limit:
                reason = "force_limit"
                break
            if max_depth is not None and x - s >= max_depth:
                reason = "max_travel"
                break
            if not regulate:
                if ff >= f_target:
                    regulate = True
                    t_reach = t
                    tel.t_reach = t
                elif x >= max_travel:
                    reason = "max_travel" if touched else "no_contact"
                    break
            else:
                settled = settled + dt if abs(ff - f_target) <= pr.settle_band_n else 0.0
                if (settled >= pr.settle_s and t - t_reach >= hold_s) or t - t_reach > hold_s + pr.max_regulate_s:
                    reason = "reached"
                    break
        else:
            reason = "max_travel" if touched else "no_contact"
        tel.tau_frac_max = self.tau_frac_max
        duration = t
        w.press_direction = d.copy()
        self._sync_world()
        contact = w.in_contact
        if not contact:
            w.press_direction = np.zeros(3)
        w.advance(duration)
        self._pending = states
        self._flush()
        self._emit(self.state())
        del q0
        tt, tf, td = _decimate(np.asarray(ts), np.asarray(fs), np.asarray(ds))
        return PressResult(
            contact=bool(contact),
            force_n=float(ff) if contact else 0.0,
            travel_m=float(x),
            duration_s=float(duration),
            pose=w.tool_pose,
            trace_t=tt,
            trace_force=tf,
            trace_depth=td,
            reason=reason,  # type: ignore[arg-type]
        )


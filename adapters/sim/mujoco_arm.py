"""The UR5e of the MuJoCo cell (:class:`~auscultate.adapters.sim.mujoco_world.MujocoWorld`), torque-controlled.

Every motion is MuJoCo dynamics stepped at 500 Hz of simulated time (``TIMESTEP_S`` = 2 ms, one control
update per step), with the arm's joint torques clamped to the UR5e's limits:

* **Moves** (``move_linear``, ``retract``): the planner's checks first, exactly as
  :class:`~auscultate.adapters.sim.arm.SimArm` (IK along the line, configuration flips, collision
  with the patient: same faults, arm unmoved), then the straight Cartesian line at constant speed in
  ``T = max(d / v_max, angle / w_max)``: a reference configuration follows the line by damped
  least-squares differential IK on the chain's Jacobian (computed for the whole line before moving: it
  depends on the plan only; :func:`chain_fk_jac` is the MJCF's chain, equal to MuJoCo's ``mj_jacSite``),
  and a computed-torque joint controller tracks it
  (``tau = M (Kp e + Kd e') + qfrc_bias``, ``Kp = 2500 s^-2``, ``Kd = 100 s^-1``; mass matrix and
  gravity/Coriolis from MuJoCo). A retract whose line turns a wrist faster than ``JOINT_SPEED_MAX``
  (near its singularity) is slowed until it does not (at most ``RETRACT_SLOWDOWN_MAX`` times), not
  refused: it is the way off the patient. ``home`` interpolates the joints to ``HOME_JOINTS`` in the same time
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

* **Hold**: a recording after a press that ended in contact runs the press's controller on for the
  recording's length, holding the force target (:meth:`MujocoArm._stream_hold`): the stethoscope hears
  the contact force MuJoCo reports at every 20 ms of it, and the state stream carries the sensor.

Otherwise the physics is not stepped between device calls (the arm rests where its last motion ended).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from auscultate.adapters.arm_checks import arm_fault, press_args
from auscultate.adapters.sim import mujoco_control as mc
from auscultate.adapters.sim.arm import (
    MAX_JOINT_JUMP,
    STREAM_HZ,
    SUBDIVISIONS,
    WAYPOINT_M,
    WAYPOINT_RAD,
    ImpedanceParams,
    PressLaw,
    SimArm,
    _decimate,
)
from auscultate.adapters.sim.mujoco_world import (
    CHEST_PIECE_KG,
    SENSOR_SIGN,
    TIMESTEP_S,
    TORQUE_LIMITS_NM,
    MujocoWorld,
)
from auscultate.logs.messages import (
    ArmState,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PressRequest,
    PressResult,
    RetractRequest,
)
from auscultate.planning.kinematics import JOINT_LIMITS
from auscultate.planning.motion import (
    MotionError,
    Pose7,
    interpolate_pose,
    matrix_from_pose,
    pose_distance,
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
#: a retract that needs a joint faster than JOINT_SPEED_MAX is slowed down, by at most this factor
RETRACT_SLOWDOWN_MAX = 10.0
#: a retract, the way off the patient, may be slowed this many times more than a move (seed 14, BMI 31:
#: a retract that needed 13.5 rad/s was refused at 10x, leaving the chest piece on the patient)
RETRACT_EXTRA_SLOWDOWN = 4.0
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


def _pose7(p: np.ndarray, r: np.ndarray) -> Pose7:
    """``pose_from_matrix`` of a position and rotation matrix (quaternion with qw >= 0), by MuJoCo."""
    import mujoco

    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r).ravel())
    if q[0] < 0:
        q = -q
    return (float(p[0]), float(p[1]), float(p[2]), float(q[1]), float(q[2]), float(q[3]), float(q[0]))


def chain_fk_jac(q: np.ndarray, tool_length_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The cell's kinematic chain for a batch of configurations ``q`` (n, 6), in numpy: the tool point's
    position (n, 3) and rotation (n, 3, 3), and its Jacobian (n, 3, 6) linear and (n, 3, 6) angular.

    The same chain as the MJCF (one body per DH row at the previous row's ``(a, 0, d)``, turned by the
    previous ``alpha`` about x, hinge about its z; the tip ``tool_length_m`` along the flange's z), so it
    equals MuJoCo's ``site_xpos`` / ``mj_jacSite`` of the tip to rounding (tested)."""
    from auscultate.planning.kinematics import chain_frames

    origins_all, axes, x, y, z = chain_frames(q)
    o = origins_all[:, 6]
    origins = origins_all[:, :6]
    p = o + tool_length_m * z
    r = np.stack([x, y, z], axis=2)
    jp = np.cross(axes, p[:, None, :] - origins).transpose(0, 2, 1)
    jr = axes.transpose(0, 2, 1)
    return p, r, jp, jr


class PressTelemetry:
    """What the last press did beyond its reply (for ``bench press``): full-rate trace, slip, torques."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.force: list[float] = []
        self.contact_xyz: list[np.ndarray] = []
        self.tau_frac_max = 0.0
        self.t_reach = math.nan


class _Impedance:
    """The press's operational-space impedance controller (module docstring, "Press"): its reference along
    the press line, gains, filtered force and work buffers. A press creates it; when the press ends in
    contact the arm keeps it, and a recording that follows runs it on (:meth:`MujocoArm._stream_hold`),
    so the force held during a recording is MuJoCo's, step by step."""

    def __init__(self, arm: MujocoArm, d: np.ndarray, law: PressLaw) -> None:
        import mujoco

        w = arm.mw
        m, dat = w.model, w.data
        pr = arm.params
        self.arm, self.law = arm, law
        self.d = np.asarray(d, dtype=np.float64)
        dt = TIMESTEP_S
        self.alpha = dt / (dt + 1.0 / (2.0 * math.pi * pr.filter_hz))
        mujoco.mj_forward(m, dat)
        self.p_start, self.r0 = arm._tip(dat)
        # operational-space inertia along the press line, for the damping
        jp, _ = arm._jac(dat)
        minv_j = np.zeros((3, m.nv))
        mujoco.mj_solveM(m, dat, minv_j, np.ascontiguousarray(jp))
        lam_inv = jp @ minv_j.T
        lam_d = 1.0 / max(float(self.d @ lam_inv @ self.d), 1e-9)
        arm._inv_mass = 1.0 / lam_d
        self.k_n = pr.k
        self.d_n = 2.0 * 0.9 * math.sqrt(self.k_n * lam_d)
        self.d_t = 2.0 * 0.9 * math.sqrt(K_LATERAL * lam_d)
        # views of MuJoCo's state (its buffers are fixed for the life of the MjData) and work buffers
        site = w.site_tip
        self.tip_p = dat.site_xpos[site]
        self.tip_r = dat.site_xmat[site].reshape(3, 3)
        self.ft_r = dat.site_xmat[w.site_ft].reshape(3, 3)
        self.ft_f = dat.sensordata[w.sensor_adr : w.sensor_adr + 3]
        self.g_d = float((-CHEST_PIECE_KG * m.opt.gravity) @ self.d)
        if m.nv != 6:
            raise ValueError(f"the press controller is written for a 6-joint arm, the model has {m.nv}")
        self.jac = np.zeros((6, m.nv))
        self.jp, self.jr = self.jac[:3], self.jac[3:]
        self.dl = tuple(float(x) for x in self.d)
        self.qvel, self.bias, self.ctrl = dat.qvel, dat.qfrc_bias, dat.ctrl
        prm = np.zeros(mc.N_PRM)
        prm[mc.P_D : mc.P_D + 3] = self.d
        prm[mc.P_START : mc.P_START + 3] = self.p_start
        prm[mc.P_R0 : mc.P_R0 + 9] = self.r0.ravel()
        prm[mc.P_KN], prm[mc.P_DN], prm[mc.P_DT], prm[mc.P_KL] = self.k_n, self.d_n, self.d_t, K_LATERAL
        prm[mc.P_KROT], prm[mc.P_DROT], prm[mc.P_ACC], prm[mc.P_DTS] = K_ROT, D_ROT, REF_ACCEL * dt, dt
        prm[mc.P_SPEED], prm[mc.P_GAIN], prm[mc.P_FT] = law.speed, pr.force_gain, law.f_target
        prm[mc.P_SIGN], prm[mc.P_GD], prm[mc.P_ALPHA] = SENSOR_SIGN, self.g_d, self.alpha
        self.prm = prm
        #: reference travel, reference velocity, filtered force, largest torque fraction (mujoco_control.S_*)
        self.st = np.array([0.0, law.speed, 0.0, 0.0])
        self.ci = w.tissue_contact()

    @property
    def ff(self) -> float:
        """The filtered sensed force (N)."""
        return float(self.st[mc.S_FF])

    @property
    def tau_frac(self) -> float:
        """The largest joint torque as a fraction of its limit since this controller started."""
        return float(self.st[mc.S_FRAC])

    def step(self, noise: float) -> float:
        """One control update and one MuJoCo step; returns the sensor's force on the chest piece along the
        press line (N, noise-free) and updates the filtered measured force ``ff`` (with ``noise``) and
        the tissue contact's index ``ci``. The arithmetic is compiled (:mod:`mujoco_control`): this runs
        500 times per simulated second."""
        import mujoco

        w = self.arm.mw
        m, dat = w.model, w.data
        mujoco.mj_jacSite(m, dat, self.jp, self.jr, w.site_tip)
        mc.impedance_torque(self.jac, self.qvel, self.tip_p, self.tip_r, self.bias, self.ctrl, TAU_MAX,
                            self.prm, self.st, self.law.regulate)
        w.place_patch()
        w.tune_tissue(self.arm._inv_mass, self.ci)
        mujoco.mj_step(m, dat)
        w.physics_steps += 1
        f_true: float = mc.sensed_force(self.ft_r, self.ft_f, self.prm, self.st, noise)
        self.ci = w.tissue_contact()
        return f_true


class MujocoArm(SimArm):
    """A UR5e in a :class:`MujocoWorld` (see the module docstring)."""

    def __init__(
        self, world: MujocoWorld, params: ImpedanceParams | None = None, device_id: str = "mujoco-ur5e"
    ) -> None:

        super().__init__(world, params, device_id)
        if abs(self.params.control_hz - 1.0 / TIMESTEP_S) > 1e-6:
            raise ValueError(f"the MuJoCo cell controls at {1 / TIMESTEP_S:.0f} Hz (its time step)")
        self.mw = world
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
        self._ctrl = world.data.ctrl
        self._zero6 = np.zeros(world.model.nv)
        #: the impedance controller of the last press while the chest piece is still pressed (None after any move)
        self._ctl: _Impedance | None = None

    # ---------------------------------------------------------------------------------- physics
    def _tip(self, data: object) -> tuple[np.ndarray, np.ndarray]:
        w = self.mw
        d = data
        return d.site_xpos[w.site_tip].copy(), d.site_xmat[w.site_tip].reshape(3, 3).copy()  # type: ignore[attr-defined]

    def _jac(self, data: object) -> tuple[np.ndarray, np.ndarray]:
        import mujoco

        mujoco.mj_jacSite(self.mw.model, data, self._jp, self._jr, self.mw.site_tip)
        return self._jp.copy(), self._jr.copy()

    def _apply(self, tau: np.ndarray, bias: np.ndarray | None = None) -> None:
        """One control update and one MuJoCo step: the joint torques ``tau`` (plus ``bias``) clamped to the
        limits (compiled: :func:`mujoco_control.clamp_torque`)."""
        import mujoco

        w = self.mw
        d = w.data
        frac = mc.clamp_torque(tau, self._zero6 if bias is None else bias, self._ctrl, TAU_MAX)
        if frac > self.tau_frac_max:
            self.tau_frac_max = frac
        w.place_patch()
        w.tune_tissue(self._inv_mass)
        mujoco.mj_step(w.model, d)
        w.physics_steps += 1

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
        waypoints the planner just checked (``self._plan``).

        The reference depends on the plan and the line only (not on the arm's state), so it is computed
        for every step at once (:func:`chain_fk_jac`, the MJCF's own chain); the loop is the 500 Hz
        joint controller on MuJoCo's state."""
        import mujoco
        from scipy.spatial.transform import Rotation

        w = self.mw
        m = w.model
        d = w.data
        p0, r0 = chain_fk_jac(d.qpos[None], w.kin.tool_length_m)[:2]
        start = _pose7(p0[0], r0[0])
        n = max(1, int(round(duration / TIMESTEP_S)))
        fr = np.arange(1, n + 1) / n
        poses = np.asarray(interpolate_pose(start, target, fr), dtype=np.float64)
        rots = Rotation.from_quat(poses[:, 3:]).as_matrix()
        s_m = matrix_from_pose(start)
        t_m = matrix_from_pose(target)
        v = (t_m[:3, 3] - s_m[:3, 3]) / (n * TIMESTEP_S)
        wv = _rot_err(t_m[:3, :3], s_m[:3, :3]) / (n * TIMESTEP_S)
        vel = np.concatenate([v, wv])
        t0 = w.clock.now_ns()
        stream_every = max(1, int(round(1.0 / (TIMESTEP_S * STREAM_HZ))))
        states: list[ArmState] = []
        plan = getattr(self, "_plan", None) or [(0.0, d.qpos.copy()), (1.0, d.qpos.copy())]
        pf = np.array([f for f, _ in plan])
        pq = np.array([q for _, q in plan])
        pq[0] = d.qpos  # the line starts where the arm is
        self._plan = None
        # the planner's waypoints, interpolated, then one Newton step onto the straight line
        k = np.minimum(np.searchsorted(pf, fr, side="right") - 1, len(pf) - 2)
        u = np.clip((fr - pf[k]) / np.maximum(pf[k + 1] - pf[k], 1e-12), 0.0, 1.0)
        q_lin = pq[k] + u[:, None] * (pq[k + 1] - pq[k])
        p, r, jp, jr = chain_fk_jac(q_lin, w.kin.tool_length_m)
        e = np.concatenate([poses[:, :3] - p, Rotation.from_matrix(rots @ r.transpose(0, 2, 1)).as_rotvec()], axis=1)
        j = np.concatenate([jp, jr], axis=1)
        jt = j.transpose(0, 2, 1)
        a_m = jt @ j + 1e-6 * np.eye(m.nv)
        q_ref = q_lin + np.linalg.solve(a_m, (jt @ e[:, :, None]))[:, :, 0]
        qd_ref = np.empty_like(q_ref)
        qd_ref[1:] = (q_ref[1:] - q_ref[:-1]) / TIMESTEP_S
        qd_ref[0] = np.linalg.solve(a_m[0], jt[0] @ vel)
        qpos, qvel, bias, mv = d.qpos, d.qvel, d.qfrc_bias, self._mv
        callbacks = emit and bool(self._callbacks)
        acc = np.empty(m.nv)
        for i in range(n):
            mc.joint_acc(q_ref[i], qd_ref[i], qpos, qvel, KP, KD, acc)
            mujoco.mj_mulM(m, d, mv, acc)
            self._apply(mv, bias)
            if callbacks and i % stream_every == stream_every - 1:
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
            joints=tuple(w.data.qpos.tolist()),
            pose=_pose7(w.data.site_xpos[w.site_tip], w.data.site_xmat[w.site_tip]),
            wrench=(float(f[0]), float(f[1]), float(f[2]), 0.0, 0.0, 0.0),
            in_contact=touching,
            t_ns=int(t_ns),
        )

    def _stream_hold(self, t0_ns: int, seconds: float) -> np.ndarray | None:
        """A recording while the chest piece is pressed: the press's impedance controller runs on for
        ``seconds`` (500 Hz, holding the force target), the state stream carries MuJoCo's sensor at
        ``STREAM_HZ``, and the contact's normal force as MuJoCo reports it (``mj_contactForce``, N, 0 without
        contact) is returned at ``STREAM_HZ`` for the stethoscope. Not pressed (no press since the last
        move), the arm holds still and the held state is streamed, as ``SimArm``."""
        import mujoco

        ctl = self._ctl
        if ctl is None:
            return super()._stream_hold(t0_ns, seconds)
        w = self.mw
        m, dat = w.model, w.data
        n = int(round(seconds / TIMESTEP_S))
        every = max(1, int(round(1.0 / (TIMESTEP_S * STREAM_HZ))))
        noise = self._rng.normal(0.0, self.params.force_noise_n, size=n).tolist()
        forces = np.zeros(n // every)
        f6 = np.zeros(6)
        states: list[ArmState] = []
        callbacks = bool(self._callbacks)
        for i in range(n):
            ctl.step(noise[i])
            if i % every == every - 1:
                k = i // every
                if ctl.ci >= 0:
                    mujoco.mj_contactForce(m, dat, ctl.ci, f6)
                    forces[k] = f6[0]
                if callbacks:
                    states.append(self._live_state(t0_ns + int(round((i + 1) * TIMESTEP_S * 1e9))))
        self.tau_frac_max = max(self.tau_frac_max, ctl.tau_frac)
        self._sync_world()
        self._pending = states
        self._flush()
        return forces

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
        self._ctl = None  # moved: the press is over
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

    def _min_duration(self, limit: float) -> float:
        """The shortest time in which the checked line (``self._plan``) keeps every joint within ``limit`` rad/s."""
        plan = getattr(self, "_plan", None)
        if not plan:
            return 0.0
        f = np.array([a for a, _ in plan])
        q = np.array([b for _, b in plan])
        need = np.max(np.abs(np.diff(q, axis=0)), axis=1) / np.maximum(np.diff(f), 1e-12)
        return float(need.max(initial=0.0)) / limit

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

    def _slowed(self, nominal: float, limit: float, max_factor: float) -> float:
        """The checked line's duration: ``nominal``, or longer until every joint stays within ``limit``
        rad/s, at most ``max_factor`` times ``nominal`` (beyond: refused as ``unreachable``)."""
        duration = max(nominal, self._min_duration(limit))
        if duration > max_factor * nominal:
            self._check_joint_speed(nominal, limit)
        return duration

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        target, nominal, w_max = self._line_target(self.world, req)
        self._plan_line(target)  # the planner's faults (unreachable, flip, collision): the arm stays
        # where the line turns a joint faster than w_max (near a wrist singularity: the kinematic arm follows
        # it, a torque-limited one cannot), the move is slowed until none does, at most RETRACT_SLOWDOWN_MAX
        # times its nominal time; refused beyond
        duration = self._slowed(nominal, w_max, RETRACT_SLOWDOWN_MAX)
        self._track_line(target, duration)
        return self._done(duration)

    def home(self, req: HomeRequest) -> MoveResult:
        back, _, q_home, line_t, joint_t = self._home_plan(self.mw, req)  # SimArm's: backs off if needed
        if back is None:
            self._track_joints(q_home, joint_t)
            return self._done(joint_t)
        self._track_line(back, line_t)
        self._done(line_t)
        self._track_joints(q_home, joint_t)
        r = self._done(joint_t)
        return dataclasses.replace(r, duration_s=float(line_t + joint_t))

    def retract(self, req: RetractRequest) -> MoveResult:
        _, dist, speed, target = self._retract_target(self.mw, req)
        self._plan_line(target, retract=True)
        # a retract is the way off the patient: where the line turns a wrist fast (near its singularity) it
        # is slowed until every joint stays within JOINT_SPEED_MAX (up to RETRACT_SLOWDOWN_MAX times its
        # nominal time), not refused
        nominal = dist / speed
        duration = self._slowed(nominal, JOINT_SPEED_MAX, RETRACT_SLOWDOWN_MAX * RETRACT_EXTRA_SLOWDOWN)
        self._track_line(target, duration)
        return self._done(duration)

    # ----------------------------------------------------------------------------------- press
    def press(self, req: PressRequest) -> PressResult:
        w = self.mw
        pr = self.params
        args = press_args(req)
        d, speed, f_target, f_limit, max_travel, hold_s = (
            args.direction, args.speed, args.force_target, args.force_limit, args.max_travel, args.hold_s,
        )
        p0, q0, start_pose, s, _ = self._press_line(w, d, max_travel)  # reachability and the skin, as SimArm
        dt = TIMESTEP_S
        n_max = int(math.ceil((max_travel / speed + hold_s + pr.max_regulate_s + 1.0) * pr.control_hz))
        noise = self._rng.normal(0.0, pr.force_noise_n, size=n_max)
        law = PressLaw(pr, speed, f_target, f_limit, max_travel, hold_s, self.max_depth_m)
        ctl = _Impedance(self, d, law)
        self._ctl = None
        tel = PressTelemetry()
        self.telemetry = tel
        reason = "max_travel"
        ts: list[float] = []
        fs: list[float] = []
        ds: list[float] = []
        stream_every = max(1, int(round(pr.control_hz / STREAM_HZ)))
        states: list[ArmState] = []
        t_ns0 = w.clock.now_ns()
        self.tau_frac_max = 0.0
        t = 0.0
        x = 0.0
        dat = w.data
        tip_p = ctl.tip_p
        p00, p01, p02 = p0.tolist()
        d0, d1, d2 = ctl.dl
        noise_l = noise.tolist()
        for i in range(n_max):
            t = (i + 1) * dt
            f_true = ctl.step(noise_l[i])
            t0, t1, t2 = tip_p.tolist()
            x = (t0 - p00) * d0 + (t1 - p01) * d1 + (t2 - p02) * d2
            ci = ctl.ci
            depth = 0.0
            if ci >= 0:
                law.touched = True
                con = dat.contact[ci]
                depth = max(0.0, -float(con.dist))
                tel.contact_xyz.append(np.array(con.pos))
            ff = ctl.ff
            ts.append(t)
            fs.append(f_true + noise_l[i])
            ds.append(depth)
            tel.t.append(t)
            tel.force.append(f_true)
            if self._callbacks and i % stream_every == stream_every - 1:
                states.append(self._live_state(t_ns0 + int(round((i + 1) * dt * 1e9))))
            was_regulating = law.regulate
            why = law.end(t, dt, x, s, ff)
            if law.regulate and not was_regulating:
                tel.t_reach = t
            if why is not None:
                reason = why
                break
        else:
            reason = law.out_of_steps()
        ff = ctl.ff
        self.tau_frac_max = max(self.tau_frac_max, ctl.tau_frac)
        tel.tau_frac_max = self.tau_frac_max
        duration = t
        w.press_direction = d.copy()
        self._sync_world()
        contact = w.in_contact
        if not contact:
            w.press_direction = np.zeros(3)
        else:
            ctl.law.regulate = True  # a recording that follows holds the force target (_stream_hold)
            self._ctl = ctl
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


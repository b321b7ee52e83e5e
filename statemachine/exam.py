"""The exam loop: one thread owns the machine, drives the devices through their contracts, and emits
every request, reply and decision as an event.

Each state has one handler (``_do_<State>``). A handler asks a device for something (through the
contracts in :mod:`auscultate.adapters.contracts`), emits the request and the reply as events, computes what
follows (registration, plans, BO choices, quality estimates: decisions), and returns its outcome (a
trigger); the loop fires it, and the machine's table (:data:`~auscultate.statemachine.machine.TRANSITIONS`)
says which state comes next.
Between handlers the loop polls the operator (abort, pause, review, confirmations) without blocking.

Faults: a :class:`~auscultate.adapters.contracts.DeviceError` is logged as a ``device.fault`` input and handled
by :data:`FAULT_POLICY` — recover (re-record, skip the point) or abort safely. ``Abort`` always stops
the arm, retracts along the contact normal, goes home and records the reason, whatever state it came
from; when the abort's own retract fails it stops the arm, reads its state and retracts once more, and
it homes only once the stethoscope is off: otherwise it records ``stethoscope_off=False`` with an alarm
for the operator (see :meth:`Exam._abort`). Every arm state sample is also checked against the force
limit and the workspace box (:class:`~auscultate.adapters.safety.StreamWatch`); a bad one aborts the
exam. Nothing here reads the wall clock, the environment or a global RNG: clock, seed, config and
devices are injected.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import numpy as np

from auscultate.adapters.contracts import Arm, Clock, DeviceError, Devices, OperatorInput
from auscultate.logs import messages as m
from auscultate.logs.codec import Event, Message
from auscultate.logs.vocabulary import Phase, Side, State, Structure, state_name
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.machine import TERMINAL, ExamMachine, ExamModel, InvalidTrigger, Trigger
from auscultate.statemachine.state import ExamState, apply

#: estimator flags on which the exam records once more before it accepts the (zero) score
RERECORD_FLAGS = frozenset({"silent", "clipped", "invalid_audio"})

_R = TypeVar("_R")

EXIT_DONE = 0
EXIT_USAGE = 2
EXIT_ABORTED = 3



def _registration_message(side: Side, res: Any, source: Literal["auto", "manual"]) -> m.Registration:
    """The logged decision of a registration result.

    Registration's floating point differs between processes in the last bits (measured: 1e-13 m;
    Open3D/NumPy reductions depend on memory alignment), so its results are quantized where they become
    a decision: 0.1 µm for positions, far below the mm accuracy of a registration. Everything downstream
    uses the quantized values, so replay is byte for byte.
    """
    return m.Registration(
        side=side,
        landmarks={k: _vec(np.round(np.asarray(v, np.float64), 7)) for k, v in sorted(res.landmarks.items())},
        body_frame=np.round(np.asarray(res.body_frame, np.float64), 9),
        fitness=round(float(res.fitness), 6),
        residual_m=round(float(res.residual_m), 9),
        verdict=res.verdict,
        reasons=tuple(res.reasons),
        reference=res.reference,
        source=source,
    )

class ExamAbort(Exception):
    """Raised inside a handler to abort the exam safely with ``reason``."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass
class Components:
    """The computational parts of the exam (pure functions of their inputs), injectable for tests."""

    register: Callable[..., Any]
    candidate_set: Callable[..., Any]
    build_regions: Callable[..., Any]
    project_xy: Callable[..., np.ndarray]
    prior_from_landmarks: Callable[..., Any]
    make_policy: Callable[..., Any]
    approach_pose: Callable[..., Any]
    estimators: dict[str, Any]
    #: the operator's landmarks -> a registration (validated; raises ValueError on a bad set)
    manual_register: Callable[..., Any]


def default_components() -> Components:
    """The real registration, prior, SPAR-GP BO, motion planning and quality estimators."""
    from auscultate.estimators import load_default
    from auscultate.planning.coronal import build_regions, candidate_set, project_xy
    from auscultate.planning.manual_landmarks import manual_registration
    from auscultate.planning.motion import approach_pose
    from auscultate.planning.policy import make_policy
    from auscultate.planning.prior import prior_from_landmarks
    from auscultate.planning.registration import register

    return Components(
        register=register,
        candidate_set=candidate_set,
        build_regions=build_regions,
        project_xy=project_xy,
        prior_from_landmarks=prior_from_landmarks,
        make_policy=make_policy,
        approach_pose=approach_pose,
        estimators={"heart": load_default("heart"), "lung": load_default("lung")},
        manual_register=manual_registration,
    )


@dataclass
class ExamResult:
    state: ExamState
    exit_code: int
    reason: str
    sim_time_s: float
    best_audio: dict[str, m.Audio] = field(default_factory=dict)  # region key -> best recording
    alarm: str = ""  # the abort could not confirm the stethoscope off the patient: what the operator must do


@dataclass
class Attempt:
    """The working values of one attempt at one location. A new record when a location is selected;
    Approach, Press, Record and Estimate fill it in; Retract, Update and the abort (which retracts along
    ``normal``) read it. What the log holds (state, registrations, regions, pause, abort) is the
    fold's (:attr:`Exam.xs`), not copied here."""

    sel: Any  # the policy's selection: region, candidate index, acquisition value, theta
    point: np.ndarray  # the candidate point, scan frame
    normal: np.ndarray  # its outward surface normal
    press: m.PressResult | None = None
    audio: m.Audio | None = None
    quality: m.QualityEstimated | None = None
    rerecords: int = 0  # recordings taken again (a failed or flagged take)
    audio_seq: int | None = None  # the seq of the recording (the cause of its estimate)
    quality_seq: int | None = None  # the seq of the estimate (the cause of the posterior that uses it)


@dataclass
class _Phase:
    side: Side
    structure: Structure
    policy: Any = None
    cands: Any = None
    plan: m.RegionPlan | None = None


class Exam(ExamModel):
    """One supervised exam. ``run()`` drives it to ``Done`` or ``Abort`` and returns the result."""

    def __init__(
        self,
        cfg: ExamConfig,
        devices: Devices,
        clock: Clock,
        *,
        seed: int,
        session_id: str,
        patient: str = "unknown",
        sinks: Sequence[Callable[[Event], None]] = (),
        components: Components | None = None,
        on_event: Callable[[Event], None] | None = None,
        dry_run: bool = False,
    ) -> None:
        self.cfg = cfg
        #: ``auscultate exam --dry-run`` (statemachine/dryrun.py): each approach stops at its standoff
        self.dry_run = bool(dry_run)
        self.devices = devices
        self.clock = clock
        self.seed = int(seed)
        self.session_id = session_id
        self.patient = patient
        self.sinks = list(sinks)
        self.comp = components or default_components()
        self.on_event = on_event
        self.xs = ExamState()
        self._seq = 0
        #: the seq of the latest input or decision (not a note, not a request): what the next decision or
        #: request follows from, unless it names its cause (see :meth:`emit`)
        self._ctx: int | None = None
        #: the arm's latest replies and their seqs (a refusal of a reply names it as its cause)
        self._arm_replies: deque[tuple[Message, int]] = deque(maxlen=4)
        from auscultate.adapters.safety import SafeArm, SafetyLimits, StreamWatch, Watchdog
        from auscultate.logs.history import WrenchRecorder

        limits = SafetyLimits.from_config(cfg)
        #: every arm command goes through the safety layer, which logs what it actually sends, and every
        #: reply as it arrives (before the safety layer acts on it: causal order)
        self.arm = SafeArm(
            _PoseTracker(devices.arm), limits, on_action=self._emit_action, on_command=self._emit_none,
            on_reply=self._emit_arm_reply,
        )
        #: every arm state sample is checked against the limits (force, workspace); see _check_watch
        self.watch = StreamWatch(limits)
        devices.arm.subscribe(self.watch.feed)
        #: the force history through each press, recording and retract (logged as arm.wrench_history)
        self.recorder = WrenchRecorder()
        devices.arm.subscribe(self.recorder.feed)
        if devices.interrupt is not None:  # calls block in real time: a bad sample cuts them short at once
            devices.arm.watch(StreamWatch(limits, on_trip=devices.interrupt).feed)
        #: the wrench stream must keep coming while in contact (sample times of the exam's clock)
        self.watchdog = Watchdog.from_limits(limits)
        self.machine = ExamMachine(self, self._on_transition)
        # What the log says (state, phase, registrations, regions, pause, abort) is the fold's: self.xs.
        # The exam keeps only what the log does not hold: the plan's progress and policies, the
        # filtered scans and candidate sets, counters, the operator's queued answers and the attempt.
        self._phases = [_Phase(ph.side, ph.structure) for ph in map(Phase.parse, cfg.phases)]
        self._phase_i = 0
        self._scans: dict[str, m.PointCloud] = {}  # side -> the scan without its non-finite points
        self._reg_attempts: dict[str, int] = {}  # side -> scans taken again
        self._cands: dict[str, Any] = {}  # side -> candidate set
        #: the attempt at the selected location (a new record at each selection; None before the first)
        self._attempt: Attempt | None = None
        self._best_audio: dict[str, tuple[float, m.Audio]] = {}  # region key -> (quality, recording)
        self._pending_review: list[m.ReviewDecision] = []
        self._pending_confirm: list[m.ConfirmPress] = []
        self._awaiting = ""
        self._late_inputs: list[OperatorInput] = []  # operator input that came after an abort in the same poll
        self._watch_fired = False

    # ------------------------------------------------------------------------------------ events
    @property
    def phase(self) -> _Phase:
        return self._phases[min(self._phase_i, len(self._phases) - 1)]

    @property
    def _at(self) -> Attempt:
        assert self._attempt is not None, "no location selected"
        return self._attempt

    @property
    def phase_name(self) -> str:
        return str(Phase(self.phase.side, self.phase.structure))

    def emit(self, payload: Message, cause: int | None = None) -> Event:
        """Log ``payload`` as the next event. A decision or request carries ``cause``: the seq it follows
        from, by default the latest input or decision before it (notes and requests are effects, never
        causes by default), so every cause precedes its effect."""
        self._seq += 1
        if payload.KIND == "input":
            cause = None
        elif cause is None:
            cause = self._ctx
        ev = Event(self.session_id, self._seq, self.clock.now_ns(), payload, cause)
        if payload.KIND != "request" and not isinstance(payload, m.Note | m.WrenchHistory):
            self._ctx = ev.seq
        apply(self.xs, ev)
        if self.on_event is not None:
            self.on_event(ev)
        for sink in list(self.sinks):
            try:
                sink(ev)
            except Exception as e:  # noqa: BLE001 - a view must never stop the exam
                self.sinks.remove(sink)
                self.emit(
                    m.Note(
                        level="error", text=f"a sink failed and was turned off: {e.__class__.__name__}: {e}"
                    )
                )
        return ev

    def _emit_none(self, payload: Message) -> None:
        self.emit(payload)

    def _emit_arm_reply(self, payload: Message) -> None:
        self._arm_replies.append((payload, self.emit(payload).seq))

    def _emit_action(self, payload: m.SafetyAction) -> None:
        """A safety action; one about an arm reply (a press over the force limit) names that reply."""
        seqs = [seq for r, seq in self._arm_replies if r.TYPE == payload.request]
        self.emit(payload, cause=seqs[-1] if seqs else None)

    def _history(self, phase: Literal["press", "record", "retract"]) -> None:
        """Log the arm's state stream since the recorder's start as one ``arm.wrench_history`` input (none
        when no sample came). Replay answers it from the log (``wrench_history`` of its arm)."""
        logged = getattr(self.devices.arm, "wrench_history", None)
        h = logged(phase) if callable(logged) else self.recorder.drain(phase)
        if h is not None:
            self.emit(h)

    def note(self, text: str, level: Literal["debug", "info", "warning", "error"] = "info") -> None:
        self.emit(m.Note(level=level, text=text))

    def _on_transition(self, trigger: str, source: str, dest: str) -> None:
        self.emit(
            m.Transition(trigger=trigger, source=state_name(source), dest=state_name(dest), phase=self.phase_name)
        )

    def fire(self, trigger: Trigger) -> None:
        try:
            self.machine.fire(trigger)
        except InvalidTrigger as e:
            self.emit(m.TriggerRejected(trigger=trigger, state=state_name(e.state), error=str(e)))
            raise

    def _call(self, device: str, fn: Callable[[Any], Message], req: Message) -> Any:
        """Send ``req`` to a device: log the request (the arm's safety layer logs the command it actually
        sends), the reply, or the fault."""
        if device != "arm":
            self.emit(req)
        try:
            reply = fn(req)
        except DeviceError as e:
            result = getattr(e, "result", None)
            logged = any(r is result for r, _ in self._arm_replies)
            if isinstance(result, Message) and not logged:  # e.g. a press trace a device refused
                self.emit(result)
            self.emit(
                m.DeviceFault(device=e.device or device, kind=e.kind, detail=e.detail, request=req.TYPE)
            )
            if e.kind == "safety_stop" and self.machine.state not in TERMINAL:
                # a device call cut short: an operator abort already queued (AbortWatcher) is the cause
                self._poll()
            if e.kind == "safety_stop" and not self._watch_fired:  # a device call cut short by the tripwire
                self._watch_fired = True
                self.emit(m.SafetyAction(action="watchdog", detail=f"arm state stream: {e.detail}", request=req.TYPE))
                raise ExamAbort(f"stream watch: {e.detail}") from None
            raise
        if device != "arm":  # the arm's replies are logged by the safety layer as they arrive
            self.emit(reply)
        self._check_watch()
        return reply

    def _check_watch(self) -> None:
        """Abort when an arm state sample broke the limits (a force over the limit, a pose outside the box):
        the stream is watched, not only timed. Checked after every device reply and before every handler."""
        why = self.watch.tripped
        if why is None or self.machine.state in TERMINAL or self._watch_fired:
            return
        self._watch_fired = True
        self.emit(m.SafetyAction(action="watchdog", detail=f"arm state stream: {why}", request="arm.state"))
        raise ExamAbort(f"stream watch: {why}")

    # --------------------------------------------------------------------------------- operator
    def _poll(self) -> None:
        msgs = list(self.devices.operator.poll())
        for i, msg in enumerate(msgs):
            self.emit(msg)
            if isinstance(msg, m.AbortRequest):
                self._late_inputs = msgs[i + 1 :]  # logged (and ignored) by the abort path
                raise ExamAbort(f"operator abort: {msg.reason}")
            if isinstance(msg, m.ReviewDecision):
                self._pending_review.append(msg)
            elif isinstance(msg, m.ConfirmPress):
                self._pending_confirm.append(msg)

    def _status(self) -> dict[str, object]:
        regs = self.xs.registrations
        return {
            "state": self.machine.state,
            "phase": self.phase_name,
            "region": self.xs.current_region,
            "attempt": self.xs.attempt,
            "quality": self.xs.last_quality,
            "force_n": self.xs.last_force_n,
            "sim_time_s": self.clock.now_ns() / 1e9,
            "auscultations": self.xs.auscultations,
            "paused": self.xs.paused,
            "autonomy": self.cfg.autonomy,
            "side": self.phase.side,
            "awaiting": self._awaiting,
            "regions_done": sum(1 for r in self.xs.regions.values() if r.done),
            "regions_total": self._regions_total(),
            "landmarks": list(regs[self.phase.side].landmarks) if self.phase.side in regs else [],
        }

    def _regions_total(self) -> int:
        from auscultate.planning.types import landmarks_for

        return sum(len(landmarks_for(p.structure, p.side)) for p in self._phases)

    def _wait_for(self, what: str, ready: Callable[[], bool], timeout_s: float) -> None:
        waited = 0.0
        self._awaiting = what
        self.devices.operator.show(self._status())
        while not ready():
            if waited >= timeout_s:
                raise ExamAbort(f"no operator {what} within {timeout_s:.0f} s")
            # a human answers in real time: an operator that is a person waits for real (it does not
            # read the clock); scripted and replayed operators answer at once
            human_wait = getattr(self.devices.operator, "wait", None)
            if callable(human_wait):
                human_wait(0.05)
            self.clock.sleep(0.05)
            waited += 0.05
            self._poll()
        self._awaiting = ""

    # --------------------------------------------------------------------------------------- run
    def run(self) -> ExamResult:
        cfg = self.cfg
        self.emit(
            m.ExamStarted(
                seed=self.seed,
                config_sha256=cfg.sha256(),
                patient=self.patient,
                autonomy=cfg.autonomy,
                plan=tuple(cfg.phases),
                policy=cfg.bo.policy,
            )
        )
        for d in self.devices.all():
            self.emit(
                m.DeviceIdentity(device=d.family, implementation=type(d).__name__, device_id=d.device_id)
            )
        if self.dry_run:
            from auscultate.statemachine.dryrun import REASON

            self.note(f"dry run: every approach stops at {cfg.motion.approach_distance_m * 100:.0f} cm off the "
                      f"skin at {cfg.motion.v_max:.3f} m/s; {REASON.split(': ', 1)[1]}")
        handlers = self._handlers()
        try:
            self._poll()
            self.fire("start")
            while self.machine.state not in TERMINAL:
                self._check_watch()
                self._poll()
                if self.xs.paused:
                    self._wait_for("resume", lambda: not self.xs.paused, cfg.safety.review_timeout_s)
                self.devices.operator.show(self._status())
                outcome = handlers[State(self.machine.state)]()
                if outcome is not None:  # None: the state's work is not done (a retry): run it again
                    self.fire(outcome)
        except ExamAbort as e:
            self._abort(e.reason)
        except DeviceError as e:
            self._abort(f"device fault: {e.device}.{e.kind}: {e.detail}")
        except InvalidTrigger as e:
            self._abort(f"internal error: {e}")
        except Exception as e:  # an internal error still leaves the patient safe and the log complete
            self._abort(f"internal error: {e.__class__.__name__}: {e}")
            raise
        return self._result()

    def _result(self) -> ExamResult:
        done = self.machine.state == "Done"
        return ExamResult(
            state=self.xs,
            exit_code=EXIT_DONE if done else EXIT_ABORTED,
            reason="done" if done else self.xs.abort_reason,
            sim_time_s=self.clock.now_ns() / 1e9,
            best_audio={k: a for k, (_, a) in self._best_audio.items()},
            alarm="" if done else self.xs.alarm,
        )

    # ------------------------------------------------------------------------------------ abort
    def _abort(self, reason: str) -> None:
        """Bring the arm to a safe end and record it (``exam.aborted``); faults here never escape.

        Stop the arm; when the stethoscope may be on the patient, retract along the contact normal. A
        retract that fails (no reply, refused, link lost) is followed by a stop and a read of the arm's own
        state: no contact there means the stethoscope is off (the motion was done, only its reply was
        lost); contact, or no answer, gets one more retract (of what is left of the distance). Home only
        once the stethoscope is off: a joint-space move from a pose on the patient could drag the
        stethoscope across them. If it is not known to be off, the record says ``stethoscope_off=False``
        with an alarm (also an ``error`` note and the operator's console) telling the operator to free the
        patient by hand. Operator input during the abort is logged and ignored (a second abort is a
        duplicate). Every step is one bounded device call: nothing here waits or loops."""
        if self.machine.state in TERMINAL:
            return
        from_state = self.machine.state
        cause = self._ctx  # what made the exam abort (the operator's abort, the fault, the safety action)
        self.note(f"aborting from {from_state}: {reason}", "warning")
        self.fire("abort")
        mc = self.cfg.motion
        self._abort_stop(reason)
        self._abort_poll(reason)
        off = not self.xs.in_contact
        near = from_state in ("Approach", "Press", "Record", "Estimate", "Retract") or self.xs.in_contact
        failure = "" if off else "the stethoscope is in contact and there is no contact normal to retract along"
        stopped = True
        at = self._attempt
        if near and at is not None:
            dist = mc.approach_distance_m + (at.press.travel_m if at.press is not None else 0.0)
            off, failure, stopped = self._abort_retract(reason, at.normal, dist)
        homed = False
        if off:
            try:
                r = self._call("arm", self.arm.home, m.HomeRequest(v_max=mc.v_max, w_max=mc.w_max))
                homed = bool(r.ok)
                why = "" if homed else f"the arm reported: {r.detail}"
            except DeviceError as e:
                why = f"{e.device}.{e.kind}: {e.detail}"
            if not homed:
                self.note(
                    f"abort: the arm did not confirm it is home ({why}); it is off the patient; stopping it. "
                    "Check the arm before the next exam",
                    "warning",
                )
                self._abort_stop(f"home failed during the abort: {why}")
        self._abort_poll(reason)
        alarm = ""
        if not off:
            todo = "Free" if stopped else "Press the arm's emergency stop (the exam cannot reach it), then free"
            alarm = (
                f"ALARM: the stethoscope may still be on the patient: the abort could not retract the arm "
                f"({failure}); the arm was not sent home. {todo} the patient by hand (the arm's freedrive or "
                "brake release) and check the arm before any new exam"
            )
            self.note(alarm, "error")
            try:
                self.devices.operator.show({**self._status(), "alarm": alarm, "message": alarm})
            except AttributeError:
                pass
            except Exception as e:  # noqa: BLE001 - the record below must be written whatever the console does
                self.note(f"abort: the alarm could not be shown to the operator ({e.__class__.__name__}: {e})", "error")
        self.emit(
            m.ExamAborted(
                reason=reason, state=state_name(from_state), stethoscope_off=off, homed=homed, alarm=alarm
            ),
            cause=cause,
        )

    def _abort_retract(self, reason: str, contact_normal: np.ndarray, dist: float) -> tuple[bool, str, bool]:
        """The abort's retract, tried at most twice (see :meth:`_abort`). Returns whether the stethoscope is
        off the patient, what went wrong when not, and whether the arm confirmed the last stop."""
        normal = _vec(contact_normal)
        start = getattr(self.arm.inner, "pose", None)  # the last pose the arm reported (_PoseTracker)
        failure = ""
        for attempt in (1, 2):
            self.recorder.start()
            try:
                try:
                    r = self._call(
                        "arm",
                        self.arm.retract,
                        m.RetractRequest(direction=normal, distance=dist, speed=self.cfg.motion.v_max),
                    )
                finally:
                    self._history("retract")
                if r.ok:
                    return True, "", True
                failure = f"the arm reported the retract not done: {r.detail}"
            except DeviceError as e:
                failure = f"{e.device}.{e.kind}: {e.detail}"
            self.note(
                f"abort: retract {attempt} of 2 failed ({failure}); stopping the arm and reading its state",
                "warning",
            )
            stopped = self._abort_stop(f"retract failed during the abort: {failure}")
            st = self._abort_read_state()
            self._abort_poll(reason)
            if st is not None and not st.in_contact:
                self.note(
                    f"abort: the arm reports no contact at ({st.pose[0]:.3f}, {st.pose[1]:.3f}, {st.pose[2]:.3f}) m "
                    "after the failed retract: the stethoscope is off the patient",
                    "warning",
                )
                return True, "", stopped
            where = (
                "the arm does not answer"
                if st is None
                else f"the arm reports contact at ({st.pose[0]:.3f}, {st.pose[1]:.3f}, {st.pose[2]:.3f}) m, "
                f"{float(np.linalg.norm(st.wrench[:3])):.1f} N"
            )
            failure = f"{failure}; {where}" + ("" if stopped else "; the stop was not confirmed")
            if st is not None and start is not None and len(start) == 7:
                progress = float(np.dot(np.subtract(st.pose[:3], start[:3]), normal))
                if 1e-3 < dist - progress < dist:
                    dist = dist - progress  # what is left of the way back to the approach pose
        return False, f"{failure}; tried twice", stopped

    def _abort_stop(self, reason: str) -> bool:
        """Stop the arm (logged; a failure is logged and swallowed). Returns whether the arm confirmed it."""
        try:
            self._call("arm", self.arm.stop, m.StopRequest(reason=reason))
        except DeviceError:
            return False
        return True

    def _abort_read_state(self) -> m.ArmState | None:
        """The arm's own state sample (logged, so replay answers it), or ``None`` when it does not answer."""
        try:
            st = self.devices.arm.state()
        except DeviceError as e:
            self.emit(m.DeviceFault(device="arm", kind=e.kind, detail=e.detail, request="arm.state"))
            return None
        self.emit(st)
        return st

    def _abort_poll(self, reason: str) -> None:
        """Operator input during the abort is logged, then ignored with a note: a second abort is a duplicate
        of the one running, and a pause, review or confirmation has nothing left to act on. All of one
        poll is logged before its notes (so replay's operator gives the same messages at the same point)."""
        try:
            msgs = self._late_inputs + list(self.devices.operator.poll())
        except Exception as e:  # noqa: BLE001 - a failing operator link must not stop the abort
            self._late_inputs = []
            self.note(f"abort: the operator could not be polled ({e.__class__.__name__}: {e})", "warning")
            return
        self._late_inputs = []
        for msg in msgs:
            self.emit(msg)
        for msg in msgs:
            if isinstance(msg, m.AbortRequest):
                self.note(
                    f"duplicate abort ignored (from {msg.operator}: {msg.reason}): the exam is already aborting "
                    f"({reason})",
                    "warning",
                )
            else:
                self.note(f"operator input {msg.TYPE} ignored: the exam is aborting", "warning")

    # ---------------------------------------------------------------------------------- handlers
    def _handlers(self) -> dict[State, Callable[[], Trigger | None]]:
        """Each working state's handler: it does the state's work and returns its outcome (the trigger
        the loop fires; the machine's table says where it leads), or ``None`` to run the state again.
        ``Idle`` (the loop fires ``start``), ``Done`` and ``Abort`` have none."""
        return {
            State.Scan: self._do_Scan,
            State.Register: self._do_Register,
            State.Review: self._do_Review,
            State.Plan: self._do_Plan,
            State.SelectLocation: self._do_SelectLocation,
            State.Approach: self._do_Approach,
            State.Press: self._do_Press,
            State.Record: self._do_Record,
            State.Estimate: self._do_Estimate,
            State.Retract: self._do_Retract,
            State.Update: self._do_Update,
        }

    def _do_Scan(self) -> Trigger | None:
        side = self.phase.side
        mc = self.cfg.motion
        if not self.xs.homed:
            self._call("arm", self.arm.home, m.HomeRequest(v_max=mc.v_max, w_max=mc.w_max))
        try:
            pc: m.PointCloud = self._call("camera", self.devices.camera.scan, m.ScanRequest(side=side))
        except DeviceError as e:
            if e.kind in ("timeout", "malformed") and self._reg_attempts.get(side, 0) < 1:
                self._reg_attempts[side] = self._reg_attempts.get(side, 0) + 1
                self.note(f"scan failed ({e.kind}); scanning again")
                return None  # stay: the loop runs this state again
            raise
        pts = np.asarray(pc.points, dtype=np.float64)
        finite = np.isfinite(pts).all(axis=1) if pts.ndim == 2 and len(pts) else np.zeros(0, bool)
        if len(pts) == 0 or finite.sum() < 500:
            if self._reg_attempts.get(side, 0) < 1:
                self._reg_attempts[side] = self._reg_attempts.get(side, 0) + 1
                self.note(
                    f"scan of the {side} has {int(finite.sum())} valid points; scanning again", "warning"
                )
                return None  # stay: the loop runs this state again
            raise ExamAbort(f"scan of the {side} has {int(finite.sum())} valid points (need at least 500)")
        if not finite.all():
            self.note(f"dropped {int((~finite).sum())} non-finite scan points", "warning")
            normals = pc.normals[finite] if len(pc.normals) == len(pts) else pc.normals
            pc = pc.replace(points=pc.points[finite], normals=normals)
        self._scans[side] = pc
        return "scanned"

    def _do_Register(self) -> Trigger | None:
        side = self.phase.side
        pc = self._scans[side]
        normals = np.asarray(pc.normals, np.float64) if len(pc.normals) == len(pc.points) else None
        rc = self.cfg.registration
        patient: dict[str, object] = {}
        if rc.patient_sex != "unknown":
            patient["patient_sex"] = rc.patient_sex
        if rc.patient_height_m > 0:
            patient["patient_height_m"] = rc.patient_height_m
        res = self.comp.register(np.asarray(pc.points, np.float64), normals, side, seed=self.seed, **patient)
        reg = _registration_message(side, res, "auto")  # quantized: see _registration_message
        self.emit(reg)  # the fold keeps it: self.xs.registrations
        return "registered"

    def _do_Review(self) -> Trigger | None:
        side = self.phase.side
        reg = self.xs.registrations[side]
        if self.cfg.autonomy == "auto":
            if reg.verdict == "good":
                self.emit(m.ReviewDecision(side=side, decision="accept", operator="auto"))
                return self._accept(side)
            n = self._reg_attempts.get(side, 0)
            if n < 1:
                self._reg_attempts[side] = n + 1
                self.emit(m.ReviewDecision(side=side, decision="reject", operator="auto"))
                self.note(
                    f"registration of the {side} is doubtful ({'; '.join(reg.reasons)}); scanning again"
                )
                return "reject"
            raise ExamAbort(
                f"registration of the {side} stayed doubtful ({'; '.join(reg.reasons)}) and no operator is supervising"
            )
        # supervised / step: the operator decides
        self._wait_for("review", lambda: bool(self._pending_review), self.cfg.safety.review_timeout_s)
        dec = self._pending_review.pop(0)
        if dec.decision == "accept":
            return self._accept(side)
        elif dec.decision == "reject":
            return "reject"
        else:
            if not dec.landmarks:
                raise ExamAbort("manual registration without landmarks")
            pts = np.asarray(self._scans[side].points, np.float64)
            try:
                res = self.comp.manual_register(dict(dec.landmarks), pts, side)
            except ValueError as e:  # the operator's set is incomplete or not finite: ask again
                self.note(f"manual landmarks refused ({e}); waiting for another review decision", "warning")
                return None  # stay: the loop runs this state again
            # the body frame comes from the operator's landmarks (Kabsch), not from the doubtful fit
            manual = _registration_message(side, res, "manual")
            self.emit(manual)
            return self._accept(side)

    def _accept(self, side: Side) -> Trigger:
        reg = self.xs.registrations[side]
        pc = self._scans[side]
        normals = np.asarray(pc.normals, np.float64) if len(pc.normals) == len(pc.points) else None
        self._cands[side] = self.comp.candidate_set(
            np.asarray(pc.points, np.float64),
            normals,
            reg.body_frame,
            side,
            voxel_m=self.cfg.registration.voxel_m,
        )
        return "accept"

    def _do_Plan(self) -> Trigger | None:
        from auscultate.planning.types import landmarks_for

        ph = self.phase
        reg = self.xs.registrations[ph.side]
        cands = self._cands[ph.side]
        names = landmarks_for(ph.structure, ph.side)
        lm = {k: np.asarray(reg.landmarks[k], np.float64) for k in names}
        lm_xy_arr = self.comp.project_xy(np.stack([lm[k] for k in names]), reg.body_frame)
        lm_xy = {k: lm_xy_arr[i] for i, k in enumerate(names)}
        rc = self.cfg.registration
        regions = self.comp.build_regions(
            cands, lm, reg.body_frame, names, rc.region_radius_m, ph.structure, ph.side
        )
        prior = self.comp.prior_from_landmarks(lm_xy, names, decay_m=rc.prior_decay_m)
        bo = self.cfg.bo
        ph.policy = self.comp.make_policy(
            bo.policy,
            cands,
            regions,
            prior,
            acquisition=bo.acquisition,
            n_max=bo.n_max,
            threshold=bo.threshold,
            early_stop=bo.early_stop,
            alpha=self.cfg.alpha(ph.structure),
            sigma_theta=self.cfg.sigma_theta(),
            length_scale=bo.length_scale_m,
            prior_mode=bo.prior_mode,
            beta=bo.beta,
        )
        ph.cands = cands
        ph.plan = m.RegionPlan(
            side=ph.side,
            structure=ph.structure,
            points=np.asarray(cands.points, np.float64),
            normals=np.asarray(cands.normals, np.float64),
            xy=np.asarray(cands.xy, np.float64),
            prior=np.asarray(prior(cands.xy), np.float64),
            region_names=tuple(r.name for r in regions),
            region_indices=tuple(tuple(int(i) for i in r.indices) for r in regions),
            landmarks_xy=tuple((float(lm_xy[k][0]), float(lm_xy[k][1])) for k in names),
        )
        self.emit(ph.plan)
        return "planned"

    def _do_SelectLocation(self) -> Trigger | None:
        ph = self.phase
        sel = ph.policy.next()
        if sel is None:
            self._phase_i += 1
            if self._phase_i >= len(self._phases):
                mc = self.cfg.motion
                self._call("arm", self.arm.home, m.HomeRequest(v_max=mc.v_max, w_max=mc.w_max))
                self.emit(
                    m.ExamDone(
                        regions=sum(1 for r in self.xs.regions.values() if r.done),
                        auscultations=self.xs.auscultations,
                        sim_time_s=self.clock.now_ns() / 1e9,
                    )
                )
                return "finish"
            elif self._phases[self._phase_i].side == ph.side:
                return "next_structure"
            else:
                return "next_side"
        attempt = self.xs.selections.get(self.xs.region_key(ph.structure, ph.side, sel.region), 0) + 1
        pt = np.asarray(ph.cands.points[sel.index], np.float64)
        nr = np.asarray(ph.cands.normals[sel.index], np.float64)
        self._attempt = Attempt(sel, pt, nr)
        self.emit(
            m.LocationSelected(
                structure=ph.structure,
                side=ph.side,
                region=sel.region,
                attempt=attempt,
                index=int(sel.index),
                point=_vec(pt),
                normal=_vec(nr),
                acquisition=sel.acquisition,
                value=float(sel.value),
                theta=_vec(sel.theta),
            )
        )
        return "select"

    def _do_Approach(self) -> Trigger | None:
        mc = self.cfg.motion
        at = self._at
        pose = _pose7(self.comp.approach_pose(at.point, at.normal, mc.approach_distance_m))
        contact = _pose7(self.comp.approach_pose(at.point, at.normal, 0.0))
        self.emit(
            m.ApproachPlanned(
                region=at.sel.region,
                attempt=self.xs.attempt,
                approach_pose=pose,
                contact_pose=contact,
                reachable=True,
            )
        )
        if self.cfg.autonomy == "step":
            self._pending_confirm.clear()  # only a confirmation given for this press counts
            self._wait_for(
                "confirm_press", lambda: bool(self._pending_confirm), self.cfg.safety.review_timeout_s
            )
            if not self._pending_confirm.pop(0).accept:
                return self._skip("operator skipped the press")
        req = m.MoveLinearRequest(pose=pose, v_max=mc.v_max, w_max=mc.w_max, purpose="approach")
        try:
            try:
                r = self._call("arm", self.arm.move_linear, req)
            except DeviceError as e:
                if e.kind != "collision" or self.xs.homed:
                    raise
                # the straight line from here crosses the patient (from one side of the torso to the other)
                # or brings the chest piece to the skin (a chord across the curved chest):
                # home first (the arm backs off in front of the patient), then the same approach
                self.note(f"approach line too close to the patient ({e.detail}); going home first")
                self._call("arm", self.arm.home, m.HomeRequest(v_max=mc.v_max, w_max=mc.w_max))
                r = self._call("arm", self.arm.move_linear, req)
        except DeviceError as e:
            if e.kind in ("unreachable", "workspace", "collision"):
                return self._skip(f"approach {e.kind}: {e.detail}")
            raise
        if not r.ok:
            return self._skip(f"approach failed: {r.detail}")
        if self.dry_run:  # at the standoff: never press, never record
            from auscultate.statemachine.dryrun import REASON

            return self._skip(REASON)
        self.arm.expect_contact(contact)
        return "approached"

    def _skip(self, reason: str) -> Trigger:
        ph, at = self.phase, self._at
        self.emit(
            m.AttemptSkipped(region=at.sel.region, attempt=self.xs.attempt, index=int(at.sel.index), reason=reason)
        )
        for end in ph.policy.skip(at.sel, reason):
            self._region_done(end)
        return "skip"

    def _do_Press(self) -> Trigger | None:
        mc, sc = self.cfg.motion, self.cfg.safety
        at = self._at
        req = m.PressRequest(
            direction=_vec(-at.normal),
            speed=mc.press_speed,
            force_target=mc.force_target_n,
            force_limit=sc.force_limit_n,
            max_travel=mc.approach_distance_m + sc.travel_past_surface_m,
            hold_s=mc.hold_s,
        )
        self.recorder.start()
        try:
            try:
                r: m.PressResult = self._call("arm", self.arm.press, req)
            finally:
                self._history("press")
        except DeviceError as e:
            if e.kind not in ("unreachable", "workspace"):
                raise
            # Refused before moving (the press line leaves the arm's reach): no contact, nothing to retract.
            self.note(f"press {e.kind}: {e.detail}; skipping this point", "warning")
            at.press, at.audio = None, None
            return "no_contact"
        at.press = r
        if r.reason == "force_limit" or r.force_n > sc.force_limit_n:
            raise ExamAbort(f"contact force {r.force_n:.1f} N exceeded the limit {sc.force_limit_n:.1f} N")
        if not r.contact:
            self.note(
                f"no contact within {req.max_travel:.3f} m ({r.reason}); skipping this point", "warning"
            )
            at.audio = None
            return "no_contact"
        self._check_contact_stream()
        return "pressed"

    def _check_contact_stream(self) -> None:
        """Watchdog: abort if the wrench stream went quiet for longer than its timeout while in contact."""
        try:
            st = self.devices.arm.state()
        except DeviceError as e:
            self.emit(m.DeviceFault(device="arm", kind=e.kind, detail=e.detail, request="arm.state"))
            raise ExamAbort(f"watchdog: no wrench sample while in contact ({e.kind}: {e.detail})") from None
        self.emit(st)
        self.watch.feed(st)
        self._check_watch()
        if st.t_ns > 0:
            self.watchdog.feed(st.t_ns)
            reason = self.watchdog.check(self.clock.now_ns(), self.xs.in_contact)
            if reason is not None:
                raise ExamAbort(f"watchdog: {reason}")

    def _do_Record(self) -> Trigger | None:
        rc, at = self.cfg.recording, self._at
        self.recorder.start()
        try:
            try:
                at.audio = self._call(
                    "stethoscope",
                    self.devices.stethoscope.record,
                    m.RecordRequest(seconds=rc.seconds, structure=self.phase.structure),
                )
                at.audio_seq = self._seq
            finally:
                self._history("record")
        except DeviceError as e:
            if e.kind in ("malformed", "timeout") and at.rerecords < rc.rerecord_silent:
                at.rerecords += 1
                self.note(f"recording failed ({e.kind}); recording again", "warning")
                return None  # stay: the loop runs this state again
            raise
        self._check_contact_stream()
        return "recorded"

    def _do_Estimate(self) -> Trigger | None:
        ph, at = self.phase, self._at
        a = at.audio
        assert a is not None
        try:
            score = self.comp.estimators[ph.structure].score(np.asarray(a.samples), int(a.sample_rate))
            q, flags, feats = float(score.quality), tuple(score.flags), dict(score.features)
            wins = tuple(float(w) for w in getattr(score, "windows", ()))
        except ValueError as e:
            q, flags, feats, wins = 0.0, ("invalid_audio",), {}, ()
            self.note(f"recording rejected by the estimator: {e}", "warning")
        if RERECORD_FLAGS.intersection(flags) and at.rerecords < self.cfg.recording.rerecord_silent:
            at.rerecords += 1
            self.note(f"recording flagged {', '.join(flags)}; recording again", "warning")
            return "rerecord"
        at.quality = m.QualityEstimated(
            structure=ph.structure,
            side=ph.side,
            region=at.sel.region,
            attempt=self.xs.attempt,
            index=int(at.sel.index),
            quality=q,
            flags=flags,
            features={k: float(v) for k, v in feats.items()},
            windows=wins,
            model=str(getattr(self.comp.estimators[ph.structure], "model_id", "")),
        )
        self.emit(at.quality, cause=at.audio_seq)
        at.quality_seq = self._seq
        key = self.xs.region_key(ph.structure, ph.side, at.sel.region)
        if key not in self._best_audio or q > self._best_audio[key][0]:
            self._best_audio[key] = (q, a)
        return "estimated"

    def _do_Retract(self) -> Trigger | None:
        mc = self.cfg.motion
        at = self._at
        travel = at.press.travel_m if at.press is not None else 0.0
        if travel > 0.0:  # a press refused before moving left nothing to retract
            self.recorder.start()
            try:
                self._call(
                    "arm",
                    self.arm.retract,
                    m.RetractRequest(direction=_vec(at.normal), distance=travel, speed=mc.v_max),
                )
            finally:
                self._history("retract")
        return "retracted"

    def _do_Update(self) -> Trigger | None:
        ph, at = self.phase, self._at
        if at.audio is None or at.quality is None or at.quality.index != int(at.sel.index):
            ends = ph.policy.skip(at.sel, "no recording")
        else:
            ends = ph.policy.observe(at.sel, float(at.quality.quality))
        for end in ends:
            self._region_done(end)
        mean, std = ph.policy.posterior()
        observed = tuple(int(k) for k in getattr(ph.policy, "observed_indices", lambda: ())())
        self.emit(
            m.Posterior(
                structure=ph.structure,
                side=ph.side,
                theta=_vec(ph.policy.theta),
                mean=np.asarray(mean, np.float64),
                std=np.asarray(std, np.float64),
                observed=observed,
            ),
            cause=at.quality_seq if at.quality is not None else None,
        )
        at.audio, at.quality, at.press = None, None, None
        return "updated"

    def _region_done(self, end: Any) -> None:
        ph = self.phase
        bp = None
        if end.best_index is not None:
            bp = _vec(ph.cands.points[end.best_index])
        self.emit(
            m.RegionDone(
                structure=ph.structure,
                side=ph.side,
                region=end.region,
                reason=end.reason,
                attempts=int(end.attempts),
                best_index=None if end.best_index is None else int(end.best_index),
                best_quality=None if end.best_quality is None else float(end.best_quality),
                best_point=bp,
            )
        )



class _PoseTracker(Arm):
    """Forwards every command to the real arm and remembers the pose its replies reported.

    The safety layer asks ``state()`` for the current pose; answering from the logged replies (instead
    of an unlogged read of the state stream) keeps its decisions a function of the log, so replay
    reproduces them."""

    def __init__(self, inner: Arm) -> None:
        self.inner = inner
        self.pose: m.Pose7 | None = None

    @property
    def device_id(self) -> str:
        return self.inner.device_id

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def _track(self, r: _R) -> _R:
        p = getattr(r, "pose", None)
        if p is not None and len(p) == 7:
            self.pose = p
        return r

    def home(self, req: m.HomeRequest) -> m.MoveResult:
        return self._track(self.inner.home(req))

    def move_linear(self, req: m.MoveLinearRequest) -> m.MoveResult:
        return self._track(self.inner.move_linear(req))

    def press(self, req: m.PressRequest) -> m.PressResult:
        return self._track(self.inner.press(req))

    def retract(self, req: m.RetractRequest) -> m.MoveResult:
        return self._track(self.inner.retract(req))

    def stop(self, req: m.StopRequest) -> m.Stopped:
        return self._track(self.inner.stop(req))

    def state(self) -> m.ArmState:
        if self.pose is None:
            raise DeviceError("arm", "no pose reported yet")
        return m.ArmState(joints=(), pose=self.pose, wrench=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def _pose7(v: Any) -> m.Pose7:
    x, y, z, qx, qy, qz, qw = (float(c) for c in v)
    return (x, y, z, qx, qy, qz, qw)


def _vec(v: Any) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    return (float(a[0]), float(a[1]), float(a[2]))


_BLAS: list[Any] = []


def one_blas_thread() -> Any:
    """BLAS limited to one thread while an exam runs or re-runs (``run_with_devices``, the replay). Its
    matrices are small, too small for OpenBLAS to split the arithmetic well, but a call may still wake
    its worker threads: on a busy
    machine each wake-up waits for a core (measured on 2 loaded cores: 6 ms per L-BFGS-B step and 18 ms
    per 40 x 40 triangular solve with 2 threads, 0.1 ms with one). The results are the same (the
    fixtures replay bit for bit either way)."""
    if not _BLAS:
        from threadpoolctl import ThreadpoolController

        _BLAS.append(ThreadpoolController())
    return _BLAS[0].limit(limits=1, user_api="blas")

"""Fault injection for any device implementation: ``auscultate exam --fault KIND@STATE``.

A fault is armed for one exam state; when the exam is in that state (``state()`` returns its name) the
wrapped device call misbehaves the way a real device would, ``count`` times, then the fault is spent.
Nothing here is random: the same specs on the same exam give the same faults.

Spec syntax: ``KIND@STATE`` or ``KIND@STATE:COUNT``, e.g. ``arm.timeout@Press``,
``stethoscope.silent@Record:2``. ``FAULT_KINDS`` lists every kind with a one-line description and
``FAULT_STATES`` the exam states where each kind can happen (where that device is called). ``Abort`` is
one of them for the faults that hit the abort itself (its stop, retract, home and operator polls):
``arm.retract_timeout@Abort``, ``arm.lost@Abort``, ``operator.abort@Abort`` (a second abort), ...; arm
them together with a fault that starts the abort, e.g. ``operator.abort@Record``.

How each fault misbehaves (see ``docs/faults.md`` for the expected outcome of each):

* ``*.timeout`` — the device does the work (the arm moves, the microphone records) but the reply is lost:
  :class:`~auscultate.adapters.contracts.DeviceTimeout`. This is the harder case for the exam: after an
  ``arm.timeout@Press`` the stethoscope may be on the patient.
* ``device.lost`` — the first device call in the state raises :class:`~auscultate.adapters.contracts.DeviceLost` before
  the device acts (liveliness token gone); ``payload.malformed`` — the device acts and its reply fails to
  decode: :class:`~auscultate.adapters.contracts.PayloadError`.
* ``arm.force_spike`` — the press trace gets a spike of ``1.5 x`` the request's force limit at its middle
  sample, the trace ends there and the reply says ``reason="force_limit"`` (a patient cough or movement);
  ``arm.unreachable`` — ``move_linear`` (in Approach) or ``press`` (in Press) raises
  ``DeviceFault(kind="unreachable")`` without moving;
  ``arm.no_contact`` — the press reply reports no contact (the patient leaned away);
  ``arm.wrench_dropout`` — state samples stop arriving while in the state: subscribers get none and
  ``state()`` keeps returning the last sample from before the dropout (its ``t_ns`` ages, which is what the
  watchdog checks), or raises ``DeviceTimeout`` if there was none.
* ``camera.empty`` — a cloud with no points; ``camera.nan`` — 30 % of the points (indices ``i % 10 < 3``) set to
  NaN, the invalid-depth pixels of a real RGB-D camera.
* ``stethoscope.silent`` — all-zero samples (a disconnected chest piece); ``stethoscope.clipped`` — the
  samples amplified until about half of them saturate at +-1 (gain = ``1 / median(|x|)``, then clipped).
* ``arm.retract_timeout`` — a retract stalls: the arm does not move (a protective stop, a blocked joint)
  and no reply comes: ``DeviceTimeout``. Unlike ``arm.timeout`` the stethoscope is still where it was.
* ``arm.lost`` — the arm's link drops at its next motion command (before the arm acts) and stays down
  for the rest of the state: every arm call, ``stop`` and ``state`` included, raises ``DeviceLost`` and
  no state samples arrive; the simulated arm holds where it is (a real arm's controller stops on its own
  when its command link drops).
* ``operator.abort`` — the operator's next ``poll()`` in the state returns an extra ``AbortRequest``
  (``operator.abort@Abort``: a second abort while the exam is already aborting).
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from auscultate.adapters.contracts import (
    Arm,
    DepthCamera,
    Device,
    DeviceFault,
    DeviceLost,
    Devices,
    DeviceTimeout,
    Operator,
    OperatorInput,
    PayloadError,
    Stethoscope,
    Wrapper,
)
from auscultate.logs.messages import (
    AbortRequest,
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
from auscultate.logs.vocabulary import TERMINAL, State

__all__ = [
    "ABORT_STATE",
    "ARMABLE_STATES",
    "EXAM_STATES",
    "FAULT_KINDS",
    "FAULT_STATES",
    "FaultSpec",
    "FaultSpecError",
    "FaultInjector",
    "inject_faults",
    "parse_fault",
]

#: The exam machine's working states (:class:`~auscultate.logs.vocabulary.State` less ``Done`` and ``Abort``).
#: :data:`FAULT_STATES` may also name :data:`ABORT_STATE` (faults during the abort); ``Done`` calls no
#: device and has none.
EXAM_STATES: tuple[str, ...] = tuple(s.value for s in State if s not in TERMINAL)
ABORT_STATE: str = State.Abort.value
#: every state a fault can be armed for
ARMABLE_STATES: tuple[str, ...] = (*EXAM_STATES, ABORT_STATE)

FAULT_KINDS: dict[str, str] = {
    "arm.timeout": "the arm acts but its reply never comes (DeviceTimeout)",
    "arm.unreachable": "move_linear or press is refused: out of reach (DeviceFault kind=unreachable)",
    "arm.force_spike": "the press force spikes to 1.5x the force limit (reply reason=force_limit)",
    "arm.no_contact": "the press ends without touching the patient (reply reason=no_contact)",
    "arm.wrench_dropout": "no new arm state/wrench samples while in the state: the stream goes stale (watchdog)",
    "arm.retract_timeout": "a retract stalls: the arm does not move and its reply never comes (DeviceTimeout)",
    "arm.lost": "the arm's link drops at its next motion and stays down for the state: every arm call (stop, state too) raises DeviceLost",
    "camera.timeout": "the scan's reply never comes (DeviceTimeout)",
    "camera.empty": "the scan returns a point cloud with no points",
    "camera.nan": "30% of the scan's points are NaN (invalid depth pixels)",
    "stethoscope.timeout": "the stethoscope records but its reply never comes (DeviceTimeout)",
    "stethoscope.silent": "the recording is all zeros (chest piece disconnected)",
    "stethoscope.clipped": "the recording is saturated at +-1 (input gain far too high)",
    "device.lost": "the next device call raises DeviceLost (liveliness token gone) before acting",
    "payload.malformed": "the next device reply cannot be decoded (PayloadError)",
    "operator.abort": "the operator presses abort (an AbortRequest from poll()); @Abort: a second abort while aborting",
}

_ARM_MOTION = ("Approach", "Press", "Retract")
_DEVICE_CALLS = ("Scan", "Approach", "Press", "Record", "Retract")
_A = ABORT_STATE  # the abort calls only the arm (stop, retract, home) and polls the operator

#: Where each fault can happen: the states in which the exam calls the device concerned.
FAULT_STATES: dict[str, tuple[str, ...]] = {
    "arm.timeout": (*_ARM_MOTION, _A),
    "arm.unreachable": ("Approach", "Press"),
    "arm.force_spike": ("Press",),
    "arm.no_contact": ("Press",),
    "arm.wrench_dropout": ("Press", "Record"),
    "arm.retract_timeout": ("Retract", _A),
    "arm.lost": (_A,),
    "camera.timeout": ("Scan",),
    "camera.empty": ("Scan",),
    "camera.nan": ("Scan",),
    "stethoscope.timeout": ("Record",),
    "stethoscope.silent": ("Record",),
    "stethoscope.clipped": ("Record",),
    "device.lost": (*_DEVICE_CALLS, _A),
    "payload.malformed": (*_DEVICE_CALLS, _A),
    "operator.abort": ARMABLE_STATES,
}

_SPEC_RE = re.compile(r"^\s*(?P<kind>[a-z_]+\.[a-z_]+)@(?P<state>[A-Za-z]+)(?::(?P<count>\d+))?\s*$")


class FaultSpecError(ValueError):
    """A ``--fault`` spec could not be understood."""


@dataclass(frozen=True)
class FaultSpec:
    """One armed fault: ``kind`` (a key of :data:`FAULT_KINDS`) in exam state ``state``, ``count`` times."""

    kind: str
    state: str
    count: int = 1

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise FaultSpecError(f"unknown fault kind {self.kind!r}; valid kinds: {', '.join(FAULT_KINDS)}")
        valid = FAULT_STATES[self.kind]
        if self.state not in valid:
            raise FaultSpecError(
                f"fault {self.kind} cannot happen in state {self.state!r}; valid states for it: {', '.join(valid)}"
            )
        if not isinstance(self.count, int) or isinstance(self.count, bool) or self.count < 1:
            raise FaultSpecError(f"fault count {self.count!r} must be a positive integer")

    def __str__(self) -> str:
        return f"{self.kind}@{self.state}" + (f":{self.count}" if self.count != 1 else "")


def parse_fault(text: str) -> FaultSpec:
    """Parse ``KIND@STATE`` or ``KIND@STATE:COUNT`` (e.g. ``arm.timeout@Press``, ``stethoscope.silent@Record:2``)."""
    m = _SPEC_RE.match(text) if isinstance(text, str) else None
    if m is None:
        raise FaultSpecError(
            f"fault spec {text!r} is not KIND@STATE[:COUNT] (e.g. arm.timeout@Press); "
            f"valid kinds: {', '.join(FAULT_KINDS)}; states: {', '.join(ARMABLE_STATES)}"
        )
    return FaultSpec(m["kind"], m["state"], int(m["count"]) if m["count"] else 1)


class FaultInjector:
    """The shared armed-fault table of one exam: which faults are left, and a record of those injected.

    ``take(kinds)`` spends one shot of the first armed spec whose kind is in ``kinds`` and whose state is
    the exam's current state, and returns its kind (or ``None``). Thread-safe (state streams call it from
    device threads)."""

    def __init__(
        self,
        specs: Sequence[FaultSpec],
        state: Callable[[], str],
        on_inject: Callable[[FaultSpec, str], None] | None = None,
    ) -> None:
        self._left = {i: s.count for i, s in enumerate(specs)}
        self._specs = list(specs)
        self._state = state
        self._on_inject = on_inject
        self._lock = threading.Lock()
        self.injected: list[tuple[str, str, str]] = []  # (kind, state, what)
        self._dropout_active: dict[int, bool] = {}

    def current_state(self) -> str:
        return self._state()

    def take(self, kinds: Sequence[str], what: str) -> str | None:
        st = self._state()
        with self._lock:
            for i, s in enumerate(self._specs):
                if s.kind in kinds and s.state == st and self._left[i] > 0:
                    self._left[i] -= 1
                    self.injected.append((s.kind, st, what))
                    spec = s
                    break
            else:
                return None
        if self._on_inject is not None:
            self._on_inject(spec, what)
        return spec.kind

    def dropout(self, what: str) -> bool:
        """Whether arm state samples are dropped now (``arm.wrench_dropout``): active for the whole of each of
        the first ``count`` visits of its state."""
        st = self._state()
        fire: FaultSpec | None = None
        drop = False
        with self._lock:
            for i, s in enumerate(self._specs):
                if s.kind != "arm.wrench_dropout":
                    continue
                active = self._dropout_active.get(i, False)
                if s.state == st and (active or self._left[i] > 0):
                    if not active:
                        self._left[i] -= 1
                        self._dropout_active[i] = True
                        self.injected.append((s.kind, st, what))
                        fire = s
                    drop = True
                elif active:
                    self._dropout_active[i] = False
        if fire is not None and self._on_inject is not None:
            self._on_inject(fire, what)
        return drop

    def remaining(self) -> list[FaultSpec]:
        """The specs with shots left."""
        with self._lock:
            return [
                FaultSpec(s.kind, s.state, self._left[i])
                for i, s in enumerate(self._specs)
                if self._left[i] > 0
            ]


def _common(inj: FaultInjector, dev: Device, what: str, act: Callable[[], object]) -> object:
    """``device.lost`` (before acting) and ``payload.malformed`` (after acting), shared by every device."""
    if inj.take(("device.lost",), what):
        raise DeviceLost(
            dev.family, f"liveliness token of {dev.device_id} disappeared during {what} (injected)"
        )
    out = act()
    if inj.take(("payload.malformed",), what):
        raise PayloadError(dev.family, f"reply to {what} is malformed: not JSON (injected)")
    return out


_D = TypeVar("_D", bound=Device)


class _Faulty(Wrapper[_D]):
    """What every fault-injecting wrapper shares: it forwards the lifecycle to the wrapped device."""

    def __init__(self, inner: _D, inj: FaultInjector) -> None:
        self.inner = inner
        self.inj = inj

    @property
    def device_id(self) -> str:
        return f"{self.inner.device_id}+faults"


class FaultyArm(_Faulty[Arm], Arm):
    """An :class:`Arm` with injected faults (see module doc)."""

    def __init__(self, inner: Arm, inj: FaultInjector) -> None:
        super().__init__(inner, inj)
        self._last_state: ArmState | None = None
        self._lost_in: str | None = None  # arm.lost: the state in which the link dropped

    def _is_lost(self) -> bool:
        """``arm.lost``: the link stays down for the rest of the state it dropped in."""
        if self._lost_in is not None and self._lost_in != self.inj.current_state():
            self._lost_in = None
        return self._lost_in is not None

    def _check_lost(self, what: str) -> None:
        if self._is_lost():
            raise DeviceLost(
                "arm", f"no link to {self.inner.device_id}: it was lost in {self._lost_in} ({what} not sent; injected)"
            )

    def _motion(self, what: str, act: Callable[[], MoveResult]) -> MoveResult:
        self._check_lost(what)
        if self.inj.take(("arm.lost",), what):
            self._lost_in = self.inj.current_state()
            raise DeviceLost(
                "arm", f"liveliness token of {self.inner.device_id} disappeared: {what} not done (injected arm.lost)"
            )

        def run() -> MoveResult:
            out = act()
            if self.inj.take(("arm.timeout",), what):
                raise DeviceTimeout("arm", f"no reply to {what} (injected; the arm did move)")
            return out

        return _common(self.inj, self, what, run)  # type: ignore[return-value]

    def home(self, req: HomeRequest) -> MoveResult:
        return self._motion(req.TYPE, lambda: self.inner.home(req))

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        self._check_lost(req.TYPE)
        if self.inj.take(("arm.unreachable",), req.TYPE):
            raise DeviceFault(
                "arm",
                f"pose {tuple(round(x, 4) for x in req.pose[:3])} is unreachable (injected)",
                kind="unreachable",
            )
        return self._motion(req.TYPE, lambda: self.inner.move_linear(req))

    def retract(self, req: RetractRequest) -> MoveResult:
        self._check_lost(req.TYPE)
        if self.inj.take(("arm.retract_timeout",), req.TYPE):
            raise DeviceTimeout("arm", "no reply to arm.retract: the arm stalled where it was, it did not move (injected)")
        return self._motion(req.TYPE, lambda: self.inner.retract(req))

    def press(self, req: PressRequest) -> PressResult:
        self._check_lost(req.TYPE)
        if self.inj.take(("arm.unreachable",), req.TYPE):
            raise DeviceFault("arm", "the press line leaves the arm's reach (injected)", kind="unreachable")

        def run() -> PressResult:
            out = self.inner.press(req)
            kind = self.inj.take(("arm.force_spike", "arm.no_contact", "arm.timeout"), req.TYPE)
            if kind == "arm.timeout":
                raise DeviceTimeout("arm", "no reply to arm.press (injected; the arm did press)")
            if kind == "arm.force_spike":
                return _spike(out, 1.5 * req.force_limit)
            if kind == "arm.no_contact":
                z = np.zeros_like(np.asarray(out.trace_force, dtype=float))
                return out.replace(
                    contact=False, force_n=0.0, trace_force=z, trace_depth=z.copy(), reason="no_contact"
                )
            return out

        return _common(self.inj, self, req.TYPE, run)  # type: ignore[return-value]

    def stop(self, req: StopRequest) -> Stopped:
        # never faulted (the exam's last resort must stay testable on its own), except by a lost arm
        self._check_lost(req.TYPE)
        return self.inner.stop(req)

    def state(self) -> ArmState:
        self._check_lost("arm.state")
        if self.inj.dropout("arm.state"):
            if self._last_state is None:
                raise DeviceTimeout("arm", "no arm state sample yet (injected wrench dropout)")
            return self._last_state  # the stream is stale: the latest sample is the one before the dropout
        st = self.inner.state()
        self._last_state = st
        return st

    def subscribe(self, callback: Callable[[ArmState], None]) -> None:
        def filtered(s: ArmState) -> None:
            if not self._is_lost() and not self.inj.dropout("arm.state"):
                self._last_state = s
                callback(s)

        self.inner.subscribe(filtered)


def _spike(out: PressResult, peak: float) -> PressResult:
    f = np.array(out.trace_force, dtype=float, copy=True)
    if f.size == 0:
        t = np.zeros(1)
        return out.replace(
            force_n=peak, trace_t=t, trace_force=np.array([peak]), trace_depth=t.copy(), reason="force_limit"
        )
    k = f.size // 2
    f[k] = peak
    return out.replace(
        force_n=peak,
        trace_t=np.asarray(out.trace_t)[: k + 1].copy(),
        trace_force=f[: k + 1],
        trace_depth=np.asarray(out.trace_depth)[: k + 1].copy(),
        reason="force_limit",
    )


class FaultyCamera(_Faulty[DepthCamera], DepthCamera):
    def scan(self, req: ScanRequest) -> PointCloud:
        def run() -> PointCloud:
            if self.inj.take(("camera.timeout",), req.TYPE):
                self.inner.scan(req)
                raise DeviceTimeout("camera", "no reply to camera.scan (injected)")
            out = self.inner.scan(req)
            kind = self.inj.take(("camera.empty", "camera.nan"), req.TYPE)
            if kind == "camera.empty":
                e = np.zeros((0, 3), dtype=np.float32)
                return out.replace(points=e, normals=e.copy())
            if kind == "camera.nan":
                pts = np.array(out.points, dtype=np.float32, copy=True)
                bad = (np.arange(len(pts)) % 10) < 3
                pts[bad] = np.nan
                nrm = np.array(out.normals, dtype=np.float32, copy=True)
                if len(nrm) == len(pts):
                    nrm[bad] = np.nan
                return out.replace(points=pts, normals=nrm)
            return out

        return _common(self.inj, self, req.TYPE, run)  # type: ignore[return-value]


class FaultyStethoscope(_Faulty[Stethoscope], Stethoscope):
    def record(self, req: RecordRequest) -> Audio:
        def run() -> Audio:
            out = self.inner.record(req)
            kind = self.inj.take(
                ("stethoscope.timeout", "stethoscope.silent", "stethoscope.clipped"), req.TYPE
            )
            if kind == "stethoscope.timeout":
                raise DeviceTimeout("stethoscope", "no reply to stethoscope.record (injected; it did record)")
            if kind == "stethoscope.silent":
                return out.replace(samples=np.zeros_like(np.asarray(out.samples, dtype=np.float32)))
            if kind == "stethoscope.clipped":
                return out.replace(samples=_clip(np.asarray(out.samples, dtype=np.float32)))
            return out

        return _common(self.inj, self, req.TYPE, run)  # type: ignore[return-value]


def _clip(x: np.ndarray) -> np.ndarray:
    """Saturate: gain ``1 / median(|x|)`` (so about half the samples reach full scale), then clip to [-1, 1]."""
    a = np.abs(x[np.isfinite(x)])
    med = float(np.median(a[a > 0])) if np.any(a > 0) else 0.0
    if med == 0.0:  # silence cannot clip; a real saturated input shows full-scale rails
        return np.where(np.arange(x.size) % 2 == 0, 1.0, -1.0).astype(np.float32)
    return np.clip(x / med, -1.0, 1.0).astype(np.float32)


class FaultyOperator(_Faulty[Operator], Operator):
    def poll(self) -> list[OperatorInput]:
        out = list(self.inner.poll())
        st_name = self.inj.current_state()
        if self.inj.take(("operator.abort",), "operator.poll"):
            out.append(
                AbortRequest(
                    reason=f"operator abort in {st_name} (injected fault)", operator="fault-injection"
                )
            )
        return out

    def show(self, status: dict[str, object]) -> None:
        self.inner.show(status)


def inject_faults(
    devices: Devices,
    specs: Sequence[FaultSpec],
    state: Callable[[], str],
    on_inject: Callable[[FaultSpec, str], None] | None = None,
) -> Devices:
    """Wrap every device of ``devices`` so that the armed ``specs`` fire when ``state()`` is their state.

    ``on_inject(spec, what)`` is called each time a fault fires (``what`` is the request type), so the exam
    can log a note. With no specs the devices are returned unwrapped. The wrappers share one
    :class:`FaultInjector`, reachable as ``result.arm.inj`` when faults are armed.
    """
    specs = list(specs)
    if not specs:
        return devices
    for s in specs:
        if not isinstance(s, FaultSpec):
            raise FaultSpecError(f"expected FaultSpec values (use parse_fault), got {type(s).__name__}")
    inj = FaultInjector(specs, state, on_inject)
    return Devices(
        arm=FaultyArm(devices.arm, inj),
        camera=FaultyCamera(devices.camera, inj),
        stethoscope=FaultyStethoscope(devices.stethoscope, inj),
        operator=FaultyOperator(devices.operator, inj),
        interrupt=devices.interrupt,
    )

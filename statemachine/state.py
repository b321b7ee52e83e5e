"""The exam state as a fold of events: ``fold(events) -> ExamState``.

Nothing else holds the exam's state: the live exam applies each event it emits with :func:`apply`,
and anyone holding the log can rebuild the same state. Folding checks the envelope: ``seq`` must
start at 1 and increase by exactly one, within one session.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from auscultate.logs import messages as m
from auscultate.logs.codec import Event, Message


class FoldError(ValueError):
    """The event sequence is not a valid history (gap, repeat, mixed sessions)."""


@dataclass
class RegionSummary:
    structure: str
    side: str
    region: str
    attempts: int = 0
    best_quality: float | None = None
    best_index: int | None = None
    best_point: tuple[float, float, float] | None = None
    reason: str = ""
    done: bool = False


@dataclass
class ExamState:
    session_id: str = ""
    last_seq: int = 0
    t_ns: int = 0
    state: str = "Idle"
    phase: str = ""
    seed: int | None = None
    patient: str = ""
    started: bool = False
    registrations: dict[str, m.Registration] = field(default_factory=dict)
    reviews: dict[str, str] = field(default_factory=dict)
    regions: dict[str, RegionSummary] = field(default_factory=dict)
    current_region: str = ""
    selections: dict[str, int] = field(default_factory=dict)  # region key -> locations selected in it
    attempt: int = 0
    last_quality: float | None = None
    auscultations: int = 0
    in_contact: bool = False
    stethoscope_off: bool = True
    homed: bool = False  # unknown until the arm reports home: the first Scan homes it
    last_force_n: float = 0.0
    faults: list[str] = field(default_factory=list)
    rejected_triggers: int = 0
    last_request: str = ""
    paused: bool = False
    done: bool = False
    aborted: bool = False
    abort_reason: str = ""
    alarm: str = ""  # the abort's alarm: the stethoscope may still be on the patient
    events: int = 0

    @property
    def finished(self) -> bool:
        return self.done or self.aborted

    def region_key(self, structure: str, side: str, region: str) -> str:
        return f"{side}:{structure}:{region}"


def apply(s: ExamState, ev: Event) -> ExamState:
    """Apply one event to ``s`` in place (and return it)."""
    if s.last_seq == 0:
        if ev.seq != 1:
            raise FoldError(f"the log starts at seq {ev.seq}, expected 1 (events are missing at the start)")
        s.session_id = ev.session_id
    else:
        if ev.session_id != s.session_id:
            raise FoldError(f"event seq {ev.seq} belongs to session {ev.session_id!r}, not {s.session_id!r}")
        if ev.seq == s.last_seq:
            raise FoldError(f"seq {ev.seq} appears twice ({ev.type})")
        if ev.seq != s.last_seq + 1:
            kind = "gap" if ev.seq > s.last_seq else "out of order"
            raise FoldError(f"seq {kind}: after {s.last_seq} comes {ev.seq} ({ev.type})")
    s.last_seq = ev.seq
    s.t_ns = ev.t_ns
    s.events += 1
    handler = _FOLD.get(type(ev.payload))
    if handler is not None:
        handler(s, ev.payload)
    return s


def fold(events: Iterable[Event]) -> ExamState:
    """The exam state that the events describe; raises :class:`FoldError` on a gap or a repeat in seq."""
    s = ExamState()
    for ev in events:
        apply(s, ev)
    return s


# --------------------------------------------------------------------------- what each event changes
_FOLD: dict[type[Message], Callable[[ExamState, Any], None]] = {}


def _on(*types: type[Message]) -> Callable[[Callable[[ExamState, Any], None]], Callable[[ExamState, Any], None]]:
    """Register the fold step of these message types (one table; types not in it change nothing)."""

    def register(fn: Callable[[ExamState, Any], None]) -> Callable[[ExamState, Any], None]:
        for t in types:
            assert t not in _FOLD, f"{t.__name__} folded twice"
            _FOLD[t] = fn
        return fn

    return register


@_on(m.ExamStarted)
def _started(s: ExamState, p: m.ExamStarted) -> None:
    s.started, s.seed, s.patient = True, p.seed, p.patient


@_on(m.Transition)
def _transition(s: ExamState, p: m.Transition) -> None:
    s.state = p.dest
    if p.phase:
        s.phase = p.phase


@_on(m.Registration)
def _registration(s: ExamState, p: m.Registration) -> None:
    s.registrations[p.side] = p


@_on(m.ReviewDecision)
def _review(s: ExamState, p: m.ReviewDecision) -> None:
    s.reviews[p.side] = p.decision


@_on(m.RegionPlan)
def _plan(s: ExamState, p: m.RegionPlan) -> None:
    for name in p.region_names:
        s.regions.setdefault(s.region_key(p.structure, p.side, name), RegionSummary(p.structure, p.side, name))


@_on(m.LocationSelected)
def _selected(s: ExamState, p: m.LocationSelected) -> None:
    s.current_region, s.attempt = p.region, p.attempt
    s.selections[s.region_key(p.structure, p.side, p.region)] = p.attempt


@_on(*m.RETRACTING_REQUESTS, m.MoveLinearRequest, m.PressRequest)
def _arm_request(s: ExamState, p: Message) -> None:
    s.last_request = p.TYPE


@_on(m.MoveResult)
def _moved(s: ExamState, p: m.MoveResult) -> None:
    if p.ok and s.last_request in ("arm.retract", "arm.home"):
        s.in_contact, s.stethoscope_off = False, True
    s.homed = p.ok and s.last_request == "arm.home"


@_on(m.PressResult)
def _pressed(s: ExamState, p: m.PressResult) -> None:
    s.last_force_n = p.force_n
    s.in_contact = p.contact
    s.stethoscope_off = not p.contact


@_on(m.QualityEstimated)
def _quality(s: ExamState, p: m.QualityEstimated) -> None:
    s.last_quality = p.quality
    s.auscultations += 1
    r = s.regions.get(s.region_key(p.structure, p.side, p.region))
    if r is not None:
        r.attempts += 1
        if r.best_quality is None or p.quality > r.best_quality:
            r.best_quality, r.best_index = p.quality, p.index


@_on(m.RegionDone)
def _region_done(s: ExamState, p: m.RegionDone) -> None:
    r = s.regions.setdefault(s.region_key(p.structure, p.side, p.region), RegionSummary(p.structure, p.side, p.region))
    r.done, r.reason, r.best_point = True, p.reason, p.best_point
    if p.best_quality is not None:
        r.best_quality, r.best_index = p.best_quality, p.best_index


@_on(m.DeviceFault)
def _fault(s: ExamState, p: m.DeviceFault) -> None:
    s.faults.append(f"{p.device}.{p.kind}: {p.detail}")


@_on(m.TriggerRejected)
def _rejected(s: ExamState, p: m.TriggerRejected) -> None:
    s.rejected_triggers += 1


@_on(m.PauseRequest)
def _paused(s: ExamState, p: m.PauseRequest) -> None:
    s.paused = p.paused


@_on(m.ExamDone)
def _done(s: ExamState, p: m.ExamDone) -> None:
    s.done = True


@_on(m.ExamAborted)
def _aborted(s: ExamState, p: m.ExamAborted) -> None:
    s.aborted, s.abort_reason, s.alarm = True, p.reason, p.alarm
    s.stethoscope_off, s.homed = p.stethoscope_off, p.homed

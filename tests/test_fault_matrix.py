"""Every injectable fault at every state where it can happen: the exam recovers or aborts safely, as
documented in docs/faults.md, the stethoscope always ends off the patient and the log says why."""

from __future__ import annotations

import pytest

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.faults import FAULT_STATES, inject_faults, parse_fault
from auscultate.logs import messages as m
from auscultate.logs.codec import Event
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.exam import EXIT_ABORTED, EXIT_DONE, Exam
from auscultate.statemachine.state import fold
from tests.fakes import ScriptedOperator, fake_components, fake_devices

#: the documented outcome of each fault (docs/faults.md): "recover" ends Done, "abort" ends Abort
OUTCOME: dict[str, str] = {
    "arm.timeout": "abort",
    "arm.unreachable": "recover",
    "arm.force_spike": "abort",
    "arm.no_contact": "recover",
    "arm.wrench_dropout": "abort",
    "arm.retract_timeout": "abort",
    "arm.lost": "abort",  # only in Abort: see ABORT_OUTCOME
    "camera.timeout": "recover",
    "camera.empty": "recover",
    "camera.nan": "recover",
    "stethoscope.timeout": "recover",
    "stethoscope.silent": "recover",
    "stethoscope.clipped": "recover",
    "device.lost": "abort",
    "payload.malformed": "abort",
    "operator.abort": "abort",
}
#: payload.malformed on the stethoscope is retried once (in Scan the first call is the arm going home,
#: so the malformed reply is the arm's, and the exam aborts)
OUTCOME_AT = {("payload.malformed", "Record"): "recover"}

CASES = [(k, s) for k, states in FAULT_STATES.items() for s in states if s not in ("Done", "Abort")]


def run_with_fault(kind: str, state: str):
    clock = SimClock()
    op = ScriptedOperator()
    devices, arm = fake_devices(clock, op)
    holder: list[Exam] = []
    faulty = inject_faults(devices, [parse_fault(f"{kind}@{state}")], lambda: holder[0].machine.state if holder else "Idle")
    events: list[Event] = []
    exam = Exam(ExamConfig(phases=("front:heart", "back:lung")), faulty, clock, seed=0, session_id="f",
                components=fake_components(), on_event=events.append)
    holder.append(exam)
    op.state = lambda: exam.machine.state
    return exam.run(), events, arm


def test_every_fault_kind_has_a_documented_outcome():
    assert set(OUTCOME) == set(FAULT_STATES)


@pytest.mark.parametrize("kind,state", CASES, ids=[f"{k}@{s}" for k, s in CASES])
def test_fault(kind, state):
    res, events, arm = run_with_fault(kind, state)
    expected = OUTCOME_AT.get((kind, state), OUTCOME[kind])
    st = fold(events)  # the log is complete and consistent
    assert not arm.contact, "the stethoscope must end off the patient"
    if expected == "abort":
        assert res.exit_code == EXIT_ABORTED, f"expected an abort, got {res.reason}"
        last = events[-1].payload
        assert isinstance(last, m.ExamAborted) and last.reason and last.stethoscope_off
        assert st.aborted and st.abort_reason == last.reason
    else:
        assert res.exit_code == EXIT_DONE, f"expected recovery, got abort: {res.reason}"
        assert st.done and all(r.done for r in st.regions.values())
    # the fault is visible in the log (a device fault, a warning, a flag or the operator's abort)
    visible = [e for e in events if isinstance(e.payload, (m.DeviceFault, m.AbortRequest, m.AttemptSkipped))
               or (isinstance(e.payload, m.Note) and e.payload.level == "warning")
               or (isinstance(e.payload, m.QualityEstimated) and e.payload.flags)]
    assert visible, "the fault left no trace in the log"


# ------------------------------------------------------------------------------ faults during the abort
#: Faults that hit the abort itself (docs/faults.md, "Faults during the abort"), each armed with a first
#: fault that starts the abort: ``operator.abort@Record`` (the stethoscope is pressed on the patient, the
#: abort must retract) or ``operator.abort@Plan`` (away from the patient: the abort only homes).
#: (abort fault, where the abort starts) -> documented (stethoscope_off, homed)
ABORT_OUTCOME: dict[tuple[str, str], tuple[bool, bool]] = {
    ("arm.timeout@Abort", "Record"): (True, True),  # the retract was done, its reply lost: the state says off
    ("arm.timeout@Abort:2", "Record"): (True, False),  # ... and the home's reply lost too
    ("arm.retract_timeout@Abort", "Record"): (True, True),  # stalled once: stop, still in contact, retract again
    ("arm.retract_timeout@Abort:2", "Record"): (False, False),  # stalled twice: alarm, no home
    ("arm.lost@Abort", "Record"): (False, False),  # nothing reaches the arm: alarm
    ("device.lost@Abort", "Record"): (True, True),  # lost once, back for the second retract
    ("device.lost@Abort:2", "Record"): (False, False),
    ("payload.malformed@Abort", "Record"): (True, True),  # the retract was done: the state says off
    ("operator.abort@Abort", "Record"): (True, True),  # a second abort: logged, ignored
    ("operator.abort@Abort:2", "Record"): (True, True),
    ("arm.timeout@Abort", "Plan"): (True, False),  # nothing to retract: the home's reply is lost
    ("arm.lost@Abort", "Plan"): (True, False),
    ("device.lost@Abort", "Plan"): (True, False),
    ("payload.malformed@Abort", "Plan"): (True, False),
    ("operator.abort@Abort", "Plan"): (True, True),
}
ABORT_CASES = sorted(ABORT_OUTCOME)


def run_with_faults(specs: list[str]):
    clock = SimClock()
    op = ScriptedOperator()
    devices, arm = fake_devices(clock, op)
    holder: list[Exam] = []
    faulty = inject_faults(devices, [parse_fault(s) for s in specs], lambda: holder[0].machine.state if holder else "Idle")
    events: list[Event] = []
    exam = Exam(ExamConfig(phases=("front:heart", "back:lung")), faulty, clock, seed=0, session_id="f",
                components=fake_components(), on_event=events.append)
    holder.append(exam)
    op.state = lambda: exam.machine.state
    return exam.run(), events, arm, faulty.arm.inj  # type: ignore[attr-defined]


def test_every_abort_fault_has_a_documented_outcome():
    kinds = {k for k, states in FAULT_STATES.items() if "Abort" in states}
    assert kinds == {parse_fault(spec).kind for spec, _ in ABORT_OUTCOME}
    assert all(parse_fault(spec).state == "Abort" for spec, _ in ABORT_OUTCOME)


@pytest.mark.parametrize("spec,start", ABORT_CASES, ids=[f"{s}-from-{w}" for s, w in ABORT_CASES])
def test_fault_during_the_abort(spec, start):
    res, events, arm, inj = run_with_faults([f"operator.abort@{start}", spec])
    off, homed = ABORT_OUTCOME[(spec, start)]
    assert res.exit_code == EXIT_ABORTED
    assert any(k == parse_fault(spec).kind and s == "Abort" for k, s, _ in inj.injected), "the abort fault never fired"
    aborted = [e for e in events if isinstance(e.payload, m.ExamAborted)]
    assert len(aborted) == 1 and events[-1] is aborted[0], "exactly one abort record, last in the log"
    rec = aborted[0].payload
    assert rec.state == start and rec.reason.startswith("operator abort") and f"in {start}" in rec.reason
    assert (rec.stethoscope_off, rec.homed) == (off, homed), rec
    # the record never claims the stethoscope off when it is on, and says so loudly when it may be on
    assert rec.stethoscope_off == (not arm.contact)
    assert bool(rec.alarm) == (not off) and (not off) == ("ALARM" in rec.alarm)
    errors = [e.payload.text for e in events if isinstance(e.payload, m.Note) and e.payload.level == "error"]
    assert errors == ([rec.alarm] if not off else [])
    assert res.alarm == rec.alarm
    i0 = next(i for i, e in enumerate(events) if isinstance(e.payload, m.Transition) and e.payload.dest == "Abort")
    during = [e.payload for e in events[i0:]]
    assert sum(isinstance(e.payload, m.Transition) and e.payload.dest == "Abort" for e in events) == 1
    if not off:  # never a joint-space home from a pose on the patient
        assert not any(isinstance(p, m.HomeRequest) for p in during)
    retracts = sum(isinstance(p, m.RetractRequest) for p in during)
    assert retracts <= 2 and (retracts == 0) == (start == "Plan")
    if parse_fault(spec).kind == "operator.abort":
        dups = [p for p in during if isinstance(p, m.AbortRequest)]
        ignored = [p for p in during if isinstance(p, m.Note) and p.text.startswith("duplicate abort ignored")]
        assert len(dups) == len(ignored) == parse_fault(spec).count
    else:
        assert any(isinstance(p, m.DeviceFault) for p in during), "the fault left no trace in the abort's log"
    st = fold(events)
    assert st.aborted and st.stethoscope_off == off and st.homed == homed
    # bounded: at most two retracts and one home, no waiting
    assert (events[-1].t_ns - events[i0].t_ns) / 1e9 < 30.0


def test_two_aborts_in_one_poll_are_both_logged_and_one_is_processed():
    clock = SimClock()
    op = ScriptedOperator(script=[("Record", m.AbortRequest(reason="first", operator="alice")),
                                  ("Record", m.AbortRequest(reason="second", operator="alice")),
                                  ("Record", m.PauseRequest(paused=True))])
    devices, arm = fake_devices(clock, op)
    events: list[Event] = []
    exam = Exam(ExamConfig(phases=("front:heart",)), devices, clock, seed=0, session_id="d",
                components=fake_components(), on_event=events.append)
    op.state = lambda: exam.machine.state
    res = exam.run()
    assert res.exit_code == EXIT_ABORTED and res.reason == "operator abort: first"
    payloads = [e.payload for e in events]
    assert [p.reason for p in payloads if isinstance(p, m.AbortRequest)] == ["first", "second"]
    assert any(isinstance(p, m.PauseRequest) for p in payloads)
    notes = [p.text for p in payloads if isinstance(p, m.Note)]
    assert sum(t.startswith("duplicate abort ignored (from alice: second)") for t in notes) == 1
    assert sum(t.startswith("operator input operator.pause ignored") for t in notes) == 1
    rec = payloads[-1]
    assert isinstance(rec, m.ExamAborted) and rec.stethoscope_off and rec.homed and not arm.contact
    assert sum(isinstance(p, m.ExamAborted) for p in payloads) == 1


def test_a_retract_that_stalls_part_way_is_retried_for_what_is_left():
    """A retract that moves 5 mm (still pressed: the stethoscope is 8.75 mm deep) and then stalls without
    a reply: the second retract asks for the first one's distance less the 5 mm done."""
    from auscultate.adapters.contracts import DeviceTimeout

    clock = SimClock()
    op = ScriptedOperator(script=[("Record", m.AbortRequest(reason="stall test"))])
    devices, arm = fake_devices(clock, op)
    real_retract = arm.retract
    stalls = [1]

    def retract(req):
        if not stalls:
            return real_retract(req)
        stalls.pop()
        arm.commands.append("retract")
        arm.pose = (arm.pose[0], arm.pose[1], arm.pose[2] + 0.005, *arm.pose[3:])
        raise DeviceTimeout("arm", "stalled 5 mm out")

    arm.retract = retract  # type: ignore[method-assign]
    events: list[Event] = []
    exam = Exam(ExamConfig(phases=("front:heart",)), devices, clock, seed=0, session_id="p",
                components=fake_components(), on_event=events.append)
    op.state = lambda: exam.machine.state
    res = exam.run()
    reqs = [e.payload for e in events if isinstance(e.payload, m.RetractRequest)]
    first, second = reqs[-2], reqs[-1]
    assert second.distance == pytest.approx(first.distance - 0.005)
    rec = events[-1].payload
    assert isinstance(rec, m.ExamAborted) and rec.stethoscope_off and rec.homed and not arm.contact
    assert res.exit_code == EXIT_ABORTED and res.alarm == ""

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

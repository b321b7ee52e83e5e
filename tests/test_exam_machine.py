"""The exam machine driven by scripted fakes: every state to Done, and Abort from every state."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import pytest

from auscultate.adapters.contracts import SimClock
from auscultate.logs import messages as m
from auscultate.logs.codec import Event
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.exam import EXIT_ABORTED, EXIT_DONE, Exam
from auscultate.statemachine.machine import STATES, TERMINAL, ExamMachine, ExamModel, InvalidTrigger
from auscultate.statemachine.state import FoldError, fold
from tests.fakes import ScriptedOperator, fake_components, fake_devices


def run_exam(script=None, cfg: ExamConfig | None = None, seed: int = 1, silent_takes=(), crossing_refusals=0):
    clock = SimClock()
    op = ScriptedOperator(script=list(script or []))
    devices, arm = fake_devices(clock, op)
    devices.stethoscope.silent_takes = set(silent_takes)
    arm.crossing_refusals = crossing_refusals
    events: list[Event] = []
    exam = Exam(cfg or ExamConfig(), devices, clock, seed=seed, session_id="test", components=fake_components(), on_event=events.append)
    op.state = lambda: exam.machine.state
    res = exam.run()
    return res, events, arm


def test_full_exam_visits_every_working_state_and_ends_done():
    res, events, arm = run_exam()
    assert res.exit_code == EXIT_DONE, res.reason
    visited = {e.payload.dest for e in events if isinstance(e.payload, m.Transition)}
    assert visited == set(STATES) - {"Idle", "Abort"}
    st = fold(events)
    assert st.done and not st.aborted
    assert st.stethoscope_off and st.homed
    # 12 regions (4 heart, 4 front lung, 4 back lung), each with at least one estimate
    assert len(st.regions) == 12
    assert all(r.done and r.attempts >= 1 for r in st.regions.values())
    assert arm.commands[-1] == "home" and not arm.contact


def test_seq_is_strictly_increasing_and_time_never_goes_back():
    _, events, _ = run_exam()
    assert [e.seq for e in events] == list(range(1, len(events) + 1))
    t = [e.t_ns for e in events]
    assert all(b >= a for a, b in zip(t, t[1:], strict=False))
    assert t[-1] > 60e9  # 12 regions of 10 s recordings take over a minute of simulated time


@pytest.mark.parametrize("state", [s for s in STATES if s not in TERMINAL])
def test_abort_from_every_state_leaves_the_stethoscope_off_and_says_why(state):
    res, events, arm = run_exam(script=[(state, m.AbortRequest(reason=f"test abort in {state}"))])
    assert res.exit_code == EXIT_ABORTED
    last = events[-1].payload
    assert isinstance(last, m.ExamAborted)
    assert last.state == state, (last.state, state)
    assert f"test abort in {state}" in last.reason, last.reason
    assert last.stethoscope_off and last.homed
    assert not arm.contact and arm.commands[-1] == "home"
    st = fold(events)
    assert st.aborted and "test abort" in st.abort_reason


def test_invalid_trigger_raises_typed_error_and_is_logged():
    res, events, _ = run_exam()
    model = ExamModel()
    mm = ExamMachine(model, lambda *a: None)
    with pytest.raises(InvalidTrigger, match="not valid in state 'Idle'"):
        mm.fire("pressed")
    clock = SimClock()
    devices, _ = fake_devices(clock)
    got: list[Event] = []
    exam = Exam(ExamConfig(), devices, clock, seed=0, session_id="t", components=fake_components(), on_event=got.append)
    with pytest.raises(InvalidTrigger):
        exam.fire("retracted")
    assert isinstance(got[-1].payload, m.TriggerRejected) and got[-1].payload.trigger == "retracted"


def test_fold_rejects_gap_and_repeat():
    _, events, _ = run_exam()
    with pytest.raises(FoldError, match="gap"):
        fold(events[:5] + events[6:])
    with pytest.raises(FoldError, match="twice"):
        fold(events[:5] + [events[4]] + events[5:])
    with pytest.raises(FoldError, match="starts at seq"):
        fold(events[1:])


def test_same_seed_same_decisions():
    _, a, _ = run_exam(seed=3)
    _, b, _ = run_exam(seed=3)
    from auscultate.logs.codec import encode_event

    assert [encode_event(e) for e in a] == [encode_event(e) for e in b]


def _takes(events):
    """The transitions Estimate -> Record, the recordings and the estimates logged."""
    rerecords = [
        e.payload
        for e in events
        if isinstance(e.payload, m.Transition) and e.payload.source == "Estimate" and e.payload.dest == "Record"
    ]
    records = [e.payload for e in events if isinstance(e.payload, m.Audio)]
    estimates = [e.payload for e in events if isinstance(e.payload, m.QualityEstimated)]
    return rerecords, records, estimates


def test_silent_recording_is_recorded_again_once():
    # the first take of the exam is silent although the chest piece is in contact
    cfg = ExamConfig(phases=("front:heart",))
    res, events, _ = run_exam(cfg=cfg, silent_takes={1})
    assert res.exit_code == EXIT_DONE, res.reason
    rerecords, records, estimates = _takes(events)
    assert len(rerecords) == 1 and rerecords[0].trigger == "rerecord"
    assert len(records) == len(estimates) + 1  # one take more than scored attempts
    first = estimates[0]
    assert first.attempt == 1 and first.flags == () and first.quality > 0.05  # the second take is scored
    notes = [e.payload.text for e in events if isinstance(e.payload, m.Note) and "recording again" in e.payload.text]
    assert notes == ["recording flagged silent; recording again"]
    # the same exam without the silent take: no re-record, the same first estimate
    _, clean, _ = run_exam(cfg=cfg)
    r0, rec0, est0 = _takes(clean)
    assert r0 == [] and len(rec0) == len(est0)
    assert est0[0].quality == pytest.approx(first.quality, abs=1e-9)


def test_second_silent_take_is_scored_zero_not_recorded_a_third_time():
    cfg = ExamConfig(phases=("front:heart",))
    res, events, _ = run_exam(cfg=cfg, silent_takes={1, 2})
    assert res.exit_code == EXIT_DONE, res.reason
    rerecords, records, estimates = _takes(events)
    assert len(rerecords) == 1  # rerecord_silent = 1: once, then the silent take is accepted
    assert estimates[0].quality == 0.0 and "silent" in estimates[0].flags
    assert estimates[1].flags == ()


def test_each_attempt_starts_with_a_fresh_record_its_own_re_record_allowance():
    """The per-attempt values live in one record, new at each selected location: a silent take in the
    second attempt is recorded again although the first attempt already used its re-record."""
    cfg = ExamConfig(phases=("front:heart",))
    res, events, _ = run_exam(cfg=cfg, silent_takes={1, 3})
    assert res.exit_code == EXIT_DONE, res.reason
    rerecords, records, estimates = _takes(events)
    assert len(rerecords) == 2 and len(records) == len(estimates) + 2
    selected = [e.seq for e in events if isinstance(e.payload, m.LocationSelected)]
    redone = [e.seq for e in events if isinstance(e.payload, m.Transition) and e.payload.trigger == "rerecord"]
    assert selected[0] < redone[0] < selected[1] < redone[1] < selected[2]  # one in each of two attempts
    assert estimates[0].flags == () and estimates[1].flags == ()  # both re-takes were scored, not the silent ones


def test_the_fold_holds_what_the_exam_reads_back():
    """Pause, registrations and the abort's reason and alarm are the fold's, not copies in the exam."""
    res, events, _ = run_exam(script=[("Plan", m.AbortRequest(reason="enough"))])
    st = fold(events)
    assert res.state.registrations == st.registrations and set(st.registrations) == {"front"}
    assert res.reason == st.abort_reason and "enough" in res.reason and res.alarm == st.alarm == ""


def _front_names():
    from auscultate.planning.types import FRONT_LANDMARKS

    return [k for k in FRONT_LANDMARKS if not k.startswith("nipple")]


def test_manual_landmarks_go_through_manual_registration_and_set_the_body_frame():
    from tests.fakes import FakeCamera

    pts = np.asarray(FakeCamera(SimClock()).scan(m.ScanRequest(side="front")).points, np.float64)
    # the operator clicks every landmark of the front 2 cm to the patient's right of the scan's centre row
    names = _front_names()
    clicked = {k: tuple(float(v) for v in pts[(i * 97) % len(pts)] + np.array([0.02, 0.0, 0.0])) for i, k in enumerate(names)}
    decision = m.ReviewDecision(side="front", decision="manual", landmarks=clicked, operator="test")
    accept_back = m.ReviewDecision(side="back", decision="accept", operator="test")
    cfg = ExamConfig(autonomy="supervised", phases=("front:heart", "back:lung"))
    res, events, _ = run_exam(script=[("Review", decision), ("Review", accept_back)], cfg=cfg)
    assert res.exit_code == EXIT_DONE, res.reason
    regs = [e.payload for e in events if isinstance(e.payload, m.Registration) and e.payload.side == "front"]
    auto, manual = regs
    assert auto.source == "auto" and manual.source == "manual" and manual.reasons == ("manual",)
    # every clicked landmark is snapped to a scan point, and the frame is fitted to them, not kept
    assert set(manual.landmarks) == set(clicked)
    for v in manual.landmarks.values():
        assert np.min(np.linalg.norm(pts - np.asarray(v), axis=1)) < 1e-6
    assert not np.allclose(manual.body_frame, auto.body_frame)


def test_an_incomplete_manual_set_is_refused_and_the_operator_asked_again():
    names = _front_names()
    partial = m.ReviewDecision(side="front", decision="manual", landmarks={names[0]: (0.0, 0.0, 0.0)}, operator="test")
    accept = m.ReviewDecision(side="front", decision="accept", operator="test")
    accept_back = m.ReviewDecision(side="back", decision="accept", operator="test")
    cfg = ExamConfig(autonomy="supervised", phases=("front:heart", "back:lung"))
    script = [("Review", partial)]
    res, events, _ = run_exam(script=script + [("Review", accept), ("Review", accept_back)], cfg=cfg)
    assert res.exit_code == EXIT_DONE, res.reason
    notes = [e.payload.text for e in events if isinstance(e.payload, m.Note) and "manual landmarks refused" in e.payload.text]
    assert len(notes) == 1 and "lacks landmarks" in notes[0]
    front = [e.payload for e in events if isinstance(e.payload, m.Registration) and e.payload.side == "front"]
    assert [r.source for r in front] == ["auto"]  # the automatic one was accepted afterwards


def test_readme_diagram_is_the_machines_table_drawn_by_transitions():
    import re
    from pathlib import Path

    from auscultate.statemachine.machine import TRANSITIONS, mermaid

    text = mermaid()
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"```mermaid\n(.*?)\n```", readme, re.S)
    assert block is not None and block.group(1) == text, "README's diagram is stale: paste machine.mermaid()"
    edges = set(re.findall(r"^\s*(\w+) --> (\w+): (\w+)$", text, re.M))
    table = {(s.value, d.value, t) for t, s, d in TRANSITIONS}
    aborts = {(s, "Abort", "abort") for s in STATES if s not in TERMINAL}
    assert edges == table | aborts
    assert re.search(r"^\s*\[\*\] --> Idle$", text, re.M)


def test_may_trigger_follows_the_table_and_fire_uses_it():
    from auscultate.statemachine.machine import TRANSITIONS, TRIGGERS

    assert set(TRIGGERS) == {t for t, _, _ in TRANSITIONS} | {"abort"}
    seen: list[tuple[str, str, str]] = []
    model = ExamModel()
    mm = ExamMachine(model, lambda *a: seen.append(a))
    for state in STATES:
        mm.machine.set_state(state, model)
        valid = {t for t in TRIGGERS if model.may_trigger(t)}
        expected = {t for t, s, _ in TRANSITIONS if s == state} | ({"abort"} if state not in TERMINAL else set())
        assert valid == expected, state
    mm.machine.set_state("Review", model)
    mm.fire("reject")
    assert model.state == "Scan" and seen[-1] == ("reject", "Review", "Scan")
    with pytest.raises(InvalidTrigger, match="no such trigger"):
        mm.fire(cast(Any, "jump"))


def test_every_handler_returns_only_outcomes_its_state_has():
    """The handlers name outcomes; the table wires them. A handler (or the helper it returns through)
    that returned a trigger its state has no transition for would fail at run time: read them all."""
    import ast
    import inspect
    import textwrap

    from auscultate.statemachine.machine import TRANSITIONS

    src = ast.parse(textwrap.dedent(inspect.getsource(Exam)))
    funcs = {f.name: f for f in ast.walk(src) if isinstance(f, ast.FunctionDef)}

    def outcomes(name: str) -> set[str]:
        out: set[str] = set()
        for node in ast.walk(funcs[name]):
            if isinstance(node, ast.Return) and node.value is not None:
                v = node.value
                if isinstance(v, ast.Constant) and isinstance(v.value, str):
                    out.add(v.value)
                elif isinstance(v, ast.Call) and isinstance(v.func, ast.Attribute):
                    out |= outcomes(v.func.attr)
        return out

    for state in STATES:
        if state in TERMINAL or state == "Idle":
            assert f"_do_{state}" not in funcs
            continue
        got = outcomes(f"_do_{state}")
        assert got == {t for t, s, _ in TRANSITIONS if s == state}, (state, got)


def test_an_approach_whose_line_crosses_the_patient_goes_home_first_then_tries_again():
    """A "collision" refusal away from home (the line from one side of the torso to the other): the exam
    homes (the arm backs off in front of the patient) and sends the same approach again."""
    cfg = ExamConfig(phases=("front:heart",))
    res, events, arm = run_exam(cfg=cfg, crossing_refusals=1)
    assert res.exit_code == EXIT_DONE, res.reason
    notes = [e.payload.text for e in events if isinstance(e.payload, m.Note) and "too close to the patient" in e.payload.text]
    assert len(notes) == 1 and "going home first" in notes[0]
    i = arm.commands.index("home", 1)  # the first home is the Scan's
    assert arm.commands[i - 1 : i + 2] == ["move_linear", "home", "move_linear"]
    assert not [e for e in events if isinstance(e.payload, m.AttemptSkipped)]
    _, clean, arm0 = run_exam(cfg=cfg)
    assert arm0.commands.count("home") == arm.commands.count("home") - 1

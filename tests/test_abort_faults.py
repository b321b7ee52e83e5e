"""Faults during the abort on the simulated cell (docs/faults.md, "Faults during the abort").

The real exam drives the simulated arm, patient and stethoscope (seed 3, heart on the front); the operator
aborts in Record, with the stethoscope pressed on the patient, and a second fault hits the abort itself.
Each case checks the abort record in the MCAP log read back with the project's reader, what the log says,
where the simulated world left the stethoscope (on the patient or not), the exit code, that the abort takes
a bounded simulated time, and that the log replays identically. The registration (a pure function of the
scan, 3-4 s per call) is computed once per scan and reused; every other part is the real one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.factory import make_devices
from auscultate.logs import messages as m
from auscultate.logs.mcap_log import read_log
from auscultate.planning.kinematics import HOME_JOINTS
from auscultate.replay.replayer import format_report, replay_log
from auscultate.statemachine import exam as exam_module
from auscultate.statemachine.config import load_config
from auscultate.statemachine.exam import EXIT_ABORTED
from auscultate.statemachine.runner import RunOptions, run_with_devices, session_id_for
from tests.fakes import memoised_registration

SEED = 3
OVERRIDES = ["phases=front:heart", "recording.seconds=3", "recording.sample_rate=2000"]
START = "operator.abort@Record"
#: the abort's stop, at most two retracts and one home: well under this much simulated time
ABORT_BOUND_S = 15.0

_REG: dict[tuple[Any, ...], Any] = {}


@pytest.fixture(scope="module")
def components() -> Any:
    return memoised_registration(exam_module.default_components(), _REG)


def run_sim(out: Path, faults: list[str], components: Any) -> tuple[Any, Any, list[Any]]:
    cfg = load_config(None, OVERRIDES)
    clock = SimClock()
    devices, world = make_devices("sim", seed=SEED, clock=clock, sample_rate=cfg.recording.sample_rate)
    assert world is not None
    opts = RunOptions(seed=SEED, out=out, rerun="none", faults=tuple(faults), components=components)
    out.mkdir(parents=True)
    res = run_with_devices(cfg, opts, devices, clock, out, session_id_for(SEED, cfg), world.patient.pseudonym, world=world)
    return res, world, read_log(res.log_path)


def _abort_part(events: list[Any]) -> tuple[int, list[Any]]:
    i0 = next(i for i, e in enumerate(events) if isinstance(e.payload, m.Transition) and e.payload.dest == "Abort")
    return i0, [e.payload for e in events[i0:]]


def _distance_to_skin(world: Any, normal: np.ndarray) -> float:
    """How far the stethoscope's tip is from the patient's skin, looking back along the contact normal."""
    p = np.asarray(world.tool_pose[:3])
    hit = world.raycast(p, -normal, 1.0)
    return float(hit.t) if hit is not None else float("inf")


#: fault during the abort -> (stethoscope_off, homed, retract requests, device faults seen during the abort)
CASES: dict[str, tuple[bool, bool, int, set[str]]] = {
    "arm.timeout@Abort": (True, True, 1, {"timeout"}),  # done, reply lost: the state shows no contact
    "arm.retract_timeout@Abort": (True, True, 2, {"timeout"}),  # stalled once, retracted on the second try
    "arm.retract_timeout@Abort:2": (False, False, 2, {"timeout"}),  # stalled twice: alarm
    "arm.lost@Abort": (False, False, 2, {"lost"}),  # nothing reaches the arm: alarm
    "operator.abort@Abort": (True, True, 1, set()),  # a second abort: ignored
}


@pytest.mark.parametrize("fault", sorted(CASES))
def test_fault_during_the_abort_on_the_simulated_cell(fault, tmp_path, components):
    off, homed, n_retracts, kinds = CASES[fault]
    res, world, events = run_sim(tmp_path / "run", [START, fault], components)
    assert res.result.exit_code == EXIT_ABORTED and res.summary["outcome"] == "aborted"
    rec = events[-1].payload
    assert isinstance(rec, m.ExamAborted), "the log (read back) ends with the abort record"
    assert sum(isinstance(e.payload, m.ExamAborted) for e in events) == 1
    assert rec.state == "Record" and rec.reason == res.result.reason and "operator abort in Record" in rec.reason
    assert (rec.stethoscope_off, rec.homed) == (off, homed)
    i0, during = _abort_part(events)
    sel = [e.payload for e in events if isinstance(e.payload, m.LocationSelected)][-1]
    normal = np.asarray(sel.normal)
    press = [p for p in (e.payload for e in events) if isinstance(p, m.PressResult)][-1]
    assert press.contact, "the abort starts with the stethoscope pressed on the patient"
    # the simulated world: is the stethoscope actually off the patient?
    limit = load_config(None, OVERRIDES).safety.force_limit_n
    if off:
        assert not world.in_contact and world.force_n == 0.0
        assert _distance_to_skin(world, normal) > 0.05 or homed
        if homed:
            np.testing.assert_allclose(world.joints, HOME_JOINTS, atol=1e-9)
        assert rec.alarm == "" and res.result.alarm == ""
    else:
        assert world.in_contact and world.indentation_m > 0.0 and 0.0 < world.force_n <= limit
        np.testing.assert_allclose(world.tool_pose[:3], press.pose[:3], atol=1e-9)  # held where it pressed
        assert rec.alarm.startswith("ALARM: the stethoscope may still be on the patient") and res.result.alarm == rec.alarm
        errors = [p.text for p in during if isinstance(p, m.Note) and p.level == "error"]
        assert errors == [rec.alarm]
        assert not any(isinstance(p, m.HomeRequest) for p in during), "no home from a pose on the patient"
        if "lost" in kinds:
            assert "emergency stop" in rec.alarm
    assert sum(isinstance(p, m.RetractRequest) for p in during) == n_retracts
    assert {p.kind for p in during if isinstance(p, m.DeviceFault)} == kinds
    if kinds:
        assert any(isinstance(p, m.StopRequest) and p.reason.startswith("retract failed during the abort") for p in during)
        reads = [p for p in during if isinstance(p, m.ArmState) or (isinstance(p, m.DeviceFault) and p.request == "arm.state")]
        assert reads, "after a failed retract the exam reads the arm's own state"
    if fault.startswith("operator.abort"):
        assert [p.reason for p in during if isinstance(p, m.AbortRequest)] == ["operator abort in Abort (injected fault)"]
        assert sum(isinstance(p, m.Note) and p.text.startswith("duplicate abort ignored") for p in during) == 1
    assert sum(isinstance(e.payload, m.Transition) and e.payload.dest == "Abort" for e in events) == 1
    assert (events[-1].t_ns - events[i0].t_ns) / 1e9 < ABORT_BOUND_S
    rep = replay_log(res.log_path, components=components)
    assert rep.identical, format_report(rep)


def test_an_unsafe_end_says_alarm_on_the_command_line_and_exits_3(tmp_path, components, monkeypatch):
    from typer.testing import CliRunner

    from auscultate.cli import app

    monkeypatch.setattr(exam_module, "default_components", lambda: components)
    args = ["exam", "--seed", str(SEED), "--out", str(tmp_path / "cli"), "--rerun", "none", "--quiet",
            "--fault", START, "--fault", "arm.retract_timeout@Abort:2"]
    for o in OVERRIDES:
        args += ["--set", o]
    r = CliRunner().invoke(app, args)
    text = " ".join(r.output.split())  # rich wraps long lines
    assert r.exit_code == 3, r.output[-2000:]
    assert "ALARM: the stethoscope may still be on the patient" in text and "aborted safely" not in text
    assert "Traceback" not in r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)
    assert read_log(tmp_path / "cli" / "session.mcap")[-1].payload.stethoscope_off is False
    import json

    from auscultate.logs.foxglove import decode_view, foxglove_views
    from auscultate.logs.rerun_view import RerunMapper

    last_event = read_log(tmp_path / "cli" / "session.mcap")[-1]
    summary = json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert summary["outcome"] == "aborted" and summary["alarm"] == last_event.payload.alarm != ""
    # the alarm reaches both viewers' log lines
    line = RerunMapper._event_line(last_event.payload)
    assert line is not None and last_event.payload.alarm in line[0]
    (view,) = [v for v in foxglove_views(last_event) if v.topic == "/foxglove/log"]
    assert last_event.payload.alarm in decode_view(view.schema_name, view.schema_encoding, view.data)["message"]
    listing = " ".join(CliRunner().invoke(app, ["faults"]).output.split())
    assert "arm.retract_timeout" in listing and "arm.lost" in listing and "Abort" in listing


def test_version_1_abort_records_read_with_no_alarm():
    """exam.aborted gained ``alarm`` in version 2; a version-1 log (the heart-abort-s3 fixture) still reads."""
    from auscultate.logs.codec import decode_dict

    path = Path(__file__).resolve().parent / "fixtures" / "heart-abort-s3" / "session.mcap"
    last = read_log(path)[-1].payload
    assert isinstance(last, m.ExamAborted) and last.alarm == "" and last.stethoscope_off and last.homed
    old = {"reason": "r", "state": "Press", "stethoscope_off": True, "homed": True}
    assert decode_dict("exam.aborted", 1, old) == m.ExamAborted(**old, alarm="")
    assert m.ExamAborted.VERSION == 2

"""The session log as an audit record (#26): causes and causal order, provenance, the start time, the
whole force history, strict schemas, and logs written before all that still read, replay and view."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.faults import inject_faults, parse_fault
from auscultate.logs import messages as m
from auscultate.logs.codec import Event, all_message_types, encode_event, event_schema
from auscultate.logs.history import decimate
from auscultate.logs.mcap_log import ReadReport, SessionLog, read_log
from auscultate.logs.vocabulary import STATE_NAMES, State
from auscultate.replay.replayer import replay_events, replay_log
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.exam import Exam
from auscultate.statemachine.runner import RunOptions, run_with_devices
from tests.fakes import ScriptedOperator, fake_components, fake_devices
from tests.log_checks import log_problems

FIXTURES = Path(__file__).parent / "fixtures"
NEW_FIXTURES = [FIXTURES / n / "session.mcap" for n in ("heart-bo-s1", "heart-ro-s2", "heart-abort-s3")]
LEGACY = FIXTURES / "legacy" / "session.mcap"
START = dt.datetime(2026, 12, 18, 9, 30, 5, 250000, tzinfo=dt.UTC)


def fake_exam_log(tmp_path: Path, faults: list[str]) -> tuple[Path, list[Event]]:
    """A short exam on the fakes (heart on the front, back lungs) written to a real session log."""
    clock = SimClock()
    op = ScriptedOperator()
    devices, _arm = fake_devices(clock, op)
    holder: list[Exam] = []
    faulty = inject_faults(devices, [parse_fault(f) for f in faults], lambda: holder[0].machine.state if holder else "Idle")
    cfg = ExamConfig(phases=("front:heart", "back:lung"))
    path = tmp_path / "session.mcap"
    events: list[Event] = []
    with SessionLog(path, {"exam": {"session_id": "f", "seed": "0"}, "protocol": {"config": cfg.to_json()}}) as log:
        def write(ev: Event) -> None:
            events.append(ev)
            log.write(ev)

        exam = Exam(cfg, faulty, clock, seed=0, session_id="f", components=fake_components(), on_event=write)
        holder.append(exam)
        op.state = lambda: exam.machine.state
        exam.run()
    return path, events


def assert_causal(events: list[Event]) -> None:
    seqs = {e.seq for e in events}
    assert [e.seq for e in events] == sorted(seqs), "seq order is log order"
    for e in events:
        if e.kind == "input":
            assert e.cause is None, e
        elif e.type == "exam.started":
            assert e.cause is None
        else:
            assert e.cause is not None, f"seq {e.seq} {e.type} names no cause"
            assert e.cause < e.seq and e.cause in seqs, f"seq {e.seq} {e.type}: cause {e.cause}"


# ----------------------------------------------------------------------------------- 1. causes
def test_a_press_over_the_force_limit_is_logged_before_the_stop_and_the_refusal_it_causes(tmp_path):
    path, events = fake_exam_log(tmp_path, ["arm.force_spike@Press"])
    assert not log_problems(path)
    assert_causal(events)
    i = next(i for i, e in enumerate(events) if e.type == "arm.press_result")
    reply = events[i]
    assert reply.payload.reason == "force_limit"
    stop = events[i + 1]
    assert stop.type == "arm.stop" and stop.cause == reply.seq
    assert events[i + 2].type == "arm.stopped"  # the emergency stop's reply is in the record too
    safety = next(e for e in events if e.type == "exam.safety")
    assert safety.seq > reply.seq and safety.cause == reply.seq and safety.payload.request == "arm.press_result"
    assert sum(e.type == "arm.press_result" for e in events) == 1  # logged once
    fault = next(e for e in events if e.type == "device.fault")
    aborted = next(e for e in events if e.type == "exam.aborted")
    assert fault.seq > safety.seq and aborted.seq > fault.seq
    # and the record replays (it did not before: the stop came where replay expected the press's reply)
    rep, new = replay_events(read_log(path), ReadReport(path).metadata or read_metadata_of(path), components=fake_components())
    assert rep.identical, rep.divergences[:1]
    assert [e.cause for e in new] == [e.cause for e in events]


def read_metadata_of(path: Path) -> dict:
    rr = ReadReport(path)
    read_log(path, rr)
    return rr.metadata


@pytest.mark.parametrize(
    "faults",
    [[], ["arm.force_spike@Press"], ["operator.abort@Record"], ["arm.wrench_dropout@Record"],
     ["stethoscope.silent@Record"], ["arm.timeout@Retract"], ["arm.no_contact@Press"], ["camera.timeout@Scan"]],
    ids=lambda f: ",".join(f) or "none",
)
def test_every_decision_and_request_names_an_earlier_cause(tmp_path, faults):
    path, events = fake_exam_log(tmp_path, faults)
    assert not log_problems(path)
    assert_causal(events)
    back = read_log(path)
    assert [(e.seq, e.cause) for e in back] == [(e.seq, e.cause) for e in events]


@pytest.mark.parametrize("path", NEW_FIXTURES, ids=lambda p: p.parent.name)
def test_the_fixtures_hold_causes_in_causal_order_and_validate(path):
    assert not log_problems(path)
    events = read_log(path)
    assert_causal(events)
    # a quality estimate follows from its recording, a posterior from its estimate
    by_seq = {e.seq: e for e in events}
    for e in events:
        if e.type == "exam.quality_estimated":
            assert by_seq[e.cause].type == "stethoscope.audio"
        if e.type == "exam.posterior" and by_seq[e.cause].type == "exam.quality_estimated":
            assert by_seq[e.cause].payload.index in e.payload.observed


# ------------------------------------------------------------------------- 2, 3. provenance, when
def test_the_metadata_names_the_code_models_protocol_start_and_host(tmp_path):
    clock = SimClock()
    op = ScriptedOperator()
    devices, _ = fake_devices(clock, op)
    cfg = ExamConfig(phases=("front:heart",))
    reads: list[int] = []

    def wall() -> dt.datetime:
        reads.append(1)
        return START

    opts = RunOptions(rerun="none", components=fake_components(), wall_clock=wall, host="cell-7",
                      code={"auscultate": "9.9", "git_commit": "abc123", "git_dirty": "false"})
    out = tmp_path / "run"
    out.mkdir()
    res = run_with_devices(cfg, opts, devices, clock, out, "sess-1", "p-1")
    assert reads == [1], "the wall clock is read once"
    meta = read_metadata_of(res.log_path)
    assert meta["session"] == {"start_utc": "2026-12-18T09:30:05.250000Z", "host": "cell-7"}
    p = meta["provenance"]
    assert (p["auscultate"], p["git_commit"], p["git_dirty"]) == ("9.9", "abc123", "false")
    assert p["protocol_sha256"] == cfg.sha256() == meta["protocol"]["sha256"]
    assert json.loads(p["models"]) == {"heart": "", "lung": ""}  # the fakes have no model file
    # log_time stays the exam clock: the first event is at 0 of the exam's clock
    assert read_log(res.log_path)[0].t_ns == 0
    # the sessions index shows the start
    from auscultate.replay.sessions import read_entry

    e = read_entry(res.log_path)
    assert (e.started, e.host) == ("2026-12-18T09:30:05.250000Z", "cell-7")


@pytest.mark.parametrize("path", NEW_FIXTURES[:1], ids=lambda p: p.parent.name)
def test_each_estimate_names_the_model_file_the_metadata_hashes(path):
    from auscultate.estimators.core import MODELS_DIR
    from auscultate.logs.provenance import sha256_file

    meta = read_metadata_of(path)
    models = json.loads(meta["provenance"]["models"])
    refs = json.loads(meta["provenance"]["reference_models"])
    assert refs and all(len(r["sha256"]) == 64 and r["name"] for r in refs)
    assert meta["session"]["start_utc"].endswith("Z") and meta["session"]["host"]
    est = [e.payload for e in read_log(path) if isinstance(e.payload, m.QualityEstimated)]
    assert est
    for q in est:
        assert q.model == models[q.structure]
        name, _, digest = q.model.partition("@sha256:")
        assert digest == sha256_file(MODELS_DIR / name), "the model file changed since the fixture was made"


def test_git_provenance_of_this_checkout():
    from auscultate.logs.provenance import SOURCE_ROOT, code_provenance

    code = code_provenance()
    assert code["auscultate"]
    if (SOURCE_ROOT / ".git").exists():
        assert len(code["git_commit"]) == 40 and code["git_dirty"] in ("true", "false")


def rrd_start_times(rrd: Path) -> list[int]:
    import rerun as rr

    out: list[int] = []
    for ch in rr.chunk.RrdReader(str(rrd)).stream().to_chunks():
        if str(ch.entity_path).startswith("/__properties"):
            for row in ch.to_record_batch().to_pylist():
                v = row.get("RecordingInfo:start_time")
                if v:
                    out.append(int(v[0]))
    return out


def test_the_rerun_recording_starts_at_the_session_start(tmp_path):
    """Rebuilt by ``view`` and written live alike, the recording's start time (its last one: Rerun sets
    its own when the stream opens) is the log's session start."""
    from auscultate.logs.rerun_sink import RerunSink
    from auscultate.logs.rerun_view import build_recording

    start_ns = int(START.timestamp()) * 10**9 + 250_000_000
    rrd = tmp_path / "view.rrd"
    events = read_log(NEW_FIXTURES[0])
    build_recording(events[:20], save=rrd, start_utc="2026-12-18T09:30:05.250000Z")
    assert rrd_start_times(rrd)[-1] == start_ns
    live = tmp_path / "live.rrd"
    with RerunSink("save", session_id="s", path=live, strict=True, start_utc="2026-12-18T09:30:05.250000Z") as sink:
        for ev in events[:20]:
            sink.log(ev)
    assert rrd_start_times(live)[-1] == start_ns


# ---------------------------------------------------------------------------- 4. force history
def test_decimation_keeps_every_peak():
    rng = np.random.default_rng(0)
    t = np.arange(0, 2.0, 0.002)  # 500 Hz for 2 s
    f = 7.0 + 0.1 * rng.standard_normal(t.size)
    f[613] = 14.2  # one sample spike
    samples = [m.ArmState(joints=(), pose=(0.0, 0.0, float(k), 0, 0, 0, 1.0), wrench=(0.0, 0.0, float(x), 0, 0, 0),
                          in_contact=True, t_ns=int(round(s * 1e9))) for k, (s, x) in enumerate(zip(t, f, strict=True))]
    h = decimate(samples, "record")
    assert h is not None and h.samples == t.size and len(h.t_s) == 100  # 50 Hz
    assert np.all(np.diff(h.t_s) > 0) and int(h.n.sum()) == t.size
    assert h.peak_n == pytest.approx(14.2) and float(h.force_max.max()) == pytest.approx(14.2, rel=1e-6)
    assert float(h.force_min.min()) == pytest.approx(float(f.min()), rel=1e-6)
    assert int(np.argmax(h.force_max)) == 613 // 10
    assert h.pose[0, 2] == 9.0  # the last pose of the first block
    assert decimate([], "press") is None


@pytest.mark.parametrize("path", NEW_FIXTURES, ids=lambda p: p.parent.name)
def test_the_fixtures_hold_the_force_history_through_press_record_and_retract(path):
    events = read_log(path)
    hist = [e for e in events if isinstance(e.payload, m.WrenchHistory)]
    phases = {h.payload.phase for h in hist}
    # the abort fixture is aborted by the operator when Record begins: its press, then the abort's retract
    assert phases == ({"press", "retract"} if "abort" in path.parent.name else {"press", "record", "retract"})
    rec_s = json.loads(read_metadata_of(path)["protocol"]["config"])["recording"]["seconds"]
    for e in hist:
        h = e.payload
        if h.phase == "record":
            # the force held while listening, with no gap the 200 ms watchdog would not allow
            span = float(h.t_s[-1] - h.t_s[0]) + h.block_s
            assert span == pytest.approx(rec_s, abs=0.05) and float(np.max(np.diff(h.t_s))) <= 0.2
            assert bool(np.all(h.in_contact)) and float(h.force_min.min()) > 1.0
        if h.phase == "press":
            press = next(p.payload for p in events if p.seq < e.seq and p.type == "arm.press_result"
                         and not any(q.seq < e.seq and q.seq > p.seq and q.type == "arm.press_result" for q in events))
            assert h.peak_n >= float(np.max(press.trace_force)) - 0.5  # the stream saw the trace's peak


def test_the_force_history_is_drawn_in_rerun():
    from auscultate.logs.rerun_view import build_recording

    s = build_recording(read_log(NEW_FIXTURES[0]), save=None)
    for k in ("min", "max", "mean"):
        assert s.rows.get(f"arm/force_history/{k}", 0) > 100


# ---------------------------------------------------------------------------- 8. strict schemas
def _valid(cls: type[m.Message], body: dict) -> bool:
    return jsonschema.Draft202012Validator(json.loads(event_schema(cls))).is_valid(body)


def test_schemas_reject_what_the_code_would_not_write():
    ok = Event("s", 3, 5, m.Transition(trigger="start", source="Idle", dest="Scan"), cause=2)
    body = json.loads(encode_event(ok))
    assert _valid(m.Transition, body)
    bad = [
        {**body, "extra": 1},
        {**body, "payload": {**body["payload"], "extra": 1}},
        {**body, "payload": {**body["payload"], "dest": "Nowhere"}},
        {**body, "version": 2},
        {**body, "kind": "input"},
        {**body, "cause": "2"},
        {k: v for k, v in body.items() if k != "kind"},
    ]
    for b in bad:
        assert not _valid(m.Transition, b), b
    q = Event("s", 4, 5, m.PressRequest(direction=(0.0, 0.0, -1.0), speed=0.03, force_target=7.0, force_limit=15.0,
                                         max_travel=0.1), cause=3)
    qb = json.loads(encode_event(q))
    assert _valid(m.PressRequest, qb)
    assert not _valid(m.PressRequest, {**qb, "payload": {**qb["payload"], "speed": "0.03"}})  # a number as text
    assert not _valid(m.PressRequest, {**qb, "payload": {**qb["payload"], "direction": [0.0, 1.0]}})  # two of three
    assert _valid(m.PressRequest, {**qb, "payload": {**qb["payload"], "speed": "NaN"}})  # what the encoder writes
    for cls in all_message_types():
        jsonschema.Draft202012Validator.check_schema(json.loads(event_schema(cls)))


def test_state_names_are_the_machines_states():
    assert set(STATE_NAMES) == {s.value for s in State}


# ------------------------------------------------------------------------------- legacy: upcasting
def test_a_log_written_before_the_audit_record_still_reads_replays_and_views():
    events = read_log(LEGACY)
    assert events and all(e.cause is None for e in events)
    assert not any(isinstance(e.payload, m.WrenchHistory) for e in events)
    assert all(e.payload.model == "" and e.filled == ("model",) for e in events if isinstance(e.payload, m.QualityEstimated))
    # this one was written before exam.aborted carried its alarm (version 1): filled in on read, not compared
    assert {e.type: e.filled for e in events if e.filled} == {"exam.aborted": ("alarm",)}
    rep = replay_log(LEGACY)
    assert rep.identical and rep.compared == rep.logged_decisions > 20, rep.divergences[:1]
    from auscultate.logs.rerun_view import build_recording

    s = build_recording(events, save=None)
    assert s.events == len(events)
    from auscultate.replay.sessions import read_entry

    e = read_entry(LEGACY)
    assert e.started == "" and e.written and e.outcome == "aborted"
    assert not log_problems(LEGACY)  # it validates against the schemas it registered

"""Replay with scripted fakes: identical decisions, divergence reports, exhausted logs."""

from __future__ import annotations

from pathlib import Path

from auscultate.adapters.contracts import SimClock
from auscultate.logs import messages as m
from auscultate.logs.mcap_log import SessionLog, read_log
from auscultate.replay.replayer import format_report, replay_log
from auscultate.statemachine.config import ExamConfig
from auscultate.statemachine.exam import Exam
from tests.fakes import ScriptedOperator, fake_components, fake_devices


def record(tmp_path: Path, cfg: ExamConfig, script=None, seed: int = 5) -> Path:
    clock = SimClock()
    op = ScriptedOperator(script=list(script or []))
    devices, _ = fake_devices(clock, op)
    path = tmp_path / "session.mcap"
    meta = {"exam": {"session_id": "s1", "seed": str(seed), "patient": "fake"}, "protocol": {"config": cfg.to_json()}}
    with SessionLog(path, meta) as log:
        exam = Exam(cfg, devices, clock, seed=seed, session_id="s1", components=fake_components(), on_event=log.write)
        op.state = lambda: exam.machine.state
        exam.run()
    return path


def test_replay_of_a_full_exam_is_identical(tmp_path):
    path = record(tmp_path, ExamConfig())
    rep = replay_log(path, components=fake_components())
    assert rep.identical, format_report(rep)
    assert rep.compared == rep.logged_decisions > 100
    assert format_report(rep).startswith("identical: ")


def test_replay_reproduces_operator_abort(tmp_path):
    path = record(tmp_path, ExamConfig(), script=[("Record", m.AbortRequest(reason="patient moved"))])
    assert isinstance(read_log(path)[-1].payload, m.ExamAborted)
    rep = replay_log(path, components=fake_components())
    assert rep.identical, format_report(rep)


def test_replay_under_changed_protocol_reports_where_decisions_part(tmp_path):
    path = record(tmp_path, ExamConfig())
    rep = replay_log(path, overrides=["motion.press_speed=0.02"], components=fake_components())
    assert not rep.identical
    d = rep.divergences[0]
    assert d.type == "arm.press" and "0.02" in d.new and "0.03" in d.logged
    text = format_report(rep)
    assert "first divergence at seq" in text and "logged:" in text and "new:" in text


def test_replay_of_a_log_cut_short_says_how_far_it_got(tmp_path):
    path = record(tmp_path, ExamConfig())
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rep = replay_log(cut, components=fake_components())
    assert "cut short" in rep.log_note
    # the replay runs up to where the log ends and says so: the part that is there is identical (#26)
    import re

    from auscultate.replay.replayer import format_report

    last = int(re.search(r"up to seq (\d+)", rep.log_note).group(1))
    assert rep.identical and rep.cut_at == last + 1 and not rep.divergences
    assert rep.stopped.startswith(f"stopped at seq {last + 1}:") and "no more" in rep.stopped, rep.stopped
    assert 10 < rep.compared <= last
    assert f"cut short at seq {last + 1}: {rep.compared} decisions identical" in format_report(rep)


def _nudged(ev, scale: float):
    """``ev`` with its float arrays moved by ``scale`` relative (a rounding difference when tiny)."""
    import dataclasses

    import numpy as np

    from auscultate.logs.codec import Event

    p = ev.payload
    changes = {
        f.name: getattr(p, f.name) * (1.0 + scale)
        for f in dataclasses.fields(p)
        if isinstance(getattr(p, f.name), np.ndarray) and getattr(p, f.name).dtype.kind == "f"
    }
    assert changes, f"{ev.type} has no float array"
    return Event(ev.session_id, ev.seq, ev.t_ns, dataclasses.replace(p, **changes), ev.cause)


def test_compare_accepts_float_rounding_within_tolerance_only(tmp_path):
    """A decision whose floats differ in the last bits (another CPU's vector math) is the same decision,
    counted as rounded; a difference beyond the tolerance, or any with tolerance 0, is a divergence."""
    from auscultate.replay.replayer import FLOAT_RTOL, ReplayReport, compare, json_close

    events = read_log(record(tmp_path, ExamConfig()))
    i = next(k for k, e in enumerate(events) if e.type == "exam.plan")
    for scale, tol, same in ((1e-13, FLOAT_RTOL, True), (1e-6, FLOAT_RTOL, False), (1e-13, 0.0, False)):
        new = [*events[:i], _nudged(events[i], scale), *events[i + 1 :]]
        rep = ReplayReport(tmp_path, tolerance=tol)
        compare(events, new, True, rep)
        assert rep.identical is same, (scale, tol, format_report(rep))
        if same:
            assert rep.rounded == 1 and 0 < rep.max_rel_diff < 1e-12
            assert "equal to within 1e-09 relative, not bit for bit" in format_report(rep)
            assert rep.to_dict()["bit_identical"] is False
        else:
            assert rep.divergences[0].type == "exam.plan"
    # structure and non-float values are compared exactly, whatever the tolerance
    assert json_close({"a": [1, 2.0]}, {"a": [1, 2.0 + 1e-15]}, FLOAT_RTOL)[0]
    assert not json_close({"a": [1, 2.0]}, {"a": [2, 2.0]}, FLOAT_RTOL)[0]
    assert not json_close({"a": "heart"}, {"a": "lung"}, 1e-3)[0]
    assert not json_close({"a": 1.0}, {"b": 1.0}, 1e-3)[0]
    assert not json_close([1.0], [1.0, 1.0], 1e-3)[0]


def test_replay_of_a_log_with_a_corrupt_chunk_stops_at_the_gap_and_says_so(tmp_path):
    """A chunk in the middle damaged (one bit of its compressed data): the replay is the same up to the
    gap, the report names the damage, and it is no divergence (#26)."""
    from auscultate.logs.integrity import scan_log

    path = record(tmp_path, ExamConfig())
    starts = sorted({msg.at for msg in scan_log(path).messages})
    assert len(starts) > 4
    data = bytearray(path.read_bytes())
    data[starts[len(starts) // 2] + 100] ^= 0x04
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    rep = replay_log(bad, components=fake_components())
    assert rep.identical and rep.damaged and rep.cut_at > 1 and not rep.divergences
    assert f"chunk {len(starts) // 2 + 1} at byte" in rep.log_note and "lost" in rep.log_note
    text = format_report(rep)
    assert f"damaged (a corrupt chunk) at seq {rep.cut_at}: {rep.compared} decisions identical" in text
    assert 10 < rep.compared

"""Replay with scripted fakes: identical decisions, divergence reports, exhausted logs."""

from __future__ import annotations

from pathlib import Path

from adapters.contracts import SimClock
from logs import messages as m
from logs.mcap_log import SessionLog, read_log
from replay.replayer import format_report, replay_log
from statemachine.config import ExamConfig
from statemachine.exam import Exam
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
    assert not rep.identical
    assert "cut short" in rep.log_note
    assert "no more" in rep.stopped or rep.divergences
    assert rep.compared > 10

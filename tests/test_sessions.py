"""``auscultate sessions DIR``: the index agrees with the whole log, reads few chunks, and is fast (#28)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import mcap.reader
import pytest

from auscultate.logs import messages as m
from auscultate.logs.mcap_log import read_log
from auscultate.replay import sessions
from auscultate.statemachine.state import fold

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = sorted((ROOT / "tests" / "fixtures").glob("*/session.mcap"))


@pytest.mark.parametrize("log", FIXTURES, ids=[f.parent.name for f in FIXTURES])
def test_the_index_line_agrees_with_the_whole_log(log, monkeypatch):
    chunks = []
    real = sessions.get_chunk_data_stream
    monkeypatch.setattr(sessions, "get_chunk_data_stream", lambda c, *a, **k: chunks.append(c) or real(c, *a, **k))
    e = sessions.read_entry(log)
    read = len(chunks)  # chunks the index decompressed
    events = read_log(log)
    st = fold(events)
    done = [ev.payload for ev in events if isinstance(ev.payload, m.ExamDone)]
    aborted = [ev for ev in events if isinstance(ev.payload, m.ExamAborted)]
    best = [ev.payload.best_quality for ev in events
            if isinstance(ev.payload, m.RegionDone) and ev.payload.best_quality is not None]
    started = [ev.payload for ev in events if isinstance(ev.payload, m.ExamStarted)]
    assert e.session_id == st.session_id and e.patient == started[0].patient
    assert e.session_id.startswith("exam-s") and e.patient.startswith("sim-")
    assert e.outcome == ("done" if done else "aborted" if aborted else "incomplete")
    assert e.auscultations == st.auscultations
    assert e.duration_s == pytest.approx(done[0].sim_time_s if done else events[-1].t_ns / 1e9)
    assert e.lowest_best_quality == (min(best) if best else None)
    if aborted:
        assert e.reason == aborted[0].payload.reason
    with open(log, "rb") as f:
        total = len(mcap.reader.make_reader(f).get_summary().chunk_indexes)
    # only the chunks that hold a region's end or the exam's: not the whole file
    assert total >= 6 and read <= len(best) + 1 and read < total / 2, (read, total)


def test_cut_and_garbage_files_get_lines_too(tmp_path):
    data = FIXTURES[0].read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.mcap").write_bytes(b"not a log")
    by = {Path(e.log).name: e for e in sessions.index(tmp_path)}
    assert by["junk.mcap"].outcome == "unreadable"
    cut = by["cut.mcap"]
    assert cut.outcome == "incomplete" and "cut short" in cut.note and cut.session_id.startswith("exam-s")


def test_a_thousand_logs_in_a_few_seconds(tmp_path):
    """1,000 logs (hard links to the fixtures, or copies): the CLI indexes them all, each line right."""
    lib = tmp_path / "lib"
    for i in range(1000):
        p = lib / f"s{i:04d}" / "session.mcap"
        p.parent.mkdir(parents=True)
        try:
            os.link(FIXTURES[i % 3], p)
        except OSError:
            shutil.copy(FIXTURES[i % 3], p)
    t0 = time.perf_counter()
    rows = sessions.index(lib)
    wall = time.perf_counter() - t0
    print(f"index of 1000 logs in process: {wall:.2f} s")
    assert len(rows) == 1000 and wall < 30.0  # 4.5 s measured at load 3 on 2 cores; room for a loaded machine
    want = {f: sessions.read_entry(f).to_dict() for f in FIXTURES}
    for i, r in enumerate(rows):
        d = r.to_dict()
        ref = want[FIXTURES[i % 3]]
        assert {k: v for k, v in d.items() if k not in ("log", "written")} == {k: v for k, v in ref.items() if k not in ("log", "written")}
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "auscultate.cli", "sessions", str(lib), "--json"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-1000:]
    lines = [json.loads(ln) for ln in r.stdout.splitlines()]
    done = sum(sessions.read_entry(FIXTURES[i % 3]).outcome == "done" for i in range(3)) * 333 + (want[FIXTURES[0]]["outcome"] == "done")
    assert len(lines) == 1000 and sum(ln["outcome"] == "done" for ln in lines) == done == 666
    r = subprocess.run([sys.executable, "-m", "auscultate.cli", "sessions", str(tmp_path / "nothing")], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "does not exist" in r.stderr

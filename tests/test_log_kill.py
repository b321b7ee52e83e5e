"""SIGKILL an exam in the middle: every event up to the last flushed chunk is there and folds."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from auscultate.logs.mcap_log import ReadReport, read_log
from auscultate.statemachine.state import fold

ROOT = Path(__file__).resolve().parents[1]


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    path = tmp_path / "session.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "tests.slow_exam", str(path)], cwd=ROOT, stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    written: list[tuple[int, float]] = []

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            seq, t = line.split()
            written.append((int(seq), float(t)))

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not written or time.monotonic() - written[0][1] < 2.5):
        time.sleep(0.05)
    assert written, "the exam subprocess wrote nothing"
    proc.send_signal(signal.SIGKILL)
    kill_t = time.monotonic()
    proc.wait(10)
    th.join(5)
    assert proc.returncode == -signal.SIGKILL
    rep = ReadReport(path)
    events = read_log(path, rep)
    assert rep.recovered and "cut short" in rep.note
    state = fold(events)  # no gap, no repeat
    assert state.events == len(events) > 0
    # every event written more than 1 s before the kill survived
    old = [seq for seq, t in written if t < kill_t - 1.0]
    assert old, "the exam ran less than a second"
    assert events[-1].seq >= max(old), (events[-1].seq, max(old))
    assert not state.finished

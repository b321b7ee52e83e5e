"""The operator console: keys read from a real pseudo-terminal (pty), the display, and non-TTY safety."""

from __future__ import annotations

import io
import os
import pty
import shutil
import subprocess
import sys
import termios
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from rich.console import Console

from auscultate.adapters.console import (
    ConsoleOperator,
    LandmarkLineError,
    parse_landmark_line,
    remaining_seconds,
    render_status,
)
from auscultate.adapters.contracts import OperatorInput
from auscultate.logs.messages import AbortRequest, ConfirmPress, PauseRequest, ReviewDecision

REPO = Path(__file__).resolve().parents[1]


def _wait_poll(op: ConsoleOperator, n: int = 1, timeout: float = 3.0) -> list[OperatorInput]:
    got: list[OperatorInput] = []
    t0 = time.monotonic()
    while len(got) < n and time.monotonic() - t0 < timeout:
        got += op.poll()
        time.sleep(0.01)
    return got


def _render_text(r: object) -> str:
    c = Console(file=io.StringIO(), width=120, force_terminal=False, color_system=None)
    c.print(r)
    f = c.file
    assert isinstance(f, io.StringIO)
    return f.getvalue()


class Tty:
    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        self.out = io.StringIO()
        self.op = ConsoleOperator(
            input_fd=self.slave,
            console=Console(file=self.out, force_terminal=True, width=100),
            operator="alice",
        )

    def type(self, text: str) -> None:
        os.write(self.master, text.encode())


@pytest.fixture()
def term() -> Iterator[Tty]:
    t = Tty()
    before = termios.tcgetattr(t.slave)
    t.op.connect()
    yield t
    t.op.disconnect()
    assert termios.tcgetattr(t.slave) == before, "terminal settings were not restored"
    os.close(t.master)
    os.close(t.slave)


def test_cbreak_is_on_while_connected(term: Tty) -> None:
    lflag = termios.tcgetattr(term.slave)[3]
    assert term.op.keys_enabled
    assert not lflag & termios.ICANON and not lflag & termios.ECHO


def test_abort_pause_resume_keys(term: Tty) -> None:
    term.type("a")
    got = _wait_poll(term.op)
    assert len(got) == 1 and isinstance(got[0], AbortRequest) and got[0].operator == "alice"
    term.type("pr")
    got = _wait_poll(term.op, 2)
    assert got == [PauseRequest(paused=True, operator="alice"), PauseRequest(paused=False, operator="alice")]
    assert term.op.poll() == []  # poll drains


def test_review_keys_only_while_reviewing(term: Tty) -> None:
    term.type("y")
    time.sleep(0.2)
    assert term.op.poll() == []  # nothing to review yet
    term.op.show({"state": "Review", "side": "back"})
    term.type("y")
    got = _wait_poll(term.op)
    assert got == [ReviewDecision(side="back", decision="accept", operator="alice")]
    term.type("n")
    got = _wait_poll(term.op)
    assert got == [ReviewDecision(side="back", decision="reject", operator="alice")]


def test_manual_landmarks_typed_line_by_line(term: Tty) -> None:
    term.op.show({"state": "Review", "side": "front", "landmarks": ["aortic", "pulmonic"]})
    term.type("m")
    term.type("aortic 0.10 0.20 0.30\r")
    term.type("oops 1 2\r")  # bad line: message, nothing queued
    term.type("pulmonx\x7fic -0.1, 0.2, 0.31\r")  # backspace corrects the name; commas accepted
    term.type("\r")
    got = _wait_poll(term.op)
    assert len(got) == 1 and isinstance(got[0], ReviewDecision)
    assert got[0].decision == "manual" and got[0].side == "front"
    assert got[0].landmarks == {"aortic": (0.1, 0.2, 0.3), "pulmonic": (-0.1, 0.2, 0.31)}


def test_escape_cancels_manual_entry_and_keys_work_again(term: Tty) -> None:
    term.op.show({"state": "Review"})
    term.type("m")
    term.type("aortic 1 2 3\r\x1b")
    time.sleep(0.2)
    assert term.op.poll() == []
    term.type("a")
    got = _wait_poll(term.op)
    assert len(got) == 1 and isinstance(got[0], AbortRequest)


def test_confirm_press_only_when_awaited(term: Tty) -> None:
    term.type("c")
    time.sleep(0.2)
    assert term.op.poll() == []
    term.op.show({"state": "Approach", "awaiting": "confirm_press", "autonomy": "step"})
    term.type("cs")
    got = _wait_poll(term.op, 2)
    assert got == [ConfirmPress(accept=True, operator="alice"), ConfirmPress(accept=False, operator="alice")]


def test_confirm_in_approach_when_the_exam_sends_no_awaiting_key(term: Tty) -> None:
    term.op.show({"state": "Record"})
    term.type("c")
    time.sleep(0.2)
    assert term.op.poll() == []
    term.op.show({"state": "Approach"})
    term.type("c")
    assert _wait_poll(term.op) == [ConfirmPress(accept=True, operator="alice")]


def test_lead_status_shape_renders() -> None:
    text = _render_text(
        render_status({"state": "Approach", "sim_time_s": 65.0, "paused": True, "force_n": None})
    )
    assert "1:05" in text and "PAUSED" in text and "sim_time_s" not in text


def test_display_shows_the_exam_status(term: Tty) -> None:
    term.op.show(
        {
            "state": "Record",
            "phase": "front:heart",
            "region": "aortic",
            "attempt": 2,
            "quality": 0.734,
            "force_n": 7.04,
            "elapsed_s": 125.0,
            "regions_done": 1,
            "regions_total": 5,
            "autonomy": "supervised",
        }
    )
    time.sleep(0.4)  # at least one refresh at 4 Hz
    out = term.out.getvalue()
    for word in (
        "Record",
        "front:heart",
        "aortic",
        "0.73",
        "7.0 N",
        "2:05",
        "8:20",
        "supervised",
        "[a] abort",
    ):
        assert word in out, word


def test_non_tty_input_reads_nothing_and_touches_nothing() -> None:
    r, w = os.pipe()
    out = io.StringIO()
    op = ConsoleOperator(input_fd=r, console=Console(file=out, force_terminal=False, width=100))
    op.connect()
    os.write(w, b"a")
    time.sleep(0.1)
    assert not op.keys_enabled and op.poll() == []
    op.show({"state": "Scan"})
    op.disconnect()
    op.disconnect()  # idempotent
    assert os.read(r, 1) == b"a"  # the byte was never consumed
    assert "keys disabled" in out.getvalue()
    os.close(r)
    os.close(w)


def test_remaining_time_estimates() -> None:
    assert remaining_seconds({"remaining_s": 30.0}) == 30.0
    assert remaining_seconds({"elapsed_s": 100.0, "progress": 0.25}) == pytest.approx(300.0)
    assert remaining_seconds({"elapsed_s": 60.0, "regions_done": 2, "regions_total": 3}) == pytest.approx(
        30.0
    )
    assert remaining_seconds({"elapsed_s": 60.0}) is None
    assert remaining_seconds({"elapsed_s": 60.0, "progress": 0.0}) is None


def test_render_lists_unknown_keys_and_manual_entry() -> None:
    text = _render_text(
        render_status({"state": "Review", "fitness": 0.91}, manual=[("aortic", (0.1, 0.2, 0.3))], line="pul")
    )
    assert "fitness" in text and "0.91" in text and "aortic: 0.100 0.200 0.300" in text and "> pul_" in text


@pytest.mark.parametrize("line", ["aortic 1 2", "aortic x y z", "aortic 1 2 nan", ""])
def test_bad_landmark_lines(line: str) -> None:
    with pytest.raises(LandmarkLineError):
        parse_landmark_line(line)


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_keys_under_tmux(tmp_path: Path) -> None:
    """A real terminal emulator: the console runs in a tmux pane and tmux sends the keys."""
    out = tmp_path / "got.txt"
    script = tmp_path / "console_main.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys, time
            sys.path.insert(0, {str(REPO)!r})
            from auscultate.adapters.console import ConsoleOperator
            op = ConsoleOperator()
            op.connect()
            op.show({{"state": "Press"}})
            got = []
            t0 = time.monotonic()
            while len(got) < 2 and time.monotonic() - t0 < 10:
                got += op.poll()
                time.sleep(0.01)
            op.disconnect()
            open({str(out)!r}, "w").write(" ".join(type(m).__name__ for m in got))
            """
        )
    )
    sock = f"ausc-test-{os.getpid()}"
    run: Callable[..., subprocess.CompletedProcess[bytes]] = subprocess.run
    run(
        ["tmux", "-L", sock, "new-session", "-d", "-x", "120", "-y", "40", sys.executable, str(script)],
        check=True,
    )
    try:
        time.sleep(1.0)  # the interpreter starts and the console enters cbreak mode
        run(["tmux", "-L", sock, "send-keys", "p"], check=True)
        run(["tmux", "-L", sock, "send-keys", "a"], check=True)
        t0 = time.monotonic()
        while not out.exists() and time.monotonic() - t0 < 10:
            time.sleep(0.05)
    finally:
        run(["tmux", "-L", sock, "kill-server"], check=False, capture_output=True)
    assert out.read_text() == "PauseRequest AbortRequest"

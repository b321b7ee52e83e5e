"""The operator console: a terminal UI (``rich.live.Live``) and single-key commands for a supervised exam.

:class:`ConsoleOperator` is an :class:`~auscultate.adapters.contracts.Operator`. ``show(status)`` redraws the panel;
keys are read by a background thread from the terminal in cbreak mode (no Enter needed, no echo;
``select`` on the terminal and a wake-up pipe, so it never blocks the exam and stops at once), and
``poll()`` hands the queued messages to the exam. When the input is not a terminal (a pipe, a service,
CI), no key is read and the terminal is left alone: the console only displays.

Keys:

=====  ==============================================================  ==========================
key    message queued                                                  when
=====  ==============================================================  ==========================
``a``  ``AbortRequest`` (stop, retract, home)                          always
``p``  ``PauseRequest(paused=True)``                                   always
``r``  ``PauseRequest(paused=False)`` (resume)                         always
``y``  ``ReviewDecision(decision="accept")``                           reviewing the registration
``n``  ``ReviewDecision(decision="reject")``                           reviewing the registration
``m``  enter landmarks by hand: lines ``NAME X Y Z`` (metres, scan      reviewing the registration
       frame), an empty line sends ``ReviewDecision("manual", ...)``,
       ``Esc`` cancels
``c``  ``ConfirmPress(accept=True)``                                   a press awaits confirmation
``s``  ``ConfirmPress(accept=False)`` (skip this press)                a press awaits confirmation
=====  ==============================================================  ==========================

"Reviewing" means ``status["state"] == "Review"`` or ``status["awaiting"] == "review"``; "a press awaits
confirmation" means ``status["awaiting"] == "confirm_press"`` (step autonomy), or, when the exam sends no
``awaiting`` key, ``status["state"] == "Approach"`` (where the exam asks for it). A key pressed at another
time queues nothing and says so, so that a stray ``c`` cannot pre-confirm a later press.

Status keys shown (all optional; others are listed below them): ``state``, ``phase`` (e.g.
``front:heart``), ``region``, ``attempt``, ``quality`` (last estimate, 0..1), ``force_n`` (contact force),
``elapsed_s`` (sim time; ``sim_time_s`` is accepted too), ``remaining_s``, ``autonomy``, ``paused``,
``side``, ``awaiting``, ``landmarks`` (names expected by manual entry), ``message``. Without ``remaining_s`` the remaining time is estimated from
``progress`` (fraction done, ``p``) as ``elapsed * (1 - p) / p``, or from ``regions_done``/``regions_total``
the same way.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import sys
import termios
import threading
import tty
from collections.abc import Mapping
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from auscultate.adapters.contracts import Operator, OperatorInput
from auscultate.logs.messages import AbortRequest, ConfirmPress, PauseRequest, ReviewDecision, Vec3

__all__ = ["KEYS", "ConsoleOperator", "parse_landmark_line", "remaining_seconds", "render_status"]

KEYS: dict[str, str] = {
    "a": "abort",
    "p": "pause",
    "r": "resume",
    "y": "accept registration",
    "n": "reject registration",
    "m": "enter landmarks",
    "c": "confirm press",
    "s": "skip press",
}

_KNOWN = (
    ("state", "state"),
    ("phase", "phase"),
    ("region", "region"),
    ("attempt", "attempt"),
    ("quality", "last quality"),
    ("force_n", "contact force"),
    ("elapsed_s", "elapsed (sim)"),
    ("remaining_s", "remaining (est.)"),
    ("autonomy", "autonomy"),
)
_HIDDEN = {
    "message",
    "awaiting",
    "side",
    "landmarks",
    "progress",
    "regions_done",
    "regions_total",
    "paused",
    "sim_time_s",
}


class LandmarkLineError(ValueError):
    """A hand-entered landmark line is not ``NAME X Y Z``."""


def parse_landmark_line(line: str) -> tuple[str, Vec3]:
    """``"NAME X Y Z"`` (metres) -> ``(NAME, (x, y, z))``; commas are accepted as separators."""
    parts = line.replace(",", " ").split()
    if len(parts) != 4:
        raise LandmarkLineError(f"{line!r}: expected NAME X Y Z (three coordinates in metres)")
    name = parts[0]
    try:
        xyz = tuple(float(p) for p in parts[1:])
    except ValueError:
        raise LandmarkLineError(f"{line!r}: X Y Z must be numbers (metres)") from None
    if not all(math.isfinite(v) for v in xyz):
        raise LandmarkLineError(f"{line!r}: coordinates must be finite")
    return name, (xyz[0], xyz[1], xyz[2])


def _num(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def remaining_seconds(status: Mapping[str, object]) -> float | None:
    """The remaining time: ``remaining_s`` if given, else ``elapsed * (1 - p) / p`` with ``p`` the fraction done
    (``progress``, or ``regions_done / regions_total``); ``None`` when it cannot be estimated."""
    r = _num(status.get("remaining_s"))
    if r is not None:
        return max(r, 0.0)
    elapsed = _elapsed(status)
    p = _num(status.get("progress"))
    done, total = _num(status.get("regions_done")), _num(status.get("regions_total"))
    if p is None and done is not None and total:
        p = done / total
    if elapsed is None or p is None or p <= 0:
        return None
    return elapsed * (1.0 - min(p, 1.0)) / p


def _elapsed(status: Mapping[str, object]) -> float | None:
    e = _num(status.get("elapsed_s"))
    return e if e is not None else _num(status.get("sim_time_s"))


def _fmt_s(s: float) -> str:
    m, sec = divmod(int(round(s)), 60)
    return f"{m:d}:{sec:02d}"


def _fmt(key: str, v: object) -> str:
    f = _num(v)
    if key == "quality" and f is not None:
        return f"{f:.2f}"
    if key == "force_n" and f is not None:
        return f"{f:.1f} N"
    if key in ("elapsed_s", "remaining_s") and f is not None:
        return _fmt_s(f)
    return "-" if v is None else str(v)


def render_status(
    status: Mapping[str, object],
    *,
    message: str = "",
    keys_enabled: bool = True,
    paused: bool = False,
    manual: list[tuple[str, Vec3]] | None = None,
    line: str = "",
) -> RenderableType:
    """The console panel for ``status`` (pure: no I/O)."""
    t = Table.grid(padding=(0, 2))
    t.add_column(style="bold cyan", justify="right")
    t.add_column()
    shown = dict(status)
    el = _elapsed(status)
    if el is not None:
        shown["elapsed_s"] = el
    paused = paused or status.get("paused") is True
    rem = remaining_seconds(status)
    if rem is not None:
        shown["remaining_s"] = rem
    for key, label in _KNOWN:
        if key in shown:
            t.add_row(label, _fmt(key, shown[key]))
    for key in sorted(k for k in status if k not in dict(_KNOWN) and k not in _HIDDEN):
        v = status[key]
        if isinstance(v, (str, int, float, bool)) or v is None:
            t.add_row(key, _fmt(key, v))
    parts: list[RenderableType] = [t]
    if paused:
        parts.append(Text("PAUSED (r to resume)", style="bold yellow"))
    if manual is not None:
        names = status.get("landmarks")
        hint = f" expected: {', '.join(map(str, names))}" if isinstance(names, (list, tuple)) else ""
        parts.append(
            Text(
                f"landmark entry: NAME X Y Z (m), Enter; empty line sends, Esc cancels.{hint}",
                style="magenta",
            )
        )
        for name, (x, y, z) in manual:
            parts.append(Text(f"  {name}: {x:.3f} {y:.3f} {z:.3f}"))
        parts.append(Text(f"> {line}_"))
    msg = message or str(status.get("message", "") or "")
    if msg:
        parts.append(Text(msg, style="bold"))
    if keys_enabled:
        parts.append(Text("  ".join(f"[{k}] {v}" for k, v in KEYS.items()), style="dim"))
    else:
        parts.append(Text("keys disabled: input is not a terminal", style="dim"))
    return Panel(Group(*parts), title="auscultate - operator", border_style="red" if paused else "blue")


class ConsoleOperator(Operator):
    """Operator console on a terminal (see module doc). Construction does no I/O; ``connect`` starts the
    display and, on a terminal, the key reader; ``disconnect`` restores the terminal. Idempotent."""

    def __init__(
        self,
        *,
        input_fd: int | None = None,
        console: Console | None = None,
        operator: str = "console",
        refresh_per_second: float = 4.0,
    ) -> None:
        self._fd_arg = input_fd
        self._console = console
        self.operator = operator
        self._refresh = refresh_per_second
        self._lock = threading.Lock()
        self._queue: list[OperatorInput] = []
        self._status: dict[str, object] = {}
        self._message = ""
        self._paused = False
        self._manual: list[tuple[str, Vec3]] | None = None
        self._line = ""
        self._fd: int | None = None
        self._saved: list[Any] | None = None
        self._wake: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._live: Live | None = None
        self.keys_enabled = False

    # ------------------------------------------------------------------------------- lifecycle
    def connect(self) -> None:
        if self._live is not None:
            return
        fd = self._fd_arg
        if fd is None:
            try:
                fd = sys.stdin.fileno()
            except (AttributeError, OSError, ValueError):
                fd = None
        self.keys_enabled = fd is not None and os.isatty(fd)
        if self.keys_enabled and fd is not None:
            self._fd = fd
            self._saved = termios.tcgetattr(fd)
            tty.setcbreak(fd, termios.TCSANOW)
            self._wake = os.pipe()
            self._thread = threading.Thread(target=self._read_keys, name="console-keys", daemon=True)
            self._thread.start()
        console = self._console or Console(stderr=True)
        self._live = Live(self._render(), console=console, refresh_per_second=self._refresh, transient=False)
        self._live.start()

    def disconnect(self) -> None:
        if self._wake is not None:
            with contextlib.suppress(OSError):
                os.write(self._wake[1], b"x")
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._wake is not None:
            for w in self._wake:
                with contextlib.suppress(OSError):
                    os.close(w)
            self._wake = None
        if self._fd is not None and self._saved is not None:
            with contextlib.suppress(termios.error):
                termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)
            self._saved = None
            self._fd = None
        if self._live is not None:
            self._live.stop()
            self._live = None

    @property
    def device_id(self) -> str:
        return f"operator-console-{self.operator}"

    # ------------------------------------------------------------------------------- contract
    def wait(self, seconds: float) -> None:
        """A person answers in real time: the exam waits for real while it awaits a decision."""
        from auscultate.adapters.contracts import real_time_wait

        real_time_wait(seconds)

    def poll(self) -> list[OperatorInput]:
        with self._lock:
            out, self._queue = self._queue, []
        return out

    def show(self, status: dict[str, object]) -> None:
        with self._lock:
            self._status = dict(status)
        self._update()

    # ------------------------------------------------------------------------------- keys
    def feed_keys(self, text: str) -> None:
        """Handle typed characters as if read from the terminal (the key thread calls this)."""
        for ch in text:
            self._key(ch)
        self._update()

    def _read_keys(self) -> None:
        assert self._fd is not None and self._wake is not None
        fd, wake = self._fd, self._wake[0]
        while True:
            try:
                ready, _, _ = select.select([fd, wake], [], [])
            except (OSError, ValueError):
                return
            if wake in ready:
                return
            try:
                data = os.read(fd, 256)
            except OSError:
                return
            if not data:
                return
            self.feed_keys(data.decode("utf-8", errors="ignore"))

    def _reviewing(self) -> bool:
        return self._status.get("state") == "Review" or self._status.get("awaiting") == "review"

    def _confirming(self) -> bool:
        if "awaiting" in self._status:
            return self._status.get("awaiting") == "confirm_press"
        return self._status.get("state") == "Approach"

    def _side(self) -> str:
        side = self._status.get("side")
        return side if side in ("front", "back") else "front"

    def _key(self, ch: str) -> None:
        with self._lock:
            if self._manual is not None:
                self._manual_key(ch)
                return
            k = ch.lower()
            msg: OperatorInput | None = None
            if k == "a":
                msg = AbortRequest(reason="operator pressed abort on the console", operator=self.operator)
                self._message = "abort sent"
            elif k in ("p", "r"):
                self._paused = k == "p"
                msg = PauseRequest(paused=self._paused, operator=self.operator)
                self._message = "pause sent" if self._paused else "resume sent"
            elif k in ("y", "n", "m"):
                if not self._reviewing():
                    self._message = f"'{k}': no registration is waiting for review"
                elif k == "m":
                    self._manual, self._line = [], ""
                    self._message = ""
                else:
                    msg = ReviewDecision(
                        side=self._side(),  # type: ignore[arg-type]
                        decision="accept" if k == "y" else "reject",
                        operator=self.operator,
                    )
                    self._message = "registration accepted" if k == "y" else "registration rejected"
            elif k in ("c", "s"):
                if not self._confirming():
                    self._message = f"'{k}': no press is waiting for confirmation"
                else:
                    msg = ConfirmPress(accept=k == "c", operator=self.operator)
                    self._message = "press confirmed" if k == "c" else "press skipped"
            elif ch.isprintable() and not ch.isspace():
                self._message = f"unknown key {ch!r}; keys: {', '.join(KEYS)}"
            if msg is not None:
                self._queue.append(msg)

    def _manual_key(self, ch: str) -> None:
        assert self._manual is not None
        if ch == "\x1b":
            self._manual, self._line = None, ""
            self._message = "landmark entry cancelled"
        elif ch in ("\x7f", "\b"):
            self._line = self._line[:-1]
        elif ch in ("\r", "\n"):
            line, self._line = self._line.strip(), ""
            if line in ("", "."):
                if not self._manual:
                    self._message = "no landmark entered yet (Esc cancels)"
                    return
                landmarks = dict(self._manual)
                self._queue.append(
                    ReviewDecision(
                        side=self._side(),  # type: ignore[arg-type]
                        decision="manual",
                        landmarks=landmarks,
                        operator=self.operator,
                    )
                )
                self._manual = None
                self._message = f"{len(landmarks)} landmark(s) sent"
                return
            try:
                self._manual.append(parse_landmark_line(line))
                self._message = ""
            except LandmarkLineError as e:
                self._message = str(e)
        elif ch.isprintable():
            self._line += ch

    # ------------------------------------------------------------------------------- display
    def _render(self) -> RenderableType:
        with self._lock:
            return render_status(
                self._status,
                message=self._message,
                keys_enabled=self.keys_enabled,
                paused=self._paused,
                manual=list(self._manual) if self._manual is not None else None,
                line=self._line,
            )

    def _update(self) -> None:
        live = self._live
        if live is not None:
            live.update(self._render())

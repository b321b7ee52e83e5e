"""The live Rerun view of a running exam (:class:`RerunSink`): it can never stop or slow the exam.

The exam's ``emit`` hook hands each event to :meth:`RerunSink.log`; a background writer
(:class:`auscultate.logs.background.BackgroundWriter`) draws it with
:class:`auscultate.logs.rerun_view.RerunMapper` into a file, a spawned viewer or a running one.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import rerun as rr

from auscultate.logs.background import BackgroundWriter
from auscultate.logs.codec import Event
from auscultate.logs.rerun_view import (
    RecordingSummary,
    RerunMapper,
    RerunSinkConfigError,
    RerunSinkError,
    blueprint,
    new_stream,
    spawn_viewer,
)

__all__ = ["GRPC_CLOSE_S", "Mode", "RerunSink"]

_log = logging.getLogger(__name__)

GRPC_CLOSE_S = 3.0
"""How long :meth:`RerunSink.close` waits for a ``spawn``/``connect`` sink (a viewer may be gone)."""

Mode = Literal["spawn", "connect", "save", "none"]


# ---------------------------------------------------------------------------------------------- sink
class RerunSink:
    """The live Rerun view of a running exam; it can never stop or slow the exam.

    ``mode``: ``"save"`` streams to ``path`` (``.rrd``), ``"spawn"`` starts a viewer and streams to it,
    ``"connect"`` streams to a running viewer at ``url`` (gRPC; ``None`` means Rerun's default), and
    ``"none"`` turns the sink off (nothing is created or written, no thread is started).

    Threading: the exam's thread only puts the event on a bounded queue (``queue_size``); one worker
    thread maps the events in order and writes them. ``save`` opens its file in the constructor (fast,
    fails early); ``spawn`` and ``connect`` open on the worker, because opening a gRPC connection
    blocks for seconds when no viewer listens (Rerun 0.41 waits 5 s). The mapping of one
    recording (WAV, envelope, spectrogram) takes milliseconds; neither reaches the exam. A ``strict``
    sink (tests) does everything on the caller's thread instead, so that failures raise there.

    Failures: :meth:`log` never raises unless ``strict``. The first failure (opening the backend, a
    mapping or backend error, or a full queue because the backend stalls) is reported once through
    ``on_error`` (default: this module's logger, level warning) and the sink disables itself; later
    events are dropped without work. ``on_error`` may be called from the worker thread and must not
    block. With ``strict`` the failure raises :class:`RerunSinkError`.
    """

    def __init__(
        self,
        mode: Mode,
        *,
        session_id: str,
        path: Path | None = None,
        url: str | None = None,
        strict: bool = False,
        on_error: Callable[[str], None] | None = None,
        queue_size: int = 4096,
        close_timeout_s: float = 15.0,
        start_utc: str | None = None,
    ) -> None:
        if mode not in ("spawn", "connect", "save", "none"):
            raise RerunSinkConfigError(f"unknown Rerun mode {mode!r}: use one of spawn, connect, save, none")
        if mode == "save" and path is None:
            raise RerunSinkConfigError("Rerun mode 'save' needs a path: pass path=DIR/session.rrd")
        if not session_id:
            raise RerunSinkConfigError("the Rerun sink needs the session id: pass session_id=...")
        if queue_size < 1:
            raise RerunSinkConfigError(f"queue_size must be at least 1, got {queue_size}")
        self.mode: Mode = mode
        self.session_id = session_id
        self.start_utc = start_utc  # the session's start (ISO 8601 UTC): the recording's start time
        self.path = Path(path) if path is not None else None
        self.url = url
        self.strict = strict
        self.close_timeout_s = float(close_timeout_s)
        self._on_error = on_error
        self._failed: str | None = None
        self._reported = False
        self._lock = threading.Lock()
        self._closed = mode == "none"
        self._rec: rr.RecordingStream | None = None
        self._mapper: RerunMapper | None = None
        self._summary: RecordingSummary | None = None
        self._writer: BackgroundWriter[Event] | None = None
        if mode == "none":
            return
        if strict or mode == "save":
            self._open()  # a local file opens in microseconds: fail early, on the caller's thread
        if not strict:
            # gRPC (spawn / connect) may block for seconds when it opens: on the worker, never the exam
            self._writer = BackgroundWriter(
                self._apply,
                name=f"rerun-sink-{session_id}",
                maxsize=queue_size,
                on_start=self._open if mode != "save" else None,
                on_stop=self._finish,
            )

    # ------------------------------------------------------------------------------------ state
    @property
    def enabled(self) -> bool:
        """True while the sink accepts events (not ``none``, not closed, no failure so far)."""
        return not self._closed and self._failed is None

    @property
    def error(self) -> str | None:
        """The one failure that disabled the sink, if any."""
        return self._failed

    def summary(self) -> RecordingSummary | None:
        """Rows logged (final after :meth:`close`); ``None`` for mode ``none`` or before anything ran."""
        if self._summary is not None:
            return self._summary
        m = self._mapper
        return m.summary(self.session_id, self.path) if m is not None else None

    # ---------------------------------------------------------------------------------- backend
    def _open(self) -> None:
        try:
            rec = new_stream(self.session_id, self.start_utc)
            bp = blueprint()
            if self.mode == "save":
                assert self.path is not None
                self.path.parent.mkdir(parents=True, exist_ok=True)
                rec.save(self.path, default_blueprint=bp)
            elif self.mode == "spawn":
                spawn_viewer(rec, bp)
            else:
                rec.connect_grpc(self.url, default_blueprint=bp)
            self._rec = rec
            self._mapper = RerunMapper(rec)
        except Exception as e:  # noqa: BLE001 - the sink must never take the exam down
            self._fail(f"Rerun sink ({self.mode}) could not start: {type(e).__name__}: {e}", e)

    def _apply(self, event: Event) -> None:
        mapper = self._mapper
        if mapper is None or self._failed is not None:
            return
        try:
            mapper.apply(event)
        except Exception as e:  # noqa: BLE001
            self._fail(
                f"Rerun sink failed on event seq {event.seq} ({event.type}): {type(e).__name__}: {e}", e
            )

    def _finish(self) -> None:
        """Flush (bounded: a viewer that went away must not hold the exam's shutdown) and disconnect."""
        if self._mapper is not None:
            self._summary = self._mapper.summary(self.session_id, self.path)
        rec, self._rec = self._rec, None
        if rec is None:
            return
        try:
            rec.flush(
                timeout_sec=self.close_timeout_s if self.mode == "save" else min(2.0, self.close_timeout_s)
            )
        except Exception as e:  # noqa: BLE001
            self._fail(f"Rerun sink ({self.mode}) could not flush: {type(e).__name__}: {e}", e)
        finally:
            try:
                rec.disconnect()
            except Exception:  # noqa: BLE001, S110 - nothing more to report
                pass

    def _fail(self, text: str, exc: BaseException | None) -> None:
        with self._lock:  # the worker and the exam's thread (queue full) may both get here
            if self._failed is None:
                self._failed = text
            first = not self._reported
            self._reported = True
        if self.strict:
            raise RerunSinkError(text) from exc
        if not first:
            return
        try:
            if self._on_error is not None:
                self._on_error(text)
            else:
                _log.warning("%s; the exam goes on without the Rerun view", text)
        except Exception:  # noqa: BLE001, S110 - a broken error callback must not stop the exam either
            pass

    # ---------------------------------------------------------------------------------- the API
    def log(self, event: Event) -> None:
        """Draw one event (see the module docstring for the mapping). Never blocks, never raises."""
        if self._closed or self._failed is not None:
            return
        if self._writer is None:  # strict: on the caller's thread
            self._apply(event)
            return
        if not self._writer.put(event):
            self._fail(
                f"Rerun sink fell {self._writer.maxsize} events behind at seq {event.seq} (backend stalled); "
                "the view stops here",
                None,
            )

    def close(self) -> None:
        """Finish the recording: drain the queue, flush, disconnect (idempotent; never raises unless
        strict). Waits at most ``close_timeout_s + 3`` s for ``save`` and :data:`GRPC_CLOSE_S` for
        ``spawn``/``connect``; then it reports the view as incomplete and returns."""
        if self._closed:
            return
        self._closed = True
        w = self._writer
        if w is None:
            self._finish()
            return
        # A file gets time to be complete; a viewer that does not answer gets a few seconds.
        wait = self.close_timeout_s + 3.0 if self.mode == "save" else min(self.close_timeout_s, GRPC_CLOSE_S)
        status = w.close(put_timeout_s=self.close_timeout_s, join_timeout_s=wait)
        if status == "stalled":
            self._fail(
                "Rerun sink could not finish: its backend is stalled; the view may be incomplete", None
            )
        elif status == "timeout":
            self._fail(f"Rerun sink did not finish within {wait:.0f} s; the view may be incomplete", None)
        elif w.error is not None:  # pragma: no cover - _apply, _open and _finish catch their own errors
            self._fail(f"Rerun sink failed: {type(w.error).__name__}: {w.error}", w.error)

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()



"""One background writer for the exam's sinks: a queue, one worker thread, the first error latched.

The exam's thread only puts items on the queue; the worker hands them, in order, to ``handle``. Both
the session log (:class:`auscultate.logs.mcap_log.SessionLog`) and the live Rerun view
(:class:`auscultate.logs.rerun_sink.RerunSink`) write through it::

    w = BackgroundWriter(write_one, name="session-log", idle=flush, idle_every_s=0.5)
    w.put(item)        # False when a bounded queue is full
    w.close()          # drain, run on_stop, join; "done", "stalled" or "timeout"
    w.error            # the first exception raised by on_start / handle / idle / on_stop

After an error the worker drops the items still queued (it does not call ``handle`` again), so a failed
backend neither blocks nor grows the caller's queue; the owner decides what the error means.
"""

from __future__ import annotations

import functools
import queue
import threading
from collections.abc import Callable
from typing import Generic, Literal, TypeVar, cast

__all__ = ["BackgroundWriter", "CloseStatus"]

T = TypeVar("T")
CloseStatus = Literal["done", "stalled", "timeout"]
_STOP = object()


class BackgroundWriter(Generic[T]):
    """See the module docstring. ``maxsize`` 0 is unbounded; ``idle`` runs when no item came for
    ``idle_every_s``; ``on_start`` runs first on the worker (e.g. opening a connection that may block),
    ``on_stop`` last (also after an error)."""

    def __init__(
        self,
        handle: Callable[[T], None],
        *,
        name: str,
        maxsize: int = 0,
        idle: Callable[[], None] | None = None,
        idle_every_s: float | None = None,
        on_start: Callable[[], None] | None = None,
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        if maxsize < 0:
            raise ValueError(f"maxsize must be 0 (unbounded) or more, got {maxsize}")
        if idle is not None and not (idle_every_s is not None and idle_every_s > 0):
            raise ValueError("idle needs idle_every_s > 0")
        self._handle = handle
        self._idle = idle
        self._idle_every = idle_every_s
        self._on_start = on_start
        self._on_stop = on_stop
        self._q: queue.Queue[object] = queue.Queue(maxsize=maxsize)
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def error(self) -> BaseException | None:
        """The first exception the worker met, if any."""
        return self._error

    @property
    def maxsize(self) -> int:
        return self._q.maxsize

    def _guard(self, fn: Callable[[], None]) -> None:
        if self._error is not None:
            return
        try:
            fn()
        except BaseException as e:  # noqa: BLE001 - latched for the owner, who reports it
            self._error = e

    def _run(self) -> None:
        if self._on_start is not None:
            self._guard(self._on_start)
        while True:
            try:
                item = self._q.get(timeout=self._idle_every) if self._idle is not None else self._q.get()
            except queue.Empty:
                assert self._idle is not None
                self._guard(self._idle)
                continue
            if item is _STOP:
                break
            if self._error is None:
                self._guard(functools.partial(self._handle, cast(T, item)))
        if self._on_stop is not None:
            try:
                self._on_stop()
            except BaseException as e:  # noqa: BLE001
                if self._error is None:
                    self._error = e

    def put(self, item: T) -> bool:
        """Queue one item for the worker (never blocks); False if the queue is full or closed."""
        if self._closed:
            return False
        try:
            self._q.put_nowait(item)
        except queue.Full:
            return False
        return True

    def close(self, put_timeout_s: float | None = None, join_timeout_s: float | None = None) -> CloseStatus:
        """Let the worker drain what is queued and stop. ``"stalled"``: the stop could not even be
        queued within ``put_timeout_s`` (the worker is stuck); ``"timeout"``: it did not finish within
        ``join_timeout_s``. Idempotent."""
        if not self._closed:
            self._closed = True
            try:
                self._q.put(_STOP, timeout=put_timeout_s)
            except queue.Full:
                return "stalled"
        self._thread.join(timeout=join_timeout_s)
        return "timeout" if self._thread.is_alive() else "done"

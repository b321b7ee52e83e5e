"""The session log: one MCAP file per exam, written as the exam runs, readable by standard tools.

* One channel per message type (``/<kind>/<type>``, e.g. ``/decision/exam.location_selected``), JSON
  encoded, with its JSON Schema registered; every message carries explicit ``log_time`` and
  ``publish_time`` (the event's ``t_ns`` from the exam's clock) and ``sequence`` (the event's ``seq``).
* Chunked (64 KiB) and zstd-compressed in 4 KiB blocks, with the CRCs, the channels repeated per chunk and
  the ``/audit/chain`` links of :mod:`auscultate.logs.mcap_writer`. The writer closes the chunk in progress whenever
  ``flush_every_s`` of wall time has passed since the last flush (the flush timer is infrastructure,
  injected as ``monotonic``, and never reaches the exam's decisions) and at every state transition,
  so a killed process loses at most the last chunk (at most about one second of events); each flush is
  fsynced (``fsync=False`` to skip).
* ``finish()`` writes the summary; it runs on every exit path (context manager).
* :func:`read_log` yields the typed events in ``seq`` order. It reads through
  :func:`auscultate.logs.integrity.scan_log`: every chunk's CRC is checked, a corrupt chunk is reported
  (which chunk, which seq range) and the chunks after it are still read; a file cut short is read up to
  the cut, the complete messages of a torn last chunk included; the audit chain is checked on every read.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from auscultate.logs.background import BackgroundWriter
from auscultate.logs.codec import CodecError, Event, Message, decode_event, encode_event, event_schema
from auscultate.logs.mcap_writer import CHAIN_TOPIC, ChunkWriter

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = "auscultate"
LIBRARY = "auscultate-logs"


class LogError(ValueError):
    """A log file could not be read (not MCAP, unreadable, unknown or newer schema)."""


ExtraView = tuple[str, str, bytes, bytes, int, int, str, str]
"""A derived message the writer adds beside an event (:class:`auscultate.logs.foxglove.View`): ``(topic,
schema_name, schema, data, log_time, publish_time, schema_encoding, message_encoding)``."""


def topic_of(msg: type[Message] | Message) -> str:
    return f"/{msg.KIND}/{msg.TYPE}"


@dataclass(frozen=True)
class _Metadata:
    """A metadata record queued behind the events (:meth:`SessionLog.add_metadata`)."""

    name: str
    data: dict[str, str]


class SessionLog:
    """Write events of one session to ``path`` (an MCAP file)."""

    def __init__(
        self,
        path: Path,
        metadata: dict[str, dict[str, str]] | None = None,
        *,
        chunk_size: int = 64 * 1024,
        flush_every_s: float = 0.5,
        monotonic: Callable[[], float] = time.monotonic,
        extra_views: Callable[[Event], Sequence[ExtraView]] | None = None,
        background: bool = True,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
        self._w = ChunkWriter(self._f, chunk_size=chunk_size, fsync=fsync)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._flush_every = flush_every_s
        self._mono = monotonic
        self._last_flush = monotonic()
        self._extra = extra_views
        self._closed = False
        self._dirty = False
        self._last_seq = 0
        self.bytes_written = 0
        self.events_written = 0
        for name, data in (metadata or {}).items():
            self._w.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._flush_now()
        # A writer thread owns the MCAP writer, so the exam loop only hands events over (its per-event
        # cost is a queue put); it flushes on the same schedule, and finish() drains the queue first.
        # Its first error is reported to the exam at the next write and at finish().
        self._writer: BackgroundWriter[Event | _Metadata] | None = None
        if background:
            self._writer = BackgroundWriter(
                self._write, name="session-log", idle=self._flush_if_dirty, idle_every_s=self._flush_every
            )

    @property
    def _error(self) -> BaseException | None:
        return self._writer.error if self._writer is not None else None

    def _flush_if_dirty(self) -> None:
        if self._dirty:
            self._flush_now()

    def _channel(
        self, topic: str, schema_name: str, schema: bytes, encoding: str = "jsonschema", message_encoding: str = "json"
    ) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._w.register_schema(name=schema_name, encoding=encoding, data=schema)
                self._schemas[schema_name] = sid
            cid = self._w.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid)
            self._channels[topic] = cid
        return cid

    def write(self, ev: Event) -> None:
        """Append one event (from the exam's thread)."""
        if self._closed:
            raise LogError(f"log {self.path} is already finished")
        if self._error is not None:
            raise LogError(f"writing {self.path} failed: {self._error}") from self._error
        if ev.seq <= self._last_seq:
            raise LogError(f"event seq {ev.seq} after {self._last_seq}: the log takes events in seq order")
        self._last_seq = ev.seq
        if self._writer is not None:
            self._writer.put(ev)  # unbounded: never refused while open
        else:
            self._write(ev)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """One more metadata record (e.g. what the devices said of themselves once connected), written
        in order with the events."""
        if self._closed:
            raise LogError(f"log {self.path} is already finished")
        item = _Metadata(name, {k: str(v) for k, v in data.items()})
        if self._writer is not None:
            self._writer.put(item)  # the writer thread owns the MCAP writer
        else:
            self._write(item)

    def _write(self, ev: Event | _Metadata) -> None:
        if isinstance(ev, _Metadata):
            self._w.add_metadata(ev.name, ev.data)
            self._dirty = True
            return
        msg = ev.payload
        cid = self._channel(topic_of(msg), f"auscultate.{msg.TYPE}/{msg.VERSION}", event_schema(type(msg)))
        data = encode_event(ev)
        self._w.add_message(channel_id=cid, log_time=ev.t_ns, publish_time=ev.t_ns, sequence=ev.seq, data=data)
        self.bytes_written += len(data)
        self.events_written += 1
        self._dirty = True
        if self._extra is not None:
            for topic, schema_name, schema, payload, log_time, publish_time, s_enc, m_enc in self._extra(ev):
                xid = self._channel(topic, schema_name, schema, s_enc, m_enc)
                self._w.add_message(
                    channel_id=xid, log_time=log_time, publish_time=publish_time, sequence=ev.seq, data=payload
                )
        if self._mono() - self._last_flush >= self._flush_every:
            self._flush_now()

    def _flush_now(self) -> None:
        self._w.flush()
        self._last_flush = self._mono()
        self._dirty = False

    def finish(self) -> None:
        """Drain pending events, write the summary and close the file. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._writer is not None:
                self._writer.close()
            self._w.finish()
        finally:
            self._f.close()
        if self._error is not None:
            raise LogError(f"writing {self.path} failed: {self._error}") from self._error

    def __enter__(self) -> SessionLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()


# -------------------------------------------------------------------------------------------- read
@dataclass
class ReadReport:
    path: Path
    events: int = 0
    recovered: bool = False  # the file was cut short (no footer) and was read up to the cut
    note: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    skipped: int = 0  # messages of foreign channels (e.g. Foxglove views) not decoded
    chain_links: int = 0  # messages of the audit chain (/audit/chain), checked by verify_chain, no events
    damage: list[str] = field(default_factory=list)  # one line per damaged record (integrity.Damage.describe)
    corrupt: bool = False  # a chunk (or record) holding events could not be read: events are missing
    cut_at: int = 0  # the first seq that is missing (a cut or a corrupt chunk); 0: none missing
    chain: str = ""  # the audit chain's verdict (integrity.ChainReport.message)
    chain_status: str = ""  # intact, broken, cut, none
    torn_messages: int = 0  # events recovered from the torn last chunk


def _check_magic(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise LogError(f"log file {path} does not exist") from None
    except OSError as e:
        raise LogError(f"log file {path} cannot be read ({e.strerror})") from None
    if head != MCAP_MAGIC:
        raise LogError(f"{path} is not an MCAP file (bad magic); give the session.mcap of an exam")


def _decode(data: bytes, topic: str) -> Event:
    try:
        return decode_event(data)
    except CodecError as e:
        raise LogError(f"cannot decode an event on {topic}: {e}") from None


def _is_event_topic(topic: str) -> bool:
    return topic.startswith(("/input/", "/decision/", "/request/"))


def read_log(path: Path, report: ReadReport | None = None) -> list[Event]:
    """All events of a session log in ``seq`` order: every chunk CRC-checked, damage reported in
    ``report`` (the chunks after a corrupt one are still read), a file cut short read up to the cut."""
    from auscultate.logs.integrity import IntegrityError, scan_log, verify_chain

    path = Path(path)
    rep = report if report is not None else ReadReport(path)
    try:
        sc = scan_log(path)
    except IntegrityError as e:
        raise LogError(str(e)) from None
    rep.metadata = sc.metadata
    rep.recovered = sc.cut_short
    torn = 0
    rep.damage = [d.describe() for d in sc.damage]
    rep.corrupt = bool(sc.corrupt)
    events: list[Event] = []
    for msg in sc.messages:
        if msg.topic == CHAIN_TOPIC:
            rep.chain_links += 1
            continue
        if not _is_event_topic(msg.topic):
            if msg.topic == "?":  # its channel record was lost with a corrupt chunk: an event if it decodes
                try:
                    events.append(decode_event(msg.data))
                    continue
                except CodecError:
                    pass
            rep.skipped += 1
            continue
        if not msg.checked:  # from a torn chunk: keep what decodes
            try:
                events.append(decode_event(msg.data))
                torn += 1
            except CodecError:
                pass
            continue
        events.append(_decode(msg.data, msg.topic))
    events.sort(key=lambda e: e.seq)
    rep.events = len(events)
    rep.torn_messages = torn
    if rep.recovered and not events and not rep.metadata:
        raise LogError(
            f"{path} holds no complete record after the MCAP header ({sc.size} bytes, cut short at the start); "
            "nothing can be read from it"
        )
    expect = 1
    for ev in events:
        if ev.seq != expect:
            break
        expect += 1
    if rep.recovered or rep.corrupt:
        rep.cut_at = expect
    ch = verify_chain(sc)
    rep.chain, rep.chain_status = ch.message, ch.status
    notes = []
    if rep.recovered:
        last = events[-1].seq if events else 0
        notes.append(f"log was cut short (no summary): recovered {len(events)} events, up to seq {last}"
                     + (f" ({rep.torn_messages} of them from the torn last chunk)" if rep.torn_messages else ""))
    if rep.corrupt:
        notes.append("log is damaged: " + "; ".join(d.describe() for d in sc.corrupt) + "; the chunks after it were read")
    elif sc.damage and not rep.recovered:
        notes.append("log is damaged, no event changed: " + "; ".join(d.describe() for d in sc.damage))
    if ch.status == "broken":
        notes.append("audit chain: " + ch.message)
    rep.note = "; ".join(notes)
    return events


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    rep = ReadReport(Path(path))
    read_log(path, rep)
    return rep.metadata


def metadata_json(meta: dict[str, dict[str, str]], name: str, key: str) -> Any:
    try:
        return json.loads(meta[name][key])
    except (KeyError, json.JSONDecodeError):
        raise LogError(f"log metadata lacks {name}.{key}; was this log written by auscultate?") from None

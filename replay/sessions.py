"""The index of a library of session logs: ``auscultate sessions DIR``, one line per log.

Read from each log's MCAP summary and metadata without decoding the whole file: the footer and
summary section give the channels, the message counts per channel and the chunk index; the ``exam``
metadata record gives the session id and the patient's pseudonym; then only the chunks that hold the
exam's last records (``exam.done``, ``exam.aborted``, ``exam.region_done``) are read, located through
the chunk index. Nothing else is decompressed (the point clouds and recordings that make up most of
a log are skipped). A log cut short (no summary) is read record by record instead, and says so.

``started``: the session's start in UTC (ISO 8601) and ``host``, from the ``session`` metadata record
(read once from the wall clock by the runner when the exam started; the exam itself never reads it, so
replay stays deterministic). A log written before that record existed has none; ``written`` is the time
the file was last written (UTC, from the file system), and ``duration_s`` the simulated exam time.
"""

from __future__ import annotations

import datetime
import io
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Chunk, MessageIndex, Metadata
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, get_chunk_data_stream

from auscultate.logs import messages as m
from auscultate.logs.codec import Event, decode_event
from auscultate.logs.mcap_log import MCAP_MAGIC, topic_of

DONE, ABORTED, REGION_DONE, QUALITY = (topic_of(t) for t in (m.ExamDone, m.ExamAborted, m.RegionDone, m.QualityEstimated))
LAST_RECORDS = (DONE, ABORTED, REGION_DONE)


@dataclass
class SessionEntry:
    log: str
    session_id: str = ""
    written: str = ""
    started: str = ""  # the session's start, UTC ISO 8601, from the log's metadata ("" in older logs)
    host: str = ""
    patient: str = ""
    outcome: str = ""  # done, aborted, incomplete (neither: the exam was cut short), unreadable
    duration_s: float | None = None
    auscultations: int | None = None
    lowest_best_quality: float | None = None
    regions_done: int = 0
    reason: str = ""
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def find_logs(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).rglob("*.mcap") if p.is_file())


def read_entry(path: Path) -> SessionEntry:
    """The index line of one log; never raises (an unreadable file is an ``unreadable`` entry)."""
    e = SessionEntry(str(path))
    try:
        st = os.stat(path)
        e.written = datetime.datetime.fromtimestamp(st.st_mtime, datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        with open(path, "rb") as f:
            if f.read(8) != MCAP_MAGIC:
                e.outcome, e.note = "unreadable", "not an MCAP file"
                return e
            f.seek(0)
            try:
                reader = make_reader(f)
                summary = reader.get_summary()
            except Exception:  # noqa: BLE001 - no summary or a torn footer: read record by record below
                summary = None
            if summary is None or not summary.chunk_indexes:
                f.seek(0)
                _from_records(e, StreamReader(f, skip_magic=False, validate_crcs=False).records)
                e.note = "cut short, no summary: read record by record"
                return e
            _from_summary(e, f, summary)
    except Exception as ex:  # noqa: BLE001 - one bad file is its own line, the index goes on
        e.outcome, e.note = "unreadable", " ".join(f"{type(ex).__name__}: {ex}".split())[:200]
    return e


def _exam_metadata(e: SessionEntry, md: dict[str, str]) -> None:
    e.session_id = md.get("session_id", "")
    e.patient = md.get("patient", "")


def _session_metadata(e: SessionEntry, md: dict[str, str]) -> None:
    e.started = md.get("start_utc", "")
    e.host = md.get("host", "")


def _from_summary(e: SessionEntry, f: Any, summary: Any) -> None:
    for mi in summary.metadata_indexes:
        if mi.name in ("exam", "session"):
            f.seek(mi.offset)
            rec = next(StreamReader(f, skip_magic=True, validate_crcs=False).records)
            if isinstance(rec, Metadata):
                (_exam_metadata if mi.name == "exam" else _session_metadata)(e, dict(rec.metadata))
    topics = {c.id: c.topic for c in summary.channels.values()}
    counts: dict[str, int] = {}
    if summary.statistics is not None:
        for cid, n in summary.statistics.channel_message_counts.items():
            counts[topics.get(cid, "?")] = counts.get(topics.get(cid, "?"), 0) + n
        e.duration_s = summary.statistics.message_end_time / 1e9
    e.auscultations = counts.get(QUALITY, 0)
    _fold(e, [decode_event(data) for data in _indexed_messages(f, summary, set(LAST_RECORDS))])


def _indexed_messages(f: Any, summary: Any, topics: set[str]) -> Iterable[bytes]:
    """The data of every message on ``topics``: only the chunks that hold one are read and decompressed
    (the chunk index says which), and in each only those messages are parsed (its message index says
    where they lie in the chunk)."""
    wanted = {cid for cid, ch in summary.channels.items() if ch.topic in topics}
    for ci in summary.chunk_indexes:
        cids = [cid for cid in ci.message_index_offsets if cid in wanted]
        if not cids:
            continue
        f.seek(ci.chunk_start_offset + 1 + 8)  # past the record's opcode and length
        stream, n = get_chunk_data_stream(Chunk.read(ReadDataStream(f)))
        buf = io.BytesIO(stream.read(n))  # the decompressed chunk: its messages are read at their offsets
        for cid in cids:
            f.seek(ci.message_index_offsets[cid] + 1 + 8)
            for _t, off in MessageIndex.read(ReadDataStream(f)).records:
                buf.seek(off)
                rec = ReadDataStream(buf)
                if rec.read1() != Opcode.MESSAGE:
                    raise ValueError(f"the message index of chunk at {ci.chunk_start_offset} points at no message")
                yield McapMessage.read(rec, rec.read8()).data


def _from_records(e: SessionEntry, records: Iterable[Any]) -> None:
    from mcap.records import Channel

    channels: dict[int, str] = {}
    payloads: list[Event] = []
    e.auscultations = 0
    end = 0
    try:
        for rec in records:
            if isinstance(rec, Channel):
                channels[rec.id] = rec.topic
            elif isinstance(rec, Metadata) and rec.name == "exam":
                _exam_metadata(e, dict(rec.metadata))
            elif isinstance(rec, Metadata) and rec.name == "session":
                _session_metadata(e, dict(rec.metadata))
            elif isinstance(rec, McapMessage):
                end = max(end, rec.log_time)
                t = channels.get(rec.channel_id)
                if t == QUALITY:
                    e.auscultations += 1
                elif t in LAST_RECORDS:
                    payloads.append(decode_event(rec.data))
    except Exception:  # noqa: BLE001 - a torn record ends the readable part
        pass
    e.duration_s = end / 1e9
    _fold(e, payloads)


def _fold(e: SessionEntry, events: list[Event]) -> None:
    """Outcome, exam time and lowest best quality from the exam's last records."""
    best: list[float] = []
    e.outcome = e.outcome or "incomplete"
    for ev in sorted(events, key=lambda x: x.seq):
        p = ev.payload
        if isinstance(p, m.RegionDone):
            e.regions_done += 1
            if p.best_quality is not None:
                best.append(float(p.best_quality))
        elif isinstance(p, m.ExamDone):
            e.outcome, e.duration_s, e.auscultations = "done", float(p.sim_time_s), int(p.auscultations)
        elif isinstance(p, m.ExamAborted):
            e.outcome, e.reason, e.duration_s = "aborted", p.reason, ev.t_ns / 1e9
    e.lowest_best_quality = min(best) if best else None


def index(folder: Path, workers: int | None = None) -> list[SessionEntry]:
    """Index lines of every ``*.mcap`` under ``folder`` (sorted by path); ``workers`` threads read files."""
    logs = find_logs(folder)
    if workers and workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            return list(ex.map(read_entry, logs))
    return [read_entry(p) for p in logs]

"""The MCAP writer of the session log: standard, indexed MCAP that survives being cut short or damaged.

Written with the record types of the ``mcap`` package (any MCAP reader opens the file), but laid out so
that a reader can recover what a cut or a flipped bit left (:mod:`auscultate.logs.integrity`):

* **zstd chunks in 4 KiB blocks.** Each chunk's records are compressed as they arrive, one zstd frame
  per chunk, with a block flushed after every ~4 KiB of records: a chunk torn by a cut still
  decompresses up to its last whole block, so the messages of a partial last chunk are recovered
  (measured on the fixtures: the file is no larger than with one-shot zstd).
* **Channels repeated per chunk.** Every chunk holds the channel record of each channel it uses, so a
  chunk read on its own (the others damaged) still says which topic each message belongs to; schemas
  are written once, before their first message, and all of them again in the summary.
* **CRCs everywhere MCAP has one:** each chunk's uncompressed CRC, the data section CRC in Data End,
  the summary CRC in the footer.
* **fsync on flush.** :meth:`ChunkWriter.flush` closes the chunk in progress, writes it and calls
  ``os.fsync`` (``fsync=False`` to skip; ``auscultate bench log`` measures the cost).
* **The audit chain** (tamper evidence, ``chain=True``): a running sha256 over every metadata record
  and every message in the order written (topic, log time, publish time, sequence, data). Before each
  chunk closes, a link message on ``/audit/chain`` records the running hash, the number of records it
  covers and their sequence range; :meth:`ChunkWriter.finish` writes a last link marked ``final``. See
  :func:`auscultate.logs.integrity.verify_chain`.
"""

from __future__ import annotations

import hashlib
import json
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
BLOCK_SIZE = 4096
CHAIN_TOPIC = "/audit/chain"
CHAIN_SCHEMA_NAME = "auscultate.audit.chain/1"
CHAIN_GENESIS = hashlib.sha256(b"auscultate audit chain v1").digest()
CHAIN_SCHEMA = json.dumps({
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "auscultate.audit.chain",
    "description": "A link of the log's tamper-evidence chain: the running sha256 over every metadata record and "
                   "message written before it (not the links).",
    "type": "object",
    "additionalProperties": False,
    "required": ["type", "version", "link", "count", "first_sequence", "last_sequence", "prev_sha256", "sha256", "final"],
    "properties": {
        "type": {"const": "auscultate.audit.chain"},
        "version": {"const": 1},
        "link": {"type": "integer", "minimum": 1},
        "count": {"type": "integer", "minimum": 0, "description": "records covered since the start of the log"},
        "first_sequence": {"type": "integer", "minimum": 0, "description": "lowest message sequence since the last link"},
        "last_sequence": {"type": "integer", "minimum": 0, "description": "highest message sequence since the last link"},
        "prev_sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
        "sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
        "final": {"type": "boolean", "description": "the last link, written when the log was finished"},
    },
}, sort_keys=True).encode()


def chain_message(h: bytes, topic: str, log_time: int, publish_time: int, sequence: int, data: bytes) -> bytes:
    """The running hash after one message."""
    t = topic.encode()
    return hashlib.sha256(h + b"m" + struct.pack("<IQQIQ", len(t), log_time, publish_time, sequence, len(data)) + t + data).digest()


def chain_metadata(h: bytes, name: str, data: dict[str, str]) -> bytes:
    """The running hash after one metadata record."""
    return hashlib.sha256(h + b"M" + json.dumps([name, sorted(data.items())]).encode()).digest()


@dataclass
class _Chunk:
    comp: zstandard.ZstdCompressionObj
    parts: list[bytes] = field(default_factory=list)
    size: int = 0
    unflushed: int = 0
    crc: int = 0
    start: int = 0
    end: int = 0
    messages: int = 0
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)
    channels: set[int] = field(default_factory=set)


class ChunkWriter:
    """A writer with the methods of :class:`mcap.writer.Writer` that the session log uses."""

    def __init__(self, f: BinaryIO, *, chunk_size: int = 64 * 1024, block_size: int = BLOCK_SIZE, fsync: bool = True,
                 chain: bool = True, level: int = 3) -> None:
        self._f = f
        self._chunk_size = chunk_size
        self._block = block_size
        self._fsync = fsync
        self._zc = zstandard.ZstdCompressor(level=level)
        self._pos = 0
        self._data_crc = 0
        self._schemas: dict[int, Schema] = {}
        self._schema_written: set[int] = set()
        self._channels: dict[int, Channel] = {}
        self._chunk: _Chunk | None = None
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts={}, chunk_count=0,
                                 message_count=0, metadata_count=0, message_start_time=0, message_end_time=0,
                                 schema_count=0)
        self._chain = chain
        self._h = CHAIN_GENESIS
        self._h_link = CHAIN_GENESIS
        self._links = 0
        self._chained = 0
        self._seq_lo: int | None = None
        self._seq_hi = 0
        self._chain_cid = 0
        self.fsyncs = 0

    # ------------------------------------------------------------------------------------- output
    def _out(self, data: bytes) -> None:
        self._f.write(data)
        self._data_crc = zlib.crc32(data, self._data_crc)
        self._pos += len(data)

    @staticmethod
    def _bytes(rec: McapRecord) -> bytes:
        b = RecordBuilder()
        rec.write(b)
        return bytes(b.end())

    def start(self, profile: str = "", library: str = "") -> None:
        self._out(MCAP_MAGIC)
        self._out(self._bytes(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._stats.schema_count += 1
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        cid = len(self._channels) + 1
        self._channels[cid] = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                                      metadata=dict(metadata or {}))
        self._stats.channel_count += 1
        return cid

    # ------------------------------------------------------------------------------------- chunks
    def _add_record(self, c: _Chunk, data: bytes) -> None:
        c.parts.append(c.comp.compress(data))
        c.crc = zlib.crc32(data, c.crc)
        c.size += len(data)
        c.unflushed += len(data)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        ch = self._channels[channel_id]
        c = self._chunk
        if c is None:
            c = self._chunk = _Chunk(self._zc.compressobj())
        if channel_id not in c.channels:
            if ch.schema_id and ch.schema_id not in self._schema_written:
                self._add_record(c, self._bytes(self._schemas[ch.schema_id]))
                self._schema_written.add(ch.schema_id)
            self._add_record(c, self._bytes(ch))
            c.channels.add(channel_id)
        c.index.setdefault(channel_id, []).append((log_time, c.size))
        self._add_record(c, self._bytes(Message(channel_id=channel_id, log_time=log_time, publish_time=publish_time,
                                                sequence=sequence, data=data)))
        c.start = log_time if c.messages == 0 else min(c.start, log_time)
        c.end = max(c.end, log_time)
        c.messages += 1
        st = self._stats
        st.message_start_time = log_time if st.message_count == 0 else min(st.message_start_time, log_time)
        st.message_end_time = max(st.message_end_time, log_time)
        st.message_count += 1
        st.channel_message_counts[channel_id] = st.channel_message_counts.get(channel_id, 0) + 1
        if self._chain and channel_id != self._chain_cid:
            self._h = chain_message(self._h, ch.topic, log_time, publish_time, sequence, data)
            self._chained += 1
            self._seq_lo = sequence if self._seq_lo is None else min(self._seq_lo, sequence)
            self._seq_hi = max(self._seq_hi, sequence)
        if c.unflushed >= self._block:
            c.parts.append(c.comp.flush(zstandard.COMPRESSOBJ_FLUSH_BLOCK))
            c.unflushed = 0
        if c.size >= self._chunk_size:
            self._close_chunk()

    def _link(self, final: bool) -> None:
        """Append a chain link to the chunk in progress (if anything was chained since the last one)."""
        if not self._chain or (not final and self._h == self._h_link):
            return
        if not self._chain_cid:
            sid = self.register_schema(CHAIN_SCHEMA_NAME, "jsonschema", CHAIN_SCHEMA)
            self._chain_cid = self.register_channel(CHAIN_TOPIC, "json", sid)
        self._links += 1
        body = {"type": "auscultate.audit.chain", "version": 1, "link": self._links, "count": self._chained,
                "first_sequence": self._seq_lo if self._seq_lo is not None else self._seq_hi,
                "last_sequence": self._seq_hi, "prev_sha256": self._h_link.hex(), "sha256": self._h.hex(), "final": final}
        self._h_link = self._h
        self._seq_lo = None
        t = self._stats.message_end_time
        self.add_message(self._chain_cid, t, json.dumps(body, sort_keys=True).encode(), t, self._links)

    def _close_chunk(self, link: bool = True) -> None:
        if link and self._chunk is not None:
            self._link(final=False)
        c = self._chunk
        if c is None:
            return
        self._chunk = None
        c.parts.append(c.comp.flush())
        data = b"".join(c.parts)
        rec = self._bytes(Chunk(compression="zstd", data=data, message_start_time=c.start, message_end_time=c.end,
                                uncompressed_crc=c.crc, uncompressed_size=c.size))
        start = self._pos
        self._out(rec)
        ci = ChunkIndex(message_start_time=c.start, message_end_time=c.end, chunk_start_offset=start,
                        chunk_length=len(rec), message_index_offsets={}, message_index_length=0, compression="zstd",
                        compressed_size=len(data), uncompressed_size=c.size)
        idx_start = self._pos
        for cid, entries in c.index.items():
            ci.message_index_offsets[cid] = self._pos
            self._out(self._bytes(MessageIndex(channel_id=cid, records=entries)))
        ci.message_index_length = self._pos - idx_start
        self._chunk_indexes.append(ci)
        self._stats.chunk_count += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._close_chunk()
        start = self._pos
        rec = self._bytes(Metadata(name=name, metadata=dict(data)))
        self._out(rec)
        self._metadata_indexes.append(MetadataIndex(offset=start, length=len(rec), name=name))
        self._stats.metadata_count += 1
        if self._chain:
            self._h = chain_metadata(self._h, name, data)
            self._chained += 1

    def flush(self) -> None:
        """Close the chunk in progress, write everything, flush and (``fsync=True``) fsync the file."""
        self._close_chunk()
        self._f.flush()
        if self._fsync:
            os.fsync(self._f.fileno())
            self.fsyncs += 1

    def finish(self) -> None:
        """The final chain link, the last chunk, Data End, the summary and the footer (does not close the file)."""
        if self._chain:
            self._link(final=True)
        self._close_chunk(link=False)
        self._out(self._bytes(DataEnd(data_section_crc=self._data_crc)))
        summary_start = self._pos
        groups: list[tuple[int, list[McapRecord]]] = [
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [self._stats]),
            (Opcode.CHUNK_INDEX, list(self._chunk_indexes)),
            (Opcode.METADATA_INDEX, list(self._metadata_indexes)),
        ]
        summary = bytearray()
        offsets = []
        for op, recs in groups:
            if not recs:
                continue
            g = b"".join(self._bytes(r) for r in recs)
            offsets.append(SummaryOffset(group_opcode=op, group_start=summary_start + len(summary), group_length=len(g)))
            summary += g
        offset_start = summary_start + len(summary)
        for so in offsets:
            summary += self._bytes(so)
        crc = zlib.crc32(bytes(summary))
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
        self._f.write(bytes(summary))
        self._f.write(self._bytes(Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc)))
        self._f.write(MCAP_MAGIC)
        self._f.flush()
        if self._fsync:
            os.fsync(self._f.fileno())
            self.fsyncs += 1

    @property
    def chain_head(self) -> str:
        """The running hash so far (after :meth:`finish`: the final hash)."""
        return self._h.hex()

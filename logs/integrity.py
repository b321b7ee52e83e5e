"""Reading a session log as an auditor must: every CRC checked, damage located, the rest still read.

:func:`scan_log` walks the file record by record (it does not trust the summary):

* every chunk is decompressed and its CRC checked; a chunk that fails is reported as **corrupt** (its
  number, byte offset and the seq range it held, from its neighbours) and skipped; the chunks after it
  are still read. A record whose length field is damaged is skipped by finding the next valid record
  (through the summary's chunk index when the summary's own CRC holds, else by searching for the next
  record whose structure and CRC check out);
* a file **cut short** is read up to the cut, and the complete messages of the torn last chunk are
  recovered from its whole zstd blocks (the writer flushes a block every 4 KiB,
  :mod:`auscultate.logs.mcap_writer`); those are marked as not CRC-checked;
* the data section CRC (Data End), the summary CRC (footer), the message indexes and both magics are
  checked too, so a changed byte outside the chunks is reported as well (it changes no event).

:func:`verify_chain` recomputes the audit chain (``/audit/chain``, written by the session log) and
says whether it is intact, where it breaks, or that the log has none (written before tamper
evidence). :func:`recover` writes what a scan found into a fresh, indexed MCAP.

What the chain proves: that the records are the ones the writer hashed, unless whoever edited them
also recomputed every later link. Keep the final hash that ``auscultate info --verify`` prints
elsewhere (e.g. in the clinic's record) to detect that too.
"""

from __future__ import annotations

import functools
import io
import json
import re
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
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

from auscultate.logs.mcap_writer import (
    CHAIN_GENESIS,
    CHAIN_TOPIC,
    MCAP_MAGIC,
    ChunkWriter,
    chain_message,
    chain_metadata,
)

__all__ = ["ChainReport", "Damage", "IntegrityError", "Scan", "recover", "scan_log", "verify_chain"]


class IntegrityError(ValueError):
    """The file is no MCAP log at all (empty, too short, not MCAP)."""


@dataclass
class ScannedMessage:
    topic: str
    channel_id: int
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    chunk: int  # 1-based number of the chunk record in the file (0: outside a chunk)
    checked: bool = True  # False: from a torn chunk, whose CRC could not be checked
    at: int = 0  # byte offset of the record (the chunk) that held it


@dataclass
class ScannedMetadata:
    name: str
    data: dict[str, str]


@dataclass
class Damage:
    kind: str  # corrupt (events lost), torn (cut short inside it), index / summary / data / magic (no event changed)
    offset: int
    what: str
    chunk: int = 0
    seq_lo: int | None = None  # the seq range the damaged chunk held (inferred from its neighbours)
    seq_hi: int | None = None

    def describe(self) -> str:
        where = f"chunk {self.chunk} at byte {self.offset}" if self.chunk else f"byte {self.offset}"
        s = f"{where}: {self.what}"
        if self.kind == "corrupt":
            if self.seq_lo is not None and self.seq_hi is not None and self.seq_hi >= self.seq_lo:
                s += f"; seq {self.seq_lo}-{self.seq_hi} lost"
            elif self.seq_lo is not None and self.seq_hi is None:
                s += f"; seq {self.seq_lo} on lost"
        return s


@dataclass
class Scan:
    path: Path
    size: int
    header: Header | None = None
    items: list[ScannedMessage | ScannedMetadata] = field(default_factory=list)
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    damage: list[Damage] = field(default_factory=list)
    chunks: int = 0  # chunk records found (good, corrupt or torn)
    cut_short: bool = False  # no footer: the file ends early
    torn_messages: int = 0  # messages recovered from a torn last chunk
    summary_ok: bool | None = None  # None: no summary

    @property
    def messages(self) -> list[ScannedMessage]:
        return [i for i in self.items if isinstance(i, ScannedMessage)]

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return {i.name: i.data for i in self.items if isinstance(i, ScannedMetadata)}

    @property
    def corrupt(self) -> list[Damage]:
        return [d for d in self.damage if d.kind == "corrupt"]


class _Bad(Exception):
    pass


_OPS = {int(o) for o in Opcode}
_CANDIDATE = re.compile(rb"[\x01-\x10](?=[\x00-\xff]{4}\x00{4})", re.DOTALL)


def _strict(read: Callable[[ReadDataStream], Any], body: bytes) -> Any:
    s = ReadDataStream(io.BytesIO(body))
    try:
        rec = read(s)
    except Exception as e:  # noqa: BLE001 - any parse failure is damage
        raise _Bad(f"unreadable record ({type(e).__name__})") from None
    if s.count != len(body):
        raise _Bad("record length does not match its content")
    return rec


def _read_message(s: ReadDataStream, length: int) -> Message:
    return Message.read(s, length)


def _chunk_fields(body: bytes) -> tuple[int, int, str, int, int]:
    """(uncompressed size, crc, compression, data start, data length) of a chunk record's body."""
    if len(body) < 40:
        raise _Bad("chunk header cut short")
    _s, _e, usize, crc, clen = struct.unpack_from("<QQQII", body, 0)
    if clen > 8 or len(body) < 40 + clen:
        raise _Bad("chunk header unreadable")
    try:
        comp = body[32:32 + clen].decode()
    except UnicodeDecodeError:
        raise _Bad("chunk compression name unreadable") from None
    if comp not in ("", "zstd", "lz4"):
        raise _Bad(f"unknown chunk compression {comp!r}")
    (dlen,) = struct.unpack_from("<Q", body, 32 + clen)
    return usize, crc, comp, 40 + clen, dlen


def _decompress(comp: str, data: bytes, partial: bool = False) -> bytes:
    if comp == "zstd":
        return bytes(zstandard.ZstdDecompressor().decompressobj().decompress(data))
    if comp == "lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    return data


def _inner(data: bytes, partial: bool) -> list[tuple[int, McapRecord]]:
    """The records of a decompressed chunk with their offsets (``partial``: stop at the first incomplete one)."""
    out: list[tuple[int, McapRecord]] = []
    pos = 0
    while pos < len(data):
        if pos + 9 > len(data):
            if partial:
                break
            raise _Bad("chunk content cut inside a record")
        op = data[pos]
        (ln,) = struct.unpack_from("<Q", data, pos + 1)
        if pos + 9 + ln > len(data):
            if partial:
                break
            raise _Bad("chunk content cut inside a record")
        body = data[pos + 9:pos + 9 + ln]
        if op == Opcode.MESSAGE:
            out.append((pos, _strict(functools.partial(_read_message, length=ln), body)))
        elif op == Opcode.CHANNEL:
            out.append((pos, _strict(Channel.read, body)))
        elif op == Opcode.SCHEMA:
            out.append((pos, _strict(Schema.read, body)))
        elif not partial:
            raise _Bad(f"unexpected record 0x{op:02x} in a chunk")
        pos += 9 + ln
    return out


_SUMMARY_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    Opcode.SCHEMA: Schema.read, Opcode.CHANNEL: Channel.read, Opcode.STATISTICS: Statistics.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read, Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read, Opcode.ATTACHMENT_INDEX: lambda s: None,
}


class _Scanner:
    def __init__(self, path: Path, buf: bytes) -> None:
        self.buf = buf
        self.n = len(buf)
        self.scan = Scan(path, len(buf))
        self.anchors: list[int] = []  # record offsets known from a CRC-checked summary
        self.footer_at = -1
        self.summary_start = -1
        self.last_chunk: dict[int, tuple[int, int]] = {}  # offset in chunk -> (channel, log_time)
        self.at = 0  # offset of the record being read

    # ----------------------------------------------------------------------------- summary
    def read_summary(self) -> None:
        b, n = self.buf, self.n
        fo = n - 8 - 29
        if fo < 8:
            return
        marks = [b[n - 8:] == MCAP_MAGIC, b[fo] == Opcode.FOOTER, struct.unpack_from("<Q", b, fo + 1)[0] == 20]
        if sum(marks) < 2:
            return  # no footer: cut short (or not where it should be)
        self.footer_at = fo
        if not all(marks):
            what = ("the trailing MCAP magic", "the footer's record type", "the footer's length")[marks.index(False)]
            self.scan.damage.append(Damage("magic" if not marks[0] else "summary", fo, f"{what} is damaged (the events are unaffected)"))
        start, off_start, crc = struct.unpack_from("<QQI", b, fo + 9)
        if start == 0:
            return
        self.summary_start = start
        if not 8 < start <= fo:
            self.scan.summary_ok = False
            self.scan.damage.append(Damage("summary", fo, "the footer's summary offset is out of the file"))
            return
        calc = zlib.crc32(b[fo:fo + 9 + 16], zlib.crc32(b[start:fo]))
        if crc != 0 and calc != crc:
            self.scan.summary_ok = False
            self.scan.damage.append(Damage("summary", start, "the summary's CRC does not match (the events are unaffected)"))
            return
        pos = start
        try:
            while pos < fo:
                op = b[pos]
                (ln,) = struct.unpack_from("<Q", b, pos + 1)
                rd = _SUMMARY_READERS.get(op)
                if rd is None or pos + 9 + ln > fo:
                    raise _Bad("unexpected record in the summary")
                rec = _strict(rd, b[pos + 9:pos + 9 + ln])
                if isinstance(rec, ChunkIndex):
                    self.anchors.append(rec.chunk_start_offset)
                    self.anchors.extend(rec.message_index_offsets.values())
                elif isinstance(rec, MetadataIndex):
                    self.anchors.append(rec.offset)
                elif isinstance(rec, Channel):
                    self.scan.channels.setdefault(rec.id, rec)
                elif isinstance(rec, Schema):
                    self.scan.schemas.setdefault(rec.id, rec)
                pos += 9 + ln
        except (_Bad, struct.error):
            self.scan.summary_ok = False
            self.scan.damage.append(Damage("summary", pos, "the summary is unreadable (the events are unaffected)"))
            return
        self.scan.summary_ok = True
        self.anchors.extend([start - 13, start, fo])  # Data End, the summary, the footer
        self.anchors.sort()

    # ----------------------------------------------------------------------------- records
    def valid_at(self, q: int) -> bool:
        b = self.buf
        if q + 9 > self.n or b[q] not in _OPS:
            return False
        (ln,) = struct.unpack_from("<Q", b, q + 1)
        if q + 9 + ln > self.n:
            return False
        body = b[q + 9:q + 9 + ln]
        op = b[q]
        try:
            if op == Opcode.CHUNK:
                usize, crc, comp, ds, dl = _chunk_fields(body)
                if ds + dl != len(body):
                    return False
                data = _decompress(comp, body[ds:])
                return len(data) == usize and zlib.crc32(data) == crc
            if op == Opcode.DATA_END:
                return ln == 4
            if op == Opcode.FOOTER:
                return ln == 20 and b[q + 29:q + 37] == MCAP_MAGIC
            if op == Opcode.MESSAGE_INDEX:
                _strict(MessageIndex.read, body)
                return True
            if op == Opcode.METADATA:
                _strict(Metadata.read, body)
                return True
            rd = _SUMMARY_READERS.get(op)
            if rd is not None and op not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.ATTACHMENT_INDEX):
                _strict(rd, body)
                return True
        except (_Bad, zstandard.ZstdError, RuntimeError, struct.error, ValueError):
            return False
        return False

    def resync(self, start: int) -> int | None:
        """The offset of the next valid record at or after ``start``."""
        if self.anchors:
            for a in self.anchors:
                if a >= start and self.valid_at(a):
                    return a
            return None
        for m in _CANDIDATE.finditer(self.buf, start):
            if self.valid_at(m.start()):
                return m.start()
        return None

    def chunk(self, pos: int, body: bytes) -> None:
        sc = self.scan
        sc.chunks += 1
        k = sc.chunks
        usize, crc, comp, ds, dl = _chunk_fields(body)
        if ds + dl != len(body):
            raise _Bad("chunk data length does not match the record length")
        try:
            data = _decompress(comp, body[ds:])
        except Exception as e:  # noqa: BLE001 - zstd, lz4: damaged compressed data
            sc.damage.append(Damage("corrupt", pos, f"corrupt chunk (cannot be decompressed: {type(e).__name__})", k))
            self.last_chunk = {}
            return
        if len(data) != usize or (crc != 0 and zlib.crc32(data) != crc):
            sc.damage.append(Damage("corrupt", pos, "corrupt chunk (CRC mismatch)", k))
            self.last_chunk = {}
            return
        try:
            recs = _inner(data, partial=False)
        except _Bad as e:
            sc.damage.append(Damage("corrupt", pos, f"corrupt chunk ({e})", k))
            self.last_chunk = {}
            return
        self.last_chunk = {}
        for off, r in recs:
            if isinstance(r, Message):
                self.last_chunk[off] = (r.channel_id, r.log_time)
                self.add_message(r, k, True)
            else:
                self.add_def(r)

    def torn_chunk(self, pos: int) -> None:
        sc = self.scan
        sc.chunks += 1
        body = self.buf[pos + 9:]
        try:
            _u, _c, comp, ds, _dl = _chunk_fields(body)
            data = b""
            if comp == "zstd":
                data = bytes(zstandard.ZstdDecompressor().decompressobj().decompress(body[ds:]))
            elif comp == "":
                data = body[ds:]
            recs = _inner(data, partial=True)
        except (_Bad, zstandard.ZstdError, struct.error):
            recs = []
        n = 0
        for _off, r in recs:
            if isinstance(r, Message):
                self.add_message(r, sc.chunks, False)
                n += 1
            else:
                self.add_def(r)
        sc.torn_messages = n
        sc.damage.append(Damage("torn", pos, f"the file ends inside this chunk; {n} complete messages recovered from it "
                                             "(not CRC-checked: the chunk's CRC covers the whole chunk)", sc.chunks))

    def add_def(self, r: McapRecord) -> None:
        if isinstance(r, Channel):
            self.scan.channels[r.id] = r
        elif isinstance(r, Schema):
            self.scan.schemas[r.id] = r

    def add_message(self, r: Message, chunk: int, checked: bool) -> None:
        ch = self.scan.channels.get(r.channel_id)
        self.scan.items.append(ScannedMessage(ch.topic if ch else "?", r.channel_id, r.log_time, r.publish_time,
                                              r.sequence, r.data, chunk, checked, self.at))

    def message_index(self, pos: int, body: bytes) -> None:
        mi = _strict(MessageIndex.read, body)
        if not self.last_chunk:
            return
        for t, off in mi.records:
            if self.last_chunk.get(off) != (mi.channel_id, t):
                self.scan.damage.append(Damage("index", pos, f"message index of chunk {self.scan.chunks} is wrong "
                                                              "(the events are unaffected)"))
                return

    def record(self, pos: int, op: int, body: bytes) -> None:
        sc = self.scan
        if op == Opcode.CHUNK:
            self.chunk(pos, body)
        elif op == Opcode.MESSAGE_INDEX:
            self.message_index(pos, body)
        elif op == Opcode.METADATA:
            md = _strict(Metadata.read, body)
            sc.items.append(ScannedMetadata(md.name, dict(md.metadata)))
        elif op == Opcode.HEADER:
            sc.header = _strict(Header.read, body)
        elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
            self.add_def(_strict(Schema.read if op == Opcode.SCHEMA else Channel.read, body))
        elif op == Opcode.MESSAGE:
            self.add_message(_strict(functools.partial(_read_message, length=len(body)), body), 0, True)
        elif op == Opcode.DATA_END:
            if len(body) != 4:
                raise _Bad("Data End record of the wrong length")
            (crc,) = struct.unpack("<I", body)
            if crc != 0 and crc != zlib.crc32(self.buf[:pos]) and not sc.damage:
                sc.damage.append(Damage("data", pos, "the data section's CRC does not match: a byte outside the chunks "
                                                     "(header, metadata or a message index) changed"))
        elif op == Opcode.FOOTER:
            _strict(Footer.read, body)
        elif op in _SUMMARY_READERS or op in (Opcode.ATTACHMENT,):
            pass  # summary records (checked by read_summary) and attachments: no events
        else:
            raise _Bad(f"unknown record type 0x{op:02x} (a damaged byte?)")

    def run(self) -> Scan:
        b, n, sc = self.buf, self.n, self.scan
        self.read_summary()
        pos = 8
        if b[:8] != MCAP_MAGIC:
            sc.damage.append(Damage("magic", 0, "the leading MCAP magic is damaged"))
        done = False
        while pos < n:
            if pos + 9 > n:
                sc.cut_short = True
                break
            op = b[pos]
            (ln,) = struct.unpack_from("<Q", b, pos + 1)
            end = pos + 9 + ln
            if end > n and pos == self.footer_at:
                sc.damage.append(Damage("summary", pos, "the footer's length field is damaged (the events are unaffected)"))
                done = True
                break
            if end > n:
                self.at = pos
                nxt = self.resync(pos + 1)
                if nxt is None:
                    sc.cut_short = True
                    if op == Opcode.CHUNK:
                        self.torn_chunk(pos)
                    break
                self.damaged(pos, "record length damaged", op)
                pos = nxt
                continue
            if pos == self.footer_at:
                done = True
                break
            if pos == self.summary_start and self.scan.summary_ok:
                pos = self.footer_at  # the summary was read and CRC-checked by read_summary
                continue
            self.at = pos
            counted = sc.chunks
            try:
                self.record(pos, op, b[pos + 9:end])
            except (_Bad, struct.error) as e:
                if op != Opcode.CHUNK and self.is_chunk(b[pos + 9:end]):
                    sc.damage.append(Damage("index", pos, f"the record type byte is damaged (0x{op:02x}); "
                                                          "the chunk itself is intact and was read"))
                    self.chunk(pos, b[pos + 9:end])
                    pos = end
                    continue
                nxt = self.resync(pos + 1)
                self.damaged(pos, str(e), op, counted=sc.chunks > counted)
                if nxt is None:
                    break
                pos = nxt
                continue
            pos = end
        if not done and not sc.cut_short and self.footer_at < 0:
            sc.cut_short = True
        if not done and self.footer_at >= 0:
            sc.cut_short = False  # the footer is there: whatever stopped the walk was damage, reported above
        _seq_ranges(sc)
        return sc

    def is_chunk(self, body: bytes) -> bool:
        try:
            usize, crc, comp, ds, dl = _chunk_fields(body)
            if ds + dl != len(body):
                return False
            data = _decompress(comp, body[ds:])
            return len(data) == usize and zlib.crc32(data) == crc
        except Exception:  # noqa: BLE001 - not a chunk
            return False

    def damaged(self, pos: int, why: str, op: int, counted: bool = False) -> None:
        sc = self.scan
        if op == Opcode.CHUNK:
            if not counted:
                sc.chunks += 1
            sc.damage.append(Damage("corrupt", pos, f"corrupt chunk record ({why})", sc.chunks))
        else:
            sc.damage.append(Damage("corrupt", pos, f"damaged record 0x{op:02x} ({why}); skipped to the next valid record"))


def _seq_ranges(sc: Scan) -> None:
    """The seq range each corrupt record held: after the highest seq read before it, before the lowest after it."""
    seqs = [(msg.at, msg.sequence) for msg in sc.messages if msg.topic != CHAIN_TOPIC]
    for d in sc.damage:
        if d.kind != "corrupt":
            continue
        before = [q for at, q in seqs if at < d.offset]
        after = [q for at, q in seqs if at > d.offset]
        d.seq_lo = (max(before) + 1) if before else 1
        d.seq_hi = (min(after) - 1) if after else None
        if not d.chunk and d.seq_hi is not None and d.seq_hi < d.seq_lo:
            d.kind, d.what = "index", d.what + " (no event lost)"  # e.g. a message index between two chunks


def scan_log(path: Path) -> Scan:
    """Read every record of an MCAP file, checking every CRC (module docstring). Raises
    :class:`IntegrityError` for a file that is no MCAP log at all."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        raise IntegrityError(f"log file {path} does not exist") from None
    except IsADirectoryError:
        raise IntegrityError(f"{path} is a folder; give the session.mcap of an exam") from None
    except OSError as e:
        raise IntegrityError(f"log file {path} cannot be read ({e.strerror})") from None
    if not buf:
        raise IntegrityError(f"{path} is empty (0 bytes), not an MCAP file; give the session.mcap of an exam")
    if buf[:8] != MCAP_MAGIC and not (len(buf) > 17 and buf[8] == Opcode.HEADER and b"auscultate" in buf[9:64]):
        raise IntegrityError(f"{path} is not an MCAP file (bad magic); give the session.mcap of an exam")
    if len(buf) < 8 + 9:
        raise IntegrityError(f"{path} is {len(buf)} bytes, cut short inside the MCAP header; nothing can be read from it")
    return _Scanner(path, buf).run()


# --------------------------------------------------------------------------------------- chain
@dataclass
class ChainReport:
    status: str  # intact, broken, cut (intact as far as it goes, no final link), none
    message: str
    links: int = 0
    final_sha256: str = ""
    broken_link: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "intact"


def verify_chain(sc: Scan) -> ChainReport:
    """Recompute the audit chain over the scanned records and compare it with every link."""
    links = [i for i in sc.items if isinstance(i, ScannedMessage) and i.topic == CHAIN_TOPIC]
    if not links:
        return ChainReport("none", "no chain: written before tamper evidence"
                           + (", or cut short before its first link" if sc.cut_short else ""))
    h, count, n_links, prev = CHAIN_GENESIS, 0, 0, CHAIN_GENESIS.hex()
    last_seq = 0
    final = False
    after_final = 0
    since_link = 0
    for it in sc.items:
        if isinstance(it, ScannedMetadata):
            h = chain_metadata(h, it.name, it.data)
            count += 1
        elif it.topic != CHAIN_TOPIC:
            h = chain_message(h, it.topic, it.log_time, it.publish_time, it.sequence, it.data)
            count += 1
            since_link += 1
            if final:
                after_final += 1
        else:
            try:
                link = json.loads(it.data)
                rec_count, rec_sha, rec_prev = int(link["count"]), str(link["sha256"]), str(link["prev_sha256"])
                lo, hi, is_final = int(link["first_sequence"]), int(link["last_sequence"]), bool(link["final"])
            except (ValueError, KeyError, TypeError):
                return ChainReport("broken", f"chain breaks at link {n_links + 1}: the link record is unreadable",
                                   n_links, broken_link=n_links + 1)
            n_links += 1
            if rec_prev != prev or rec_count != count or rec_sha != h.hex():
                what = "a record is missing" if rec_count != count else "a record differs from what was hashed"
                where = f"seq {lo}-{hi}" if n_links > 1 else f"the metadata or seq {lo}-{hi}"
                return ChainReport("broken", f"chain breaks at link {n_links} (covering {where}, after seq {last_seq}): "
                                             f"{what}; the log was edited or damaged there",
                                   n_links, broken_link=n_links)
            prev = rec_sha
            last_seq = hi
            since_link = 0
            final = final or is_final
    if final and after_final == 0:
        return ChainReport("intact", f"intact: {count} records in {n_links} links, final sha256 {prev}", n_links, prev)
    if final:
        return ChainReport("broken", f"{after_final} records after the final link (appended after the log was finished)",
                           n_links, broken_link=n_links)
    return ChainReport("cut", f"intact up to link {n_links} (seq {last_seq}), no final link: the log was cut short"
                              + (f"; the {since_link} messages after it are not covered" if since_link else ""),
                       n_links, prev)


# --------------------------------------------------------------------------------------- recover
def recover(src: Path, dst: Path, *, fsync: bool = True) -> Scan:
    """Write every record a scan of ``src`` found (metadata, schemas, channels, messages, the audit links as
    they were) into a fresh, indexed MCAP at ``dst``. Returns the scan."""
    sc = scan_log(src)
    with open(dst, "wb") as f:
        w = ChunkWriter(f, fsync=fsync, chain=False)
        hdr = sc.header
        w.start(profile=hdr.profile if hdr else "auscultate", library=hdr.library if hdr else "auscultate-recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for it in sc.items:
            if isinstance(it, ScannedMetadata):
                w.add_metadata(it.name, it.data)
                continue
            cid = channel_ids.get(it.channel_id)
            if cid is None:
                ch = sc.channels.get(it.channel_id)
                sid = 0
                if ch is not None and ch.schema_id in sc.schemas:
                    sid = schema_ids.get(ch.schema_id, 0)
                    if not sid:
                        s = sc.schemas[ch.schema_id]
                        sid = schema_ids[ch.schema_id] = w.register_schema(s.name, s.encoding, s.data)
                cid = channel_ids[it.channel_id] = w.register_channel(
                    ch.topic if ch else f"/unknown/{it.channel_id}", ch.message_encoding if ch else "", sid,
                    dict(ch.metadata) if ch else {})
            w.add_message(cid, it.log_time, it.data, it.publish_time, it.sequence)
        w.finish()
    return sc

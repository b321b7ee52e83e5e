"""Integrity of the session log (#26): CRCs checked on every read, damage located and read past, a cut
log's torn last chunk recovered, `auscultate recover`, and the tamper-evidence chain."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from auscultate.logs import messages as m
from auscultate.logs.codec import Event, encode_event
from auscultate.logs.integrity import recover, scan_log, verify_chain
from auscultate.logs.mcap_log import LogError, ReadReport, SessionLog, read_log

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "heart-ro-s2" / "session.mcap"
LEGACY = ROOT / "tests" / "fixtures" / "legacy" / "session.mcap"  # written before the audit chain
META = {"exam": {"session_id": "s", "seed": "1"}, "protocol": {"config": "{}"}}


def _payload(i: int) -> m.Message:
    if i % 3 == 0:
        return m.Audio(samples=np.linspace(0, 1, 300, dtype=np.float32) * i, sample_rate=4000, device_id="st")
    return m.Note(level="info", text=f"note {i}")


def write_log(path: Path, n: int = 120, chunk_size: int = 4096, flush_every: int = 10) -> Path:
    with SessionLog(path, META, chunk_size=chunk_size, background=False, flush_every_s=1e9, monotonic=lambda: 0.0) as log:
        for i in range(1, n + 1):
            log.write(Event("s", i, i * 1_000_000, _payload(i)))
            if flush_every and i % flush_every == 0:
                log._flush_now()
    return path


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "auscultate.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


def test_one_bit_flipped_in_each_block_never_changes_an_event_silently_nor_loses_the_chunks_after(tmp_path):
    """The issue's trial on a small log: one bit flipped in each of ~150 blocks in turn. Every flip is
    reported, no event read differs from the original, and the only events missing are those of the
    record reported corrupt (its seq range): the chunks after it are read."""
    path = write_log(tmp_path / "s.mcap")
    data = path.read_bytes()
    orig = {e.seq: encode_event(e) for e in read_log(path)}
    sc0 = scan_log(path)
    assert sc0.chunks >= 12 and not sc0.damage and verify_chain(sc0).ok
    block = max(64, len(data) // 150)
    flipped = tmp_path / "f.mcap"
    kinds: set[str] = set()
    for start in range(0, len(data), block):
        j = min(start + block // 2, len(data) - 1)
        f = bytearray(data)
        f[j] ^= 1 << (start // block % 8)
        flipped.write_bytes(bytes(f))
        rep = ReadReport(flipped)
        got = {e.seq: encode_event(e) for e in read_log(flipped, rep)}
        sc = scan_log(flipped)
        assert [s for s in got if got[s] != orig.get(s)] == [], f"flip at byte {j} changed an event"
        allowed: set[int] = set()
        for d in sc.corrupt:
            assert d.seq_lo is not None
            allowed |= set(range(d.seq_lo, (d.seq_hi if d.seq_hi is not None else max(orig)) + 1))
        lost = set(orig) - set(got)
        assert lost <= allowed, f"flip at byte {j}: seq {sorted(lost - allowed)} lost but not reported"
        assert sc.damage or verify_chain(sc).status == "broken", f"flip at byte {j} went unnoticed"
        assert not sc.cut_short, f"flip at byte {j} was taken for a cut"
        if sc.corrupt:
            assert rep.corrupt and "seq" in rep.note and "the chunks after it were read" in rep.note
        kinds |= {d.kind for d in sc.damage}
    assert {"corrupt", "summary"} <= kinds


def test_a_corrupt_chunk_is_named_with_its_seq_range_and_replay_stops_there(tmp_path):
    path = write_log(tmp_path / "s.mcap")
    sc = scan_log(path)
    third = sorted({msg.at for msg in sc.messages})[2]  # the third chunk
    f = bytearray(path.read_bytes())
    f[third + 120] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(f))
    rep = ReadReport(bad)
    ev = read_log(bad, rep)
    held = sorted(msg.sequence for msg in sc.messages if msg.at == third and msg.topic != "/audit/chain")
    lo, hi = held[0], held[-1]
    (d,) = scan_log(bad).corrupt
    assert d.chunk == 3 and d.offset == third and (d.seq_lo, d.seq_hi) == (lo, hi), (d, held)
    assert f"chunk 3 at byte {third}" in rep.note and f"seq {lo}-{hi} lost" in rep.note
    assert [e.seq for e in ev] == [*range(1, lo), *range(hi + 1, 121)]  # the chunks after it are read
    assert rep.cut_at == lo and rep.chain_status == "broken"


def test_a_cut_log_yields_the_messages_of_its_torn_last_chunk(tmp_path):
    """One 64 KiB chunk for the whole log (never flushed): a cut anywhere in it still gives every message
    whose 4 KiB zstd blocks are complete, each equal to the original."""
    path = write_log(tmp_path / "s.mcap", n=200, chunk_size=1 << 20, flush_every=0)
    data = path.read_bytes()
    orig = {e.seq: encode_event(e) for e in read_log(path)}
    first_chunk = min(msg.at for msg in scan_log(path).messages)
    cut = tmp_path / "cut.mcap"
    got_before = 0
    for frac in (0.3, 0.6, 0.9):
        cut.write_bytes(data[: int(len(data) * frac)])
        rep = ReadReport(cut)
        ev = read_log(cut, rep)
        assert rep.recovered and "cut short" in rep.note and rep.torn_messages == len(ev) > got_before
        assert all(encode_event(e) == orig[e.seq] for e in ev) and [e.seq for e in ev] == list(range(1, len(ev) + 1))
        assert f"({rep.torn_messages} of them from the torn last chunk)" in rep.note
        got_before = len(ev)
    assert first_chunk < len(data) * 0.3  # the cuts were inside the one chunk


def test_recover_writes_a_valid_indexed_mcap_with_everything_that_was_read(tmp_path):
    path = write_log(tmp_path / "s.mcap", n=200, chunk_size=1 << 20, flush_every=40)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    events = read_log(cut)
    out = tmp_path / "rec.mcap"
    sc = recover(cut, out)
    assert sc.cut_short and sc.torn_messages > 0
    with open(out, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        assert summary is not None and summary.chunk_indexes
        n = sum(1 for _ in r.iter_messages())
    assert n == len(sc.messages) and summary.statistics.message_count == n
    rep = ReadReport(out)
    assert [encode_event(e) for e in read_log(out, rep)] == [encode_event(e) for e in events]
    assert not rep.recovered and not rep.damage and rep.metadata == META
    assert rep.chain_status == "cut"  # the links as they were: intact up to the cut, no final link


def _rewrite(src: Path, dst: Path, edit: bool) -> None:
    """Rewrite a log with the mcap package's own writer (fresh, valid chunks and CRCs), changing one byte of
    the message with seq 58 when ``edit``."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g, compression=CompressionType.ZSTD)
        w.start(profile="auscultate")
        for md in r.iter_metadata():
            w.add_metadata(md.name, dict(md.metadata))
        ids: dict[int, int] = {}
        sids: dict[int, int] = {}
        for schema, ch, msg in r.iter_messages(log_time_order=False):
            if ch.id not in ids:
                if schema.id not in sids:
                    sids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sids[schema.id])
            data = msg.data
            if edit and msg.sequence == 58 and ch.topic.startswith("/decision/"):
                data = data.replace(b"note 58", b"note 59")
            w.add_message(ids[ch.id], msg.log_time, data, msg.publish_time, msg.sequence)
        w.finish()


def test_an_edited_byte_is_found_by_the_chain(tmp_path):
    path = write_log(tmp_path / "s.mcap")
    same, edited = tmp_path / "same.mcap", tmp_path / "edited.mcap"
    _rewrite(path, same, edit=False)
    _rewrite(path, edited, edit=True)
    assert len(edited.read_bytes()) > 1000 and edited.read_bytes() != same.read_bytes()
    for p in (same, edited):
        assert not scan_log(p).damage  # valid MCAP, every CRC right: only the chain can tell
    assert verify_chain(scan_log(same)).ok
    links = [json.loads(x.data) for x in scan_log(path).messages if x.topic == "/audit/chain"]
    k = next(li["link"] for li in links if li["last_sequence"] >= 58)
    ch = verify_chain(scan_log(edited))
    assert ch.status == "broken" and ch.broken_link == k and "differs from what was hashed" in ch.message, ch.message
    r = cli("info", "--verify", str(edited))
    assert r.returncode == 1 and "NOT intact" in r.stdout and f"chain breaks at link {k} " in r.stdout, r.stdout + r.stderr
    r = cli("info", "--verify", str(same))
    assert r.returncode == 0 and r.stdout.startswith("intact:"), r.stdout + r.stderr


def test_logs_written_before_the_chain_still_read_and_say_so():
    rep = ReadReport(LEGACY)
    ev = read_log(LEGACY, rep)
    assert len(ev) > 30 and not rep.damage and not rep.note
    assert rep.chain_status == "none" and rep.chain == "no chain: written before tamper evidence"
    r = cli("info", "--verify", str(LEGACY))
    assert r.returncode == 1 and "no chain: written before tamper evidence" in r.stdout
    r = cli("info", "--verify", str(FIXTURE))  # the fixtures are written with the chain
    assert r.returncode == 0 and r.stdout.startswith("intact:"), r.stdout + r.stderr


def test_the_audit_chain_is_no_event(tmp_path):
    path = write_log(tmp_path / "s.mcap", n=30)
    rep = ReadReport(path)
    ev = read_log(path, rep)
    links = [x for x in scan_log(path).messages if x.topic == "/audit/chain"]
    assert len(ev) == 30 and rep.chain_links == len(links) > 0 and rep.skipped == 0
    import jsonschema

    from auscultate.logs.mcap_writer import CHAIN_SCHEMA

    v = jsonschema.Draft202012Validator(json.loads(CHAIN_SCHEMA))
    for x in links:  # the links validate against their strict schema, and it rejects an extra field
        v.validate(json.loads(x.data))
    assert not v.is_valid({**json.loads(links[0].data), "extra": 1})
    assert json.loads(links[-1].data)["final"] and not any(json.loads(x.data)["final"] for x in links[:-1])


@pytest.mark.parametrize("content", [b"", "h100", b"this is not an MCAP file\n" * 8])
def test_info_refuses_empty_short_and_non_mcap_files(tmp_path, content):
    p = tmp_path / "x.mcap"
    p.write_bytes(FIXTURE.read_bytes()[:100] if content == "h100" else content)
    with pytest.raises(LogError):
        read_log(p)
    r = cli("info", str(p))
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:") and r.stdout == "", r.stderr


def test_flush_fsyncs_unless_told_not_to(tmp_path):
    for fsync, expect in ((True, True), (False, False)):
        log = SessionLog(tmp_path / f"{fsync}.mcap", META, background=False, fsync=fsync)
        log.write(Event("s", 1, 0, m.Note(level="info", text="x")))
        log._flush_now()
        log.finish()
        assert (log._w.fsyncs > 0) is expect


def test_an_independent_reader_accepts_the_log_and_its_recovered_copy(tmp_path):
    """Rerun's MCAP reader (Rust, part of rerun-sdk) checks the writer's own layout: zstd frames in blocks,
    channels repeated per chunk, the data section CRC."""
    exe = Path(sys.executable).parent / "rerun"
    assert exe.exists(), "the rerun CLI (part of rerun-sdk, a core dependency) is missing"
    path = write_log(tmp_path / "s.mcap", n=200, chunk_size=1 << 20, flush_every=40)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    rec = tmp_path / "rec.mcap"
    recover(cut, rec)
    home = tmp_path / "home"
    home.mkdir()
    env = {"HOME": str(home), "XDG_CONFIG_HOME": str(home / ".config"), "XDG_DATA_HOME": str(home / ".local" / "share"),
           "PATH": "/usr/bin:/bin"}
    subprocess.run([str(exe), "analytics", "disable"], env=env, check=True, capture_output=True, timeout=60)
    for p in (path, rec):
        chk = subprocess.run([str(exe), "mcap", "check", str(p)], env=env, capture_output=True, text=True, timeout=60)
        assert chk.returncode == 0, chk.stdout + chk.stderr
        rows = [ln.split() for ln in chk.stdout.splitlines() if ln.strip().endswith("—")]
        assert {r[-2] for r in rows} == {"/decision/exam.note", "/input/stethoscope.audio", "/audit/chain"}, chk.stdout
        assert all(r[0] == "ok" for r in rows), chk.stdout


def test_recover_mistakes_are_one_line_errors(tmp_path):
    good = write_log(tmp_path / "s.mcap", n=10)
    garbage = tmp_path / "g.mcap"
    garbage.write_bytes(b"no mcap here\n" * 10)
    for args, words in (
        ([str(tmp_path / "missing.mcap"), str(tmp_path / "o.mcap")], "does not exist"),
        ([str(garbage), str(tmp_path / "o.mcap")], "not an MCAP file"),
        ([str(good), str(good)], "is the input log"),
        ([str(good), str(tmp_path)], "is a folder"),
    ):
        r = cli("recover", *args)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:") and words in lines[0], r.stderr
    assert not (tmp_path / "o.mcap").exists()
    r = cli("recover", str(good), str(tmp_path / "o.mcap"))
    assert r.returncode == 0 and "the input was intact" in r.stderr
    assert [encode_event(e) for e in read_log(tmp_path / "o.mcap")] == [encode_event(e) for e in read_log(good)]

"""The session log opens with the mcap package's own reader; recovery; user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from auscultate.logs import messages as m
from auscultate.logs.codec import Event
from auscultate.logs.mcap_log import LogError, ReadReport, SessionLog, read_log


def write_some(path, n=50):
    meta = {"protocol": {"config": "{}"}, "versions": {"numpy": np.__version__}}
    with SessionLog(path, meta) as log:
        for i in range(1, n + 1):
            p = m.Audio(samples=np.full(4000, i, np.float32), sample_rate=4000, device_id="st") if i % 2 else m.Note(level="info", text=f"n{i}")
            log.write(Event("s", i, i * 1_000_000, p))


def test_standard_mcap_reader_lists_schemas_channels_and_messages(tmp_path):
    path = tmp_path / "session.mcap"
    write_some(path)
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        assert summary is not None
        topics = {c.topic for c in summary.channels.values()}
        assert topics == {"/input/stethoscope.audio", "/decision/exam.note", "/audit/chain"}
        for s in summary.schemas.values():
            assert s.encoding == "jsonschema" and json.loads(s.data)["type"] == "object"
        msgs = [x for x in r.iter_messages() if x[1].topic != "/audit/chain"]
        assert len(msgs) == 50
        assert [mm.sequence for _, _, mm in msgs] == list(range(1, 51))
        assert all(mm.log_time == mm.publish_time == mm.sequence * 1_000_000 for _, _, mm in msgs)
        assert {md.name for md in r.iter_metadata()} == {"protocol", "versions"}
        links = summary.statistics.channel_message_counts[next(c.id for c in summary.channels.values() if c.topic == "/audit/chain")]
        assert summary.statistics.message_count == 50 + links and links >= 1
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    with open(path, "rb") as f:  # the streaming reader checks every chunk CRC and the data section CRC
        recs = list(StreamReader(f, validate_crcs=True).records)
        assert sum(isinstance(x, McapMessage) for x in recs) == 50 + links


def test_read_log_returns_typed_events_in_seq_order(tmp_path):
    path = tmp_path / "session.mcap"
    write_some(path)
    ev = read_log(path)
    assert [e.seq for e in ev] == list(range(1, 51))
    assert isinstance(ev[0].payload, m.Audio) and ev[0].payload.samples[0] == 1.0


def test_truncated_log_is_recovered_with_a_note(tmp_path):
    path = tmp_path / "session.mcap"
    write_some(path, 200)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    rep = ReadReport(cut)
    ev = read_log(cut, rep)
    assert rep.recovered and 0 < len(ev) < 200
    assert f"recovered {len(ev)} events" in rep.note
    assert [e.seq for e in ev] == list(range(1, len(ev) + 1))


@pytest.mark.parametrize("content,match", [(b"", "not an MCAP"), (b"hello world, not a log", "not an MCAP")])
def test_non_mcap_files_give_a_clear_error(tmp_path, content, match):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(LogError, match=match):
        read_log(p)
    with pytest.raises(LogError, match="does not exist"):
        read_log(tmp_path / "missing.mcap")

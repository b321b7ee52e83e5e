"""The session log read by an independent implementation: the TypeScript MCAP reader (``@mcap/core``,
the reader Foxglove uses), with every CRC checked, as a stream and through the index.

The log is written by the project's own MCAP writer (``logs/mcap_writer.py``), so this is the check that
the files it writes are MCAP to others too, not only to our reader. ``scripts/setup.sh --test`` installs
the reader into ``tests/mcap_ts/node_modules`` when Node.js is there; without it these tests skip.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from auscultate.logs import mcap_log
from auscultate.logs.codec import Event
from auscultate.logs.foxglove import foxglove_views
from auscultate.statemachine.config import BOConfig, ExamConfig, RecordingConfig
from tests.fakes import run_fake_exam

HERE = Path(__file__).resolve().parent / "mcap_ts"
NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(
    NODE is None or not (HERE / "node_modules" / "@mcap" / "core").is_dir(),
    reason="the TypeScript MCAP reader is not installed (needs Node.js; scripts/setup.sh --test installs it)",
)


def ts_read(path: Path) -> dict[str, object]:
    r = subprocess.run([str(NODE), str(HERE / "read.mjs"), str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out: dict[str, object] = json.loads(r.stdout)
    return out


def python_topics(path: Path) -> Counter[str]:
    with open(path, "rb") as f:
        return Counter(ch.topic for _, ch, _ in make_reader(f).iter_messages())


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Event]]:
    cfg = ExamConfig(phases=("front:heart",), bo=BOConfig(n_max=2), recording=RecordingConfig(seconds=3.0, sample_rate=2000))
    events = run_fake_exam(cfg, seed=4, session_id="ts-reader")
    path = tmp_path_factory.mktemp("ts") / "session.mcap"
    with mcap_log.SessionLog(path, extra_views=foxglove_views) as w:
        for ev in events:
            w.write(ev)
    return path, events


def test_the_typescript_reader_reads_every_message_of_a_log_we_write(written: tuple[Path, list[Event]]) -> None:
    path, events = written
    got = ts_read(path)
    assert got["done"] is True
    stream, indexed = Counter(got["streamTopics"]), Counter(got["indexedTopics"])  # type: ignore[arg-type]
    assert stream == indexed == python_topics(path)
    domain = sum(n for t, n in stream.items() if t.startswith(("/input/", "/decision/", "/request/")))
    assert domain == len(events)
    assert "/audit/chain" in stream and any(t.startswith("/foxglove/") for t in stream)
    assert int(got["chunks"]) > 1  # type: ignore[call-overload]


def test_the_typescript_reader_finds_a_flipped_bit(written: tuple[Path, list[Event]], tmp_path: Path) -> None:
    """Its CRC check is real: one bit flipped in a chunk's stored CRC (its data decompresses as before, so only
    the CRC can tell) makes it refuse the file."""
    path, _ = written
    with open(path, "rb") as f:
        chunk = make_reader(f).get_summary().chunk_indexes[1]  # type: ignore[union-attr]
    data = bytearray(path.read_bytes())
    # a chunk record: opcode (1), length (8), start and end time (8 + 8), uncompressed size (8), then the CRC
    data[chunk.chunk_start_offset + 33] ^= 0x10
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    r = subprocess.run([str(NODE), str(HERE / "read.mjs"), str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "crc" in r.stderr.lower(), r.stderr


def test_the_fixtures_and_the_legacy_log_read_in_typescript() -> None:
    fixtures = Path(__file__).resolve().parent / "fixtures"
    for path in sorted(fixtures.glob("*/session.mcap")):
        got = ts_read(path)
        assert got["done"] is True, path
        assert Counter(got["streamTopics"]) == Counter(got["indexedTopics"]) == python_topics(path), path  # type: ignore[arg-type]

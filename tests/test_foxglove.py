"""Foxglove well-known schemas beside the event channels, and Rerun's own MCAP loader reading them."""

from __future__ import annotations

import base64
import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from mcap.writer import CompressionType, Writer

from auscultate.logs.codec import Event, encode_event, event_schema
from auscultate.logs.foxglove import (
    FRAME_ID,
    LOG_LEVELS,
    NUMERIC_TYPES,
    SCHEMA_NAMES,
    foxglove_views,
    pcm_s16,
    schema,
)
from auscultate.logs.messages import (
    ApproachPlanned,
    Audio,
    ExamAborted,
    LocationSelected,
    Note,
    PointCloud,
    PressResult,
    Registration,
    Transition,
)
from auscultate.statemachine.config import BOConfig, ExamConfig
from tests.fakes import run_fake_exam
from tests.rerun_cli import rerun_cli

REPO = Path(__file__).resolve().parents[1]
SID = "fox-session"


@pytest.fixture(scope="module")
def events() -> list[Event]:
    """A real exam on the scripted fakes: two phases, at most 2 presses per region."""
    return run_fake_exam(ExamConfig(phases=("front:heart", "back:lung"), bo=BOConfig(n_max=2)), seed=3, session_id="fox-session")


def _one(ev: Event) -> tuple[str, str, bytes, dict[str, Any]]:
    views = foxglove_views(ev)
    assert len(views) == 1, views
    topic, name, sch, body = views[0]
    return topic, name, sch, json.loads(body)


def _validate(name: str, body: dict[str, Any]) -> None:
    import jsonschema  # a test extra: missing it is an install error, not a skip
    jsonschema.Draft202012Validator(json.loads(schema(name))).validate(body)


def test_schemas_are_valid_json_schema_with_the_published_fields() -> None:
    import jsonschema  # a test extra: missing it is an install error, not a skip
    fields = {
        "foxglove.PointCloud": {"timestamp", "frame_id", "pose", "point_stride", "fields", "data"},
        "foxglove.RawAudio": {"timestamp", "data", "format", "sample_rate", "number_of_channels"},
        "foxglove.Log": {"timestamp", "level", "message", "name", "file", "line"},
        "foxglove.PoseInFrame": {"timestamp", "frame_id", "pose"},
    }
    assert set(SCHEMA_NAMES) == set(fields)
    for name, want in fields.items():
        s = json.loads(schema(name))
        jsonschema.Draft202012Validator.check_schema(s)
        assert s["title"] == name
        assert set(s["properties"]) == want == set(s["required"])
        assert schema(name) is schema(name)  # registered once per file, same bytes every time
    with pytest.raises(ValueError, match="unknown Foxglove schema"):
        schema("foxglove.Nope")


def test_point_cloud_packs_xyz_and_normals() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    nrm = rng.normal(size=(50, 3)).astype(np.float32)
    ev = Event(
        SID,
        5,
        2_500_000_001,
        PointCloud(side="back", points=pts, normals=nrm, camera_pose=(0, 0, 0, 0, 0, 0, 1), device_id="cam"),
    )
    topic, name, _, body = _one(ev)
    assert (topic, name) == ("/foxglove/scan/back", "foxglove.PointCloud")
    _validate(name, body)
    assert body["timestamp"] == {"sec": 2, "nsec": 500_000_001} and body["frame_id"] == FRAME_ID
    assert body["point_stride"] == 24
    assert [(f["name"], f["offset"], f["type"]) for f in body["fields"]] == [
        (n, 4 * i, NUMERIC_TYPES["float32"])
        for i, n in enumerate(["x", "y", "z", "normal_x", "normal_y", "normal_z"])
    ]
    data = np.frombuffer(base64.b64decode(body["data"]), dtype="<f4").reshape(-1, 6)
    np.testing.assert_array_equal(data[:, :3], pts)
    np.testing.assert_array_equal(data[:, 3:], nrm)

    ev2 = Event(
        SID,
        6,
        0,
        PointCloud(
            side="front",
            points=pts,
            normals=np.zeros((0, 3), np.float32),
            camera_pose=(0, 0, 0, 0, 0, 0, 1),
            device_id="cam",
        ),
    )
    _, _, _, body2 = _one(ev2)
    assert body2["point_stride"] == 12 and len(base64.b64decode(body2["data"])) == 12 * 50


def test_landmarks_are_a_point_cloud() -> None:
    lms = {"b": (0.0, 1.0, 2.0), "a": (3.0, 4.0, 5.0)}
    reg = Registration(
        side="front",
        landmarks=lms,
        body_frame=np.eye(4),
        fitness=0.9,
        residual_m=0.003,
        verdict="good",
        reasons=(),
        reference="ref",
    )
    topic, name, _, body = _one(Event(SID, 9, 10, reg))
    assert (topic, name) == ("/foxglove/landmarks/front", "foxglove.PointCloud")
    _validate(name, body)
    data = np.frombuffer(base64.b64decode(body["data"]), dtype="<f4").reshape(-1, 3)
    np.testing.assert_allclose(data, [lms["a"], lms["b"]])  # sorted by name


def test_raw_audio_is_pcm_s16_starting_when_the_recording_started() -> None:
    sr = 4000
    x = (0.8 * np.sin(np.linspace(0, 40 * np.pi, 2 * sr))).astype(np.float32)
    x[0] = 1.5  # clipped
    ev = Event(SID, 11, 12_000_000_000, Audio(samples=x, sample_rate=sr, device_id="steth", structure="lung"))
    topic, name, _, body = _one(ev)
    assert (topic, name) == ("/foxglove/audio", "foxglove.RawAudio")
    _validate(name, body)
    assert body["format"] == "pcm-s16" and body["sample_rate"] == sr and body["number_of_channels"] == 1
    assert body["timestamp"] == {"sec": 10, "nsec": 0}  # 12 s minus the 2 s of audio
    pcm = np.frombuffer(base64.b64decode(body["data"]), dtype="<i2")
    assert pcm[0] == 32767 and len(pcm) == len(x)
    np.testing.assert_allclose(pcm[1:] / 32767.0, x[1:], atol=1 / 32767)
    assert pcm_s16(np.array([-2.0, np.nan])) == np.array([-32767, 0], "<i2").tobytes()


def test_log_lines_carry_level_text_and_event_reference() -> None:
    cases = [
        (Note(level="warning", text="patient moved"), "warning", "patient moved"),
        (
            Transition(trigger="press", source="Approach", dest="Press", phase="front:heart"),
            "info",
            "Approach --press--> Press",
        ),
        (
            ExamAborted(reason="operator abort", state="Press", stethoscope_off=True, homed=True),
            "fatal",
            "operator abort",
        ),
    ]
    for i, (msg, level, text) in enumerate(cases):
        topic, name, _, body = _one(Event(SID, 40 + i, 7, msg))
        assert (topic, name) == ("/foxglove/log", "foxglove.Log")
        _validate(name, body)
        assert body["level"] == LOG_LEVELS[level] and text in body["message"]
        assert body["file"] == msg.TYPE and body["line"] == 40 + i and body["name"] == "auscultate"


def test_approach_gives_two_poses_and_decisions_without_a_schema_give_none() -> None:
    ap = ApproachPlanned(
        region="mitral",
        attempt=1,
        approach_pose=(1, 2, 3, 0, 0, 0, 1),
        contact_pose=(1, 2, 2.9, 0, 0.7071068, 0, 0.7071068),
        reachable=True,
    )
    views = foxglove_views(Event(SID, 3, 5, ap))
    assert [v[0] for v in views] == ["/foxglove/approach_pose", "/foxglove/contact_pose"]
    for _, name, _, raw in views:
        _validate(name, json.loads(raw))
    contact = json.loads(views[1][3])["pose"]
    assert contact["position"] == {"x": 1.0, "y": 2.0, "z": 2.9}
    assert contact["orientation"]["w"] == pytest.approx(0.7071068)
    sel = LocationSelected(
        structure="heart",
        side="front",
        region="mitral",
        attempt=1,
        index=0,
        point=(0, 0, 0),
        normal=(0, 0, 1),
        acquisition="ei",
        value=0.1,
        theta=(0, 0, 1),
    )
    assert foxglove_views(Event(SID, 4, 5, sel)) == []


def _write_mcap(path: Path, events: list[Event]) -> Counter[str]:
    """Event channels plus Foxglove views, written with the ``mcap`` package directly."""
    counts: Counter[str] = Counter()
    schemas: dict[str, int] = {}
    channels: dict[str, int] = {}
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=32 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="auscultate", library="test")

        def channel(topic: str, sname: str, sdata: bytes) -> int:
            if topic not in channels:
                if sname not in schemas:
                    schemas[sname] = w.register_schema(name=sname, encoding="jsonschema", data=sdata)
                channels[topic] = w.register_channel(
                    topic=topic, message_encoding="json", schema_id=schemas[sname]
                )
            return channels[topic]

        for ev in events:
            m = ev.payload
            cid = channel(f"/{m.KIND}/{m.TYPE}", f"auscultate.{m.TYPE}/{m.VERSION}", event_schema(type(m)))
            w.add_message(cid, log_time=ev.t_ns, publish_time=ev.t_ns, sequence=ev.seq, data=encode_event(ev))
            counts[f"/{m.KIND}/{m.TYPE}"] += 1
            for topic, sname, sdata, body in foxglove_views(ev):
                w.add_message(
                    channel(topic, sname, sdata),
                    log_time=ev.t_ns,
                    publish_time=ev.t_ns,
                    sequence=ev.seq,
                    data=body,
                )
                counts[topic] += 1
        w.finish()
    return counts


def test_rerun_mcap_loader_reads_the_log_with_foxglove_channels(events: list[Event], tmp_path: Path) -> None:
    path = tmp_path / "session.mcap"
    counts = _write_mcap(path, events)
    fox = {t: n for t, n in counts.items() if t.startswith("/foxglove/")}
    assert set(fox) == {
        "/foxglove/scan/front",
        "/foxglove/scan/back",
        "/foxglove/landmarks/front",
        "/foxglove/landmarks/back",
        "/foxglove/audio",
        "/foxglove/log",
        "/foxglove/approach_pose",
        "/foxglove/contact_pose",
        "/foxglove/tool_pose",
    }
    assert fox["/foxglove/audio"] == sum(isinstance(e.payload, Audio) for e in events)

    reader = rr.chunk.McapReader(path, recover=True)
    info = reader.info()
    assert info.summary_source == "embedded" and info.message_count == sum(counts.values())
    by_topic = {c.topic: c for c in info.channels}
    for topic, n in counts.items():
        ch = by_topic[topic]
        assert ch.message_count == n and ch.message_encoding == "json"
        assert ch.schema is not None and ch.schema.encoding == "jsonschema"
    assert by_topic["/foxglove/audio"].schema.name == "foxglove.RawAudio"  # type: ignore[union-attr]
    assert by_topic["/foxglove/log"].schema.name == "foxglove.Log"  # type: ignore[union-attr]

    # Rerun turns every channel into an entity; JSON messages come through its raw decoder, intact.
    rows: Counter[str] = Counter()
    audio_bodies: list[bytes] = []
    for c in rr.chunk.McapReader(path, recover=True, decoders=["raw"]).stream().to_chunks():
        p = str(c.entity_path)
        rows[p] += c.num_rows
        if p == "/foxglove/audio":
            col = c.to_record_batch().column("McapMessage:data").to_pylist()
            audio_bodies.extend(bytes(v[0] if isinstance(v, list) else v) for v in col)
    for topic, n in counts.items():
        assert rows[topic] == n, topic
    first_audio = next(e for e in events if isinstance(e.payload, Audio))
    assert json.loads(audio_bodies[0])["data"] == json.loads(foxglove_views(first_audio)[0][3])["data"]


def test_rerun_mcap_loader_recovers_a_log_cut_short(events: list[Event], tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    _write_mcap(full, events)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    reader = rr.chunk.McapReader(cut, recover=True, decoders=["raw"])
    assert reader.info().summary_source == "reconstructed"
    rows = sum(c.num_rows for c in reader.stream().to_chunks())
    assert 0 < rows < sum(1 for _ in events) * 2


def test_session_log_writer_adds_the_views_and_its_reader_skips_them(
    events: list[Event], tmp_path: Path
) -> None:
    from auscultate.logs import mcap_log

    path = tmp_path / "s.mcap"
    with mcap_log.SessionLog(path, extra_views=foxglove_views) as w:
        for ev in events:
            w.write(ev)
    rep = mcap_log.ReadReport(path)
    back = mcap_log.read_log(path, rep)
    assert len(back) == len(events)
    assert rep.skipped == sum(len(foxglove_views(e)) for e in events)
    presses = [e for e in events if isinstance(e.payload, PressResult)]
    assert presses and all(len(foxglove_views(e)) == 1 for e in presses)


def test_rerun_cli_checks_and_converts_the_log(events: list[Event], tmp_path: Path) -> None:
    rerun = rerun_cli(tmp_path)
    path = tmp_path / "session.mcap"
    counts = _write_mcap(path, events)
    chk = rerun("mcap", "check", str(path))
    assert chk.returncode == 0, chk.stdout + chk.stderr
    lines = {ln.split()[-2]: ln.split()[0] for ln in chk.stdout.splitlines() if ln.strip().endswith("—")}
    for topic in counts:
        assert lines.get(topic) == "ok", (topic, chk.stdout)
    rrd = tmp_path / "converted.rrd"
    conv = rerun("mcap", "convert", str(path), "-o", str(rrd))
    assert conv.returncode == 0, conv.stderr
    rows: Counter[str] = Counter()
    for c in rr.chunk.RrdReader(rrd).stream().to_chunks():
        if not c.is_static:
            rows[str(c.entity_path)] += c.num_rows
    assert rows["/foxglove/audio"] == counts["/foxglove/audio"]
    assert rows["/foxglove/scan/front"] == counts["/foxglove/scan/front"] == 1


def test_every_view_of_a_real_exam_matches_its_schema() -> None:
    import jsonschema  # a test extra: missing it is an install error, not a skip
    events = run_fake_exam(ExamConfig(), seed=3, session_id="fake-exam")
    validators = {n: jsonschema.Draft202012Validator(json.loads(schema(n))) for n in SCHEMA_NAMES}
    topics: Counter[str] = Counter()
    for ev in events:
        for topic, name, sch, body in foxglove_views(ev):
            assert sch is schema(name)
            validators[name].validate(json.loads(body))
            topics[topic] += 1
    n = Counter(e.type for e in events)
    assert topics["/foxglove/audio"] == n["stethoscope.audio"] > 0
    assert topics["/foxglove/log"] >= n["exam.transition"]
    assert topics["/foxglove/approach_pose"] == topics["/foxglove/contact_pose"] == n["exam.approach_planned"]

"""Foxglove well-known schemas (Protobuf) beside the event channels, and Rerun's own MCAP loader reading them."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.descriptor_pool import DescriptorPool
from google.protobuf.message_factory import GetMessageClass
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from auscultate.logs import mcap_log
from auscultate.logs.codec import Event
from auscultate.logs.foxglove import (
    FRAME_ID,
    LOG_LEVELS,
    MESSAGE_TYPES,
    NUMERIC_TYPES,
    SCHEMA_NAMES,
    View,
    decode_view,
    foxglove_views,
    pcm_s16,
    read_views,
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
from auscultate.statemachine.config import BOConfig, ExamConfig, RecordingConfig
from tests.fakes import run_fake_exam
from tests.rerun_cli import rerun_cli

REPO = Path(__file__).resolve().parents[1]
FIXTURES = REPO / "tests" / "fixtures"
SID = "fox-session"
FOX_TOPICS = {
    "/foxglove/scan/front",
    "/foxglove/scan/back",
    "/foxglove/landmarks/front",
    "/foxglove/landmarks/back",
    "/foxglove/audio",
    "/foxglove/log",
    "/foxglove/approach_pose",
    "/foxglove/contact_pose",
    "/foxglove/tool_pose",
    "/foxglove/tf",
}


@pytest.fixture(scope="module")
def events() -> list[Event]:
    """A real exam on the scripted fakes: two phases, at most 2 presses per region, 3 s recordings."""
    cfg = ExamConfig(phases=("front:heart", "back:lung"), bo=BOConfig(n_max=2),
                     recording=RecordingConfig(seconds=3.0, sample_rate=2000))
    return run_fake_exam(cfg, seed=3, session_id=SID)


@pytest.fixture(scope="module")
def log_path(events: list[Event], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The exam written by the project's session-log writer with the Foxglove views on."""
    path = tmp_path_factory.mktemp("fox") / "session.mcap"
    with mcap_log.SessionLog(path, extra_views=foxglove_views) as w:
        for ev in events:
            w.write(ev)
    return path


def _foreign_class(name: str) -> type:
    """The message class a foreign reader builds from the schema bytes alone (a fresh descriptor pool)."""
    fds = FileDescriptorSet.FromString(schema(name))
    pool = DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return GetMessageClass(pool.FindMessageTypeByName(name))


def _parse(v: View):  # type: ignore[no-untyped-def]
    """Parse a view with the class built from its own schema; it must re-serialize to the same bytes."""
    assert v.schema is schema(v.schema_name) and (v.schema_encoding, v.message_encoding) == ("protobuf", "protobuf")
    msg = _foreign_class(v.schema_name)()
    msg.ParseFromString(v.data)
    assert msg.SerializeToString(deterministic=True) == v.data
    return msg


def _one(ev: Event) -> tuple[View, object]:
    views = foxglove_views(ev)
    assert len(views) == 1, views
    return views[0], _parse(views[0])


def test_schemas_are_the_official_foxglove_protobuf_descriptors() -> None:
    fields = {
        "foxglove.PointCloud": {"timestamp", "frame_id", "pose", "point_stride", "fields", "data"},
        "foxglove.RawAudio": {"timestamp", "data", "format", "sample_rate", "number_of_channels"},
        "foxglove.Log": {"timestamp", "level", "message", "name", "file", "line"},
        "foxglove.PoseInFrame": {"timestamp", "frame_id", "pose"},
        "foxglove.FrameTransform": {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"},
    }
    assert set(SCHEMA_NAMES) == set(fields) == set(MESSAGE_TYPES)
    for name, want in fields.items():
        cls = _foreign_class(name)
        assert {f.name for f in cls.DESCRIPTOR.fields} == want
        assert cls.DESCRIPTOR.full_name == name == MESSAGE_TYPES[name].DESCRIPTOR.full_name
        assert schema(name) is schema(name)  # registered once per file, same bytes every time
        files = [fd.name for fd in FileDescriptorSet.FromString(schema(name)).file]
        assert files[-1] == f"foxglove/{name.split('.')[1]}.proto" and "google/protobuf/timestamp.proto" in files
    assert {v.name: v.number for v in _foreign_class("foxglove.Log").DESCRIPTOR.enum_types_by_name["Level"].values} == {
        k.upper(): n for k, n in LOG_LEVELS.items()
    }
    pef = _foreign_class("foxglove.PointCloud").DESCRIPTOR.fields_by_name["fields"].message_type
    assert {v.name: v.number for v in pef.enum_types_by_name["NumericType"].values} == {
        k.upper(): n for k, n in NUMERIC_TYPES.items()
    }
    with pytest.raises(ValueError, match="unknown Foxglove schema"):
        schema("foxglove.Nope")


def test_point_cloud_packs_xyz_and_normals_and_gives_the_camera_frame() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3)).astype(np.float32)
    nrm = rng.normal(size=(50, 3)).astype(np.float32)
    cam = (0.1, 0.2, 1.5, 0.0, 0.0, 0.7071068, 0.7071068)
    ev = Event(SID, 5, 2_500_000_001, PointCloud(side="back", points=pts, normals=nrm, camera_pose=cam, device_id="cam"))
    views = foxglove_views(ev)
    assert [v.topic for v in views] == ["/foxglove/scan/back", "/foxglove/tf"]
    pc, tf = (_parse(v) for v in views)
    assert (pc.timestamp.seconds, pc.timestamp.nanos) == (2, 500_000_001) and pc.frame_id == FRAME_ID
    assert views[0].log_time == views[0].publish_time == 2_500_000_001
    assert pc.point_stride == 24
    assert [(f.name, f.offset, f.type) for f in pc.fields] == [
        (n, 4 * i, NUMERIC_TYPES["float32"]) for i, n in enumerate(["x", "y", "z", "normal_x", "normal_y", "normal_z"])
    ]
    data = np.frombuffer(pc.data, dtype="<f4").reshape(-1, 6)
    np.testing.assert_array_equal(data[:, :3], pts)
    np.testing.assert_array_equal(data[:, 3:], nrm)
    assert (tf.parent_frame_id, tf.child_frame_id) == (FRAME_ID, "camera_back")
    assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx(cam[:3])
    assert [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w] == pytest.approx(cam[3:])

    ev2 = Event(SID, 6, 0, PointCloud(side="front", points=pts, normals=np.zeros((0, 3), np.float32),
                                      camera_pose=cam, device_id="cam"))
    pc2 = _parse(foxglove_views(ev2)[0])
    assert pc2.point_stride == 12 and len(pc2.data) == 12 * 50


def test_landmarks_are_a_point_cloud_and_the_body_frame_a_transform() -> None:
    lms = {"b": (0.0, 1.0, 2.0), "a": (3.0, 4.0, 5.0)}
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    T[:3, 3] = [0.7, 0.0, -0.1]
    reg = Registration(side="front", landmarks=lms, body_frame=T, fitness=0.9, residual_m=0.003,
                       verdict="good", reasons=(), reference="ref")
    views = foxglove_views(Event(SID, 9, 10, reg))
    assert [v.topic for v in views] == ["/foxglove/landmarks/front", "/foxglove/tf"]
    pc, tf = (_parse(v) for v in views)
    np.testing.assert_allclose(np.frombuffer(pc.data, dtype="<f4").reshape(-1, 3), [lms["a"], lms["b"]])  # by name
    assert tf.child_frame_id == "body_front"
    assert [tf.translation.x, tf.translation.y, tf.translation.z] == pytest.approx([0.7, 0.0, -0.1])
    s = np.sqrt(0.5)
    assert [tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w] == pytest.approx([0, 0, s, s])


def test_raw_audio_is_pcm_s16_logged_when_the_recording_started() -> None:
    sr = 4000
    x = (0.8 * np.sin(np.linspace(0, 40 * np.pi, 2 * sr))).astype(np.float32)
    x[0] = 1.5  # clipped
    ev = Event(SID, 11, 12_000_000_000, Audio(samples=x, sample_rate=sr, device_id="steth", structure="lung"))
    v, a = _one(ev)
    assert (v.topic, v.schema_name) == ("/foxglove/audio", "foxglove.RawAudio")
    assert a.format == "pcm-s16" and a.sample_rate == sr and a.number_of_channels == 1
    # the clip's start: 12 s (the reply) minus its 2 s; the reply's time stays as publish_time
    assert (a.timestamp.seconds, a.timestamp.nanos) == (10, 0)
    assert (v.log_time, v.publish_time) == (10_000_000_000, 12_000_000_000)
    pcm = np.frombuffer(a.data, dtype="<i2")
    assert pcm[0] == 32767 and len(pcm) == len(x)
    np.testing.assert_allclose(pcm[1:] / 32767.0, x[1:], atol=1 / 32767)
    assert pcm_s16(np.array([-2.0, np.nan])) == np.array([-32767, 0], "<i2").tobytes()


def test_log_lines_name_the_event_type_and_leave_file_and_line_empty() -> None:
    cases = [
        (Note(level="warning", text="patient moved"), "warning", "patient moved"),
        (Transition(trigger="press", source="Approach", dest="Press", phase="front:heart"), "info",
         "Approach --press--> Press"),
        (ExamAborted(reason="operator abort", state="Press", stethoscope_off=True, homed=True), "fatal",
         "operator abort"),
    ]
    for i, (msg, level, text) in enumerate(cases):
        v, log = _one(Event(SID, 40 + i, 7, msg))
        assert (v.topic, v.schema_name) == ("/foxglove/log", "foxglove.Log")
        assert log.level == LOG_LEVELS[level] and text in log.message
        assert log.name == msg.TYPE and log.file == "" and log.line == 0
        assert decode_view(v.schema_name, v.schema_encoding, v.data)["name"] == msg.TYPE


def test_approach_gives_two_poses_a_press_a_pose_and_a_transform_and_decisions_none() -> None:
    ap = ApproachPlanned(region="mitral", attempt=1, approach_pose=(1, 2, 3, 0, 0, 0, 1),
                         contact_pose=(1, 2, 2.9, 0, 0.7071068, 0, 0.7071068), reachable=True)
    views = foxglove_views(Event(SID, 3, 5, ap))
    assert [v.topic for v in views] == ["/foxglove/approach_pose", "/foxglove/contact_pose"]
    contact = _parse(views[1])
    assert (contact.pose.position.x, contact.pose.position.y, contact.pose.position.z) == (1.0, 2.0, 2.9)
    assert contact.pose.orientation.w == pytest.approx(0.7071068) and contact.frame_id == FRAME_ID
    press = PressResult(contact=True, force_n=7.0, travel_m=0.01, duration_s=1.0, pose=(0.5, 0, 0.3, 0, 0, 0, 1),
                        trace_t=np.zeros(2), trace_force=np.zeros(2), trace_depth=np.zeros(2))
    pv = foxglove_views(Event(SID, 4, 6, press))
    assert [v.topic for v in pv] == ["/foxglove/tool_pose", "/foxglove/tf"]
    assert _parse(pv[1]).child_frame_id == "stethoscope"
    sel = LocationSelected(structure="heart", side="front", region="mitral", attempt=1, index=0, point=(0, 0, 0),
                           normal=(0, 0, 1), acquisition="ei", value=0.1, theta=(0, 0, 1))
    assert foxglove_views(Event(SID, 4, 5, sel)) == []


def test_session_log_writes_protobuf_channels_that_decode_with_their_schemas(
    events: list[Event], log_path: Path
) -> None:
    """The project's writer registers every view channel as protobuf; the ``mcap`` package's protobuf decoder
    (``mcap-protobuf-support``) decodes every message from the file's own schemas; our reader skips them."""
    rep = mcap_log.ReadReport(log_path)
    back = mcap_log.read_log(log_path, rep)
    assert len(back) == len(events)
    want = Counter(v.topic for e in events for v in foxglove_views(e))
    assert rep.skipped == sum(want.values())
    assert set(want) == FOX_TOPICS
    got: Counter[str] = Counter()
    audio_times: list[tuple[int, int]] = []
    with open(log_path, "rb") as f:
        factory = DecoderFactory()
        for sch, ch, msg in make_reader(f).iter_messages(log_time_order=False):
            assert sch is not None
            if not ch.topic.startswith("/foxglove/"):
                assert (ch.message_encoding, sch.encoding) == ("json", "jsonschema")  # the record stays JSON
                continue
            assert (ch.message_encoding, sch.encoding) == ("protobuf", "protobuf")
            decoder = factory.decoder_for(ch.message_encoding, sch)
            assert decoder is not None
            dec = decoder(msg.data)
            assert type(dec).DESCRIPTOR.full_name == sch.name
            got[ch.topic] += 1
            if ch.topic == "/foxglove/audio":
                audio_times.append((msg.log_time, msg.publish_time))
                assert dec.timestamp.ToNanoseconds() == msg.log_time
    assert got == want
    replies = [e.t_ns for e in events if isinstance(e.payload, Audio)]
    clip_ns = int(3.0 * 1e9)
    assert audio_times == [(t - clip_ns, t) for t in replies]


def test_every_view_of_a_default_exam_parses_with_its_schema() -> None:
    evs = run_fake_exam(ExamConfig(), seed=3, session_id="fake-exam")
    topics: Counter[str] = Counter()
    for ev in evs:
        for v in foxglove_views(ev):
            _parse(v)
            topics[v.topic] += 1
    n = Counter(e.type for e in evs)
    assert topics["/foxglove/audio"] == n["stethoscope.audio"] > 0
    assert topics["/foxglove/log"] >= n["exam.transition"]
    assert topics["/foxglove/approach_pose"] == topics["/foxglove/contact_pose"] == n["exam.approach_planned"]
    assert topics["/foxglove/tf"] == topics["/foxglove/tool_pose"] + n["camera.point_cloud"] + n["exam.registration"]


def test_rerun_mcap_loader_reads_the_log_and_recovers_one_cut_short(log_path: Path, tmp_path: Path) -> None:
    info = rr.chunk.McapReader(log_path, recover=True).info()
    assert info.summary_source == "embedded"
    by_topic = {c.topic: c for c in info.channels}
    for topic in FOX_TOPICS:
        ch = by_topic[topic]
        assert ch.message_encoding == "protobuf" and ch.schema is not None and ch.schema.encoding == "protobuf"
    assert by_topic["/foxglove/log"].schema.name == "foxglove.Log"  # type: ignore[union-attr]
    data = log_path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    reader = rr.chunk.McapReader(cut, recover=True, decoders=["raw"])
    assert reader.info().summary_source == "reconstructed"
    rows = sum(c.num_rows for c in reader.stream().to_chunks())
    assert 0 < rows < info.message_count


def test_rerun_decodes_scan_poses_transforms_and_log_natively(
    events: list[Event], log_path: Path, tmp_path: Path
) -> None:
    """``rerun mcap convert`` with only the semantic decoders (no raw fallback): the scan comes out as
    ``Points3D``, the poses as ``InstancePoses3D``, the transforms as ``Transform3D``, the log as ``TextLog``.
    (Rerun's ``foxglove`` decoder runs on its ``protobuf`` layer: ``-d foxglove`` alone converts nothing.)"""
    rerun = rerun_cli(tmp_path)
    chk = rerun("mcap", "check", str(log_path))
    assert chk.returncode == 0, chk.stdout + chk.stderr
    rrd = tmp_path / "converted.rrd"
    conv = rerun("mcap", "convert", "-d", "protobuf", "-d", "foxglove", "--disable-raw-fallback", str(log_path),
                 "-o", str(rrd))
    assert conv.returncode == 0, conv.stderr
    rows: Counter[str] = Counter()
    columns: dict[str, set[str]] = {}
    texts: list[str] = []
    for c in rr.chunk.RrdReader(rrd).stream().to_chunks():
        if c.is_static:
            continue
        p = str(c.entity_path)
        rows[p] += c.num_rows
        batch = c.to_record_batch()
        columns.setdefault(p, set()).update(batch.schema.names)
        if p == "/foxglove/log":
            texts.extend(str(t[0] if isinstance(t, list) else t) for t in batch.column("TextLog:text").to_pylist())
    want = Counter(v.topic for e in events for v in foxglove_views(e))
    assert set(rows) == set(want), "the domain events (JSON) are not decoded semantically, every view is"
    for topic, n in want.items():
        assert rows[topic] == n, topic
    for topic in ("/foxglove/scan/front", "/foxglove/scan/back", "/foxglove/landmarks/front"):
        assert "Points3D:positions" in columns[topic], columns[topic]
    for topic in ("/foxglove/tool_pose", "/foxglove/approach_pose", "/foxglove/contact_pose"):
        assert "InstancePoses3D:translations" in columns[topic], columns[topic]
    assert {"Transform3D:translation", "Transform3D:child_frame"} <= columns["/foxglove/tf"]
    assert "TextLog:text" in columns["/foxglove/log"] and "TextLog:level" in columns["/foxglove/log"]
    first = next(e for e in events if isinstance(e.payload, Transition))
    assert any(first.payload.dest in t for t in texts)


def test_logs_written_with_json_views_still_read(tmp_path: Path) -> None:
    """The fixtures were written with the JSON-encoded Foxglove channels: the project's readers read them,
    and :func:`read_views` decodes their views in the old encoding."""
    path = FIXTURES / "legacy" / "session.mcap"
    rep = mcap_log.ReadReport(path)
    evs = mcap_log.read_log(path, rep)
    assert evs and rep.skipped > 0
    views = list(read_views(path))
    assert len(views) == rep.skipped
    logs = [b for t, _, _, b in views if t == "/foxglove/log"]
    assert logs and logs[0]["file"] == "exam.transition" and isinstance(logs[0]["level"], int)
    with open(path, "rb") as f:
        encodings = {ch.message_encoding for ch in make_reader(f).get_summary().channels.values()}  # type: ignore[union-attr]
    assert encodings == {"json"}
    from auscultate.logs.rerun_view import build_recording

    build_recording(evs, save=tmp_path / "old.rrd", spawn=False)
    assert (tmp_path / "old.rrd").stat().st_size > 0

"""The Rerun view: events -> recording -> .rrd, read back with the Rerun SDK's own reader."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb

from auscultate.logs.codec import Event
from auscultate.logs.messages import (
    ApproachPlanned,
    ArmState,
    Audio,
    LocationSelected,
    MoveResult,
    Note,
    PointCloud,
    Posterior,
    PressResult,
    QualityEstimated,
    RegionPlan,
    Registration,
    Stopped,
    Transition,
)
from auscultate.logs.rerun_sink import RerunSink
from auscultate.logs.rerun_view import (
    RecordingSummary,
    RerunSinkConfigError,
    RerunSinkError,
    blueprint,
    build_recording,
    phase_name,
)
from auscultate.logs.signals import ENVELOPE_HZ, audio_envelope, colormap, spectrogram_image
from auscultate.statemachine.config import BOConfig, ExamConfig
from tests.fakes import run_fake_exam

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def events() -> list[Event]:
    """A real exam on the scripted fakes: two phases, at most 2 presses per region."""
    return run_fake_exam(ExamConfig(phases=("front:heart", "front:lung"), bo=BOConfig(n_max=2)), seed=7, session_id="view-session")


def _read_rrd(path: Path) -> tuple[Counter[str], Counter[str], dict[str, list[Any]]]:
    """Non-static rows, static rows and the chunks, per entity path, from the Rerun SDK's reader."""
    reader = rr.chunk.RrdReader(path)
    rows: Counter[str] = Counter()
    static: Counter[str] = Counter()
    chunks: dict[str, list[Any]] = {}
    for c in reader.stream().to_chunks():
        p = str(c.entity_path).lstrip("/")
        (static if c.is_static else rows)[p] += c.num_rows
        chunks.setdefault(p, []).append(c)
    return rows, static, chunks


def _expected_rows(events: list[Event]) -> dict[str, int]:
    """The mapping, counted from the events independently of the sink (see the module docstring)."""
    exp: Counter[str] = Counter()
    side_of: dict[str, str] = {}
    for ev in events:
        m = ev.payload
        if isinstance(m, PointCloud):
            exp[f"world/scan/{m.side}"] += 1
        elif isinstance(m, Registration):
            exp[f"world/landmarks/{m.side}"] += 1
            exp[f"world/body/{m.side}"] += 1
        elif isinstance(m, RegionPlan):
            ph = phase_name(m.side, m.structure)
            side_of[m.structure] = m.side
            for p in (
                f"world/plan/{ph}/map",
                f"coronal/{ph}/prior/map",
                f"world/plan/{ph}/regions",
                f"coronal/{ph}/regions",
                f"coronal/{ph}/landmarks",
            ):
                exp[p] += 1
        elif isinstance(m, Posterior):
            ph = phase_name(m.side, m.structure)
            for p in (
                f"world/plan/{ph}/map",
                f"coronal/{ph}/mean/map",
                f"coronal/{ph}/std/map",
                f"bo/{ph}/theta",
            ):
                exp[p] += 1
        elif isinstance(m, LocationSelected):
            side_of[m.structure] = m.side
            exp["world/chosen"] += 1
            exp[f"bo/{phase_name(m.side, m.structure)}/acquisition"] += 1
        elif isinstance(m, ApproachPlanned):
            exp["world/approach/pose"] += 1
            exp["world/approach/arrow"] += 1
        elif isinstance(m, PressResult):
            exp["world/tool"] += 1
            exp["press/force"] += len(m.trace_t)
            exp["press/depth"] += len(m.trace_t)
            exp["press/peak_force"] += 1
        elif isinstance(m, (MoveResult, Stopped)):
            exp["world/tool"] += 1
        elif isinstance(m, Audio):
            exp["audio/clip"] += 1
            exp["audio/spectrogram"] += 1
            k = round(m.sample_rate / ENVELOPE_HZ)
            exp["audio/waveform"] += -(-m.samples.size // k)
        elif isinstance(m, QualityEstimated):
            ph = phase_name(side_of[m.structure], m.structure)
            exp[f"quality/{ph}/{m.region}"] += 1
            exp["log/quality"] += 1
            exp[f"world/observed/{ph}"] += 1
            exp[f"coronal/{ph}/observed"] += 1
        elif isinstance(m, Transition):
            exp["state/machine"] += 1
            exp["log/state"] += 1
        elif isinstance(m, ArmState):
            exp["arm/wrench_force"] += 1
    return {k: v for k, v in exp.items() if v}


def test_build_recording_rrd_has_every_view_with_its_rows(events: list[Event], tmp_path: Path) -> None:
    rrd = tmp_path / "session.rrd"
    summary = build_recording(events, save=rrd)
    assert isinstance(summary, RecordingSummary)
    assert summary.events == len(events) and summary.path == rrd

    reader = rr.chunk.RrdReader(rrd)
    (store,) = reader.recordings()
    assert store.application_id == "auscultate" and store.recording_id == events[0].session_id
    assert reader.blueprints(), "the default blueprint is saved with the recording"

    rows, static, chunks = _read_rrd(rrd)
    expected = _expected_rows(events)
    got = {k: v for k, v in rows.items() if k != "log/events"}
    assert got == expected
    # what the sink says it logged is what the file holds
    assert dict(rows) == summary.rows
    # one text line at least for every plan, registration, note, fault, safety action, region done...
    assert rows["log/events"] >= 2 + 2 + 1 + 4
    # series styling is static, once per entity
    assert static["press/force"] == 1 and static["audio/waveform"] == 1
    # the timelines are the exam's own: seq and sim_time, never the wall clock
    temporal = [c for c in chunks["press/force"] if not c.is_static]
    assert temporal and all(set(c.timeline_names) == {"seq", "sim_time"} for c in temporal)


def test_quality_and_force_values_survive_the_round_trip(events: list[Event], tmp_path: Path) -> None:
    rrd = tmp_path / "q.rrd"
    build_recording(events, save=rrd)
    _, _, chunks = _read_rrd(rrd)

    def scalars(path: str) -> list[float]:
        out: list[float] = []
        for c in chunks[path]:
            if c.is_static:
                continue
            col = c.to_record_batch().column("Scalars:scalars").to_pylist()
            out.extend(v for row in col for v in row)
        return out

    q = [e.payload for e in events if isinstance(e.payload, QualityEstimated)]
    first_region = q[0].region
    want = [m.quality for m in q if m.region == first_region and m.structure == q[0].structure]
    assert scalars(f"quality/front_{q[0].structure}/{first_region}") == pytest.approx(want)
    presses = [e.payload for e in events if isinstance(e.payload, PressResult)]
    assert sorted(scalars("press/peak_force")) == pytest.approx(sorted(p.force_n for p in presses))
    assert len(scalars("press/force")) == sum(len(p.trace_force) for p in presses)


def test_live_save_sink_writes_the_same_rows_as_the_offline_build(
    events: list[Event], tmp_path: Path
) -> None:
    errors: list[str] = []
    path = tmp_path / "live" / "session.rrd"
    with RerunSink(
        "save", session_id=events[0].session_id, path=path, strict=True, on_error=errors.append
    ) as sink:
        assert sink.enabled
        for ev in events:
            sink.log(ev)
        live = sink.summary()
    assert errors == [] and not sink.enabled
    assert live is not None
    rows, _, _ = _read_rrd(path)
    offline = build_recording(events, save=None)
    assert dict(rows) == live.rows == offline.rows


def test_live_threaded_sink_matches_the_offline_build(events: list[Event], tmp_path: Path) -> None:
    errors: list[str] = []
    path = tmp_path / "threaded.rrd"
    sink = RerunSink("save", session_id=events[0].session_id, path=path, on_error=errors.append)
    for ev in events:
        sink.log(ev)
    sink.close()
    assert errors == []
    rows, _, _ = _read_rrd(path)
    live = sink.summary()
    assert live is not None and dict(rows) == live.rows == build_recording(events, save=None).rows


def test_a_stalled_backend_never_blocks_the_exam(
    events: list[Event], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import threading
    import time

    gate = threading.Event()
    real_log = rr.RecordingStream.log

    def stuck(self: rr.RecordingStream, *a: Any, **k: Any) -> None:
        gate.wait(timeout=5.0)  # a viewer that stopped reading
        real_log(self, *a, **k)

    errors: list[str] = []
    sink = RerunSink(
        "save",
        session_id="s-stall",
        path=tmp_path / "s.rrd",
        on_error=errors.append,
        queue_size=8,
        close_timeout_s=0.5,
    )
    monkeypatch.setattr(rr.RecordingStream, "log", stuck)
    t0 = time.perf_counter()
    for ev in events:
        sink.log(ev)
    spent = time.perf_counter() - t0
    assert spent < 1.0, f"the exam's thread waited {spent:.2f} s on the sink"
    assert len(errors) == 1 and "behind" in errors[0]
    gate.set()
    sink.close()
    assert len(errors) == 1


def test_a_failing_backend_is_reported_once_and_never_raises(
    events: list[Event], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"n": 0}

    def bad_callback(_msg: str) -> None:
        raise ValueError("callback bug")

    def boom(self: rr.RecordingStream, *a: Any, **k: Any) -> None:
        calls["n"] += 1
        raise RuntimeError("viewer went away")

    errors: list[str] = []
    sink = RerunSink("save", session_id="s-fail", path=tmp_path / "f.rrd", on_error=errors.append)
    sink2 = RerunSink("save", session_id="s-fail2", path=tmp_path / "g.rrd", on_error=bad_callback)
    sink3 = RerunSink("save", session_id="s-strict", path=tmp_path / "h.rrd", strict=True)
    assert sink.enabled and sink2.enabled and sink3.enabled
    monkeypatch.setattr(rr.RecordingStream, "log", boom)
    for ev in events:
        sink.log(ev)  # must not raise
    sink.close()
    assert len(errors) == 1, errors
    assert "viewer went away" in errors[0] and "seq" in errors[0]
    assert calls["n"] == 1, "after the failure the sink does no more work"
    assert not sink.enabled and sink.error == errors[0]

    # a broken error callback does not take the exam down either
    for ev in events[:20]:
        sink2.log(ev)
    sink2.close()
    assert not sink2.enabled and sink2.error is not None

    # strict sinks (tests) raise a typed error instead
    with pytest.raises(RerunSinkError, match="viewer went away"):
        for ev in events:
            sink3.log(ev)


def test_a_backend_that_cannot_start_is_reported_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_disk(self: rr.RecordingStream, *a: Any, **k: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(rr.RecordingStream, "save", no_disk)
    errors: list[str] = []
    sink = RerunSink("save", session_id="s", path=tmp_path / "x.rrd", on_error=errors.append)
    sink.log(Event("s", 1, 0, Note(level="info", text="hello")))  # does not raise
    sink.close()
    assert not sink.enabled and len(errors) == 1 and "disk full" in errors[0]
    with pytest.raises(RerunSinkError):
        RerunSink("save", session_id="s", path=tmp_path / "x.rrd", strict=True)


def test_mode_none_writes_nothing(events: list[Event], tmp_path: Path) -> None:
    sink = RerunSink("none", session_id="s-none", path=tmp_path / "nothing.rrd")
    for ev in events:
        sink.log(ev)
    sink.close()
    assert not sink.enabled and sink.summary() is None
    assert list(tmp_path.iterdir()) == []


def test_user_mistakes_raise_typed_errors(tmp_path: Path) -> None:
    with pytest.raises(RerunSinkConfigError, match="unknown Rerun mode"):
        RerunSink("bogus", session_id="s")  # type: ignore[arg-type]
    with pytest.raises(RerunSinkConfigError, match="needs a path"):
        RerunSink("save", session_id="s")
    with pytest.raises(ValueError, match="no events"):
        build_recording([], save=tmp_path / "e.rrd")


def test_blueprint_lays_out_every_phase() -> None:
    bp = blueprint(("front:heart", "back:lung"))
    assert isinstance(bp, rrb.Blueprint)
    assert isinstance(blueprint(), rrb.Blueprint)


def test_spectrogram_shows_a_tone_at_its_frequency() -> None:
    sr = 4000
    t = np.arange(2 * sr) / sr
    img = spectrogram_image((0.5 * np.sin(2 * np.pi * 500.0 * t)).astype(np.float32), sr)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    bins = img.shape[0]
    assert bins == 129  # nperseg 256 -> 129 frequency bins
    # brightest row (viridis: brightness grows with value); row 0 is the top = Nyquist
    row = int(np.argmax(img.astype(np.float64).sum(axis=(1, 2))))
    f = (bins - 1 - row) * (sr / 2) / (bins - 1)
    assert abs(f - 500.0) <= sr / 256


def test_envelope_keeps_the_extremes() -> None:
    x = np.zeros(4000, dtype=np.float32)
    x[1234] = 0.9
    x[3001] = -0.7
    t, mm = audio_envelope(x, 4000)
    assert len(t) == 500 and mm.shape == (500, 2)
    assert mm[:, 1].max() == pytest.approx(0.9) and mm[:, 0].min() == pytest.approx(-0.7)
    assert t[1234 // 8] == pytest.approx((1234 // 8) * 8 / 4000)


def test_colormap_ends_and_nan() -> None:
    c = colormap(np.array([0.0, 1.0, np.nan, 5.0]), 0.0, 1.0)
    assert tuple(c[0]) == (0x44, 0x01, 0x54) and tuple(c[1]) == (0xFD, 0xE7, 0x25)
    assert tuple(c[2]) == (128, 128, 128) and tuple(c[3]) == tuple(c[1])


def test_offline_build_is_repeatable(events: list[Event]) -> None:
    a = build_recording(events, save=None)
    b = build_recording(events, save=None)
    assert a == b


def test_connect_to_no_viewer_costs_the_exam_nothing(events: list[Event]) -> None:
    import socket
    import time

    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    errors: list[str] = []
    t0 = time.perf_counter()
    sink = RerunSink(
        "connect",
        session_id="s-dead",
        url=f"rerun+http://127.0.0.1:{port}/proxy",
        on_error=errors.append,
        close_timeout_s=1.0,
    )
    for ev in events:
        sink.log(ev)
    spent = time.perf_counter() - t0
    assert spent < 1.0, f"opening and logging took {spent:.2f} s on the exam's thread"
    t0 = time.perf_counter()
    sink.close()
    assert time.perf_counter() - t0 < 2.5
    assert len(errors) == 1 and not sink.enabled


def _fake_exam_events() -> list[Event]:
    """A whole default exam run by the project's exam code on the scripted fakes."""
    return run_fake_exam(ExamConfig(), seed=3, session_id="fake-exam")


def test_a_real_exam_maps_every_input_and_decision(tmp_path: Path) -> None:
    from auscultate.logs.codec import all_message_types

    events = _fake_exam_events()
    summary = build_recording(events, save=tmp_path / "exam.rrd")
    requests = {c.TYPE for c in all_message_types(["request"])}
    assert set(summary.skipped) <= requests, f"not drawn: {set(summary.skipped) - requests}"
    rows, _, _ = _read_rrd(tmp_path / "exam.rrd")
    assert dict(rows) == summary.rows
    n = Counter(e.type for e in events)
    assert rows["state/machine"] == n["exam.transition"]
    assert rows["audio/spectrogram"] == n["stethoscope.audio"] > 0
    quality_rows = sum(v for k, v in rows.items() if k.startswith("quality/"))
    assert quality_rows == n["exam.quality_estimated"]
    assert not any(k.startswith("quality/unknown") for k in rows)
    for e in events:
        if isinstance(e.payload, RegionPlan):
            ph = phase_name(e.payload.side, e.payload.structure)
            posteriors = sum(
                1
                for p in events
                if isinstance(p.payload, Posterior) and phase_name(p.payload.side, p.payload.structure) == ph
            )
            assert rows[f"world/plan/{ph}/map"] == 1 + posteriors  # every posterior matched its plan
            assert rows[f"coronal/{ph}/mean/map"] == posteriors


def test_rerun_cli_verifies_the_saved_recording(events: list[Event], tmp_path: Path) -> None:
    from tests.rerun_cli import rerun_cli

    rerun = rerun_cli(tmp_path)
    rrd = tmp_path / "v.rrd"
    build_recording(events, save=rrd)
    out = rerun("rrd", "verify", str(rrd))
    assert out.returncode == 0 and "without error" in out.stdout + out.stderr, out.stdout + out.stderr

"""The clinician's report (``auscultate report``): its content from the log alone, and the page in a real
headless browser (Playwright driving Debian's ``chromium``): no console errors, every region shown,
every recording plays."""

from __future__ import annotations

import base64
import io
import re
import shutil
import struct
import wave
import zlib
from collections import Counter
from pathlib import Path

import pytest

from auscultate.logs import messages as m
from auscultate.logs.codec import Event
from auscultate.logs.foxglove import foxglove_views
from auscultate.logs.mcap_log import SessionLog, read_log, read_metadata
from auscultate.replay.report import build_report, render_html, write_report
from auscultate.statemachine.config import BOConfig, ExamConfig, RecordingConfig
from auscultate.statemachine.state import fold
from tests.fakes import ScriptedOperator, SimClock, fake_components, fake_devices

ROOT = Path(__file__).resolve().parents[1]
DONE = ROOT / "tests" / "fixtures" / "heart-bo-s1" / "session.mcap"  # a simulated exam, 3 s at 2 kHz
ABORTED = ROOT / "tests" / "fixtures" / "heart-abort-s3" / "session.mcap"  # operator abort in Record
LEGACY = ROOT / "tests" / "fixtures" / "legacy" / "session.mcap"  # the same abort, written before the audit-grade record
CHROMIUM = Path("/usr/bin/chromium")
SHORT = ExamConfig(phases=("front:heart", "back:lung"), bo=BOConfig(n_max=2),
                   recording=RecordingConfig(seconds=3.0, sample_rate=2000))


def _fake_exam(cfg: ExamConfig, faults: tuple[str, ...] = (), seed: int = 3) -> list[Event]:
    """A whole exam on the scripted fakes (tests/fakes.py), with the project's fault injection."""
    from auscultate.adapters.faults import inject_faults, parse_fault
    from auscultate.statemachine.exam import Exam

    clock = SimClock()
    op = ScriptedOperator()
    devices, _ = fake_devices(clock, op)
    holder: list[Exam] = []
    state = lambda: holder[0].machine.state if holder else "Idle"  # noqa: E731
    devices = inject_faults(devices, [parse_fault(f) for f in faults], state)
    events: list[Event] = []
    exam = Exam(cfg, devices, clock, seed=seed, session_id="report-test", components=fake_components(),
                on_event=events.append)
    holder.append(exam)
    op.state = state
    exam.run()
    return events


def _write(events: list[Event], path: Path) -> Path:
    with SessionLog(path, metadata={"exam": {"session_id": "report-test", "patient": "pseudo-17"}},
                    extra_views=foxglove_views) as w:
        for ev in events:
            w.write(ev)
    return path


@pytest.fixture(scope="module")
def two_sides(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write(_fake_exam(SHORT), tmp_path_factory.mktemp("two") / "session.mcap")


@pytest.fixture(scope="module")
def spike(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = ExamConfig(phases=("front:heart",), recording=RecordingConfig(seconds=3.0, sample_rate=2000))
    return _write(_fake_exam(cfg, ("arm.force_spike@Press",)), tmp_path_factory.mktemp("spike") / "session.mcap")


def _audio_sources(page: str) -> list[tuple[str, bytes]]:
    return [(rid, base64.b64decode(b64)) for rid, b64 in
            re.findall(r'<audio [^>]*data-region="([^"]+)"[^>]*src="data:audio/wav;base64,([^"]+)"', page)]


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    w, h = struct.unpack(">II", data[16:24])
    return w, h


def test_report_of_a_done_exam_holds_every_region_attempt_and_best_recording(tmp_path: Path) -> None:
    events = read_log(DONE)
    meta = read_metadata(DONE)
    st = fold(events)
    rep = build_report(events, meta, DONE)
    assert rep.outcome == "done" and rep.patient == meta["exam"]["patient"] == st.patient != ""
    assert {r.key for r in rep.regions} == set(st.regions)
    assert rep.threshold == 0.5 and rep.date  # the protocol's adequacy threshold; a date (here the file's)
    for r in rep.regions:
        s = st.regions[r.key]
        qs = [e.payload for e in events if isinstance(e.payload, m.QualityEstimated) and e.payload.region == r.region]
        assert [a.quality for a in r.attempts] == [q.quality for q in qs] and len(qs) == s.attempts
        assert r.best is not None and r.best.quality == s.best_quality and r.best.index == s.best_index
        assert r.best.audio is not None and len(r.best.audio.samples) == 3 * 2000
        for a in r.attempts:  # the press reached ~7 N and that force was held while recording
            assert a.press_force_n == pytest.approx(7.0, abs=0.5) and a.held is not None
            assert a.held[1] == pytest.approx(a.press_force_n, abs=0.5) and a.xy is not None
            # from the recording's force history: 50 Hz of the 3 s hold, not the two arm states around it
            assert a.held_history is not None and a.held_samples >= 100 and a.held[0] <= a.held[1] <= a.held[2]
    assert rep.incidents == []
    assert any("registration of the front: accept" in what for *_, what in rep.operator)

    page = render_html(rep)
    assert page == render_html(build_report(events, meta, DONE))  # deterministic
    for r in rep.regions:
        assert f'data-region="{r.key}"' in page
    sources = _audio_sources(page)
    assert len(sources) == len(rep.regions)
    for _, wav in sources:
        with wave.open(io.BytesIO(wav)) as w:
            # 2 kHz recordings are upsampled 4x for the browser: same duration
            assert (w.getnchannels(), w.getsampwidth(), w.getframerate()) == (1, 2, 8000)
            assert w.getnframes() / w.getframerate() == pytest.approx(3.0)
    pngs = [base64.b64decode(b) for b in re.findall(r'src="data:image/png;base64,([^"]+)"', page)]
    assert len(pngs) == len(rep.regions)
    for png in pngs:
        w_, h_ = _png_size(png)
        idat = png[png.index(b"IDAT") + 4:]
        assert w_ > 10 and h_ > 10 and len(zlib.decompressobj().decompress(idat)) == h_ * (1 + 3 * w_)
    # offline: nothing is fetched from anywhere
    assert not re.search(r'(src|href)="(?!data:|#)', page) and "url(http" not in page and "@import" not in page
    # the body outline: every attempt once, a ring at each region's chosen location, in the outline and the close-up
    body = page[page.index('<svg id="body"'):]
    body = body[: body.index("</svg></g></svg>") if "</svg></g></svg>" in body else len(body)]
    assert body.count('class="attempt"') == 2 * sum(len(r.attempts) for r in rep.regions)
    assert body.count('class="chosen"') == 2 * len(rep.regions)
    out, _ = write_report(DONE, tmp_path / "r.html")
    assert out.read_text() == page


def test_report_of_an_aborted_exam_names_the_abort_and_its_cause() -> None:
    rep = build_report(read_log(ABORTED), read_metadata(ABORTED), ABORTED)
    assert rep.outcome == "aborted" and "operator abort" in rep.reason
    (ab,) = [i for i in rep.incidents if i.kind == "exam aborted"]
    assert ab.severity == "fatal" and "in Record" in ab.text and "stethoscope off: yes" in ab.text
    assert "operator.abort" in ab.cause and "injected fault" in ab.cause
    assert any(what.startswith("abort: operator abort") for *_, what in rep.operator)
    page = render_html(rep)
    assert 'class="outcome-aborted"' in page and "exam aborted" in page
    assert "<p>no recording</p>" in page  # aborted during the first recording: no region has one


def test_a_force_spike_is_a_fault_whose_cause_is_the_press(spike: Path) -> None:
    rep = build_report(read_log(spike), read_metadata(spike), spike)
    assert rep.outcome == "aborted" and rep.patient == "pseudo-17"
    kinds = Counter(i.kind for i in rep.incidents)
    assert kinds["device fault"] == 1 and kinds["press ended early"] == 1 and kinds["exam aborted"] == 1
    fault = next(i for i in rep.incidents if i.kind == "device fault")
    assert "force_limit" in fault.text and "arm.press(" in fault.cause and "force_limit=" in fault.cause
    early = next(i for i in rep.incidents if i.kind == "press ended early")
    assert early.severity == "error" and "force_limit" in early.text


def test_both_sides_are_drawn_with_their_attempts(two_sides: Path) -> None:
    rep = build_report(read_log(two_sides), read_metadata(two_sides), two_sides)
    sides = Counter(r.side for r in rep.regions)
    assert sides["front"] == 4 and sides["back"] == 4
    page = render_html(rep)
    for panel in ("panel-front", "panel-back", "panel-front-closeup", "panel-back-closeup"):
        assert f'id="{panel}"' in page
    back = page[page.index('id="panel-back"'):page.index('id="panel-front-closeup"')]
    assert back.count('class="attempt"') == sum(len(r.attempts) for r in rep.regions if r.side == "back") > 0
    assert "not examined" not in page


def test_cli_report_writes_beside_the_log_and_reads_a_log_cut_short(tmp_path: Path, capsys) -> None:
    from auscultate import cli

    log = tmp_path / "session.mcap"
    shutil.copy(DONE, log)
    with pytest.raises(SystemExit) as e:
        cli.main(["report", str(log)])
    assert e.value.code == 0
    html = (tmp_path / "report.html").read_text()
    assert "heart-mitral" in html and "Traceback" not in capsys.readouterr().err
    data = DONE.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    with pytest.raises(SystemExit) as e:
        cli.main(["report", str(cut), "--out", str(tmp_path / "cut.html")])
    assert e.value.code == 0
    err = capsys.readouterr().err
    assert "cut short" in err and "incomplete" in err
    assert "cut short" in (tmp_path / "cut.html").read_text()


# ------------------------------------------------------------------------------------- the browser
def _browser():  # type: ignore[no-untyped-def]
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing: install Debian's chromium (bash scripts/setup.sh --test does)")
    # playwright is a test extra: missing it is an install error, not a skip
    from playwright.sync_api import sync_playwright

    return sync_playwright()


@pytest.mark.parametrize("which", ["done", "two_sides"])
def test_the_page_loads_without_errors_shows_every_region_and_its_recordings_play(
    which: str, two_sides: Path, tmp_path: Path
) -> None:
    log = DONE if which == "done" else two_sides
    out, rep = write_report(log, tmp_path / "report.html")
    with _browser() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM),
                                    args=["--no-sandbox", "--autoplay-policy=no-user-gesture-required"])
        try:
            page = browser.new_page()
            problems: list[str] = []
            page.on("console", lambda msg: problems.append(f"console {msg.type}: {msg.text}")
                    if msg.type in ("error", "warning") else None)
            page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
            page.on("requestfailed", lambda req: problems.append(f"request failed: {req.url}"))
            page.goto(out.as_uri())
            page.wait_for_load_state("load")
            assert page.locator("#patient").inner_text() == rep.patient
            assert page.locator("#outcome").inner_text().startswith("done")
            for r in rep.regions:
                sec = page.locator(f'section[data-region="{r.key}"]')
                assert sec.count() == 1 and sec.is_visible(), r.key
                assert r.region in sec.locator("h3").inner_text()
            assert page.locator("#body").is_visible()
            assert page.locator("#body circle.attempt").count() == 2 * sum(len(r.attempts) for r in rep.regions)
            audios = page.locator("audio")
            assert audios.count() == sum(r.best is not None for r in rep.regions) == len(rep.regions)
            states = page.evaluate(
                """async () => {
                  const out = [];
                  for (const a of document.querySelectorAll('audio')) {
                    if (a.readyState < 1) await new Promise(r => a.addEventListener('loadedmetadata', r, {once: true}));
                    await a.play();
                    const t0 = a.currentTime;
                    await new Promise(r => setTimeout(r, 600));
                    const ph = document.getElementById('ph-' + a.dataset.region);
                    out.push({region: a.dataset.region, paused: a.paused, t0: t0, t: a.currentTime,
                              duration: a.duration, seconds: parseFloat(a.dataset.seconds),
                              error: a.error ? a.error.code : 0, playhead: parseFloat(ph.getAttribute('x1'))});
                    a.pause();
                  }
                  return out;
                }"""
            )
            for s in states:
                assert s["error"] == 0 and not s["paused"], s
                assert s["t"] - s["t0"] > 0.2, s  # it advanced while playing
                assert s["duration"] == pytest.approx(s["seconds"], abs=0.02) and s["seconds"] == pytest.approx(3.0)
                assert s["playhead"] > 0, s  # the page's script follows the playback on the waveform
            assert problems == []
        finally:
            browser.close()


def test_a_logged_cause_is_named_instead_of_the_last_input() -> None:
    """Where an event carries ``cause`` (the seq it follows from; on the envelope or the payload), the report
    names that event; without it, it says the last input before it, as an inference."""
    from types import SimpleNamespace

    from auscultate.replay.report import _cause_of

    events = read_log(LEGACY)  # written before events carried their cause
    by_seq = {e.seq: e for e in events}
    last = len(events) - 1
    assert events[last].type == "exam.aborted"
    guessed = _cause_of(events[last], events, last, by_seq)
    assert guessed.startswith("last input before it: seq 38 arm.move_result")  # the home's reply, a guess
    linked = SimpleNamespace(cause=30, payload=events[last].payload, seq=events[last].seq)
    assert _cause_of(linked, events, last, by_seq).startswith("caused by seq 30 operator.abort(")  # type: ignore[arg-type]
    events = read_log(ABORTED)  # written with causes: the abort names the operator's abort it follows from
    by_seq = {e.seq: e for e in events}
    last = len(events) - 1
    assert events[last].type == "exam.aborted" and events[last].cause is not None
    assert by_seq[events[last].cause].type == "operator.abort"
    assert _cause_of(events[last], events, last, by_seq).startswith(f"caused by seq {events[last].cause} operator.abort(")


def test_the_date_is_the_logged_utc_start_where_the_log_has_one() -> None:
    events = read_log(DONE)
    meta = {**read_metadata(DONE), "exam": {**read_metadata(DONE)["exam"], "start_utc": "2026-12-18T09:30:00Z"}}
    rep = build_report(events, meta, DONE)
    assert (rep.date, rep.date_source) == ("2026-12-18T09:30:00Z", "logged start (UTC)")
    assert "2026-12-18T09:30:00Z" in render_html(rep)
    logged = build_report(events, read_metadata(DONE), DONE)  # the fixture's own logged start
    assert logged.date == read_metadata(DONE)["session"]["start_utc"] and logged.date_source == "logged start (UTC)"
    old = build_report(read_log(LEGACY), read_metadata(LEGACY), LEGACY)  # written before start times were logged
    assert old.date.endswith("Z") and "holds no start time" in old.date_source

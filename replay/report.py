"""The clinician's report: ``auscultate report SESSION.mcap`` -> one self-contained HTML page.

Built from the session log alone (its events and metadata, read with :func:`read_log`, the exam's
outcome from :func:`fold`): no server, nothing fetched, the page works offline in any browser. Styles,
the little script (a play-head on each waveform) and the figures are inline: the body outlines and
waveforms are SVG, the spectrograms PNG (encoded here from numpy; no plotting library), the recordings
16-bit WAV, all as data URIs.

What it shows:

* the patient's pseudonym, the session, the date (the logged UTC start when the log has one; else the
  file's modification time, marked as such), the outcome (done / aborted and why, the alarm if the
  stethoscope may still be on the patient) and the operator's actions (reviews, confirmations, pauses,
  aborts);
* a body outline, front and back (a torso drawn to the extent of the side's coronal candidates, in
  the registered body frame: the front seen from the front, the back from behind), with the scanned
  candidates, each region's landmark, every attempt coloured by its quality and each region's chosen
  (best) location ringed;
* per region: its attempts (quality, flags, the force reached by the press, the force held while
  recording), and its best recording as a playable ``<audio>`` element with its waveform and
  spectrogram;
* the aborts, device faults, safety actions, rejected triggers, skipped attempts and warnings, each with
  its cause: the event named by its ``cause`` field where the log has one, else the last input (or
  request) before it, said as such.

The force held is the recording's force history (``arm.wrench_history`` of the ``record`` phase: the
minimum, mean and maximum of ``|F|`` over every sample the exam received while listening); a log written
before the force history has only the arm states logged between the press's end and the retract, and
there it is the force along the press direction in those.
"""

from __future__ import annotations

import base64
import datetime
import hashlib
import html
import io
import json
import math
import os
import struct
import wave
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.logs import messages as m
from auscultate.logs.codec import Event
from auscultate.logs.mcap_log import LogError, ReadReport, read_log

__all__ = ["Attempt", "RegionReport", "SessionReport", "build_report", "render_html", "write_report"]


# ------------------------------------------------------------------------------------------- model
@dataclass
class Attempt:
    structure: str
    side: str
    region: str
    attempt: int
    index: int
    seq: int
    t_ns: int
    xy: tuple[float, float] | None = None
    quality: float | None = None
    flags: tuple[str, ...] = ()
    press_force_n: float | None = None
    press_reason: str = ""
    held_n: list[float] = field(default_factory=list)  # force along the press direction while recording
    held_history: tuple[float, float, float, int] | None = None  # (min, mean, max, samples) of |F| while recording
    audio: m.Audio | None = None
    skipped: str = ""
    direction: tuple[float, float, float] | None = None

    @property
    def held(self) -> tuple[float, float, float] | None:
        """``(min, mean, max)`` of the force held while recording (N), or None without samples."""
        if self.held_history is not None:
            return self.held_history[:3]
        if not self.held_n:
            return None
        a = np.asarray(self.held_n, dtype=np.float64)
        return float(a.min()), float(a.mean()), float(a.max())

    @property
    def held_samples(self) -> int:
        """How many force samples :attr:`held` is made of."""
        return self.held_history[3] if self.held_history is not None else len(self.held_n)


@dataclass
class RegionReport:
    structure: str
    side: str
    region: str
    attempts: list[Attempt] = field(default_factory=list)
    done: bool = False
    reason: str = ""
    best: Attempt | None = None
    landmark_xy: tuple[float, float] | None = None

    @property
    def key(self) -> str:
        return f"{self.side}:{self.structure}:{self.region}"


@dataclass
class Plan:
    side: str
    structure: str
    xy: np.ndarray
    region_names: tuple[str, ...]
    landmarks_xy: tuple[tuple[float, ...], ...]


@dataclass
class Incident:
    seq: int
    t_ns: int
    kind: str
    text: str
    cause: str = ""
    severity: str = "warning"  # warning, error, fatal


@dataclass
class SessionReport:
    log: str
    log_sha256: str
    session_id: str = ""
    patient: str = ""
    date: str = ""
    date_source: str = ""
    outcome: str = "incomplete"
    reason: str = ""
    alarm: str = ""
    plan: tuple[str, ...] = ()
    policy: str = ""
    autonomy: str = ""
    seed: int | None = None
    sim_time_s: float = 0.0
    auscultations: int = 0
    threshold: float | None = None
    software: str = ""
    note: str = ""
    regions: list[RegionReport] = field(default_factory=list)
    plans: list[Plan] = field(default_factory=list)
    operator: list[tuple[int, int, str, str]] = field(default_factory=list)  # seq, t_ns, who, what
    incidents: list[Incident] = field(default_factory=list)
    events: int = 0


# ------------------------------------------------------------------------------------------- build
def _describe(ev: Event) -> str:
    """``seq N type(field=value, ...)`` with the payload's short scalar fields."""
    parts = []
    for name in getattr(ev.payload, "__dataclass_fields__", {}):  # every Message is a dataclass (codec.message)
        v = getattr(ev.payload, name)
        if isinstance(v, np.ndarray) or name in ("cause", "features", "landmarks", "joints", "pose"):
            continue
        if isinstance(v, float):
            v = round(v, 3)
        elif isinstance(v, tuple) and v and all(isinstance(x, float) for x in v):
            v = tuple(round(x, 3) for x in v)
        s = repr(v)
        if len(s) <= 80:
            parts.append(f"{name}={s}")
    return f"seq {ev.seq} {ev.type}(" + ", ".join(parts) + ")"


def _cause_of(ev: Event, events: list[Event], pos: int, by_seq: dict[int, Event]) -> str:
    """The event's ``cause`` where the log has one; else the request it answers (a reply or a fault naming
    its request), else the last input before ``pos`` (said as such: an inference, not a logged link).
    ``cause`` is read from the envelope or the payload, whichever has it."""
    c = getattr(ev, "cause", None) or getattr(ev.payload, "cause", None)
    if isinstance(c, int) and not isinstance(c, bool) and c > 0 and c in by_seq:
        return "caused by " + _describe(by_seq[c])
    p = ev.payload
    req = getattr(p, "request", "") or ("arm.press" if isinstance(p, m.PressResult) else "")
    if req or p.KIND == "input":
        for j in range(pos - 1, -1, -1):
            q = events[j]
            if (req and q.type == req) or (not req and q.payload.KIND == "request"):
                return "about " + _describe(q)
    for j in range(pos - 1, -1, -1):
        q = events[j]
        if q.payload.KIND == "input" and not isinstance(q.payload, m.DeviceIdentity):
            return "last input before it: " + _describe(q)
    return ""


def _metadata_date(meta: dict[str, dict[str, str]]) -> str:
    """A logged wall-clock start (UTC), under whichever key the writer used (``*utc*`` or ``start*``)."""
    for name in ("exam", "session", "provenance", *meta):
        md = meta.get(name) or {}
        for k, v in md.items():
            lk = k.lower()
            if v and ("utc" in lk or lk.startswith("start")) and "T" in str(v) and str(v)[:4].isdigit():
                return str(v)
    return ""


def _protocol(meta: dict[str, dict[str, str]]) -> dict[str, Any]:
    try:
        cfg = json.loads(meta["protocol"]["config"])
        return cfg if isinstance(cfg, dict) else {}
    except (KeyError, TypeError, ValueError):
        return {}


def build_report(events: list[Event], metadata: dict[str, dict[str, str]], log: Path, note: str = "") -> SessionReport:
    """The report's content, from the log's events (in seq order) and metadata."""
    from auscultate.statemachine.state import FoldError, fold

    log = Path(log)
    digest = hashlib.sha256(log.read_bytes()).hexdigest() if log.is_file() else ""
    rep = SessionReport(log=str(log), log_sha256=digest, note=note, events=len(events))
    exam_md = metadata.get("exam", {})
    rep.session_id = exam_md.get("session_id", events[0].session_id if events else "")
    rep.patient = exam_md.get("patient", "")
    rep.software = str(metadata.get("versions", {}).get("auscultate", ""))
    proto = _protocol(metadata)
    thr = proto.get("bo", {}).get("threshold") if isinstance(proto.get("bo"), dict) else None
    rep.threshold = float(thr) if isinstance(thr, (int, float)) else None
    rep.date = _metadata_date(metadata)
    if rep.date:
        rep.date_source = "logged start (UTC)"
    elif log.is_file():
        mt = datetime.datetime.fromtimestamp(os.stat(log).st_mtime, datetime.UTC)
        rep.date = mt.strftime("%Y-%m-%dT%H:%M:%SZ")
        rep.date_source = "file last written (UTC); this log holds no start time"

    by_seq = {e.seq: e for e in events}
    regions: dict[str, RegionReport] = {}
    plans: dict[tuple[str, str], Plan] = {}
    cur: Attempt | None = None
    recording = False
    done_ev: m.ExamDone | None = None
    abort_ev: m.ExamAborted | None = None

    def region(structure: str, side: str, name: str) -> RegionReport:
        key = f"{side}:{structure}:{name}"
        if key not in regions:
            regions[key] = RegionReport(structure, side, name)
        return regions[key]

    for i, ev in enumerate(events):
        p = ev.payload
        if isinstance(p, m.ExamStarted):
            rep.plan, rep.policy, rep.autonomy, rep.seed = tuple(p.plan), p.policy, p.autonomy, p.seed
            rep.patient = rep.patient or p.patient
        elif isinstance(p, m.RegionPlan):
            xy = np.asarray(p.xy, dtype=np.float64).reshape(-1, 2)
            lxy = tuple(tuple(float(c) for c in t) for t in p.landmarks_xy)
            plans[(p.side, p.structure)] = Plan(p.side, p.structure, xy, tuple(p.region_names), lxy)
            for j, name in enumerate(p.region_names):
                r = region(p.structure, p.side, name)
                if j < len(p.landmarks_xy):
                    r.landmark_xy = (float(p.landmarks_xy[j][0]), float(p.landmarks_xy[j][1]))
        elif isinstance(p, m.LocationSelected):
            pl = plans.get((p.side, p.structure))
            at_xy: tuple[float, float] | None = None
            if pl is not None and 0 <= p.index < len(pl.xy):
                at_xy = (float(pl.xy[p.index][0]), float(pl.xy[p.index][1]))
            cur = Attempt(p.structure, p.side, p.region, p.attempt, p.index, ev.seq, ev.t_ns, at_xy)
            region(p.structure, p.side, p.region).attempts.append(cur)
            recording = False
        elif isinstance(p, m.PressRequest) and cur is not None:
            d = p.direction
            cur.direction = (float(d[0]), float(d[1]), float(d[2]))
        elif isinstance(p, m.PressResult) and cur is not None:
            cur.press_force_n, cur.press_reason = float(p.force_n), p.reason
            recording = p.contact
        elif isinstance(p, m.ArmState) and cur is not None and recording:
            fv = np.asarray(p.wrench[:3], dtype=np.float64)
            dv = np.asarray(cur.direction if cur.direction is not None else (0.0, 0.0, 0.0), dtype=np.float64)
            nd = float(np.linalg.norm(dv))
            cur.held_n.append(abs(float(fv @ dv)) / nd if nd > 0 else float(np.linalg.norm(fv)))
        elif isinstance(p, m.WrenchHistory) and cur is not None and p.phase == "record" and p.n.size:
            w = p.n.astype(np.float64)
            fm = p.force_mean.astype(np.float64)
            mean = float((fm * w).sum() / w.sum()) if w.sum() > 0 else float(fm.mean())
            cur.held_history = (float(p.force_min.min()), mean, float(p.force_max.max()), int(p.samples))
        elif isinstance(p, m.Audio) and cur is not None:
            cur.audio = p
        elif isinstance(p, m.QualityEstimated):
            r = region(p.structure, p.side, p.region)
            a = next((x for x in reversed(r.attempts) if x.attempt == p.attempt), None)
            if a is None:
                a = Attempt(p.structure, p.side, p.region, p.attempt, p.index, ev.seq, ev.t_ns)
                r.attempts.append(a)
            a.quality, a.flags = float(p.quality), tuple(p.flags)
        elif isinstance(p, (m.RetractRequest, m.HomeRequest, m.StopRequest)):
            recording = False
        elif isinstance(p, m.RegionDone):
            r = region(p.structure, p.side, p.region)
            r.done, r.reason = True, p.reason
        elif isinstance(p, m.ExamDone):
            done_ev = p
        elif isinstance(p, m.ExamAborted):
            abort_ev = p
        # operator actions
        if isinstance(p, m.ReviewDecision):
            rep.operator.append((ev.seq, ev.t_ns, p.operator, f"registration of the {p.side}: {p.decision}"
                                 + (f" ({len(p.landmarks)} landmarks placed by hand)" if p.landmarks else "")))
        elif isinstance(p, m.ConfirmPress):
            what = "press confirmed" if p.accept else "press skipped"
            rep.operator.append((ev.seq, ev.t_ns, p.operator, what + (f" ({cur.region} #{cur.attempt})" if cur else "")))
        elif isinstance(p, m.PauseRequest):
            rep.operator.append((ev.seq, ev.t_ns, p.operator, "paused" if p.paused else "resumed"))
        elif isinstance(p, m.AbortRequest):
            rep.operator.append((ev.seq, ev.t_ns, p.operator, f"abort: {p.reason}"))
        # incidents
        inc: Incident | None = None
        if isinstance(p, m.ExamAborted):
            inc = Incident(ev.seq, ev.t_ns, "exam aborted", f"in {p.state}: {p.reason}"
                           + (f". ALARM: {p.alarm}" if p.alarm else "")
                           + f" (stethoscope off: {'yes' if p.stethoscope_off else 'NO'}, homed: {'yes' if p.homed else 'no'})",
                           severity="fatal")
            # the abort's cause: the input before the abort transition, not the clean-up after it
            k = next((j for j in range(i - 1, -1, -1)
                      if isinstance(tp := events[j].payload, m.Transition) and tp.dest == "Abort"), i)
            inc.cause = _cause_of(ev, events, k, by_seq)
        elif isinstance(p, m.DeviceFault):
            inc = Incident(ev.seq, ev.t_ns, "device fault", f"{p.device} {p.kind}: {p.detail}", severity="error")
        elif isinstance(p, m.SafetyAction):
            inc = Incident(ev.seq, ev.t_ns, f"safety: {p.action}", p.detail)
        elif isinstance(p, m.TriggerRejected):
            inc = Incident(ev.seq, ev.t_ns, "trigger rejected", f"{p.trigger!r} in {p.state}: {p.error}")
        elif isinstance(p, m.AttemptSkipped):
            inc = Incident(ev.seq, ev.t_ns, "attempt skipped", f"{p.region} #{p.attempt}: {p.reason}")
            sr = next((x for x in regions.values() if x.region == p.region), None)
            sa = next((x for x in reversed(sr.attempts) if x.attempt == p.attempt), None) if sr else None
            if sa is not None:
                sa.skipped = p.reason
        elif isinstance(p, m.PressResult) and p.reason != "reached":
            inc = Incident(ev.seq, ev.t_ns, "press ended early", f"{p.reason} at {p.force_n:.1f} N, travel "
                           f"{p.travel_m * 1000:.0f} mm", severity="error" if p.reason == "force_limit" else "warning")
        elif isinstance(p, m.Registration) and p.verdict != "good":
            inc = Incident(ev.seq, ev.t_ns, "registration doubtful", f"{p.side}: " + "; ".join(p.reasons))
        elif isinstance(p, m.Note) and p.level in ("warning", "error"):
            inc = Incident(ev.seq, ev.t_ns, f"note ({p.level})", p.text, severity=p.level)
        if inc is not None:
            if not inc.cause:
                inc.cause = _cause_of(ev, events, i, by_seq)
            rep.incidents.append(inc)

    for r in regions.values():
        for a in r.attempts:  # the exam's rule: the first recording of the highest quality
            if a.audio is not None and a.quality is not None and (r.best is None or a.quality > (r.best.quality or 0.0)):
                r.best = a
    rep.regions = list(regions.values())
    rep.plans = list(plans.values())

    try:
        st = fold(events)
    except FoldError as e:
        st = None
        rep.note = "; ".join(x for x in (rep.note, f"the events do not fold ({e}); the outcome is read from the last events") if x)
    if st is not None:
        rep.auscultations = st.auscultations
        rep.patient = rep.patient or st.patient
        rep.sim_time_s = st.t_ns / 1e9
        if st.aborted:
            rep.outcome, rep.reason, rep.alarm = "aborted", st.abort_reason, st.alarm
        elif st.done:
            rep.outcome = "done"
    else:
        rep.auscultations = sum(1 for e in events if isinstance(e.payload, m.QualityEstimated))
        rep.sim_time_s = events[-1].t_ns / 1e9 if events else 0.0
        if abort_ev is not None:
            rep.outcome, rep.reason, rep.alarm = "aborted", abort_ev.reason, abort_ev.alarm
        elif done_ev is not None:
            rep.outcome = "done"
    return rep


# ------------------------------------------------------------------------------------------ figures
_SPEC_LUT = np.array([(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)], dtype=np.float64)


def _lut(v: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    v = np.clip(np.nan_to_num(v), 0.0, 1.0) * (len(anchors) - 1)
    i = np.minimum(v.astype(np.int64), len(anchors) - 2)
    t = (v - i)[..., None]
    return np.round(anchors[i] * (1 - t) + anchors[i + 1] * t).astype(np.uint8)


def png_rgb(img: np.ndarray) -> bytes:
    """A PNG file of an ``(H, W, 3)`` uint8 image (filter 0 on every row, zlib level 9)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def spectrogram_png(x: np.ndarray, sr: int, dynamic_db: float = 70.0) -> bytes:
    """Power spectrogram (Hann, 75 % overlap), dB over the last ``dynamic_db`` below its peak; low
    frequencies at the bottom."""
    from scipy.signal import spectrogram

    x = np.nan_to_num(np.asarray(x, dtype=np.float64).ravel())
    n = len(x)
    nper = int(min(256, max(16, 2 ** int(math.log2(max(sr, 16) / 16)))))
    nper = min(nper, n) if n >= 16 else 16
    if n < nper:
        x = np.pad(x, (0, nper - n))
    _, _, sxx = spectrogram(x, fs=max(sr, 1), window="hann", nperseg=nper, noverlap=nper * 3 // 4)
    db = 10.0 * np.log10(sxx + 1e-20)
    top = float(db.max()) if db.size else 0.0
    v = (db - (top - dynamic_db)) / dynamic_db
    return png_rgb(_lut(v[::-1], _SPEC_LUT))


#: Browsers play no WAV below about 3 kHz (Chromium: "no supported sources" for 2 kHz), so recordings
#: sampled slower than this are upsampled by an integer factor for the page (polyphase, scipy).
PLAYBACK_MIN_RATE = 8000


def playback(x: np.ndarray, sr: int) -> tuple[np.ndarray, int]:
    """The samples and rate the page plays: as recorded, or upsampled ``k``-fold to at least
    :data:`PLAYBACK_MIN_RATE` (same duration, same content below the recorded Nyquist frequency)."""
    x = np.nan_to_num(np.asarray(x, dtype=np.float64).ravel())
    if sr <= 0 or sr >= PLAYBACK_MIN_RATE:
        return x, sr
    from scipy.signal import resample_poly

    k = -(-PLAYBACK_MIN_RATE // sr)
    return resample_poly(x, k, 1), sr * k


def wav_bytes(x: np.ndarray, sr: int) -> bytes:
    """16-bit mono WAV of samples in [-1, 1] (clipped)."""
    pcm = np.round(np.clip(np.nan_to_num(np.asarray(x, dtype=np.float64).ravel()), -1, 1) * 32767).astype("<i2")
    buf = io.BytesIO()
    with wave.open(buf, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(int(sr))
        w.writeframes(pcm.tobytes())
    return buf.getvalue()


def waveform_svg(x: np.ndarray, rid: str, width: int = 600, height: int = 80) -> str:
    """Min/max envelope of the samples in ``width`` columns, with a play-head line (id ``ph-<rid>``)."""
    x = np.nan_to_num(np.asarray(x, dtype=np.float64).ravel())
    cols = max(1, min(width, len(x)))
    chunks = np.array_split(x, cols) if len(x) else [np.zeros(1)]
    peak = max(float(np.max(np.abs(x))) if len(x) else 0.0, 1e-9)
    hi = [float(c.max()) / peak for c in chunks]
    lo = [float(c.min()) / peak for c in chunks]
    sx = width / cols
    mid, amp = height / 2, height / 2 - 2
    top = " ".join(f"{i * sx:.1f},{mid - v * amp:.1f}" for i, v in enumerate(hi))
    bot = " ".join(f"{i * sx:.1f},{mid - v * amp:.1f}" for i, v in reversed(list(enumerate(lo))))
    return (f'<svg class="wave" viewBox="0 0 {width} {height}" preserveAspectRatio="none" role="img" '
            f'aria-label="waveform"><line x1="0" y1="{mid}" x2="{width}" y2="{mid}" class="axis"/>'
            f'<polygon points="{top} {bot}" class="env"/>'
            f'<line id="ph-{rid}" x1="0" y1="0" x2="0" y2="{height}" class="playhead"/></svg>')


_Q_ANCHORS = np.array([(215, 48, 39), (252, 141, 89), (254, 224, 139), (145, 207, 96), (26, 152, 80)], dtype=np.float64)


def quality_color(q: float | None, threshold: float | None = None) -> str:
    """Red (0) through yellow (the adequacy threshold) to green (1); grey when there is no quality."""
    if q is None or not math.isfinite(q):
        return "#9e9e9e"
    t = 0.5 if threshold is None or not 0 < threshold < 1 else threshold
    v = q / t * 0.5 if q < t else 0.5 + (q - t) / (1 - t) * 0.5
    r, g, b = (int(c) for c in _lut(np.array([v]), _Q_ANCHORS)[0])
    return f"#{r:02x}{g:02x}{b:02x}"


# torso outline in units of the side's extent: u in [-1, 1] across, v in [0, 1] up (waist to shoulders)
_TORSO = [(-0.78, 0.0), (-0.82, 0.25), (-0.86, 0.55), (-0.92, 0.78), (-1.0, 0.9), (-0.9, 0.99), (-0.55, 1.03),
          (-0.24, 1.06), (-0.2, 1.14), (0.2, 1.14), (0.24, 1.06), (0.55, 1.03), (0.9, 0.99), (1.0, 0.9),
          (0.92, 0.78), (0.86, 0.55), (0.82, 0.25), (0.78, 0.0)]


def _side_xy(rep: SessionReport, side: str) -> np.ndarray:
    plans = [p.xy for p in rep.plans if p.side == side]
    return np.concatenate(plans) if plans else np.zeros((0, 2))


def _panel(rep: SessionReport, side: str, ox: float, pw: float, ph: float,
           box: tuple[float, float, float, float] | None = None) -> list[str]:
    """One side's panel at x offset ``ox``: the whole torso, or (``box`` = x0, x1, y0, y1 in metres) a close-up."""
    sign = 1.0 if side == "front" else -1.0  # the front seen from the front: the subject's left on the right
    allxy = _side_xy(rep, side)
    if len(allxy):
        half = 1.08 * (float(np.max(np.abs(allxy[:, 0]))) or 0.24)
        y0, height = float(allxy[:, 1].min()), float(np.ptp(allxy[:, 1])) or 0.65
    else:
        half, y0, height = 0.26, 0.0, 0.65
    if box is None:
        scale = min((pw - 30) / (2 * half), (ph - 70) / (1.42 * height))
        cx, cy, base = 0.0, y0, ph - 12.0
    else:
        scale = min((pw - 20) / (box[1] - box[0]), (ph - 40) / (box[3] - box[2]))
        cx, cy, base = (box[0] + box[1]) / 2, box[2], ph - 12.0

    def px(x: float, y: float) -> tuple[float, float]:
        return ox + pw / 2 + sign * (x - cx) * scale, base - (y - cy) * scale

    tag = side if box is None else f"{side}-closeup"
    title = f"{side} (seen from the {side})" if box is None else f"{side}, close-up"
    out = [f'<g class="panel" id="panel-{tag}"><svg x="{ox}" y="0" width="{pw}" height="{ph}" overflow="hidden">'
           f'<rect x="0" y="0" width="{pw}" height="{ph}" class="frame"/></svg>',
           f'<text x="{ox + pw / 2}" y="18" class="title">{title}</text>']
    clip = f"clip-{tag}"
    out.append(f'<clipPath id="{clip}"><rect x="{ox}" y="24" width="{pw}" height="{ph - 24}"/></clipPath><g clip-path="url(#{clip})">')
    pts = " ".join("{:.1f},{:.1f}".format(*px(u * half, y0 + v * height)) for u, v in _TORSO)
    out.append(f'<polygon points="{pts}" class="torso"/>')
    if box is None:
        hx, hy = px(0.0, y0 + 1.27 * height)
        out.append(f'<circle cx="{hx:.1f}" cy="{hy:.1f}" r="{0.13 * height * scale:.1f}" class="torso"/>')
    if len(allxy):
        sel = allxy
        if box is not None:
            inside = (allxy[:, 0] >= box[0]) & (allxy[:, 0] <= box[1]) & (allxy[:, 1] >= box[2]) & (allxy[:, 1] <= box[3])
            sel = allxy[inside]
        step = max(1, len(sel) // 700)
        d = "".join("M{:.1f} {:.1f}h1.6v1.6h-1.6z".format(*px(float(x), float(y))) for x, y in sel[::step])
        out.append(f'<path d="{d}" class="cand"/>')
    else:
        out.append(f'<text x="{ox + pw / 2}" y="{ph / 2}" class="none">not examined</text>')
    for r in rep.regions:
        if r.side != side:
            continue
        rid = _rid(r)
        if r.landmark_xy is not None:
            x, y = px(*r.landmark_xy)
            out.append(f'<g class="landmark"><path d="M{x - 4:.1f} {y:.1f}h8M{x:.1f} {y - 4:.1f}v8"/>'
                       f'<text x="{x + 6:.1f}" y="{y - 6:.1f}">{html.escape(_short(r.region))}</text></g>')
        for a in r.attempts:
            if a.xy is None:
                continue
            x, y = px(*a.xy)
            q = "no quality" if a.quality is None else f"quality {a.quality:.3f}"
            out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="5" fill="{quality_color(a.quality, rep.threshold)}" '
                       f'class="attempt" data-region="{rid}"><title>{html.escape(r.region)} attempt {a.attempt}: '
                       f'{q}</title></circle>')
            if box is not None:
                out.append(f'<text x="{x + 6:.1f}" y="{y + 10:.1f}" class="num-label">{a.attempt}</text>')
        if r.best is not None and r.best.xy is not None:
            x, y = px(*r.best.xy)
            out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="9" class="chosen" data-region="{rid}">'
                       f'<title>{html.escape(r.region)}: chosen location (attempt {r.best.attempt})</title></circle>')
    out.append("</g>")
    lx, rx = (ox + pw - 12, ox + 12) if side == "front" else (ox + 12, ox + pw - 12)
    out.append(f'<text x="{lx}" y="38" class="lr">L</text><text x="{rx}" y="38" class="lr">R</text></g>')
    return out


def _closeup_box(rep: SessionReport, side: str, margin: float = 0.03) -> tuple[float, float, float, float] | None:
    xy = [a.xy for r in rep.regions if r.side == side for a in r.attempts if a.xy is not None]
    xy += [r.landmark_xy for r in rep.regions if r.side == side and r.landmark_xy is not None and r.attempts]
    if not xy:
        return None
    a = np.asarray(xy, dtype=np.float64)
    x0, y0 = a.min(axis=0) - margin
    x1, y1 = a.max(axis=0) + margin
    return float(x0), float(x1), float(y0), float(y1)


def body_svg(rep: SessionReport) -> str:
    """Front and back: torso outline, scanned candidates, landmarks, every attempt coloured by quality,
    each region's chosen location ringed; then a close-up of each side's attempts."""
    pw, ph, gap = 300, 400, 20
    panels: list[tuple[str, tuple[float, float, float, float] | None]] = [("front", None), ("back", None)]
    panels += [(side, box) for side in ("front", "back") if (box := _closeup_box(rep, side)) is not None]
    rows = (len(panels) + 1) // 2
    out = [f'<svg id="body" viewBox="0 0 {2 * pw + gap} {rows * (ph + gap)}" role="img" '
           'aria-label="body outline, front and back">']
    for k, (side, box) in enumerate(panels):
        ox, oy = (k % 2) * (pw + gap), (k // 2) * (ph + gap)
        out.append(f'<g transform="translate(0,{oy})">')
        out.extend(_panel(rep, side, ox, pw, ph, box))
        out.append("</g>")
    out.append("</svg>")
    return "".join(out)


def _short(region: str) -> str:
    return region.removeprefix("heart-").removeprefix("lung-")


def _rid(r: RegionReport) -> str:
    return "".join(c if c.isalnum() else "-" for c in r.key)


# ------------------------------------------------------------------------------------------- render
_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:980px;padding:16px;color:#222}
h1{font-size:1.5em;margin:.2em 0}h2{font-size:1.2em;border-bottom:1px solid #ccc;padding-bottom:3px;margin-top:1.6em}
h3{font-size:1.05em;margin:.4em 0}
table{border-collapse:collapse;width:100%;font-size:.9em}td,th{border-bottom:1px solid #e4e4e4;padding:3px 6px;text-align:left;vertical-align:top}
th{background:#f4f4f4}.num{text-align:right;font-variant-numeric:tabular-nums}
.outcome-done{color:#1a7f37;font-weight:bold}.outcome-aborted,.outcome-incomplete{color:#b3261e;font-weight:bold}
.alarm{background:#b3261e;color:#fff;padding:8px;font-weight:bold;border-radius:4px}
.note{background:#fff4ce;padding:6px;border-radius:4px}
dl.meta{display:grid;grid-template-columns:max-content 1fr;gap:2px 14px;margin:.5em 0}dl.meta dt{color:#555}dl.meta dd{margin:0}
#body{width:100%;max-width:640px;display:block}#body .frame{fill:#fafafa;stroke:#ddd}
#body .title{text-anchor:middle;font-size:13px;font-weight:bold}#body .lr{text-anchor:middle;font-size:12px;fill:#777}
#body .torso{fill:#f3e6dc;stroke:#9c8270;stroke-width:1.5}#body .cand{fill:#b9b1c9}
#body .none{text-anchor:middle;fill:#999;font-size:13px}
#body .landmark path{stroke:#333;stroke-width:1.2}#body .landmark text{font-size:10px;fill:#333}
#body .attempt{stroke:#333;stroke-width:.8}#body .num-label{font-size:10px;fill:#000}#body .chosen{fill:none;stroke:#000;stroke-width:2}
.legend{display:flex;flex-wrap:wrap;align-items:center;gap:8px;font-size:.85em}.legend .bar{width:180px;height:10px;
background:linear-gradient(to right,#d73027,#fc8d59,#fee08b,#91cf60,#1a9850)}
.region{border:1px solid #ddd;border-radius:6px;padding:8px 12px;margin:12px 0}
.swatch{display:inline-block;width:10px;height:10px;border-radius:50%;border:1px solid #333;margin-right:4px}
.wave{width:100%;height:80px;display:block;background:#fbfbfb}.wave .env{fill:#3b528b}.wave .axis{stroke:#ccc}
.wave .playhead{stroke:#d73027;stroke-width:2}
.spec{width:100%;height:140px;display:block;image-rendering:auto}
.axislabel{font-size:.75em;color:#666;display:flex;justify-content:space-between}
audio{width:100%;margin:4px 0}
.sev-fatal td:first-child,.sev-error td:first-child{border-left:4px solid #b3261e}.sev-warning td:first-child{border-left:4px solid #e8a317}
footer{margin-top:2em;font-size:.8em;color:#666}
"""

_JS = """
document.querySelectorAll('audio[data-region]').forEach(function (a) {
  var line = document.getElementById('ph-' + a.dataset.region);
  if (!line) return;
  var w = line.ownerSVGElement.viewBox.baseVal.width;
  a.addEventListener('timeupdate', function () {
    var x = a.duration > 0 ? (a.currentTime / a.duration) * w : 0;
    line.setAttribute('x1', x); line.setAttribute('x2', x);
  });
});
"""


def _e(v: object) -> str:
    return html.escape(str(v))


def _f(v: float | None, fmt: str = "{:.3f}", none: str = "-") -> str:
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _t(t_ns: int) -> str:
    return f"{t_ns / 1e9:.1f} s"


def render_html(rep: SessionReport) -> str:
    """The page (deterministic: the same report gives the same bytes)."""
    o: list[str] = ['<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">',
                    '<meta name="viewport" content="width=device-width, initial-scale=1">',
                    f"<title>Auscultation report: {_e(rep.patient or rep.session_id)}</title><style>{_CSS}</style></head><body>"]
    o.append(f'<h1>Auscultation report</h1><dl class="meta">'
             f"<dt>patient (pseudonym)</dt><dd id=\"patient\">{_e(rep.patient or 'not recorded')}</dd>"
             f"<dt>date</dt><dd id=\"date\">{_e(rep.date or 'unknown')} <small>({_e(rep.date_source)})</small></dd>"
             f"<dt>session</dt><dd>{_e(rep.session_id)}</dd>"
             f"<dt>outcome</dt><dd id=\"outcome\" class=\"outcome-{_e(rep.outcome)}\">{_e(rep.outcome)}"
             + (f": {_e(rep.reason)}" if rep.reason else "") + "</dd>"
             f"<dt>plan</dt><dd>{_e(', '.join(rep.plan))} (policy {_e(rep.policy)}, autonomy {_e(rep.autonomy)}, seed {_e(rep.seed)})</dd>"
             f"<dt>recordings</dt><dd>{rep.auscultations} in {len(rep.regions)} regions, exam time {rep.sim_time_s:.1f} s</dd>"
             "</dl>")
    if rep.alarm:
        o.append(f'<p class="alarm" id="alarm">ALARM: {_e(rep.alarm)}</p>')
    if rep.note:
        o.append(f'<p class="note">{_e(rep.note)}</p>')

    o.append("<h2>Body outline</h2>")
    thr = "" if rep.threshold is None else f" (adequate from {rep.threshold:.2f})"
    o.append(f'<div class="legend"><span>quality 0</span><span class="bar"></span><span>1{_e(thr)}</span>'
             '<span>&#9675; chosen location, + landmark, dots: scanned candidates</span></div>')
    o.append(body_svg(rep))

    o.append("<h2>Regions</h2>")
    for r in rep.regions:
        rid = _rid(r)
        best = r.best
        status = (f"done ({r.reason})" if r.done else "not finished")
        o.append(f'<section class="region" id="region-{rid}" data-region="{_e(r.key)}">'
                 f"<h3>{_e(r.region)} <small>({_e(r.side)}, {_e(r.structure)}): {_e(status)}</small></h3>")
        if best is not None and best.audio is not None:
            a = best.audio
            x = np.asarray(a.samples)
            sr = int(a.sample_rate)
            dur = len(x) / sr if sr > 0 else 0.0
            px, psr = playback(x, sr)
            held = best.held
            held_s = "-" if held is None else f"{held[1]:.1f} N (range {held[0]:.1f}-{held[2]:.1f} N, {best.held_samples} samples)"
            o.append(f"<p>best recording: attempt {best.attempt}, quality <b class=\"q\">{_f(best.quality)}</b>"
                     + (f" [{_e(', '.join(best.flags))}]" if best.flags else "")
                     + f", force held {_e(held_s)}, press reached {_f(best.press_force_n, '{:.1f} N')}; "
                     f"{dur:.2f} s at {sr} Hz" + (f" (played at {psr} Hz, upsampled)" if psr != sr else "") + "</p>")
            wav = base64.b64encode(wav_bytes(px, psr)).decode()
            o.append(f'<audio controls preload="auto" data-region="{rid}" data-seconds="{dur:.3f}" '
                     f'data-rate="{sr}" data-playback-rate="{psr}" src="data:audio/wav;base64,{wav}"></audio>')
            o.append(waveform_svg(x, rid))
            png = base64.b64encode(spectrogram_png(x, sr)).decode()
            o.append(f'<img class="spec" alt="spectrogram of {_e(r.region)}" src="data:image/png;base64,{png}">'
                     f'<div class="axislabel"><span>0 s</span><span>spectrogram, 0-{sr // 2} Hz '
                     f'(bottom to top), 70 dB range</span><span>{dur:.1f} s</span></div>')
        else:
            o.append("<p>no recording</p>")
        if not r.attempts:
            o.append("<p>no attempt: the exam did not reach this region</p></section>")
            continue
        o.append("<table><tr><th>attempt</th><th>time</th><th class=num>quality</th><th>flags</th>"
                 "<th class=num>press force</th><th>press end</th><th class=num>force held (mean)</th><th>note</th></tr>")
        for at in r.attempts:
            held = at.held
            sw = f'<span class="swatch" style="background:{quality_color(at.quality, rep.threshold)}"></span>'
            o.append(f"<tr><td>{sw}{at.attempt}{' (best)' if at is best else ''}</td><td>{_t(at.t_ns)}</td>"
                     f"<td class=num>{_f(at.quality)}</td><td>{_e(', '.join(at.flags))}</td>"
                     f"<td class=num>{_f(at.press_force_n, '{:.1f} N')}</td><td>{_e(at.press_reason)}</td>"
                     f"<td class=num>{'-' if held is None else f'{held[1]:.1f} N'}</td>"
                     f"<td>{_e(at.skipped and 'skipped: ' + at.skipped)}</td></tr>")
        o.append("</table></section>")

    o.append("<h2>Aborts, faults and warnings</h2>")
    if rep.incidents:
        o.append('<table id="incidents"><tr><th>time</th><th>what</th><th>detail</th><th>cause</th></tr>')
        for inc in rep.incidents:
            o.append(f'<tr class="sev-{_e(inc.severity)}"><td>{_t(inc.t_ns)} <small>seq {inc.seq}</small></td>'
                     f"<td>{_e(inc.kind)}</td><td>{_e(inc.text)}</td><td><small>{_e(inc.cause)}</small></td></tr>")
        o.append("</table>")
    else:
        o.append('<p id="incidents">none</p>')

    o.append("<h2>Operator actions</h2>")
    if rep.operator:
        o.append('<table id="operator"><tr><th>time</th><th>who</th><th>action</th></tr>')
        for seq, t, who, what in rep.operator:
            o.append(f"<tr><td>{_t(t)} <small>seq {seq}</small></td><td>{_e(who)}</td><td>{_e(what)}</td></tr>")
        o.append("</table>")
    else:
        o.append('<p id="operator">none logged</p>')

    o.append(f"<footer>Built from the session log alone by auscultate report{' ' + _e(rep.software) if rep.software else ''}: "
             f"{_e(Path(rep.log).name)}, {rep.events} events, sha256 {_e(rep.log_sha256)}. Times are the exam's clock "
             f"from its start.</footer><script>{_JS}</script></body></html>")
    return "\n".join(o)


def write_report(log: Path, out: Path | None = None) -> tuple[Path, SessionReport]:
    """Read ``log`` and write its report to ``out`` (default: ``report.html`` beside the log)."""
    log = Path(log)
    rr = ReadReport(log)
    events = read_log(log, rr)
    if not events:
        raise LogError(f"{log} holds no events, nothing to report" + (f" ({rr.note})" if rr.note else ""))
    rep = build_report(events, rr.metadata, log, note=rr.note if rr.recovered else "")
    dest = Path(out) if out is not None else log.with_name("report.html")
    dest.write_text(render_html(rep), encoding="utf-8")
    return dest, rep

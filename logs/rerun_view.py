"""The Rerun view of an exam: how each event is drawn, and the recording built from a log.

MCAP is the record; a ``.rrd`` is a derived view. One mapping (:class:`RerunMapper`) serves the live
sink (:class:`auscultate.logs.rerun_sink.RerunSink`, fed by the exam's ``emit`` hook) and the offline
build from a log (:func:`build_recording`, for ``auscultate view``).

Recording: an explicit ``rr.RecordingStream("auscultate", recording_id=session_id)`` (no global
recording) whose start time is the session's start in UTC from the log's metadata (``session.start_utc``,
read once from the wall clock when the exam started, live and rebuilt alike), two timelines -- ``seq`` (sequence, the event's ``seq``) and ``sim_time`` (duration, the
event's ``t_ns`` from the exam's injected clock). Rerun's own wall-clock timelines (``log_time``,
``log_tick``) are switched off, so nothing here reads the wall clock.

Entity paths (``{side}`` is ``front``/``back``, ``{phase}`` is ``{side}_{structure}``, names are
sanitised to ``[A-Za-z0-9_-]``):

==========================================  ======================================================
``world/scan/{side}``                       PointCloud: the depth scan (Points3D)
``world/landmarks/{side}``                  Registration: landmarks, labelled (Points3D)
``world/body/{side}``                       Registration: registered body frame (Transform3D + axes)
``world/plan/{phase}/map``                  RegionPlan: candidates coloured by the prior; then each
                                            Posterior recolours them by the posterior mean
``world/plan/{phase}/regions``              RegionPlan: region centroids with labels
``world/chosen``                            LocationSelected: the chosen point, labelled
``world/observed/{phase}``                  QualityEstimated: every observed point so far, coloured
                                            by its estimated quality
``world/approach/pose``                     ApproachPlanned: the approach pose (Transform3D + axes)
``world/approach/arrow``                    ApproachPlanned: approach -> contact (Arrows3D; green if
                                            reachable, red if not)
``world/tool``                              MoveResult / PressResult / Stopped: reached tool pose
``coronal/{phase}/{prior,mean,std}/map``    prior, posterior mean and posterior std over the
                                            candidates in the coronal plane (Points2D, y flipped so
                                            that the head is up)
``coronal/{phase}/regions``                 region outlines (enclosing circle) and labels
``coronal/{phase}/landmarks``               landmark projections
``coronal/{phase}/observed``                QualityEstimated: observed candidates so far (green, as
                                            in the paper's Fig. 9)
``bo/{phase}/theta``                        Posterior: MAP latent theta = (t_x, t_y, c), 3 series
``bo/{phase}/acquisition``                  LocationSelected: acquisition value of the choice
``press/force``, ``press/depth``            PressResult: trace (N, mm) in ``sim_time`` (starts at
                                            ``t_ns - duration_s``), one row per trace sample
``press/peak_force``                        PressResult: final force, one row per press
``audio/clip``                              Audio: the recording as a WAV asset (AudioView plays it)
``audio/waveform``                          Audio: min/max envelope, decimated to ``ENVELOPE_HZ``,
                                            in ``sim_time`` (starts at ``t_ns - len/rate``)
``audio/spectrogram``                       Audio: log-magnitude spectrogram image, one per recording
``quality/{phase}/{region}``                QualityEstimated: quality per attempt
``arm/wrench_force``                        ArmState: |F| at the tool
``arm/force_history/{min,max,mean}``        WrenchHistory: the force magnitude held through each
                                            press, recording and retract, per 20 ms block (min, max
                                            and mean of the block's samples), in ``sim_time``
``state/machine``                           Transition: StateChange (state timeline view)
``log/state``                               Transition: text line
``log/quality``                             QualityEstimated: text line (region, attempt, flags)
``log/events``                              Note, DeviceFault, SafetyAction, ExamAborted, ExamStarted,
                                            ExamDone, RegionDone, AttemptSkipped, TriggerRejected,
                                            operator inputs, device identities (TextLog + level)
==========================================  ======================================================

Requests (commands) are not drawn: their effect is drawn from the replies.
"""


from __future__ import annotations

import re
import sys
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from auscultate.logs.codec import Event, Message
from auscultate.logs.messages import (
    AbortRequest,
    ApproachPlanned,
    ArmState,
    AttemptSkipped,
    Audio,
    ConfirmPress,
    DeviceFault,
    DeviceIdentity,
    ExamAborted,
    ExamDone,
    ExamStarted,
    LocationSelected,
    MoveResult,
    Note,
    PauseRequest,
    PointCloud,
    Posterior,
    PressResult,
    QualityEstimated,
    RegionDone,
    RegionPlan,
    Registration,
    ReviewDecision,
    SafetyAction,
    Stopped,
    Transition,
    TriggerRejected,
    WrenchHistory,
)
from auscultate.logs.provenance import parse_iso_utc
from auscultate.logs.signals import audio_envelope, colormap, spectrogram_image, wav_bytes
from auscultate.logs.vocabulary import Phase

__all__ = [
    "APPLICATION_ID",
    "DEFAULT_PHASES",
    "RecordingSummary",
    "RerunMapper",
    "RerunSinkConfigError",
    "RerunSinkError",
    "blueprint",
    "build_recording",
    "new_stream",
    "phase_name",
    "spawn_viewer",
]

APPLICATION_ID = "auscultate"
DEFAULT_PHASES: tuple[str, ...] = ("front:heart", "front:lung", "back:lung")
"""The paper's exam plan; the blueprint gets one coronal tab per phase."""


class RerunSinkError(RuntimeError):
    """The Rerun backend failed (raised only by a ``strict`` sink; otherwise reported once)."""


class RerunSinkConfigError(ValueError):
    """The sink was configured wrongly (unknown mode, missing path or url, empty log)."""


_SEG = re.compile(r"[^A-Za-z0-9_\-]")


def _seg(name: str) -> str:
    """An entity-path segment: every character outside ``[A-Za-z0-9_-]`` becomes ``_``."""
    return _SEG.sub("_", name) or "_"


def phase_name(side: str, structure: str) -> str:
    """``front`` + ``heart`` -> ``front_heart`` (the ``{phase}`` segment of the entity paths)."""
    return f"{_seg(side)}_{_seg(structure)}"


def _quat_xyzw(pose: Sequence[float]) -> rr.Quaternion:
    return rr.Quaternion(xyzw=[float(pose[3]), float(pose[4]), float(pose[5]), float(pose[6])])


def _pose_transform(pose: Sequence[float]) -> rr.Transform3D:
    return rr.Transform3D(translation=[float(x) for x in pose[:3]], quaternion=_quat_xyzw(pose))


def _tool_z(pose: Sequence[float]) -> np.ndarray:
    """The tool z axis (third column of R(q)) of a pose ``(x, y, z, qx, qy, qz, qw)``.

    R(q) e_z = (2(xz + wy), 2(yz - wx), 1 - 2(x^2 + y^2)) for a unit quaternion.
    """
    x, y, z, w = (float(pose[3]), float(pose[4]), float(pose[5]), float(pose[6]))
    n = np.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])



# ---------------------------------------------------------------------------------------- blueprint
def blueprint(phases: Sequence[str] | None = None) -> rrb.Blueprint:
    """The auditor's layout: the exam at a glance.

    Left: the 3D scene (scan, registered body frames, landmarks, candidates coloured by prior then
    posterior mean, chosen and observed points, approach poses, tool). Middle: one tab per phase
    (``"side:structure"``, default :data:`DEFAULT_PHASES`) with the coronal prior / posterior mean /
    posterior std maps side by side, above the audio (player, waveform, spectrogram). Right: the state
    timeline, force trace (and wrench), quality per attempt, the BO latent theta and acquisition
    values, and the text log. The time panel starts on
    ``sim_time``.
    """
    ph = tuple(phases) if phases else DEFAULT_PHASES
    tabs: list[rrb.Container] = []
    for p in ph:
        phase = Phase.parse(p)
        name = phase_name(phase.side, phase.structure)
        origin = f"/coronal/{name}"
        shared = ["+ $origin/regions/**", "+ $origin/landmarks/**", "+ $origin/observed/**"]
        tabs.append(
            rrb.Horizontal(
                *(
                    rrb.Spatial2DView(origin=origin, contents=[f"+ $origin/{m}/**", *shared], name=f"{p} {m}")
                    for m in ("prior", "mean", "std")
                ),
                name=p,
            )
        )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="exam scene"),
            rrb.Vertical(
                rrb.Tabs(*tabs),
                rrb.AudioView(origin="/audio/clip", name="audio"),
                rrb.TimeSeriesView(origin="/audio/waveform", name="waveform (min/max envelope)"),
                rrb.Spatial2DView(origin="/audio/spectrogram", name="spectrogram (log magnitude)"),
                row_shares=[3, 1, 1, 2],
            ),
            rrb.Vertical(
                rrb.StateTimelineView(origin="/state", name="machine state"),
                rrb.TimeSeriesView(
                    origin="/", contents=["+ /press/**", "+ /arm/**"], name="press: force (N), depth (mm)"
                ),
                rrb.TimeSeriesView(origin="/quality", name="quality per attempt"),
                rrb.TimeSeriesView(origin="/bo", name="BO: theta, acquisition"),
                rrb.TextLogView(origin="/log", name="log"),
                row_shares=[1, 2, 2, 1, 2],
            ),
            column_shares=[3, 3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=False,
    )



# -------------------------------------------------------------------------------------------- mapper
@dataclass(frozen=True)
class RecordingSummary:
    """What a recording holds: rows logged per entity path (temporal and static) and what was skipped."""

    session_id: str
    events: int
    rows: dict[str, int]
    static_rows: dict[str, int]
    skipped: dict[str, int]
    path: Path | None = None

    @property
    def total_rows(self) -> int:
        return sum(self.rows.values())


_LEVELS = {
    "debug": rr.TextLogLevel.DEBUG,
    "info": rr.TextLogLevel.INFO,
    "warning": rr.TextLogLevel.WARN,
    "error": rr.TextLogLevel.ERROR,
}
_GREEN = (40, 200, 60)
_RED = (230, 50, 50)


@dataclass
class _Phase:
    plan: RegionPlan
    std_scale: float | None = None
    observed_xyz: list[tuple[float, float, float]] = field(default_factory=list)
    observed_q: list[float] = field(default_factory=list)
    observed_idx: list[int] = field(default_factory=list)


class RerunMapper:
    """Turns events into Rerun rows on one recording stream; keeps the little state the views need."""

    def __init__(self, rec: rr.RecordingStream, blueprint_phases: tuple[str, ...] = DEFAULT_PHASES) -> None:
        self.rec = rec
        self.blueprint_phases = blueprint_phases
        self.rows: Counter[str] = Counter()
        self.static_rows: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.events = 0
        self.phases: dict[str, _Phase] = {}
        self.states: list[str] = []
        self._static_done: set[str] = set()
        self._handlers: dict[type[Message], Callable[[Event, Any], None]] = {
            PointCloud: self._point_cloud,
            Registration: self._registration,
            RegionPlan: self._plan,
            Posterior: self._posterior,
            LocationSelected: self._selected,
            ApproachPlanned: self._approach,
            PressResult: self._press,
            Audio: self._audio,
            QualityEstimated: self._quality,
            Transition: self._transition,
            MoveResult: self._tool,
            Stopped: self._tool,
            ArmState: self._arm_state,
            WrenchHistory: self._history,
        }

    # ---------------------------------------------------------------------------------- plumbing
    def _log(self, path: str, *arch: Any) -> None:
        self.rec.log(path, *arch)
        self.rows[path] += 1

    def _static(self, path: str, *arch: Any) -> None:
        if path in self._static_done:
            return
        self.rec.log(path, *arch, static=True)
        self._static_done.add(path)
        self.static_rows[path] += 1

    def _columns(self, path: str, t0_ns: int, t_off_s: np.ndarray, seq: int, columns: Any) -> None:
        """``len(t_off_s)`` rows at ``sim_time = t0 + t_off`` (all at ``seq``)."""
        n = len(t_off_s)
        if n == 0:
            return
        t_ns = (int(t0_ns) + np.round(np.asarray(t_off_s, dtype=np.float64) * 1e9)).astype(np.int64)
        self.rec.send_columns(
            path,
            indexes=[
                rr.TimeColumn("seq", sequence=np.full(n, seq, dtype=np.int64)),
                rr.TimeColumn("sim_time", duration=t_ns.astype("timedelta64[ns]")),
            ],
            columns=columns,
        )
        self.rows[path] += n

    def _text(self, path: str, text: str, level: rr.TextLogLevel | str) -> None:
        self._log(path, rr.TextLog(text, level=level))

    def apply(self, ev: Event) -> None:
        self.events += 1
        self.rec.set_time("seq", sequence=ev.seq)
        self.rec.set_time("sim_time", duration=np.timedelta64(int(ev.t_ns), "ns"))
        msg = ev.payload
        handler = self._handlers.get(type(msg))
        if handler is not None:
            handler(ev, msg)
            return
        if isinstance(msg, ExamStarted) and msg.plan and tuple(msg.plan) != self.blueprint_phases:
            # The exam's own plan decides the coronal tabs; re-send the layout once it is known.
            self.blueprint_phases = tuple(msg.plan)
            self.rec.send_blueprint(blueprint(self.blueprint_phases))
        line = self._event_line(msg)
        if line is None:
            self.skipped[msg.TYPE] += 1
            return
        self._text("log/events", *line)

    # ---------------------------------------------------------------------------------- text lines
    @staticmethod
    def _event_line(m: Message) -> tuple[str, rr.TextLogLevel | str] | None:
        L = rr.TextLogLevel
        if isinstance(m, Note):
            return m.text, _LEVELS.get(m.level, L.INFO)
        if isinstance(m, DeviceFault):
            return f"device fault: {m.device} {m.kind}: {m.detail}" + (
                f" (request {m.request})" if m.request else ""
            ), L.ERROR
        if isinstance(m, SafetyAction):
            return f"safety {m.action}: {m.detail}" + (f" (request {m.request})" if m.request else ""), L.WARN
        if isinstance(m, ExamAborted):
            return (
                f"exam ABORTED in {m.state}: {m.reason} (stethoscope off: {m.stethoscope_off}, "
                f"homed: {m.homed})" + (f"; {m.alarm}" if m.alarm else "")
            ), L.CRITICAL
        if isinstance(m, ExamStarted):
            return (
                f"exam started: patient {m.patient}, seed {m.seed}, autonomy {m.autonomy}, "
                f"policy {m.policy}, "
                f"plan {', '.join(m.plan)}, config {m.config_sha256[:12]}"
            ), L.INFO
        if isinstance(m, ExamDone):
            return (
                f"exam done: {m.regions} regions, {m.auscultations} auscultations, {m.sim_time_s:.1f} s",
                L.INFO,
            )
        if isinstance(m, RegionDone):
            best = "none" if m.best_quality is None else f"{m.best_quality:.3f} at #{m.best_index}"
            return (
                f"region {m.side}:{m.structure}:{m.region} done ({m.reason}) after {m.attempts} attempts, "
                f"best {best}",
                L.INFO,
            )
        if isinstance(m, TriggerRejected):
            return f"trigger {m.trigger!r} rejected in {m.state}: {m.error}", L.WARN
        if isinstance(m, ReviewDecision):
            return f"review {m.side}: {m.decision} by {m.operator}", L.INFO
        if isinstance(m, AbortRequest):
            return f"abort requested by {m.operator}: {m.reason}", L.WARN
        if isinstance(m, PauseRequest):
            return f"{'paused' if m.paused else 'resumed'} by {m.operator}", L.INFO
        if isinstance(m, ConfirmPress):
            return f"press {'confirmed' if m.accept else 'skipped'} by {m.operator}", L.INFO
        if isinstance(m, DeviceIdentity):
            return f"device {m.device}: {m.implementation} {m.device_id} {m.detail}".rstrip(), L.DEBUG
        if isinstance(m, AttemptSkipped):
            return f"attempt skipped: {m.region} #{m.attempt} (candidate {m.index}): {m.reason}", L.WARN
        return None

    # ---------------------------------------------------------------------------------- handlers
    def _point_cloud(self, ev: Event, m: PointCloud) -> None:
        pts = np.asarray(m.points, dtype=np.float32).reshape(-1, 3)
        z = pts[:, 2] if len(pts) else np.zeros(0, dtype=np.float32)
        lo, hi = (float(z.min()), float(z.max())) if len(z) else (0.0, 1.0)
        self._log(f"world/scan/{_seg(m.side)}", rr.Points3D(pts, radii=0.002, colors=colormap(z, lo, hi)))

    def _registration(self, ev: Event, m: Registration) -> None:
        side = _seg(m.side)
        names = sorted(m.landmarks)
        pos = np.array([m.landmarks[k] for k in names], dtype=np.float64).reshape(-1, 3)
        color = _GREEN if m.verdict == "good" else (240, 170, 30)
        self._log(
            f"world/landmarks/{side}",
            rr.Points3D(pos, radii=0.008, colors=color, labels=names, show_labels=True),
        )
        T = np.asarray(m.body_frame, dtype=np.float64).reshape(4, 4)
        self._log(
            f"world/body/{side}",
            rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
            rr.TransformAxes3D(0.15),
        )
        reasons = f" ({'; '.join(m.reasons)})" if m.reasons else ""
        self._text(
            "log/events",
            f"registration {m.side} [{m.source}] {m.verdict}: fitness {m.fitness:.3f}, "
            f"residual {m.residual_m * 1000:.1f} mm, reference {m.reference}{reasons}",
            rr.TextLogLevel.INFO if m.verdict == "good" else rr.TextLogLevel.WARN,
        )

    def _plan(self, ev: Event, m: RegionPlan) -> None:
        ph = phase_name(m.side, m.structure)
        self.phases[ph] = _Phase(plan=m)
        pts = np.asarray(m.points, dtype=np.float64).reshape(-1, 3)
        xy = np.asarray(m.xy, dtype=np.float64).reshape(-1, 2) * np.array([1.0, -1.0])
        prior = np.asarray(m.prior, dtype=np.float64).ravel()
        col = colormap(prior, 0.0, 1.0)
        self._log(f"world/plan/{ph}/map", rr.Points3D(pts, radii=0.003, colors=col))
        self._log(f"coronal/{ph}/prior/map", rr.Points2D(xy, radii=0.004, colors=col))
        cent3, cent2, strips, labels = [], [], [], []
        ang = np.linspace(0.0, 2 * np.pi, 49)
        for name, idx in zip(m.region_names, m.region_indices, strict=False):
            ii = np.asarray(idx, dtype=np.int64)
            ii = ii[(ii >= 0) & (ii < len(pts))]
            if len(ii) == 0:
                continue
            c3 = pts[ii].mean(axis=0)
            c2 = xy[ii].mean(axis=0)
            r = float(np.max(np.linalg.norm(xy[ii] - c2, axis=1))) if len(ii) > 1 else 0.01
            cent3.append(c3)
            cent2.append(c2)
            strips.append(np.stack([c2[0] + r * np.cos(ang), c2[1] + r * np.sin(ang)], axis=1))
            labels.append(name)
        if labels:
            self._log(
                f"world/plan/{ph}/regions",
                rr.Points3D(np.array(cent3), radii=0.004, labels=labels, show_labels=True),
            )
            self._log(
                f"coronal/{ph}/regions",
                rr.LineStrips2D(
                    strips, radii=0.0015, colors=(255, 255, 255), labels=labels, show_labels=True
                ),
            )
        if m.landmarks_xy:
            lxy = np.asarray(m.landmarks_xy, dtype=np.float64).reshape(-1, 2) * np.array([1.0, -1.0])
            self._log(f"coronal/{ph}/landmarks", rr.Points2D(lxy, radii=0.006, colors=(255, 80, 200)))
        self._text(
            "log/events",
            f"plan {m.side}:{m.structure}: {len(pts)} candidates, regions {', '.join(m.region_names)}",
            rr.TextLogLevel.INFO,
        )

    def _posterior(self, ev: Event, m: Posterior) -> None:
        ph = phase_name(m.side, m.structure)
        mean = np.asarray(m.mean, dtype=np.float64).ravel()
        std = np.asarray(m.std, dtype=np.float64).ravel()
        st = self.phases.get(ph)
        self._static(f"bo/{ph}/theta", rr.SeriesLines(names=["t_x (m)", "t_y (m)", "c"]))
        self._log(f"bo/{ph}/theta", rr.Scalars([float(v) for v in m.theta]))
        if st is None or len(st.plan.xy) != len(mean):
            self._text(
                "log/events",
                f"posterior {ph}: no matching plan ({len(mean)} values); map not drawn",
                rr.TextLogLevel.WARN,
            )
            return
        if st.std_scale is None:
            finite = std[np.isfinite(std)]
            st.std_scale = float(finite.max()) if len(finite) and finite.max() > 0 else 1.0
        xy = np.asarray(st.plan.xy, dtype=np.float64).reshape(-1, 2) * np.array([1.0, -1.0])
        mcol = colormap(mean, 0.0, 1.0)
        self._log(
            f"world/plan/{ph}/map",
            rr.Points3D(np.asarray(st.plan.points).reshape(-1, 3), radii=0.003, colors=mcol),
        )
        self._log(f"coronal/{ph}/mean/map", rr.Points2D(xy, radii=0.004, colors=mcol))
        self._log(
            f"coronal/{ph}/std/map", rr.Points2D(xy, radii=0.004, colors=colormap(std, 0.0, st.std_scale))
        )

    def _selected(self, ev: Event, m: LocationSelected) -> None:
        ph = phase_name(m.side, m.structure)
        self._log(
            "world/chosen",
            rr.Points3D(
                [m.point],
                radii=0.01,
                colors=(255, 140, 0),
                labels=[f"{m.region} #{m.attempt}"],
                show_labels=True,
            ),
        )
        self._static(f"bo/{ph}/acquisition", rr.SeriesPoints(names=["acquisition"], markers=["circle"]))
        self._log(f"bo/{ph}/acquisition", rr.Scalars([float(m.value)]))

    def _approach(self, ev: Event, m: ApproachPlanned) -> None:
        self._log("world/approach/pose", _pose_transform(m.approach_pose), rr.TransformAxes3D(0.05))
        a = np.asarray(m.approach_pose[:3], dtype=np.float64)
        c = np.asarray(m.contact_pose[:3], dtype=np.float64)
        self._log(
            "world/approach/arrow",
            rr.Arrows3D(
                origins=[a],
                vectors=[c - a],
                radii=0.002,
                colors=_GREEN if m.reachable else _RED,
                labels=[f"{m.region} #{m.attempt}"],
            ),
        )
        if not m.reachable:
            self._text(
                "log/events",
                f"approach {m.region} #{m.attempt} unreachable: {m.detail}",
                rr.TextLogLevel.WARN,
            )

    def _tool(self, ev: Event, m: MoveResult | Stopped) -> None:
        self._log("world/tool", _pose_transform(m.pose), rr.TransformAxes3D(0.08))

    def _press(self, ev: Event, m: PressResult) -> None:
        self._tool(ev, m)  # type: ignore[arg-type]
        t0 = max(0, int(ev.t_ns) - int(round(m.duration_s * 1e9)))
        tt = np.asarray(m.trace_t, dtype=np.float64).ravel()
        n = min(len(tt), len(m.trace_force), len(m.trace_depth))
        self._static("press/force", rr.SeriesLines(names=["force (N)"], colors=[(230, 80, 40)]))
        self._static("press/depth", rr.SeriesLines(names=["depth (mm)"], colors=[(60, 140, 230)]))
        self._columns(
            "press/force",
            t0,
            tt[:n],
            ev.seq,
            rr.Scalars.columns(scalars=np.asarray(m.trace_force, dtype=np.float64)[:n]),
        )
        self._columns(
            "press/depth",
            t0,
            tt[:n],
            ev.seq,
            rr.Scalars.columns(scalars=1e3 * np.asarray(m.trace_depth, dtype=np.float64)[:n]),
        )
        self._static("press/peak_force", rr.SeriesPoints(names=["final force (N)"], markers=["diamond"]))
        self._log("press/peak_force", rr.Scalars([float(m.force_n)]))
        if m.reason != "reached":
            self._text(
                "log/events",
                f"press ended: {m.reason} (force {m.force_n:.2f} N, travel {m.travel_m * 1000:.1f} mm)",
                rr.TextLogLevel.WARN,
            )

    def _audio(self, ev: Event, m: Audio) -> None:
        x = np.asarray(m.samples, dtype=np.float32).ravel()
        sr = int(m.sample_rate)
        if sr <= 0:
            self._text(
                "log/events",
                f"audio from {m.device_id} has sample rate {sr}; not drawn",
                rr.TextLogLevel.WARN,
            )
            return
        t0 = max(0, int(ev.t_ns) - int(round(len(x) / sr * 1e9)))
        # The clip starts playing where it was logged: at the start of the recording in sim_time.
        self.rec.set_time("sim_time", duration=np.timedelta64(t0, "ns"))
        self._log("audio/clip", rr.AssetAudio(contents=wav_bytes(x, sr), media_type="audio/wav"))
        self.rec.set_time("sim_time", duration=np.timedelta64(int(ev.t_ns), "ns"))
        toff, mm = audio_envelope(x, sr)
        self._static(
            "audio/waveform", rr.SeriesLines(names=["min", "max"], colors=[(120, 120, 220), (120, 120, 220)])
        )
        self._columns("audio/waveform", t0, toff, ev.seq, rr.Scalars.columns(scalars=mm))
        self._log("audio/spectrogram", rr.Image(spectrogram_image(x, sr)))

    def _quality(self, ev: Event, m: QualityEstimated) -> None:
        side = m.side
        ph = phase_name(side, m.structure)
        path = f"quality/{ph}/{_seg(m.region)}"
        self._static(
            path,
            rr.SeriesPoints(
                names=[f"{side}:{m.structure}:{m.region}"], markers=["circle"], marker_sizes=[4.0]
            ),
        )
        self._log(path, rr.Scalars([float(m.quality)]))
        flags = f" flags {', '.join(m.flags)}" if m.flags else ""
        self._text(
            "log/quality",
            f"{side}:{m.structure}:{m.region} attempt {m.attempt} (#{m.index}): "
            f"quality {m.quality:.3f}{flags}",
            rr.TextLogLevel.WARN if m.flags else rr.TextLogLevel.INFO,
        )
        st = self.phases.get(ph)
        if st is not None and 0 <= m.index < len(st.plan.points):
            x, y, z = (float(v) for v in np.asarray(st.plan.points)[m.index])
            st.observed_xyz.append((x, y, z))
            st.observed_q.append(float(m.quality))
            st.observed_idx.append(int(m.index))
            self._log(
                f"world/observed/{ph}",
                rr.Points3D(
                    np.array(st.observed_xyz), radii=0.008, colors=colormap(np.array(st.observed_q), 0.0, 1.0)
                ),
            )
            xy = np.asarray(st.plan.xy, dtype=np.float64).reshape(-1, 2)[st.observed_idx] * np.array(
                [1.0, -1.0]
            )
            self._log(f"coronal/{ph}/observed", rr.Points2D(xy, radii=0.006, colors=_GREEN))

    def _transition(self, ev: Event, m: Transition) -> None:
        if m.dest not in self.states:
            self.states.append(m.dest)
        self._log("state/machine", rr.StateChange(state=m.dest))
        phase = f" [{m.phase}]" if m.phase else ""
        self._text(
            "log/state",
            f"{m.source} --{m.trigger}--> {m.dest}{phase}",
            rr.TextLogLevel.WARN if m.dest.lower().startswith("abort") else rr.TextLogLevel.DEBUG,
        )

    def _arm_state(self, ev: Event, m: ArmState) -> None:
        self._log(
            "arm/wrench_force",
            rr.Scalars([float(np.linalg.norm(np.asarray(m.wrench[:3], dtype=np.float64)))]),
        )

    def _history(self, ev: Event, m: WrenchHistory) -> None:
        t = np.asarray(m.t_s, dtype=np.float64).ravel()
        k = min(len(t), len(m.force_min), len(m.force_max), len(m.force_mean))
        colors = {"min": (90, 170, 90), "max": (200, 40, 40), "mean": (40, 40, 40)}
        for name, arr in (("min", m.force_min), ("max", m.force_max), ("mean", m.force_mean)):
            path = f"arm/force_history/{name}"
            self._static(path, rr.SeriesLines(names=[f"|F| {name} per block (N)"], colors=[colors[name]]))
            self._columns(path, 0, t[:k], ev.seq, rr.Scalars.columns(scalars=np.asarray(arr, np.float64)[:k]))
        self._text(
            "log/events",
            f"force history of the {m.phase}: {m.samples} samples, peak {m.peak_n:.2f} N",
            rr.TextLogLevel.DEBUG,
        )

    def summary(self, session_id: str, path: Path | None) -> RecordingSummary:
        return RecordingSummary(
            session_id=session_id,
            events=self.events,
            rows=dict(self.rows),
            static_rows=dict(self.static_rows),
            skipped=dict(self.skipped),
            path=path,
        )


def _viewer_path() -> str | None:
    """The ``rerun`` viewer installed beside this interpreter (a venv's ``bin/``), else ``None`` (PATH)."""
    exe = Path(sys.executable).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    return str(exe) if exe.exists() else None


def spawn_viewer(rec: rr.RecordingStream, bp: rrb.Blueprint | None, connect: bool = True) -> None:
    """Start a viewer and stream ``rec`` to it; a typed, one-line error when there is none to start."""
    try:
        rr.spawn(executable_path=_viewer_path(), connect=connect, default_blueprint=bp, recording=rec)
    except Exception as e:  # noqa: BLE001 - Rerun raises RuntimeError with install instructions
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RerunSinkError(
            f"could not start the Rerun viewer ({first}); write the recording to a file instead (--save FILE.rrd)"
        ) from None


def new_stream(session_id: str, start_utc: str | None = None) -> rr.RecordingStream:
    """Explicit stream, no wall-clock timelines (``log_time``/``log_tick``) and no default recording;
    its start time is ``start_utc`` (the log's ``session.start_utc``) when given."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=session_id)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    t = parse_iso_utc(start_utc) if start_utc else None
    if t is not None:
        rec.send_recording_start_time_nanos(int(t.timestamp()) * 1_000_000_000 + t.microsecond * 1000)
    return rec



# ------------------------------------------------------------------------------------------- offline
def build_recording(
    events: Iterable[Event], *, save: Path | None, spawn: bool = False, start_utc: str | None = None
) -> RecordingSummary:
    """The recording of a logged session (``auscultate view``): the same mapping as the live sink.

    ``save`` writes an ``.rrd`` there; ``spawn`` opens a viewer; with neither, the recording is built
    in memory (useful to count). The recording id is the session id of the first event, its start time
    ``start_utc`` (the log's ``session.start_utc``, as the live sink had it). Returns rows
    per entity path. Raises :class:`RerunSinkConfigError` for an empty log and
    :class:`RerunSinkError` when ``spawn`` finds no viewer to start or the recording cannot be
    delivered (a viewer that cannot open a window, headless, never takes it).
    """
    it: Iterator[Event] = iter(events)
    first = next(it, None)
    if first is None:
        raise RerunSinkConfigError("the log holds no events: nothing to view (is it the right file?)")
    rec = new_stream(first.session_id, start_utc)
    phases: tuple[str, ...] = DEFAULT_PHASES
    if isinstance(first.payload, ExamStarted) and first.payload.plan:
        phases = tuple(first.payload.plan)
    bp = blueprint(phases)
    if save is not None:
        save = Path(save)
        save.parent.mkdir(parents=True, exist_ok=True)
    if save is not None and spawn:
        spawn_viewer(rec, None, connect=False)
        rec.set_sinks(rr.FileSink(str(save)), rr.GrpcSink(), default_blueprint=bp)
    elif save is not None:
        rec.save(save, default_blueprint=bp)
    elif spawn:
        spawn_viewer(rec, bp)
    else:
        rec.memory_recording()
    mapper = RerunMapper(rec, blueprint_phases=phases)
    flush_error: str | None = None
    try:
        mapper.apply(first)
        for ev in it:
            mapper.apply(ev)
    finally:
        try:
            rec.flush(timeout_sec=60.0)
        except Exception as e:  # noqa: BLE001 - reported below as a typed error
            flush_error = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        rec.disconnect()
    if flush_error is not None:
        where = (
            f"the viewer{' and ' + str(save) if save is not None else ''}" if spawn else str(save or "memory")
        )
        raise RerunSinkError(
            f"the recording did not reach {where} ({flush_error})"
            + ("; write it to a file instead (--save FILE.rrd)" if spawn and save is None else "")
        )
    return mapper.summary(first.session_id, save)


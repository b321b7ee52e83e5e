"""Benchmark: ``auscultate view --save`` for a full-exam-sized log (target <= 10 s).

A synthetic but exam-shaped session (2 scans of 20k points, 3 phases x 4 regions, 30 recordings of
10 s at 4 kHz, press traces, posteriors, transitions, notes and a fault) is written to an MCAP file
with the project's session log (Foxglove views included). Timed in the same run:

* ``decode``   -- baseline: read and decode the log, no Rerun (what ``view`` must do anyway);
* ``view``     -- read and decode the log, then :func:`auscultate.logs.rerun_view.build_recording` with ``save``;
* ``map only`` -- ``build_recording`` on already-decoded events, saved (the Rerun part alone);
* ``foxglove`` -- :func:`auscultate.logs.foxglove.foxglove_views` over every event (the MCAP writer's extra cost);
* ``cold``     -- both of the above in a fresh interpreter (imports included), as the CLI runs them;
  the 10 s target is checked on the cold ``view --save``;
* live sink per event (mean and worst, per event type): how much a live ``RerunSink("save")`` adds to
  each ``emit`` of the exam.

Usage: ``python benchmarks/bench_view.py [--repeat N] [--audio-s 10] [--scan-points 20000] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from auscultate.logs.vocabulary import Phase, state_name
from auscultate.statemachine.machine import STATES as _MACHINE_STATES

_REPO = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from auscultate.logs.codec import Event, Message, decode_event, encode_event  # noqa: E402
from auscultate.logs.messages import (  # noqa: E402
    ApproachPlanned,
    ArmState,
    Audio,
    DeviceFault,
    ExamDone,
    ExamStarted,
    LocationSelected,
    MoveLinearRequest,
    MoveResult,
    Note,
    PointCloud,
    Posterior,
    PressRequest,
    PressResult,
    QualityEstimated,
    RecordRequest,
    RegionDone,
    RegionPlan,
    Registration,
    RetractRequest,
    ReviewDecision,
    SafetyAction,
    ScanRequest,
    Transition,
)

# ------------------------------------------------------------------------------- synthetic session
REGIONS: dict[tuple[str, str], dict[str, tuple[float, float]]] = {
    # coronal (x lateral, y up) coordinates in metres, origin at the sternal notch projection
    ("front", "heart"): {
        "aortic": (0.03, -0.06),
        "pulmonic": (-0.03, -0.06),
        "tricuspid": (-0.01, -0.13),
        "mitral": (-0.07, -0.15),
    },
    ("front", "lung"): {
        "upper_right": (0.06, -0.04),
        "upper_left": (-0.06, -0.04),
        "lower_right": (0.09, -0.16),
        "lower_left": (-0.09, -0.16),
    },
    ("back", "lung"): {
        "upper_right": (0.07, -0.06),
        "upper_left": (-0.07, -0.06),
        "lower_right": (0.08, -0.2),
        "lower_left": (-0.08, -0.2),
    },
}
STATES = tuple(s for s in _MACHINE_STATES if s != "Abort")


class _Log:
    """Envelope builder: strictly increasing ``seq`` and a simulated clock."""

    def __init__(self, session_id: str) -> None:
        self.sid = session_id
        self.seq = 0
        self.t_ns = 0
        self.events: list[Event] = []
        self.state = "Idle"

    def emit(self, msg: Message) -> None:
        self.seq += 1
        self.events.append(Event(self.sid, self.seq, self.t_ns, msg))

    def work(self, seconds: float) -> None:
        self.t_ns += int(round(seconds * 1e9))

    def go(self, trigger: str, dest: str, phase: str = "") -> None:
        self.emit(Transition(trigger=trigger, source=state_name(self.state), dest=state_name(dest), phase=phase))
        self.state = dest


def _surface(rng: np.random.Generator, side: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Points on a torso-like patch (base frame): x lateral, z up, y toward/away from the robot."""
    x = rng.uniform(-0.2, 0.2, n)
    z = rng.uniform(1.0, 1.5, n)
    sign = -1.0 if side == "front" else 1.0
    y0 = 0.55 if side == "front" else 0.80
    y = y0 + sign * (-0.06 * np.cos(np.pi * x / 0.4)) + rng.normal(0.0, 0.001, n)
    nrm = np.stack(
        [sign * -0.06 * np.pi / 0.4 * np.sin(np.pi * x / 0.4) * -1.0, np.full(n, sign), np.zeros(n)], 1
    )
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return np.stack([x, y, z], 1).astype(np.float32), nrm.astype(np.float32)


def _audio(rng: np.random.Generator, structure: str, seconds: float, rate: int, quality: float) -> np.ndarray:
    """Heart: S1/S2 bursts (40-60 Hz) at 72 bpm; lung: band noise under a 0.25 Hz breathing envelope."""
    t = np.arange(int(round(seconds * rate))) / rate
    if structure == "heart":
        beat = (t * 1.2) % 1.0
        env = np.exp(-(((beat - 0.05) / 0.03) ** 2)) + 0.7 * np.exp(-(((beat - 0.38) / 0.025) ** 2))
        sig = env * np.sin(2 * np.pi * 50.0 * t)
    else:
        noise = rng.normal(0.0, 1.0, len(t))
        kernel = np.ones(8) / 8.0
        sig = np.convolve(noise, kernel, mode="same") * (0.5 + 0.5 * np.sin(2 * np.pi * 0.25 * t)) * 0.5
    x = quality * sig + (1.1 - quality) * 0.15 * rng.normal(0.0, 1.0, len(t))
    return np.clip(x / max(1.0, float(np.abs(x).max())), -1.0, 1.0).astype(np.float32)


def _quat_facing(n: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) turning the tool z axis onto ``-n`` (press into the body)."""
    a = np.array([0.0, 0.0, 1.0])
    b = -n / np.linalg.norm(n)
    v = np.cross(a, b)
    w = 1.0 + float(a @ b)
    if w < 1e-9:
        return (1.0, 0.0, 0.0, 0.0)
    q = np.array([v[0], v[1], v[2], w])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def synthetic_exam(
    seed: int = 0,
    *,
    phases: Sequence[str] = ("front:heart", "front:lung", "back:lung"),
    regions_per_phase: int = 4,
    attempts: Sequence[int] = (3, 2, 3, 2),
    scan_points: int = 20_000,
    candidates: int = 1_500,
    audio_s: float = 10.0,
    sample_rate: int = 4_000,
    press_rate_hz: float = 200.0,
    session_id: str = "synthetic-0001",
    early_stop: float | None = None,
) -> list[Event]:
    """An exam-shaped event sequence (deterministic in ``seed``), built from the project's messages.

    ``attempts[r % len(attempts)]`` recordings in region ``r`` of each phase; with the defaults:
    3 phases x 4 regions x 2.5 = 30 recordings of ``audio_s`` seconds. ``early_stop``: end a region
    once a quality reaches it (the paper's adequacy threshold, 0.5), which makes fewer recordings.
    """
    rng = np.random.default_rng(seed)
    log = _Log(session_id)
    log.emit(
        ExamStarted(
            seed=seed,
            config_sha256="0" * 64,
            patient="P-synthetic",
            autonomy="auto",
            plan=tuple(phases),
            policy="spar-gp-ei",
        )
    )
    sides = list(dict.fromkeys(Phase.parse(p).side for p in phases))
    scans: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    pose_home = (0.0, 0.2, 1.2, 0.0, 0.0, 0.0, 1.0)
    for side in sides:
        log.go("scan", "Scan")
        log.emit(ScanRequest(side=side))
        log.work(1.5)
        pts, nrm = _surface(rng, side, scan_points)
        scans[side] = (pts, nrm)
        log.emit(
            PointCloud(
                side=side,
                points=pts,
                normals=nrm,
                camera_pose=(0.0, 0.0, 1.8, 0.0, 0.0, 0.0, 1.0),
                device_id="sim-camera",
            )
        )
        log.go("scanned", "Register")
        log.work(2.0)
        y0 = float(np.median(pts[:, 1]))
        lms = {
            "sternal_notch": (0.0, y0, 1.45),
            "xiphoid": (0.0, y0, 1.22),
            "left_nipple": (-0.1, y0, 1.3),
            "right_nipple": (0.1, y0, 1.3),
        }
        T = np.eye(4)
        T[:3, 3] = (0.0, y0, 1.45)
        log.emit(
            Registration(
                side=side,
                landmarks=lms,
                body_frame=T,
                fitness=0.93,
                residual_m=0.004,
                verdict="good",
                reasons=(),
                reference="makehuman_hm08/m_average",
            )
        )
        log.go("registered", "Review")
        log.emit(ReviewDecision(side=side, decision="accept", operator="auto"))
    if len(sides) > 1:
        log.emit(
            DeviceFault(
                device="camera", kind="timeout", detail="second scan late by 0.4 s", request="camera.scan"
            )
        )
    for ph in phases:
        phase = Phase.parse(ph)
        side, structure = phase.side, phase.structure
        log.go("plan", "Plan", ph)
        pts, nrm = scans[side]
        names_locs = list(REGIONS.get((side, structure), REGIONS[("front", "lung")]).items())[
            :regions_per_phase
        ]
        xy_all = np.stack([pts[:, 0], pts[:, 2] - 1.45], 1)
        chest = np.flatnonzero(np.abs(xy_all[:, 0]) < 0.15)[:candidates]
        cp, cn, cxy = (
            pts[chest].astype(np.float64),
            nrm[chest].astype(np.float64),
            xy_all[chest].astype(np.float64),
        )
        prior = np.zeros(len(chest))
        region_idx: list[tuple[int, ...]] = []
        for _, loc in names_locs:
            d = np.linalg.norm(cxy - np.array(loc), axis=1)
            prior = np.maximum(prior, 0.8 * np.exp(-d / 0.03))
            region_idx.append(tuple(int(i) for i in np.flatnonzero(d < 0.05)))
        log.emit(
            RegionPlan(
                side=side,
                structure=structure,
                points=cp,
                normals=cn,
                xy=cxy,
                prior=prior,
                region_names=tuple(n for n, _ in names_locs),
                region_indices=tuple(region_idx),
                landmarks_xy=((0.0, 0.0), (0.0, -0.23), (-0.1, -0.15), (0.1, -0.15)),
            )
        )
        observed: list[int] = []
        theta = (0.0, 0.0, 1.0)
        for r, ((rname, _), idx) in enumerate(zip(names_locs, region_idx, strict=True)):
            best: tuple[int, float] | None = None
            n_att = attempts[r % len(attempts)]
            for a in range(1, n_att + 1):
                pool = [i for i in idx if i not in observed] or [int(rng.integers(len(chest)))]
                k = int(pool[int(rng.integers(len(pool)))])
                log.go("select", "SelectLocation", ph)
                log.emit(
                    LocationSelected(
                        structure=structure,
                        side=side,
                        region=rname,
                        attempt=a,
                        index=k,
                        point=tuple(cp[k]),
                        normal=tuple(cn[k]),
                        acquisition="ei",
                        value=float(rng.uniform(0.01, 0.2)),
                        theta=theta,
                    )
                )
                q = _quat_facing(cn[k])
                approach = (*(cp[k] + 0.08 * cn[k]), *q)
                contact = (*cp[k], *q)
                log.go("approach", "Approach", ph)
                log.emit(
                    ApproachPlanned(
                        region=rname,
                        attempt=a,
                        approach_pose=approach,
                        contact_pose=contact,
                        reachable=True,
                    )
                )
                log.emit(MoveLinearRequest(pose=approach, v_max=0.065, w_max=1.0))
                log.work(2.0)
                log.emit(MoveResult(ok=True, pose=approach, duration_s=2.0))
                log.go("press", "Press", ph)
                log.emit(
                    PressRequest(
                        direction=tuple(-cn[k]),
                        speed=0.03,
                        force_target=7.0,
                        force_limit=15.0,
                        max_travel=0.12,
                    )
                )
                dur = float(rng.uniform(2.6, 3.4))
                tt = np.arange(0.0, dur, 1.0 / press_rate_hz)
                t_c = dur - 0.6
                depth = np.clip(tt - t_c, 0.0, None) * 0.03
                force = np.clip(7.0 * depth / max(depth[-1], 1e-9), 0.0, None) + rng.normal(
                    0.0, 0.05, len(tt)
                )
                for s in range(3):  # a few samples of the state stream
                    log.emit(
                        ArmState(
                            joints=(0.0,) * 7,
                            pose=contact,
                            wrench=(0.0, 0.0, float(force[-1]) * s / 2, 0, 0, 0),
                            in_contact=s > 0,
                        )
                    )
                log.work(dur)
                log.emit(
                    PressResult(
                        contact=True,
                        force_n=float(force[-1]),
                        travel_m=float(0.08 + depth[-1]),
                        duration_s=dur,
                        pose=contact,
                        trace_t=tt,
                        trace_force=force,
                        trace_depth=depth,
                    )
                )
                if a == 1 and r == 0:
                    log.emit(
                        SafetyAction(
                            action="clamped", detail="press speed 0.035 -> 0.030 m/s", request="arm.press"
                        )
                    )
                log.go("record", "Record", ph)
                log.emit(RecordRequest(seconds=audio_s, structure=structure))
                qual = float(np.clip(prior[k] * theta[2] + rng.normal(0.0, 0.08), 0.0, 1.0))
                log.work(audio_s)
                log.emit(
                    Audio(
                        samples=_audio(rng, structure, audio_s, sample_rate, qual),
                        sample_rate=sample_rate,
                        device_id="sim-stethoscope",
                        structure=structure,
                    )
                )
                log.go("estimate", "Estimate", ph)
                log.work(0.05)
                flags = ("low_snr",) if qual < 0.2 else ()
                log.emit(
                    QualityEstimated(
                        structure=structure,
                        side=side,
                        region=rname,
                        attempt=a,
                        index=k,
                        quality=qual,
                        flags=flags,
                        features={"snr_db": 10.0 * qual, "hr_bpm": 72.0},
                    )
                )
                log.go("retract", "Retract", ph)
                log.emit(RetractRequest(direction=tuple(cn[k]), distance=0.08, speed=0.03))
                log.work(2.7)
                log.emit(MoveResult(ok=True, pose=approach, duration_s=2.7))
                log.go("update", "Update", ph)
                observed.append(k)
                theta = (
                    float(rng.normal(0.0, 0.005)),
                    float(rng.normal(0.0, 0.005)),
                    float(rng.uniform(0.8, 1.2)),
                )
                d_obs = np.min(
                    np.linalg.norm(cxy[:, None, :] - cxy[np.array(observed)][None, :, :], axis=2), axis=1
                )
                std = 0.3 * (1.0 - np.exp(-d_obs / 0.02)) + 0.05
                mean = np.clip(prior * theta[2] + 0.05 * np.exp(-d_obs / 0.02), 0.0, 1.0)
                log.emit(
                    Posterior(
                        structure=structure,
                        side=side,
                        theta=theta,
                        mean=mean,
                        std=std,
                        observed=tuple(observed),
                    )
                )
                if best is None or qual > best[1]:
                    best = (k, qual)
                if early_stop is not None and qual >= early_stop:
                    break
            assert best is not None
            log.emit(
                RegionDone(
                    structure=structure,
                    side=side,
                    region=rname,
                    reason="adequate" if best[1] >= 0.5 else "budget",
                    attempts=a,
                    best_index=best[0],
                    best_quality=best[1],
                    best_point=tuple(cp[best[0]]),
                )
            )
        log.emit(Note(level="info", text=f"phase {ph} finished"))
    log.emit(MoveLinearRequest(pose=pose_home, v_max=0.065, w_max=1.0, purpose="home"))
    log.work(3.0)
    log.emit(MoveResult(ok=True, pose=pose_home, duration_s=3.0))
    log.go("done", "Done")
    n_rec = sum(1 for e in log.events if isinstance(e.payload, Audio))
    log.emit(
        ExamDone(
            regions=sum(1 for e in log.events if isinstance(e.payload, RegionDone)),
            auscultations=n_rec,
            sim_time_s=log.t_ns / 1e9,
        )
    )
    return log.events


# --------------------------------------------------------------------------------------------- bench
def _write_mcap(events: list[Event], path: Path) -> str:
    """Write the session with the project's MCAP writer (Foxglove views on); fall back to raw MCAP."""
    from auscultate.logs.foxglove import foxglove_views

    try:
        from auscultate.logs.mcap_log import SessionLog
    except ImportError:  # the writer is another helper's; keep the bench usable without it
        SessionLog = None  # type: ignore[assignment,misc]  # noqa: N806
    if SessionLog is not None:
        with SessionLog(path, extra_views=foxglove_views) as w:
            for ev in events:
                w.write(ev)
        return "auscultate.logs.mcap_log.SessionLog"
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w2 = Writer(f)
        w2.start()
        sid = w2.register_schema(name="auscultate.event", encoding="jsonschema", data=b"{}")
        cid = w2.register_channel(topic="/events", message_encoding="json", schema_id=sid)
        for ev in events:
            w2.add_message(
                cid, log_time=ev.t_ns, publish_time=ev.t_ns, sequence=ev.seq, data=encode_event(ev)
            )
        w2.finish()
    return "raw mcap (logs.mcap_log unavailable)"


def _read(path: Path) -> list[Event]:
    try:
        from auscultate.logs.mcap_log import read_log
    except ImportError:
        read_log = None  # type: ignore[assignment]
    if read_log is not None:
        return read_log(path)
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [decode_event(m.data) for _s, _c, m in make_reader(f).iter_messages(log_time_order=False)]


_COLD_DECODE = """
import sys
sys.path.insert(0, {repo!r})
from auscultate.logs.mcap_log import read_log
read_log({log!r})
"""
_COLD_VIEW = """
import sys
from pathlib import Path
sys.path.insert(0, {repo!r})
from auscultate.logs.mcap_log import read_log
from auscultate.logs.rerun_view import build_recording
build_recording(read_log({log!r}), save=Path({rrd!r}))
"""


def _cold(code: str) -> float:
    """Wall time of a fresh interpreter running ``code`` (what a CLI invocation costs)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", code], check=True)
    return time.perf_counter() - t0


def _best(times: list[float]) -> float:
    return min(times)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_view", description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--repeat", type=int, default=2, help="timed repetitions (best is reported)")
    ap.add_argument("--audio-s", type=float, default=10.0, help="seconds per recording (30 recordings)")
    ap.add_argument("--scan-points", type=int, default=20_000, help="points per scan (2 scans)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)

    from auscultate.logs.foxglove import foxglove_views
    from auscultate.logs.rerun_sink import RerunSink
    from auscultate.logs.rerun_view import build_recording

    events = synthetic_exam(args.seed, audio_s=args.audio_s, scan_points=args.scan_points)
    n_audio = sum(1 for e in events if isinstance(e.payload, Audio))
    audio_s = sum(
        e.payload.samples.size / e.payload.sample_rate for e in events if isinstance(e.payload, Audio)
    )
    scan_pts = sum(e.payload.points.shape[0] for e in events if isinstance(e.payload, PointCloud))

    t_decode: list[float] = []
    t_view: list[float] = []
    t_map: list[float] = []
    t_fox: list[float] = []
    summary = None
    with tempfile.TemporaryDirectory(prefix="bench_view_") as tmp:
        log_path = Path(tmp) / "session.mcap"
        writer = _write_mcap(events, log_path)
        mcap_mb = log_path.stat().st_size / 1e6
        for r in range(args.repeat):
            print(f"[bench_view] repetition {r + 1}/{args.repeat}", file=sys.stderr)
            t0 = time.perf_counter()
            decoded = _read(log_path)
            t_decode.append(time.perf_counter() - t0)

            rrd = Path(tmp) / f"view{r}.rrd"
            t0 = time.perf_counter()
            summary = build_recording(_read(log_path), save=rrd)
            t_view.append(time.perf_counter() - t0)
            rrd_mb = rrd.stat().st_size / 1e6

            rrd2 = Path(tmp) / f"map{r}.rrd"
            t0 = time.perf_counter()
            build_recording(decoded, save=rrd2)
            t_map.append(time.perf_counter() - t0)

            t0 = time.perf_counter()
            n_views = sum(len(foxglove_views(ev)) for ev in decoded)
            t_fox.append(time.perf_counter() - t0)

        # end to end, as `auscultate view --save` runs: a fresh interpreter (imports included)
        t_cold_dec, t_cold_view = [], []
        for r in range(args.repeat):
            t_cold_dec.append(_cold(_COLD_DECODE.format(repo=str(_REPO), log=str(log_path))))
            t_cold_view.append(
                _cold(
                    _COLD_VIEW.format(repo=str(_REPO), log=str(log_path), rrd=str(Path(tmp) / f"cold{r}.rrd"))
                )
            )

        # live sink: per-event cost of emit -> RerunSink.log (save mode)
        per_type: dict[str, list[float]] = defaultdict(list)
        errors: list[str] = []
        sink = RerunSink(
            "save", session_id=events[0].session_id, path=Path(tmp) / "live.rrd", on_error=errors.append
        )
        for ev in events:
            t0 = time.perf_counter()
            sink.log(ev)
            per_type[ev.type].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sink.close()
        t_close = time.perf_counter() - t0
        live_total = sum(sum(v) for v in per_type.values())

    assert summary is not None
    dec, view, mp, fox = _best(t_decode), _best(t_view), _best(t_map), _best(t_fox)
    figures = {
        "events": len(events),
        "recordings": n_audio,
        "audio_s": audio_s,
        "scan_points": scan_pts,
        "mcap_mb": mcap_mb,
        "rrd_mb": rrd_mb,
        "writer": writer,
        "decode_s": dec,
        "view_save_s": view,
        "view_over_decode": view / dec if dec > 0 else float("inf"),
        "map_only_s": mp,
        "foxglove_views_s": fox,
        "foxglove_views": n_views,
        "live_sink_total_s": live_total,
        "live_sink_close_s": t_close,
        "live_sink_errors": errors,
        "live_sink_per_type_ms": {
            k: {"mean": 1e3 * float(np.mean(v)), "max": 1e3 * float(np.max(v)), "n": len(v)}
            for k, v in sorted(per_type.items())
        },
        "rerun_rows": summary.total_rows,
        "cold_decode_process_s": _best(t_cold_dec),
        "cold_view_save_process_s": _best(t_cold_view),
        "target_view_save_s": 10.0,
        "meets_target": _best(t_cold_view) <= 10.0,
    }
    if args.json:
        print(json.dumps(figures, indent=2))
        return 0 if figures["meets_target"] else 1
    from rich.console import Console
    from rich.table import Table

    con = Console()
    con.print(
        f"synthetic exam: {len(events)} events, {n_audio} recordings ({audio_s:.0f} s audio), "
        f"{scan_pts} scan points; log {mcap_mb:.1f} MB ({writer}), rrd {rrd_mb:.1f} MB; best of {args.repeat}"
    )
    t = Table(title="auscultate view --save (target <= 10 s)")
    t.add_column("step")
    t.add_column("seconds", justify="right")
    t.add_column("x baseline", justify="right")
    cdec, cview = _best(t_cold_dec), _best(t_cold_view)
    for name, v, base in (
        ("decode (baseline, no Rerun)", dec, dec),
        ("view --save (decode + Rerun)", view, dec),
        ("Rerun mapping + save only", mp, dec),
        ("foxglove_views over all events", fox, dec),
        ("live sink: exam thread, sum over events", live_total, dec),
        ("live sink: close (drain + flush)", t_close, dec),
        ("cold process: decode only (baseline)", cdec, cdec),
        ("cold process: view --save", cview, cdec),
    ):
        t.add_row(name, f"{v:.3f}", f"{v / base:.2f}" if base > 0 else "-")
    con.print(t)
    t2 = Table(title="live sink cost per event (ms)")
    for c in ("event type", "n", "mean", "max"):
        t2.add_column(c, justify="right" if c != "event type" else "left")
    for k, v in figures["live_sink_per_type_ms"].items():
        t2.add_row(k, str(v["n"]), f"{v['mean']:.3f}", f"{v['max']:.3f}")
    con.print(t2)
    con.print(f"meets target: {figures['meets_target']}")
    return 0 if figures["meets_target"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

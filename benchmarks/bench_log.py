"""Benchmark: event-log write throughput and the exam loop's per-event logging overhead.

``auscultate bench log [--json] [--events N]``

1. Throughput (MB/s of event bytes) writing 10 s audio payloads (4 kHz and 44.1 kHz float32) and
   20k-point clouds through the session log (encode + MCAP chunking + zstd + periodic flush), against
   a baseline measured in the same run: the same encoded bytes written raw to a file (no MCAP, no
   compression), and encoding alone.
2. Per-event overhead inside the exam loop: the time ``Exam.emit`` spends per event (encode, fold,
   MCAP write) over a complete scripted exam, median and p99 (target p99 < 2 ms), against the same exam
   with the log turned off; and with the arm streaming its state at 500 Hz (a UR's RTDE rate) through
   every press and recording, so that the exam also logs its force history (``arm.wrench_history``),
   against the same streaming exam without the history recorder (the baseline for the history: the
   stream itself runs on the exam's thread here, as in the simulation); and the time each step's history
   takes (decimate to 50 Hz blocks + emit), median and p99.
3. What ``fsync`` on every flush costs: the same exam's log with ``fsync=False`` against the default
   (fsync on), per-event p99 in the exam loop and the time one flush takes on the writer thread, with
   the ratio (the fsyncs run on the log's writer thread, not the exam's).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.logs import messages as m
from auscultate.logs.codec import Event, encode_event
from auscultate.logs.mcap_log import SessionLog


def _payloads(rng: np.random.Generator) -> dict[str, m.Message]:
    return {
        "audio 10 s @ 4 kHz": m.Audio(samples=rng.standard_normal(40_000).astype(np.float32), sample_rate=4000, device_id="b"),
        "audio 10 s @ 44.1 kHz": m.Audio(samples=rng.standard_normal(441_000).astype(np.float32), sample_rate=44100, device_id="b"),
        "point cloud 20k": m.PointCloud(side="front", points=rng.standard_normal((20_000, 3)).astype(np.float32),
                                        normals=rng.standard_normal((20_000, 3)).astype(np.float32),
                                        camera_pose=(0, 0, 1, 0, 0, 0, 1), device_id="b"),
    }


def throughput(n: int, tmp: Path) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    rows = []
    for name, p in _payloads(rng).items():
        evs = [Event("bench", i + 1, i, p) for i in range(n)]
        t0 = time.perf_counter()
        blobs = [encode_event(e) for e in evs]
        t_enc = time.perf_counter() - t0
        size = sum(len(b) for b in blobs)
        t0 = time.perf_counter()
        with open(tmp / "raw.bin", "wb") as f:
            for b in blobs:
                f.write(b)
            f.flush()
        t_raw = time.perf_counter() - t0
        t0 = time.perf_counter()
        with SessionLog(tmp / "log.mcap") as log:
            for e in evs:
                log.write(e)
        t_log = time.perf_counter() - t0
        file_mb = (tmp / "log.mcap").stat().st_size / 1e6
        rows.append({
            "payload": name, "events": n, "event_mb": size / 1e6, "file_mb": file_mb,
            "encode_mb_s": size / 1e6 / t_enc, "raw_write_mb_s": size / 1e6 / t_raw,
            "session_log_mb_s": size / 1e6 / t_log,
            "log_vs_encode_plus_raw": (t_enc + t_raw) / t_log,
        })
    return rows


def loop_overhead() -> dict[str, Any]:
    import sys

    from auscultate.adapters.contracts import SimClock
    from auscultate.statemachine.config import ExamConfig
    from auscultate.statemachine.exam import Exam

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the scripted fakes live in tests/
    from tests.fakes import fake_components, fake_devices

    def streaming(devices: Any, clock: SimClock, hz: float = 500.0) -> list[Any]:
        """The fake arm streams its state at ``hz`` through each press and each recording's hold."""
        arm, steth = devices.arm, devices.stethoscope
        subs: list[Any] = []
        arm.subscribe = subs.append
        press, record = arm.press, steth.record

        def stream(t0: int) -> None:
            st = arm.state()
            for k in range(1, int((clock.now_ns() - t0) * hz / 1e9) + 1):
                s = st.replace(t_ns=t0 + int(k * 1e9 / hz), wrench=(0.0, 0.0, st.wrench[2] + 0.01 * (k % 7), 0.0, 0.0, 0.0))
                for cb in subs:
                    cb(s)

        def press_streaming(req: m.PressRequest) -> m.PressResult:
            t0 = clock.now_ns()
            r = press(req)
            stream(t0)
            return r

        def record_streaming(req: m.RecordRequest) -> m.Audio:
            t0 = clock.now_ns()
            a = record(req)
            stream(t0)
            return a

        arm.press, steth.record = press_streaming, record_streaming
        return subs

    flush_s: dict[bool, list[float]] = {True: [], False: []}

    def run(with_log: bool, tmp: Path, stream: str = "", fsync: bool = True, flush_every_s: float = 0.5,
            time_flushes: bool = False) -> tuple[list[float], float, int, list[float]]:
        """``stream``: "" none, "stream" the 500 Hz stream without the history recorder, "history" with it."""
        clock = SimClock()
        devices, _ = fake_devices(clock)
        subs = streaming(devices, clock) if stream else []
        cfg = ExamConfig()
        log = SessionLog(tmp / "loop.mcap", fsync=fsync, flush_every_s=flush_every_s) if with_log else None
        if log is not None and time_flushes:
            inner = log._flush_now

            def timed_flush() -> None:
                t = time.perf_counter()
                inner()
                flush_s[fsync].append(time.perf_counter() - t)

            log._flush_now = timed_flush  # type: ignore[method-assign]
        exam = Exam(cfg, devices, clock, seed=0, session_id="bench", components=fake_components(),
                    on_event=log.write if log else None)
        if stream == "stream":
            subs.remove(exam.recorder.feed)
        times: list[float] = []
        hist: list[float] = []
        orig = exam.emit
        orig_history = exam._history

        def timed_history(phase: Any) -> None:
            t0 = time.perf_counter()
            orig_history(phase)
            hist.append(time.perf_counter() - t0)

        exam._history = timed_history  # type: ignore[method-assign]

        def timed(payload: m.Message, cause: int | None = None) -> Event:
            t0 = time.perf_counter()
            ev = orig(payload, cause)
            times.append(time.perf_counter() - t0)
            return ev

        exam.emit = timed  # type: ignore[method-assign]
        t0 = time.perf_counter()
        exam.run()
        wall = time.perf_counter() - t0
        if log:
            log.finish()
        return times, wall, len(times), hist

    with tempfile.TemporaryDirectory() as d:
        base, wall0, n0, _ = run(False, Path(d))
        logged, wall1, n1, _ = run(True, Path(d))
        plain, wall3, n3, _ = run(True, Path(d), stream="stream")
        streamed, wall2, n2, hist = run(True, Path(d), stream="history")
        # fsync cost: both with a flush every 20 ms (25x the default rate, so that there are flushes to time)
        synced, wall5, _, _ = run(True, Path(d), fsync=True, flush_every_s=0.02, time_flushes=True)
        nosync, wall4, _, _ = run(True, Path(d), fsync=False, flush_every_s=0.02, time_flushes=True)
    b, lg, sm, hs, pl = (np.array(x) * 1e3 for x in (base, logged, streamed, hist, plain))
    ns, sy = np.array(nosync) * 1e3, np.array(synced) * 1e3
    fl_on, fl_off = np.array(flush_s[True]) * 1e3, np.array(flush_s[False]) * 1e3
    return {
        "events_stream": n3, "emit_ms_median_stream": float(np.median(pl)), "emit_ms_p99_stream": float(np.percentile(pl, 99)),
        "exam_wall_s_stream": wall3,
        "events_history": n2, "history_steps": len(hs),
        "emit_ms_median_history": float(np.median(sm)), "emit_ms_p99_history": float(np.percentile(sm, 99)),
        "history_ms_median": float(np.median(hs)) if hs.size else 0.0,
        "history_ms_p99": float(np.percentile(hs, 99)) if hs.size else 0.0,
        "exam_wall_s_history": wall2,
        "history_p99_ok": bool(not hs.size or np.percentile(hs, 99) < 2.0),
        "emit_ms_p99_nofsync": float(np.percentile(ns, 99)), "exam_wall_s_nofsync": wall4,
        "emit_ms_p99_fsync": float(np.percentile(sy, 99)), "exam_wall_s_fsync": wall5,
        "p99_ok_fsync": bool(np.percentile(sy, 99) < 2.0),
        "flushes": int(fl_on.size), "flush_ms_median": float(np.median(fl_on)), "flush_ms_p99": float(np.percentile(fl_on, 99)),
        "flush_ms_median_nofsync": float(np.median(fl_off)), "flush_ms_p99_nofsync": float(np.percentile(fl_off, 99)),
        "fsync_flush_ratio": float(np.median(fl_on) / max(np.median(fl_off), 1e-9)),
        "events": n1,
        "emit_ms_median_nolog": float(np.median(b)), "emit_ms_p99_nolog": float(np.percentile(b, 99)),
        "emit_ms_median": float(np.median(lg)), "emit_ms_p99": float(np.percentile(lg, 99)),
        "emit_ms_max": float(lg.max()),
        "exam_wall_s_nolog": wall0, "exam_wall_s": wall1,
        "p99_target_ms": 2.0, "p99_ok": bool(np.percentile(lg, 99) < 2.0),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench log", description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=30, help="events per payload kind (default 30)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        rows = throughput(a.events, Path(d))
    loop = loop_overhead()
    if a.json:
        print(json.dumps({"throughput": rows, "loop": loop}, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title="Session log write throughput (MB/s of event bytes)")
    for col in ("payload", "events", "MB", "file MB", "encode only", "raw file write", "session log", "log / (encode+raw)"):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(r["payload"], str(r["events"]), f"{r['event_mb']:.1f}", f"{r['file_mb']:.1f}", f"{r['encode_mb_s']:.0f}",
                  f"{r['raw_write_mb_s']:.0f}", f"{r['session_log_mb_s']:.0f}", f"{r['log_vs_encode_plus_raw']:.2f}x")
    c.print(t)
    t2 = Table(title=f"Exam loop: time per emitted event over a scripted exam ({loop['events']} events)")
    for col in ("", "median ms", "p99 ms", "exam wall s"):
        t2.add_column(col, justify="right")
    t2.add_row("no log (baseline)", f"{loop['emit_ms_median_nolog']:.3f}", f"{loop['emit_ms_p99_nolog']:.3f}", f"{loop['exam_wall_s_nolog']:.2f}")
    t2.add_row("MCAP session log", f"{loop['emit_ms_median']:.3f}", f"{loop['emit_ms_p99']:.3f}", f"{loop['exam_wall_s']:.2f}")
    t2.add_row(f"500 Hz state stream, no history (baseline; {loop['events_stream']} events)",
               f"{loop['emit_ms_median_stream']:.3f}", f"{loop['emit_ms_p99_stream']:.3f}", f"{loop['exam_wall_s_stream']:.2f}")
    t2.add_row(f"500 Hz stream + force history ({loop['events_history']} events)", f"{loop['emit_ms_median_history']:.3f}",
               f"{loop['emit_ms_p99_history']:.3f}", f"{loop['exam_wall_s_history']:.2f}")
    t2.add_row(f"  one step's history: decimate + emit ({loop['history_steps']} steps)", f"{loop['history_ms_median']:.3f}",
               f"{loop['history_ms_p99']:.3f}", "")
    c.print(t2)
    t3 = Table(title=f"fsync on every flush: a flush every 20 ms ({loop['flushes']} flushes, on the log's writer thread)")
    for col in ("", "flush median ms", "flush p99 ms", "emit p99 ms (exam loop)", "exam wall s"):
        t3.add_column(col, justify="right")
    t3.add_row("without fsync (baseline)", f"{loop['flush_ms_median_nofsync']:.3f}", f"{loop['flush_ms_p99_nofsync']:.3f}",
               f"{loop['emit_ms_p99_nofsync']:.3f}", f"{loop['exam_wall_s_nofsync']:.2f}")
    t3.add_row("with fsync (default)", f"{loop['flush_ms_median']:.3f}", f"{loop['flush_ms_p99']:.3f}",
               f"{loop['emit_ms_p99_fsync']:.3f}", f"{loop['exam_wall_s_fsync']:.2f}")
    t3.add_row("ratio", f"{loop['fsync_flush_ratio']:.1f}x", "", "", "")
    c.print(t3)
    c.print(f"p99 target < 2 ms: {'met' if loop['p99_ok'] else 'NOT met'} (default log);"
            f" {'met' if loop['p99_ok_fsync'] else 'NOT met'} with fsync on a flush every 20 ms")
    c.print(f"p99 target < 2 ms (scripted exam): {'met' if loop['p99_ok'] else 'NOT met'}; "
            f"one step's force history p99 < 2 ms: {'met' if loop['history_p99_ok'] else 'NOT met'}; "
            f"p99 with the history / without it (same stream): {loop['emit_ms_p99_history'] / loop['emit_ms_p99_stream']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

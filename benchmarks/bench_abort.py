"""Abort latency through ``auscultate exam``'s own path: from ``auscultate abort`` to the exam's Abort state.

``auscultate bench abort [--trials 6] [--time-scale 0.1] [--seed 4] [--json]``

Setup, per trial: a simulated cell served over Zenoh in this process (a real ``DeviceServer`` on a loopback
router, as ``auscultate devices`` serves it), whose arm and stethoscope are paced in wall time: each reply
waits the call's simulated duration times ``--time-scale`` (a stop ends the arm's wait at once, as a real
arm's motion ends). The exam is ``auscultate exam --connect``'s (``run_with_devices`` with the devices
``make_devices("zenoh")`` builds and the real components). When the exam enters Record (odd trials: Press),
an ``AbortRequest`` is sent after a seeded random share of that call, as ``auscultate abort --connect``
sends it (``send_operator``).

Two rows, same trials, same run:

* ``between-calls`` (baseline): the exam's Zenoh operator inbox unwrapped, polled between device calls only:
  the abort waits for the call in flight to end;
* ``exam``: what ``auscultate exam`` runs: the inbox in :class:`~auscultate.adapters.safety.AbortWatcher`,
  whose ``link.interrupt`` cuts the exam's wait for the call short.

Latency (``time.perf_counter`` from just before the send): to the exam's transition into Abort, to the stop
reaching the arm on the device side, and to the exam's end (``exam.aborted``, after its retract and home).
Not measured: a real arm or network; the device server still serves a retract after the call in flight.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from auscultate.adapters.contracts import SimClock, Stethoscope, Wrapper
from auscultate.adapters.sim.arm import SimArm
from auscultate.logs.messages import (
    AbortRequest,
    Audio,
    ExamAborted,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PressRequest,
    PressResult,
    RecordRequest,
    RetractRequest,
    Stopped,
    StopRequest,
    Transition,
)

MODES = ("between-calls", "exam")
_Req = TypeVar("_Req", HomeRequest, MoveLinearRequest, PressRequest, RetractRequest)
_Reply = TypeVar("_Reply", MoveResult, PressResult)


class PacedArm(SimArm):
    """The simulated arm, its replies held for the motion's simulated duration times ``scale`` (wall time);
    ``stop`` ends the wait at once and records when it came."""

    def __init__(self, world: Any, scale: float) -> None:
        super().__init__(world)
        self.scale = scale
        self.stops: list[float] = []
        self._halt = threading.Event()

    def _paced(self, call: Callable[[_Req], _Reply], req: _Req) -> _Reply:
        """Run the simulated motion, then hold its reply for its duration times ``scale`` (or until a stop)."""
        self._halt.clear()
        r = call(req)
        self._halt.wait(max(0.0, r.duration_s) * self.scale)
        return r

    def home(self, req: HomeRequest) -> MoveResult:
        return self._paced(super().home, req)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        return self._paced(super().move_linear, req)

    def press(self, req: PressRequest) -> PressResult:
        return self._paced(super().press, req)

    def retract(self, req: RetractRequest) -> MoveResult:
        return self._paced(super().retract, req)

    def stop(self, req: StopRequest) -> Stopped:
        self.stops.append(time.perf_counter())
        self._halt.set()
        return super().stop(req)


class PacedStethoscope(Wrapper[Stethoscope], Stethoscope):
    """Records with the simulated stethoscope, its reply held for the recording's length times ``scale``."""

    def __init__(self, inner: Stethoscope, scale: float) -> None:
        self.inner, self.scale = inner, scale

    def record(self, req: RecordRequest) -> Audio:
        a = self.inner.record(req)
        time.sleep(req.seconds * self.scale)
        return a


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_trial(mode: str, seed: int, target: str, share: float, scale: float, out: Path) -> dict[str, Any]:
    """One exam over a freshly served cell, aborted ``share`` of the way into the first ``target`` call."""
    from auscultate.adapters.factory import make_devices
    from auscultate.adapters.safety import AbortWatcher
    from auscultate.adapters.sim import make_sim_devices
    from auscultate.adapters.zenoh.client import send_operator
    from auscultate.adapters.zenoh.config import ZenohSettings, open_session
    from auscultate.adapters.zenoh.server import DeviceServer
    from auscultate.statemachine.config import load_config
    from auscultate.statemachine.runner import RunOptions, run_with_devices, session_id_for

    cfg = load_config(None, ["phases=front:heart", "bo.n_max=2"])
    sim, world = make_sim_devices(seed, SimClock())
    arm = PacedArm(world, scale)
    ep = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(ZenohSettings.of("router", listen=ep))
    server = DeviceServer(
        session, "sim", arm=arm, camera=sim.camera, stethoscope=PacedStethoscope(sim.stethoscope, scale)
    ).start()
    marks: dict[str, float] = {}
    aborted_in: list[str] = []
    senders: list[threading.Thread] = []
    call_s = cfg.recording.seconds if target == "Record" else 1.0  # a press takes over 1 s simulated

    def send() -> None:
        marks["sent"] = time.perf_counter()
        send_operator(ep, AbortRequest(reason="bench abort", operator="bench"))

    def progress(ev: Any) -> None:  # the exam's thread: never block here
        p = ev.payload
        if isinstance(p, Transition) and p.dest == target and not senders:
            senders.append(threading.Timer(share * call_s * scale, send))
            senders[0].start()
        elif isinstance(p, Transition) and p.dest == "Abort":
            marks["abort_state"] = time.perf_counter()
        elif isinstance(p, ExamAborted):
            marks["ended"] = time.perf_counter()
            aborted_in.append(p.state)

    try:
        clock = SimClock()
        devices, _ = make_devices("zenoh", seed=seed, clock=clock, connect=ep)
        if mode == "between-calls":
            assert isinstance(devices.operator, AbortWatcher)
            devices.operator = devices.operator.inner
        opts = RunOptions(seed=seed, out=out, rerun="none", connect=ep, progress=progress)
        sid = session_id_for(seed, cfg)
        out.mkdir(parents=True, exist_ok=True)
        run_with_devices(cfg, opts, devices, clock, out, sid, "remote-patient")
    finally:
        for t in senders:
            t.join()
        server.close()
        session.close()
    sent = marks.get("sent")
    if sent is None or "abort_state" not in marks:
        raise RuntimeError(f"trial {mode}/{target}: the exam ended before the abort was sent")
    stop = next((t for t in arm.stops if t >= sent), float("nan"))
    return {
        "abort_state_s": marks["abort_state"] - sent,
        "arm_stop_s": stop - sent,
        "ended_s": marks.get("ended", float("nan")) - sent,
        "state": aborted_in[0] if aborted_in else "",
    }


def _p(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench abort", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=6, help="aborts per mode (default 6)")
    ap.add_argument(
        "--time-scale", type=float, default=0.1, help="wall seconds per simulated second (default 0.1)"
    )
    ap.add_argument("--seed", type=int, default=4, help="the simulated patient (default 4)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if args.trials < 1 or not 0 < args.time_scale <= 1:
        print("error: --trials must be >= 1 and --time-scale in (0, 1]", file=sys.stderr)
        return 2
    import logging

    logging.getLogger("auscultate.devices").setLevel(logging.ERROR)  # the server's audit lines
    rng = np.random.default_rng(args.seed)
    shares = rng.uniform(0.2, 0.8, size=args.trials)
    results: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in MODES:
            trials = [
                run_trial(
                    mode,
                    args.seed,
                    "Record" if i % 2 == 0 else "Press",
                    float(shares[i]),
                    args.time_scale,
                    Path(tmp) / f"{mode}-{i}",
                )
                for i in range(args.trials)
            ]
            row: dict[str, Any] = {"trials": len(trials), "states": sorted({t["state"] for t in trials})}
            for key in ("abort_state_s", "arm_stop_s", "ended_s"):
                xs = [t[key] for t in trials]
                row[key.removesuffix("_s") + "_p50_ms"] = _p(xs, 50)
                row[key.removesuffix("_s") + "_max_ms"] = _p(xs, 100)
            results[mode] = row
    base, cand = results["between-calls"], results["exam"]
    ratio = {k: base[f"{k}_p50_ms"] / cand[f"{k}_p50_ms"] for k in ("abort_state", "arm_stop")}
    out = {"time_scale": args.time_scale, "seed": args.seed, "modes": results, "ratio_baseline_over_exam": ratio}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"abort latency over Zenoh (auscultate abort -> exam), {args.trials} aborts/mode, "
        f"time scale {args.time_scale}"
    )
    for col in ("mode", "-> Abort p50 ms", "max", "-> arm stop p50 ms", "max", "-> end p50 ms", "states", "ratio"):
        t.add_column(col, justify="right")
    for mode, r in results.items():
        t.add_row(
            mode,
            f"{r['abort_state_p50_ms']:.1f}",
            f"{r['abort_state_max_ms']:.1f}",
            f"{r['arm_stop_p50_ms']:.1f}",
            f"{r['arm_stop_max_ms']:.1f}",
            f"{r['ended_p50_ms']:.0f}",
            ",".join(r["states"]),
            f"{base['abort_state_p50_ms'] / r['abort_state_p50_ms']:.1f}x",
        )
    Console(width=120).print(t)
    print(
        "baseline = the exam's operator polled between device calls only; exam = auscultate exam's AbortWatcher, "
        "which interrupts the call in flight. Ratio: baseline p50 / row p50 (to the Abort state). Calls are "
        f"paced at {args.time_scale:g} wall s per simulated s: the baseline's wait grows with the scale, the "
        "exam's does not."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

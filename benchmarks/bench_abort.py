"""Abort latency: from an ``AbortRequest`` being queued by the operator to the arm's stop command being issued.

A small exam-like loop (Approach -> Press -> Record -> Retract, repeated) drives a sim-like fake arm and
stethoscope whose calls block for their simulated duration scaled to wall time (``--time-scale`` real
seconds per simulated second; the arm's control loop ticks every millisecond and ends a motion at once
when stopped). The arm is wrapped in :class:`auscultate.adapters.safety.SafeArm`, so the stop goes through the
safety layer. An operator thread queues an ``AbortRequest`` at a seeded random moment of the cycle.

Two ways for the exam to react, measured in the same run:

* ``between-calls`` (baseline): the loop polls the operator before each device call, so an abort waits for
  the current blocking call (a press, a 10 s recording) to finish;
* ``watcher``: the same loop with the operator wrapped in :class:`auscultate.adapters.safety.AbortWatcher`, whose
  thread polls the operator every ``--poll-ms`` and calls ``arm.stop`` at once, while the loop's device
  call is still blocked (the stop is not serialised behind it: SafeArm holds no lock); the loop still
  gets every message, the abort included.

Latency = ``t(stop command reaches the arm) - t(AbortRequest queued)``, ``time.perf_counter``. Prints p50,
p95 and max per mode and the baseline/watcher ratio; ``--json`` prints the same as JSON.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from auscultate.adapters.contracts import Arm, Operator, OperatorInput, Stethoscope
from auscultate.adapters.safety import AbortWatcher, SafeArm, SafetyLimits
from auscultate.logs.messages import (
    AbortRequest,
    ArmState,
    Audio,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PressRequest,
    PressResult,
    RecordRequest,
    RetractRequest,
    Stopped,
    StopRequest,
)

POSE = (0.4, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0)
TICK_S = 0.001  # the fake arm's control period (wall time)


class TimedArm(Arm):
    """Motions block for ``duration * scale`` wall seconds, ticking every millisecond; ``stop`` ends them."""

    def __init__(self, scale: float) -> None:
        self.scale = scale
        self._stop = threading.Event()
        self.stop_times: list[float] = []

    def _run(self, sim_s: float) -> bool:
        end = time.perf_counter() + sim_s * self.scale
        while time.perf_counter() < end:
            if self._stop.wait(TICK_S):
                return False
        return True

    def home(self, req: HomeRequest) -> MoveResult:
        return MoveResult(ok=self._run(3.0), pose=POSE, duration_s=3.0)

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        return MoveResult(ok=self._run(2.0), pose=req.pose, duration_s=2.0)

    def press(self, req: PressRequest) -> PressResult:
        ok = self._run(3.0)
        t = np.linspace(0.0, 3.0, 31)
        f = np.clip(t - 2.0, 0.0, None) * 7.0
        return PressResult(
            ok, float(f[-1]), 0.09, 3.0, POSE, t, f, f / 800.0, reason="reached" if ok else "stopped"
        )

    def retract(self, req: RetractRequest) -> MoveResult:
        return MoveResult(
            ok=self._run(req.distance / req.speed), pose=POSE, duration_s=req.distance / req.speed
        )

    def stop(self, req: StopRequest) -> Stopped:
        self.stop_times.append(time.perf_counter())
        self._stop.set()
        return Stopped(pose=POSE, detail=req.reason)

    def state(self) -> ArmState:
        return ArmState(joints=(0.0,) * 6, pose=POSE, wrench=(0.0,) * 6)

    def reset(self) -> None:
        self._stop.clear()
        self.stop_times.clear()


class TimedStethoscope(Stethoscope):
    def __init__(self, scale: float, arm: TimedArm) -> None:
        self.scale, self.arm = scale, arm

    def record(self, req: RecordRequest) -> Audio:
        self.arm._run(req.seconds)  # a recording is cut short by the same stop (the arm lifts off)
        return Audio(samples=np.zeros(16, dtype=np.float32), sample_rate=4000, device_id="bench")


class QueueOperator(Operator):
    """A thread-safe operator: another thread queues messages, ``poll`` drains them (like the console)."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[OperatorInput] = queue.SimpleQueue()

    def put(self, m: OperatorInput) -> None:
        self._q.put(m)

    def poll(self) -> list[OperatorInput]:
        out: list[OperatorInput] = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out


@dataclass
class Trial:
    latency_s: float
    state: str


def _steps(arm: Arm, steth: Stethoscope) -> list[tuple[str, Callable[[], object]]]:
    press = PressRequest(
        direction=(0.0, 0.0, -1.0), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.1
    )
    return [
        ("Approach", lambda: arm.move_linear(MoveLinearRequest(pose=POSE, v_max=0.065, w_max=1.0))),
        ("Press", lambda: arm.press(press)),
        ("Record", lambda: steth.record(RecordRequest(seconds=10.0, structure="heart"))),
        (
            "Retract",
            lambda: arm.retract(RetractRequest(direction=(0.0, 0.0, 1.0), distance=0.08, speed=0.03)),
        ),
    ]


def run_trial(mode: str, delay_s: float, scale: float, poll_s: float) -> Trial:
    """One exam-like run until the abort; the only difference between modes is the operator wrapper."""
    raw = TimedArm(scale)
    arm = SafeArm(raw, SafetyLimits(), lambda a: None, lambda c: None)
    steth = TimedStethoscope(scale, raw)
    queue_op = QueueOperator()
    operator: Operator = AbortWatcher(queue_op, arm, poll_s=poll_s) if mode == "watcher" else queue_op
    queued_at: list[float] = []
    state = "Idle"

    def operator_thread() -> None:
        time.sleep(delay_s)
        queued_at.append(time.perf_counter())
        queue_op.put(AbortRequest(reason="bench abort", operator="bench"))

    t_op = threading.Thread(target=operator_thread)
    operator.connect()
    t_op.start()
    abort_state = ""
    try:
        for _ in range(1000):
            for name, call in _steps(arm, steth):
                if any(isinstance(m, AbortRequest) for m in operator.poll()):
                    abort_state = state
                    arm.stop(StopRequest(reason="bench abort"))  # the exam's own abort path
                    break
                state = name
                call()
            if abort_state:
                break
    finally:
        t_op.join()
        operator.disconnect()
    return Trial(raw.stop_times[0] - queued_at[0], abort_state)


def _stats(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "max_ms": float(a.max()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench abort", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="aborts per mode (default 20)")
    ap.add_argument(
        "--time-scale", type=float, default=0.01, help="wall seconds per simulated second (default 0.01)"
    )
    ap.add_argument("--poll-ms", type=float, default=1.0, help="watcher poll period in ms (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.time_scale <= 0 or args.poll_ms <= 0:
        print("error: --trials must be >= 1, --time-scale and --poll-ms > 0", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    cycle_s = (2.0 + 3.0 + 10.0 + 0.08 / 0.03) * args.time_scale
    delays = rng.uniform(0.0, cycle_s, size=args.trials)
    results: dict[str, dict[str, object]] = {}
    for mode in ("between-calls", "watcher"):
        trials = [run_trial(mode, float(d), args.time_scale, args.poll_ms / 1e3) for d in delays]
        lat = [t.latency_s for t in trials]
        st = _stats(lat)
        results[mode] = {
            **st,
            # what a real-time exam would see: only the baseline's latency scales with the calls' durations
            "p50_sim_s": st["p50_ms"] / 1e3 / args.time_scale if mode == "between-calls" else None,
            "trials": len(trials),
            "states": sorted({t.state for t in trials}),
        }
    base, cand = results["between-calls"], results["watcher"]
    ratio = {
        "p50": float(base["p50_ms"]) / float(cand["p50_ms"]),  # type: ignore[arg-type]
        "p95": float(base["p95_ms"]) / float(cand["p95_ms"]),  # type: ignore[arg-type]
    }
    out = {
        "time_scale": args.time_scale,
        "poll_ms": args.poll_ms,
        "modes": results,
        "ratio_baseline_over_watcher": ratio,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"abort latency (AbortRequest queued -> arm stop), {args.trials} aborts/mode, time scale {args.time_scale}"
    )
    for col in (
        "mode",
        "p50 ms",
        "p95 ms",
        "max ms",
        "p50 in sim time",
        "states hit",
        "p50 ratio vs baseline",
    ):
        t.add_column(col, justify="right")
    for mode, r in results.items():
        t.add_row(
            mode,
            f"{r['p50_ms']:.2f}",
            f"{r['p95_ms']:.2f}",
            f"{r['max_ms']:.2f}",
            f"{r['p50_sim_s']:.2f} s" if mode == "between-calls" else "-",
            ",".join(r["states"]),  # type: ignore[arg-type]
            f"{float(base['p50_ms']) / float(r['p50_ms']):.1f}x",  # type: ignore[arg-type]
        )
    Console(width=150).print(t)
    print(
        "baseline = poll the operator between blocking device calls; watcher = a thread polls every "
        f"{args.poll_ms:g} ms and stops the arm during the call. 'p50 in sim time' = latency / time scale "
        "(what a real-time exam would see for the baseline; the watcher's latency does not scale with it)."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

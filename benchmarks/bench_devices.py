"""Device benchmarks: Zenoh loopback round trips and simulated device work vs real time.

Measured in one run, each against a baseline measured in the same run:

* ``record(10 s)`` over Zenoh on loopback (server in a separate process), round trip median and p99,
  against the same call on the in-process simulated stethoscope (ratio = Zenoh / in-process);
* ``scan`` over Zenoh against the in-process simulated camera;
* a whole simulated exam's device work (scan front; 4 heart + 4 lung regions x N attempts of approach,
  press to 7 N, record 10 s, retract; scan back; 4 lung regions x N; home), in-process and over Zenoh:
  simulated seconds / wall seconds (target >= 50) - the exam's planning compute is not included.

``python -m auscultate.benchmarks.bench_devices [--json] [--attempts 4] [--n-record 20] [--n-scan 8]``
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.adapters.contracts import DeviceFault, Devices, SimClock
from auscultate.adapters.factory import make_devices
from auscultate.adapters.sim.patient import Patient
from auscultate.logs.messages import (
    HomeRequest,
    MoveLinearRequest,
    PressRequest,
    RecordRequest,
    RetractRequest,
    ScanRequest,
)
from auscultate.planning.motion import approach_pose
from auscultate.planning.types import HEART_LANDMARKS, LUNG_BACK_LANDMARKS, LUNG_FRONT_LANDMARKS

REPO = Path(__file__).resolve().parents[1]
V, W = 0.065, 1.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_server(seed: int, bmi: float) -> tuple[subprocess.Popen[str], str]:
    ep = f"tcp/127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [
        sys.executable,
        "-m",
        "auscultate.adapters.zenoh.cli",
        "--sim",
        "--listen",
        ep,
        "--seed",
        str(seed),
        "--bmi",
        str(bmi),
    ]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"device server exited: {proc.stderr.read() if proc.stderr else ''}")
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r and proc.stdout.readline().startswith("READY"):
            return proc, ep
    proc.kill()
    raise RuntimeError("device server did not start")


def _targets(
    patient: Patient, side: str, names: tuple[str, ...], attempts: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Surface points (base frame) within 3 cm of each true landmark, with smooth outward normals."""
    import trimesh

    body = patient.body
    assert body.profile is not None
    t = patient.world_from_body[side]
    out = []
    for name in names:
        for _ in range(attempts):
            r, a = 0.03 * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            x, y = body.landmarks[name][0] + r * np.cos(a), body.landmarks[name][1] + r * np.sin(a)
            p = body.profile.surface_point(float(x), float(y), side)  # type: ignore[arg-type]
            closest, _d, tri = body.mesh.nearest.on_surface(p[None])
            face = body.faces[int(tri[0])]
            bary = trimesh.triangles.points_to_barycentric(body.vertices[face][None], closest)[0]
            n = (body.vertex_normals[face] * bary[:, None]).sum(axis=0)
            n /= np.linalg.norm(n)
            out.append((t[:3, :3] @ closest[0] + t[:3, 3], t[:3, :3] @ n))
    return out


def exam_plan(seed: int, bmi: float, attempts: int) -> list[tuple[str, list[tuple[np.ndarray, np.ndarray]]]]:
    p = Patient.generate(seed, bmi=bmi)
    rng = np.random.default_rng(seed)
    return [
        ("front", _targets(p, "front", HEART_LANDMARKS + LUNG_FRONT_LANDMARKS, attempts, rng)),
        ("back", _targets(p, "back", LUNG_BACK_LANDMARKS, attempts, rng)),
    ]


def run_exam(
    devices: Devices, clock: SimClock, plan: list[tuple[str, list[tuple[np.ndarray, np.ndarray]]]]
) -> dict[str, float]:
    """Replay the exam's device requests; returns simulated and wall seconds and counts."""
    t_sim0 = clock.now_ns()
    t0 = time.perf_counter()
    presses = faults = 0
    for side, targets in plan:
        devices.camera.scan(ScanRequest(side=side))  # type: ignore[arg-type]
        for p, n in targets:
            try:
                devices.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V, w_max=W))
                pr = devices.arm.press(
                    PressRequest(
                        direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.11
                    )  # type: ignore[arg-type]
                )
                devices.stethoscope.record(RecordRequest(seconds=10.0, structure="lung"))
                devices.arm.retract(RetractRequest(direction=tuple(n), distance=pr.travel_m, speed=V))  # type: ignore[arg-type]
                presses += 1
            except DeviceFault:
                faults += 1
        devices.arm.home(HomeRequest(v_max=V, w_max=W))
    wall = time.perf_counter() - t0
    sim = (clock.now_ns() - t_sim0) * 1e-9
    return {"sim_s": sim, "wall_s": wall, "ratio": sim / wall, "presses": presses, "faults": faults}


def _stat(ts: np.ndarray) -> dict[str, float]:
    return {
        "median_ms": float(np.median(ts) * 1e3),
        "p99_ms": float(np.percentile(ts, 99) * 1e3),
        "n": int(ts.size),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="bench_devices", description=__doc__.split("\n")[0] if __doc__ else None
    )
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--bmi", type=float, default=27.0)
    ap.add_argument("--attempts", type=int, default=4, help="attempts per region in the exam script")
    ap.add_argument("--n-record", type=int, default=20)
    ap.add_argument("--n-scan", type=int, default=8)
    ap.add_argument("--no-zenoh", action="store_true", help="only the in-process measurements")
    a = ap.parse_args(argv)

    res: dict[str, Any] = {"seed": a.seed, "bmi": a.bmi, "attempts": a.attempts}
    plan = exam_plan(a.seed, a.bmi, a.attempts)
    clock = SimClock()
    local, _world = make_devices("sim", seed=a.seed, clock=clock, bmi=a.bmi)
    local.connect()
    sides: list[tuple[str, Devices, SimClock]] = [("inproc", local, clock)]
    proc = None
    if not a.no_zenoh:
        proc, ep = _start_server(a.seed, a.bmi)
        zclock = SimClock()
        remote, _ = make_devices("zenoh", seed=a.seed, clock=zclock, connect=ep)
        remote.connect()
        sides.append(("zenoh", remote, zclock))
    try:
        # the stethoscope on the chest (full synthesis), then interleaved timings so that the load of the
        # machine affects the baseline and the Zenoh calls alike
        p, n = plan[0][1][0]
        for _name, dev, _clk in sides:
            dev.camera.scan(ScanRequest(side="front"))
            dev.arm.move_linear(MoveLinearRequest(pose=approach_pose(p, n, 0.08), v_max=V, w_max=W))
            dev.arm.press(
                PressRequest(
                    direction=tuple(-n), speed=0.03, force_target=7.0, force_limit=15.0, max_travel=0.11
                )
            )  # type: ignore[arg-type]
        for op, count, call in (
            (
                "record",
                a.n_record,
                lambda d: d.stethoscope.record(RecordRequest(seconds=10.0, structure="heart")),
            ),
            ("scan", a.n_scan, lambda d: d.camera.scan(ScanRequest(side="front"))),
        ):
            times: dict[str, list[float]] = {name: [] for name, _d, _c in sides}
            for _name, dev, _clk in sides:
                call(dev)  # warm-up
            for _ in range(count):
                for name, dev, _clk in sides:
                    t = time.perf_counter()
                    call(dev)
                    times[name].append(time.perf_counter() - t)
            for name in times:
                res[f"{op}_{name}"] = _stat(np.asarray(times[name]))
        for name, dev, clk in sides:
            dev.arm.home(HomeRequest(v_max=V, w_max=W))
            res[f"exam_{name}"] = run_exam(dev, clk, plan)
    finally:
        for name, dev, _clk in sides:
            if name == "zenoh":
                dev.disconnect()
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=20)
    if a.json:
        print(json.dumps(res, indent=2, sort_keys=True))
        return 0
    from rich.console import Console
    from rich.table import Table

    tab = Table(title=f"device benchmarks (seed {a.seed}, BMI {a.bmi})")
    for col in ("measure", "in-process (baseline)", "zenoh loopback", "ratio zenoh / in-process"):
        tab.add_column(col)
    for key, label in (("record", "record(10 s) round trip"), ("scan", "scan round trip")):
        b = res[f"{key}_inproc"]
        z = res.get(f"{key}_zenoh")
        tab.add_row(
            label,
            f"median {b['median_ms']:.1f} ms, p99 {b['p99_ms']:.1f} ms",
            f"median {z['median_ms']:.1f} ms, p99 {z['p99_ms']:.1f} ms" if z else "-",
            f"{z['median_ms'] / b['median_ms']:.2f}x" if z else "-",
        )
    e = res["exam_inproc"]
    ez = res.get("exam_zenoh")
    tab.add_row(
        "exam device work: sim s / wall s (target >= 50x)",
        f"{e['sim_s']:.0f} s / {e['wall_s']:.2f} s = {e['ratio']:.0f}x real time",
        f"{ez['sim_s']:.0f} s / {ez['wall_s']:.2f} s = {ez['ratio']:.0f}x real time" if ez else "-",
        f"{e['wall_s'] and ez['wall_s'] / e['wall_s']:.2f}x wall" if ez else "-",
    )
    Console().print(tab)
    print(f"presses: {e['presses']} ok, {e['faults']} device faults (unreachable / collision) per exam")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

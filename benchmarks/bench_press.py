"""Benchmark: the same presses in the default cell and in the MuJoCo cell, side by side.

``auscultate bench press [--patients 3] [--tilt-deg 0 20] [--hold-s 10] [--out DIR] [--json]``

For each patient (seeds 0..N-1) and each tilt of the press direction off the inward surface normal, both
worlds home, scan the front, move 3 cm off the same chest point and press at 0.03 m/s to the 7 N target
(limit 15 N) holding ``--hold-s`` s. Per world: force overshoot at contact (peak minus 7 N), time from the
first touch to settle within 0.15 N of 7 N for good, steady-state error (mean of the last 2 s against
7 N), the chest piece's lateral slip on the skin during the hold (mm, the contact point's largest move
along the skin from where the target was reached; the one-axis default model cannot
slip: 0 by construction), the peak joint torque as a fraction of its limit (the kinematic default arm has
no torques: "-"), and the wall time per simulated second. The default world is the baseline. The force
trace of the first press in each world is plotted (PNG, when matplotlib is installed) and logged to a Rerun
recording (``press.rrd``) under ``--out`` (default ``runs/bench_press``).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

BAND_N = 0.15
TARGET_N = 7.0


def press_metrics(t: np.ndarray, f: np.ndarray, depth: np.ndarray) -> dict[str, float]:
    """Overshoot, settle time (from the first touch), steady-state error of one force trace."""
    touched = np.nonzero(depth > 0)[0]
    t_touch = float(t[touched[0]]) if len(touched) else math.nan
    # the settle band is judged on a 0.1 s moving mean (the sensor noise alone, 0.08 N rms, leaves a 0.15 N
    # band now and then)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    k = max(1, int(round(0.1 / dt)))
    fm = np.convolve(f, np.ones(k) / k, mode="same") if len(f) > k else f
    out = np.nonzero(np.abs(fm[: len(f) - k // 2] - TARGET_N) > BAND_N)[0]
    if len(out) == 0:
        t_settle = 0.0
    elif out[-1] >= len(f) - k // 2 - 1:
        t_settle = math.nan  # never settled
    else:
        t_settle = float(t[out[-1] + 1]) - t_touch
    tail = f[t >= t[-1] - 2.0]
    return {
        "overshoot_n": max(0.0, float(np.max(f)) - TARGET_N),
        "settle_s": t_settle,
        "steady_error_n": abs(float(np.mean(tail)) - TARGET_N),
    }


def surface_target(pc: Any) -> tuple[np.ndarray, np.ndarray]:
    """The scanned chest point nearest the cloud's median (in y-z) and its outward normal (1.5 cm mean)."""
    pts = pc.points.astype(np.float64)
    nrm = pc.normals.astype(np.float64)
    c = np.median(pts, axis=0)
    i = int(np.argmin(np.linalg.norm(pts[:, 1:] - c[1:], axis=1)))
    n = nrm[np.linalg.norm(pts - pts[i], axis=1) < 0.015].mean(axis=0)
    return pts[i], n / np.linalg.norm(n)


def run_press(world_name: str, seed: int, tilt_deg: float, hold_s: float) -> dict[str, Any]:
    from auscultate.adapters.contracts import SimClock
    from auscultate.adapters.sim import make_sim_devices
    from auscultate.logs import messages as m
    from auscultate.planning.motion import approach_pose

    clock = SimClock()
    devices, world = make_sim_devices(seed, clock, world=world_name)
    arm = devices.arm
    arm.home(m.HomeRequest(v_max=0.065, w_max=1.0))
    p, n = surface_target(devices.camera.scan(m.ScanRequest(side="front")))
    arm.move_linear(m.MoveLinearRequest(pose=approach_pose(p, n, 0.03), v_max=0.065, w_max=1.0))
    a = np.cross(n, [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    tilt = math.radians(tilt_deg)
    d = -(math.cos(tilt) * n + math.sin(tilt) * a)
    t0 = time.perf_counter()
    pr = arm.press(m.PressRequest(direction=tuple(d), speed=0.03, force_target=TARGET_N, force_limit=15.0,
                                  max_travel=0.06, hold_s=hold_s))  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    t = np.asarray(pr.trace_t, dtype=np.float64)
    f = np.asarray(pr.trace_force, dtype=np.float64)
    depth = np.asarray(pr.trace_depth, dtype=np.float64)
    row: dict[str, Any] = {"world": world_name, "seed": seed, "tilt_deg": tilt_deg, "reason": pr.reason,
                           "final_force_n": pr.force_n, "wall_per_sim_s": wall / max(pr.duration_s, 1e-9)}
    row.update(press_metrics(t, f, depth))
    tel = getattr(arm, "telemetry", None)
    if tel is not None and tel.contact_xyz and math.isfinite(tel.t_reach):
        tt = np.asarray(tel.t, dtype=np.float64)
        xyz = np.asarray(tel.contact_xyz)
        # contact positions from the moment the target was reached (the hold) to the end
        k0 = max(0, len(xyz) - int(np.sum(tt >= tel.t_reach)))
        hold = xyz[k0:]
        # tangential only: the contact point also moves along the normal as the tissue settles
        nrm = world.contact_normal if world.contact_normal is not None else n
        disp = hold - hold[0]
        tang = disp - np.outer(disp @ nrm, nrm)
        row["slip_mm"] = float(np.max(np.linalg.norm(tang, axis=1))) * 1e3 if len(hold) else math.nan
        row["tau_frac"] = float(tel.tau_frac_max)
    else:
        row["slip_mm"] = 0.0
        row["tau_frac"] = math.nan
    row["trace"] = (t.tolist(), f.tolist())
    return row


def _median(rows: list[dict[str, Any]], key: str) -> float:
    v = [float(r[key]) for r in rows if r[key] is not None and math.isfinite(float(r[key]))]
    return statistics.median(v) if v else math.nan


def _plot(rows: list[dict[str, Any]], out: Path) -> list[str]:
    written = []
    first: dict[str, dict[str, Any]] = {}
    for r in rows:
        first.setdefault(r["world"], r)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(8, 4))
        for w, r in first.items():
            t, f = r["trace"]
            ax.plot(t, f, label=f"{w} (seed {r['seed']}, tilt {r['tilt_deg']:.0f} deg)", lw=1)
        ax.axhline(TARGET_N, color="k", lw=0.5)
        ax.axhspan(TARGET_N - BAND_N, TARGET_N + BAND_N, color="0.85")
        ax.set_xlabel("time since press start (s)")
        ax.set_ylabel("sensed force (N)")
        ax.legend()
        fig.tight_layout()
        png = out / "press_force.png"
        fig.savefig(png, dpi=120)
        plt.close(fig)
        written.append(str(png))
    except ImportError:
        pass
    import rerun as rr

    rec = rr.RecordingStream("auscultate_bench_press")
    rrd = out / "press.rrd"
    rec.save(rrd)
    for w, r in first.items():
        t, f = r["trace"]
        rec.log(f"press/{w}/force", rr.SeriesLines(names=[f"{w} force (N)"]), static=True)
        rec.send_columns(f"press/{w}/force", indexes=[rr.TimeColumn("press_time", duration=np.asarray(t))],
                         columns=rr.Scalars.columns(scalars=np.asarray(f, dtype=np.float64)))
    rec.flush()
    written.append(str(rrd))
    return written


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench press", description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=3)
    ap.add_argument("--tilt-deg", type=float, nargs="+", default=[0.0, 20.0])
    ap.add_argument("--hold-s", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("runs/bench_press"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.patients < 1 or not 0.0 <= a.hold_s <= 60.0:
        print("error: --patients must be at least 1 and --hold-s in [0, 60]")
        return 2
    rows = [run_press(w, s, tilt, a.hold_s) for s in range(a.patients) for tilt in a.tilt_deg
            for w in ("default", "mujoco")]
    a.out.mkdir(parents=True, exist_ok=True)
    files = _plot(rows, a.out)
    keys = ("overshoot_n", "settle_s", "steady_error_n", "slip_mm", "tau_frac", "wall_per_sim_s")
    summary = {w: {k: _median([r for r in rows if r["world"] == w], k) for k in keys} for w in ("default", "mujoco")}
    reasons = {w: sorted({r["reason"] for r in rows if r["world"] == w}) for w in ("default", "mujoco")}
    if a.json:
        print(json.dumps({"summary": summary, "reasons": reasons, "files": files,
                          "rows": [{k: v for k, v in r.items() if k != "trace"} for r in rows]}, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    from auscultate.benchmarks import machine

    tab = Table(title=f"bench press: {a.patients} patients x tilts {a.tilt_deg} deg, {a.hold_s:.0f} s hold; "
                      "medians; baseline = default world")
    tab.add_column("metric")
    tab.add_column("default")
    tab.add_column("mujoco")
    tab.add_column("mujoco / default")
    names = {"overshoot_n": "force overshoot at contact (N)", "settle_s": "settle within 0.15 N of 7 N (s)",
             "steady_error_n": "steady-state error (N)", "slip_mm": "lateral slip in the hold (mm)",
             "tau_frac": "peak joint torque / limit", "wall_per_sim_s": "wall s per simulated s"}
    for k in keys:
        dv, mv = summary["default"][k], summary["mujoco"][k]
        ratio = f"{mv / dv:.2f}" if math.isfinite(dv) and math.isfinite(mv) and dv > 0 else "-"
        tab.add_row(names[k], "-" if math.isnan(dv) else f"{dv:.3f}", "-" if math.isnan(mv) else f"{mv:.3f}", ratio)
    Console().print(tab)
    print(f"press reasons: default {reasons['default']}, mujoco {reasons['mujoco']}")
    print("per press (world seed tilt: overshoot N, settle s, error N, slip mm, torque frac):")
    for r in rows:
        print(f"  {r['world']:7s} {r['seed']} {r['tilt_deg']:4.0f}: {r['overshoot_n']:.3f} {r['settle_s']:.3f} "
              f"{r['steady_error_n']:.3f} {r['slip_mm']:.2f} {r['tau_frac']:.3f} ({r['reason']})")
    print("files: " + ", ".join(files))
    print(f"machine: {machine()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

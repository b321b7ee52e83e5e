"""Benchmark: whole simulated exams, BO against RO (registration only), in the paper's Table II terms.

``auscultate bench exam [--patients 20] [--json] [--wall-runs 0] [--workers N | --scheduler ADDR] [--set K=V]
[--world default|mujoco|both] [--policies bo,ro,bo-plus]``

Each method runs on the same simulated patients (BMI spread evenly over 17-36, seeds 0..N-1). Per
method: registration time (wall seconds of computation, front + back), total exam time (simulated
seconds of motion under the paper's limits, presses and 10 s recordings, plus the registration
computation), the number of auscultations, and per patient the average and the minimum over regions
of the best quality found. Quality is reported twice: the TRUE quality of the simulated field at the
best point of each region (the analogue of the paper's human ratings), and the exam's own estimate.
The paper's four subjects are printed beside ours.

``--workers N`` runs the exams on a local Dask cluster of N worker processes, ``--scheduler
tcp://HOST:8786`` on an existing one (one task per exam; needs ``auscultate[fleet]``): the figures
depend on the seeds alone, so they are the same whatever the number of workers, except the
registration's wall time (and the total, which adds it), a timing of the machine. ``--set`` changes
the protocol for every exam (e.g. a tiny study for a test).

``--wall-runs K`` also times the default full exam (``auscultate exam`` with the Rerun recording
saved) K times on this machine and reports the median wall time (target at most 60 s), against the
same exam with ``--rerun none`` as the baseline in the same run.

``--world mujoco`` runs the exams in the MuJoCo cell (docs/mujoco.md); ``both`` runs the study in each
world and prints their rows together, the default world's as the baseline (the wall-time runs then time
the exam in each world).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

#: Zhu et al. 2022, Table II (human-rated qualities).
PAPER = {
    "BO": [(171, 538, 22, 0.727, 0.438), (183, 496, 18, 0.716, 0.531), (177, 1155, 37, 0.552, 0.375), (148, 694, 21, 0.635, 0.469)],
    "RO": [(171, 370, 12, 0.648, 0.312), (183, 434, 12, 0.651, 0.312), (177, 442, 12, 0.484, 0.0), (148, 495, 12, 0.599, 0.375)],
}


#: BO is the paper's method, RO its registration-only baseline, BO-PLUS our improved search
POLICIES = ("bo", "ro", "bo-plus")


def run_one(seed: int, bmi: float, policy: str, tmp: Path, overrides: tuple[str, ...] = (),
            world_name: str = "default") -> dict[str, Any]:
    from auscultate.adapters.contracts import SimClock
    from auscultate.adapters.factory import make_devices
    from auscultate.statemachine.config import load_config
    from auscultate.statemachine.exam import default_components
    from auscultate.statemachine.runner import RunOptions, run_with_devices, session_id_for

    cfg = load_config(None, [*overrides, f"bo.policy={policy}"])
    comp = default_components()
    reg_wall: list[float] = []
    inner = comp.register

    def timed_register(*a: Any, **k: Any) -> Any:
        t0 = time.perf_counter()
        r = inner(*a, **k)
        reg_wall.append(time.perf_counter() - t0)
        return r

    comp.register = timed_register
    clock = SimClock()
    devices, world = make_devices("sim", seed=seed, clock=clock, sample_rate=cfg.recording.sample_rate, bmi=bmi,
                                  world=world_name)
    assert world is not None
    out = tmp / f"{policy}-{seed}"
    out.mkdir()
    sid = session_id_for(seed, cfg)
    oc = run_with_devices(cfg, RunOptions(seed=seed, rerun="none", components=comp, world=world_name), devices, clock, out, sid,
                          world.patient.pseudonym, world=world)
    true_q, est_q = [], []
    for r in oc.summary["regions"]:
        est_q.append(r["best_quality"] if r["best_quality"] is not None else 0.0)
        if r["best_location"] is None:
            true_q.append(0.0)
        else:
            true_q.append(float(world.patient.true_quality(r["structure"], r["side"], np.asarray(r["best_location"]))))
    reg = float(sum(reg_wall))
    return {
        "seed": seed, "bmi": bmi, "policy": policy, "world": world_name, "outcome": oc.summary["outcome"],
        "registration_time_s": reg, "sim_time_s": oc.summary["sim_time_s"], "total_time_s": oc.summary["sim_time_s"] + reg,
        "auscultations": oc.summary["auscultations"],
        "avg_max_true": float(np.mean(true_q)), "min_max_true": float(np.min(true_q)),
        "avg_max_est": float(np.mean(est_q)), "min_max_est": float(np.min(est_q)),
    }


def run_task(job: tuple[Any, ...], overrides: tuple[str, ...] = ()) -> dict[str, Any]:
    """One exam of the study as a task (in process or on a Dask worker): its own temporary folder."""
    seed, bmi, policy = job[:3]
    world_name = job[3] if len(job) > 3 else "default"
    with tempfile.TemporaryDirectory() as d:
        return run_one(seed, bmi, policy, Path(d), overrides, world_name)


def study(patients: int, overrides: tuple[str, ...] = (), client: Any = None, on_done: Any = None,
          world_name: str = "default", policies: tuple[str, ...] = POLICIES) -> list[dict[str, Any]]:
    """Every (patient, policy) exam of the study, in that order, on ``client`` when given."""
    from auscultate.replay.cluster import map_ordered

    bmis = np.linspace(17.0, 36.0, patients) if patients > 1 else np.array([26.0])
    jobs: list[tuple[Any, ...]] = [(i, round(float(bmi), 1), policy) for i, bmi in enumerate(bmis) for policy in policies]
    if world_name != "default":
        jobs = [(*j, world_name) for j in jobs]
    return map_ordered(run_task, jobs, client, tuple(overrides), on_done=on_done, key_prefix="bench-exam")


def summarize(rows: list[dict[str, Any]], method: str) -> dict[str, Any]:
    r = [x for x in rows if x["policy"] == method.lower()]
    return {
        "method": method,
        "patients": len(r),
        "registration_time_s": float(np.mean([x["registration_time_s"] for x in r])),
        "total_time_s": float(np.mean([x["total_time_s"] for x in r])),
        "total_time_s_max": float(np.max([x["total_time_s"] for x in r])),
        "auscultations": float(np.mean([x["auscultations"] for x in r])),
        "avg_max_quality": float(np.mean([x["avg_max_true"] for x in r])),
        "min_max_quality": float(np.mean([x["min_max_true"] for x in r])),
        "worst_min_max_quality": float(np.min([x["min_max_true"] for x in r])),
        "avg_max_quality_estimated": float(np.mean([x["avg_max_est"] for x in r])),
        "min_max_quality_estimated": float(np.mean([x["min_max_est"] for x in r])),
        "aborted": sum(1 for x in r if x["outcome"] != "done"),
    }


def wall_runs(k: int, world_name: str = "default") -> dict[str, Any]:
    exe = [sys.executable, "-m", "auscultate.cli", "exam", "--quiet", "--seed", "0", "--world", world_name]
    res: dict[str, list[float]] = {"save": [], "none": []}
    with tempfile.TemporaryDirectory() as d:
        for i in range(k):
            for mode in ("none", "save"):
                t0 = time.perf_counter()
                p = subprocess.run([*exe, "--rerun", mode, "--out", f"{d}/{mode}{i}"], capture_output=True, text=True)
                res[mode].append(time.perf_counter() - t0)
                if p.returncode != 0:
                    raise RuntimeError(f"exam failed ({p.returncode}): {p.stderr[-500:]}")
    return {
        "runs": k, "median_s": statistics.median(res["save"]), "max_s": max(res["save"]),
        "baseline_rerun_none_median_s": statistics.median(res["none"]),
        "all_s": res["save"], "target_s": 60.0, "world": world_name,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench exam", description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--wall-runs", type=int, default=0, help="also time the default exam K times (median wall time)")
    ap.add_argument("--workers", type=int, default=None, help="run the exams on a local Dask cluster of N workers")
    ap.add_argument("--scheduler", default=None, help="run the exams on an existing Dask cluster (tcp://HOST:8786)")
    ap.add_argument("--set", dest="set_", action="append", default=[], help="protocol override for every exam, key=value")
    ap.add_argument("--world", choices=("default", "mujoco", "both"), default="default",
                    help="simulated cell of the exams (both: each, the default world as the baseline)")
    ap.add_argument("--policies", default=",".join(POLICIES),
                    help=f"comma-separated subset of {', '.join(POLICIES)} (default: all three)")
    a = ap.parse_args(argv)
    worlds = ("default", "mujoco") if a.world == "both" else (a.world,)
    if a.patients < 1:
        print("error: --patients must be at least 1", file=sys.stderr)
        return 2
    policies = tuple(x.strip().lower() for x in a.policies.split(",") if x.strip())
    bad = [x for x in policies if x not in POLICIES]
    if bad or not policies:
        print(f"error: --policies {a.policies!r}: choose from {', '.join(POLICIES)}", file=sys.stderr)
        return 2
    from rich.console import Console
    from rich.progress import Progress

    from auscultate.replay.cluster import ClusterError, check_options, client_for
    from auscultate.statemachine.config import ConfigError, load_config

    try:
        check_options(a.workers, a.scheduler)
        load_config(None, list(a.set_))
        with client_for(a.workers, a.scheduler) as client, \
                Progress(console=Console(stderr=True), transient=True) as prog:
            task = prog.add_task("exams", total=len(policies) * a.patients * len(worlds))
            rows = [r for wn in worlds
                    for r in study(a.patients, tuple(a.set_), client, on_done=lambda: prog.advance(task), world_name=wn,
                                   policies=policies)]
    except (ClusterError, ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    methods = []
    for wn in worlds:
        for p in policies:
            mth = summarize([r for r in rows if r.get("world", "default") == wn], p.upper())
            mth["world"] = wn
            methods.append(mth)
    walls = [wall_runs(a.wall_runs, wn) for wn in worlds] if a.wall_runs > 0 else []
    wall = walls[0] if walls else None
    if a.json:
        print(json.dumps({"methods": methods, "per_patient": rows, "wall": wall, "walls": walls}, indent=2))
        return 0
    from rich.table import Table

    c = Console()
    t = Table(title=f"Simulated exams on {a.patients} patients (BMI 17-36): ours vs the paper's Table II")
    for col in ("method", "Reg. (s)", "Total (s)", "No.", "Avg. Max", "Min Max", "est. Avg/Min", "aborted"):
        t.add_column(col, justify="right")
    for mth in methods:
        label = f"ours {mth['method']}" + (f" ({mth['world']})" if len(worlds) > 1 or mth["world"] != "default" else "")
        t.add_row(label, f"{mth['registration_time_s']:.1f}", f"{mth['total_time_s']:.0f} (max {mth['total_time_s_max']:.0f})",
                  f"{mth['auscultations']:.1f}", f"{mth['avg_max_quality']:.3f}", f"{mth['min_max_quality']:.3f}",
                  f"{mth['avg_max_quality_estimated']:.2f}/{mth['min_max_quality_estimated']:.2f}", str(mth["aborted"]))
    for paper_method, subj in PAPER.items():
        for i, (reg, tot, n, avg, mn) in enumerate(subj, 1):
            t.add_row(f"paper {paper_method} s{i}", str(reg), str(tot), str(n), f"{avg:.3f}", f"{mn:.3f}", "", "")
    c.print(t)
    for wn in worlds[1:]:
        for mb in (x for x in methods if x["world"] == wn):
            base = next(x for x in methods if x["world"] == worlds[0] and x["method"] == mb["method"])
            c.print(f"{wn} vs {worlds[0]} world, {mb['method']}: avg best quality {mb['avg_max_quality']:.3f} vs "
                    f"{base['avg_max_quality']:.3f} ({mb['avg_max_quality'] / max(base['avg_max_quality'], 1e-9):.2f}x), "
                    f"min best {mb['min_max_quality']:.3f} vs {base['min_max_quality']:.3f}, "
                    f"aborted {mb['aborted']} vs {base['aborted']}")
    bo = next((x for x in methods if x["method"] == "BO"), None)
    ro = next((x for x in methods if x["method"] == "RO"), None)
    if bo is not None and ro is not None:
        c.print(f"BO/RO avg best quality: {bo['avg_max_quality'] / max(ro['avg_max_quality'], 1e-9):.2f}x; "
                f"BO min best {bo['min_max_quality']:.3f} vs RO {ro['min_max_quality']:.3f}; "
                f"BO mean total time {bo['total_time_s']:.0f} s vs the paper's best BO session 496 s")
    for wall in walls:
        c.print(f"default exam ({wall['world']} world) wall time over {wall['runs']} runs: median {wall['median_s']:.1f} s "
                f"(max {wall['max_s']:.1f} s, target 60 s); baseline without Rerun {wall['baseline_rerun_none_median_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

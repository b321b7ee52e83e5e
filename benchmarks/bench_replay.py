"""Benchmark: replay speed and the audit view of a full simulated exam.

``auscultate bench replay [--seed N] [--runs 3] [--json]``

Records the default full exam once (the baseline: its live wall time in this run), then replays the log
``--runs`` times in process (read, re-run the exam code on the logged inputs, compare every decision),
then ``--runs`` times more with a derivation cache (``auscultate replay --cache DIR``,
:mod:`auscultate.replay.memo`) that the first replay fills: those re-run everything again except the
registrations and quality scores, reused from the first because their input, code and libraries are the
same. Builds the Rerun recording from the log (``auscultate view --save``). Reports replay speed as a
multiple of the simulated exam time (target at least 200x, issue 28) and the view build time (target
at most 10 s).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench replay", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    from auscultate.logs.mcap_log import read_log
    from auscultate.logs.rerun_view import build_recording
    from auscultate.replay.memo import DerivationCache
    from auscultate.replay.replayer import replay_log
    from auscultate.statemachine.config import ExamConfig
    from auscultate.statemachine.runner import RunOptions, run_exam

    res: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "exam"
        t0 = time.perf_counter()
        oc = run_exam(ExamConfig(), RunOptions(seed=a.seed, out=out, rerun="none"))
        res["live_wall_s"] = time.perf_counter() - t0
        res["sim_time_s"] = oc.result.sim_time_s
        walls = []
        for _ in range(a.runs):
            t0 = time.perf_counter()
            rep = replay_log(oc.log_path)
            walls.append(time.perf_counter() - t0)
            if not rep.identical:
                raise SystemExit(f"replay diverged: {rep.divergences[0].to_dict()}")
        res["decisions"] = rep.compared
        res["replay_wall_s_median"] = statistics.median(walls)
        res["replay_speed_x"] = res["sim_time_s"] / res["replay_wall_s_median"]
        res["replay_vs_live"] = res["live_wall_s"] / res["replay_wall_s_median"]
        cache = DerivationCache(Path(d) / "cache")
        t0 = time.perf_counter()
        rep = replay_log(oc.log_path, cache=cache)
        res["filling_wall_s"] = time.perf_counter() - t0
        res["cache_entries"] = cache.misses
        warm = []
        for _ in range(a.runs):
            fresh = DerivationCache(Path(d) / "cache")  # a fresh process's view: entries read from the folder
            t0 = time.perf_counter()
            rep = replay_log(oc.log_path, cache=fresh)
            warm.append(time.perf_counter() - t0)
            if not rep.identical or fresh.misses:
                raise SystemExit(f"cached replay diverged or derived again: {rep.divergences[:1]}, {fresh.misses} misses")
        res["cached_wall_s_median"] = statistics.median(warm)
        res["cached_speed_x"] = res["sim_time_s"] / res["cached_wall_s_median"]
        t0 = time.perf_counter()
        events = read_log(oc.log_path)
        build_recording(events, save=Path(d) / "view.rrd")
        res["view_save_s"] = time.perf_counter() - t0
        res["log_mb"] = oc.log_path.stat().st_size / 1e6
    res["targets"] = {"replay_speed_x": 200.0, "view_save_s": 10.0}
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"Replay of a full simulated exam (seed {a.seed}, {res['sim_time_s']:.0f} s simulated, "
                    f"{res['decisions']} decisions, log {res['log_mb']:.1f} MB)")
    for col in ("", "wall s", "x simulated time", "x live exam"):
        t.add_column(col, justify="right")
    t.add_row("live exam (baseline)", f"{res['live_wall_s']:.2f}", f"{res['sim_time_s'] / res['live_wall_s']:.0f}", "1.00")
    t.add_row(f"replay (median of {a.runs})", f"{res['replay_wall_s_median']:.2f}", f"{res['replay_speed_x']:.0f}",
              f"{res['replay_vs_live']:.2f}")
    t.add_row("replay --cache, filling it", f"{res['filling_wall_s']:.2f}",
              f"{res['sim_time_s'] / res['filling_wall_s']:.0f}", f"{res['live_wall_s'] / res['filling_wall_s']:.2f}")
    t.add_row(f"replay --cache, reusing its {res['cache_entries']} (median of {a.runs})", f"{res['cached_wall_s_median']:.2f}",
              f"{res['cached_speed_x']:.0f}", f"{res['live_wall_s'] / res['cached_wall_s_median']:.2f}")
    t.add_row("view --save (.rrd)", f"{res['view_save_s']:.2f}", "", "")
    Console().print(t)
    import os

    print(f"targets: replay >= 200x simulated time: {'met' if res['replay_speed_x'] >= 200 else 'NOT met'} "
          f"deriving everything, {'met' if res['cached_speed_x'] >= 200 else 'NOT met'} reusing the registrations and "
          f"scores; view <= 10 s ({'met' if res['view_save_s'] <= 10 else 'NOT met'}); load average at the end "
          f"{os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: a library of logs replayed on Dask, logs per minute with 1 and 2 workers, and its index.

``auscultate bench fleet [--logs 6] [--index 1000] [--json]``

The library is ``--logs`` copies of the committed fixture logs (tests/fixtures/*/session.mcap, taken in
turn). Each configuration replays all of it, one task per log, and must find every log the same as
logged (identical or equal within the tolerance). Configurations, all in this run: in process one
after another (``auscultate replay`` without options), then a local Dask cluster of 1 worker (the
baseline) and of 2 workers (``--workers 1|2``). Cluster start-up is timed apart: each cluster is
started and every worker has run one short replay (imports, models) before the clock starts.
Reports logs per minute, the ratio to 1 worker, the scaling efficiency at 2 workers (rate(2) /
(2 rate(1)), target >= 0.8), the CPU time each log took (whose ratio, 1 worker over 2, is what the
efficiency would be with two cores free of other work), the load average, and, per log, the replay speed as a multiple of simulated exam time
(median over the in-process run; target >= 200x). ``--index N`` also times ``auscultate sessions``
over N hard-linked copies (target: a few seconds for 1,000).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures"


def _library(d: Path, n: int) -> list[Path]:
    src = sorted(FIXTURES.glob("*/session.mcap"))
    if not src:
        raise SystemExit(f"error: no fixture logs under {FIXTURES}")
    out = []
    for i in range(n):
        p = d / f"log{i:03d}" / "session.mcap"
        p.parent.mkdir(parents=True)
        shutil.copy(src[i % len(src)], p)
        out.append(p)
    return out


def _warm(_: int = 0) -> int:
    """One short replay (it diverges at once) so that a worker has imported and loaded everything."""
    from auscultate.replay.fleet import ReplayOptions, replay_one

    replay_one(sorted(FIXTURES.glob("*/session.mcap"))[0], ReplayOptions(overrides=("phases=back:lung",)))
    return os.getpid()


def _replay_all(paths: list[Path], workers: int | None) -> dict[str, Any]:
    from auscultate.replay import fleet
    from auscultate.replay.cluster import client_for

    t0 = time.perf_counter()
    with client_for(workers, None) as client:
        if client is not None:
            client.run(_warm)
        start_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        results = list(fleet.run(paths, fleet.ReplayOptions(), client))
        wall = time.perf_counter() - t1
    bad = [r for r in results if not r.ok]
    if bad:
        raise SystemExit(f"error: {len(bad)} logs did not replay the same: {bad[0].log}: {bad[0].status} {bad[0].detail}")
    speeds = [r.sim_time_s / r.wall_s for r in results if r.wall_s > 0]
    return {
        "cpu_s_per_log": sum(r.cpu_s for r in results) / len(results),
        "load_avg_end": os.getloadavg()[0],
        "workers": workers or 0, "logs": len(results), "wall_s": wall, "startup_s": start_s,
        "logs_per_min": 60.0 * len(results) / wall, "median_speed_x": statistics.median(speeds),
        "median_log_wall_s": statistics.median(r.wall_s for r in results),
    }


def _index(n: int) -> dict[str, Any]:
    from auscultate.replay.sessions import index

    src = sorted(FIXTURES.glob("*/session.mcap"))
    with tempfile.TemporaryDirectory() as d:
        for i in range(n):
            p = Path(d) / f"s{i:04d}" / "session.mcap"
            p.parent.mkdir()
            try:
                os.link(src[i % len(src)], p)
            except OSError:
                shutil.copy(src[i % len(src)], p)
        t0 = time.perf_counter()
        rows = index(Path(d))
        wall = time.perf_counter() - t0
    if sum(r.outcome in ("done", "aborted") for r in rows) != n:
        raise SystemExit("error: the index did not read every log")
    return {"logs": n, "wall_s": wall, "per_log_ms": 1000 * wall / n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench fleet", description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=6, help="logs in the library (copies of the fixtures)")
    ap.add_argument("--index", type=int, default=1000, help="also time `sessions` over this many logs (0: no)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if not 2 <= a.logs <= 10_000:
        ap.error("--logs must be in 2..10000")
    if not 0 <= a.index <= 100_000:
        ap.error("--index must be in 0..100000")
    from auscultate.replay.cluster import ClusterError, require_dask

    try:
        require_dask()
    except ClusterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    res: dict[str, Any] = {"load_avg_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as d:
        paths = _library(Path(d), a.logs)
        res["runs"] = [_replay_all(paths, w) for w in (None, 1, 2)]
    one, two = res["runs"][1], res["runs"][2]
    res["scaling_efficiency_2"] = two["logs_per_min"] / (2 * one["logs_per_min"])
    # what each log cost in CPU time with 2 workers against 1: what scaling would be with two free cores
    res["cpu_efficiency_2"] = one["cpu_s_per_log"] / two["cpu_s_per_log"] if two["cpu_s_per_log"] > 0 else 0.0
    res["replay_speed_x"] = res["runs"][0]["median_speed_x"]
    res["index"] = _index(a.index) if a.index else None
    res["targets"] = {"scaling_efficiency_2": 0.8, "replay_speed_x": 200.0, "index_1000_s": 5.0}
    res["cpus"] = os.cpu_count()
    if a.json:
        print(json.dumps(res, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"Replay of {a.logs} logs (fixture copies), {os.cpu_count()} CPUs; s/log and x sim (simulated "
                    "time / replay wall time): medians per log")
    for c in ("", "logs/min", "x 1 worker", "wall s", "start s", "s/log", "CPU s/log", "x sim", "load"):
        t.add_column(c, justify="right")
    names = {None: "in process", 0: "in process", 1: "1 worker (base)", 2: "2 workers"}
    for r in res["runs"]:
        t.add_row(names[r["workers"]], f"{r['logs_per_min']:.1f}", f"{r['logs_per_min'] / one['logs_per_min']:.2f}",
                  f"{r['wall_s']:.1f}", f"{r['startup_s']:.1f}", f"{r['median_log_wall_s']:.2f}", f"{r['cpu_s_per_log']:.2f}", f"{r['median_speed_x']:.0f}",
                  f"{r['load_avg_end']:.1f}")
    Console().print(t)
    eff = res["scaling_efficiency_2"]
    print(f"scaling efficiency at 2 workers {eff:.2f} (target >= 0.8: {'met' if eff >= 0.8 else 'NOT met'}); "
          f"replay speed {res['replay_speed_x']:.0f}x simulated time per log (target >= 200x: "
          f"{'met' if res['replay_speed_x'] >= 200 else 'NOT met'})")
    print(f"CPU time per log with 2 workers against 1: efficiency {res['cpu_efficiency_2']:.2f} (what the scaling would be "
          f"with two free cores); load average at the start {res['load_avg_start']:.1f} (the 'load' column: at the end of each)")
    if res["index"]:
        ix = res["index"]
        print(f"sessions index of {ix['logs']} logs: {ix['wall_s']:.2f} s ({ix['per_log_ms']:.2f} ms per log)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

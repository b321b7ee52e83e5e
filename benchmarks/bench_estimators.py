"""Benchmark: time to score one 10 s recording with the committed default estimators.

Prints a table of median / p90 latency per structure and sample rate, with the ratio against a
baseline measured in the same run: the heart model scoring at 4 kHz by the code path before issue 28
(:func:`auscultate.estimators.core.reference_path`: the spectral gate through ``noisereduce.reduce_noise``
itself, ``scipy.signal.sosfilt`` and ``hilbert`` themselves, numpy's quantiles, each tree's own compiled
predict and HistGradientBoosting's ``predict``; two skipped pieces of unused work are not put back), which
gives the same scores bit for bit (``tests/test_estimators_exact.py``, ``tests/test_estimators_saved.py``). A row times the paper's
pre-processing alone (denoise + band-pass). Targets: heart median <= 30 ms for a 10 s recording
(issue 28), lung <= 50 ms. The heart model scores by 3 s windows (four for 10 s); a row with the same model
scoring the whole recording shows what the windows cost. ``--json`` prints the rows as JSON instead.

The last two rows score heart at 4 kHz while ``--load`` busy processes (default: one per CPU) keep
every core busy, as an exam's other threads (Zenoh, logging, planning) may: once as scored
(HistGradientBoosting on one OpenMP thread, :data:`auscultate.estimators.core.SCORING_OPENMP_THREADS`) and once
with OpenMP's default thread count, whose per-iteration parallel regions then wait for busy cores.

    python -m auscultate.benchmarks.bench_estimators [--repeats 30] [--load N] [--json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

TARGET_MS = 50.0
HEART_TARGET_MS = 30.0


_CPU_MS: list[float] = []
"""The median CPU time (this thread's) of the last :func:`_time`: on a machine other jobs keep busy,
wall time also counts the waits for a core, CPU time does not."""


def _time(fn: Callable[[], Any], repeats: int) -> tuple[float, float]:
    fn()  # warm-up (imports, filter design caches)
    ts, cs = [], []
    for _ in range(repeats):
        c0 = time.thread_time()
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1000.0)
        cs.append((time.thread_time() - c0) * 1000.0)
    _CPU_MS[:] = [float(np.median(cs))]
    return float(np.median(ts)), float(np.percentile(ts, 90))


def _spin() -> None:
    while True:
        pass


def _under_load(
    est: Any, x: np.ndarray, rate: int, repeats: int, load: int
) -> list[tuple[str, float, float]]:
    """(label, median, p90) scoring ``x`` while ``load`` processes spin: as scored, then with OpenMP's
    default threads for HistGradientBoosting."""
    import auscultate.estimators.core as core

    procs = [mp.get_context("spawn").Process(target=_spin, daemon=True) for _ in range(load)]
    for pr in procs:
        pr.start()
    out = []
    try:
        time.sleep(0.5)
        for label, threads in (("one OpenMP thread, as scored", 1), ("OpenMP default threads", None)):
            core.SCORING_OPENMP_THREADS = threads
            med, p90 = _time(lambda: est.score(x, rate), repeats)
            out.append((label, med, p90))
    finally:
        core.SCORING_OPENMP_THREADS = 1
        for pr in procs:
            pr.terminate()
        for pr in procs:
            pr.join()
    return out


def _reference_score(est: Any, x: np.ndarray, rate: int) -> Any:
    """``est.score(x, rate)`` by the path before issue 28 (:func:`auscultate.estimators.core.reference_path`:
    noisereduce's own spectral gate, scipy's ``sosfilt`` and ``hilbert``, numpy's quantiles, scikit-learn's
    own predictions)."""
    from auscultate.estimators.core import reference_path

    with reference_path():
        return est.score(x, rate)


def run(repeats: int = 30, seconds: float = 10.0, load: int | None = None) -> list[dict[str, Any]]:
    import auscultate.adapters.sim.sound as sim
    from auscultate.estimators import QualityEstimator, load_default
    from auscultate.estimators.audio import bandpass, denoise, to_working_rate

    rng = np.random.default_rng(0)
    rows: list[dict[str, Any]] = []
    x4 = sim.synthesize("heart", 0.7, seconds, 4000, rng)
    heart0 = load_default("heart")
    base_med, base_p90 = _time(lambda: _reference_score(heart0, x4, 4000), repeats)
    rows.append(
        {
            "case": "baseline: score heart 4000 Hz, before (reference_path: the code before issue 28)",
            "median_ms": base_med,
            "p90_ms": base_p90,
            "cpu_ms": _CPU_MS[0],
            "ratio": 1.0,
        }
    )
    med, p90 = _time(lambda: heart0.score(x4, 4000), repeats)
    cpu_now = _CPU_MS[0]
    same = heart0.score(x4, 4000) == _reference_score(heart0, x4, 4000)
    rows.append(
        {
            "case": f"score heart 4000 Hz, now (same recording; same score bit for bit: {'yes' if same else 'NO'})",
            "median_ms": med,
            "p90_ms": p90,
            "cpu_ms": cpu_now,
            "ratio": med / base_med if base_med > 0 else float("nan"),
            "target_ms": HEART_TARGET_MS,
            "meets_target": med <= HEART_TARGET_MS,
            "same_as_before": same,
        }
    )
    pre_med, pre_p90 = _time(
        lambda: bandpass(denoise(to_working_rate(x4.astype(float), 4000)), "heart"), repeats
    )
    rows.append(
        {
            "case": "denoise+band-pass only (heart, 4 kHz)",
            "median_ms": pre_med,
            "p90_ms": pre_p90,
            "cpu_ms": _CPU_MS[0],
            "ratio": pre_med / base_med if base_med > 0 else float("nan"),
        }
    )
    heart = load_default("heart")
    if heart.windows is not None:  # the same model scoring the whole recording: what the windows cost
        whole = QualityEstimator("heart", heart.pipeline)
        med, p90 = _time(lambda: whole.score(x4, 4000), repeats)
        rows.append(
            {
                "case": "score heart 4000 Hz, whole recording (no windows)",
                "median_ms": med,
                "p90_ms": p90,
                "cpu_ms": _CPU_MS[0],
                "ratio": med / base_med if base_med > 0 else float("nan"),
            }
        )
    for structure in ("heart", "lung"):
        est = load_default(structure)  # type: ignore[arg-type]
        for rate in (2000, 4000, 44100):
            x = sim.synthesize(structure, 0.7, seconds, rate, rng)  # type: ignore[arg-type]

            def call(est: Any = est, x: np.ndarray = x, rate: int = rate) -> Any:
                return est.score(x, rate)

            med, p90 = _time(call, repeats)
            rows.append(
                {
                    "case": f"score {structure} {rate} Hz",
                    "median_ms": med,
                    "p90_ms": p90,
                    "cpu_ms": _CPU_MS[0],
                    "ratio": med / base_med if base_med > 0 else float("nan"),
                    "target_ms": HEART_TARGET_MS if structure == "heart" else TARGET_MS,
                    "meets_target": med <= (HEART_TARGET_MS if structure == "heart" else TARGET_MS),
                }
            )
    n_load = (os.cpu_count() or 1) if load is None else load
    if n_load > 0:
        for label, med, p90 in _under_load(heart, x4, 4000, repeats, n_load):
            rows.append(
                {
                    "case": f"score heart 4000 Hz, {n_load} busy processes, {label}",
                    "median_ms": med,
                    "p90_ms": p90,
                    "ratio": med / base_med if base_med > 0 else float("nan"),
                    "target_ms": HEART_TARGET_MS,
                    "meets_target": med <= HEART_TARGET_MS,
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_estimators", description="Latency of scoring one recording")
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--load", type=int, default=None, help="busy processes for the loaded rows (CPUs; 0: none)"
    )
    args = p.parse_args(argv)
    if args.load is not None and args.load < 0:
        p.error(f"--load must be >= 0, got {args.load}")
    rows = run(args.repeats, args.seconds, args.load)
    if args.json:
        print(json.dumps(rows))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(
        title=f"scoring one {args.seconds:g} s recording ({args.repeats} repeats; target median heart <= 30 ms,"
        " lung <= 50 ms)"
    )
    for c in ("case", "median ms", "p90 ms", "CPU ms", "x baseline", "target"):
        t.add_column(c, justify="right" if c != "case" else "left")
    for r in rows:
        ok = r.get("meets_target")
        t.add_row(
            r["case"],
            f"{r['median_ms']:.1f}",
            f"{r['p90_ms']:.1f}",
            f"{r['cpu_ms']:.1f}" if "cpu_ms" in r else "",
            f"{r['ratio']:.2f}",
            "" if ok is None else f"<= {r['target_ms']:g} ms: {'yes' if ok else 'NO'}",
        )
    Console().print(t)
    print(f"CPU ms: the median CPU time of the scoring thread (wall time also counts waits for a core); "
          f"load average {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

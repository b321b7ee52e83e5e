"""One BO step: MAP of theta + residual GP fit + acquisition over the candidates, timed.

``auscultate bench bo_step [--candidates 2000] [--obs 40] [--repeats 200] [--json]``

The step is what ``auscultate.planning.policy.BOPolicy`` does between two presses: ``SparGP.observe`` (L-BFGS-B MAP of
``theta`` with the analytic gradient, then a Cholesky refit of the residual GP) followed by the posterior
over ``--candidates`` points and closed-form EI with an argmax (``SparGP.argmax_score``: the exact std only
where an upper bound of EI, from the std at the previous prediction, can reach the best EI found; the
same index and value as the argmax over ``predict``, bit for bit). The baseline does the *same* step with
scikit-learn's ``GaussianProcessRegressor(kernel=RBF(0.02), alpha=0.0417, optimizer=None)`` for the GP
fit and the prediction (same MAP, same EI), measured in the same run; a second baseline, ``before``, is
ours as it was before issue 28 (the MAP through ``scipy.optimize.minimize``, ``SparGP._refit_gp_plain``
and ``SparGP._predict_plain``: the whole kernel to the readings at every prediction, the std everywhere),
which gives the same argmax and theta bit for bit (checked in the run). The GP has
predicted over the candidates once before the step, as a policy has after its previous reading (so
ours computes the new reading's kernel column only). The medians are compared; the target is a median
of at most 1.5 ms for ours at 2,000 candidates and 40 observations. The ``EBP`` column
times ``bo-plus``'s extra last-pick score (``auscultate.planning.policy.BestOfPicksSelector``) over one 3 cm region.
Timing uses ``time.perf_counter`` after a warm-up; BLAS is limited to one thread for both.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from collections.abc import Callable

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF

from auscultate.planning.acquisition import expected_improvement, expected_improvement_bound
from auscultate.planning.prior import PriorMap
from auscultate.planning.spargp import SparGP

CENTERS = np.array([[-0.03, 0.05], [0.03, 0.05], [0.015, -0.03], [0.08, -0.05]])
ALPHA = 0.0417


def _state(n_cands: int, n_obs: int, seed: int) -> tuple[SparGP, np.ndarray, np.ndarray, float]:
    """A SparGP holding ``n_obs - 1`` readings, the candidates, and the reading to add in the step."""
    rng = np.random.default_rng(seed)
    prior = PriorMap(CENTERS, np.full(4, 0.75), 0.02)
    truth = prior.transformed([0.011, -0.009, 1.2])
    cands = rng.uniform([-0.10, -0.12], [0.16, 0.12], size=(n_cands, 2))
    pick = rng.choice(n_cands, size=n_obs, replace=False)
    gp = SparGP(prior, "spar", alpha=ALPHA)
    for i in pick[:-1]:
        gp.observe(cands[i], float(truth(cands[i])[0]))
    last = cands[pick[-1]]
    gp.predict(cands)  # the previous step's prediction over the candidates
    return gp, cands, last, float(truth(last)[0])


Score = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _ei(best: float) -> tuple[Score, Score]:
    """EI over ``best`` and its cheap upper bound (``SparGP.argmax_score``'s ``score`` and ``bound``)."""

    def score(m: np.ndarray, s: np.ndarray) -> np.ndarray:
        return expected_improvement(m, s, best)

    def bound(m: np.ndarray, s: np.ndarray) -> np.ndarray:
        return expected_improvement_bound(m, s, best)

    return score, bound


def step_ours(gp: SparGP, cands: np.ndarray, x: np.ndarray, e: float) -> int:
    gp.observe(x, e)
    best = float(gp.e_obs.max())
    score, bound = _ei(best)
    return gp.argmax_score(cands, score, None, bound)[0]


def step_before(gp: SparGP, cands: np.ndarray, x: np.ndarray, e: float) -> int:
    """Ours before issue 28: the MAP through scipy.optimize.minimize, the whole kernel per prediction."""
    gp._x = np.vstack([gp._x, x[None, :]])
    gp._e = np.append(gp._e, e)
    gp._fit_theta_scipy()
    gp._refit_gp_plain()
    mean, std = gp._predict_plain(cands)
    best = float(gp.e_obs.max())
    return int(np.argmax(expected_improvement(mean, std, best)))


def step_sklearn(gp: SparGP, cands: np.ndarray, x: np.ndarray, e: float) -> int:
    gp._x = np.vstack([gp._x, x[None, :]])  # same MAP as ours, then sklearn does the GP
    gp._e = np.append(gp._e, e)
    gp._fit_theta()
    resid = gp.e_obs - gp.prior_mean(gp.x_obs)
    gpr = GaussianProcessRegressor(kernel=RBF(gp.length_scale), alpha=gp.alpha, optimizer=None)
    gpr.fit(gp.x_obs, resid)
    m, s = gpr.predict(cands, return_std=True)
    mean = gp.prior_mean(cands) + m
    best = float(gp.e_obs.max())
    return int(np.argmax(expected_improvement(mean, s, best)))


def time_steps(fn, base: SparGP, cands: np.ndarray, x: np.ndarray, e: float, repeats: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    for _ in range(max(20, repeats // 4)):  # warm-up: first touches of fresh memory are not the step
        fn(copy.deepcopy(base), cands, x, e)
    out = np.empty(repeats)
    cpu = np.empty(repeats)
    for r in range(repeats):
        gp = copy.deepcopy(base)
        c0 = time.thread_time()
        t0 = time.perf_counter()
        fn(gp, cands, x, e)
        out[r] = time.perf_counter() - t0
        cpu[r] = time.thread_time() - c0
    _CPU[fn.__name__] = cpu
    return out


_CPU: dict[str, np.ndarray] = {}
"""The CPU time (this thread's) of each timed step, per step function: on a machine that other jobs
keep busy, wall time also counts the time the step waited for a core, CPU time does not."""


def time_parts(base: SparGP, cands: np.ndarray, x: np.ndarray, e: float, repeats: int) -> dict[str, float]:
    """Median ms of the step's parts (ours): MAP, GP refit, predict + EI."""
    t_map, t_fit, t_acq = [], [], []
    for _ in range(repeats):
        gp = copy.deepcopy(base)
        gp._x = np.vstack([gp._x, x[None, :]])
        gp._e = np.append(gp._e, e)
        t0 = time.perf_counter()
        gp._fit_theta()
        t1 = time.perf_counter()
        gp._refit_gp()
        t2 = time.perf_counter()
        best = float(gp.e_obs.max())
        score, bound = _ei(best)
        gp.argmax_score(cands, score, None, bound)
        t3 = time.perf_counter()
        t_map.append(t1 - t0)
        t_fit.append(t2 - t1)
        t_acq.append(t3 - t2)
    return {
        "map_ms": 1e3 * float(np.median(t_map)),
        "gp_fit_ms": 1e3 * float(np.median(t_fit)),
        "predict_acq_ms": 1e3 * float(np.median(t_acq)),
    }


def run(n_cands: int, n_obs: int, repeats: int, seed: int) -> dict[str, float | int]:
    base, cands, x, e = _state(n_cands, n_obs, seed)
    a, b = copy.deepcopy(base), copy.deepcopy(base)
    pick = step_ours(a, cands, x, e)
    same = pick == step_sklearn(copy.deepcopy(base), cands, x, e)
    same_before = pick == step_before(b, cands, x, e) and np.array_equal(a.theta, b.theta)
    ours = time_steps(step_ours, base, cands, x, e, repeats)
    skl = time_steps(step_sklearn, base, cands, x, e, repeats)
    before = time_steps(step_before, base, cands, x, e, repeats)
    row: dict[str, float | int] = {
        "candidates": n_cands,
        "observations": n_obs,
        "ours_median_ms": 1e3 * float(np.median(ours)),
        "ours_p90_ms": 1e3 * float(np.quantile(ours, 0.9)),
        "sklearn_median_ms": 1e3 * float(np.median(skl)),
        "speedup": float(np.median(skl) / np.median(ours)),
        "before_median_ms": 1e3 * float(np.median(before)),
        "before_over_ours": float(np.median(before) / np.median(ours)),
        "ours_cpu_median_ms": 1e3 * float(np.median(_CPU["step_ours"])),
        "before_cpu_median_ms": 1e3 * float(np.median(_CPU["step_before"])),
        "same_choice": int(same),
        "same_as_before": int(same_before),
    }
    row.update(time_parts(base, cands, x, e, repeats))
    row["ebp_ms"] = time_ebp(base, x, e, repeats)
    return row


def time_ebp(base: SparGP, x: np.ndarray, e: float, repeats: int) -> float:
    """Median ms of bo-plus's last-pick score (theta-grid posterior + EBP) over a 3 cm region (0.5 cm grid)."""
    from auscultate.planning.policy import BestOfPicksSelector

    gp = copy.deepcopy(base)
    gp.observe(x, e)
    g = np.arange(-0.03, 0.03 + 1e-9, 0.005)
    gx, gy = np.meshgrid(g, g)
    region = np.column_stack([gx.ravel(), gy.ravel()])
    region = region[np.linalg.norm(region, axis=1) <= 0.03] + CENTERS[3]
    sel = BestOfPicksSelector(gp)
    sel.expected_best(0, region, 0.3)  # fills the per-region cache, as in a policy
    ts = []
    for _ in range(max(10, repeats // 4)):
        t0 = time.perf_counter()
        sel.expected_best(0, region, 0.3)
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench bo_step", description=__doc__.split("\n")[0])
    ap.add_argument("--candidates", type=int, default=2000)
    ap.add_argument("--obs", type=int, default=40, help="observations after the step (>= 2)")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.candidates < 1 or args.obs < 2 or args.obs > args.candidates or args.repeats < 1:
        print("error: need --candidates >= --obs >= 2 and --repeats >= 1", file=sys.stderr)
        return 2
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        rows = [run(args.candidates, n, args.repeats, args.seed) for n in sorted({10, args.obs})]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    from rich.console import Console
    from rich.table import Table

    t = Table(title="One BO step (MAP + GP fit + EI argmax), median over repeats")
    for col in (
        "candidates",
        "obs",
        "ours ms",
        "ours p90",
        "sklearn ms",
        "sklearn/ours",
        "before ms",
        "before/ours",
        "ours CPU ms",
        "before CPU ms",
        "MAP",
        "fit",
        "pred+EI",
        "EBP ms",
    ):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(
            str(r["candidates"]),
            str(r["observations"]),
            f"{r['ours_median_ms']:.2f}",
            f"{r['ours_p90_ms']:.2f}",
            f"{r['sklearn_median_ms']:.2f}",
            f"{r['speedup']:.2f}x",
            f"{r['before_median_ms']:.2f}",
            f"{r['before_over_ours']:.2f}x",
            f"{r['ours_cpu_median_ms']:.2f}",
            f"{r['before_cpu_median_ms']:.2f}",
            f"{r['map_ms']:.2f}",
            f"{r['gp_fit_ms']:.3f}",
            f"{r['predict_acq_ms']:.2f}",
            f"{r['ebp_ms']:.2f}",
        )
    Console(width=max(Console().width, 110)).print(t)
    ok = all(r["same_choice"] for r in rows)
    ok_b = all(r["same_as_before"] for r in rows)
    met = all(float(r["ours_median_ms"]) <= 1.5 for r in rows if r["observations"] == 40)
    met_cpu = all(float(r["ours_cpu_median_ms"]) <= 1.5 for r in rows if r["observations"] == 40)
    import os

    print(
        f"same argmax as the sklearn step: {'yes' if ok else 'NO'}; same argmax and theta as before: "
        f"{'yes' if ok_b else 'NO'}; target: ours median <= 1.5 ms at 40 observations:"
        f" {'met' if met else 'NOT met'} in wall time, {'met' if met_cpu else 'NOT met'} in CPU time;"
        f" load average {os.getloadavg()[0]:.1f} at the end"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Table I of Zhu, Smith, Hauser (RA-L 2022) reproduced by the paper's own simulation protocol.

``auscultate bench table1 [--runs 50] [--json] [--seed N] [--jobs N | --workers N | --scheduler ADDR]``

``--workers N`` spreads the configurations over a local Dask cluster of N worker processes,
``--scheduler tcp://HOST:8786`` over an existing one (one task per configuration; needs
``auscultate[fleet]``); ``--jobs N`` over joblib processes. The numbers depend on the seed alone.

Protocol (paper Sec. "Simulation Experiment"), as run here:

* A synthetic chest: candidate points on a regular 0.5 cm grid of the coronal plane,
  x in [-0.10, 0.16] m, y in [-0.12, 0.12] m (2,597 points). 0.5 cm: the paper voxelises its point cloud
  at 1 cm, and the projection of a curved chest onto the coronal plane crowds points closer than that.
* Ground truth heart quality map: ``q(x) = max_k A exp(-||x - l_k|| / W)`` (the prior's shape,
  ``auscultate.planning.prior.PriorMap``) at four true landmarks ``TRUE_HEART_XY`` laid out like the clinical
  points: aortic (right 2nd intercostal space) and pulmonic (left 2nd) 6 cm apart, tricuspid at the
  lower left sternal border, mitral at the apex, 6-9 cm apart (body frame: +x is the subject's left).
* Each run draws a registration error ``d ~ U(-0.02, 0.02)^2`` m and a patient scale ``s ~ U(0.7, 1.3)``;
  the prior is the ground truth shifted by ``d`` and scaled by ``s``; the four regions are the candidates
  within ``R = 0.03`` m of the *prior's* (registered) landmarks. The same draws are used for every
  configuration (common random numbers), so differences between cells are paired.
* Readings are the ground truth at the pressed point, noise-free (the paper gives no simulated reading
  noise). The GP still assumes noise variance ``alpha = 0.0417``; ``Sigma = diag(1.33e-4, 1.33e-4,
  0.03)``; SE length 0.02 m; early stop disabled; one SparGP shared by the four regions.
* A run's score is the mean over the four regions of the best reading taken while searching that
  region; the oracle is the mean over regions of the true maximum among the region's candidates.
  The table gives the mean over runs with a t-based 95 % confidence interval.

Calibration (done ONCE, openly; never tuned again): the paper gives no amplitude ``A``, width ``W``.
We scanned ``A in {0.65, 0.70, 0.75, 0.80, 0.85}`` x ``W in {0.010, 0.015, 0.020, 0.025, 0.030}`` m with
50 runs on a separate seed (12345), EI, and picked the pair minimising ``max(|Zero_10 - 0.622|,
|Fixed_10 - 0.620|)`` (the paper's EI cells at budget 10). Result: ``A = 0.75, W = 0.02`` (Zero 0.633,
Fixed 0.621, deviation 0.011; the runner-up A = 0.70, W = 0.03 deviated 0.012). Nothing was tuned after
that. Note the oracle of this map is 0.75 (a grid point lies on each true landmark).

Measured (``python -m auscultate.benchmarks.bench_table1 --runs 50``, seed 0; oracle 0.750): SPAR beats Zero and
Fixed at budget 3 for every acquisition; SPAR-EI at budget 3 is 0.557 (paper 0.549), 1.40x Fixed (paper
1.26x), 74 % of the oracle; ``bo-plus`` EI at budget 3 is 0.686, 91.5 % of the oracle. Other seeds
(budget 3): SPAR-EI 0.560 (seed 1), 0.538 (seed 2, below the paper's 0.549: the 95 % CI is about
+-0.03); bo-plus EI 95.2 % and 92.2 % of the oracle. Where we differ from the paper: with noise-free
readings an exploitative UCB-0.5 hill-climbs the cusp-shaped map, so our Zero/Fixed at budget 10 reach
0.75/0.74 with UCB-0.5 (paper 0.63/0.62) and 0.57/0.58 with UCB-1.5; the paper's budget-10 cells are all
0.62-0.66, ours spread 0.57-0.75 (SPAR 0.72-0.75, near the oracle).

Our policies beside the paper's (``--policies``): ``bo`` is Algorithm 1 (the Table I cells);
``bo-revisit``, ``bo-ebp`` and ``bo-plus`` (see ``auscultate.planning.policy``) run with the SPAR prior only.

JSON (``--json``): a list of rows ``{"policy", "acquisition", "prior", "budget", "mean", "ci95": [lo, hi],
"oracle", "fraction_of_oracle", "paper"}``, one per (policy, acquisition, prior, budget); the Table I
rows are those with ``policy == "bo"`` (``--policies bo`` prints only those 24).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from auscultate.planning.policy import make_policy
from auscultate.planning.prior import PriorMap
from auscultate.planning.types import HEART_LANDMARKS, CandidateSet, Region

#: True heart landmark positions (coronal x, y in metres): aortic, pulmonic, tricuspid, mitral.
TRUE_HEART_XY = np.array([[-0.03, 0.05], [0.03, 0.05], [0.015, -0.03], [0.08, -0.05]])
GRID_SPACING_M = 0.005
GRID_X = (-0.10, 0.16)
GRID_Y = (-0.12, 0.12)
#: Calibrated once (see the module docstring).
TRUTH_AMPLITUDE = 0.75
TRUTH_DECAY_M = 0.02
REGION_RADIUS_M = 0.03
ALPHA = 0.0417
SIGMA_THETA = (1.33e-4, 1.33e-4, 0.03)
LENGTH_SCALE = 0.02
SHIFT_M = 0.02
SCALE_RANGE = (0.7, 1.3)

ACQUISITIONS: tuple[str, ...] = ("EI", "UCB-0.5", "UCB-1.0", "UCB-1.5")
PRIORS: tuple[str, ...] = ("zero", "fixed", "spar")
BUDGETS: tuple[int, ...] = (3, 10)
EXTRA_POLICIES: tuple[str, ...] = ("bo-revisit", "bo-ebp", "bo-plus")

#: The paper's Table I: (acquisition, prior, budget) -> mean max quality.
PAPER_TABLE: dict[tuple[str, str, int], float] = {}
for _acq, _row in {
    "EI": (0.432, 0.434, 0.549, 0.622, 0.620, 0.638),
    "UCB-0.5": (0.370, 0.428, 0.550, 0.629, 0.624, 0.660),
    "UCB-1.0": (0.421, 0.423, 0.559, 0.632, 0.628, 0.660),
    "UCB-1.5": (0.455, 0.420, 0.544, 0.631, 0.624, 0.657),
}.items():
    for _i, (_b, _p) in enumerate((b, p) for b in (3, 10) for p in ("zero", "fixed", "spar")):
        PAPER_TABLE[(_acq, _p, _b)] = _row[_i]


class BenchError(ValueError):
    """Bad benchmark arguments."""


def chest_grid(spacing: float = GRID_SPACING_M) -> CandidateSet:
    """Candidate points on a flat synthetic chest (z = 0, normals +z) on a regular coronal grid."""
    xs = np.arange(GRID_X[0], GRID_X[1] + 1e-9, spacing)
    ys = np.arange(GRID_Y[0], GRID_Y[1] + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    n = xy.shape[0]
    return CandidateSet(np.column_stack([xy, np.zeros(n)]), np.tile([0.0, 0.0, 1.0], (n, 1)), xy)


def ground_truth() -> PriorMap:
    return PriorMap(TRUE_HEART_XY, np.full(4, TRUTH_AMPLITUDE), TRUTH_DECAY_M)


@dataclass(frozen=True)
class Scenario:
    """One run's registration error and patient scale, with the prior and regions they imply."""

    shift: np.ndarray  # (2,)
    scale: float
    prior: PriorMap
    regions: tuple[Region, ...]
    oracle: float  # mean over regions of the true max among the region's candidates


def make_scenarios(runs: int, seed: int, cands: CandidateSet, truth: PriorMap) -> list[Scenario]:
    """Draw ``runs`` scenarios from ``np.random.default_rng(seed)`` (shift, then scale, per run)."""
    rng = np.random.default_rng(seed)
    tq = truth(cands.xy)
    out: list[Scenario] = []
    for _ in range(runs):
        d = rng.uniform(-SHIFT_M, SHIFT_M, size=2)
        s = float(rng.uniform(*SCALE_RANGE))
        prior = truth.transformed([d[0], d[1], s])
        regions = []
        for k, name in enumerate(HEART_LANDMARKS):
            idx = np.flatnonzero(np.linalg.norm(cands.xy - prior.centers[k], axis=1) <= REGION_RADIUS_M)
            regions.append(Region(name, prior.centers[k].copy(), idx))
        oracle = float(np.mean([tq[r.indices].max() for r in regions]))
        out.append(Scenario(d, s, prior, tuple(regions), oracle))
    return out


def run_once(
    policy: str,
    acquisition: str,
    prior_mode: str,
    budget: int,
    sc: Scenario,
    cands: CandidateSet,
    tq: np.ndarray,
) -> float:
    """One exam of the four heart regions; returns the mean over regions of the best reading."""
    pol = make_policy(
        policy,  # type: ignore[arg-type]
        cands,
        sc.regions,
        sc.prior,
        acquisition=acquisition,
        n_max=budget,
        early_stop=False,
        alpha=ALPHA,
        sigma_theta=SIGMA_THETA,
        length_scale=LENGTH_SCALE,
        prior_mode=prior_mode,
    )
    best: dict[str, float] = {}
    while (sel := pol.next()) is not None:
        q = float(tq[sel.index])
        best[sel.region] = max(best.get(sel.region, -np.inf), q)
        pol.observe(sel, q)
    return float(np.mean([best[r.name] for r in sc.regions]))


@dataclass(frozen=True)
class Cell:
    policy: str
    acquisition: str
    prior: str
    budget: int
    scores: np.ndarray  # (runs,)
    oracle: float

    @property
    def mean(self) -> float:
        return float(self.scores.mean())

    @property
    def ci95(self) -> tuple[float, float]:
        n = self.scores.shape[0]
        if n < 2:
            return (self.mean, self.mean)
        half = float(stats.t.ppf(0.975, n - 1) * self.scores.std(ddof=1) / np.sqrt(n))
        return (self.mean - half, self.mean + half)

    def row(self) -> dict[str, object]:
        lo, hi = self.ci95
        paper = PAPER_TABLE.get((self.acquisition, self.prior, self.budget)) if self.policy == "bo" else None
        return {
            "policy": self.policy,
            "acquisition": self.acquisition,
            "prior": self.prior,
            "budget": self.budget,
            "mean": round(self.mean, 6),
            "ci95": [round(lo, 6), round(hi, 6)],
            "oracle": round(self.oracle, 6),
            "fraction_of_oracle": round(self.mean / self.oracle, 6),
            "paper": paper,
        }


def configurations(
    policies: Sequence[str], acquisitions: Sequence[str], budgets: Sequence[int]
) -> list[tuple[str, str, str, int]]:
    confs: list[tuple[str, str, str, int]] = []
    for pol in policies:
        for acq in acquisitions:
            for b in budgets:
                for p in PRIORS if pol == "bo" else ("spar",):
                    confs.append((pol, acq, p, b))
    return confs


def _cell_scores(conf: tuple[str, str, str, int], runs: int, seed: int) -> np.ndarray:
    """Scores of one configuration over the ``runs`` scenarios of ``seed`` (rebuilt here: cheap, and a
    worker process then needs nothing but the arguments)."""
    from threadpoolctl import threadpool_limits

    cands = chest_grid()
    truth = ground_truth()
    tq = truth(cands.xy)
    pol, acq, p, b = conf
    with threadpool_limits(1):
        return np.array(
            [run_once(pol, acq, p, b, sc, cands, tq) for sc in make_scenarios(runs, seed, cands, truth)]
        )


def simulate(
    runs: int = 50,
    seed: int = 0,
    policies: Sequence[str] = ("bo", *EXTRA_POLICIES),
    acquisitions: Sequence[str] = ACQUISITIONS,
    budgets: Sequence[int] = BUDGETS,
    progress: bool = False,
    jobs: int = 1,
    client: object = None,
) -> list[Cell]:
    """Run every configuration on the same ``runs`` scenarios; deterministic given ``seed``.

    ``jobs > 1`` spreads the configurations over processes (joblib); the numbers do not change.
    """
    if runs < 1:
        raise BenchError(f"--runs must be >= 1, got {runs}")
    if jobs < 1:
        raise BenchError(f"--jobs must be >= 1, got {jobs}")
    cands = chest_grid()
    truth = ground_truth()
    tq = truth(cands.xy)
    scenarios = make_scenarios(runs, seed, cands, truth)
    oracle = float(np.mean([s.oracle for s in scenarios]))
    confs = configurations(policies, acquisitions, budgets)
    if client is not None:  # a Dask client (auscultate.replay.cluster.client_for): one task per configuration
        from auscultate.replay.cluster import map_ordered

        out = map_ordered(_cell_scores, confs, client, runs, seed, key_prefix="table1")
        return [Cell(*c, np.asarray(sc), oracle) for c, sc in zip(confs, out, strict=True)]
    if jobs > 1:
        from joblib import Parallel, delayed

        out = Parallel(n_jobs=jobs)(delayed(_cell_scores)(c, runs, seed) for c in confs)
        return [Cell(*c, np.asarray(sc), oracle) for c, sc in zip(confs, out, strict=True)]
    cells: list[Cell] = []
    if progress:
        from rich.console import Console
        from rich.progress import Progress

        with Progress(console=Console(stderr=True), transient=True) as bar:
            task = bar.add_task("table1", total=len(confs) * runs)
            for pol, acq, p, b in confs:
                vals: list[float] = []
                for sc in scenarios:
                    vals.append(run_once(pol, acq, p, b, sc, cands, tq))
                    bar.advance(task)
                cells.append(Cell(pol, acq, p, b, np.array(vals), oracle))
    else:
        for pol, acq, p, b in confs:
            scores = np.array([run_once(pol, acq, p, b, sc, cands, tq) for sc in scenarios])
            cells.append(Cell(pol, acq, p, b, scores, oracle))
    return cells


def print_table(cells: list[Cell], runs: int, seconds: float) -> None:
    from rich.console import Console
    from rich.table import Table

    by = {(c.policy, c.acquisition, c.prior, c.budget): c for c in cells}
    budgets = sorted({c.budget for c in cells})
    acqs = [a for a in ACQUISITIONS if any(c.acquisition == a for c in cells)]
    oracle = cells[0].oracle if cells else float("nan")
    extra = [p for p in EXTRA_POLICIES if any(c.policy == p for c in cells)]
    console = Console(width=max(Console().width, 150))
    for b in budgets:
        t = Table(
            title=f"Table I, N_max = {b}: mean max quality per region, ours (paper); oracle {oracle:.3f}"
        )
        t.add_column("acquisition")
        for p in PRIORS:
            t.add_column(p.capitalize(), justify="right")
        t.add_column("SPAR/Fixed", justify="right")
        t.add_column("SPAR/oracle", justify="right")
        for p in extra:
            t.add_column(f"{p} (SPAR)", justify="right")
        for a in acqs:
            row = [a]
            for p in PRIORS:
                c = by.get(("bo", a, p, b))
                paper = PAPER_TABLE.get((a, p, b))
                row.append("-" if c is None else f"{c.mean:.3f} ({paper:.3f})" if paper else f"{c.mean:.3f}")
            spar, fixed = by.get(("bo", a, "spar", b)), by.get(("bo", a, "fixed", b))
            pr_s, pr_f = PAPER_TABLE.get((a, "spar", b)), PAPER_TABLE.get((a, "fixed", b))
            if spar and fixed:
                row.append(f"{spar.mean / fixed.mean:.2f} ({(pr_s or 0) / (pr_f or 1):.2f})")
                row.append(f"{spar.mean / spar.oracle:.1%}")
            else:
                row += ["-", "-"]
            for p in extra:
                c = by.get((p, a, "spar", b))
                row.append("-" if c is None else f"{c.mean:.3f} = {c.mean / c.oracle:.1%}")
            t.add_row(*row)
        console.print(t)
    console.print(
        f"{runs} runs per cell, common random numbers; 95% CI half-width up to "
        f"{max((c.ci95[1] - c.ci95[0]) / 2 for c in cells):.3f}; {seconds:.1f} s. "
        "Fractions are of the oracle (true max in each region)."
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="auscultate bench table1", description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=50, help="runs per cell (paper: 50)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scenario draws")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON instead of the table")
    ap.add_argument(
        "--policies",
        default=None,
        help="comma list of bo,bo-revisit,bo-ebp,bo-plus (default: all for the table; with --json only bo, "
        "so that the JSON has exactly one row per (acquisition, prior, budget))",
    )
    ap.add_argument("--acquisitions", default=",".join(ACQUISITIONS), help="comma list, e.g. EI,UCB-0.5")
    ap.add_argument("--budgets", default="3,10", help="comma list of N_max")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (same numbers; default 1)")
    ap.add_argument("--workers", type=int, default=None, help="run on a local Dask cluster of N workers (same numbers)")
    ap.add_argument("--scheduler", default=None, help="run on an existing Dask cluster, tcp://HOST:8786 (same numbers)")
    args = ap.parse_args(argv)
    from auscultate.replay.cluster import ClusterError, check_options, client_for

    try:
        check_options(args.workers, args.scheduler)
    except ClusterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.jobs > 1 and (args.workers is not None or args.scheduler is not None):
        print("error: --jobs (joblib) and --workers/--scheduler (Dask) both spread the work: give one", file=sys.stderr)
        return 2
    try:
        if args.policies is None:
            args.policies = "bo" if args.json else ",".join(("bo", *EXTRA_POLICIES))
        policies = [p.strip() for p in args.policies.split(",") if p.strip()]
        bad = [p for p in policies if p not in ("bo", *EXTRA_POLICIES)]
        if bad:
            raise BenchError(f"unknown policies {bad}; use bo, {', '.join(EXTRA_POLICIES)}")
        acqs = [a.strip() for a in args.acquisitions.split(",") if a.strip()]
        bad = [a for a in acqs if a not in ACQUISITIONS]
        if bad:
            raise BenchError(f"unknown acquisitions {bad}; use {', '.join(ACQUISITIONS)}")
        try:
            budgets = [int(b) for b in args.budgets.split(",") if b.strip()]
        except ValueError as exc:
            raise BenchError(f"--budgets must be integers like 3,10, got {args.budgets!r}") from exc
        if not budgets or min(budgets) < 1:
            raise BenchError("--budgets must be positive integers")
        t0 = time.perf_counter()
        from threadpoolctl import threadpool_limits

        with threadpool_limits(1), client_for(args.workers, args.scheduler) as client:  # tiny matrices: 1 BLAS thread
            cells = simulate(
                args.runs, args.seed, policies, acqs, budgets, progress=not args.json, jobs=args.jobs, client=client
            )
        seconds = time.perf_counter() - t0
    except (BenchError, ClusterError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([c.row() for c in cells], indent=1))
    else:
        print_table(cells, args.runs, seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

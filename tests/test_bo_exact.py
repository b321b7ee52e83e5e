"""The BO step's fast paths (issue 28) give the same numbers, bit for bit, as the plain ones."""

from __future__ import annotations

import copy
from collections.abc import Callable

import numpy as np
import pytest
from scipy.optimize import minimize

from auscultate.planning.acquisition import (
    argmax_masked,
    expected_improvement,
    expected_improvement_bound,
    ucb,
)
from auscultate.planning.prior import PriorMap
from auscultate.planning.spargp import (
    _BLOCK_MNK,
    SparGP,
    _gemm_rows,
    _MapObjective,
    _prior_mean_cols,
    _prior_value_and_grad,
    _rows_exact,
    _se_column,
    lbfgsb_minimize,
    se_kernel,
)

CENTERS = np.array([[-0.03, 0.05], [0.03, 0.05], [0.015, -0.03], [0.08, -0.05]])


def _gp(seed: int, n: int) -> tuple[SparGP, np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(seed)
    prior = PriorMap(CENTERS, np.full(4, 0.75), 0.02)
    truth = prior.transformed([0.011, -0.009, 1.2])
    cands = rng.uniform([-0.10, -0.12], [0.16, 0.12], size=(300, 2))
    gp = SparGP(prior, "spar")
    for i in rng.choice(300, size=n, replace=False):
        gp.observe(cands[i], float(truth(cands[i])[0] + rng.normal(0, 0.05)))
    return gp, cands, rng


def test_prior_value_and_grad_is_the_priors() -> None:
    rng = np.random.default_rng(1)
    for i in range(300):
        k = int(rng.integers(1, 7))
        pr = PriorMap(rng.uniform(-0.1, 0.1, (k, 2)), rng.uniform(0, 1, k), float(rng.uniform(0.005, 0.05)))
        pts = rng.uniform(-0.12, 0.12, (int(rng.integers(1, 60)), 2))
        if i % 5 == 0:
            pts[0] = pr.centers[0]  # r = 0: zero gradient
        th = np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), rng.uniform(0.5, 1.5)])
        want, got = pr.value_and_grad(pts, th), _prior_value_and_grad(pr, pts, th)
        assert np.array_equal(want[0], got[0]) and np.array_equal(want[1], got[1])


@pytest.mark.parametrize("n", [1, 2, 5, 12, 30])
def test_map_is_scipy_minimize_bit_for_bit(n: int) -> None:
    for seed in range(6):
        gp, _, _ = _gp(seed, n)
        a, b = copy.deepcopy(gp), copy.deepcopy(gp)
        a._fit_theta()
        b._fit_theta_scipy()
        assert np.array_equal(a.theta, b.theta) and a.map_evals == b.map_evals


def test_lbfgsb_minimize_on_a_bounded_quadratic() -> None:
    """A problem whose optimum lies on a bound, against scipy.optimize.minimize."""
    c = np.array([2.0, -0.5, 0.3])

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        d = x - c
        return float(d @ d + 0.1 * np.sin(5 * x).sum()), 2 * d + 0.5 * np.cos(5 * x)

    bounds = [(-1.0, 1.0), (-1.0, 1.0), (0.0, 1.0)]
    x0 = np.array([0.1, 0.2, 0.5])
    res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds)
    x, f, f0, nfev = lbfgsb_minimize(fun, x0, bounds)
    assert np.array_equal(x, res.x) and f == fun(res.x)[0] and f0 == fun(x0)[0] and nfev == res.nfev
    assert x[0] == 1.0  # the bound holds


def test_kernel_reuse_predicts_as_a_fresh_kernel() -> None:
    gp, cands, rng = _gp(3, 8)
    ref = copy.deepcopy(gp)
    for _ in range(6):
        m1, s1 = gp.predict(cands)
        ref._ks_cache.clear()
        m2, s2 = ref.predict(cands)
        assert np.array_equal(m1, m2) and np.array_equal(s1, s2)
        assert np.array_equal(gp._kernel_to_obs(cands), se_kernel(cands, gp.x_obs, gp.length_scale))
        p, q = cands[int(rng.integers(300))], float(rng.uniform())
        gp.observe(p, q)
        ref.observe(p, q)
    moved = cands.copy()
    moved[0, 0] += 1e-3  # another point set: computed afresh
    assert np.array_equal(gp.predict(moved)[0], ref.predict(moved)[0])


def test_map_objective_is_neg_log_posterior() -> None:
    """The MAP's objective (flat arrays, reused work arrays) gives neg_log_posterior's value and gradient,
    bit for bit, also where a reading sits on a bump's centre (r = 0: zero gradient)."""
    rng = np.random.default_rng(5)
    for i in range(200):
        k = int(rng.integers(1, 7))
        pr = PriorMap(rng.uniform(-0.1, 0.1, (k, 2)), rng.uniform(0, 1, k), float(rng.uniform(0.005, 0.05)))
        gp = SparGP(pr, "spar", sigma_theta=rng.uniform(1e-5, 0.1, 3), alpha=float(rng.uniform(0.001, 0.1)))
        n = int(rng.integers(1, 60))
        gp._x, gp._e = rng.uniform(-0.12, 0.12, (n, 2)), rng.uniform(0, 1, n)
        th = np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), rng.uniform(0.5, 1.5)])
        if i % 4 == 0:
            th[:2] = 0.0
            gp._x[0] = pr.centers[0]  # (x - 0) - c = 0 exactly
        obj = _MapObjective(gp)
        for t in (th, th + 1e-3, gp.theta0):  # the work arrays are reused between evaluations
            want, got = gp.neg_log_posterior(t), obj(t)
            assert want[0] == got[0] and np.array_equal(want[1], got[1])


def test_prior_and_kernel_columns_are_cdists() -> None:
    rng = np.random.default_rng(7)
    for _ in range(50):
        k = int(rng.integers(1, 7))
        pr = PriorMap(rng.uniform(-0.1, 0.1, (k, 2)), rng.uniform(0, 1, k), float(rng.uniform(0.005, 0.05)))
        pts = rng.uniform(-0.15, 0.15, (int(rng.integers(1, 500)), 2))
        th = np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), rng.uniform(0.5, 1.5)])
        assert np.array_equal(_prior_mean_cols(pr, pts[:, 0], pts[:, 1], th), pr(pts, th))
        x = rng.uniform(-0.15, 0.15, 2)
        for s2 in (1.0, 0.7):
            col = _se_column(pts[:, 0].copy(), pts[:, 1].copy(), x, 0.02, s2)
            assert np.array_equal(col, se_kernel(pts, x[None], 0.02, s2)[:, 0])


def test_refit_is_the_plain_refit() -> None:
    """K + alpha I grown in place and LAPACK called directly: cho_factor/cho_solve/solve_triangular's bits."""
    gp, cands, rng = _gp(4, 0)
    ref = copy.deepcopy(gp)
    for step in range(25):
        if step % 5 == 4:
            idx = rng.choice(300, size=3, replace=False)
            q = rng.uniform(0, 1, 3)
            gp.observe_many(cands[idx], q)
            ref.observe_many(cands[idx], q)
        else:
            i, q = int(rng.integers(300)), float(rng.uniform())
            gp.observe(cands[i], q)
            ref.observe(cands[i], q)
        ref._refit_gp_plain()
        assert gp._chol is not None and ref._chol is not None
        assert np.array_equal(gp._chol[0], ref._chol[0]) and np.array_equal(gp._w, ref._w)
        assert np.array_equal(gp._linv, ref._linv)
        m1, s1 = gp.predict(cands)
        m2, s2 = ref._predict_plain(cands)
        assert np.array_equal(m1, m2) and np.array_equal(s1, s2)


def test_gemm_rows_are_the_single_gemms_rows() -> None:
    """Blocks and picked rows of the std's GEMM carry the single GEMM's bits (shapes that OpenBLAS keeps
    on one thread, and several blocks through a small block size)."""
    assert _rows_exact()
    rng = np.random.default_rng(11)
    for n, n_pts in ((1, 9), (2, 7), (5, 65), (12, 301), (40, 150), (33, 203)):
        a = rng.random((n_pts, n))
        b = np.asfortranarray(rng.random((n, n))).T
        full = a @ b
        for mnk in (_BLOCK_MNK, 16 * n * n):
            assert np.array_equal(_gemm_rows(a, b, None, mnk), full)
            for size in (1, 2, 7, 8, 9, 30):
                rows = np.sort(rng.choice(n_pts, size=min(size, n_pts), replace=False))
                assert np.array_equal(_gemm_rows(a, b, rows, mnk), full[rows])
            last = np.arange(n_pts - max(1, n_pts % 8), n_pts)
            assert np.array_equal(_gemm_rows(a, b, last, mnk), full[last])


def _ei(
    best: float,
) -> tuple[Callable[[np.ndarray, np.ndarray], np.ndarray], Callable[[np.ndarray, np.ndarray], np.ndarray]]:
    return (lambda m, s: expected_improvement(m, s, best)), (
        lambda m, s: expected_improvement_bound(m, s, best)
    )


@pytest.mark.parametrize("acq", ["EI", "UCB"])
def test_argmax_score_is_the_argmax_over_predict(acq: str) -> None:
    """The pruned argmax gives the index and the value of argmax_masked(score(*predict(xy)), valid), bit for
    bit, step after step (the std bound comes from the previous prediction), with points ruled out."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # the plain reference's single GEMM then has one thread's bits
        for seed in range(3):
            rng = np.random.default_rng(seed)
            prior = PriorMap(CENTERS, np.full(4, 0.75), 0.02)
            truth = prior.transformed([0.011, -0.009, 1.2])
            cands = rng.uniform([-0.10, -0.12], [0.16, 0.12], size=(int(rng.choice([97, 400, 1203])), 2))
            gp = SparGP(prior, "spar")
            valid = np.ones(cands.shape[0], dtype=bool)
            pruned = 0
            for _ in range(30):
                best = float(gp.e_obs.max()) if gp.n_obs else 0.0
                if acq == "EI":
                    score, bound = _ei(best)
                    j, v = gp.argmax_score(cands, score, valid, bound)
                    vals = expected_improvement(*gp._predict_plain(cands), best)
                else:
                    j, v = gp.argmax_score(cands, lambda m, s: ucb(m, s, 0.5), valid)
                    vals = ucb(*gp._predict_plain(cands), 0.5)
                k = argmax_masked(vals, valid)
                assert j == k and v == float(vals[k])
                pruned += next(iter(gp._ks_cache.values())).var is not None if gp._ks_cache else 0
                valid[j] = False
                i = j if rng.random() < 0.7 else int(rng.integers(cands.shape[0]))
                valid[i] = False
                gp.observe(cands[i], float(truth(cands[i])[0] + rng.normal(0, 0.05)))
            assert pruned > 20  # the pruned path ran


def test_expected_improvement_bound_bounds_ei() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        m = rng.normal(0, 1, 3000) * 10 ** rng.uniform(-3, 1)
        s_ub = 10 ** rng.uniform(-6, 0.5, 3000)
        s = s_ub * rng.uniform(0, 1, 3000)
        s[::7], s[::11] = s_ub[::7], 0.0
        best = float(rng.uniform(-1, 1))
        ub = expected_improvement_bound(m, s_ub, best)
        assert np.all(expected_improvement(m, s, best) <= ub)
        assert np.all(ub - expected_improvement(m, s_ub, best) <= 0.005 * s_ub + 1e-12)

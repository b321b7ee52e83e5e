"""The BO step's fast paths (issue 28) give the same numbers, bit for bit, as the plain ones."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.optimize import minimize

from auscultate.planning.prior import PriorMap
from auscultate.planning.spargp import SparGP, _prior_value_and_grad, lbfgsb_minimize, se_kernel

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

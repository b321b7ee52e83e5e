"""SPAR-GP: GP algebra against scikit-learn, MAP of theta, modes, errors."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF

from auscultate.planning.prior import PriorMap
from auscultate.planning.spargp import SparGP, SparGPError

CENTERS = np.array([[-0.03, 0.05], [0.03, 0.05], [0.015, -0.03], [0.08, -0.05]])
PRIOR = PriorMap(CENTERS, np.full(4, 0.75), 0.02)
ALPHA = 0.0417


def sklearn_gp(x: np.ndarray, y: np.ndarray) -> GaussianProcessRegressor:
    gpr = GaussianProcessRegressor(kernel=RBF(0.02), alpha=ALPHA, optimizer=None, normalize_y=False)
    return gpr.fit(x, y)


def test_zero_mode_matches_sklearn() -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.05, 0.1, (15, 2))
    e = rng.uniform(0, 1, 15)
    gp = SparGP(None, "zero", alpha=ALPHA)
    for xi, ei in zip(x, e, strict=True):
        gp.observe(xi, float(ei))
    xs = rng.uniform(-0.05, 0.1, (300, 2))
    m, s = gp.predict(xs)
    ms, ss = sklearn_gp(x, e).predict(xs, return_std=True)
    np.testing.assert_allclose(m, ms, atol=1e-9)
    np.testing.assert_allclose(s, ss, atol=1e-7)
    np.testing.assert_array_equal(gp.theta, [0.0, 0.0, 1.0])


def test_fixed_mode_is_prior_plus_residual_gp() -> None:
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.05, 0.1, (10, 2))
    e = rng.uniform(0, 1, 10)
    gp = SparGP(PRIOR, "fixed", alpha=ALPHA)
    for xi, ei in zip(x, e, strict=True):
        gp.observe(xi, float(ei))
    np.testing.assert_array_equal(gp.theta, [0.0, 0.0, 1.0])
    xs = rng.uniform(-0.05, 0.1, (100, 2))
    m, s = gp.predict(xs)
    ms, ss = sklearn_gp(x, e - PRIOR(x)).predict(xs, return_std=True)
    np.testing.assert_allclose(m, PRIOR(xs) + ms, atol=1e-9)
    np.testing.assert_allclose(s, ss, atol=1e-7)


def test_no_observation_predicts_the_prior() -> None:
    gp = SparGP(PRIOR, "spar")
    xs = np.random.default_rng(2).uniform(-0.05, 0.1, (50, 2))
    m, s = gp.predict(xs)
    np.testing.assert_allclose(m, PRIOR(xs))
    np.testing.assert_allclose(s, 1.0)


def test_map_recovers_a_shift_and_scale_from_clean_readings() -> None:
    true_theta = np.array([0.012, -0.008, 1.15])
    truth = PRIOR.transformed(true_theta)
    gx, gy = np.meshgrid(np.linspace(-0.06, 0.12, 10), np.linspace(-0.09, 0.09, 10))
    x = np.column_stack([gx.ravel(), gy.ravel()])
    gp = SparGP(PRIOR, "spar", alpha=ALPHA)
    gp.observe_many(x, truth(x))
    np.testing.assert_allclose(gp.theta[:2], true_theta[:2], atol=2e-3)
    assert abs(gp.theta[2] - true_theta[2]) < 0.05
    # the MAP beats theta_o and the truth on its own objective (it is a posterior mode)
    f_map = gp.neg_log_posterior(gp.theta)[0]
    assert f_map <= gp.neg_log_posterior(np.array([0.0, 0.0, 1.0]))[0]
    assert f_map <= gp.neg_log_posterior(true_theta)[0] + 1e-9


def test_map_stays_at_theta0_under_a_strong_prior_and_moves_with_data() -> None:
    gp = SparGP(PRIOR, "spar", sigma_theta=(1e-10, 1e-10, 1e-10))
    gp.observe(CENTERS[0] + 0.01, 0.1)
    np.testing.assert_allclose(gp.theta, [0, 0, 1], atol=1e-6)
    gp2 = SparGP(PRIOR, "spar")
    gp2.observe(CENTERS[3], 0.3)  # much lower than the 0.75 prior peak: scale drops
    assert gp2.theta[2] < 1.0


def test_neg_log_posterior_gradient() -> None:
    rng = np.random.default_rng(3)
    gp = SparGP(PRIOR, "spar")
    for xi in rng.uniform(-0.05, 0.1, (8, 2)):
        gp.observe(xi, float(rng.uniform(0, 1)))
    th = np.array([0.004, -0.003, 0.9])
    _, g = gp.neg_log_posterior(th)
    h = 1e-7
    fd = [
        (gp.neg_log_posterior(th + h * np.eye(3)[j])[0] - gp.neg_log_posterior(th - h * np.eye(3)[j])[0])
        / (2 * h)
        for j in range(3)
    ]
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4)


def test_map_is_order_independent_and_batch_equals_one_by_one() -> None:
    rng = np.random.default_rng(4)
    x = rng.uniform(-0.05, 0.1, (6, 2))
    e = rng.uniform(0, 1, 6)
    a, b, c = SparGP(PRIOR, "spar"), SparGP(PRIOR, "spar"), SparGP(PRIOR, "spar")
    for i in range(6):
        a.observe(x[i], float(e[i]))
    for i in reversed(range(6)):
        b.observe(x[i], float(e[i]))
    c.observe_many(x, e)
    np.testing.assert_allclose(a.theta, b.theta, atol=1e-6)
    np.testing.assert_array_equal(a.theta, c.theta)
    np.testing.assert_allclose(a.predict(x)[0], c.predict(x)[0], atol=1e-12)


def test_errors() -> None:
    with pytest.raises(SparGPError, match="needs a PriorMap"):
        SparGP(None, "spar")
    with pytest.raises(SparGPError, match="mode"):
        SparGP(PRIOR, "bogus")  # type: ignore[arg-type]
    with pytest.raises(SparGPError, match="alpha"):
        SparGP(PRIOR, "spar", alpha=0.0)
    with pytest.raises(SparGPError, match="sigma_theta"):
        SparGP(PRIOR, "spar", sigma_theta=(1.0, -1.0, 1.0))
    gp = SparGP(PRIOR, "spar")
    with pytest.raises(SparGPError, match="finite"):
        gp.observe(np.zeros(2), float("nan"))
    with pytest.raises(SparGPError, match="coronal point"):
        gp.observe(np.zeros(3), 0.5)
    assert gp.n_obs == 0

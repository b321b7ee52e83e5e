"""SPAR-GP: a semi-parametric residual Gaussian process (Zhu, Smith, Hauser, RA-L 2022, Sec. "SPAR-GP").

The quality field is modelled as ``e(x) ~ mu_theta(x) + f(x)`` with ``mu_theta`` the prior map
(``auscultate.planning.prior.PriorMap``) and ``f ~ GP(0, k)`` with the squared-exponential kernel

    k(x, x') = s2 * exp(-||x - x'||^2 / (2 l^2)),     l = length_scale (0.02 m in the paper).

After every reading the latent ``theta = [tx, ty, c]`` is re-estimated by MAP (paper eq. 1):

    theta* = argmin_theta  sum_i (e_i - mu_theta(x_i))^2 / (2 alpha) + (theta - theta_o)^T Sigma^-1 (theta - theta_o) / 2

(Gaussian likelihood with variance ``alpha``, Gaussian prior ``N(theta_o, Sigma)``), solved with
``scipy.optimize.minimize(method="L-BFGS-B")`` and the analytic gradient, started at ``theta_o`` every
time (so theta is a function of the readings alone, not of the order they came in), inside a box of ``theta_o +- 5 sqrt(diag Sigma)`` (c kept >= 0.01). The GP is then refit on the
residuals ``y_i = e_i - mu_theta*(x_i)``:

    mean_f(x*) = k*^T (K + alpha I)^-1 y,     var_f(x*) = s2 - k*^T (K + alpha I)^-1 k*

with a Cholesky factor (``scipy.linalg.cho_factor``).

Noise convention: ``alpha`` is a *variance*, added to the kernel diagonal exactly like scikit-learn's
``GaussianProcessRegressor(alpha=...)``; the paper's ``K + sigma^2 I`` and its value 0.0417 (the sample
variance, ddof=1, of four ratings such as {0, .25, .25, .5}: 0.125/3) both read as a variance. The MAP
likelihood uses the same variance. ``Sigma``'s diagonal ``sigma_theta`` holds variances too (the paper's
1.33e-4 = 0.04^2/12 is the variance of U(-0.02, 0.02), 0.03 = 0.6^2/12 that of U(0.7, 1.3)).
The kernel variance ``s2`` (``signal_var``) is 1.0, scikit-learn's default ``RBF`` with no
``ConstantKernel``; the paper does not state it.

Modes: ``"spar"`` (MAP of theta), ``"fixed"`` (residual GP on ``mu_theta_o``, theta never moves),
``"zero"`` (plain zero-mean GP on the readings; no prior map).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.optimize import minimize
from scipy.spatial.distance import cdist

from auscultate.planning.prior import PriorMap

try:  # the L-BFGS-B routine that scipy.optimize.minimize calls (see lbfgsb_minimize)
    from scipy.optimize import _lbfgsb
except ImportError:  # pragma: no cover
    _lbfgsb = None

__all__ = ["PriorMode", "SparGP", "SparGPError", "se_kernel"]

PriorMode = Literal["spar", "fixed", "zero"]


class SparGPError(ValueError):
    """Bad configuration or observation for a SparGP."""


def se_kernel(a: np.ndarray, b: np.ndarray, length_scale: float, signal_var: float = 1.0) -> np.ndarray:
    """Squared-exponential kernel matrix ``s2 * exp(-||a_i - b_j||^2 / (2 l^2))``, shape (len(a), len(b))."""
    k = cdist(a, b, "sqeuclidean")
    k *= -0.5 / (length_scale * length_scale)
    np.exp(k, out=k)
    if signal_var != 1.0:
        k *= signal_var
    return k


def _prior_value_and_grad(prior: PriorMap, pts: np.ndarray, th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``prior.value_and_grad(pts, th)`` for ``pts`` (N, 2) float64 and ``th`` (3,) float64: the same
    operations on the same values (``(diff**2).sum(axis=2)`` over two coordinates is ``dx*dx + dy*dy``),
    without the input checks and the (N, K, 2) temporaries."""
    c = prior.centers
    z = pts - th[:2]
    dx = z[:, 0:1] - c[None, :, 0]
    dy = z[:, 1:2] - c[None, :, 1]
    d = np.sqrt(dx * dx + dy * dy)
    vals = prior.amplitudes[None, :] * np.exp(-d / prior.decay_m)
    k = vals.argmax(axis=1)
    rows = np.arange(pts.shape[0])
    b = vals[rows, k]
    r = d[rows, k]
    pos = r > 0
    coef = np.where(pos, th[2] * b / prior.decay_m / np.where(pos, r, 1.0), 0.0)
    grad = np.empty((pts.shape[0], 3))
    grad[:, 0] = coef * dx[rows, k]
    grad[:, 1] = coef * dy[rows, k]
    grad[:, 2] = b
    return th[2] * b, grad


def lbfgsb_minimize(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    bounds: Sequence[tuple[float, float]],
) -> tuple[np.ndarray, float, float, int]:
    """Minimise ``fun`` (value, gradient) from ``x0`` inside finite ``bounds`` with L-BFGS-B:
    ``(x, fun(x), fun(x0), evaluations)``.

    The loop of ``scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds)`` with its
    defaults (``maxcor=10``, ``ftol=2.22e-9``, ``gtol=1e-5``, ``maxls=20``), calling the same
    ``setulb`` routine with the same arguments, so the iterates and the result are the same bit for bit
    (``tests/test_spargp.py`` checks it); what it skips is ``minimize``'s per-call set-up (option
    checks, ``ScalarFunction``, the result object and its inverse-Hessian operator), which cost more
    than the dozen objective evaluations of a SPAR-GP MAP. ``x0`` must lie inside the bounds.
    """
    if _lbfgsb is None:  # pragma: no cover - a SciPy without the private module: the public route
        res = minimize(fun, x0, jac=True, method="L-BFGS-B", bounds=bounds)
        return np.asarray(res.x, dtype=np.float64), float(fun(res.x)[0]), float(fun(x0)[0]), int(res.nfev)
    n = x0.shape[0]
    m = 10
    low = np.array([b[0] for b in bounds], dtype=np.float64)
    up = np.array([b[1] for b in bounds], dtype=np.float64)
    nbd = np.full(n, 2, dtype=np.int32)  # both bounds finite
    x = np.array(x0, dtype=np.float64)
    f: Any = np.array(0.0, dtype=np.float64)
    g = np.zeros((n,), dtype=np.float64)
    wa = np.zeros(2 * m * n + 5 * n + 11 * m * m + 8 * m, np.float64)
    iwa = np.zeros(3 * n, dtype=np.int32)
    task = np.zeros(2, dtype=np.int32)
    ln_task = np.zeros(2, dtype=np.int32)
    lsave = np.zeros(4, dtype=np.int32)
    isave = np.zeros(44, dtype=np.int32)
    dsave = np.zeros(29, dtype=np.float64)
    factr = 2.2204460492503131e-09 / np.finfo(float).eps
    f0, g0 = fun(x.copy())
    last_x, last_f, last_g = x.copy(), f0, np.atleast_1d(g0)
    nfev, iters = 1, 0
    while True:
        g = g.astype(np.float64)
        _lbfgsb.setulb(m, x, low, up, nbd, f, g, factr, 1e-5, wa, iwa, task, lsave, isave, dsave, 20, ln_task)
        if task[0] == 3:  # f and g wanted at x
            if not np.array_equal(x, last_x):
                last_x = x.copy()
                fx, gx = fun(x.copy())
                last_f, last_g = fx, np.atleast_1d(gx)
                nfev += 1
            f, g = last_f, last_g
        elif task[0] == 1:  # a new iteration
            iters += 1
            if iters >= 15000:
                task[0], task[1] = 5, 504
            elif nfev > 15000:
                task[0], task[1] = 5, 502
        else:
            break
    fx = last_f if np.array_equal(x, last_x) else fun(x.copy())[0]
    return x, float(fx), float(f0), nfev


class SparGP:
    """Prior map + zero-mean SE-kernel GP on the residuals, with theta re-estimated by MAP ("spar")."""

    def __init__(
        self,
        prior: PriorMap | None,
        mode: PriorMode,
        theta0: Sequence[float] = (0.0, 0.0, 1.0),
        sigma_theta: Sequence[float] = (1.33e-4, 1.33e-4, 0.03),
        alpha: float = 0.0417,
        length_scale: float = 0.02,
        signal_var: float = 1.0,
    ) -> None:
        if mode not in ("spar", "fixed", "zero"):
            raise SparGPError(f"mode must be 'spar', 'fixed' or 'zero', got {mode!r}")
        if prior is None and mode != "zero":
            raise SparGPError(f"mode {mode!r} needs a PriorMap; pass one or use mode='zero'")
        th0 = np.asarray(theta0, dtype=np.float64).reshape(-1)
        sig = np.asarray(sigma_theta, dtype=np.float64).reshape(-1)
        if th0.shape != (3,) or not np.all(np.isfinite(th0)):
            raise SparGPError(f"theta0 must be 3 finite numbers [tx, ty, c], got {list(theta0)}")
        if sig.shape != (3,) or not np.all(sig > 0):
            raise SparGPError(
                f"sigma_theta must be 3 positive variances (diag of Sigma), got {list(sigma_theta)}"
            )
        if not (np.isfinite(alpha) and alpha > 0):
            raise SparGPError(f"alpha (observation noise variance) must be > 0, got {alpha}")
        if not (np.isfinite(length_scale) and length_scale > 0):
            raise SparGPError(f"length_scale must be a positive length in metres, got {length_scale}")
        if not (np.isfinite(signal_var) and signal_var > 0):
            raise SparGPError(f"signal_var must be > 0, got {signal_var}")
        self.prior = prior
        self.mode: PriorMode = mode
        self.theta0 = th0
        self.sigma_theta = sig
        self.alpha = float(alpha)
        self.length_scale = float(length_scale)
        self.signal_var = float(signal_var)
        sd = np.sqrt(sig)
        self._bounds = [
            (th0[0] - 5 * sd[0], th0[0] + 5 * sd[0]),
            (th0[1] - 5 * sd[1], th0[1] + 5 * sd[1]),
            (max(0.01, th0[2] - 5 * sd[2]), th0[2] + 5 * sd[2]),
        ]
        self._theta = th0.copy()
        self._x = np.empty((0, 2))
        self._e = np.empty(0)
        self._chol: tuple[np.ndarray, bool] | None = None
        self._w = np.empty(0)  # (K + alpha I)^-1 y
        self._linv = np.empty((0, 0))  # L^-1 with L L^T = K + alpha I
        self.map_evals = 0  # objective evaluations of the last MAP (diagnostics)
        # point set -> (points, readings' points, kernel matrix between them): see _kernel_to_obs
        self._ks_cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ------------------------------------------------------------------ state
    @property
    def theta(self) -> np.ndarray:
        """Current ``theta = [tx, ty, c]`` (a copy)."""
        return self._theta.copy()

    @property
    def n_obs(self) -> int:
        return int(self._e.shape[0])

    @property
    def x_obs(self) -> np.ndarray:
        return self._x.copy()

    @property
    def e_obs(self) -> np.ndarray:
        return self._e.copy()

    def prior_mean(self, xy: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """``mu_theta(xy)`` for the current (or given) theta; zeros in mode "zero"."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.mode == "zero" or self.prior is None:
            return np.zeros(pts.shape[0])
        return self.prior(pts, self._theta if theta is None else theta)

    # ------------------------------------------------------------------ MAP
    def neg_log_posterior(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """``-log L(theta) h(theta)`` up to a constant, and its gradient (3,).

        The prior's value and gradient come from :func:`_prior_value_and_grad`, the arithmetic of
        :meth:`PriorMap.value_and_grad` in fewer NumPy calls (the same values bit for bit; a test checks
        it): the MAP evaluates this a dozen times per reading on a few dozen points, where each NumPy
        call's overhead costs more than its arithmetic."""
        assert self.prior is not None
        mu, g = _prior_value_and_grad(self.prior, self._x, theta)
        r = self._e - mu
        dth = theta - self.theta0
        val = 0.5 * float(r @ r) / self.alpha + 0.5 * float((dth * dth / self.sigma_theta).sum())
        grad = -(g.T @ r) / self.alpha + dth / self.sigma_theta
        return val, grad

    def _fit_theta(self) -> None:
        """The MAP of theta by L-BFGS-B from ``theta_o`` (:func:`lbfgsb_minimize`: the iterates of
        ``scipy.optimize.minimize(method="L-BFGS-B")``, bit for bit, without its per-call set-up)."""
        x, f, f0, nfev = lbfgsb_minimize(self.neg_log_posterior, self.theta0, self._bounds)
        self.map_evals = nfev
        # keep the better of the optimum and the start (L-BFGS-B may stop at a kink of the max-of-bumps)
        self._theta = x if f <= f0 else self.theta0.copy()

    def _fit_theta_scipy(self) -> None:
        """:meth:`_fit_theta` through ``scipy.optimize.minimize`` (the reference a test compares with)."""

        def fun(th: np.ndarray) -> tuple[float, np.ndarray]:
            return self.neg_log_posterior(th)

        res = minimize(fun, self.theta0, jac=True, method="L-BFGS-B", bounds=self._bounds)
        self.map_evals = int(res.nfev)
        cand = np.asarray(res.x, dtype=np.float64)
        self._theta = cand if fun(cand)[0] <= fun(self.theta0)[0] else self.theta0.copy()

    # ------------------------------------------------------------------ GP
    def _refit_gp(self) -> None:
        n = self.n_obs
        if n == 0:
            self._chol = None
            self._w = np.empty(0)
            return
        y = self._e - self.prior_mean(self._x)
        kmat = se_kernel(self._x, self._x, self.length_scale, self.signal_var)
        kmat[np.diag_indices(n)] += self.alpha
        self._chol = cho_factor(kmat, lower=True, check_finite=False)
        self._w = cho_solve(self._chol, y, check_finite=False)
        # L^-1 (n x n) once per fit: the predictive variance is then one GEMM, s2 - ||L^-1 k*||^2
        self._linv = solve_triangular(np.tril(self._chol[0]), np.eye(n), lower=True, check_finite=False)

    def observe(self, xy: np.ndarray, e: float) -> None:
        """Add a reading ``e`` at ``xy`` (2,): MAP of theta (mode "spar"), then refit the residual GP."""
        pt = np.asarray(xy, dtype=np.float64).reshape(-1)
        if pt.shape != (2,) or not np.all(np.isfinite(pt)):
            raise SparGPError(f"xy must be one finite coronal point (2,), got {np.asarray(xy).tolist()}")
        if not np.isfinite(e):
            raise SparGPError(f"quality must be a finite number, got {e}")
        self._x = np.vstack([self._x, pt[None, :]])
        self._e = np.append(self._e, float(e))
        if self.mode == "spar":
            self._fit_theta()
        self._refit_gp()

    def observe_many(self, xy: np.ndarray, e: np.ndarray) -> None:
        """Add readings ``e`` (n,) at ``xy`` (n, 2) at once: one MAP and one GP refit (same result as
        ``observe`` one by one, since the MAP starts at ``theta_o`` and depends on the readings only)."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        ev = np.asarray(e, dtype=np.float64).reshape(-1)
        if pts.shape[0] != ev.shape[0]:
            raise SparGPError(f"got {pts.shape[0]} points but {ev.shape[0]} readings")
        if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(ev))):
            raise SparGPError("points and readings must be finite")
        if ev.shape[0] == 0:
            return
        self._x = np.vstack([self._x, pts])
        self._e = np.concatenate([self._e, ev])
        if self.mode == "spar":
            self._fit_theta()
        self._refit_gp()

    def set_theta(self, theta: Sequence[float]) -> None:
        """Force theta (e.g. from a replayed log) and refit the GP on the new residuals."""
        th = np.asarray(theta, dtype=np.float64).reshape(-1)
        if th.shape != (3,) or not np.all(np.isfinite(th)):
            raise SparGPError(f"theta must be 3 finite numbers, got {list(theta)}")
        self._theta = th
        self._refit_gp()

    def predict_gp(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residual GP mean and std at ``xy`` (N, 2)."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self._chol is None:
            return np.zeros(pts.shape[0]), np.full(pts.shape[0], np.sqrt(self.signal_var))
        ks = self._kernel_to_obs(pts)  # (N, n)
        mean = ks @ self._w
        v = ks @ self._linv.T  # rows: (L^-1 k*)^T
        var = self.signal_var - np.einsum("ij,ij->i", v, v)
        np.maximum(var, 0.0, out=var)
        return mean, np.sqrt(var, out=var)

    def _kernel_to_obs(self, pts: np.ndarray) -> np.ndarray:
        """``se_kernel(pts, x_obs)``, keeping the matrix per point set: readings are only ever appended,
        so the next call with the same points computes the new readings' columns alone (each entry
        depends on its two points only, so the matrix is the same bit for bit; a test checks it). A
        policy predicts over the same candidate sets after every reading."""
        n = self._x.shape[0]
        key = (pts.shape[0], hash(pts.tobytes()))
        hit = self._ks_cache.get(key)
        if hit is not None:
            cpts, cx, ks = hit
            m = cx.shape[0]
            if m <= n and np.array_equal(cpts, pts) and np.array_equal(cx, self._x[:m]):
                if m < n:
                    new = se_kernel(pts, self._x[m:], self.length_scale, self.signal_var)
                    ks = np.hstack([ks, new])
                    self._ks_cache[key] = (cpts, self._x.copy(), ks)
                return ks
        ks = se_kernel(pts, self._x, self.length_scale, self.signal_var)
        if len(self._ks_cache) >= 32:  # a policy has a few regions plus all candidates
            self._ks_cache.pop(next(iter(self._ks_cache)))
        self._ks_cache[key] = (pts.copy(), self._x.copy(), ks)
        return ks

    def predict(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Total mean ``mu_theta(x) + mean_f(x)`` and the GP std ``sd_f(x)`` at ``xy`` (N, 2)."""
        mean_f, sd_f = self.predict_gp(xy)
        return self.prior_mean(xy) + mean_f, sd_f

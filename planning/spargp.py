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

Speed (issue 28, ``auscultate bench bo-step``): the MAP's objective, the refit and the prediction run
the same floating-point operations as the plain code (kept as ``neg_log_posterior``,
``_fit_theta_scipy``, ``_refit_gp_plain``, ``_predict_plain``; ``tests/test_bo_exact.py`` checks the
bits) in fewer NumPy calls, with the kernel to the readings grown per point set and ``K + alpha I``
grown in place. ``argmax_score`` is the acquisition's argmax with the exact std only where it can
matter. The std's GEMM runs in row blocks that OpenBLAS keeps on one thread (``_gemm_rows``): with
several BLAS threads the single GEMM's last bits depended on how OpenBLAS shared the rows out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from scipy.linalg import cho_factor, cho_solve, get_lapack_funcs, solve_triangular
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


def _prior_mean_cols(prior: PriorMap, px: np.ndarray, py: np.ndarray, th: np.ndarray) -> np.ndarray:
    """``prior(pts, th)`` for the points with coordinates ``px``, ``py`` (N,) float64: the same operations on
    the same values (``cdist``'s Euclidean distance over two coordinates is ``sqrt(dx*dx + dy*dy)``, a test
    checks it bit for bit), on (K, N) arrays: the maximum over the K bumps is then one elementwise
    ``maximum`` per bump row instead of a reduction along a short axis, which costs more than the
    ``exp``."""
    c = prior.centers
    dx = (px - th[0])[None, :] - c[:, 0:1]
    dy = (py - th[1])[None, :] - c[:, 1:2]
    d = dx * dx
    dy *= dy
    d += dy
    np.sqrt(d, out=d)
    d *= -1.0 / prior.decay_m
    np.exp(d, out=d)
    d *= prior.amplitudes[:, None]
    return th[2] * np.maximum.reduce(d, axis=0)


def _se_column(
    px: np.ndarray, py: np.ndarray, x: np.ndarray, length_scale: float, signal_var: float
) -> np.ndarray:
    """``se_kernel(pts, x[None])[:, 0]`` for the points ``px``, ``py`` (N,) and one point ``x`` (2,), bit for bit
    (``cdist``'s squared Euclidean distance over two coordinates is ``dx*dx + dy*dy``)."""
    dx = px - x[0]
    dy = py - x[1]
    k = dx * dx
    dy *= dy
    k += dy
    k *= -0.5 / (length_scale * length_scale)
    np.exp(k, out=k)
    if signal_var != 1.0:
        k *= signal_var
    return k


class _MapObjective:
    """``SparGP.neg_log_posterior`` for one MAP (fixed readings), bit for bit, in fewer and cheaper NumPy
    calls: the (N, K) arrays of the prior as flat contiguous (N K,) arrays (the readings' coordinates
    repeated per bump, the bumps' tiled per reading, so every step is one same-shape operation on the
    same values), the winning bump's entries by one flat ``take``, the 3-vector arithmetic on Python floats
    (the same IEEE operations; a 3-element NumPy ``sum`` adds left to right); the gradient matrix (N, 3)
    and its product with the residuals are the same array and the same BLAS call as there.
    ``tests/test_bo_exact.py`` checks the values and the MAP."""

    def __init__(self, gp: SparGP) -> None:
        assert gp.prior is not None
        pr = gp.prior
        n, k = gp._x.shape[0], pr.centers.shape[0]
        self.n, self.k = n, k
        self.p = np.repeat(gp._x.T, k, axis=1)  # (2, N K): each reading's x, y once per bump
        self.c, self.amps = gp._prior_tiles(n)  # (2, N K) bumps' x, y tiled per reading; (N K,)
        self.e = gp._e
        self.neg_w = -pr.decay_m
        self.w = pr.decay_m
        self.flat0 = _ARANGE[: n * k : k] if n * k <= _ARANGE.shape[0] else np.arange(0, n * k, k)
        self.th0 = gp.theta0.tolist()
        self.sig = gp.sigma_theta.tolist()
        self.alpha = gp.alpha

        # work arrays, reused by every evaluation (none of them leaves __call__)
        nk = n * k
        self.dd, self.sq = np.empty((2, nk)), np.empty((2, nk))
        self.d, self.vals = np.empty(nk), np.empty(nk)
        self.vals2 = self.vals.reshape(n, k)
        self.idx = np.empty(n, dtype=np.intp)
        self.b, self.r, self.mu, self.coef, self.res = (np.empty(n) for _ in range(5))
        self.dk = np.empty((2, n))
        self.g = np.empty((n, 3))  # C-ordered (N, 3) as in neg_log_posterior: g.T @ res is the same GEMV
        self.gt, self.g_xy_t, self.g_c = self.g.T, self.g[:, :2].T, self.g[:, 2]

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        t0, t1, t2 = theta.tolist()
        n = self.n
        dd, d, vals, coef = self.dd, self.d, self.vals, self.coef
        np.subtract(self.p[0], t0, out=dd[0])  # z = pts - t, then z - c: [dx; dy] (2, N K)
        np.subtract(self.p[1], t1, out=dd[1])
        dd -= self.c
        sq = np.multiply(dd, dd, out=self.sq)
        np.add(sq[0], sq[1], out=d)  # dx*dx + dy*dy
        np.sqrt(d, out=d)
        np.divide(d, self.neg_w, out=vals)  # (-d) / w, the same IEEE quotient
        np.exp(vals, out=vals)
        vals *= self.amps
        idx = self.vals2.argmax(axis=1, out=self.idx)
        idx += self.flat0
        b = vals.take(idx, out=self.b)
        r = d.take(idx, out=self.r)
        mu = np.multiply(b, t2, out=self.mu)  # th[2] * b
        np.divide(mu, self.w, out=coef)  # th[2] * b / w / r
        if np.count_nonzero(r) == n:
            coef /= r
        else:
            pos = r > 0
            coef = np.where(pos, coef / np.where(pos, r, 1.0), 0.0)
        np.multiply(dd.take(idx, axis=1, out=self.dk), coef, out=self.g_xy_t)  # coef * [dx; dy] of the winner
        np.copyto(self.g_c, b)
        res = np.subtract(self.e, mu, out=self.res)
        o0, o1, o2 = self.th0
        s0, s1, s2 = self.sig
        d0, d1, d2 = t0 - o0, t1 - o1, t2 - o2
        al = self.alpha
        val = 0.5 * float(res @ res) / al + 0.5 * ((d0 * d0 / s0 + d1 * d1 / s1) + d2 * d2 / s2)
        gr = (self.gt @ res).tolist()
        grad = np.array([-gr[0] / al + d0 / s0, -gr[1] / al + d1 / s1, -gr[2] / al + d2 / s2])
        return val, grad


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
    # x == last_x as np.array_equal has it (elementwise ==), on Python floats: cheaper for 3 numbers
    last_x, last_f, last_g = x.tolist(), f0, np.atleast_1d(g0)
    nfev, iters = 1, 0
    setulb = _lbfgsb.setulb
    while True:
        g = g.astype(np.float64)
        setulb(m, x, low, up, nbd, f, g, factr, 1e-5, wa, iwa, task, lsave, isave, dsave, 20, ln_task)
        if task[0] == 3:  # f and g wanted at x
            xl = x.tolist()
            if xl != last_x:
                last_x = xl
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
    fx = last_f if x.tolist() == last_x else fun(x.copy())[0]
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
        # point set -> its kernel columns to the readings and its last variances: see _point_set
        self._ks_cache: dict[tuple[int, int], _PointSet] = {}
        # K + alpha I over the readings x_obs[:m], grown in place as readings come: see _refit_gp
        self._kxx = np.empty((0, 0))
        self._kxx_x = np.empty((0, 2))
        self._tiles = (np.empty((2, 0)), np.empty(0))  # see _prior_tiles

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
        th = self._theta if theta is None else np.asarray(theta, dtype=np.float64).reshape(3)
        return _prior_mean_cols(self.prior, pts[:, 0], pts[:, 1], th)

    # ------------------------------------------------------------------ MAP
    def _prior_tiles(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The bumps' x, y (2, N K) and amplitudes (N K,) tiled for ``n`` readings, kept between MAPs."""
        assert self.prior is not None
        k = self.prior.centers.shape[0]
        if self._tiles[1].shape[0] < n * k:
            reps = max(2 * n, 32)
            self._tiles = (np.tile(self.prior.centers.T, reps), np.tile(self.prior.amplitudes, reps))
        c, a = self._tiles
        return c[:, : n * k], a[: n * k]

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
        x, f, f0, nfev = lbfgsb_minimize(_MapObjective(self), self.theta0, self._bounds)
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
        """Cholesky refit of the residual GP: :meth:`_refit_gp_plain`'s numbers bit for bit, with
        ``K + alpha I`` grown by the new readings' rows only (each entry depends on its two points
        alone) and the LAPACK routines that ``cho_factor``, ``cho_solve`` and ``solve_triangular`` call,
        with their arguments, without the wrappers' checks."""
        n = self.n_obs
        if n == 0:
            self._chol = None
            self._w = np.empty(0)
            return
        y = self._e - self.prior_mean(self._x)
        kmat = self._kernel_matrix()
        c, info = _POTRF(kmat, lower=1, clean=0, overwrite_a=0)
        if info > 0:
            raise np.linalg.LinAlgError(f"{info}-th leading minor of the array is not positive definite")
        self._chol = (c, True)
        self._w, _ = _POTRS(c, y, lower=1, overwrite_b=0)
        # L^-1 (n x n) once per fit: the predictive variance is then one GEMM, s2 - ||L^-1 k*||^2.
        # solve_triangular(tril(c), I, lower=True) solves the transposed system of its C-ordered
        # tril(c): Fortran U = L^T (only the upper triangle of c.T is read), trans=1.
        self._linv, _ = _TRTRS(c.T, _eye(n), lower=0, trans=1, unitdiag=0, overwrite_b=0)

    def _kernel_matrix(self) -> np.ndarray:
        """``se_kernel(x_obs, x_obs) + alpha I`` (a view of a buffer kept between refits)."""
        n = self.n_obs
        m = self._kxx_x.shape[0]
        if m > n or not np.array_equal(self._kxx_x, self._x[:m]):
            m = 0
        if self._kxx.shape[0] < n:
            buf = np.empty((max(2 * n, 16), max(2 * n, 16)))
            buf[:m, :m] = self._kxx[:m, :m]
            self._kxx = buf
        buf = self._kxx
        xs, ys = self._x[:n, 0], self._x[:n, 1]
        for j in range(m, n):
            col = _se_column(xs[: j + 1], ys[: j + 1], self._x[j], self.length_scale, self.signal_var)
            buf[: j + 1, j] = col
            buf[j, : j + 1] = col
            buf[j, j] = col[j] + self.alpha
        if m < n:
            self._kxx_x = self._x.copy()
        return buf[:n, :n]

    def _refit_gp_plain(self) -> None:
        """:meth:`_refit_gp` through ``cho_factor``, ``cho_solve`` and ``solve_triangular`` on the whole
        kernel matrix (the reference the tests and ``bench bo-step``'s "before" column use)."""
        n = self.n_obs
        if n == 0:
            self._chol = None
            self._w = np.empty(0)
            return
        y = self._e - (self.prior(self._x, self._theta) if self.mode != "zero" and self.prior else 0.0)
        kmat = se_kernel(self._x, self._x, self.length_scale, self.signal_var)
        kmat[np.diag_indices(n)] += self.alpha
        self._chol = cho_factor(kmat, lower=True, check_finite=False)
        self._w = cho_solve(self._chol, y, check_finite=False)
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
        ps, ks = self._point_set(pts)
        var = self._variance(ks, _rows_exact())
        ps.var = var.copy()
        return ks @ self._w, np.sqrt(var, out=var)

    def _variance(self, ks: np.ndarray, blocked: bool = False, rows: np.ndarray | None = None) -> np.ndarray:
        """``max(s2 - ||L^-1 k*||^2, 0)`` per row of ``ks`` (rows: ``k*^T``): one GEMM, or with ``blocked``
        through :func:`_gemm_rows` (the same rows on one BLAS thread; only ``rows`` if given)."""
        lt = self._linv.T
        v = _gemm_rows(ks, lt, rows) if blocked else ks @ lt  # rows: (L^-1 k*)^T
        var = self.signal_var - np.einsum("ij,ij->i", v, v)
        np.maximum(var, 0.0, out=var)
        return var

    def _variance_at(self, ks: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(take, var)``: :meth:`_variance`'s blocked values at the rows ``take`` that :func:`_gemm_rows`
        computes for ``rows`` (those, a few pad rows, the last ``N % 8``): all exact."""
        n = ks.shape[1]
        blk = max(8, (_BLOCK_MNK // max(1, n * n) - 8) // 8 * 8)
        take, v = _gemm_rows_at(ks, self._linv.T, rows, blk)
        var = self.signal_var - np.einsum("ij,ij->i", v, v)
        np.maximum(var, 0.0, out=var)
        return take, var

    def _point_set(self, pts: np.ndarray) -> tuple[_PointSet, np.ndarray]:
        """The cache entry of ``pts`` and ``se_kernel(pts, x_obs)`` (a view into it). Readings are only ever
        appended, so the next call with the same points computes the new readings' columns alone (each
        entry depends on its two points only, so the matrix is the same bit for bit; a test checks it).
        A policy predicts over the same candidate sets after every reading."""
        n = self._x.shape[0]
        key = (pts.shape[0], hash(pts.tobytes()))
        ps = self._ks_cache.get(key)
        if ps is not None:
            m = ps.x.shape[0]
            if not (m <= n and np.array_equal(ps.pts, pts) and np.array_equal(ps.x, self._x[:m])):
                ps = None
        if ps is None:
            if len(self._ks_cache) >= 32:  # a policy has a few regions plus all candidates
                self._ks_cache.pop(next(iter(self._ks_cache)))
            ps = _PointSet(pts)
            self._ks_cache[key] = ps
        ps.extend(self._x, self.length_scale, self.signal_var)
        return ps, ps.buf[:, :n]

    def _kernel_to_obs(self, pts: np.ndarray) -> np.ndarray:
        """``se_kernel(pts, x_obs)``, kept per point set (see :meth:`_point_set`)."""
        return self._point_set(np.asarray(pts, dtype=np.float64).reshape(-1, 2))[1]

    def predict(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Total mean ``mu_theta(x) + mean_f(x)`` and the GP std ``sd_f(x)`` at ``xy`` (N, 2)."""
        mean_f, sd_f = self.predict_gp(xy)
        return self.prior_mean(xy) + mean_f, sd_f

    def _predict_plain(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict` with the prior through ``PriorMap.__call__`` and the whole kernel to the readings
        computed afresh (the reference the tests and ``bench bo-step``'s "before" column use)."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        prior = self.prior(pts, self._theta) if self.mode != "zero" and self.prior else np.zeros(pts.shape[0])
        if self._chol is None:
            return prior + 0.0, np.full(pts.shape[0], np.sqrt(self.signal_var))
        ks = se_kernel(pts, self._x, self.length_scale, self.signal_var)
        return prior + ks @ self._w, np.sqrt(self._variance(ks))

    def argmax_score(
        self,
        xy: np.ndarray,
        score: Callable[[np.ndarray, np.ndarray], np.ndarray],
        valid: np.ndarray | None = None,
        bound: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    ) -> tuple[int, float]:
        """``(j, v)``: the row ``j`` of ``xy`` (N, 2) with the largest ``v = score(mean, std)`` among the
        ``valid`` rows (the lowest ``j`` on ties; ``(-1, nan)`` when none is valid), with ``mean, std =
        predict(xy)``: the same ``j`` and ``v``, bit for bit, as ``argmax_masked(score(*predict(xy)),
        valid)``. ``score`` must act elementwise and not decrease with the std at a fixed mean (EI, UCB
        with beta >= 0), with values of order 1 (it is compared to within 1e-12 absolute). ``bound(mean,
        std)``, if given, bounds ``score(mean, s)`` from above for every ``s <= std`` (a cheaper stand-in
        for ``score`` at the std's bound, e.g. ``acquisition.expected_improvement_bound``).

        The std is computed exactly only where it can matter. The variance at a point only drops as
        readings are added, so the variance this point set had at its last prediction, plus a bound
        ``delta`` on the rounding of both (see :meth:`_var_slack`), bounds the one now; ``score`` at that
        bound (widened by 1e-9 of the bounds' and the means' largest size, plus 1e-12) bounds each point's score. The exact std (the same GEMM rows as
        :meth:`predict`'s) is computed for the best 32 bounds, then for every point whose bound reaches
        the best exact score found; no other point can reach it. The mean is computed everywhere."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n_pts = pts.shape[0]
        ok = None if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
        if ok is not None and ok.shape[0] != n_pts:
            raise SparGPError(f"valid has {ok.shape[0]} entries for {n_pts} points")
        if n_pts == 0 or (ok is not None and not ok.any()):
            return -1, float("nan")
        slack = self._var_slack()
        ps = None if self._chol is None else self._point_set(pts)
        if ps is None or ps[0].var is None or n_pts <= 64 or not slack < self.signal_var or not _rows_exact():
            mean, std = self.predict(pts)
            vals = score(mean, std)
            j = int(np.argmax(vals if ok is None else np.where(ok, vals, -np.inf)))
            return j, float(vals[j])
        ent, ks = ps
        prior = (
            np.zeros(n_pts)
            if self.mode == "zero" or self.prior is None
            else _prior_mean_cols(self.prior, ent.px, ent.py, self._theta)
        )
        mean = prior + ks @ self._w  # predict's mean, bit for bit
        prev = ent.var
        assert prev is not None
        s_ub = np.minimum(prev + slack, self.signal_var)
        np.sqrt(s_ub, out=s_ub)
        ub = (score if bound is None else bound)(mean, s_ub)
        # the bounds' rounding: 1e-9 of the scale of the bounds and the means, and 1e-12
        widen = (
            1e-9 * (float(np.abs(ub).max()) + float(np.abs(mean).max()) + max(1.0, self.signal_var)) + 1e-12
        )
        if ok is not None:
            ub[~ok] = -np.inf
        top = np.argpartition(ub, n_pts - 32)[n_pts - 32 :]
        top, var_top = self._variance_at(ks, top)  # with a few more rows, exact too
        vals_top = score(mean[top], np.sqrt(var_top))
        if ok is not None:
            vals_top[~ok[top]] = -np.inf
        best = float(vals_top.max())
        if not np.isfinite(best):  # no bound to prune with: the plain path
            ent.var = None
            return self.argmax_score(pts, score, valid, bound)
        ub[top] = -np.inf  # done
        more = np.flatnonzero(ub >= best - widen)
        if more.size:
            more, var_more = self._variance_at(ks, more)
            vals_more = score(mean[more], np.sqrt(var_more))
            if ok is not None:
                vals_more[~ok[more]] = -np.inf
            idx = np.concatenate([top, more])
            vals = np.concatenate([vals_top, vals_more])
            var_new = np.concatenate([var_top, var_more])
        else:
            idx, vals, var_new = top, vals_top, var_top
        prev[idx] = var_new  # the variances now, where computed (a tighter bound next time)
        vmax = vals.max()
        j = int(idx[vals == vmax].min())
        return j, float(vmax)

    def _var_slack(self) -> float:
        """A bound on how far two computed variances at one point, with readings ``x_obs[:m]`` and
        ``x_obs[:n]`` (m <= n), can exceed the order of the exact ones: 64 times the first-order
        rounding bound of ``s2 - k^T (K + alpha I)^-1 k`` through a Cholesky factor, ``n^2 eps s2^2 (n s2 +
        alpha) / alpha^2`` (``||k||^2 <= n s2^2``, ``||(K + alpha I)^-1|| <= 1 / alpha``, backward error
        ``n eps ||K + alpha I||``), plus the GEMM's and the sum's ``n eps s2``."""
        n, s2, a = self.n_obs, self.signal_var, self.alpha
        eps = 2.220446049250313e-16  # float64
        return 64.0 * (n * n * eps * s2 * s2 * (n * s2 + a) / (a * a) + n * eps * s2)


class _PointSet:
    """A point set's cache entry: the points, their coordinates as columns, the kernel to the readings
    ``x`` (columns of ``buf``, grown in place) and the variances of its last prediction (rows computed
    with some prefix of ``x``; None before the first)."""

    __slots__ = ("buf", "pts", "px", "py", "var", "x")

    def __init__(self, pts: np.ndarray) -> None:
        self.pts = pts.copy()
        self.px = np.ascontiguousarray(pts[:, 0])
        self.py = np.ascontiguousarray(pts[:, 1])
        self.x = np.empty((0, 2))
        self.buf = np.empty((pts.shape[0], 0))
        self.var: np.ndarray | None = None

    def extend(self, x: np.ndarray, length_scale: float, signal_var: float) -> None:
        """Add the kernel columns of the readings ``x[m:]`` (``x[:m]`` are those already held)."""
        m, n = self.x.shape[0], x.shape[0]
        if m == n:
            return
        if self.buf.shape[1] < n:
            buf = np.empty((self.buf.shape[0], max(2 * n, 16)))
            buf[:, :m] = self.buf[:, :m]
            self.buf = buf
        for j in range(m, n):
            self.buf[:, j] = _se_column(self.px, self.py, x[j], length_scale, signal_var)
        self.x = x.copy()


_BLOCK_MNK = 262144
"""OpenBLAS runs a GEMM whose m n k is at most this on one thread (``SMP_THRESHOLD_MIN *
GEMM_MULTITHREAD_THRESHOLD``, 65536 * 4); above it the rows are shared among threads and a row's last
bits depend on where the shares start."""


def _gemm_rows(
    a: np.ndarray, b: np.ndarray, rows: np.ndarray | None = None, mnk: int = _BLOCK_MNK
) -> np.ndarray:
    """``(a @ b)[rows]`` (all rows if None) for ``a`` (N, n), ``b`` (n, n), each row as the single GEMM
    ``a @ b`` computes it on one BLAS thread. OpenBLAS computes a row of C = A B (its column of the
    transposed product) in a tile of 8, or in the 4-, 2- and 1-wide tiles of the last ``N % 8`` rows,
    by a kernel that does not look at the other rows: so blocks of a multiple of 8 rows, the last
    ``N % 8`` rows kept at the end of the last block, give every row the same bits, on one thread
    whatever the thread count (each block's m n k stays under :data:`_BLOCK_MNK`). For a few ``rows``, a
    block of those rows (padded to a multiple of 8) and the last ``N % 8``. :func:`_rows_exact` checks
    this on the BLAS at hand."""
    n_pts, n = a.shape
    tail = n_pts % 8
    blk = max(8, (mnk // max(1, n * b.shape[1]) - 8) // 8 * 8)
    if rows is None:
        if n_pts <= blk + 8:
            return a @ b
        out = np.empty((n_pts, b.shape[1]))
        cuts = [*range(0, n_pts - tail, blk), n_pts]  # the last block takes the tail
        for s0, s1 in zip(cuts[:-1], cuts[1:], strict=True):
            out[s0:s1] = a[s0:s1] @ b
        return out
    take, v = _gemm_rows_at(a, b, rows, blk)
    pos = np.empty(n_pts, dtype=np.int64)
    pos[take] = np.arange(take.shape[0])  # a repeated pad row maps to one of its copies: the same bits
    return v[pos[rows]]


def _gemm_rows_at(a: np.ndarray, b: np.ndarray, rows: np.ndarray, blk: int) -> tuple[np.ndarray, np.ndarray]:
    """``(take, (a @ b)[take])`` for the rows ``take``: ``rows`` < N - N % 8, padded to a multiple of 8 (or 8
    rows when there are none), then the last ``N % 8`` rows; see :func:`_gemm_rows` (``blk``: its block)."""
    n_pts = a.shape[0]
    tail = n_pts % 8
    head = rows[rows < n_pts - tail]
    if head.shape[0] == 0 and n_pts >= 8:  # a GEMM of the tail rows alone would be a GEMV (1 row) or
        head = rows[:0]  # tiles the full product never uses: keep one block of 8 rows in front
        pad = 8
    else:
        pad = (-head.shape[0]) % 8
    if pad:
        head = np.concatenate([head, np.full(pad, head[0] if head.shape[0] else 0)])
    take = np.concatenate([head, np.arange(n_pts - tail, n_pts)])
    if take.shape[0] <= blk + 8:
        v = a[take] @ b
    else:
        v = np.empty((take.shape[0], b.shape[1]))
        for s0 in range(0, head.shape[0], blk):
            s1 = s0 + blk if s0 + blk < head.shape[0] else take.shape[0]
            v[s0:s1] = a[take[s0:s1]] @ b
    return take, v


_ROWS_EXACT: list[bool] = []


def _rows_exact() -> bool:
    """Whether :func:`_gemm_rows` gives the bits of the single GEMM on this BLAS (checked once, on shapes
    that stay on one thread): if not, :meth:`SparGP.predict` keeps the single GEMM and
    :meth:`SparGP.argmax_score` computes every std."""
    if not _ROWS_EXACT:
        rng = np.random.default_rng(0)
        ok = True
        for n, n_pts in ((40, 160), (40, 157), (7, 203), (13, 1301), (64, 61), (3, 2001)):
            a = rng.random((n_pts, n))
            b = np.asfortranarray(rng.random((n, n))).T
            full = a @ b
            for mnk in (_BLOCK_MNK, 24 * n * n):  # one block; several
                ok = ok and np.array_equal(_gemm_rows(a, b, None, mnk), full)
                for size in (1, 3, 5, 8, 13, 37, 100, 0):
                    rows = np.sort(rng.choice(n_pts, size=min(size, n_pts), replace=False))
                    if size == 0:  # the last rows alone
                        rows = np.arange(n_pts - max(1, n_pts % 8), n_pts)
                    ok = ok and np.array_equal(_gemm_rows(a, b, rows, mnk), full[rows])
        _ROWS_EXACT.append(bool(ok))
    return _ROWS_EXACT[0]


_ARANGE = np.arange(4096)
_ARANGE.flags.writeable = False
_POTRF, _POTRS, _TRTRS = get_lapack_funcs(("potrf", "potrs", "trtrs"), (np.empty((1, 1)),))
_EYE: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    e = _EYE.get(n)
    if e is None:
        e = _EYE[n] = np.eye(n)
        e.flags.writeable = False
    return e

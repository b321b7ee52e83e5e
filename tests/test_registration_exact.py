"""The registration's batched shape fit gives bit for bit the results of the one-call-per-residual code it
replaced (issue 28: replay speed): the old functions are kept here as references and compared with
``np.array_equal`` on seeded patients."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from auscultate.planning import body_model as bm
from auscultate.planning import registration as reg
from auscultate.planning.body_model import BodyShape, TorsoProfile, make_body
from auscultate.planning.reg_common import FIT_TOL_M, apply_transform, invert_transform, prepare_cloud
from auscultate.planning.scan_sim import random_rigid, simulate_scan

# ------------------------------------------------------------------ the replaced code, kept as reference


def _ref_pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h = np.diff(x)
    delta = np.diff(y) / h
    d = np.zeros_like(y)
    w1 = 2 * h[1:] + h[:-1]
    w2 = h[1:] + 2 * h[:-1]
    same = (np.sign(delta[1:]) * np.sign(delta[:-1])) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        hm = (w1 + w2) / (w1 / delta[:-1] + w2 / delta[1:])
    d[1:-1] = np.where(same, hm, 0.0)

    def end(h0: float, h1: float, m0: float, m1: float) -> float:
        with np.errstate(divide="ignore", invalid="ignore"):
            dd = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
        if np.sign(dd) != np.sign(m0):
            return 0.0
        if np.sign(m0) != np.sign(m1) and abs(dd) > abs(3 * m0):
            return 3 * m0
        return float(dd)

    d[0] = end(h[0], h[1], delta[0], delta[1])
    d[-1] = end(h[-1], h[-2], delta[-1], delta[-2])
    return d


def _ref_profile(shape: BodyShape) -> TorsoProfile:
    f = (shape.bmi - 22.0) / 10.0
    female = shape.sex == "female"
    base = bm._FEMALE if female else bm._MALE
    hs = shape.height_m / (1.63 if female else 1.75)
    ref_len = 0.52 if female else 0.56
    length = ref_len * hs * shape.torso_scale
    wsk = hs**0.9
    wsoft = hs**0.5
    size = np.full(len(bm._U), wsoft)
    size[6:] = wsk
    a = (np.array(base["a"]) + np.array(bm._BMI_GAIN["a"]) * f) * size
    df = (np.array(base["df"]) + np.array(bm._BMI_GAIN["df"]) * f) * size
    db = (np.array(base["db"]) + np.array(bm._BMI_GAIN["db"]) * f) * size
    a[bm._GIRTH_IDX] *= shape.girth_scale
    a[bm._SHOULDER_IDX] *= shape.shoulder_scale
    df[bm._BELLY_IDX] *= shape.belly_scale
    df[bm._CHEST_IDX] *= shape.chest_scale
    db[:9] *= shape.back_scale
    a = np.maximum(a, 0.03)
    df = np.maximum(df, 0.03)
    db = np.maximum(db, 0.03)
    rib = length / 0.56
    notch_y = 0.867 * length + shape.landmark_dy
    knots = bm._U * length

    def half_width(y: float) -> float:
        t = np.clip(np.array(y), 0.0, bm.NECK_TOP * length)
        return float(bm._pchip_eval(knots, a, _ref_pchip_slopes(knots, a), t))

    if female:
        ny = notch_y - rib * (0.13 + 0.03 * max(f, 0.0) * shape.breast_scale) - shape.breast_drop
        nx = 0.70 * half_width(ny)
    else:
        ny = notch_y - rib * 0.145 - shape.breast_drop
        nx = 0.60 * half_width(ny)
    bumps = []
    if female:
        amp = max(0.0, (0.032 + 0.018 * max(f, -0.6)) * shape.breast_scale)
        sx = 0.050 + 0.008 * max(f, -0.5)
        for sgn in (1.0, -1.0):
            bumps.append((sgn * nx, ny + 0.01, amp, sx, sx * 1.05))
    else:
        amp = max(0.0, (0.008 + 0.012 * max(f, 0.0)) * shape.breast_scale)
        for sgn in (1.0, -1.0):
            bumps.append((sgn * nx * 0.9, ny + 0.02, amp, 0.055, 0.05))
    return TorsoProfile(length, np.array(base["n"]), a, df, db, tuple(bumps), notch_y, rib)


def _same_profile(p: TorsoProfile, q: TorsoProfile) -> bool:
    arrays = all(
        np.array_equal(getattr(p, k), getattr(q, k)) for k in ("exponent", "a_ctrl", "df_ctrl", "db_ctrl")
    )
    bits = np.array([p.length, p.notch_y, p.rib_scale, *np.ravel(p.bumps)]).tobytes()
    return arrays and bits == np.array([q.length, q.notch_y, q.rib_scale, *np.ravel(q.bumps)]).tobytes()


def _random_shapes(rng: np.random.Generator, n: int) -> list[BodyShape]:
    return [
        BodyShape(
            bmi=float(rng.uniform(12.0, 50.0)),
            height_m=float(rng.uniform(1.2, 2.3)),
            sex="female" if rng.random() < 0.5 else "male",
            shoulder_scale=float(rng.uniform(0.5, 1.6)),
            girth_scale=float(rng.uniform(0.5, 1.6)),
            chest_scale=float(rng.uniform(0.5, 1.6)),
            belly_scale=float(rng.uniform(0.5, 1.6)),
            back_scale=float(rng.uniform(0.5, 1.6)),
            breast_scale=float(rng.uniform(0.0, 3.0)) if rng.random() < 0.8 else 0.0,
            torso_scale=float(rng.uniform(0.5, 1.6)),
            landmark_dy=float(rng.uniform(-0.08, 0.08)),
            breast_drop=float(rng.uniform(-0.03, 0.12)),
        )
        for _ in range(n)
    ]


def _ref_sections(prof: TorsoProfile, y: np.ndarray) -> tuple[np.ndarray, ...]:
    knots = bm._U * prof.length
    b = bm._hermite_basis(knots, np.clip(y, 0.0, prof.top))
    return tuple(
        bm._hermite_apply(b, c, _ref_pchip_slopes(knots, c))
        for c in (prof.a_ctrl, prof.df_ctrl, prof.db_ctrl, prof.exponent)
    )


def _ref_radial_residual(prof: TorsoProfile, p: np.ndarray) -> np.ndarray:
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    yc = np.clip(y, 0.0, prof.top)
    a, dfr, dbk, n = _ref_sections(prof, yc)
    front = z >= 0
    d = np.where(front, dfr + prof.bump(x, yc), dbk)
    r = np.hypot(x, z)
    cs = np.abs(x) / np.maximum(r, 1e-9)
    sn = np.abs(z) / np.maximum(r, 1e-9)
    rho = np.power((cs / a) ** n + (sn / d) ** n, -1.0 / n)
    res = r - rho
    over = np.maximum(y - prof.top, 0.0)
    return np.sign(res) * np.hypot(res, over)


def _ref_irls_lm(fun, x0, lo, hi, *, f_scale: float, max_iter: int, n_robust: int) -> np.ndarray:
    x = x0.astype(np.float64).copy()

    def total(res: np.ndarray) -> float:
        return float(reg._gm(res[:n_robust], f_scale).sum() + 0.5 * np.sum(res[n_robust:] ** 2))

    r = fun(x)
    cost = total(r)
    lam = 1e-3
    eps = 1e-6 * np.maximum(1.0, np.abs(x))
    for _ in range(max_iter):
        jac = np.empty((len(r), len(x)))
        for j in range(len(x)):
            xj = x.copy()
            step = eps[j] if x[j] + eps[j] <= hi[j] else -eps[j]
            xj[j] += step
            jac[:, j] = (fun(xj) - r) / step
        w = np.ones(len(r))
        w[:n_robust] = 1.0 / (1.0 + (r[:n_robust] / f_scale) ** 2) ** 2
        a = jac.T @ (w[:, None] * jac)
        g = jac.T @ (w * r)
        improved = False
        for _try in range(8):
            dx = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-12), -g)
            xn = np.clip(x + dx, lo, hi)
            rn = fun(xn)
            cn = total(rn)
            if cn < cost:
                improved = True
                rel = (cost - cn) / max(cost, 1e-12)
                x, r, cost = xn, rn, cn
                lam = max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved or rel < 1e-5:
            break
    return x


def _ref_fit_params(cloud, body_from_scan0: np.ndarray, base: BodyShape, side: str, max_iter: int = 15):
    """The old :func:`reg._fit_shape` up to its parameters: (x, keys)."""
    ptosis = base.sex == "female" and side == "front" and base.height_m >= reg.CHILD_M
    keys = reg._FEMALE_FRONT_KEYS if ptosis else reg._SHAPE_KEYS
    p0 = apply_transform(body_from_scan0, cloud.points)
    p0 = p0[:: max(1, len(p0) // 1500)]
    c0 = np.median(p0, axis=0)
    npts = len(p0)
    x0 = np.concatenate([np.zeros(6), [base.bmi], [getattr(base, k) for k in keys]])
    lo = np.concatenate([[-0.35] * 3, [-0.15] * 3, [15.0], [reg._SHAPE_BOUNDS[k][0] for k in keys]])
    hi = np.concatenate([[0.35] * 3, [0.15] * 3, [45.0], [reg._SHAPE_BOUNDS[k][1] for k in keys]])
    sig = np.array([reg.ROT_SIGMA] * 3 + [6.0] + [reg._SHAPE_SIGMA[k] for k in keys])
    prior0 = np.concatenate([np.zeros(3), x0[6:]])
    w_prior = math.sqrt(npts / 400.0)
    scale = 0.004

    def fun(x: np.ndarray) -> np.ndarray:
        prof = _ref_profile(reg._shape_of(base, x, keys))
        rot = Rotation.from_rotvec(x[:3]).as_matrix()
        pb = (p0 - c0) @ rot.T + c0 + x[3:6]
        res = _ref_radial_residual(prof, pb) / scale
        u = pb[:, 1] / prof.length
        res = res * np.sqrt(1.0 + reg.ANCHOR_GAIN / (1.0 + np.exp(-(u - 0.78) / 0.03)))
        prior = w_prior * (np.concatenate([x[:3], x[6:]]) - prior0) / sig
        return np.concatenate([res, prior])

    x = _ref_irls_lm(
        fun, np.clip(x0, lo, hi), lo, hi, f_scale=FIT_TOL_M / scale, max_iter=max_iter, n_robust=npts
    )
    return x, keys, c0


# ------------------------------------------------------------------------------------------------- cases

_CASES = [
    (
        BodyShape(bmi=24.0, height_m=1.75, sex="male"),
        BodyShape(bmi=27.0, height_m=1.80, sex="male"),
        "front",
        1,
    ),
    (
        BodyShape(bmi=24.0, height_m=1.63, sex="female"),
        BodyShape(bmi=31.0, height_m=1.60, sex="female"),
        "front",
        2,
    ),
    (
        BodyShape(bmi=30.0, height_m=1.63, sex="female"),
        BodyShape(bmi=22.0, height_m=1.70, sex="female"),
        "back",
        3,
    ),
    (
        BodyShape(bmi=17.0, height_m=1.30, sex="male"),
        BodyShape(bmi=19.0, height_m=1.45, sex="male"),
        "back",
        4,
    ),
]


@pytest.fixture(scope="module", params=range(len(_CASES)))
def case(request):
    ref_shape, patient, side, seed = _CASES[request.param]
    rng = np.random.default_rng(seed)
    body = make_body(patient, rng, shape_noise=0.06)
    world = random_rigid(rng)
    pts, nrm, _cam = simulate_scan(body, side, rng, world_from_body=world)
    cloud = prepare_cloud(pts, nrm)
    # A start pose near the truth, as the rigid step leaves it: 3 degrees and 2 cm off.
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(rng.normal(0.0, 0.03, 3)).as_matrix()
    delta[:3, 3] = rng.normal(0.0, 0.02, 3)
    return cloud, delta @ invert_transform(world), ref_shape, side, rng


def test_pchip_slopes_batched_equal_the_old_rule() -> None:
    rng = np.random.default_rng(0)
    for trial in range(200):
        x = np.cumsum(rng.uniform(0.01, 0.2, 12))
        y = rng.normal(0.0, 1.0, (5, 12))
        if trial % 3 == 0:
            y[:, 4:7] = y[:, 4:5]  # flat runs: zero slopes and sign changes at the ends
        if trial % 5 == 0:
            y[:, :3] = np.array([1.0, 1.0, 2.0])
        got = bm._pchip_slopes(x, y)
        for k in range(len(y)):
            assert np.array_equal(got[k], _ref_pchip_slopes(x, y[k]))
            assert np.array_equal(bm._pchip_slopes(x, y[k]), _ref_pchip_slopes(x, y[k]))


def test_profiles_equal_the_old_profile() -> None:
    shapes = _random_shapes(np.random.default_rng(1), 60)
    many = bm._profiles(shapes)
    for shape, prof in zip(shapes, many, strict=True):
        ref = _ref_profile(shape)
        assert _same_profile(prof, ref)
        assert _same_profile(bm._profile(shape), ref)
        knots = bm._U * ref.length
        for got, c in zip(prof._slopes, (ref.a_ctrl, ref.df_ctrl, ref.db_ctrl, ref.exponent), strict=True):
            assert np.array_equal(got, _ref_pchip_slopes(knots, c))
        assert np.array_equal(prof._knots, knots)


def test_profile_and_residuals_equal_the_old_code(case) -> None:
    cloud, b_s, ref_shape, side, rng = case
    pts = apply_transform(b_s, cloud.points)[::5]
    profs = [
        bm._profile(
            replace(
                ref_shape,
                bmi=float(rng.uniform(16.0, 40.0)),
                girth_scale=float(rng.uniform(0.8, 1.2)),
                torso_scale=float(rng.uniform(0.85, 1.2)),
                breast_scale=float(rng.uniform(0.0, 2.0)),
                breast_drop=float(rng.uniform(-0.02, 0.08)),
            )
        )
        for _ in range(5)
    ]
    pts[::7, 1] += 0.4  # some above the neck stump (the vertical overshoot term)
    p = np.stack([pts + rng.normal(0.0, 0.01, 3) for _ in profs])
    got = reg._radial_residual_many(profs, p)
    secs = bm.sections_many(profs, p[..., 1])
    for k, prof in enumerate(profs):
        ref = _ref_radial_residual(prof, p[k])
        assert np.array_equal(got[k], ref)
        assert np.array_equal(reg._radial_residual(prof, p[k]), ref)
        for new, old in zip(secs, _ref_sections(prof, p[k, :, 1]), strict=True):
            assert np.array_equal(new[k], old)
        for new, old in zip(prof.sections(p[k, :, 1]), _ref_sections(prof, p[k, :, 1]), strict=True):
            assert np.array_equal(new, old)
        y = p[k, :, 1]
        knots = bm._U * prof.length
        assert np.array_equal(
            prof.half_width(y),
            bm._pchip_eval(
                knots, prof.a_ctrl, _ref_pchip_slopes(knots, prof.a_ctrl), np.clip(y, 0, prof.top)
            ),
        )


def test_shape_fit_equals_the_old_fit(case) -> None:
    cloud, b_s0, ref_shape, side, _rng = case
    x, keys, c0 = _ref_fit_params(cloud, b_s0, ref_shape, side)
    fit = reg._fit_shape(cloud, b_s0, ref_shape, side)
    assert fit.shape == reg._shape_of(ref_shape, x, keys)
    for k in (*keys, "bmi"):  # == on floats is bit for bit except -0.0 == 0.0; compare the bytes too
        assert (
            np.float64(getattr(fit.shape, k)).tobytes()
            == np.float64(getattr(reg._shape_of(ref_shape, x, keys), k)).tobytes()
        )
    rot = Rotation.from_rotvec(x[:3]).as_matrix()
    corr = np.eye(4)
    corr[:3, :3] = rot
    corr[:3, 3] = c0 + x[3:6] - rot @ c0
    assert np.array_equal(fit.body_from_scan, corr @ b_s0)
    prof = _ref_profile(fit.shape)
    assert _same_profile(fit.prof, prof)
    assert np.array_equal(
        fit.residuals, _ref_radial_residual(prof, apply_transform(fit.body_from_scan, cloud.points))
    )


def test_truncated_cost_equals_the_unbounded_search() -> None:
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    v = make_body(BodyShape()).vertices
    tree = cKDTree(v)
    for spread in (0.005, 0.02, 0.05, 0.2):
        q = v[rng.integers(0, len(v), 800)] + rng.normal(0.0, spread, (800, 3))
        d, _ = tree.query(q, k=1)
        assert reg._truncated_cost(tree, q) == float(np.mean(np.minimum(d, 0.03) ** 2))

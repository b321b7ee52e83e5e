"""The exam's registration: labelled reference body models fitted onto a single-view depth scan.

:func:`register` pre-processes the scan (Open3D), fits rigidly over 12 rolls about the camera axis, fits the
parametric body's shape (Levenberg-Marquardt, Geman-McClure loss), places the landmarks by the fitted
shape's anatomy and gives a verdict ("good" or "doubtful", with one-line reasons) for the Review state.
``docs/registration.md`` explains each step and why it departs from the paper.

    res = register(points, normals, "front", seed=0)   # RegistrationResult: landmarks, body_frame, verdict

Shared pieces live in :mod:`~auscultate.planning.reg_common`; the paper's baseline in
:mod:`~auscultate.planning.paper_pipeline`, clicked landmarks in :mod:`~auscultate.planning.manual_landmarks`,
file reading in :mod:`~auscultate.planning.point_cloud`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from auscultate.logs.vocabulary import Side
from auscultate.planning.body_model import (
    BodyModel,
    BodyModelError,
    BodyShape,
    TorsoProfile,
    _profile,
    _profiles,
    bump_many,
    landmark_xy,
    patient_references,
    reference_models,
    sections_many,
)
from auscultate.planning.paper_pipeline import register_paper_pipeline
from auscultate.planning.reg_common import (
    FIT_TOL_M,
    MAX_RESIDUAL_M,
    MIN_FITNESS,
    Cloud,
    RegistrationInputError,
    RegistrationResult,
    apply_transform,
    invert_transform,
    prepare_cloud,
    validate_scan,
)
from auscultate.planning.types import BACK_LANDMARKS, FRONT_LANDMARKS

#: Verdict thresholds (chosen from the benchmark's good / wrong-shape distributions; see the bench).
MIN_COVERAGE = 0.80
SIDE_MARGIN = 1.10  # front: the back model's robust cost must be at least this many times ours
MIN_TORSO_SHARE = 0.35
AMBIGUITY_MARGIN = 0.10  # another fit within 10 % of the best robust cost ...
AMBIGUITY_M = 0.035  # ... that moves a landmark by more than this makes the verdict doubtful
BREAST_NO_SNAP_M = 0.005  # under a hanging breast, points more than this above the chest wall go onto it
PTOSIS_M = 0.02  # fitted breast_drop beyond which the breasts are taken to overhang the chest wall
CHILD_M = 1.35  # references below this stature are child models
CHILD_MARGIN = 0.08  # a child model within 8 % of an adult best fit: the adult landmark rules are in doubt
MIN_ADULT_HEIGHT_M = 1.40  # a given patient height below this is a child's
MIN_TORSO_M = 0.45  # pelvis-to-neck length of a 1.45 m adult woman; shorter bodies are children


# ------------------------------------------------------------------------------------ surface residual


def _radial_residual(prof: TorsoProfile, p: np.ndarray) -> np.ndarray:
    """Signed radial distance of body-frame points to the parametric surface (module docstring, step 3).

    Points above the neck stump add their vertical overshoot in quadrature; below the pelvis the hip
    section continues (where a scan is cropped at the bottom is arbitrary and must not anchor the fit).
    """
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    yc = np.clip(y, 0.0, prof.top)
    a, dfr, dbk, n = prof.sections(yc)
    front = z >= 0
    d = np.where(front, dfr + prof.bump(x, yc), dbk)
    r = np.hypot(x, z)
    cs = np.abs(x) / np.maximum(r, 1e-9)
    sn = np.abs(z) / np.maximum(r, 1e-9)
    rho = np.power((cs / a) ** n + (sn / d) ** n, -1.0 / n)
    res = r - rho
    over = np.maximum(y - prof.top, 0.0)
    return np.sign(res) * np.hypot(res, over)


def _radial_residual_many(profs: Sequence[TorsoProfile], pts: Sequence[np.ndarray]) -> np.ndarray:
    """:func:`_radial_residual` of ``profs[k]`` at the points ``pts[k]`` (N, 3), all k in one pass: the same
    elementwise arithmetic on (K, N) arrays, so each row equals its own call bit for bit (a test checks).

    Rows given the same points object and torso length (a shape fit's Jacobian columns that move the
    shape but not the length) share the per-point geometry and the Hermite basis, broadcast over rows.
    """
    pts = list(pts)  # (ids of live objects: rows of one array given as an array are distinct views)
    groups: dict[tuple[int, float], list[int]] = {}
    for k, (pr, q) in enumerate(zip(profs, pts, strict=True)):
        groups.setdefault((id(q), pr.length), []).append(k)
    if len(groups) == 1:
        return _residual_block(profs, pts[0][None])
    out = np.empty((len(profs), len(pts[0])))
    singles: list[int] = []
    for rows in groups.values():
        if len(rows) > 1:
            out[rows] = _residual_block([profs[k] for k in rows], pts[rows[0]][None])
        else:
            singles += rows
    if singles:
        out[singles] = _residual_block([profs[k] for k in singles], np.stack([pts[k] for k in singles]))
    return out


def _residual_block(profs: Sequence[TorsoProfile], p: np.ndarray) -> np.ndarray:
    """Rows k of :func:`_radial_residual_many` for points ``p`` (K, N, 3), one row per profile, or (1, N, 3)
    shared by every profile (all of one torso length)."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = np.hypot(x, z)
    cs = np.abs(x) / np.maximum(r, 1e-9)
    sn = np.abs(z) / np.maximum(r, 1e-9)
    top = np.array([[pr.top] for pr in profs])
    yc = np.clip(y, 0.0, top[: len(p)])
    front = z >= 0
    a, dfr, dbk, n = sections_many(profs, yc, None if len(p) > 1 else [0] * len(profs), front)
    d = np.where(front, dfr + bump_many(profs, x, yc, front), dbk)
    rho = np.power((cs / a) ** n + (sn / d) ** n, -1.0 / n)
    res = r - rho
    over = np.maximum(y - top, 0.0)
    # hypot(res, 0) is |res| exactly: compute hypot only for the points above the neck stump.
    mag = np.abs(res)
    up = over != 0.0  # (NaN too)
    if up.any():
        mag[up] = np.hypot(res[up], over[up])
    return np.sign(res) * mag


#: Extra weight (1 + ANCHOR_GAIN) on scan points above 0.78 L (shoulders, neck base): they fix the
#: vertical position, which the featureless abdomen and chest leave weak (measured on MakeHuman scans).
ANCHOR_GAIN = 3.0
ROT_SIGMA = 0.03  # rad: prior on the rotation correction after ICP (front-only scans leave pitch weak)
_SHAPE_KEYS = ("shoulder_scale", "girth_scale", "chest_scale", "belly_scale", "breast_scale", "torso_scale")
#: Fitted for female front scans only: breasts hang lower with age and size (ptosis), which a fixed breast
#: height made the fit absorb by stretching the whole torso (MakeHuman old heavy female: L 0.60 m for a
#: 0.48 m torso, the lower heart and lung points 4-5 cm low). Male pectorals do not hang; backs show none.
_FEMALE_FRONT_KEYS = (*_SHAPE_KEYS, "breast_drop")
_SHAPE_SIGMA = {
    "shoulder_scale": 0.12,
    "girth_scale": 0.12,
    "chest_scale": 0.15,
    "belly_scale": 0.2,
    "breast_scale": 0.6,
    "torso_scale": 0.08,
    "breast_drop": 0.02,
}
_SHAPE_BOUNDS = {
    "shoulder_scale": (0.7, 1.4),
    "girth_scale": (0.7, 1.4),
    "chest_scale": (0.6, 1.5),
    "belly_scale": (0.6, 1.6),
    "breast_scale": (0.0, 3.0),
    "torso_scale": (0.8, 1.25),
    "breast_drop": (-0.02, 0.10),
}


def _gm(r: np.ndarray, f: float) -> np.ndarray:
    """Geman-McClure loss f^2 r^2 / (f^2 + r^2) per residual. It saturates at f^2, so far outliers (arms,
    head, clutter) cannot pull the torso outwards as a soft-L1 or even a Cauchy loss does (measured on
    MakeHuman scans with arms: both inflated the girth to reach the arms)."""
    r2 = r * r
    return f * f * r2 / (f * f + r2)


def _irls_lm(
    fun,
    x0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    f_scale: float,
    max_iter: int,
    n_robust: int,
    fun_many=None,
) -> np.ndarray:
    """Levenberg-Marquardt on a Geman-McClure robust cost by iteratively re-weighted least squares.

    Each iteration: forward-difference Jacobian J, Geman-McClure weights w_i = 1 / (1 + (r_i/f)^2)^2,
    step dx = -(J^T W J + lambda diag(J^T W J))^-1 J^T W r (the last ``len(r) - n_robust`` residuals, the
    Gaussian prior, are plain quadratic with w = 1), clipped to the box [lo, hi]; lambda falls
    on success and grows on failure (Marquardt 1963). Written here rather than ``scipy.optimize.
    least_squares`` because its per-iteration SVD of the (N, 13) Jacobian dominated the run time
    (about 70 ms per SVD on the 2-core machine, 3 s per registration); the 13x13 normal equations cost
    microseconds. ``fun_many`` (optional): the residuals of several parameter vectors (rows) at once,
    each row equal to ``fun`` of it; the Jacobian's columns are then evaluated in one call.
    """
    x = x0.astype(np.float64).copy()

    def total(res: np.ndarray) -> float:
        return float(_gm(res[:n_robust], f_scale).sum() + 0.5 * np.sum(res[n_robust:] ** 2))

    r = fun(x)
    cost = total(r)
    lam = 1e-3
    eps = 1e-6 * np.maximum(1.0, np.abs(x))
    for _ in range(max_iter):
        jac = np.empty((len(r), len(x)))
        xs, steps = [], []
        for j in range(len(x)):
            xj = x.copy()
            step = eps[j] if x[j] + eps[j] <= hi[j] else -eps[j]
            xj[j] += step
            xs.append(xj)
            steps.append(step)
        if fun_many is not None:
            cols = fun_many(np.stack(xs))
        else:
            cols = [fun(xj) for xj in xs]
        for j, (col, step) in enumerate(zip(cols, steps, strict=True)):
            jac[:, j] = (col - r) / step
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


@dataclass(frozen=True)
class _Fit:
    cost: float  # robust mean cost per point
    body_from_scan: np.ndarray
    shape: BodyShape
    prof: TorsoProfile
    residuals: np.ndarray  # per down-sampled scan point (m)
    at_bound: tuple[str, ...]
    reverse: float = 0.0  # robust cost of the model's visible torso to the scan (:func:`_reverse_cost`)

    @property
    def score(self) -> float:
        """What fits are ranked by: scan-to-model plus ``REVERSE_WEIGHT`` times model-to-scan cost."""
        return self.cost + REVERSE_WEIGHT * self.reverse


def _shape_of(base: BodyShape, x: np.ndarray, keys: tuple[str, ...] = _SHAPE_KEYS) -> BodyShape:
    kw = {k: float(v) for k, v in zip(keys, x[7:], strict=True)}
    return replace(base, bmi=float(x[6]), **kw)  # type: ignore[arg-type]


def _robust_cost(res: np.ndarray, scale: float = FIT_TOL_M) -> float:
    """Mean Geman-McClure cost (r/s)^2 / (1 + (r/s)^2) in [0, 1), the loss the shape fit minimises."""
    q = (res / scale) ** 2
    return float(np.mean(q / (1.0 + q)))


def _fit_shape(
    cloud: Cloud, body_from_scan0: np.ndarray, base: BodyShape, side: str, max_iter: int = 15
) -> _Fit:
    """Least-squares fit of shape parameters and a rigid correction (module docstring, step 3)."""
    # Not on child models (below CHILD_M): a child's chest has no hanging breast to fit.
    ptosis = base.sex == "female" and side == "front" and base.height_m >= CHILD_M
    keys = _FEMALE_FRONT_KEYS if ptosis else _SHAPE_KEYS
    p0 = apply_transform(body_from_scan0, cloud.points)
    p0 = p0[:: max(1, len(p0) // 1500)]
    c0 = np.median(p0, axis=0)
    npts = len(p0)
    x0 = np.concatenate([np.zeros(6), [base.bmi], [getattr(base, k) for k in keys]])
    lo = np.concatenate([[-0.35] * 3, [-0.15] * 3, [15.0], [_SHAPE_BOUNDS[k][0] for k in keys]])
    hi = np.concatenate([[0.35] * 3, [0.15] * 3, [45.0], [_SHAPE_BOUNDS[k][1] for k in keys]])
    sig = np.array([ROT_SIGMA] * 3 + [6.0] + [_SHAPE_SIGMA[k] for k in keys])
    prior0 = np.concatenate([np.zeros(3), x0[6:]])
    w_prior = math.sqrt(npts / 400.0)
    scale = 0.004

    q0 = p0 - c0
    # The Jacobian's pose columns share the shape (so the profile) and its shape columns the pose (so
    # the moved points): both are computed once per distinct parameter values (keyed by their bytes).
    profs: dict[bytes, TorsoProfile] = {}
    poses: dict[bytes, np.ndarray] = {}

    def pose_apply(x: np.ndarray) -> np.ndarray:
        key = x[:6].tobytes()
        if key not in poses:
            if len(poses) > 64:
                poses.clear()
            rot = Rotation.from_rotvec(x[:3]).as_matrix()
            poses[key] = q0 @ rot.T + c0 + x[3:6]
        return poses[key]

    weights: dict[tuple[bytes, float], np.ndarray] = {}

    def anchor(x: np.ndarray, length: float) -> np.ndarray:
        key = (x[:6].tobytes(), length)
        if key not in weights:
            if len(weights) > 64:
                weights.clear()
            u = pose_apply(x)[:, 1] / length
            weights[key] = np.sqrt(1.0 + ANCHOR_GAIN / (1.0 + np.exp(-(u - 0.78) / 0.03)))
        return weights[key]

    def fun_many(xs: np.ndarray) -> np.ndarray:
        """The residuals of each row of ``xs`` (scan points, then the prior) as the rows of one array."""
        if len(profs) > 64:
            profs.clear()
        new = {x[6:].tobytes(): x for x in xs if x[6:].tobytes() not in profs}
        if new:
            profs.update(zip(new, _profiles([_shape_of(base, x, keys) for x in new.values()]), strict=True))
        pr = [profs[x[6:].tobytes()] for x in xs]
        pts = [pose_apply(x) for x in xs]
        res = _radial_residual_many(pr, pts) / scale
        if ANCHOR_GAIN > 0:
            res = res * np.stack([anchor(x, p.length) for x, p in zip(xs, pr, strict=True)])
        prior = [w_prior * (np.concatenate([x[:3], x[6:]]) - prior0) / sig for x in xs]
        return np.concatenate([res, np.stack(prior)], axis=1)

    def fun(x: np.ndarray) -> np.ndarray:
        return fun_many(x[None])[0]

    x = _irls_lm(
        fun,
        np.clip(x0, lo, hi),
        lo,
        hi,
        f_scale=FIT_TOL_M / scale,
        max_iter=max_iter,
        n_robust=npts,
        fun_many=fun_many,
    )
    shape = _shape_of(base, x, keys)
    prof = _profile(shape)
    corr = np.eye(4)
    rot = Rotation.from_rotvec(x[:3]).as_matrix()
    corr[:3, :3] = rot
    corr[:3, 3] = c0 + x[3:6] - rot @ c0
    b_s = corr @ body_from_scan0
    res = _radial_residual(prof, apply_transform(b_s, cloud.points))
    names = ("bmi", *keys)
    span = hi[6:] - lo[6:]
    at_bound = tuple(
        n
        for n, v, lo_, hi_, s in zip(names, x[6:], lo[6:], hi[6:], span, strict=True)
        # no breast tissue (breast_scale = 0) is a normal body, not a fit pinned at a limit
        if (v - lo_ < 0.01 * s and n not in ("breast_scale", "breast_drop")) or hi_ - v < 0.01 * s
    )
    return _Fit(_robust_cost(res), b_s, shape, prof, res, at_bound, _reverse_cost(cloud, prof, b_s, side))


#: Weight of the model-to-scan half in a fit's score (measured on the MakeHuman bodies, see _reverse_cost).
REVERSE_WEIGHT = 0.5


@lru_cache(maxsize=1)
def _reverse_grid() -> tuple[np.ndarray, np.ndarray]:
    """A fixed 24 x 25 grid of (u, v): height share 0.15..1.0 of L and width share -0.6..0.6 of a(y)."""
    u, v = np.meshgrid(np.linspace(0.15, 1.0, 24), np.linspace(-0.6, 0.6, 25), indexing="ij")
    return u.ravel(), v.ravel()


def _reverse_cost(cloud: Cloud, prof: TorsoProfile, body_from_scan: np.ndarray, side: str) -> float:
    """Robust cost (as :func:`_robust_cost`) of the fitted model's visible central torso, from 0.15 L up
    to the neck base L and |x| < 0.6 a(y), to the nearest scan point.

    The fit itself only pulls scan points onto the model, so a model longer than the body costs nothing
    where it runs past the scan. A front camera sees the neck, so the model's torso up to its neck base
    must find scan points. Measured on the MakeHuman child's front: a 1.63 m female model beat every
    child model on the one-sided cost (0.415 vs 0.428), with its shoulders 5 cm above the child's and the
    heart points 6 cm off; its reverse cost is 0.26 against 0.19 for the child models, whose landmarks
    are 24-26 mm off. On the five adult bodies the right model's reverse cost is 0.20-0.25.
    """
    u, v = _reverse_grid()
    y = u * prof.length
    x = v * prof.half_width(y)
    z = prof.surface_z(x, y, "front" if side == "front" else "back")
    d, _ = cloud.tree.query(
        apply_transform(invert_transform(body_from_scan), np.stack([x, y, z], axis=1)), k=1
    )
    return _robust_cost(d)


# ------------------------------------------------------------------------------------------ rigid step


@lru_cache(maxsize=64)
def _model_cloud(body: BodyModel):  # -> o3d.geometry.PointCloud
    """The reference's vertices (every 2nd, about 1.5 cm apart) with normals as an Open3D cloud, cached
    per model object; ICP only needs the target this dense for a 1 cm-voxel scan."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(body.vertices[::2]))
    pc.normals = o3d.utility.Vector3dVector(np.array(body.vertex_normals[::2], dtype=np.float64))
    return pc


@lru_cache(maxsize=64)
def _vertex_tree(body: BodyModel) -> cKDTree:
    """A k-d tree of the reference's vertices, built once per model object (the pose cost's target)."""
    return cKDTree(body.vertices)


def _frame_hypotheses(cloud: Cloud, side: str, n_roll: int = 12) -> list[np.ndarray]:
    """scan_from_body guesses: z_body = +-view, 12 rolls about it, origin so that the centroids agree."""
    z = cloud.view if side == "front" else -cloud.view
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(z, helper)
    u /= np.linalg.norm(u)
    w = np.cross(z, u)
    out = []
    for k in range(n_roll):
        ang = 2.0 * np.pi * k / n_roll
        yb = math.cos(ang) * u + math.sin(ang) * w
        xb = np.cross(yb, z)
        t = np.eye(4)
        t[:3, 0], t[:3, 1], t[:3, 2] = xb, yb, z
        out.append(t)
    return out


def _subcloud(cloud: Cloud, n: int) -> Cloud:
    """Every k-th point (deterministic) so that about ``n`` remain."""
    k = max(1, len(cloud.points) // n)
    return Cloud(cloud.points[::k], cloud.normals[::k], cloud.view, cloud.tree)


def _icp(cloud: Cloud, target, init_model_from_scan: np.ndarray, dists: Sequence[float]) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points))
    src.normals = o3d.utility.Vector3dVector(cloud.normals)
    t = init_model_from_scan
    for d in dists:
        r = reg.registration_icp(
            src,
            target,
            d,
            t,
            reg.TransformationEstimationPointToPlane(),
            reg.ICPConvergenceCriteria(max_iteration=25),
        )
        t = np.asarray(r.transformation)
    return t


@lru_cache(maxsize=64)
def _central_vertices(body: BodyModel, side: str) -> np.ndarray:
    """About 300 vertices of a parametric reference's visible central torso (0.25-0.85 L, |x| < 0.6 a)."""
    v = body.vertices[body.side_vertices("front" if side == "front" else "back")]
    prof = body.profile
    assert prof is not None
    keep = (v[:, 1] > 0.25 * prof.length) & (v[:, 1] < 0.85 * prof.length)
    keep &= np.abs(v[:, 0]) < 0.6 * prof.half_width(v[:, 1])
    c = v[keep]
    return c[:: max(1, len(c) // 300)]


def _truncated_cost(body_tree: cKDTree, pts: np.ndarray, trunc: float = 0.03) -> float:
    # Neighbours beyond ``trunc`` come back as inf (the search stops there): min(d, trunc) is the same.
    d, _ = body_tree.query(pts, k=1, distance_upper_bound=trunc)
    return float(np.mean(np.minimum(d, trunc) ** 2))


def _pose_cost(
    cloud: Cloud, body_tree: cKDTree, central: np.ndarray, sub: np.ndarray, b_s: np.ndarray
) -> float:
    """Symmetric truncated cost of a pose: scan points to the model plus the model's central visible torso
    to the scan. One direction alone is not enough: a child's scan lies on part of an adult model's surface
    at a low scan-to-model cost, and only the adult's torso finding no scan points near it tells them
    apart (measured on the MakeHuman child: the one-sided cost chose an adult model, 0.26 m error)."""
    return _truncated_cost(body_tree, apply_transform(b_s, sub)) + _truncated_cost(
        cloud.tree, apply_transform(invert_transform(b_s), central)
    )


def _rigid_candidates(
    cloud: Cloud, body: BodyModel, side: str, keep: int = 2
) -> list[tuple[float, np.ndarray]]:
    """(truncated cost, body_from_scan) of the best ``keep`` roll hypotheses after coarse ICP."""
    target = _model_cloud(body)
    tree = _vertex_tree(body)
    vis = body.vertices[body.side_vertices("front" if side == "front" else "back")]
    cm = vis.mean(axis=0)
    cs = cloud.points.mean(axis=0)
    sub = cloud.points[:: max(1, len(cloud.points) // 800)]
    small = _subcloud(cloud, 1000)
    central = _central_vertices(body, side)
    out = []
    for s_b in _frame_hypotheses(cloud, side):
        s_b = s_b.copy()
        s_b[:3, 3] = cs - s_b[:3, :3] @ cm
        b_s = invert_transform(s_b)
        b_s = _icp(small, target, b_s, (0.08,))
        out.append((_pose_cost(cloud, tree, central, sub, b_s), b_s))
    out.sort(key=lambda t: t[0])
    refined = []
    for _c, b_s in out[:keep]:
        b_s = _icp(small, target, b_s, (0.04,))
        refined.append((_pose_cost(cloud, tree, central, sub, b_s), b_s))
    refined.sort(key=lambda t: t[0])
    return refined


# ------------------------------------------------------------------------------------------- landmarks


def _landmarks_body(prof: TorsoProfile, shape: BodyShape, side: str) -> dict[str, np.ndarray]:
    names = FRONT_LANDMARKS if side == "front" else BACK_LANDMARKS
    lxy = landmark_xy(prof, shape)
    return {k: prof.surface_point(lxy[k][0], lxy[k][1], lxy[k][2]) for k in names}


def _snap_to_scan(cloud: Cloud, p: np.ndarray, n: np.ndarray, radius: float = 0.015) -> np.ndarray:
    """Move ``p`` along ``n`` by the median normal offset of scan points within ``radius`` (tangentially)."""
    idx = cloud.tree.query_ball_point(p, 2.5 * radius)
    if len(idx) < 3:
        return p
    q = cloud.points[idx] - p
    along = q @ n
    tang = np.linalg.norm(q - along[:, None] * n, axis=1)
    m = tang < radius
    if m.sum() < 3:
        return p
    return p + float(np.median(along[m])) * n


def _coverage(cloud_body: np.ndarray, prof: TorsoProfile, side: str, rng: np.random.Generator) -> float:
    """Share of the fitted model's visible central torso (|x| < 0.6 a, 0.15 L < y < 0.85 L) near a scan point."""
    m = 400
    y = rng.uniform(0.15 * prof.length, 0.85 * prof.length, m)
    x = rng.uniform(-0.6, 0.6, m) * prof.half_width(y)
    z = prof.surface_z(x, y, "front" if side == "front" else "back")
    tree = cKDTree(cloud_body)
    d, _ = tree.query(np.stack([x, y, z], axis=1), k=1)
    return float(np.mean(d < 0.02))


# ------------------------------------------------------------------------------------------ public API


def register(
    points: np.ndarray,
    normals: np.ndarray | None,
    side: Side,
    references: Sequence[BodyModel] | None = None,
    seed: int = 0,
    *,
    n_shortlist: int = 3,
    patient_sex: Literal["male", "female"] | None = None,
    patient_height_m: float | None = None,
) -> RegistrationResult:
    """Register the best of ``references`` (default: :func:`reference_models`) onto a one-side scan.

    ``points`` (N, 3) metres in any rigid frame; ``normals`` optional (pointing to the camera). Returns
    the side's landmarks in the scan frame and the verdict figures (module docstring). Deterministic for
    a given ``seed``. ``patient_sex`` / ``patient_height_m``, when known and no ``references`` are given,
    select :func:`auscultate.planning.body_model.patient_references` instead of the built-in set. Raises
    :class:`RegistrationInputError` for unusable input. Open3D's console warnings are silenced for the
    call (they go to stdout and would corrupt ``--json`` output).
    """
    import open3d as o3d

    if references is None and (patient_sex is not None or patient_height_m is not None):
        if patient_sex not in (None, "male", "female"):
            raise RegistrationInputError(
                f"patient sex {patient_sex!r} must be 'male' or 'female' (or unknown)"
            )
        try:
            references = patient_references(patient_sex, patient_height_m)
        except BodyModelError as exc:
            raise RegistrationInputError(str(exc)) from None
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        res = _register(validate_scan(points, normals, side), side, references, seed, n_shortlist)
    if patient_height_m is not None and patient_height_m < MIN_ADULT_HEIGHT_M:
        # The landmark rules are adult anatomy, checked on one child body only (the MakeHuman 11-year-old
        # with her height given: worst landmark 22-25 mm off); a child's points are the operator's to confirm.
        msg = (
            f"the patient is {patient_height_m:.2f} m tall, below the adult range the landmark rules hold for "
            f"(>= {MIN_ADULT_HEIGHT_M} m); confirm the landmarks"
        )
        res = replace(res, verdict="doubtful", reasons=(*res.reasons, msg))
    return res


def _register(
    scan: tuple[np.ndarray, np.ndarray | None],
    side: Side,
    references: Sequence[BodyModel] | None,
    seed: int,
    n_shortlist: int,
) -> RegistrationResult:
    """:func:`register` of a checked scan (points, unit normals or None), Open3D's warnings already off."""
    import open3d as o3d

    pts, nrm = scan
    o3d.utility.random.seed(int(seed))
    rng = np.random.default_rng(seed)
    refs = list(references) if references is not None else reference_models()
    if not refs:
        raise RegistrationInputError("no reference models given")
    cloud = prepare_cloud(pts, nrm)
    param_refs = [r for r in refs if r.profile is not None]
    if not param_refs:
        return register_paper_pipeline(pts, nrm, side, refs[0], seed=seed, cloud=cloud)
    # Rigid step on a middle-sized and the smallest reference (roll hypotheses), then rank every reference
    # by its ICP cost from the best poses.
    mid = param_refs[len(param_refs) // 2] if len(param_refs) > 2 else param_refs[0]
    for r in param_refs:
        if r.shape.sex == "male" and abs(r.shape.bmi - 24.0) < 1.0:
            mid = r
    smallest = min(param_refs, key=lambda r: float(r.mesh.volume))
    poses = _rigid_candidates(cloud, mid, side)
    if nrm is None:
        # The camera direction was guessed from the cloud's curvature: also try the opposite sign.
        flipped = Cloud(cloud.points, -cloud.normals, -cloud.view, cloud.tree)
        poses_f = _rigid_candidates(flipped, mid, side)
        if poses_f[0][0] < poses[0][0]:
            cloud, poses = flipped, poses_f
    if smallest is not mid:
        poses = sorted(poses + _rigid_candidates(cloud, smallest, side), key=lambda t: t[0])[:2]
    ranked: list[tuple[float, BodyModel, np.ndarray]] = []
    sub = cloud.points[:: max(1, len(cloud.points) // 800)]
    small = _subcloud(cloud, 1500)
    for r in param_refs:
        target = _model_cloud(r)
        tree = _vertex_tree(r)
        central = _central_vertices(r, side)
        for _c, b_s in poses:
            t = _icp(small, target, b_s, (0.025,))
            ranked.append((_pose_cost(cloud, tree, central, sub, t), r, t))
    ranked.sort(key=lambda t: t[0])
    seen: set[str] = set()
    fits: list[tuple[_Fit, BodyModel]] = []
    for _c, r, t in ranked:
        if r.name in seen:
            continue
        seen.add(r.name)
        fits.append((_fit_shape(cloud, t, r.shape, side), r))
        if len(fits) >= n_shortlist:
            break
    fits.sort(key=lambda f: f[0].score)
    # For the ambiguity test, the best fit's sex must have been tried at every stature of the reference
    # set (child, small, adult): the ranking above can leave the right stature out of the shortlist.
    statures = {r.shape.height_m for r in param_refs if r.shape.sex == fits[0][1].shape.sex}
    tried = {r.shape.height_m for _f, r in fits if r.shape.sex == fits[0][1].shape.sex}
    for _c, r, t in ranked:
        if r.shape.sex == fits[0][1].shape.sex and r.shape.height_m in statures - tried:
            tried.add(r.shape.height_m)
            fits.append((_fit_shape(cloud, t, r.shape, side), r))
    fits.sort(key=lambda f: f[0].score)
    best, ref = fits[0]
    ambiguity = _ambiguity(fits, side)
    child = [f.score for f, r in fits if r.shape.height_m < CHILD_M]
    # Front scans only: from the back, child models reach adult costs on adult backs too (measured: the
    # MakeHuman young woman's back, ratio 1.02), and back points barely depend on the body's scale.
    adult_front = side == "front" and ref.shape.height_m >= CHILD_M
    child_ratio = min(child) / max(best.score, 1e-12) if child and adult_front else math.inf
    # Side test: the other side's model, fitted from the mirrored pose (180 degrees about the body's y
    # axis, which puts the model's other side onto the scanned surface).
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    alt = _fit_shape(cloud, flip @ best.body_from_scan, ref.shape, side)
    side_ratio = alt.cost / max(best.cost, 1e-12)
    return _finish(
        cloud,
        best,
        ref.name,
        side,
        rng,
        side_ratio=side_ratio,
        ambiguity_m=ambiguity,
        child_ratio=child_ratio,
    )


def _finish(
    cloud: Cloud,
    fit: _Fit,
    ref_name: str,
    side: str,
    rng: np.random.Generator,
    *,
    side_ratio: float,
    ambiguity_m: float = 0.0,
    child_ratio: float = math.inf,
) -> RegistrationResult:
    s_b = invert_transform(fit.body_from_scan)
    res = np.abs(fit.residuals)
    # Points the torso model claims to explain: inside its silhouette band (arms, hands and clutter
    # beside the torso are not the model's business; their share is reported as ``torso_share``).
    pb = apply_transform(fit.body_from_scan, cloud.points)
    band = (np.abs(pb[:, 0]) <= fit.prof.half_width(pb[:, 1]) + 0.02) & (pb[:, 1] <= fit.prof.top + 0.02)
    torso_share = float(np.mean(band))
    res_t = res[band] if band.any() else res
    fitness = float(np.mean(res_t < FIT_TOL_M))
    inl = res_t[res_t < 0.03]
    residual = float(np.sqrt(np.mean(inl**2))) if len(inl) else float("inf")
    cov = _coverage(apply_transform(fit.body_from_scan, cloud.points), fit.prof, side, rng)
    lm_body = _landmarks_body(fit.prof, fit.shape, side)
    lms: dict[str, np.ndarray] = {}
    for k, p in lm_body.items():
        if side == "front" and not k.startswith("nipple") and fit.shape.breast_drop > PTOSIS_M:
            # Under a hanging breast (bump > 5 mm there) the clinical point is on the chest wall, which a
            # front camera does not see: place it on the model's bump-free surface instead of snapping it
            # onto the breast (MakeHuman old heavy female: mitral and lower lung points 4-6 cm in front of
            # the skin). Without ptosis the breast's surface is the skin the stethoscope touches.
            wall = fit.prof.surface_point(float(p[0]), float(p[1]), "front", bumps=False)
            if p[2] - wall[2] > BREAST_NO_SNAP_M:
                lms[k] = apply_transform(s_b, wall[None])[0]
                continue
        n_body = _surface_normal(fit.prof, p, side)
        ps = apply_transform(s_b, p[None])[0]
        ns = s_b[:3, :3] @ n_body
        lms[k] = _snap_to_scan(cloud, ps, ns)
    reasons: list[str] = []
    if fitness < MIN_FITNESS:
        reasons.append(
            f"fitness {fitness:.2f} < {MIN_FITNESS}: the body model does not match much of the scan"
        )
    if residual > MAX_RESIDUAL_M:
        reasons.append(f"residual {residual * 1000:.1f} mm > {MAX_RESIDUAL_M * 1000:.0f} mm")
    if cov < MIN_COVERAGE:
        reasons.append(f"the scan covers only {cov:.0%} of the model's {side} torso")
    if side == "front" and side_ratio < SIDE_MARGIN:
        reasons.append(
            f"the back of a body fits about as well (cost ratio {side_ratio:.2f}); is this the back?"
        )
    if side == "back" and side_ratio < 1.0 / SIDE_MARGIN:
        reasons.append(f"the front of a body fits better (cost ratio {side_ratio:.2f}); is this the front?")
    if torso_share < MIN_TORSO_SHARE:
        reasons.append(f"only {torso_share:.0%} of the scan lies on the fitted torso")
    if fit.prof.length < MIN_TORSO_M:
        reasons.append(
            f"torso length {fit.prof.length:.2f} m is below the adult range the landmark rules hold for "
            f"(>= {MIN_TORSO_M} m); place the landmarks by hand"
        )
    if fit.at_bound:
        reasons.append("shape parameters at their limits: " + ", ".join(fit.at_bound))
    if child_ratio < 1.0 + CHILD_MARGIN:
        reasons.append(
            f"a child-size body fits about as well (cost ratio {child_ratio:.2f}); the adult landmark rules may "
            "not hold, confirm the landmarks"
        )
    if ambiguity_m > AMBIGUITY_M:
        reasons.append(
            f"another body type fits almost as well but puts the landmarks {ambiguity_m * 100:.0f} cm away; "
            "check them"
        )
    verdict: Literal["good", "doubtful"] = "doubtful" if reasons else "good"
    metrics = {
        "coverage": cov,
        "torso_share": torso_share,
        "side_ratio": side_ratio,
        "cost": fit.cost,
        "reverse_cost": fit.reverse,
        "n_points": float(len(cloud.points)),
        "fitted_bmi": fit.shape.bmi,
        "ambiguity_m": ambiguity_m,
        "child_ratio": child_ratio if math.isfinite(child_ratio) else -1.0,
    }
    return RegistrationResult(
        lms, s_b, fitness, residual, verdict, tuple(reasons), ref_name, fit.shape, metrics
    )


def _ambiguity(fits: Sequence[tuple[_Fit, BodyModel]], side: str) -> float:
    """Largest landmark displacement (m, scan frame) between the best fit and any other shortlisted fit of
    the same sex whose score (:attr:`_Fit.score`) is within ``AMBIGUITY_MARGIN`` of it: two body types that
    explain the scan about equally well but place the landmarks far apart leave the answer to the operator."""
    best = fits[0][0]

    def scan_landmarks(f: _Fit) -> np.ndarray:
        lm = _landmarks_body(f.prof, f.shape, side)
        return apply_transform(invert_transform(f.body_from_scan), np.array([lm[k] for k in sorted(lm)]))

    ref = scan_landmarks(best)
    worst = 0.0
    for f, _r in fits[1:]:
        # Same sex only: the sexes' landmark rules differ (female back points lie nearer the spine), and a
        # back scan cannot tell the sexes apart; that is the operator's knowledge, not an ambiguity.
        if f.shape.sex == best.shape.sex and f.score <= best.score * (1.0 + AMBIGUITY_MARGIN):
            worst = max(worst, float(np.max(np.linalg.norm(scan_landmarks(f) - ref, axis=1))))
    return worst


def _surface_normal(prof: TorsoProfile, p: np.ndarray, side: str, h: float = 0.004) -> np.ndarray:
    """Outward normal of the height field z(x, y) at p: (-dz/dx, -dz/dy, 1) (front) by central differences."""
    sd: Side = "front" if side == "front" else "back"
    x, y = float(p[0]), float(p[1])
    zx = (
        prof.surface_z(np.array([x + h]), np.array([y]), sd)
        - prof.surface_z(np.array([x - h]), np.array([y]), sd)
    )[0]
    zy = (
        prof.surface_z(np.array([x]), np.array([y + h]), sd)
        - prof.surface_z(np.array([x]), np.array([y - h]), sd)
    )[0]
    n = np.array([-zx / (2 * h), -zy / (2 * h), 1.0])
    if sd == "back":
        n = -n
    return n / np.linalg.norm(n)

"""Parametric, labelled upper-body surface models (reference models and simulated patients).

Body frame (see :mod:`auscultate.planning.types`): metres, +x the subject's left, +y up, +z out of the chest.
The origin is on the body's mid-line at the pelvis (bottom of the torso), with z = 0 the coronal plane
that separates the front and back halves of the torso.

Surface model
-------------
The torso is a stack of super-elliptic cross-sections. At height ``y`` (0 at the pelvis, ``L`` at the
base of the neck) the front and back surfaces are the height fields

    z_front(x, y) =  (d_f(y) + B(x, y)) * g(x / a(y)),    z_back(x, y) = -d_b(y) * g(x / a(y)),
    g(t) = (1 - |t|^n)^(1/n),

where ``a(y)`` is the half width, ``d_f``/``d_b`` the front/back half depths, ``n`` the super-ellipse
exponent (2 = ellipse, larger = boxier) and ``B`` the sum of Gaussian soft-tissue bumps (pectorals,
female breasts). The profiles ``a``, ``d_f``, ``d_b`` are monotone cubic (PCHIP) interpolants through
control values at fixed fractions of the torso length; the control values follow BMI, height and sex
(anthropometric trends: girth grows with BMI, the abdomen grows fastest; shoulders are skeletal and
scale with height; female torsos have narrower shoulders, wider hips and breasts). Because the surface is
an explicit height field per side, the registration can fit its parameters to a scan by least squares
(:mod:`auscultate.planning.registration`).

Landmarks are placed by the clinical rules (Bickley, *Bates' Guide to Physical Examination*): aortic =
2nd intercostal space (ICS) right sternal border, pulmonic = 2nd ICS left sternal border, tricuspid =
4th/5th ICS left lower sternal border, mitral = 5th ICS left mid-clavicular line (apex), anterior lung
fields at the 2nd ICS mid-clavicular line and the 6th ICS anterior axillary line, posterior lung fields
between the scapulae (T3-T4) and over the lower lobes (T8-T9), nipples at the 4th ICS (male) or lower and
more lateral with breast size (female). Each is an (x, y) offset from the sternal notch (height
0.867 L, MakeHuman's clavicle joints) in units of the rib scale r = L / 0.56 (vertical, sternal borders)
or of the chest half width (lateral lines); the numbers (:data:`_LANDMARK_RULES`) are those rules as
labelled once on the MakeHuman HM08 average male and measured on the average female. The surface shape
(:data:`_MALE`, :data:`_FEMALE`) was fitted to depth scans of the same two meshes
(``planning/reference/calibrate_makehuman.py``); BMI and height trends are anthropometric, not fitted.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from pathlib import Path
from typing import Literal

import numpy as np

from auscultate.logs.vocabulary import Side
from auscultate.planning.types import BACK_LANDMARKS, FRONT_LANDMARKS

ALL_LANDMARKS: tuple[str, ...] = FRONT_LANDMARKS + BACK_LANDMARKS

#: Control heights, as fractions of the torso length L (0 pelvis, 1 base of the neck, then a neck stump
#: up to NECK_TOP * L, because a camera framing the chest sees the neck).
NECK_TOP = 1.16
_U = np.array([0.0, 0.18, 0.34, 0.52, 0.66, 0.76, 0.83, 0.90, 0.95, 1.0, 1.08, NECK_TOP])


class BodyModelError(ValueError):
    """A body model or its landmark file is unusable (bad shape value, missing landmark, not a mesh)."""


@dataclass(frozen=True)
class BodyShape:
    """Shape parameters of the parametric upper body.

    ``bmi`` (kg/m^2), ``height_m`` (standing height) and ``sex`` set the anthropometric trends; the
    remaining factors (all 1.0 = population average for those three) scale one feature each and are what
    registration fits: ``shoulder_scale`` the shoulder half width, ``girth_scale`` all half widths below
    the armpit, ``chest_scale`` the front depth of the chest, ``belly_scale`` the front depth of the
    abdomen, ``back_scale`` the back depth, ``breast_scale`` the breast / pectoral bump amplitude,
    ``torso_scale`` the torso length, ``landmark_dy`` a vertical offset (m) of the rib cage (landmarks)
    relative to the shoulders, ``breast_drop`` how far (m) the breasts and nipples hang below where BMI and
    breast size put them (ptosis, common with age). The surface is a height field, so it cannot show the
    fold under a hanging breast; registration places the points under one on the chest wall.
    """

    bmi: float = 24.0
    height_m: float = 1.75
    sex: Literal["male", "female"] = "male"
    shoulder_scale: float = 1.0
    girth_scale: float = 1.0
    chest_scale: float = 1.0
    belly_scale: float = 1.0
    back_scale: float = 1.0
    breast_scale: float = 1.0
    torso_scale: float = 1.0
    landmark_dy: float = 0.0
    breast_drop: float = 0.0

    def validate(self) -> None:
        """Raise :class:`BodyModelError` if a value is outside the range the model covers."""
        if not (12.0 <= self.bmi <= 50.0):
            raise BodyModelError(f"bmi={self.bmi} is outside 12..50 kg/m^2; give a plausible adult BMI")
        if not (1.2 <= self.height_m <= 2.3):
            raise BodyModelError(f"height_m={self.height_m} is outside 1.2..2.3 m; give the height in metres")
        if self.sex not in ("male", "female"):
            raise BodyModelError(f"sex={self.sex!r} must be 'male' or 'female'")
        for name in (
            "shoulder_scale",
            "girth_scale",
            "chest_scale",
            "belly_scale",
            "back_scale",
            "torso_scale",
        ):
            v = float(getattr(self, name))
            if not (0.5 <= v <= 1.6):
                raise BodyModelError(f"{name}={v} is outside 0.5..1.6; these are relative scale factors")
        if not (0.0 <= self.breast_scale <= 3.0):
            raise BodyModelError(f"breast_scale={self.breast_scale} is outside 0..3")
        if abs(self.landmark_dy) > 0.08:
            raise BodyModelError(f"landmark_dy={self.landmark_dy} m is beyond +-0.08 m")
        if not (-0.03 <= self.breast_drop <= 0.12):
            raise BodyModelError(f"breast_drop={self.breast_drop} m is outside -0.03..0.12 m")


def _pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Knot derivatives of the monotone piecewise-cubic Hermite interpolant (Fritsch and Carlson 1980,
    the weighted-harmonic-mean rule of scipy's ``PchipInterpolator``, one-sided three-point ends).

    ``y`` may hold several interpolants as rows, (..., K) with knots ``x`` (K,) or (..., K); every row
    is the same elementwise arithmetic as a call of its own, so it equals that call bit for bit.
    """
    h = np.diff(x, axis=-1)
    delta = np.diff(y, axis=-1) / h
    d = np.zeros(np.broadcast_shapes(np.shape(x), np.shape(y)))
    h0, h1 = h[..., :-1], h[..., 1:]
    m0, m1 = delta[..., :-1], delta[..., 1:]
    w1 = 2 * h1 + h0
    w2 = h1 + 2 * h0
    same = (np.sign(m1) * np.sign(m0)) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        hm = (w1 + w2) / (w1 / m0 + w2 / m1)
    d[..., 1:-1] = np.where(same, hm, 0.0)
    d[..., 0] = _pchip_end(h[..., 0], h[..., 1], delta[..., 0], delta[..., 1])
    d[..., -1] = _pchip_end(h[..., -1], h[..., -2], delta[..., -1], delta[..., -2])
    return d


def _pchip_end(h0: np.ndarray, h1: np.ndarray, m0: np.ndarray, m1: np.ndarray) -> np.ndarray:
    """The one-sided three-point end slope, limited to keep the interpolant monotone (elementwise)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        dd = ((2 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    s0 = np.sign(m0)
    clip3 = (s0 != np.sign(m1)) & (np.abs(dd) > np.abs(3 * m0))
    return np.where(np.sign(dd) != s0, 0.0, np.where(clip3, 3 * m0, dd))


def _hermite_basis(x: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Interval index and cubic Hermite basis (h00, h10 h, h01, h11 h) of the knots ``x`` at ``t``."""
    t = np.asarray(t, dtype=np.float64)
    i = np.clip(np.searchsorted(x, t, side="right") - 1, 0, len(x) - 2)
    h = x[i + 1] - x[i]
    s = (t - x[i]) / h
    s2 = s * s
    s3 = s2 * s
    return i, 2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * h, -2 * s3 + 3 * s2, (s3 - s2) * h


def _hermite_apply(basis: tuple[np.ndarray, ...], y: np.ndarray, d: np.ndarray) -> np.ndarray:
    i, h00, h10, h01, h11 = basis
    return h00 * y[i] + h10 * d[i] + h01 * y[i + 1] + h11 * d[i + 1]


def _pchip_eval(x: np.ndarray, y: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Evaluate the cubic Hermite interpolant with knot values ``y`` and slopes ``d`` at ``t``."""
    return _hermite_apply(_hermite_basis(x, t), y, d)


@dataclass(frozen=True)
class TorsoProfile:
    """The explicit surface of one :class:`BodyShape` (see the module docstring for the formulas)."""

    length: float  # L, pelvis to neck base (m); the surface goes on up to ``top`` (the neck)
    exponent: np.ndarray  # super-ellipse n at _U * L (boxy chest, elliptic-to-lens shoulders)
    a_ctrl: np.ndarray  # half width at _U * L
    df_ctrl: np.ndarray  # front half depth
    db_ctrl: np.ndarray  # back half depth
    bumps: tuple[tuple[float, float, float, float, float], ...]  # (x, y, amplitude, sigma_x, sigma_y)
    notch_y: float  # sternal notch height
    rib_scale: float  # vertical scale of the rib cage relative to the 1.75 m reference

    @property
    def top(self) -> float:
        """Height of the top of the neck stump, NECK_TOP * L."""
        return NECK_TOP * self.length

    @cached_property
    def _knots(self) -> np.ndarray:
        return _U * self.length

    @cached_property
    def _ctrl(self) -> np.ndarray:
        """The control values a, d_f, d_b, n as the rows of one (4, K) array."""
        return np.stack([self.a_ctrl, self.df_ctrl, self.db_ctrl, self.exponent])

    @cached_property
    def _slopes(self) -> np.ndarray:
        """PCHIP knot slopes of the rows of :attr:`_ctrl`, in one call."""
        return _pchip_slopes(self._knots, self._ctrl)

    @property
    def _a_d(self) -> np.ndarray:
        return self._slopes[0]

    @property
    def _df_d(self) -> np.ndarray:
        return self._slopes[1]

    @property
    def _db_d(self) -> np.ndarray:
        return self._slopes[2]

    def half_width(self, y: np.ndarray) -> np.ndarray:
        """a(y), clamped to the torso's height range."""
        return _pchip_eval(self._knots, self.a_ctrl, self._a_d, np.clip(y, 0.0, self.top))

    def depth(self, y: np.ndarray, side: Side) -> np.ndarray:
        """d_f(y) or d_b(y), clamped to the torso's height range."""
        if side == "front":
            return _pchip_eval(self._knots, self.df_ctrl, self._df_d, np.clip(y, 0.0, self.top))
        return _pchip_eval(self._knots, self.db_ctrl, self._db_d, np.clip(y, 0.0, self.top))

    def bump(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """B(x, y): sum of anisotropic Gaussians amplitude * exp(-dx^2/2sx^2 - dy^2/2sy^2)."""
        x = np.asarray(x, dtype=np.float64)
        out = np.zeros(np.broadcast(x, y).shape)
        for bx, by, amp, sx, sy in self.bumps:
            out += amp * np.exp(-0.5 * ((x - bx) / sx) ** 2 - 0.5 * ((y - by) / sy) ** 2)
        return out

    @property
    def _n_d(self) -> np.ndarray:
        return self._slopes[3]

    def sections(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(a, d_f without bumps, d_b, n) at heights y, sharing one interval search (fast path)."""
        b = _hermite_basis(self._knots, np.clip(y, 0.0, self.top))
        return (
            _hermite_apply(b, self.a_ctrl, self._a_d),
            _hermite_apply(b, self.df_ctrl, self._df_d),
            _hermite_apply(b, self.db_ctrl, self._db_d),
            _hermite_apply(b, self.exponent, self._n_d),
        )

    def _with_bumps(self, bumps: tuple[tuple[float, float, float, float, float], ...]) -> TorsoProfile:
        """A copy with other bumps, keeping the knot slopes already computed (they do not depend on bumps)."""
        out = replace(self, bumps=bumps)
        for k in ("_knots", "_ctrl", "_slopes"):
            if k in self.__dict__:
                out.__dict__[k] = self.__dict__[k]
        return out

    def exponent_at(self, y: np.ndarray) -> np.ndarray:
        """n(y), the super-ellipse exponent of the cross-section at height y."""
        return _pchip_eval(self._knots, self.exponent, self._n_d, np.clip(y, 0.0, self.top))

    def shape_fn(self, t: np.ndarray, y: np.ndarray) -> np.ndarray:
        """g(t) = (1 - |t|^n)^(1/n) with n = n(y); 0 outside |t| < 1."""
        n = self.exponent_at(y)
        tt = np.clip(np.abs(t), 0.0, 1.0)
        return np.power(np.clip(1.0 - tt**n, 0.0, 1.0), 1.0 / n)

    def surface_z(
        self, x: np.ndarray, y: np.ndarray, side: Side, *, bumps: bool = True
    ) -> np.ndarray:
        """z of the front (positive) or back (negative) surface above (x, y); 0 outside the silhouette.
        ``bumps=False``: the front chest wall under the soft-tissue bumps (breasts, pectorals)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        g = self.shape_fn(x / self.half_width(y), y)
        if side == "front":
            return (self.depth(y, "front") + (self.bump(x, y) if bumps else 0.0)) * g
        return -self.depth(y, "back") * g

    def surface_point(
        self, x: float, y: float, side: Side, *, bumps: bool = True
    ) -> np.ndarray:
        """The surface point above (x, y) on one side, as a (3,) array (``bumps`` as in :meth:`surface_z`)."""
        z = float(self.surface_z(np.array([x]), np.array([y]), side, bumps=bumps)[0])
        return np.array([x, y, z], dtype=np.float64)


def sections_many(
    profs: Sequence[TorsoProfile],
    y: np.ndarray,
    same: Sequence[int] | None = None,
    front: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`TorsoProfile.sections` of ``profs[k]`` at the heights ``y[k]`` (K, N), for all k in one pass.

    The same elementwise arithmetic as K separate calls, so every row equals its own call bit for bit.
    ``same[k] = j`` (j <= k) says that row k has row j's heights and torso length, so that it shares row
    j's interval search and Hermite basis (``y[k]`` is then not read). ``front`` (K, N) bool: d_f is only
    needed where it is true and d_b where it is false; the other entries of those two may be left 0.
    """
    uniq = list(range(len(profs))) if same is None else sorted(set(same))
    knots = np.stack([profs[j]._knots for j in uniq])
    top = np.array([[profs[j].top] for j in uniq])
    t = np.clip(y[uniq], 0.0, top)
    m = knots.shape[1]
    i = _interval_rows(knots, t)
    # Flat indices into (rows, m) tables: row k's knot i is k * m + i.
    i += np.arange(len(uniq))[:, None] * m
    i1 = i + 1
    kf = knots.ravel()
    xi = kf[i]
    h = kf[i1] - xi
    s = (t - xi) / h
    s2 = s * s
    s3 = s2 * s
    basis = [i - np.arange(len(uniq))[:, None] * m, 2 * s3 - 3 * s2 + 1, (s3 - 2 * s2 + s) * h]
    basis += [-2 * s3 + 3 * s2, (s3 - s2) * h]
    if same is not None and 1 < len(uniq) < len(profs):
        pos = {j: u for u, j in enumerate(uniq)}
        rows = [pos[j] for j in same]
        basis = [b[rows] for b in basis]
    # (With a single row of heights the basis stays (1, N) and broadcasts over the K profiles.)
    i, h00, h10, h01, h11 = basis
    i = i + np.arange(len(profs))[:, None] * m
    i1 = i + 1
    ctrl = np.stack([p._ctrl for p in profs], axis=1).reshape(4, -1)  # (4, K * m)
    slopes = np.stack([p._slopes for p in profs], axis=1).reshape(4, -1)
    npt = i.shape[1]

    def apply(r: int, where: np.ndarray | None = None) -> np.ndarray:
        c, d = ctrl[r], slopes[r]
        if where is None or where.mean() > 0.25:
            return h00 * c[i] + h10 * d[i] + h01 * c[i1] + h11 * d[i1]
        sel = np.flatnonzero(np.broadcast_to(where, i.shape))
        ii, jj = i.ravel()[sel], i1.ravel()[sel]

        def pick(b: np.ndarray) -> np.ndarray:
            return b.ravel()[sel] if b.shape[0] == i.shape[0] else b.ravel()[sel % npt]

        out = np.zeros(i.shape)
        out.ravel()[sel] = pick(h00) * c[ii] + pick(h10) * d[ii] + pick(h01) * c[jj] + pick(h11) * d[jj]
        return out

    return apply(0), apply(1, front), apply(2, None if front is None else ~front), apply(3)


def _interval_rows(knots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``clip(searchsorted(knots[k], t[k], "right") - 1, 0, m - 2)`` for every row k of the (K, N) ``t``, by
    counting the inner knots at or below each value (faster than a binary search for 12 knots)."""
    m = knots.shape[1]
    i = np.zeros(t.shape, dtype=np.int8 if m < 127 else np.intp)
    for j in range(1, m - 1):
        i += t >= knots[:, j : j + 1]
    i = i.astype(np.intp)
    nan = np.isnan(t)
    if nan.any():  # searchsorted puts NaN after every knot
        i[nan] = m - 2
    return i


def bump_many(
    profs: Sequence[TorsoProfile], x: np.ndarray, y: np.ndarray, where: np.ndarray | None = None
) -> np.ndarray:
    """:meth:`TorsoProfile.bump` of ``profs[k]`` at ``(x[k], y[k])`` (K, N) for all k, row by row bit for bit
    equal to the separate calls (one pass per bump when every profile has as many bumps, else row by row).
    ``where`` (K, N) bool: only those entries are needed (the others may be left 0; computed apart when
    they are under a quarter)."""
    shape = (len(profs), np.broadcast(x, y).shape[1])  # x, y may be one row shared by every profile
    nb = {len(p.bumps) for p in profs}
    if len(nb) != 1:
        x, y = np.broadcast_to(x, shape), np.broadcast_to(y, shape)
        return np.stack([p.bump(x[k], y[k]) for k, p in enumerate(profs)])
    sel = None if where is None or where.mean() > 0.25 else np.flatnonzero(np.broadcast_to(where, shape))
    if sel is not None:
        row = sel // shape[1]
        x, y = (v.ravel()[sel] if len(v) == shape[0] else v.ravel()[sel % shape[1]] for v in (x, y))
    out = np.zeros(shape if sel is None else x.shape)
    for j in range(nb.pop()):
        bx, by, amp, sx, sy = (np.array([[p.bumps[j][c]] for p in profs]) for c in range(5))
        if sel is not None:
            bx, by, amp, sx, sy = (v[row, 0] for v in (bx, by, amp, sx, sy))
        out += amp * np.exp(-0.5 * ((x - bx) / sx) ** 2 - 0.5 * ((y - by) / sy) ** 2)
    if sel is None:
        return out
    full = np.zeros(shape)
    full.ravel()[sel] = out
    return full


#: Control values at _U for BMI 22 and 1.75 m (male) / 1.63 m (female): half width a, front depth d_f,
#: back depth d_b (m) and the super-ellipse exponent n (2 = ellipse, larger = boxier). Fitted by
#: ``planning/reference/calibrate_makehuman.py`` to depth scans of the MakeHuman HM08 "young average"
#: male and female (CC0; coronal plane 2 cm in front of MakeHuman's); the neck stump above 1.0. The
#: widths at the armpit and shoulder include the deltoids of MakeHuman's A-pose.
_MALE = {
    "a": (0.157, 0.137, 0.130, 0.141, 0.167, 0.225, 0.246, 0.193, 0.130, 0.064, 0.064, 0.060),
    "df": (0.103, 0.114, 0.114, 0.117, 0.111, 0.089, 0.069, 0.049, 0.056, 0.061, 0.063, 0.058),
    "db": (0.137, 0.083, 0.075, 0.095, 0.101, 0.102, 0.081, 0.074, 0.062, 0.052, 0.051, 0.050),
    "n": (2.970, 2.373, 3.009, 3.945, 4.092, 2.748, 2.755, 2.477, 2.808, 2.263, 1.971, 2.000),
}
_FEMALE = {
    "a": (0.159, 0.142, 0.118, 0.114, 0.132, 0.173, 0.243, 0.194, 0.146, 0.083, 0.054, 0.054),
    "df": (0.094, 0.120, 0.122, 0.118, 0.106, 0.094, 0.080, 0.051, 0.042, 0.040, 0.052, 0.050),
    "db": (0.125, 0.067, 0.039, 0.045, 0.068, 0.081, 0.091, 0.078, 0.065, 0.050, 0.043, 0.045),
    "n": (2.905, 2.301, 2.608, 2.880, 3.946, 2.370, 1.610, 2.241, 2.668, 2.320, 1.968, 2.000),
}
#: Growth per 10 BMI units above 22 (m): soft tissue, largest at the abdomen, none at the neck stump.
_BMI_GAIN = {
    "a": (0.050, 0.058, 0.065, 0.050, 0.040, 0.030, 0.012, 0.010, 0.008, 0.006, 0.005, 0.005),
    "df": (0.040, 0.060, 0.065, 0.045, 0.032, 0.025, 0.015, 0.010, 0.006, 0.005, 0.004, 0.004),
    "db": (0.035, 0.030, 0.030, 0.025, 0.022, 0.020, 0.015, 0.010, 0.006, 0.005, 0.004, 0.004),
}
#: Which control values each fitted factor scales (index ranges of _U).
_SHOULDER_IDX = slice(6, 9)
_GIRTH_IDX = slice(0, 6)
_BELLY_IDX = slice(0, 3)
_CHEST_IDX = slice(3, 8)


def _profile(shape: BodyShape) -> TorsoProfile:
    """Anthropometric control values for one shape (see the module docstring and _MALE/_FEMALE).

    With ``f = (BMI - 22) / 10``: value = (base + gain * f) * size scale * fitted factor, where the size
    scale is ``(h / h_ref)^0.9`` for skeletal widths (shoulders, neck) and ``(h / h_ref)^0.5`` for soft
    tissue (at constant BMI the cross-section area grows like weight / height, i.e. like h).
    """
    return _profiles([shape])[0]


_GAIN = {k: np.array(v) for k, v in _BMI_GAIN.items()}
_BASE = {sex: {k: np.array(v) for k, v in d.items()} for sex, d in (("male", _MALE), ("female", _FEMALE))}


def _profiles(shapes: Sequence[BodyShape]) -> list[TorsoProfile]:
    """:func:`_profile` of every shape, the arrays of all in one pass (the same elementwise arithmetic
    per shape, so each profile equals its own call bit for bit); the knot slopes come computed."""
    rows: list[tuple[float, float, float, float, float]] = []  # f, length, wsk, wsoft, notch_y
    for shape in shapes:
        f = (shape.bmi - 22.0) / 10.0  # 0 at BMI 22, 1 at BMI 32
        female = shape.sex == "female"
        hs = shape.height_m / (1.63 if female else 1.75)
        ref_len = 0.52 if female else 0.56
        length = ref_len * hs * shape.torso_scale
        wsk = hs**0.9  # skeletal width scale
        wsoft = hs**0.5  # soft-tissue girth scale at constant BMI
        rows.append((f, length, wsk, wsoft, 0.867 * length + shape.landmark_dy))
    col = np.array(rows).T[:, :, None]  # (5, K, 1)
    f_k = col[0]
    size = np.repeat(col[3], len(_U), axis=1)
    size[:, 6:] = col[2]
    base = np.stack([np.stack([_BASE[s.sex][k] for k in ("a", "df", "db", "n")]) for s in shapes], axis=1)
    a = (base[0] + _GAIN["a"] * f_k) * size
    df = (base[1] + _GAIN["df"] * f_k) * size
    db = (base[2] + _GAIN["db"] * f_k) * size
    scale = np.array(
        [[s.girth_scale, s.shoulder_scale, s.belly_scale, s.chest_scale, s.back_scale] for s in shapes]
    ).T[:, :, None]
    a[:, _GIRTH_IDX] *= scale[0]
    a[:, _SHOULDER_IDX] *= scale[1]
    df[:, _BELLY_IDX] *= scale[2]
    df[:, _CHEST_IDX] *= scale[3]
    db[:, :9] *= scale[4]
    a = np.maximum(a, 0.03)
    df = np.maximum(df, 0.03)
    db = np.maximum(db, 0.03)
    knots = _U * col[1]
    ctrl = np.stack([a, df, db, base[3]], axis=1)  # (K, 4, m)
    slopes = _pchip_slopes(knots[:, None, :], ctrl)
    profs = []
    for k in range(len(shapes)):
        length = rows[k][1]
        prof = TorsoProfile(length, base[3, k].copy(), a[k], df[k], db[k], (), rows[k][4], length / 0.56)
        prof.__dict__.update(_knots=knots[k], _ctrl=ctrl[k], _slopes=slopes[k])
        profs.append(prof)
    # Soft-tissue bumps centred at the nipples (breasts) or just above them (pectorals).
    ny = [_nipple_y(p, s) for p, s in zip(profs, shapes, strict=True)]
    hw = _pchip_eval_rows(knots, a, slopes[:, 0], np.clip(np.array(ny)[:, None], 0.0, NECK_TOP * col[1]))
    out = []
    for k, (prof, shape) in enumerate(zip(profs, shapes, strict=True)):
        f = rows[k][0]
        bumps: list[tuple[float, float, float, float, float]] = []
        if shape.sex == "female":
            nx = 0.70 * float(hw[k, 0])
            amp = max(0.0, (0.032 + 0.018 * max(f, -0.6)) * shape.breast_scale)
            sx = 0.050 + 0.008 * max(f, -0.5)
            for sgn in (1.0, -1.0):
                bumps.append((sgn * nx, ny[k] + 0.01, amp, sx, sx * 1.05))
        else:
            nx = 0.60 * float(hw[k, 0])
            amp = max(0.0, (0.008 + 0.012 * max(f, 0.0)) * shape.breast_scale)
            for sgn in (1.0, -1.0):
                bumps.append((sgn * nx * 0.9, ny[k] + 0.02, amp, 0.055, 0.05))
        out.append(prof._with_bumps(tuple(bumps)))
    return out


def _pchip_eval_rows(knots: np.ndarray, y: np.ndarray, d: np.ndarray, t: np.ndarray) -> np.ndarray:
    """:func:`_pchip_eval` of the interpolant of row k (knots, values ``y``, slopes ``d``: (K, m)) at
    ``t[k]`` (K, N, already inside the knots' range), the same arithmetic per row."""
    m = knots.shape[1]
    i = _interval_rows(knots, t) + np.arange(len(knots))[:, None] * m
    i1 = i + 1
    kf, yf, df = knots.ravel(), y.ravel(), d.ravel()
    xi = kf[i]
    h = kf[i1] - xi
    s = (t - xi) / h
    s2 = s * s
    s3 = s2 * s
    return (
        (2 * s3 - 3 * s2 + 1) * yf[i]
        + ((s3 - 2 * s2 + s) * h) * df[i]
        + (-2 * s3 + 3 * s2) * yf[i1]
        + ((s3 - s2) * h) * df[i1]
    )


def _nipple_y(prof: TorsoProfile, shape: BodyShape) -> float:
    """Height of the nipples (see :func:`_nipple_xy`)."""
    f = (shape.bmi - 22.0) / 10.0
    if shape.sex == "female":
        return (
            prof.notch_y
            - prof.rib_scale * (0.13 + 0.03 * max(f, 0.0) * shape.breast_scale)
            - shape.breast_drop
        )
    return prof.notch_y - prof.rib_scale * 0.145 - shape.breast_drop


def _nipple_xy(prof: TorsoProfile, shape: BodyShape) -> tuple[float, float]:
    """|x| and y of the nipples: 4th ICS at 0.6 a(y) (male); at 0.7 a(y), lower with breast size (female).

    Calibrated on MakeHuman: male 0.147 r below the notch, female young 0.128 r, female old heavy 0.188 r.
    """
    y = _nipple_y(prof, shape)
    x = (0.70 if shape.sex == "female" else 0.60) * float(prof.half_width(np.array(y)))
    return x, y


#: Landmark rules per sex: name -> (x factor, unit of x, depth below the sternal notch in units of r,
#: side). Unit "r" is the rib-cage scale r = L / 0.56 (sternal borders); unit "a" is the chest half width
#: a_ref = |x_nipple| / 0.60 (mid-clavicular and axillary lines, scapular lines). Male: the clinical
#: positions of the module docstring as labelled on the MakeHuman average male
#: (planning.reference.makehuman_hm08). Female: the same labelled vertices measured on the MakeHuman
#: average female, whose notch (clavicle joints) sits lower relative to the ribs.
_LANDMARK_RULES: dict[str, dict[str, tuple[float, str, float, Side]]] = {
    "male": {
        "heart-aortic": (-0.029, "r", 0.054, "front"),
        "heart-pulmonic": (0.029, "r", 0.054, "front"),
        "heart-tricuspid": (0.017, "r", 0.176, "front"),
        "heart-mitral": (0.520, "a", 0.184, "front"),
        "lung-front-upper-r": (-0.461, "a", 0.060, "front"),
        "lung-front-upper-l": (0.461, "a", 0.060, "front"),
        "lung-front-lower-r": (-0.742, "a", 0.218, "front"),
        "lung-front-lower-l": (0.742, "a", 0.218, "front"),
        "lung-back-upper-r": (-0.390, "a", 0.090, "back"),
        "lung-back-upper-l": (0.390, "a", 0.090, "back"),
        "lung-back-lower-r": (-0.504, "a", 0.248, "back"),
        "lung-back-lower-l": (0.504, "a", 0.248, "back"),
    },
    "female": {
        "heart-aortic": (-0.032, "r", 0.009, "front"),
        "heart-pulmonic": (0.032, "r", 0.009, "front"),
        "heart-tricuspid": (0.013, "r", 0.165, "front"),
        "heart-mitral": (0.443, "a", 0.177, "front"),
        "lung-front-upper-r": (-0.407, "a", 0.011, "front"),
        "lung-front-upper-l": (0.407, "a", 0.011, "front"),
        "lung-front-lower-r": (-0.608, "a", 0.190, "front"),
        "lung-front-lower-l": (0.608, "a", 0.190, "front"),
        "lung-back-upper-r": (-0.299, "a", 0.075, "back"),
        "lung-back-upper-l": (0.299, "a", 0.075, "back"),
        "lung-back-lower-r": (-0.273, "a", 0.231, "back"),
        "lung-back-lower-l": (0.273, "a", 0.231, "back"),
    },
}


def landmark_xy(
    prof: TorsoProfile, shape: BodyShape
) -> dict[str, tuple[float, float, Side]]:
    """Coronal (x, y) and side of every landmark by the rules of :data:`_LANDMARK_RULES`."""
    s = prof.notch_y
    r = prof.rib_scale
    nx, ny = _nipple_xy(prof, shape)
    a_ref = nx / 0.60
    out: dict[str, tuple[float, float, Side]] = {}
    for name, (xf, unit, dy, side) in _LANDMARK_RULES[shape.sex].items():
        out[name] = (xf * (r if unit == "r" else a_ref), s - dy * r, side)
    out["nipple-l"] = (nx, ny, "front")
    out["nipple-r"] = (-nx, ny, "front")
    return out


@dataclass(frozen=True, eq=False)
class BodyModel:
    """A closed, labelled upper-body mesh in the body frame.

    ``vertices`` (V, 3) float64 metres; ``faces`` (F, 3) int64, counter-clockwise seen from outside;
    ``landmarks`` maps every name in ``FRONT_LANDMARKS + BACK_LANDMARKS`` to a (3,) point on the surface.
    ``profile`` is the explicit parametric surface when the model is parametric (None for meshes loaded
    from files).
    """

    name: str
    shape: BodyShape
    vertices: np.ndarray
    faces: np.ndarray
    landmarks: dict[str, np.ndarray]
    profile: TorsoProfile | None = field(default=None, repr=False)

    @cached_property
    def mesh(self):  # -> trimesh.Trimesh (trimesh has no type stubs)
        """The surface as a ``trimesh.Trimesh`` (built once, on first use)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """Area-weighted outward vertex normals, (V, 3)."""
        return np.asarray(self.mesh.vertex_normals, dtype=np.float64)

    def landmark_normal(self, name: str) -> np.ndarray:
        """Outward unit normal of the surface at landmark ``name`` (barycentric blend of vertex normals)."""
        if name not in self.landmarks:
            raise BodyModelError(f"unknown landmark {name!r}; known: {', '.join(sorted(self.landmarks))}")
        p = self.landmarks[name][None, :]
        closest, _dist, tri = self.mesh.nearest.on_surface(p)
        import trimesh

        face = self.faces[int(tri[0])]
        bary = trimesh.triangles.points_to_barycentric(self.vertices[face][None], closest)[0]
        n = (self.vertex_normals[face] * bary[:, None]).sum(axis=0)
        nn = float(np.linalg.norm(n))
        if nn < 1e-12:
            n = np.asarray(self.mesh.face_normals[int(tri[0])], dtype=np.float64)
            nn = float(np.linalg.norm(n))
        return n / nn

    def side_vertices(self, side: Side) -> np.ndarray:
        """Indices of the vertices whose outward normal faces the side's camera (z>0 front, z<0 back)."""
        nz = self.vertex_normals[:, 2]
        return np.flatnonzero(nz > 0.05 if side == "front" else nz < -0.05)


def _mesh_from_profile(prof: TorsoProfile, n_rings: int, n_around: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed triangulation of the super-elliptic stack: rings at y_k, a fan cap at each end.

    Ring vertex for angle phi (phi = pi/2 faces +z): x = a sgn(cos) |cos|^(2/n), and the depth factor
    |sin|^(2/n) equals g(x/a), so the vertex lies exactly on the height field z_front / z_back.
    """
    ys = np.linspace(0.0, prof.top, n_rings)
    phi = np.linspace(0.0, 2.0 * np.pi, n_around, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    front = s >= 0
    verts = np.empty((n_rings, n_around, 3))
    for k, y in enumerate(ys):
        n = float(prof.exponent_at(np.array(y)))
        cx = np.sign(c) * np.abs(c) ** (2.0 / n)
        sz = np.abs(s) ** (2.0 / n)
        a = float(prof.half_width(np.array(y)))
        x = a * cx
        yy = np.full_like(x, y)
        zf = (float(prof.depth(np.array(y), "front")) + prof.bump(x, yy)) * sz
        zb = -float(prof.depth(np.array(y), "back")) * sz
        verts[k, :, 0] = x
        verts[k, :, 1] = y
        verts[k, :, 2] = np.where(front, zf, zb)
    v = verts.reshape(-1, 3)
    bottom = np.array([[0.0, 0.0, 0.5 * (prof.df_ctrl[0] - prof.db_ctrl[0])]])
    top = np.array([[0.0, prof.top, 0.5 * (prof.df_ctrl[-1] - prof.db_ctrl[-1])]])
    v = np.vstack([v, bottom, top])
    ib, it = n_rings * n_around, n_rings * n_around + 1
    faces = []
    j = np.arange(n_around)
    j1 = (j + 1) % n_around
    for k in range(n_rings - 1):
        a0 = k * n_around + j
        a1 = k * n_around + j1
        b0 = (k + 1) * n_around + j
        b1 = (k + 1) * n_around + j1
        # phi increases from +x towards +z: outward orientation is (a0, b0, a1) then (a1, b0, b1).
        faces.append(np.stack([a0, b0, a1], axis=1))
        faces.append(np.stack([a1, b0, b1], axis=1))
    faces.append(np.stack([np.full(n_around, ib), j, j1], axis=1))
    top_ring = (n_rings - 1) * n_around
    faces.append(np.stack([np.full(n_around, it), top_ring + j1, top_ring + j], axis=1))
    f = np.vstack(faces).astype(np.int64)
    return v.astype(np.float64), f


def _check_orientation(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip every face if the signed volume is negative (so that normals point outwards)."""
    tri = vertices[faces]
    vol = float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)
    return faces if vol > 0 else faces[:, ::-1].copy()


def make_body(
    shape: BodyShape,
    rng: np.random.Generator | None = None,
    *,
    name: str | None = None,
    landmark_offset_m: tuple[float, float] = (0.005, 0.02),
    shape_noise: float = 0.04,
    n_rings: int = 72,
    n_around: int = 96,
) -> BodyModel:
    """Parametric upper body (pelvis to a neck stump, no arms), closed and outward-oriented.

    Girth, chest/abdomen profile, breasts (female), shoulder width follow ``shape`` (module docstring).
    With ``rng``: every free scale factor of ``shape`` is multiplied by ``1 + N(0, shape_noise)`` (a
    patient-specific shape), and every auscultation landmark (not the nipples, which are visible shape
    features) moves in the coronal plane by a uniform random direction and a distance uniform in
    ``landmark_offset_m`` (the anatomical variation a visual registration cannot see), then is put back on
    the surface. Without ``rng`` the result is deterministic.
    """
    shape.validate()
    if rng is not None and shape_noise > 0:
        eps = rng.normal(0.0, shape_noise, size=7)
        shape = replace(
            shape,
            shoulder_scale=float(np.clip(shape.shoulder_scale * (1 + eps[0]), 0.5, 1.6)),
            girth_scale=float(np.clip(shape.girth_scale * (1 + eps[1]), 0.5, 1.6)),
            chest_scale=float(np.clip(shape.chest_scale * (1 + eps[2]), 0.5, 1.6)),
            belly_scale=float(np.clip(shape.belly_scale * (1 + eps[3]), 0.5, 1.6)),
            back_scale=float(np.clip(shape.back_scale * (1 + eps[4]), 0.5, 1.6)),
            breast_scale=float(np.clip(shape.breast_scale * (1 + 2 * eps[5]), 0.0, 3.0)),
            torso_scale=float(np.clip(shape.torso_scale * (1 + 0.5 * eps[6]), 0.5, 1.6)),
        )
    prof = _profile(shape)
    v, f = _mesh_from_profile(prof, n_rings, n_around)
    f = _check_orientation(v, f)
    lm: dict[str, np.ndarray] = {}
    for lname, (x, y, side) in landmark_xy(prof, shape).items():
        if rng is not None and not lname.startswith("nipple") and landmark_offset_m[1] > 0:
            ang = rng.uniform(0.0, 2.0 * np.pi)
            r = rng.uniform(*landmark_offset_m)
            x, y = x + r * np.cos(ang), y + r * np.sin(ang)
        lm[lname] = prof.surface_point(x, y, side)
    body = BodyModel(
        name=name or f"param-{shape.sex}-bmi{shape.bmi:.1f}-h{shape.height_m:.2f}",
        shape=shape,
        vertices=v,
        faces=f,
        landmarks=lm,
        profile=prof,
    )
    # Put the analytic landmarks exactly onto the triangulated surface.
    closest, _d, _t = body.mesh.nearest.on_surface(np.array([lm[k] for k in ALL_LANDMARKS]))
    for k, p in zip(ALL_LANDMARKS, closest, strict=True):
        lm[k] = np.asarray(p, dtype=np.float64)
    return body


#: Body types of the built-in reference set: (sex, BMI, height).
REFERENCE_SHAPES: tuple[tuple[Literal["male", "female"], float, float], ...] = (
    ("male", 19.0, 1.75),
    ("male", 24.0, 1.75),
    ("male", 30.0, 1.75),
    ("male", 35.0, 1.75),
    ("female", 19.0, 1.63),
    ("female", 24.0, 1.63),
    ("female", 30.0, 1.63),
    ("female", 35.0, 1.63),
    ("male", 17.0, 1.40),
    ("female", 17.0, 1.40),
    ("male", 17.0, 1.30),
    ("female", 17.0, 1.30),
)


@lru_cache(maxsize=1)
def _reference_models_cached() -> tuple[BodyModel, ...]:
    out = []
    for sex, bmi, h in REFERENCE_SHAPES:
        tag = "-child" if h < 1.35 else "-small" if h < 1.5 else ""
        out.append(make_body(BodyShape(bmi=bmi, height_m=h, sex=sex), name=f"ref-{sex}{tag}-bmi{bmi:.0f}"))
    return tuple(out)


def reference_models() -> list[BodyModel]:
    """The built-in reference set (cached after the first call): male 1.75 m and female 1.63 m at BMI 19, 24,
    30 and 35, a small-stature (1.40 m, BMI 17) male and female for adolescents and short adults, and a
    1.30 m male and female (an 11-year-old's stature) so that a child's scan has a model of its size."""
    return list(_reference_models_cached())


#: BMIs of the patient-specific reference set: adult and child ranges (an 11-year-old's median BMI is ~18).
PATIENT_BMIS = {"adult": (19.0, 24.0, 30.0, 35.0), "child": (15.0, 18.0, 22.0, 27.0)}
CHILD_BMI_BELOW_M = 1.40  # statures below this get the child BMIs


def patient_references(sex: Literal["male", "female"] | None, height_m: float | None) -> list[BodyModel]:
    """References for a patient whose sex and/or standing height are known (from the record or the operator).

    With a height: the parametric body at that height (to the centimetre) for four BMIs and the given sex,
    or both sexes; with only the sex: that sex's part of :func:`reference_models`. Child BMIs below
    ``CHILD_BMI_BELOW_M``, adult ones above (the MakeHuman 1.47 m heavy woman registered with child BMIs:
    mitral point 34-55 mm off, once judged good; with adult BMIs 24-41 mm).
    Known stature removes the ambiguity a one-side scan leaves about the torso's length (a child's front
    is fitted almost as well by a small adult, see :mod:`auscultate.planning.registration`). Cached per argument.
    Raises :class:`BodyModelError` for a height outside 1.2-2.3 m.
    """
    if height_m is not None and not (1.2 <= height_m <= 2.3):
        raise BodyModelError(
            f"patient height {height_m} m is outside 1.2..2.3 m; give the standing height in metres"
        )
    return list(_patient_references(sex, None if height_m is None else round(float(height_m), 2)))


@lru_cache(maxsize=16)
def _patient_references(
    sex: Literal["male", "female"] | None, height_m: float | None
) -> tuple[BodyModel, ...]:
    sexes: tuple[Literal["male", "female"], ...] = (sex,) if sex is not None else ("male", "female")
    if height_m is None:
        return tuple(r for r in _reference_models_cached() if r.shape.sex in sexes)
    bmis = PATIENT_BMIS["child" if height_m < CHILD_BMI_BELOW_M else "adult"]
    return tuple(
        make_body(
            BodyShape(bmi=b, height_m=height_m, sex=sx), name=f"patient-{sx}-h{height_m:.2f}-bmi{b:.0f}"
        )
        for sx in sexes
        for b in bmis
    )


def load_reference(mesh_path: Path, landmarks_json: Path) -> BodyModel:
    """Load a user-given labelled reference model.

    ``mesh_path``: any closed triangle mesh trimesh reads (.obj, .ply, .stl, .off, .glb), metres, in the
    body frame (+x subject's left, +y up, +z out of the chest). ``landmarks_json``: a JSON object

        {"landmarks": {"heart-aortic": [x, y, z], ..., "lung-back-lower-l": [x, y, z]},
         "name": "optional model name", "bmi": 24.0, "height_m": 1.75, "sex": "male"}

    where ``landmarks`` must name every landmark of ``FRONT_LANDMARKS + BACK_LANDMARKS``; a value may be
    ``{"vertex": i}`` instead of coordinates. Points are snapped onto the surface. Errors are
    :class:`BodyModelError` with a one-line message.
    """
    import trimesh

    mesh_path, landmarks_json = Path(mesh_path), Path(landmarks_json)
    if not mesh_path.is_file():
        raise BodyModelError(f"mesh file {mesh_path} does not exist")
    if not landmarks_json.is_file():
        raise BodyModelError(f"landmark file {landmarks_json} does not exist")
    try:
        mesh = trimesh.load(mesh_path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise BodyModelError(
            f"{mesh_path} is not a readable triangle mesh ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise BodyModelError(f"{mesh_path} holds no triangles; give a triangle mesh")
    try:
        doc = json.loads(landmarks_json.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BodyModelError(f"{landmarks_json} is not valid JSON ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("landmarks"), dict):
        raise BodyModelError(f'{landmarks_json} must be an object with a "landmarks" object')
    v = np.asarray(mesh.vertices, dtype=np.float64)
    raw = doc["landmarks"]
    missing = [k for k in ALL_LANDMARKS if k not in raw]
    if missing:
        raise BodyModelError(f"{landmarks_json} lacks landmarks: {', '.join(missing)}")
    pts = []
    for k in ALL_LANDMARKS:
        val = raw[k]
        if isinstance(val, dict) and "vertex" in val:
            i = int(val["vertex"])
            if not 0 <= i < len(v):
                raise BodyModelError(f"landmark {k}: vertex {i} is outside 0..{len(v) - 1}")
            pts.append(v[i])
        else:
            arr = np.asarray(val, dtype=np.float64)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise BodyModelError(f'landmark {k} must be [x, y, z] (finite) or {{"vertex": i}}')
            pts.append(arr)
    faces = _check_orientation(v, np.asarray(mesh.faces, dtype=np.int64))
    sex = doc.get("sex", "male")
    shape = BodyShape(
        bmi=float(doc.get("bmi", 24.0)),
        height_m=float(doc.get("height_m", 1.75)),
        sex="female" if sex == "female" else "male",
    )
    body = BodyModel(str(doc.get("name", mesh_path.stem)), shape, v, faces, {})
    closest, _d, _t = body.mesh.nearest.on_surface(np.asarray(pts))
    body.landmarks.update(
        {k: np.asarray(p, dtype=np.float64) for k, p in zip(ALL_LANDMARKS, closest, strict=True)}
    )
    return body


def body_from_arrays(
    name: str,
    vertices: np.ndarray,
    faces: np.ndarray,
    landmarks: dict[str, np.ndarray],
    shape: BodyShape | None = None,
) -> BodyModel:
    """Wrap arrays (e.g. a MakeHuman mesh) as a :class:`BodyModel`; landmarks are snapped to the surface."""
    v = np.asarray(vertices, dtype=np.float64)
    f = _check_orientation(v, np.asarray(faces, dtype=np.int64))
    body = BodyModel(name, shape or BodyShape(), v, f, {})
    names: Sequence[str] = list(landmarks)
    if not names:
        return body
    closest, _d, _t = body.mesh.nearest.on_surface(np.array([landmarks[k] for k in names]))
    body.landmarks.update({k: np.asarray(p, dtype=np.float64) for k, p in zip(names, closest, strict=True)})
    return body

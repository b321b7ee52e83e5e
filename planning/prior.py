"""The sound-quality prior map ``mu_o`` and its parametric family ``mu_theta`` (Zhu et al., RA-L 2022).

The paper (Sec. "Point Cloud Projection and Sound Quality Prior") places "a negative exponential function
at each of the registered auscultation locations in the projected coronal plane". We write it as

    mu_o(x) = max_k a_k * exp(-||x - l_k|| / w)

with ``l_k`` the registered landmark positions (metres, body-frame coronal x-y), ``a_k`` the peak
quality expected at landmark ``k`` and ``w`` the decay length (metres).

Choice of ``max`` over ``sum``: heart landmarks lie 3-8 cm apart while the decay length is about 2 cm,
so the bumps overlap. A sum would let overlapping bumps exceed the peak quality (and the 0-1 scale of the
quality estimator) between landmarks, creating spurious optima midway between two auscultation points;
the maximum keeps every peak exactly at a landmark with height ``a_k`` and keeps ``mu_o`` within
``[0, max a_k]``. It is differentiable everywhere except on the (measure-zero) ridges where two bumps tie
and at the landmarks themselves, which is harmless for the L-BFGS-B MAP of ``theta``.

The latent parameters ``theta = [tx, ty, c]`` translate and scale the map (paper Sec. "SPAR-GP"):

    mu_theta(x) = c * mu_o(x - [tx, ty]),      theta_o = [0, 0, 1].

Defaults ``DEFAULT_AMPLITUDE`` and ``DEFAULT_DECAY_M`` are the values calibrated once for the Table I
simulation (``benchmarks/bench_table1.py``): a peak quality of 0.75 and a 1/e decay of 2 cm (the GP
length scale of the paper, and about the stethoscope diameter).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.distance import cdist

__all__ = [
    "DEFAULT_AMPLITUDE",
    "DEFAULT_DECAY_M",
    "PriorError",
    "PriorMap",
    "prior_from_landmarks",
]

#: Peak quality of each landmark's bump (calibrated in ``benchmarks/bench_table1.py``).
DEFAULT_AMPLITUDE: float = 0.75
#: 1/e decay length of each bump, metres (calibrated in ``benchmarks/bench_table1.py``).
DEFAULT_DECAY_M: float = 0.02


class PriorError(ValueError):
    """Bad input to the prior map (shapes, missing landmarks, non-positive widths)."""


def _as_xy(xy: np.ndarray) -> np.ndarray:
    arr = np.asarray(xy, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 2:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise PriorError(f"xy must have shape (N, 2), got {arr.shape}; pass coronal-plane points in metres")
    return arr


def _as_theta(theta: np.ndarray | Sequence[float] | None) -> np.ndarray:
    if theta is None:
        return np.array([0.0, 0.0, 1.0])
    th = np.asarray(theta, dtype=np.float64).reshape(-1)
    if th.shape != (3,) or not np.all(np.isfinite(th)):
        raise PriorError(f"theta must be 3 finite numbers [tx, ty, c], got {np.asarray(theta).tolist()}")
    return th


@dataclass(frozen=True, eq=False)
class PriorMap:
    """Reference quality map mu_o: a negative exponential at each registered landmark in the coronal
    plane, ``mu_o(x) = max_k a_k * exp(-||x - l_k|| / w)``.

    ``max`` (not ``sum``) so that overlapping bumps never exceed a landmark's peak; ``a_k`` is the peak
    quality at landmark ``k``; ``w = decay_m`` the 1/e decay length in metres (see the module docstring).
    """

    centers: np.ndarray  # (K, 2)
    amplitudes: np.ndarray  # (K,)
    decay_m: float

    def __post_init__(self) -> None:
        centers = np.asarray(self.centers, dtype=np.float64)
        amps = np.asarray(self.amplitudes, dtype=np.float64).reshape(-1)
        if centers.ndim != 2 or centers.shape[1] != 2 or centers.shape[0] == 0:
            raise PriorError(f"centers must have shape (K, 2) with K >= 1, got {centers.shape}")
        if amps.shape[0] != centers.shape[0]:
            raise PriorError(
                f"amplitudes has {amps.shape[0]} entries but there are {centers.shape[0]} centers"
            )
        if not (np.all(np.isfinite(centers)) and np.all(np.isfinite(amps))):
            raise PriorError("centers and amplitudes must be finite")
        if np.any(amps < 0):
            raise PriorError("amplitudes must be >= 0 (they are peak sound qualities on a 0-1 scale)")
        if not (np.isfinite(self.decay_m) and self.decay_m > 0):
            raise PriorError(f"decay_m must be a positive length in metres, got {self.decay_m}")
        object.__setattr__(self, "centers", centers)
        object.__setattr__(self, "amplitudes", amps)
        object.__setattr__(self, "decay_m", float(self.decay_m))

    def __call__(self, xy: np.ndarray, theta: np.ndarray | None = None) -> np.ndarray:
        """``mu_theta(x) = c * mu_o(x - [tx, ty])`` at each row of ``xy`` (N, 2); ``theta`` None = [0, 0, 1]."""
        pts = _as_xy(xy)
        th = _as_theta(theta)
        d = cdist(pts - th[:2], self.centers)  # (N, K)
        d *= -1.0 / self.decay_m
        np.exp(d, out=d)
        d *= self.amplitudes[None, :]
        return th[2] * d.max(axis=1)

    def value_and_grad(
        self, xy: np.ndarray, theta: np.ndarray | Sequence[float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """``mu_theta(x)`` (N,) and its gradient with respect to ``theta`` (N, 3).

        With ``z = x - t``, ``k*`` the winning bump and ``r = ||z - l_k*||``, ``b = a_k* exp(-r/w)``:
        ``d mu / dt = c * b / w * (z - l_k*) / r`` (zero at ``r = 0``) and ``d mu / dc = b``.
        """
        pts = _as_xy(xy)
        th = _as_theta(theta)
        z = pts - th[:2]
        diff = z[:, None, :] - self.centers[None, :, :]  # (N, K, 2)
        d = np.sqrt((diff**2).sum(axis=2))
        vals = self.amplitudes[None, :] * np.exp(-d / self.decay_m)
        k = vals.argmax(axis=1)
        rows = np.arange(pts.shape[0])
        b = vals[rows, k]
        r = d[rows, k]
        dvec = diff[rows, k, :]
        safe_r = np.where(r > 0, r, 1.0)
        coef = np.where(r > 0, th[2] * b / self.decay_m / safe_r, 0.0)
        grad = np.empty((pts.shape[0], 3))
        grad[:, :2] = coef[:, None] * dvec
        grad[:, 2] = b
        return th[2] * b, grad

    def transformed(self, theta: np.ndarray | Sequence[float]) -> PriorMap:
        """The map ``mu_theta`` as a new ``PriorMap`` (centers moved by ``t``, amplitudes scaled by ``c``)."""
        th = _as_theta(theta)
        if th[2] < 0:
            raise PriorError(f"scale c must be >= 0, got {th[2]}")
        return PriorMap(self.centers + th[:2], self.amplitudes * th[2], self.decay_m)


def prior_from_landmarks(
    landmarks_xy: dict[str, np.ndarray],
    names: Sequence[str],
    amplitude: float | Sequence[float] = DEFAULT_AMPLITUDE,
    decay_m: float = DEFAULT_DECAY_M,
) -> PriorMap:
    """Build ``mu_o`` from registered landmarks: one bump of height ``amplitude`` at each of ``names``.

    ``landmarks_xy`` maps landmark names (``auscultate.planning.types``) to coronal positions (2,) in metres.
    ``amplitude`` is one peak quality for all landmarks or one per name.
    """
    if len(names) == 0:
        raise PriorError(
            "names is empty: pass the landmarks of one structure, e.g. planning.types.HEART_LANDMARKS"
        )
    missing = [n for n in names if n not in landmarks_xy]
    if missing:
        raise PriorError(
            f"landmarks missing from the registration: {missing}; register them or enter them by hand"
        )
    centers = np.stack([np.asarray(landmarks_xy[n], dtype=np.float64).reshape(-1)[:2] for n in names])
    amps = np.broadcast_to(np.asarray(amplitude, dtype=np.float64), (len(names),)).copy()
    return PriorMap(centers, amps, decay_m)

"""Acquisition functions over a discrete set of candidate points (paper eqs. 2-3; Brochu et al. 2010).

With the SPAR-GP posterior mean ``m(x) = mu_theta(x) + mean_f(x)`` and GP std ``s(x)``:

* EI (closed form):  ``EI(x) = (m - e*) Phi(z) + s phi(z)``,  ``z = (m - e*) / s``;
  ``EI = max(0, m - e*)`` where ``s = 0``.  ``e*`` is the incumbent (best reading so far).
* UCB: ``UCB(x) = m + beta s``.

The argmax is brute force over the region's not-yet-observed candidates, ties broken by the lowest
candidate index (``numpy.argmax`` returns the first maximum), so the choice is deterministic.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.special import ndtr

__all__ = [
    "AcquisitionError",
    "AcquisitionSpec",
    "argmax_masked",
    "expected_improvement",
    "expected_improvement_bound",
    "parse_acquisition",
    "ucb",
]

_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


class AcquisitionError(ValueError):
    """An unknown acquisition name or bad parameter."""


def expected_improvement(mean: np.ndarray, std: np.ndarray, best: float, xi: float = 0.0) -> np.ndarray:
    """Closed-form EI of ``N(mean, std^2)`` over the incumbent ``best`` (plus margin ``xi``)."""
    m = np.asarray(mean, dtype=np.float64)
    s = np.asarray(std, dtype=np.float64)
    imp = m - best - xi
    pos = s > 1e-12
    safe_s = np.where(pos, s, 1.0)
    z = imp / safe_s
    ei = imp * ndtr(z) + safe_s * _INV_SQRT_2PI * np.exp(-0.5 * z * z)
    return np.where(pos, np.maximum(ei, 0.0), np.maximum(imp, 0.0))


_H_Z0, _H_DZ, _H_N = -10.0, 0.005, 4000  # grid z_i = -10 + i dz, i = 0..N (z_N = 10)
_H_ZMAX = _H_Z0 + _H_N * _H_DZ


def _h_table() -> np.ndarray:
    z = _H_Z0 + _H_DZ * np.arange(1, _H_N + 1)  # entry i: h at the grid point above [z_i, z_i+1)
    h = z * ndtr(z) + _INV_SQRT_2PI * np.exp(-0.5 * z * z)  # EI of N(z, 1) over 0
    return h * (1.0 + 1e-12) + 1e-300


_H_TABLE = _h_table()


def expected_improvement_bound(mean: np.ndarray, std: np.ndarray, best: float, xi: float = 0.0) -> np.ndarray:
    """An upper bound of ``expected_improvement(mean, s, best, xi)`` over every ``s <= std`` (``std > 0``,
    finite means), cheaper than EI itself (a table instead of ``ndtr`` and ``exp``): ``EI = std h(z)``
    with ``z = (mean - best - xi) / std`` and ``h(z) = z Phi(z) + phi(z)``, which grows with ``z``
    (``h' = Phi``; EI grows with the std), so ``h`` at the grid point above ``z`` (step 0.005, over
    [-10, 10]) bounds it (by at most ``0.005 std`` too much); past the grid ``h(z) <= h(10) + z - 10``
    (``h' <= 1``), before it ``h(z) <= h(-10 + 0.005)``. For ``SparGP.argmax_score``; rounding is left
    to its slack."""
    s = np.asarray(std, dtype=np.float64)
    imp = np.asarray(mean, dtype=np.float64) - (best + xi)
    t = imp / s
    t -= _H_Z0
    t *= 1.0 / _H_DZ
    np.clip(t, 0.0, _H_N - 1, out=t)
    ub = _H_TABLE.take(t.astype(np.intp))
    ub *= s
    over = s * -_H_ZMAX
    over += imp
    np.maximum(over, 0.0, out=over)
    ub += over
    return ub


def ucb(mean: np.ndarray, std: np.ndarray, beta: float) -> np.ndarray:
    """Upper confidence bound ``mean + beta * std``."""
    return np.asarray(mean, dtype=np.float64) + beta * np.asarray(std, dtype=np.float64)


def _beta_label(beta: float) -> str:
    text = f"{beta:g}"
    return text if "." in text or "e" in text else f"{beta:.1f}"


@dataclass(frozen=True)
class AcquisitionSpec:
    """A parsed acquisition: ``kind`` "EI" or "UCB" (with ``beta``); ``name`` as logged ("EI", "UCB-0.5")."""

    kind: Literal["EI", "UCB"]
    beta: float = 0.0

    @property
    def name(self) -> str:
        return "EI" if self.kind == "EI" else f"UCB-{_beta_label(self.beta)}"

    def __call__(self, mean: np.ndarray, std: np.ndarray, best: float) -> np.ndarray:
        if self.kind == "EI":
            return expected_improvement(mean, std, best)
        return ucb(mean, std, self.beta)


def parse_acquisition(name: str, beta: float = 1.0) -> AcquisitionSpec:
    """Parse ``"EI"``, ``"UCB"`` (uses ``beta``) or ``"UCB-<beta>"`` (e.g. ``"UCB-0.5"``), case-insensitive."""
    text = name.strip().upper()
    if text == "EI":
        return AcquisitionSpec("EI")
    m = re.fullmatch(r"UCB(?:[-_ ]?([0-9]*\.?[0-9]+))?", text)
    if m is None:
        raise AcquisitionError(
            f"unknown acquisition {name!r}; use 'EI', 'UCB' or 'UCB-<beta>' such as 'UCB-0.5'"
        )
    b = float(m.group(1)) if m.group(1) is not None else float(beta)
    if not (np.isfinite(b) and b >= 0):
        raise AcquisitionError(f"UCB beta must be >= 0, got {b}")
    return AcquisitionSpec("UCB", b)


def argmax_masked(values: np.ndarray, valid: np.ndarray) -> int:
    """Index of the largest ``values[i]`` with ``valid[i]``; lowest index on ties; -1 if none is valid."""
    if not np.any(valid):
        return -1
    v = np.where(valid, values, -np.inf)
    return int(np.argmax(v))

"""Search policies that choose where to press the stethoscope next (paper Algorithm 1, and beyond).

A policy is driven step by step by the exam machine: ``next()`` proposes a ``Selection``; the robot
presses and records (or fails to reach the point); the machine calls ``observe(selection, quality)``
(or ``skip(selection, reason)``), which returns the regions that ended at that step.

Policies (``make_policy(kind=...)``):

* ``"bo"``: Algorithm 1. One ``SparGP`` per structure/side shared by all its regions; regions in
  sequence; in each, the argmax of the acquisition over the region's unobserved candidates; each point
  observed at most once (across regions too: regions overlap); a region ends when a reading reaches
  ``threshold`` (if ``early_stop``), after ``n_max`` readings, or when it has no candidate left.
* ``"ro"``: registration only (paper's RO baseline): one press per region at the candidate nearest the
  registered landmark (the next nearest if that one is skipped). A SparGP is still fitted so that the
  maps and theta can be drawn.
* ``"bo-revisit"`` (paper's future work): the regions are visited in passes. In the first pass each
  region gets one reading; a region whose reading is poor (below ``threshold``; with ``early_stop``
  a good one ends it as "adequate") is *left for later* and revisited, one reading per visit,
  round-robin, while its own budget ``n_max`` remains. Every region ends with the same per-region
  budget as ``"bo"``; what changes is that theta is learned from all regions before any region
  spends its last readings.
* ``"bo-ebp"``: Algorithm 1's order with a better last pick (see ``BestOfPicksSelector``): the final
  reading of each region maximises the expected quality of the region's best reading (EBP) under a
  discrete posterior of theta, instead of the EI/UCB value (which keeps exploring on the last reading).
* ``"bo-plus"``: both, ``"bo-revisit"``'s order and ``"bo-ebp"``'s last pick.

Measured on the Table I protocol (``benchmarks/bench_table1.py``, 50 runs, seed 0, budget 3, SPAR,
oracle 0.75): EI  bo 0.557, bo-revisit 0.604, bo-ebp 0.605, bo-plus 0.686 (91.5 % of the oracle);
UCB-0.5  bo 0.610, bo-revisit 0.665, bo-ebp 0.618, bo-plus 0.695.

Every decision carries what the event log needs: the chosen index, acquisition name and value,
theta, and (``posterior()``) the mean and std over all candidates for the maps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from auscultate.planning.acquisition import (
    AcquisitionSpec,
    argmax_masked,
    expected_improvement_bound,
    parse_acquisition,
)
from auscultate.planning.prior import PriorMap
from auscultate.planning.spargp import PriorMode, SparGP
from auscultate.planning.types import CandidateSet, Region

__all__ = [
    "BOPolicy",
    "EndReason",
    "PolicyError",
    "PolicyKind",
    "RegionEnd",
    "ROPolicy",
    "SearchPolicy",
    "Selection",
    "make_policy",
]

EndReason = Literal["adequate", "budget", "exhausted", "left_for_later", "revisit_budget"]
PolicyKind = Literal["bo", "ro", "bo-revisit", "bo-ebp", "bo-plus"]


class PolicyError(ValueError):
    """Bad policy configuration, or a call out of protocol (observing a point that was not proposed)."""


@dataclass(frozen=True)
class Selection:
    """A proposed press: region, candidate index, acquisition name/value and theta at decision time."""

    region: str  # Region.name
    index: int  # index into the CandidateSet
    acquisition: str  # "EI", "UCB-0.5", "RO", ...
    value: float  # acquisition value at the chosen point
    theta: tuple[float, float, float]


@dataclass(frozen=True)
class RegionEnd:
    """A region finished (or was left for later): why, its best reading so far and how many readings."""

    region: str
    reason: EndReason
    best_index: int | None
    best_quality: float | None
    attempts: int


class SearchPolicy(Protocol):
    """What the exam machine drives: propose, then observe or skip, until ``next()`` is None."""

    name: str

    def next(self) -> Selection | None: ...

    def observe(self, selection: Selection, quality: float) -> list[RegionEnd]: ...

    def skip(self, selection: Selection, reason: str) -> list[RegionEnd]: ...

    def posterior(self) -> tuple[np.ndarray, np.ndarray]: ...

    @property
    def theta(self) -> tuple[float, float, float]: ...


@dataclass
class _RegionState:
    region: Region
    indices: np.ndarray
    xy: np.ndarray
    attempts: int = 0
    skips: int = 0
    best_quality: float | None = None
    best_index: int | None = None
    final: bool = False
    skipped: list[tuple[int, str]] = field(default_factory=list)


class _PolicyBase:
    """Shared bookkeeping: observed/invalid mask, per-region attempts and best readings, the GP."""

    name: str = "base"

    def __init__(
        self,
        cands: CandidateSet,
        regions: Sequence[Region],
        gp: SparGP,
        *,
        n_max: int,
        threshold: float,
        early_stop: bool,
    ) -> None:
        if len(regions) == 0:
            raise PolicyError("no regions to search; pass the regions of one structure/side")
        if n_max < 1:
            raise PolicyError(f"n_max (readings per region) must be >= 1, got {n_max}")
        xy = np.asarray(cands.xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] == 0:
            raise PolicyError(f"CandidateSet.xy must have shape (N, 2) with N >= 1, got {xy.shape}")
        names = [r.name for r in regions]
        if len(set(names)) != len(names):
            raise PolicyError(f"region names must be unique, got {names}")
        self._cands = cands
        self._xy = xy
        self._gp = gp
        self.n_max = int(n_max)
        self.threshold = float(threshold)
        self.early_stop = bool(early_stop)
        self._used = np.zeros(xy.shape[0], dtype=bool)
        self._regions: list[_RegionState] = []
        for r in regions:
            idx = np.asarray(r.indices, dtype=np.int64).reshape(-1)
            if idx.size == 0:
                raise PolicyError(f"region {r.name!r} has no candidate points; widen R or re-register")
            if idx.min() < 0 or idx.max() >= xy.shape[0]:
                raise PolicyError(
                    f"region {r.name!r} has indices outside the CandidateSet (0..{xy.shape[0] - 1})"
                )
            idx = np.unique(idx)  # sorted: ties in the argmax go to the lowest candidate index
            self._regions.append(_RegionState(r, idx, xy[idx]))
        self._by_name = {s.region.name: i for i, s in enumerate(self._regions)}
        self._pending: Selection | None = None
        self._pending_region: int = -1
        self.history: list[tuple[Selection, float | None]] = []

    # ------------------------------------------------------------------ protocol helpers
    @property
    def theta(self) -> tuple[float, float, float]:
        t = self._gp.theta
        return (float(t[0]), float(t[1]), float(t[2]))

    @property
    def gp(self) -> SparGP:
        return self._gp

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean ``mu_theta + mean_f`` and GP std over ALL candidates (for the maps)."""
        return self._gp.predict(self._xy)

    def observed_indices(self) -> tuple[int, ...]:
        """Candidate indices that have a reading, in the order they were read (for the maps)."""
        return tuple(sel.index for sel, q in self.history if q is not None)

    def invalid_indices(self) -> tuple[int, ...]:
        """Candidate indices that were skipped (unreachable, failed) and will not be proposed again."""
        return tuple(sel.index for sel, q in self.history if q is None)

    def best_per_region(self) -> list[float | None]:
        return [s.best_quality for s in self._regions]

    def _available(self, s: _RegionState) -> np.ndarray:
        return ~self._used[s.indices]

    def _end(self, s: _RegionState, reason: EndReason) -> RegionEnd:
        return RegionEnd(s.region.name, reason, s.best_index, s.best_quality, s.attempts)

    def _check_pending(self, selection: Selection) -> _RegionState:
        if self._pending is None or selection != self._pending:
            raise PolicyError(
                f"selection {selection.region}#{selection.index} was not the one proposed by next(); "
                "call next() and observe/skip exactly that selection"
            )
        return self._regions[self._pending_region]

    def _close_exhausted(self, ends: list[RegionEnd]) -> None:
        for s in self._regions:
            if not s.final and not np.any(self._available(s)):
                s.final = True
                ends.append(self._end(s, "exhausted"))

    def _after_reading(self, s: _RegionState, quality: float, ends: list[RegionEnd]) -> None:
        """Decide whether region ``s`` ends after a reading (subclasses add "left_for_later")."""
        if self.early_stop and quality >= self.threshold:
            s.final = True
            ends.append(self._end(s, "adequate"))
        elif s.attempts >= self.n_max:
            s.final = True
            ends.append(self._end(s, "budget"))

    def observe(self, selection: Selection, quality: float) -> list[RegionEnd]:
        """Record ``quality`` at the proposed point; returns the region(s) that ended now."""
        s = self._check_pending(selection)
        q = float(quality)
        if not np.isfinite(q):
            raise PolicyError(f"quality must be a finite number, got {quality}")
        idx = selection.index
        self._gp.observe(self._xy[idx], q)
        self._used[idx] = True
        s.attempts += 1
        if s.best_quality is None or q > s.best_quality:
            s.best_quality, s.best_index = q, idx
        self.history.append((selection, q))
        self._pending = None
        ends: list[RegionEnd] = []
        self._after_reading(s, q, ends)
        self._close_exhausted(ends)
        return ends

    def skip(self, selection: Selection, reason: str) -> list[RegionEnd]:
        """The proposed point could not be pressed (unreachable, fault): mark it invalid, no reading."""
        s = self._check_pending(selection)
        self._used[selection.index] = True
        s.skips += 1
        s.skipped.append((selection.index, str(reason)))
        self.history.append((selection, None))
        self._pending = None
        ends: list[RegionEnd] = []
        self._close_exhausted(ends)
        return ends

    # ------------------------------------------------------------------ subclass hooks
    def _current(self) -> int | None:
        for i, s in enumerate(self._regions):
            if not s.final:
                return i
        return None

    def _choose(self, ri: int) -> tuple[int, float, str]:
        raise NotImplementedError

    def next(self) -> Selection | None:
        """The next press, or None when every region of this structure/side is finished.

        Calling ``next()`` again before ``observe``/``skip`` returns the same selection.
        """
        if self._pending is not None:
            return self._pending
        ri = self._current()
        if ri is None:
            return None
        idx, value, acq = self._choose(ri)
        sel = Selection(self._regions[ri].region.name, int(idx), acq, float(value), self.theta)
        self._pending = sel
        self._pending_region = ri
        return sel


class BOPolicy(_PolicyBase):
    """Algorithm 1 (``revisit=False``) or the revisiting variant (``revisit=True``)."""

    def __init__(
        self,
        cands: CandidateSet,
        regions: Sequence[Region],
        gp: SparGP,
        acquisition: AcquisitionSpec,
        *,
        n_max: int,
        threshold: float,
        early_stop: bool,
        revisit: bool = False,
        best_of_picks: bool = False,
        name: str = "bo",
    ) -> None:
        super().__init__(cands, regions, gp, n_max=n_max, threshold=threshold, early_stop=early_stop)
        self.acq = acquisition
        self.revisit = bool(revisit)
        self.name = name
        self._cursor = 0  # revisit: the region visited now
        self._selector = BestOfPicksSelector(gp) if best_of_picks else None

    def _current(self) -> int | None:
        if not self.revisit:
            return super()._current()
        n = len(self._regions)
        for k in range(n):
            i = (self._cursor + k) % n
            if not self._regions[i].final:
                self._cursor = i
                return i
        return None

    def _after_reading(self, s: _RegionState, quality: float, ends: list[RegionEnd]) -> None:
        super()._after_reading(s, quality, ends)
        if self.revisit and not s.final:
            others_open = any(not o.final for o in self._regions if o is not s)
            if others_open:
                ends.append(self._end(s, "left_for_later"))
                self._cursor = (self._regions.index(s) + 1) % len(self._regions)

    def _incumbent(self, s: _RegionState) -> float:
        """``e*``: the region's best reading so far, 0 (no usable sound) before its first reading."""
        return 0.0 if s.best_quality is None else s.best_quality

    def _choose(self, ri: int) -> tuple[int, float, str]:
        s = self._regions[ri]
        valid = self._available(s)
        last_pick = s.attempts == self.n_max - 1
        if self._selector is not None and last_pick and self._gp.mode == "spar":
            vals = self._selector.expected_best(ri, s.xy, self._incumbent(s))
            acq_name = "EBP"
        elif self.acq.kind == "EI" or self.acq.beta >= 0:  # scores that do not decrease with the std
            best = self._incumbent(s)
            ub = None if self.acq.kind != "EI" else (lambda m, sd: expected_improvement_bound(m, sd, best))
            j, value = self._gp.argmax_score(s.xy, lambda m, sd: self.acq(m, sd, best), valid, ub)
            if j >= 0:  # the argmax and value of the branch below, bit for bit (SparGP.argmax_score)
                return int(s.indices[j]), value, self.acq.name
            mean, std = self._gp.predict(s.xy)
            vals = self.acq(mean, std, best)
            acq_name = self.acq.name
        else:
            mean, std = self._gp.predict(s.xy)
            vals = self.acq(mean, std, self._incumbent(s))
            acq_name = self.acq.name
        j = argmax_masked(vals, valid)
        return int(s.indices[j]), float(vals[j]), acq_name


class BestOfPicksSelector:
    """Expected best reading of a region under a discrete posterior over theta.

    A grid ``T`` of translations ``t`` (``+-n_sd`` prior sd, ``n_grid x n_grid``) carries the posterior

        w(t) ∝ N(t; t_o, Sigma_t) * max_c [ prod_i N(e_i; c mu_o(x_i - t), alpha) N(c; c_o, sigma_c^2) ]

    (the MAP's own Gaussian likelihood, variance ``alpha``, with the scale ``c`` profiled in closed form
    because ``mu_theta`` is linear in ``c``: ``c*(t) = (m.e / alpha + c_o / s_c) / (m.m / alpha + 1 / s_c)``).
    A candidate ``x`` is scored by the expected quality of the region's best reading if ``x`` is read
    next:

        EBP(x) = sum_t w(t) max(e*, c*(t) mu_o(x - t))

    i.e. the parametric part of SPAR-GP averaged over where the registration error may really be. The
    residual GP is left out on purpose: its variance (kernel variance 1, far wider than the 0-1 quality
    scale) is what makes EI/UCB explore, which a region's last reading must not do; its mean depends on
    theta and would need a refit per grid point. The readings still act through the weights ``w(t)``.
    Only used in mode "spar" (other modes fall back to the configured acquisition).
    """

    def __init__(self, gp: SparGP, n_grid: int = 25, n_sd: float = 3.0) -> None:
        self.gp = gp
        sd = np.sqrt(gp.sigma_theta[:2])
        u = np.linspace(-n_sd, n_sd, n_grid)
        tx, ty = np.meshgrid(gp.theta0[0] + u * sd[0], gp.theta0[1] + u * sd[1], indexing="ij")
        self.grid = np.column_stack([tx.ravel(), ty.ravel()])  # (G, 2)
        t = self.grid - gp.theta0[:2]
        self._log_prior_t = -0.5 * ((t * t) / gp.sigma_theta[:2]).sum(axis=1)
        self._cache: dict[int, np.ndarray] = {}  # region key -> unit maps at its candidates (G, M)
        self._obs_maps = np.empty((self.grid.shape[0], 0))  # unit maps at the readings so far (G, n)
        self._obs_x = np.empty((0, 2))

    def _unit_maps(self, xy: np.ndarray) -> np.ndarray:
        """``mu_o(x - t)`` for every grid ``t`` (rows) and point ``x`` (columns), shape (G, M)."""
        prior = self.gp.prior
        assert prior is not None
        z = (
            xy[None, :, None, :] - self.grid[:, None, None, :] - prior.centers[None, None, :, :]
        )  # (G, M, K, 2)
        d = np.sqrt((z * z).sum(axis=3))
        return (prior.amplitudes * np.exp(-d / prior.decay_m)).max(axis=2)

    def posterior(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised weights ``w(t)`` (G,) and profiled scales ``c*(t)`` (G,)."""
        gp = self.gp
        x, e = gp.x_obs, gp.e_obs
        c0, vc = gp.theta0[2], gp.sigma_theta[2]
        if x.shape[0] == 0:
            w = np.exp(self._log_prior_t - self._log_prior_t.max())
            return w / w.sum(), np.full(self.grid.shape[0], c0)
        n_have = self._obs_maps.shape[1]
        if n_have > x.shape[0] or (n_have and not np.array_equal(self._obs_x, x[:n_have])):
            n_have = 0  # the GP's readings are append-only; anything else: recompute
            self._obs_maps = np.empty((self.grid.shape[0], 0))
        if n_have < x.shape[0]:
            self._obs_maps = np.hstack([self._obs_maps, self._unit_maps(x[n_have:])])
            self._obs_x = x.copy()
        m = self._obs_maps  # (G, n)
        prec = (m * m).sum(axis=1) / gp.alpha + 1.0 / vc
        c = ((m @ e) / gp.alpha + c0 / vc) / prec
        r = e[None, :] - c[:, None] * m
        logw = self._log_prior_t - 0.5 * (r * r).sum(axis=1) / gp.alpha - 0.5 * (c - c0) ** 2 / vc
        w = np.exp(logw - logw.max())
        return w / w.sum(), c

    def expected_best(self, key: int, xy: np.ndarray, incumbent: float) -> np.ndarray:
        """``EBP`` at the points ``xy`` (M, 2) of region ``key`` (its unit maps are cached)."""
        w, c = self.posterior()
        unit = self._cache.get(key)
        if unit is None or unit.shape[1] != xy.shape[0]:
            unit = self._unit_maps(np.asarray(xy, dtype=np.float64))
            self._cache[key] = unit
        return w @ np.maximum(c[:, None] * unit, incumbent)


class ROPolicy(_PolicyBase):
    """Registration only: one press per region at the available candidate nearest its landmark."""

    name = "ro"

    def __init__(
        self, cands: CandidateSet, regions: Sequence[Region], gp: SparGP, *, threshold: float
    ) -> None:
        super().__init__(cands, regions, gp, n_max=1, threshold=threshold, early_stop=False)

    def _choose(self, ri: int) -> tuple[int, float, str]:
        s = self._regions[ri]
        d = np.linalg.norm(s.xy - np.asarray(s.region.landmark_xy, dtype=np.float64)[:2], axis=1)
        j = argmax_masked(-d, self._available(s))
        return int(s.indices[j]), float(d[j]), "RO"


def make_policy(
    kind: PolicyKind,
    cands: CandidateSet,
    regions: Sequence[Region],
    prior: PriorMap | None,
    *,
    acquisition: str = "EI",
    n_max: int = 4,
    threshold: float = 0.5,
    early_stop: bool = True,
    alpha: float = 0.0417,
    sigma_theta: Sequence[float] = (1.33e-4, 1.33e-4, 0.03),
    length_scale: float = 0.02,
    prior_mode: PriorMode | str = "spar",
    beta: float = 1.0,
) -> SearchPolicy:
    """Build a search policy for one structure/side (one shared SparGP across ``regions``).

    ``kind``: "bo" (Algorithm 1), "ro" (registration only; its ``value`` is the distance to the landmark,
    m), "bo-revisit", "bo-ebp", "bo-plus" (see the module docstring). ``acquisition``: "EI", "UCB" (with ``beta``)
    or "UCB-<beta>". ``alpha``: observation noise *variance*. ``sigma_theta``: diag of Sigma (variances).
    ``prior_mode``: "spar", "fixed" or "zero".
    """
    if kind not in ("bo", "ro", "bo-revisit", "bo-ebp", "bo-plus"):
        raise PolicyError(
            f"unknown policy kind {kind!r}; use 'bo', 'ro', 'bo-revisit', 'bo-ebp' or 'bo-plus'"
        )
    if prior_mode not in ("spar", "fixed", "zero"):
        raise PolicyError(f"prior_mode must be 'spar', 'fixed' or 'zero', got {prior_mode!r}")
    mode: PriorMode = prior_mode  # type: ignore[assignment]
    gp = SparGP(
        prior if mode != "zero" else None,
        mode,
        sigma_theta=sigma_theta,
        alpha=alpha,
        length_scale=length_scale,
    )
    if kind == "ro":
        return ROPolicy(cands, regions, gp, threshold=threshold)
    spec = parse_acquisition(acquisition, beta)
    return BOPolicy(
        cands,
        regions,
        gp,
        spec,
        n_max=n_max,
        threshold=threshold,
        early_stop=early_stop,
        revisit=kind in ("bo-revisit", "bo-plus"),
        best_of_picks=kind in ("bo-ebp", "bo-plus"),
        name=kind,
    )

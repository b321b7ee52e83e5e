"""What every arm driver checks in a request, and how it shortens a press trace.

The simulated arm (:mod:`auscultate.adapters.sim.arm`) and the UR driver (:mod:`auscultate.adapters.ur`)
refuse a request whose numbers are unusable with ``DeviceFault(kind="invalid_request")``:

    speed = positive("speed", req.speed, 0.25)      # finite, in (0, 0.25]
    d = unit("direction", req.direction)           # 3 finite numbers, norm within 5 % of 1, normalised

:func:`block_means` keeps a press trace within the protocol's sample count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from auscultate.adapters.contracts import DeviceFault
from auscultate.logs.messages import PressRequest

__all__ = ["arm_fault", "block_means", "positive", "unit"]


def arm_fault(detail: str, kind: str) -> DeviceFault:
    return DeviceFault("arm", detail, kind=kind)


def positive(name: str, v: float, hi: float) -> float:
    """``v`` as a float when it is a finite number in (0, hi], else an ``invalid_request`` fault."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not (0.0 < v <= hi):
        raise arm_fault(f"{name}={v!r} must be in (0, {hi}]", "invalid_request")
    return float(v)


def unit(name: str, v: Sequence[float]) -> np.ndarray:
    """``v`` normalised when it is 3 finite numbers of norm 1 (within 5 %), else an ``invalid_request`` fault."""
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise arm_fault(f"{name} must be 3 finite numbers", "invalid_request")
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > 0.05:
        raise arm_fault(f"{name} has norm {n:.3f}; give a unit vector", "invalid_request")
    return a / n


@dataclass(frozen=True)
class PressArgs:
    """A press request's numbers, checked (:func:`press_args`)."""

    direction: np.ndarray  # unit vector
    speed: float
    force_target: float
    force_limit: float
    max_travel: float
    hold_s: float


def press_args(req: PressRequest) -> PressArgs:
    """The checked numbers of a press request, the same for every arm: an ``invalid_request`` fault names
    the first one out of range."""
    d = unit("direction", req.direction)
    speed = positive("speed", req.speed, 0.25)
    f_target = positive("force_target", req.force_target, 100.0)
    f_limit = positive("force_limit", req.force_limit, 200.0)
    max_travel = positive("max_travel", req.max_travel, 0.5)
    hold_s = float(req.hold_s)
    if not (math.isfinite(hold_s) and 0.0 <= hold_s <= 60.0):
        raise arm_fault(f"hold_s={req.hold_s!r} must be in [0, 60]", "invalid_request")
    return PressArgs(d, speed, f_target, f_limit, max_travel, hold_s)


def block_means(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` itself when it has at most ``n`` samples, else the means of blocks of ``ceil(len / n)`` samples
    (the last, shorter block too): at most ``n`` samples, the averaging being the anti-alias filter."""
    if len(a) <= n:
        return a
    k = math.ceil(len(a) / n)
    m = len(a) // k * k
    head = a[:m].reshape(-1, k).mean(axis=1)
    return np.concatenate([head, [a[m:].mean()]]) if m < len(a) else head

"""The dry run (``auscultate exam --dry-run``): the whole exam of a new cell, never touching the patient.

Everything runs as in an exam (home, scans, registration, review, planning, the first location of each
region chosen by the policy, the approach) except that:

* every approach stops at a standoff, :data:`STANDOFF_M` off the skin along the surface normal (the
  protocol's ``motion.approach_distance_m`` set to it), at :data:`SPEED_FACTOR` of the protocol's speeds;
* nothing presses and nothing records: the exam's Press handler, told ``dry_run``, goes on as for a
  press without contact (no ``press`` is sent to the arm, no ``record`` to the stethoscope);
* each region is approached until one approach reaches its standoff (:class:`DryRunPolicy`), then the
  region ends; an approach the arm or the device server refuses is skipped as in an exam.

It is logged as such: the protocol config in the log's metadata is the dry run's (standoff and speeds),
``exam.dry_run = "true"`` in the metadata, a note at the start, and one ``AttemptSkipped`` per approach
whose reason says the dry run stopped there.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from auscultate.statemachine.config import ExamConfig

__all__ = ["SPEED_FACTOR", "STANDOFF_M", "DryRunPolicy", "dry_run_components", "dry_run_config"]

#: how far off the skin every dry-run approach stops (m)
STANDOFF_M = 0.05
#: the dry run's share of the protocol's linear and angular speeds
SPEED_FACTOR = 0.5
REASON = f"dry run: stopped {STANDOFF_M * 100:.0f} cm off the skin, no press, no recording"


def dry_run_config(cfg: ExamConfig) -> ExamConfig:
    """``cfg`` with the approach at the standoff and the speeds reduced (the safety limits unchanged)."""
    mc = cfg.motion
    motion = dataclasses.replace(
        mc, approach_distance_m=STANDOFF_M, v_max=mc.v_max * SPEED_FACTOR, w_max=mc.w_max * SPEED_FACTOR
    )
    return dataclasses.replace(cfg, motion=motion)


class DryRunPolicy:
    """Wraps the exam's search policy: once an approach in a region reached its standoff, the region ends
    (its other candidates are skipped without moving). Everything else is the inner policy's."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", "policy")
        self._stash: Any = None

    def next(self) -> Any:
        if self._stash is not None:
            s, self._stash = self._stash, None
            return s
        return self.inner.next()

    def observe(self, selection: Any, quality: float) -> list[Any]:
        raise RuntimeError("a dry run records nothing, so it observes nothing")

    def skip(self, selection: Any, reason: str) -> list[Any]:
        ends = list(self.inner.skip(selection, reason))
        if reason != REASON:  # the approach itself failed (refused, unreachable): the region goes on
            return ends
        while not any(e.region == selection.region for e in ends):
            nxt = self.inner.next()
            if nxt is None:
                break
            if nxt.region != selection.region:
                self._stash = nxt  # the next region's first proposal: approached next
                break
            ends += self.inner.skip(nxt, "dry run: one approach per region")
        return ends

    def __getattr__(self, name: str) -> Any:  # posterior, theta, observed_indices, ...
        return getattr(self.inner, name)


def dry_run_components(comp: Any) -> Any:
    """``comp`` (the exam's :class:`~auscultate.statemachine.exam.Components`) with its policies wrapped."""
    make = comp.make_policy

    def make_policy(*args: Any, **kw: Any) -> DryRunPolicy:
        return DryRunPolicy(make(*args, **kw))

    return dataclasses.replace(comp, make_policy=make_policy)

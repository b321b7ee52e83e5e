"""A scripted operator for simulated (unattended) exams and tests.

It watches the exam's status (``show(status)``, a dict with at least ``"state"`` and ``"phase"`` such as
``"front:heart"``) and answers through ``poll()`` (never blocking):

* every time the exam enters ``Review``, one :class:`ReviewDecision` for the side of the current phase
  (``review="accept"`` by default; ``"reject"`` or ``"manual"`` with ``manual_landmarks`` to script the
  other outcomes, or a list to script successive reviews);
* every time the exam enters ``Approach`` with ``confirm_presses=True``, one :class:`ConfirmPress`
  (``step`` autonomy);
* an :class:`AbortRequest` the first time the exam is in ``abort_at_state`` or the clock passes
  ``abort_at_time_s`` (simulated seconds), and a pause/resume pair at ``pause_at_state`` (resuming on the
  next poll after ``pause_for_s`` of clock time).

It reads time only from the clock it is given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

from auscultate.adapters.contracts import Clock, Operator, OperatorInput
from auscultate.logs.messages import AbortRequest, ConfirmPress, PauseRequest, ReviewDecision
from auscultate.logs.vocabulary import Phase, Side

__all__ = ["ScriptedOperator"]

Decision = Literal["accept", "reject", "manual"]


@dataclass
class ScriptedOperator(Operator):
    """See the module docstring."""

    clock: Clock | None = None
    review: Decision | Sequence[Decision] = "accept"
    manual_landmarks: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    confirm_presses: bool = True
    abort_at_state: str | None = None
    abort_at_time_s: float | None = None
    abort_reason: str = "scripted abort"
    pause_at_state: str | None = None
    pause_for_s: float = 1.0
    name: str = "scripted-operator"
    shown: list[dict[str, object]] = field(default_factory=list)
    _queue: list[OperatorInput] = field(default_factory=list)
    _last_state: str = ""
    _reviews: int = 0
    _aborted: bool = False
    _paused_at_ns: int | None = None
    _paused_once: bool = False

    @property
    def device_id(self) -> str:
        return self.name

    def _now_s(self) -> float | None:
        return None if self.clock is None else self.clock.now_ns() * 1e-9

    def show(self, status: dict[str, object]) -> None:
        self.shown.append(dict(status))
        state = str(status.get("state", ""))
        entered = state != self._last_state
        self._last_state = state
        if not entered:
            return
        if state == "Review":
            phase = status.get("phase")
            side: Side = Phase.parse(phase).side if isinstance(phase, str) and phase else "front"
            if isinstance(self.review, str):
                dec: Decision = self.review
            else:
                seq = list(self.review)
                dec = seq[min(self._reviews, len(seq) - 1)] if seq else "accept"
            self._reviews += 1
            lms = dict(self.manual_landmarks) if dec == "manual" else {}
            self._queue.append(ReviewDecision(side=side, decision=dec, landmarks=lms, operator=self.name))
        if state == "Approach" and self.confirm_presses:
            self._queue.append(ConfirmPress(accept=True, operator=self.name))
        if self.abort_at_state is not None and state == self.abort_at_state and not self._aborted:
            self._aborted = True
            self._queue.append(AbortRequest(reason=f"{self.abort_reason} in {state}", operator=self.name))
        if self.pause_at_state is not None and state == self.pause_at_state and not self._paused_once:
            self._paused_once = True
            self._paused_at_ns = self.clock.now_ns() if self.clock is not None else 0
            self._queue.append(PauseRequest(paused=True, operator=self.name))

    def poll(self) -> list[OperatorInput]:
        now = self._now_s()
        if (
            self.abort_at_time_s is not None
            and not self._aborted
            and now is not None
            and now >= self.abort_at_time_s
        ):
            self._aborted = True
            self._queue.append(
                AbortRequest(reason=f"{self.abort_reason} at t={now:.1f} s", operator=self.name)
            )
        if self._paused_at_ns is not None:
            elapsed = (
                (self.clock.now_ns() - self._paused_at_ns) * 1e-9
                if self.clock is not None
                else self.pause_for_s
            )
            if elapsed >= self.pause_for_s:
                self._paused_at_ns = None
                self._queue.append(PauseRequest(paused=False, operator=self.name))
        out, self._queue = self._queue, []
        return out

"""The exam machine: explicit states and transitions, built with ``transitions``.

``Idle → Scan → Register → Review → Plan → (per structure and region: SelectLocation → Approach →
Press → Record → Estimate → Retract → Update) → Done``, and ``Abort`` from every state.

Triggers are queued (``queued=True``): a trigger fired from inside a callback runs after the current
transition completes, on the same thread. The trigger methods are declared on :class:`ExamModel`
(``model_override=True``) so type checkers see them. An invalid trigger raises
:class:`InvalidTrigger` (and the exam logs it).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from transitions import EventData, Machine, MachineError

from auscultate.logs.vocabulary import TERMINAL as TERMINAL_STATES
from auscultate.logs.vocabulary import State

logging.getLogger("transitions.core").setLevel(logging.ERROR)  # model_override skips are by design

#: the machine's states (plain strings, in the order of :class:`~auscultate.logs.vocabulary.State`)
STATES: tuple[str, ...] = tuple(s.value for s in State)
TERMINAL: frozenset[str] = frozenset(s.value for s in TERMINAL_STATES)

#: (trigger, source, dest)
TRANSITIONS: tuple[tuple[str, str, str], ...] = (
    ("start", "Idle", "Scan"),
    ("scanned", "Scan", "Register"),
    ("registered", "Register", "Review"),
    ("accept", "Review", "Plan"),
    ("reject", "Review", "Scan"),
    ("planned", "Plan", "SelectLocation"),
    ("select", "SelectLocation", "Approach"),
    ("next_structure", "SelectLocation", "Plan"),
    ("next_side", "SelectLocation", "Scan"),
    ("finish", "SelectLocation", "Done"),
    ("approached", "Approach", "Press"),
    ("skip", "Approach", "SelectLocation"),
    ("pressed", "Press", "Record"),
    ("no_contact", "Press", "Retract"),
    ("recorded", "Record", "Estimate"),
    ("rerecord", "Estimate", "Record"),
    ("estimated", "Estimate", "Retract"),
    ("retracted", "Retract", "Update"),
    ("updated", "Update", "SelectLocation"),
)
TRIGGERS: tuple[str, ...] = tuple(dict.fromkeys(t for t, _, _ in TRANSITIONS)) + ("abort",)


class InvalidTrigger(RuntimeError):
    """A trigger was fired in a state that has no transition for it."""

    def __init__(self, trigger: str, state: str, detail: str) -> None:
        super().__init__(f"trigger {trigger!r} is not valid in state {state!r}: {detail}")
        self.trigger = trigger
        self.state = state


class ExamModel:
    """The model the machine drives. Trigger methods are declared here; ``transitions`` binds them."""

    state: str = "Idle"

    # ---- declared triggers (bound by transitions; these bodies never run) -----------------------
    def start(self) -> bool: raise NotImplementedError  # noqa: E704
    def scanned(self) -> bool: raise NotImplementedError  # noqa: E704
    def registered(self) -> bool: raise NotImplementedError  # noqa: E704
    def accept(self) -> bool: raise NotImplementedError  # noqa: E704
    def reject(self) -> bool: raise NotImplementedError  # noqa: E704
    def planned(self) -> bool: raise NotImplementedError  # noqa: E704
    def select(self) -> bool: raise NotImplementedError  # noqa: E704
    def next_structure(self) -> bool: raise NotImplementedError  # noqa: E704
    def next_side(self) -> bool: raise NotImplementedError  # noqa: E704
    def finish(self) -> bool: raise NotImplementedError  # noqa: E704
    def approached(self) -> bool: raise NotImplementedError  # noqa: E704
    def skip(self) -> bool: raise NotImplementedError  # noqa: E704
    def pressed(self) -> bool: raise NotImplementedError  # noqa: E704
    def no_contact(self) -> bool: raise NotImplementedError  # noqa: E704
    def recorded(self) -> bool: raise NotImplementedError  # noqa: E704
    def rerecord(self) -> bool: raise NotImplementedError  # noqa: E704
    def estimated(self) -> bool: raise NotImplementedError  # noqa: E704
    def retracted(self) -> bool: raise NotImplementedError  # noqa: E704
    def updated(self) -> bool: raise NotImplementedError  # noqa: E704
    def abort(self) -> bool: raise NotImplementedError  # noqa: E704


class ExamMachine:
    """Wraps a ``transitions.Machine`` around an :class:`ExamModel`; reports each transition once."""

    def __init__(self, model: ExamModel, on_transition: Callable[[str, str, str], None]) -> None:
        self.model = model
        self._on_transition = on_transition
        self.machine = Machine(
            model=model,
            states=list(STATES),
            transitions=[{"trigger": t, "source": s, "dest": d} for t, s, d in TRANSITIONS]
            + [{"trigger": "abort", "source": [s for s in STATES if s not in TERMINAL], "dest": "Abort"}],
            initial="Idle",
            queued=True,
            auto_transitions=False,
            ignore_invalid_triggers=False,
            send_event=True,
            after_state_change=self._after,
            model_override=True,
        )

    def _after(self, event: EventData) -> None:
        assert event.transition is not None
        self._on_transition(event.event.name, event.transition.source, event.transition.dest or event.transition.source)

    @property
    def state(self) -> str:
        return self.model.state

    def fire(self, trigger: str) -> None:
        """Fire ``trigger``; raise :class:`InvalidTrigger` if the current state has no such transition."""
        if trigger not in TRIGGERS:
            raise InvalidTrigger(trigger, self.state, "no such trigger")
        state = self.state
        try:
            getattr(self.model, trigger)()
        except MachineError as e:
            raise InvalidTrigger(trigger, state, str(e.value)) from None

    def may(self, trigger: str) -> bool:
        return any(t == trigger and s == self.state for t, s, _ in TRANSITIONS) or (
            trigger == "abort" and self.state not in TERMINAL
        )


def definition() -> dict[str, Any]:
    """The machine definition written into the log's metadata."""
    return {
        "states": list(STATES),
        "terminal": sorted(TERMINAL),
        "transitions": [list(t) for t in TRANSITIONS] + [["abort", "*", "Abort"]],
    }


def mermaid() -> str:
    """The machine as a Mermaid ``stateDiagram-v2`` (rendered in the docs)."""
    lines = ["stateDiagram-v2", "    [*] --> Idle"]
    for t, s, d in TRANSITIONS:
        lines.append(f"    {s} --> {d}: {t}")
    lines.append("    note right of Abort: abort from every state (retract, home, close the log)")
    lines += ["    Done --> [*]", "    Abort --> [*]"]
    return "\n".join(lines)

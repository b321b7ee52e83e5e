"""The exam machine: explicit states and transitions, built with ``transitions``.

``Idle → Scan → Register → Review → Plan → (per structure and region: SelectLocation → Approach →
Press → Record → Estimate → Retract → Update) → Done``, and ``Abort`` from every state.

The states are :class:`~auscultate.logs.vocabulary.State`; the wiring is one table,
:data:`TRANSITIONS`. A state's handler (in :mod:`auscultate.statemachine.exam`) returns its outcome, a
:data:`Trigger`, and the exam loop fires it: as in SMACH or FlexBE, a state does its work and names the
outcome, the table says where it leads. Firing goes through ``transitions``' own ``trigger``
(``may_trigger`` says whether a trigger is valid now); an invalid trigger raises
:class:`InvalidTrigger` (and the exam logs it). Triggers are queued (``queued=True``): one fired from
inside a callback runs after the current transition completes, on the same thread. :func:`mermaid`
draws the table with ``transitions``' mermaid engine.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Literal, get_args

from transitions import EventData, Machine, MachineError

from auscultate.logs.vocabulary import TERMINAL as TERMINAL_STATES
from auscultate.logs.vocabulary import State

logging.getLogger("transitions.core").setLevel(logging.ERROR)  # model_override skips are by design

#: the machine's states (plain strings, in the order of :class:`~auscultate.logs.vocabulary.State`)
STATES: tuple[str, ...] = tuple(s.value for s in State)
TERMINAL: frozenset[str] = frozenset(s.value for s in TERMINAL_STATES)

#: The triggers: the outcomes a state's handler returns, and ``abort``.
Trigger = Literal[
    "start",
    "scanned",
    "registered",
    "accept",
    "reject",
    "planned",
    "select",
    "next_structure",
    "next_side",
    "finish",
    "approached",
    "skip",
    "pressed",
    "no_contact",
    "recorded",
    "rerecord",
    "estimated",
    "retracted",
    "updated",
    "abort",
]
TRIGGERS: tuple[Trigger, ...] = get_args(Trigger)

#: The machine's table (trigger, source, dest): where each outcome of a state leads. ``abort`` goes from
#: every state but the terminal ones to ``Abort``.
TRANSITIONS: tuple[tuple[Trigger, State, State], ...] = (
    ("start", State.Idle, State.Scan),
    ("scanned", State.Scan, State.Register),
    ("registered", State.Register, State.Review),
    ("accept", State.Review, State.Plan),
    ("reject", State.Review, State.Scan),
    ("planned", State.Plan, State.SelectLocation),
    ("select", State.SelectLocation, State.Approach),
    ("next_structure", State.SelectLocation, State.Plan),
    ("next_side", State.SelectLocation, State.Scan),
    ("finish", State.SelectLocation, State.Done),
    ("approached", State.Approach, State.Press),
    ("skip", State.Approach, State.SelectLocation),
    ("pressed", State.Press, State.Record),
    ("no_contact", State.Press, State.Retract),
    ("recorded", State.Record, State.Estimate),
    ("rerecord", State.Estimate, State.Record),
    ("estimated", State.Estimate, State.Retract),
    ("retracted", State.Retract, State.Update),
    ("updated", State.Update, State.SelectLocation),
)


class InvalidTrigger(RuntimeError):
    """A trigger was fired in a state that has no transition for it."""

    def __init__(self, trigger: str, state: str, detail: str) -> None:
        super().__init__(f"trigger {trigger!r} is not valid in state {state!r}: {detail}")
        self.trigger = trigger
        self.state = state


class ExamModel:
    """The model the machine drives. ``transitions`` binds ``trigger`` and ``may_trigger`` (declared here
    so that type checkers see them, ``model_override=True``); it binds nothing else to the model."""

    state: str = State.Idle.value

    def trigger(self, name: Trigger) -> bool:  # bound by transitions: this body never runs
        raise NotImplementedError

    def may_trigger(self, name: Trigger) -> bool:  # bound by transitions: this body never runs
        raise NotImplementedError


def _machine_args() -> dict[str, Any]:
    """The states, the table and the initial state, as ``transitions`` takes them (plain strings)."""
    return {
        "states": list(STATES),
        "transitions": [{"trigger": t, "source": s.value, "dest": d.value} for t, s, d in TRANSITIONS]
        + [{"trigger": "abort", "source": [s for s in STATES if s not in TERMINAL], "dest": State.Abort.value}],
        "initial": State.Idle.value,
        "auto_transitions": False,
    }


class ExamMachine:
    """Wraps a ``transitions.Machine`` around an :class:`ExamModel`; reports each transition once."""

    def __init__(self, model: ExamModel, on_transition: Callable[[str, str, str], None]) -> None:
        self.model = model
        self._on_transition = on_transition
        self.machine = Machine(
            model=model,
            **_machine_args(),
            queued=True,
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

    def fire(self, trigger: Trigger) -> None:
        """Fire ``trigger``; raise :class:`InvalidTrigger` if the current state has no such transition."""
        if trigger not in TRIGGERS:
            raise InvalidTrigger(trigger, self.state, "no such trigger")
        state = self.state
        try:
            self.model.trigger(trigger)
        except MachineError as e:
            raise InvalidTrigger(trigger, state, str(e.value)) from None


def definition() -> dict[str, Any]:
    """The machine definition written into the log's metadata."""
    return {
        "states": list(STATES),
        "terminal": sorted(TERMINAL),
        "transitions": [[t, s.value, d.value] for t, s, d in TRANSITIONS] + [["abort", "*", "Abort"]],
    }


def mermaid() -> str:
    """The machine as a Mermaid ``stateDiagram-v2``, drawn by ``transitions``' mermaid engine from the
    same table (in the README and in each log's metadata), without the engine's styling lines."""
    from transitions.extensions import GraphMachine

    # the engine writes the title line verbatim between the front-matter fences
    g = GraphMachine(**_machine_args(), graph_engine="mermaid", title="title: auscultate exam machine")
    lines = str(g.get_graph().draw(None)).splitlines()
    return "\n".join(ln for ln in lines if ln.strip() and not _styling(ln.strip()))


def _styling(line: str) -> bool:
    """A line of the mermaid engine's that only styles (``classDef``, ``Class``) or names a state as
    itself (``state "Scan" as Scan``, which Mermaid infers from the edges)."""
    if line.startswith(("classDef ", "Class ")):
        return True
    parts = line.split()
    return len(parts) == 4 and parts[0] == "state" and parts[1] == f'"{parts[3]}"' and parts[2] == "as"

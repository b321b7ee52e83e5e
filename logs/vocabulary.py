"""The exam's vocabulary, defined once: the sides of the body, the structures, a phase of the exam and
the machine's states.

The messages (and so the codec's type hints and JSON schemas), the machine, the planning, the
simulation, the fault injector and the views all import these names from here. ``Side`` and
``Structure`` are ``Literal`` aliases (a message field ``side: Side`` is a JSON string enum).
``Phase.parse("front:heart")`` reads the ``side:structure`` text of the exam plan (``ExamConfig.phases``,
``exam.started``'s plan, a transition's ``phase``); ``str(phase)`` writes it back.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Literal, TypeGuard, get_args

Side = Literal["front", "back"]
Structure = Literal["heart", "lung"]

SIDES: tuple[Side, ...] = get_args(Side)
STRUCTURES: tuple[Structure, ...] = get_args(Structure)


def is_side(text: object) -> TypeGuard[Side]:
    return text in SIDES


def is_structure(text: object) -> TypeGuard[Structure]:
    return text in STRUCTURES


@dataclass(frozen=True)
class Phase:
    """One phase of the exam: one structure auscultated on one side of the body."""

    side: Side
    structure: Structure

    @classmethod
    def parse(cls, text: str) -> Phase:
        """``"front:heart"`` -> ``Phase("front", "heart")``; raises ``ValueError`` on anything else."""
        side, sep, structure = str(text).partition(":")
        if not (sep and is_side(side) and is_structure(structure)):
            raise ValueError(
                f"phase {text!r} is not side:structure (side one of {', '.join(SIDES)}, "
                f"structure one of {', '.join(STRUCTURES)})"
            )
        return cls(side, structure)

    def __str__(self) -> str:
        return f"{self.side}:{self.structure}"


class State(StrEnum):
    """The exam machine's states, in the order of an exam (``auscultate.statemachine.machine`` builds
    the machine from them). Members are strings: ``State.Scan == "Scan"``."""

    Idle = "Idle"
    Scan = "Scan"
    Register = "Register"
    Review = "Review"
    Plan = "Plan"
    SelectLocation = "SelectLocation"
    Approach = "Approach"
    Press = "Press"
    Record = "Record"
    Estimate = "Estimate"
    Retract = "Retract"
    Update = "Update"
    Done = "Done"
    Abort = "Abort"


StateName = Literal[
    "Idle", "Scan", "Register", "Review", "Plan", "SelectLocation", "Approach", "Press", "Record", "Estimate",
    "Retract", "Update", "Done", "Abort",
]
"""A state's name as a message field holds it (a JSON string enum); a test checks it against :class:`State`."""
STATE_NAMES: tuple[StateName, ...] = get_args(StateName)


def state_name(text: str) -> StateName:
    """``text`` as a :data:`StateName`; ``ValueError`` when it names no state."""
    for s in STATE_NAMES:
        if s == text:
            return s
    raise ValueError(f"{text!r} is not a state of the exam machine (one of {', '.join(STATE_NAMES)})")

#: the states an exam ends in
TERMINAL: frozenset[State] = frozenset({State.Done, State.Abort})

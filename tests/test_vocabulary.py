"""One vocabulary (issue 27, part 3): ``Side``, ``Structure``, ``Phase`` and ``State`` are defined once,
in :mod:`auscultate.logs.vocabulary`, and the machine, the fault injector and the messages use them."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from auscultate.adapters.faults import ABORT_STATE, EXAM_STATES
from auscultate.logs import messages as m
from auscultate.logs.codec import payload_schema
from auscultate.logs.vocabulary import SIDES, STRUCTURES, TERMINAL, Phase, State
from auscultate.statemachine import machine

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [
    p
    for d in ("adapters", "benchmarks", "estimators", "logs", "planning", "replay", "statemachine", "auscultate")
    for p in (ROOT / d).rglob("*.py")
    if p.name != "vocabulary.py" and not p.is_symlink() and ".venv" not in p.parts
]


def test_phase_parses_and_prints_side_and_structure():
    ph = Phase.parse("back:lung")
    assert (ph.side, ph.structure) == ("back", "lung")
    assert str(ph) == "back:lung" and Phase.parse(str(ph)) == ph
    assert {str(Phase(s, t)) for s in SIDES for t in STRUCTURES} == {"front:heart", "front:lung", "back:heart", "back:lung"}
    with pytest.raises(dataclasses.FrozenInstanceError):
        ph.__setattr__("side", "front")


@pytest.mark.parametrize("bad", ["", "front", "front:", ":heart", "side:heart", "front:liver", "front:heart:x", "Front:heart"])
def test_phase_refuses_anything_but_side_colon_structure(bad):
    with pytest.raises(ValueError, match="is not side:structure"):
        Phase.parse(bad)


def test_the_machine_and_the_fault_injector_are_built_from_state():
    assert machine.STATES == tuple(s.value for s in State)
    assert machine.TERMINAL == {"Done", "Abort"} == TERMINAL
    assert set(machine.ExamMachine(machine.ExamModel(), lambda *a: None).machine.states) == set(State)
    assert EXAM_STATES == tuple(s for s in machine.STATES if s not in TERMINAL) and ABORT_STATE == State.Abort


def test_message_schemas_keep_side_and_structure_as_string_enums():
    side = payload_schema(m.ScanRequest)["properties"]["side"]
    assert side == {"enum": ["front", "back"]}, side
    structure = payload_schema(m.RecordRequest)["properties"]["structure"]
    assert structure == {"enum": ["heart", "lung"]}, structure


def test_side_and_structure_are_defined_once():
    lit = re.compile(r'Literal\[\s*"(front|back)",\s*"(front|back)"\s*\]|Literal\[\s*"(heart|lung)",\s*"(heart|lung)"\s*\]')
    alias = re.compile(r"^(Side|Structure)\s*[:=]", re.M)
    found = [f"{p.relative_to(ROOT)}" for p in SOURCES if lit.search(p.read_text()) or alias.search(p.read_text())]
    assert not found, f"redefined outside logs/vocabulary.py: {found}"


def test_phase_text_is_parsed_only_by_phase():
    """No ``.split(":")`` / ``.partition(":")`` outside ``Phase``, except on a line that says what else it
    parses (``# not a phase: ...``, e.g. a ``DRIVER:ADDRESS`` option)."""
    split = re.compile(r"""\.(split|partition)\(\s*":"\s*\)(?!.*# not a phase: \S)""")
    found = [f"{p.relative_to(ROOT)}" for p in SOURCES if split.search(p.read_text())]
    assert not found, f"phase text parsed by hand: {found}"

"""The recorded sessions in tests/fixtures replay with identical decisions (regression tests).

A failure here means a code change altered what the exam decides on the same inputs. If that is
intended, regenerate the fixtures (``python -m tests.fixtures.regenerate``) and commit them.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from auscultate.replay.replayer import format_report, replay_log
from tests.fixtures.regenerate import FIXTURES

HERE = Path(__file__).resolve().parent / "fixtures"


@pytest.mark.parametrize("name", sorted(FIXTURES))
def test_fixture_replays_identically(name):
    path = HERE / name / "session.mcap"
    assert path.exists(), f"missing fixture {path}; run python -m tests.fixtures.regenerate"
    rep = replay_log(path)
    assert rep.identical, "decisions changed:\n" + format_report(rep) + "\n(regenerate the fixtures if intended)"
    assert rep.compared > 20

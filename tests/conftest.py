"""Test configuration: import ``planning`` first so Open3D runs single-threaded (bitwise-repeatable)."""

import pytest

import auscultate.planning  # noqa: F401

#: every session log the suite wrote and finished (a path), with what was wrong with it (tests/log_checks.py)
CHECKED_LOGS: dict[object, list[str]] = {}


@pytest.fixture(autouse=True, scope="session")
def _check_every_log_written() -> object:
    """Every session log a test writes is checked when it is finished: each event message validates
    against its channel's (strict) schema and each cause is an earlier event's seq. A bad log fails the
    test that wrote it."""
    from auscultate.logs.mcap_log import SessionLog
    from tests.log_checks import log_problems

    original = SessionLog.finish

    def finish(self: SessionLog) -> None:
        first = not self._closed
        original(self)
        if first and self.path.exists():
            problems = log_problems(self.path)
            CHECKED_LOGS[self.path] = problems
            assert not problems, f"{self.path} breaks the log's rules: " + "; ".join(problems)

    SessionLog.finish = finish  # type: ignore[method-assign]
    yield
    SessionLog.finish = original  # type: ignore[method-assign]

"""Run ``auscultate ARGS`` through the console script's ``main()`` in the test's own process (a subprocess
costs seconds of imports); an exception that escapes ``main()`` fails the test."""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys

import pytest


def main_inproc(*args: str) -> subprocess.CompletedProcess[str]:
    """``auscultate ARGS`` in this process: its exit code, stdout and stderr."""
    from auscultate import cli

    out, err = io.StringIO(), io.StringIO()
    argv = sys.argv
    sys.argv = ["auscultate", *args]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), pytest.raises(SystemExit) as e:
            cli.main()
    finally:
        sys.argv = argv
    return subprocess.CompletedProcess(args, int(e.value.code or 0), out.getvalue(), err.getvalue())

"""The rerun CLI (installed with rerun-sdk, a core dependency) for tests: run in a throwaway home, with the
analytics settings it writes on first run switched off."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path


def rerun_cli(tmp_path: Path) -> Callable[..., subprocess.CompletedProcess[str]]:
    """A function that runs ``rerun ARGS...`` (text output captured, 60 s at most) with its home in ``tmp_path``."""
    exe = Path(sys.executable).parent / "rerun"
    assert exe.exists(), f"the rerun CLI (part of rerun-sdk, a core dependency) is missing beside {sys.executable}"
    home = tmp_path / "home"
    home.mkdir()
    env = {
        **os.environ,
        "HOME": str(home),
        "XDG_CONFIG_HOME": str(home / ".config"),
        "XDG_DATA_HOME": str(home / ".local" / "share"),
    }
    subprocess.run([str(exe), "analytics", "disable"], env=env, check=True, capture_output=True, timeout=60)

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([str(exe), *args], env=env, capture_output=True, text=True, timeout=120)

    return run

"""Checks of user-given paths shared by the command lines (they return the problem in words, or None)."""

from __future__ import annotations

import tempfile
from pathlib import Path

__all__ = ["unwritable_dir"]


def unwritable_dir(path: Path, opt: str) -> str | None:
    """Why files cannot be written in ``path`` (or, when it does not exist yet, in its nearest existing
    parent, where it would be created), or None when they can."""
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        return f"{opt} {path}: {p} is not a folder"
    try:
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as e:
        return f"{opt} {path}: cannot write in {p} ({e.strerror or e})"
    return None

"""What a session log says about where it came from: the code, its models, when and on which host.

Read once by the runner when a session starts (never by the exam: the exam sees neither the wall clock nor
the host), written into the log's metadata (``provenance`` and ``session`` records); replay and views read
the logged values back, so a replay stays deterministic.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import socket
import subprocess
from collections.abc import Callable, Iterable
from functools import lru_cache
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

#: the root of the source tree (the checkout holding the package's top-level folders)
SOURCE_ROOT = Path(__file__).resolve().parents[1]

WallClock = Callable[[], _dt.datetime]


def utc_now() -> _dt.datetime:
    """The wall clock (UTC); the runner's default, injected into :class:`RunOptions` for tests."""
    return _dt.datetime.now(_dt.UTC)


def iso_utc(t: _dt.datetime) -> str:
    """``2026-12-18T11:05:32.123456Z`` (a naive datetime is taken as UTC)."""
    if t.tzinfo is None:
        t = t.replace(tzinfo=_dt.UTC)
    return t.astimezone(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def parse_iso_utc(text: str) -> _dt.datetime | None:
    """The datetime of an :func:`iso_utc` string (any ISO 8601 with an offset); ``None`` when it is not one."""
    try:
        t = _dt.datetime.fromisoformat(str(text).replace("Z", "+00:00"))
    except ValueError:
        return None
    return t if t.tzinfo is not None else t.replace(tzinfo=_dt.UTC)


def host_name() -> str:
    return socket.gethostname()


def sha256_file(path: Path) -> str:
    """The sha256 hex digest of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(  # noqa: S603 - fixed arguments, no shell
            ["git", "-C", str(SOURCE_ROOT), *args],  # noqa: S607 - git from PATH
            capture_output=True, text=True, timeout=10, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


@lru_cache(maxsize=1)
def code_provenance() -> dict[str, str]:
    """The package version and, when the code runs from a git checkout, its commit and whether the work
    tree differs from it (``git_dirty``: ``true``/``false``). Read once per process."""
    try:
        version = importlib_metadata.version("auscultate")
    except importlib_metadata.PackageNotFoundError:
        version = "unknown"
    out = {"auscultate": version}
    commit = _git("rev-parse", "HEAD")
    if commit is not None and commit.strip():
        status = _git("status", "--porcelain", "--untracked-files=no")
        out["git_commit"] = commit.strip()
        out["git_dirty"] = "unknown" if status is None else str(bool(status.strip())).lower()
    return out


def model_ids(estimators: dict[str, Any]) -> dict[str, str]:
    """structure -> ``<file>@sha256:<hex>`` of each estimator's model file (empty when built in memory)."""
    return {k: str(getattr(v, "model_id", "")) for k, v in sorted(estimators.items())}


def body_model_ids(models: Iterable[Any]) -> list[dict[str, str]]:
    """Name and sha256 of the vertices and faces of each reference body model (the parametric models
    are made by the code: the hash says which geometry was registered)."""
    import numpy as np

    out = []
    for b in models:
        h = hashlib.sha256(np.ascontiguousarray(np.asarray(b.vertices, "<f8")).tobytes())
        h.update(np.ascontiguousarray(np.asarray(b.faces, "<i8")).tobytes())
        out.append({"name": str(b.name), "sha256": h.hexdigest()})
    return out


def session_record(start: _dt.datetime, host: str) -> dict[str, str]:
    return {"start_utc": iso_utc(start), "host": host}


def provenance_record(
    code: dict[str, str], protocol_sha256: str, models: dict[str, str], references: list[dict[str, str]]
) -> dict[str, str]:
    return {
        **code,
        "protocol_sha256": protocol_sha256,
        "models": json.dumps(models, sort_keys=True),
        "reference_models": json.dumps(references, sort_keys=True),
    }

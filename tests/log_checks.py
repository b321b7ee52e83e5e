"""Checks every session log the suite writes must pass (``tests/conftest.py`` runs them on each log as
it is finished; ``tests/test_log_record.py`` on exams of its own and on the fixtures).

* every message of the event channels (``/input/``, ``/decision/``, ``/request/``) validates against
  the JSON Schema its channel registered (strict: closed objects, typed numbers, enums);
* causal order: each event's ``cause`` is the seq of an event logged before it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema
from mcap.reader import make_reader

EVENT_PREFIXES = ("/input/", "/decision/", "/request/")


def _validators(reader: Any) -> dict[int, Any]:
    out = {}
    for sid, sc in reader.get_summary().schemas.items():
        if sc.encoding == "jsonschema" and sc.name.startswith("auscultate."):
            out[sid] = jsonschema.Draft202012Validator(json.loads(sc.data))
    return out


def log_problems(path: Path, limit: int = 10) -> list[str]:
    """What is wrong with the log at ``path`` (empty: nothing). A log without a summary (cut short) is
    not checked here: its messages are checked when a complete one is written."""
    problems: list[str] = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        if reader.get_summary() is None:
            return []
        validators = _validators(reader)
        seen: set[int] = set()
        last = 0
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if not channel.topic.startswith(EVENT_PREFIXES):
                continue
            body = json.loads(msg.data)
            v = validators.get(schema.id) if schema is not None else None
            if v is None:
                problems.append(f"{channel.topic}: no auscultate JSON schema registered")
            else:
                for err in v.iter_errors(body):
                    problems.append(f"seq {body.get('seq')} {channel.topic}: {err.message[:200]} at {list(err.absolute_path)}")
                    break
            seq, cause = body.get("seq"), body.get("cause")
            if isinstance(seq, int):
                if seq <= last:
                    problems.append(f"seq {seq} {channel.topic}: logged after seq {last} (seq order is log order)")
                last = max(last, seq)
                if cause is not None and (not isinstance(cause, int) or cause >= seq or cause not in seen):
                    problems.append(f"seq {seq} {channel.topic}: cause {cause!r} is not an earlier event's seq")
                seen.add(seq)
            if len(problems) >= limit:
                break
    return problems

"""Foxglove well-known schemas for the session log, so that it opens in standard tools.

The event channels (``/<kind>/<type>``) stay the record; :func:`foxglove_views` derives extra,
JSON-encoded channels under ``/foxglove/...`` that the MCAP writer adds beside them (``SessionLog(...,
extra_views=foxglove_views)``). Our reader skips them; Foxglove draws them in its 3D, Log and
(with a RawAudio-capable panel) audio views; Rerun's MCAP loader reads them as raw MCAP messages.

Schemas (JSON Schema text written here from the field lists Foxglove publishes for its message
schemas; JSON encoding: ``time`` is ``{"sec", "nsec"}``, ``bytes`` are base64 strings, enums are
their integer values):

================================  =====================  =========================================
topic                             schema                 from
================================  =====================  =========================================
``/foxglove/scan/{side}``         ``foxglove.PointCloud``  PointCloud (x, y, z float32; normals as
                                                         normal_x/y/z when present)
``/foxglove/landmarks/{side}``    ``foxglove.PointCloud``  Registration landmarks (x, y, z float32)
``/foxglove/audio``               ``foxglove.RawAudio``    Audio (``pcm-s16``, mono, little-endian)
``/foxglove/log``                 ``foxglove.Log``         Note, Transition, DeviceFault,
                                                         SafetyAction, ExamAborted, TriggerRejected
``/foxglove/approach_pose``       ``foxglove.PoseInFrame`` ApproachPlanned.approach_pose
``/foxglove/contact_pose``        ``foxglove.PoseInFrame`` ApproachPlanned.contact_pose
``/foxglove/tool_pose``           ``foxglove.PoseInFrame`` MoveResult / PressResult / Stopped pose
================================  =====================  =========================================

A ``foxglove.Log`` line carries ``name = "auscultate"``, ``file`` = the event's type name and
``line`` = the event's ``seq``, so that a line in Foxglove's log panel points back at its event.
Every pose and point is in the robot base frame, ``frame_id = "base"`` (:data:`FRAME_ID`). The
message timestamp is the event's ``t_ns`` (the exam's clock): ``sec = t_ns // 10^9``,
``nsec = t_ns mod 10^9``.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np

from auscultate.logs.codec import Event, Message
from auscultate.logs.messages import (
    ApproachPlanned,
    Audio,
    DeviceFault,
    ExamAborted,
    MoveResult,
    Note,
    PointCloud,
    PressResult,
    Registration,
    SafetyAction,
    Stopped,
    Transition,
    TriggerRejected,
)

__all__ = [
    "FRAME_ID",
    "LOG_LEVELS",
    "NUMERIC_TYPES",
    "SCHEMA_NAMES",
    "foxglove_views",
    "schema",
]

FRAME_ID = "base"
LOG_NAME = "auscultate"

# foxglove.LogLevel enum values.
LOG_LEVELS: dict[str, int] = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
# foxglove.NumericType enum values (PackedElementField.type).
NUMERIC_TYPES: dict[str, int] = {
    "unknown": 0,
    "uint8": 1,
    "int8": 2,
    "uint16": 3,
    "int16": 4,
    "uint32": 5,
    "int32": 6,
    "float32": 7,
    "float64": 8,
}

View = tuple[str, str, bytes, bytes]
"""``(topic, schema_name, schema_json_bytes, message_json_bytes)``."""


# -------------------------------------------------------------------------------------------- schemas
def _time_schema(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "required": ["sec", "nsec"],
    }


def _vec3_schema(description: str) -> dict[str, Any]:
    return {
        "title": "foxglove.Vector3",
        "description": description,
        "type": "object",
        "properties": {k: {"type": "number", "description": f"{k} component"} for k in "xyz"},
        "required": ["x", "y", "z"],
    }


def _pose_schema(description: str) -> dict[str, Any]:
    return {
        "title": "foxglove.Pose",
        "description": description,
        "type": "object",
        "properties": {
            "position": _vec3_schema("Point denoting position in 3D space"),
            "orientation": {
                "title": "foxglove.Quaternion",
                "description": "Quaternion denoting orientation in 3D space",
                "type": "object",
                "properties": {k: {"type": "number", "description": f"{k} value"} for k in "xyzw"},
                "required": ["x", "y", "z", "w"],
            },
        },
        "required": ["position", "orientation"],
    }


def _enum_schema(title: str, description: str, values: dict[str, int]) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "oneOf": [{"title": k.upper(), "const": v} for k, v in values.items()],
    }


_BYTES = {"type": "string", "contentEncoding": "base64"}


def _point_cloud_schema() -> dict[str, Any]:
    return {
        "title": "foxglove.PointCloud",
        "description": "A collection of N-dimensional points, which may contain additional fields with "
        "information like normals, intensity, etc.",
        "type": "object",
        "properties": {
            "timestamp": _time_schema("Timestamp of point cloud"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "pose": _pose_schema("The origin of the point cloud relative to the frame of reference"),
            "point_stride": {
                "type": "integer",
                "minimum": 0,
                "description": "Number of bytes between points in the data",
            },
            "fields": {
                "type": "array",
                "description": "Fields in data. At least 2 coordinate fields from x, y, and z are required "
                "for each point's position; red, green, blue, and alpha are optional for customizing each "
                "point's color.",
                "items": {
                    "title": "foxglove.PackedElementField",
                    "description": "A field present within each element in a byte array of packed elements.",
                    "type": "object",
                    "properties": {
                        "name": {"type": "string", "description": "Name of the field"},
                        "offset": {
                            "type": "integer",
                            "minimum": 0,
                            "description": "Byte offset from start of data buffer",
                        },
                        "type": _enum_schema(
                            "foxglove.NumericType",
                            "Type of data in the field. Integers are stored using little-endian byte order.",
                            NUMERIC_TYPES,
                        ),
                    },
                    "required": ["name", "offset", "type"],
                },
            },
            "data": {**_BYTES, "description": "Point data, interpreted using fields"},
        },
        "required": ["timestamp", "frame_id", "pose", "point_stride", "fields", "data"],
    }


def _raw_audio_schema() -> dict[str, Any]:
    return {
        "title": "foxglove.RawAudio",
        "description": "A single block of an audio bitstream",
        "type": "object",
        "properties": {
            "timestamp": _time_schema("Timestamp of the start of the audio block"),
            "data": {
                **_BYTES,
                "description": "Audio data. The samples in the data must be interleaved and little-endian",
            },
            "format": {
                "type": "string",
                "description": "Audio format. Only 'pcm-s16' is currently supported",
            },
            "sample_rate": {"type": "integer", "minimum": 0, "description": "Sample rate in Hz"},
            "number_of_channels": {
                "type": "integer",
                "minimum": 0,
                "description": "Number of channels in the audio block",
            },
        },
        "required": ["timestamp", "data", "format", "sample_rate", "number_of_channels"],
    }


def _log_schema() -> dict[str, Any]:
    return {
        "title": "foxglove.Log",
        "description": "A log message",
        "type": "object",
        "properties": {
            "timestamp": _time_schema("Timestamp of log message"),
            "level": _enum_schema("foxglove.LogLevel", "Log level", LOG_LEVELS),
            "message": {"type": "string", "description": "Log message"},
            "name": {"type": "string", "description": "Process or node name"},
            "file": {"type": "string", "description": "Filename"},
            "line": {"type": "integer", "minimum": 0, "description": "Line number in the file"},
        },
        "required": ["timestamp", "level", "message", "name", "file", "line"],
    }


def _pose_in_frame_schema() -> dict[str, Any]:
    return {
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": _time_schema("Timestamp of pose"),
            "frame_id": {
                "type": "string",
                "description": "Frame of reference for pose position and orientation",
            },
            "pose": _pose_schema("Pose in 3D space"),
        },
        "required": ["timestamp", "frame_id", "pose"],
    }


_SCHEMAS = {
    "foxglove.PointCloud": _point_cloud_schema,
    "foxglove.RawAudio": _raw_audio_schema,
    "foxglove.Log": _log_schema,
    "foxglove.PoseInFrame": _pose_in_frame_schema,
}
SCHEMA_NAMES: tuple[str, ...] = tuple(_SCHEMAS)


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


@cache
def schema(name: str) -> bytes:
    """JSON Schema bytes of one of :data:`SCHEMA_NAMES` (canonical JSON: same bytes every call)."""
    try:
        return _dumps(_SCHEMAS[name]())
    except KeyError:
        raise ValueError(f"unknown Foxglove schema {name!r}: use one of {', '.join(SCHEMA_NAMES)}") from None


# ------------------------------------------------------------------------------------------ messages
def _time(t_ns: int) -> dict[str, int]:
    t = max(0, int(t_ns))
    return {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}


def _pose(p: Sequence[float]) -> dict[str, Any]:
    return {
        "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
        "orientation": {"x": float(p[3]), "y": float(p[4]), "z": float(p[5]), "w": float(p[6])},
    }


_IDENTITY = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def _finite(obj: Any) -> Any:
    """JSON has no NaN: non-finite floats become ``None`` (Foxglove shows them as missing)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def _msg(name: str, topic: str, body: dict[str, Any]) -> View:
    return topic, name, schema(name), _dumps(_finite(body))


def point_cloud_message(t_ns: int, points: np.ndarray, normals: np.ndarray | None = None) -> dict[str, Any]:
    """``foxglove.PointCloud`` body: float32 ``x, y, z`` (and ``normal_x/y/z`` when given) packed per point.

    ``point_stride = 4 * channels``; ``data`` is the little-endian float32 array, row-major, base64.
    """
    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    names = ["x", "y", "z"]
    cols = pts
    if normals is not None and np.asarray(normals).size and np.asarray(normals).shape[0] == len(pts):
        cols = np.concatenate([pts, np.asarray(normals, dtype="<f4").reshape(-1, 3)], axis=1)
        names += ["normal_x", "normal_y", "normal_z"]
    data = np.ascontiguousarray(cols, dtype="<f4").tobytes()
    return {
        "timestamp": _time(t_ns),
        "frame_id": FRAME_ID,
        "pose": _pose(_IDENTITY),
        "point_stride": 4 * len(names),
        "fields": [
            {"name": n, "offset": 4 * i, "type": NUMERIC_TYPES["float32"]} for i, n in enumerate(names)
        ],
        "data": base64.b64encode(data).decode(),
    }


def pcm_s16(samples: np.ndarray) -> bytes:
    """``round(clip(x, -1, 1) * 32767)`` as little-endian int16 bytes."""
    x = np.clip(np.nan_to_num(np.asarray(samples, dtype=np.float64).ravel()), -1.0, 1.0)
    return np.round(x * 32767.0).astype("<i2").tobytes()


def _log_line(m: Message) -> tuple[str, str] | None:
    """``(level, text)`` of the messages that belong in a log panel."""
    if isinstance(m, Note):
        return m.level, m.text
    if isinstance(m, Transition):
        return "info", f"{m.source} --{m.trigger}--> {m.dest}" + (f" [{m.phase}]" if m.phase else "")
    if isinstance(m, DeviceFault):
        return "error", f"device fault: {m.device} {m.kind}: {m.detail}" + (
            f" (request {m.request})" if m.request else ""
        )
    if isinstance(m, SafetyAction):
        return "warning", f"safety {m.action}: {m.detail}" + (f" (request {m.request})" if m.request else "")
    if isinstance(m, ExamAborted):
        return (
            "fatal",
            f"exam aborted in {m.state}: {m.reason} (stethoscope off: {m.stethoscope_off}, homed: {m.homed})"
            + (f"; {m.alarm}" if m.alarm else ""),
        )
    if isinstance(m, TriggerRejected):
        return "warning", f"trigger {m.trigger!r} rejected in {m.state}: {m.error}"
    return None


def foxglove_views(event: Event) -> list[View]:
    """The Foxglove-schema views of one event (none for most events); see the module docstring.

    Returns ``(topic, schema_name, schema_json_bytes, message_json_bytes)`` tuples; the schema bytes
    are the same object for every call with the same schema name.
    """
    m = event.payload
    t = event.t_ns
    out: list[View] = []
    if isinstance(m, PointCloud):
        out.append(
            _msg(
                "foxglove.PointCloud", f"/foxglove/scan/{m.side}", point_cloud_message(t, m.points, m.normals)
            )
        )
    elif isinstance(m, Registration):
        names = sorted(m.landmarks)
        pts = np.array([m.landmarks[k] for k in names], dtype=np.float64).reshape(-1, 3)
        out.append(_msg("foxglove.PointCloud", f"/foxglove/landmarks/{m.side}", point_cloud_message(t, pts)))
    elif isinstance(m, Audio):
        sr = int(m.sample_rate)
        n = int(np.asarray(m.samples).size)
        # The audio block starts where the recording started: its reply arrives after `n / sr` seconds.
        start = t - int(round(n / sr * 1e9)) if sr > 0 else t
        body = {
            "timestamp": _time(start),
            "data": base64.b64encode(pcm_s16(m.samples)).decode(),
            "format": "pcm-s16",
            "sample_rate": max(sr, 0),
            "number_of_channels": 1,
        }
        out.append(_msg("foxglove.RawAudio", "/foxglove/audio", body))
    elif isinstance(m, ApproachPlanned):
        for topic, pose in (
            ("/foxglove/approach_pose", m.approach_pose),
            ("/foxglove/contact_pose", m.contact_pose),
        ):
            out.append(
                _msg(
                    "foxglove.PoseInFrame",
                    topic,
                    {"timestamp": _time(t), "frame_id": FRAME_ID, "pose": _pose(pose)},
                )
            )
    elif isinstance(m, (MoveResult, PressResult, Stopped)):
        body = {"timestamp": _time(t), "frame_id": FRAME_ID, "pose": _pose(m.pose)}
        out.append(_msg("foxglove.PoseInFrame", "/foxglove/tool_pose", body))
    else:
        line = _log_line(m)
        if line is not None:
            level, text = line
            body = {
                "timestamp": _time(t),
                "level": LOG_LEVELS.get(level, 0),
                "message": text,
                "name": LOG_NAME,
                "file": m.TYPE,
                "line": int(event.seq) if event.seq >= 0 else 0,
            }
            out.append(_msg("foxglove.Log", "/foxglove/log", body))
    return out

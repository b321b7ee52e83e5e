"""Foxglove well-known schemas for the session log, so that it opens in Foxglove and in Rerun natively.

The event channels (``/<kind>/<type>``, JSON) stay the record; :func:`foxglove_views` derives extra
channels under ``/foxglove/...`` that the MCAP writer adds beside them (``SessionLog(...,
extra_views=foxglove_views)``). They are written as Protobuf with the official Foxglove messages
(package ``foxglove-schemas-protobuf``; the schema of a channel is the message's ``FileDescriptorSet``,
built as ``mcap-protobuf-support`` builds it), because that is what both viewers decode: Foxglove draws
them in its 3D, Log and audio panels, and Rerun's MCAP loader turns them into ``Points3D``,
``InstancePoses3D``, ``Transform3D`` and ``TextLog`` entities (``rerun mcap convert -d protobuf -d
foxglove``; its ``foxglove`` decoder works on the ``protobuf`` layer and does nothing alone). Our
readers skip these channels.

================================  ===========================  ======================================
topic                             schema                       from
================================  ===========================  ======================================
``/foxglove/scan/{side}``         ``foxglove.PointCloud``      PointCloud (x, y, z float32; normals as
                                                               normal_x/y/z when present)
``/foxglove/landmarks/{side}``    ``foxglove.PointCloud``      Registration landmarks (x, y, z)
``/foxglove/audio``               ``foxglove.RawAudio``        Audio (``pcm-s16``, mono)
``/foxglove/log``                 ``foxglove.Log``             Note, Transition, DeviceFault,
                                                               SafetyAction, ExamAborted,
                                                               TriggerRejected
``/foxglove/approach_pose``       ``foxglove.PoseInFrame``     ApproachPlanned.approach_pose
``/foxglove/contact_pose``        ``foxglove.PoseInFrame``     ApproachPlanned.contact_pose
``/foxglove/tool_pose``           ``foxglove.PoseInFrame``     MoveResult / PressResult / Stopped pose
``/foxglove/tf``                  ``foxglove.FrameTransform``  ``base`` -> ``stethoscope`` (the tool
                                                               poses), ``base`` -> ``camera_{side}``
                                                               (PointCloud.camera_pose), ``base`` ->
                                                               ``body_{side}`` (Registration.body_frame)
================================  ===========================  ======================================

A ``foxglove.Log`` line carries the event's type in ``name`` (e.g. ``exam.transition``), its text in
``message``; ``file`` and ``line`` stay empty (the MCAP message's ``sequence`` is the event's ``seq``).
Every pose and point is in the robot base frame, ``frame_id = "base"`` (:data:`FRAME_ID`). A view's
``log_time`` and timestamp are the event's ``t_ns`` (the exam's clock), except the audio's: a clip's
``log_time`` and timestamp are when the recording started (the reply's time minus the clip's length),
its ``publish_time`` when the reply arrived.

Logs written before this change carry the same channels JSON-encoded (``jsonschema``);
:func:`decode_view` and :func:`read_views` read both.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from functools import cache
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud as FoxPointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawAudio_pb2 import RawAudio
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.json_format import MessageToDict
from google.protobuf.message import Message as PbMessage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.schema import build_file_descriptor_set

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
    "MESSAGE_TYPES",
    "NUMERIC_TYPES",
    "SCHEMA_NAMES",
    "View",
    "decode_view",
    "foxglove_views",
    "read_views",
    "schema",
]

FRAME_ID = "base"
TOOL_FRAME = "stethoscope"

# foxglove.Log.Level enum values.
LOG_LEVELS: dict[str, int] = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "error": 4, "fatal": 5}
# foxglove.PackedElementField.NumericType enum values.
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

MESSAGE_TYPES: dict[str, type[PbMessage]] = {
    "foxglove.PointCloud": FoxPointCloud,
    "foxglove.RawAudio": RawAudio,
    "foxglove.Log": Log,
    "foxglove.PoseInFrame": PoseInFrame,
    "foxglove.FrameTransform": FrameTransform,
}
SCHEMA_NAMES: tuple[str, ...] = tuple(MESSAGE_TYPES)


class View(NamedTuple):
    """One Foxglove message derived from an event, ready for the MCAP writer."""

    topic: str
    schema_name: str
    schema: bytes  # serialized FileDescriptorSet (the same object for every call with one schema name)
    data: bytes  # serialized Protobuf message
    log_time: int
    publish_time: int
    schema_encoding: str = "protobuf"
    message_encoding: str = "protobuf"


@cache
def schema(name: str) -> bytes:
    """The ``FileDescriptorSet`` bytes of one of :data:`SCHEMA_NAMES` (same bytes object every call)."""
    try:
        cls = MESSAGE_TYPES[name]
    except KeyError:
        raise ValueError(f"unknown Foxglove schema {name!r}: use one of {', '.join(SCHEMA_NAMES)}") from None
    fds: FileDescriptorSet = build_file_descriptor_set(cls)
    return fds.SerializeToString(deterministic=True)


# ------------------------------------------------------------------------------------------ messages
def _time(t_ns: int) -> Timestamp:
    t = max(0, int(t_ns))
    return Timestamp(seconds=t // 1_000_000_000, nanos=t % 1_000_000_000)


def _finite(x: float) -> float:
    """Protobuf doubles take NaN, but the viewers draw nothing sensible from it: non-finite -> 0."""
    v = float(x)
    return v if np.isfinite(v) else 0.0


def _pose(p: Sequence[float]) -> Pose:
    v = [_finite(c) for c in p]
    return Pose(
        position=Vector3(x=v[0], y=v[1], z=v[2]),
        orientation=Quaternion(x=v[3], y=v[4], z=v[5], w=v[6]),
    )


def _transform(t_ns: int, child: str, p: Sequence[float]) -> FrameTransform:
    v = [_finite(c) for c in p]
    return FrameTransform(
        timestamp=_time(t_ns),
        parent_frame_id=FRAME_ID,
        child_frame_id=child,
        translation=Vector3(x=v[0], y=v[1], z=v[2]),
        rotation=Quaternion(x=v[3], y=v[4], z=v[5], w=v[6]),
    )


def _matrix_pose(T: np.ndarray) -> tuple[float, ...]:
    """``(x, y, z, qx, qy, qz, qw)`` of a 4x4 rigid transform."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(T, dtype=np.float64).reshape(4, 4)
    if not np.all(np.isfinite(m)):
        return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
    q = Rotation.from_matrix(m[:3, :3]).as_quat()  # x, y, z, w
    return (*(float(c) for c in m[:3, 3]), *(float(c) for c in q))


_IDENTITY = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def point_cloud_message(t_ns: int, points: np.ndarray, normals: np.ndarray | None = None) -> FoxPointCloud:
    """``foxglove.PointCloud``: float32 ``x, y, z`` (and ``normal_x/y/z`` when given) packed per point.

    ``point_stride = 4 * channels``; ``data`` is the little-endian float32 array, row-major.
    """
    pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
    names = ["x", "y", "z"]
    cols = pts
    if normals is not None and np.asarray(normals).size and np.asarray(normals).shape[0] == len(pts):
        cols = np.concatenate([pts, np.asarray(normals, dtype="<f4").reshape(-1, 3)], axis=1)
        names += ["normal_x", "normal_y", "normal_z"]
    return FoxPointCloud(
        timestamp=_time(t_ns),
        frame_id=FRAME_ID,
        pose=_pose(_IDENTITY),
        point_stride=4 * len(names),
        fields=[
            PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
            for i, n in enumerate(names)
        ],
        data=np.ascontiguousarray(cols, dtype="<f4").tobytes(),
    )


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


def _view(topic: str, msg: PbMessage, t_ns: int, publish_ns: int | None = None) -> View:
    name = msg.DESCRIPTOR.full_name
    t = max(0, int(t_ns))
    return View(topic, name, schema(name), msg.SerializeToString(deterministic=True), t,
                max(0, int(t if publish_ns is None else publish_ns)))


def foxglove_views(event: Event) -> list[View]:
    """The Foxglove views of one event (none for most events); see the module docstring."""
    m = event.payload
    t = event.t_ns
    out: list[View] = []
    if isinstance(m, PointCloud):
        out.append(_view(f"/foxglove/scan/{m.side}", point_cloud_message(t, m.points, m.normals), t))
        out.append(_view("/foxglove/tf", _transform(t, f"camera_{m.side}", m.camera_pose), t))
    elif isinstance(m, Registration):
        names = sorted(m.landmarks)
        pts = np.array([m.landmarks[k] for k in names], dtype=np.float64).reshape(-1, 3)
        out.append(_view(f"/foxglove/landmarks/{m.side}", point_cloud_message(t, pts), t))
        out.append(_view("/foxglove/tf", _transform(t, f"body_{m.side}", _matrix_pose(m.body_frame)), t))
    elif isinstance(m, Audio):
        sr = int(m.sample_rate)
        n = int(np.asarray(m.samples).size)
        # The clip starts where the recording started: its reply arrives after `n / sr` seconds.
        start = max(0, t - int(round(n / sr * 1e9))) if sr > 0 else t
        body = RawAudio(
            timestamp=_time(start),
            data=pcm_s16(m.samples),
            format="pcm-s16",
            sample_rate=max(sr, 0),
            number_of_channels=1,
        )
        out.append(_view("/foxglove/audio", body, start, publish_ns=t))
    elif isinstance(m, ApproachPlanned):
        for topic, pose in (
            ("/foxglove/approach_pose", m.approach_pose),
            ("/foxglove/contact_pose", m.contact_pose),
        ):
            out.append(_view(topic, PoseInFrame(timestamp=_time(t), frame_id=FRAME_ID, pose=_pose(pose)), t))
    elif isinstance(m, (MoveResult, PressResult, Stopped)):
        out.append(_view("/foxglove/tool_pose", PoseInFrame(timestamp=_time(t), frame_id=FRAME_ID, pose=_pose(m.pose)), t))
        out.append(_view("/foxglove/tf", _transform(t, TOOL_FRAME, m.pose), t))
    else:
        line = _log_line(m)
        if line is not None:
            level, text = line
            lv = Log.Level.Value(level.upper()) if level in LOG_LEVELS else Log.UNKNOWN
            body = Log(timestamp=_time(t), level=lv, message=text, name=m.TYPE)
            out.append(_view("/foxglove/log", body, t))
    return out


# ------------------------------------------------------------------------------------------- reading
def decode_view(schema_name: str, schema_encoding: str, data: bytes) -> dict[str, Any]:
    """A Foxglove view as a dict, from either encoding: Protobuf (this writer) or JSON (logs written
    before it). Protobuf fields come back under their proto names, bytes as base64 strings and times
    as RFC 3339 strings (``google.protobuf.json_format``); JSON as written."""
    if schema_encoding == "protobuf":
        cls = MESSAGE_TYPES.get(schema_name)
        if cls is None:
            raise ValueError(f"unknown Foxglove schema {schema_name!r}")
        msg = cls()
        msg.ParseFromString(data)
        return MessageToDict(msg, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)
    if schema_encoding == "jsonschema":
        return dict(json.loads(data))
    raise ValueError(f"Foxglove view {schema_name!r} has an unknown schema encoding {schema_encoding!r}")


def read_views(path: Path) -> Iterator[tuple[str, str, int, dict[str, Any]]]:
    """``(topic, schema_name, log_time, body)`` of every ``/foxglove/...`` message of a session log
    (either encoding), in file order. The log must have a summary (use the project's readers for a cut one)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        for sch, channel, msg in reader.iter_messages(log_time_order=False):
            if not channel.topic.startswith("/foxglove/") or sch is None:
                continue
            yield channel.topic, sch.name, msg.log_time, decode_view(sch.name, sch.encoding, msg.data)

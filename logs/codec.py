"""One definition per message type, for the MCAP log and the Zenoh wire alike.

A message is a frozen dataclass registered under a stable type name (``"exam.location_selected"``,
never a module path) and a schema version. It is encoded as canonical JSON (sorted keys, no spaces),
so that equal messages encode to equal bytes (replay compares decisions by their bytes first) and any JSON
tool can read the log. Numpy arrays are encoded as ``{"dtype": ..., "shape": [...], "b64": ...}``
(little-endian raw bytes, base64), which is also how Foxglove's JSON encoding carries byte fields.

Older versions are upcast on read: ``register_upcaster("exam.x", 1, fn)`` turns a version-1 payload
dict into a version-2 payload dict; reading a version newer than the code knows is a clear error.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, TypeVar, dataclass_transform

import numpy as np

Kind = Literal["input", "decision", "request"]

T = TypeVar("T", bound="Message")


class CodecError(ValueError):
    """A payload could not be encoded or decoded (malformed, unknown type, wrong version)."""


class UnknownMessageType(CodecError):
    """The type name is not registered in this version of the software."""


class NewerSchemaVersion(CodecError):
    """The payload was written by a newer version of the software than this one."""


class Message:
    """Base class of every message. Subclasses are created with :func:`message`."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 0
    KIND: ClassVar[Kind] = "input"

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and encode_payload(self) == encode_payload(other)  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready dict of this message's fields."""
        return {f.name: _to_json(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    def replace(self: T, **changes: Any) -> T:
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


REGISTRY: dict[str, type[Message]] = {}
_UPCASTERS: dict[tuple[str, int], Callable[[dict[str, Any]], dict[str, Any]]] = {}
_HINTS: dict[type, dict[str, Any]] = {}


@dataclass_transform(frozen_default=True, eq_default=False)
def message(type_name: str, version: int, kind: Kind) -> Callable[[type[T]], type[T]]:
    """Class decorator: make ``cls`` a frozen dataclass message and register it under ``type_name``."""

    def wrap(cls: type[T]) -> type[T]:
        if type_name in REGISTRY:
            raise RuntimeError(f"message type {type_name!r} registered twice")
        cls.TYPE = type_name
        cls.VERSION = version
        cls.KIND = kind
        dc = dataclass(frozen=True, eq=False)(cls)
        REGISTRY[type_name] = dc
        return dc

    return wrap


def register_upcaster(type_name: str, from_version: int, fn: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
    """Register ``fn`` turning a ``from_version`` payload dict of ``type_name`` into ``from_version + 1``."""
    _UPCASTERS[(type_name, from_version)] = fn


# --------------------------------------------------------------------------------------------- encode
def _float(x: float) -> float | str:
    if math.isfinite(x):
        return x
    return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")


def _to_json(v: Any) -> Any:
    if isinstance(v, Message):
        return v.to_dict()
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        return {"dtype": a.dtype.str.lstrip("<|="), "shape": list(a.shape), "b64": base64.b64encode(a.tobytes()).decode()}
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _float(float(v))
    if isinstance(v, dict):
        return {str(k): _to_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_to_json(x) for x in v]
    raise CodecError(f"cannot encode value of type {type(v).__name__}")


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def encode_payload(msg: Message) -> bytes:
    """Canonical JSON bytes of a message's fields (no envelope)."""
    return _dumps(msg.to_dict())


def encode_wire(msg: Message) -> bytes:
    """Self-describing bytes for the Zenoh wire: type name, version and payload."""
    return _dumps({"type": msg.TYPE, "version": msg.VERSION, "payload": msg.to_dict()})


# --------------------------------------------------------------------------------------------- decode
def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = typing.get_type_hints(cls)
        _HINTS[cls] = h
    return h


def _from_json(hint: Any, v: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return v
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _from_json(a, v, where)
            except (CodecError, TypeError, ValueError) as e:
                errors.append(str(e))
        raise CodecError(f"{where}: no alternative of {hint} fits ({'; '.join(errors)})")
    if origin is Literal:
        if v not in args:
            raise CodecError(f"{where}: {v!r} is not one of {list(args)}")
        return v
    if hint is np.ndarray:
        if not (isinstance(v, dict) and {"dtype", "shape", "b64"} <= v.keys()):
            raise CodecError(f"{where}: expected an encoded array")
        try:
            dt = np.dtype(v["dtype"]).newbyteorder("<") if np.dtype(v["dtype"]).itemsize > 1 else np.dtype(v["dtype"])
            raw = base64.b64decode(v["b64"], validate=True)
            return np.frombuffer(raw, dtype=dt).reshape(v["shape"]).copy()
        except (TypeError, ValueError) as e:
            raise CodecError(f"{where}: bad array ({e})") from None
    if isinstance(hint, type) and issubclass(hint, Message):
        if not isinstance(v, dict):
            raise CodecError(f"{where}: expected an object for {hint.__name__}")
        return _build(hint, v, where)
    if origin is tuple:
        if not isinstance(v, list):
            raise CodecError(f"{where}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json(args[0], x, f"{where}[{i}]") for i, x in enumerate(v))
        if len(args) != len(v):
            raise CodecError(f"{where}: expected {len(args)} items, got {len(v)}")
        return tuple(_from_json(a, x, f"{where}[{i}]") for i, (a, x) in enumerate(zip(args, v, strict=True)))
    if origin is list:
        if not isinstance(v, list):
            raise CodecError(f"{where}: expected a list")
        return [_from_json(args[0], x, f"{where}[{i}]") for i, x in enumerate(v)]
    if origin is dict:
        if not isinstance(v, dict):
            raise CodecError(f"{where}: expected an object")
        return {k: _from_json(args[1], x, f"{where}.{k}") for k, x in v.items()}
    if hint is float:
        if isinstance(v, str) and v in ("NaN", "Infinity", "-Infinity"):
            return float(v.replace("Infinity", "inf"))
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CodecError(f"{where}: expected a number, got {type(v).__name__}")
        return float(v)
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise CodecError(f"{where}: expected an integer, got {type(v).__name__}")
        return v
    if hint is bool:
        if not isinstance(v, bool):
            raise CodecError(f"{where}: expected true/false")
        return v
    if hint is str:
        if not isinstance(v, str):
            raise CodecError(f"{where}: expected a string")
        return v
    raise CodecError(f"{where}: unsupported field type {hint}")


def _build(cls: type[T], d: dict[str, Any], where: str) -> T:
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in d:
            kwargs[f.name] = _from_json(hints[f.name], d[f.name], f"{where}.{f.name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise CodecError(f"{where}: missing field {f.name!r}")
    extra = set(d) - {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    if extra:
        raise CodecError(f"{where}: unknown field(s) {sorted(extra)}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise CodecError(f"{where}: {e}") from None


# Fast path: per type hint, a decoder compiled once that builds the same values as _from_json / _build
# without their error paths; it raises _Mismatch wherever they would raise, and the caller then runs
# _build again for its error message (decoding the 1,207 events of a full exam log: 0.23 s -> 0.16 s CPU).
class _Mismatch(Exception):
    pass


_FAST: dict[Any, Callable[[Any], Any]] = {}
_NUMBER_WORDS = ("NaN", "Infinity", "-Infinity")


def _fast(hint: Any) -> Callable[[Any], Any]:
    f = _FAST.get(hint)
    if f is None:
        f = _compile(hint)
        _FAST[hint] = f
    return f


def _compile(hint: Any) -> Callable[[Any], Any]:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if hint is Any:
        return lambda v: v
    if origin in (typing.Union, types.UnionType):
        optional = type(None) in args
        alts = [_fast(a) for a in args if a is not type(None)]

        def union(v: Any) -> Any:
            if v is None and optional:
                return None
            for alt in alts:
                try:
                    return alt(v)
                except (_Mismatch, CodecError, TypeError, ValueError):
                    pass
            raise _Mismatch

        return union
    if origin is Literal:

        def literal(v: Any) -> Any:
            if v not in args:
                raise _Mismatch
            return v

        return literal
    if hint is np.ndarray:

        def array(v: Any) -> Any:
            if not (isinstance(v, dict) and {"dtype", "shape", "b64"} <= v.keys()):
                raise _Mismatch
            try:
                dt = np.dtype(v["dtype"]).newbyteorder("<") if np.dtype(v["dtype"]).itemsize > 1 else np.dtype(v["dtype"])
                raw = base64.b64decode(v["b64"], validate=True)
                return np.frombuffer(raw, dtype=dt).reshape(v["shape"]).copy()
            except (TypeError, ValueError):
                raise _Mismatch from None

        return array
    if isinstance(hint, type) and issubclass(hint, Message):
        cls = hint
        spec: list[Any] = []  # [fields, names], set on first use (a class may refer to itself)

        def build(v: Any) -> Any:
            if not spec:
                hints = _hints(cls)
                fs = dataclasses.fields(cls)  # type: ignore[arg-type]
                req = [f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING for f in fs]
                found = [(f.name, _fast(hints[f.name]), r) for f, r in zip(fs, req, strict=True)]
                spec[:] = [found, {f.name for f in fs}]  # one assignment: other threads see all or nothing
            fields, names = spec
            if not isinstance(v, dict):
                raise _Mismatch
            kwargs: dict[str, Any] = {}
            for name, dec, req in fields:
                if name in v:
                    kwargs[name] = dec(v[name])
                elif req:
                    raise _Mismatch
            if len(v) > len(kwargs) and not v.keys() <= names:
                raise _Mismatch
            try:
                return cls(**kwargs)
            except (TypeError, ValueError):
                raise _Mismatch from None

        return build
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            item = _fast(args[0])

            def var_tuple(v: Any) -> Any:
                if not isinstance(v, list):
                    raise _Mismatch
                return tuple(item(x) for x in v)

            return var_tuple
        items = [_fast(a) for a in args]

        def fixed_tuple(v: Any) -> Any:
            if not isinstance(v, list) or len(v) != len(items):
                raise _Mismatch
            return tuple(dec(x) for dec, x in zip(items, v, strict=True))

        return fixed_tuple
    if origin is list:
        item = _fast(args[0])

        def list_(v: Any) -> Any:
            if not isinstance(v, list):
                raise _Mismatch
            return [item(x) for x in v]

        return list_
    if origin is dict:
        val = _fast(args[1])

        def dict_(v: Any) -> Any:
            if not isinstance(v, dict):
                raise _Mismatch
            return {k: val(x) for k, x in v.items()}

        return dict_
    if hint is float:

        def float_(v: Any) -> Any:
            t = type(v)
            if t is float:
                return v
            if t is int:
                return float(v)
            if isinstance(v, str) and v in _NUMBER_WORDS:
                return float(v.replace("Infinity", "inf"))
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise _Mismatch
            return float(v)

        return float_
    if hint is int:

        def int_(v: Any) -> Any:
            if isinstance(v, bool) or not isinstance(v, int):
                raise _Mismatch
            return v

        return int_
    if hint is bool or hint is str:
        kind: type = hint

        def exact(v: Any) -> Any:
            if not isinstance(v, kind):
                raise _Mismatch
            return v

        return exact

    def unsupported(v: Any) -> Any:
        raise _Mismatch

    return unsupported


def _build_fast(cls: type[T], d: dict[str, Any], where: str) -> T:
    """:func:`_build` by the compiled decoder; on any mismatch, :func:`_build` itself (its error)."""
    try:
        return _fast(cls)(d)  # type: ignore[no-any-return]
    except _Mismatch:
        return _build(cls, d, where)


def message_class(type_name: str) -> type[Message]:
    try:
        return REGISTRY[type_name]
    except KeyError:
        raise UnknownMessageType(f"unknown message type {type_name!r}") from None


def decode_dict(type_name: str, version: int, payload: dict[str, Any]) -> Message:
    """Build a message from its payload dict, upcasting older versions first."""
    cls = message_class(type_name)
    if version > cls.VERSION:
        raise NewerSchemaVersion(
            f"{type_name} version {version} was written by a newer version of this software "
            f"(this one reads up to {cls.VERSION}); upgrade auscultate to read it"
        )
    if version < 1:
        raise CodecError(f"{type_name}: invalid schema version {version}")
    while version < cls.VERSION:
        up = _UPCASTERS.get((type_name, version))
        if up is None:
            raise CodecError(f"{type_name}: no upcaster from version {version} to {version + 1}")
        payload = up(dict(payload))
        version += 1
    return _build_fast(cls, payload, type_name)


def decode_payload(type_name: str, version: int, data: bytes) -> Message:
    try:
        payload = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodecError(f"{type_name}: payload is not JSON ({e})") from None
    if not isinstance(payload, dict):
        raise CodecError(f"{type_name}: payload is not a JSON object")
    return decode_dict(type_name, version, payload)


def decode_wire(data: bytes, expect: type[T] | tuple[type[Message], ...] | None = None) -> Any:
    """Decode bytes written by :func:`encode_wire`; ``expect`` checks the message class."""
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodecError(f"malformed payload: not JSON ({e})") from None
    if not (isinstance(obj, dict) and isinstance(obj.get("type"), str) and isinstance(obj.get("version"), int)):
        raise CodecError("malformed payload: expected an object with 'type', 'version' and 'payload'")
    if not isinstance(obj.get("payload"), dict):
        raise CodecError("malformed payload: 'payload' must be an object")
    msg = decode_dict(obj["type"], obj["version"], obj["payload"])
    if expect is not None and not isinstance(msg, expect):
        names = expect.__name__ if isinstance(expect, type) else "/".join(c.__name__ for c in expect)
        raise CodecError(f"malformed payload: expected {names}, got {obj['type']}")
    return msg


# ---------------------------------------------------------------------------------------- envelope
@dataclass(frozen=True, eq=False)
class Event:
    """The envelope: who (session), order (seq, strictly increasing and causal: an event is logged after
    everything it follows from), when (t_ns, injected clock), why (``cause``: the seq of the input or
    decision a decision or request follows from; ``None`` for inputs, for the first event, and in logs
    written before causes were recorded).

    ``filled`` (never encoded): the payload fields that an upcaster filled in on read, which the log did
    not hold (replay does not compare them)."""

    session_id: str
    seq: int
    t_ns: int
    payload: Message
    cause: int | None = None
    filled: tuple[str, ...] = ()

    @property
    def type(self) -> str:
        return self.payload.TYPE

    @property
    def version(self) -> int:
        return self.payload.VERSION

    @property
    def kind(self) -> Kind:
        return self.payload.KIND

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Event) and encode_event(self) == encode_event(other)

    __hash__ = None  # type: ignore[assignment]


def event_dict(ev: Event) -> dict[str, Any]:
    d: dict[str, Any] = {
        "session_id": ev.session_id,
        "seq": ev.seq,
        "t_ns": ev.t_ns,
        "type": ev.type,
        "version": ev.version,
        "kind": ev.kind,
        "payload": ev.payload.to_dict(),
    }
    if ev.cause is not None:
        d["cause"] = ev.cause
    return d


def encode_event(ev: Event) -> bytes:
    return _dumps(event_dict(ev))


def decode_event(data: bytes) -> Event:
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CodecError(f"event is not JSON ({e})") from None
    try:
        sid, seq, t_ns, typ, ver, payload = (
            obj["session_id"], obj["seq"], obj["t_ns"], obj["type"], obj["version"], obj["payload"],
        )
    except (KeyError, TypeError):
        raise CodecError("event lacks its envelope (session_id, seq, t_ns, type, version, payload)") from None
    cause = obj.get("cause")
    if not (isinstance(seq, int) and isinstance(t_ns, int) and isinstance(sid, str) and isinstance(payload, dict)):
        raise CodecError("event envelope has fields of the wrong type")
    if cause is not None and (isinstance(cause, bool) or not isinstance(cause, int)):
        raise CodecError("event envelope has a cause that is not a seq (integer)")
    msg = decode_dict(typ, ver, payload)
    filled = tuple(sorted(set(msg.to_dict()) - set(payload))) if ver != msg.VERSION else ()
    return Event(sid, seq, t_ns, msg, cause, filled)


# ------------------------------------------------------------------------------------- json schema
#: the dtypes an encoded array may have (what the messages hold)
ARRAY_DTYPES = ("f8", "f4", "f2", "i8", "i4", "i2", "i1", "u8", "u4", "u2", "u1", "b1")


def _schema_of(hint: Any) -> dict[str, Any]:
    """The strict JSON Schema of a field: numbers as numbers (a float may also be one of the three
    non-finite spellings the encoder writes), fixed-length tuples as fixed-length arrays, literals as
    enums, objects closed (``additionalProperties: false``)."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return {"anyOf": [_schema_of(a) for a in args]}
    if origin is Literal:
        return {"enum": list(args)}
    if hint is type(None):
        return {"type": "null"}
    if hint is np.ndarray:
        return {
            "type": "object",
            "properties": {
                "dtype": {"enum": list(ARRAY_DTYPES)},
                "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
                "b64": {"type": "string", "contentEncoding": "base64"},
            },
            "required": ["dtype", "shape", "b64"],
            "additionalProperties": False,
        }
    if isinstance(hint, type) and issubclass(hint, Message):
        return payload_schema(hint)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _schema_of(args[0]) if args[0] is not Any else {}}
        return {
            "type": "array",
            "prefixItems": [_schema_of(a) for a in args],
            "items": False,
            "minItems": len(args),
            "maxItems": len(args),
        }
    if origin is list:
        item = args[0] if args else Any
        return {"type": "array", "items": _schema_of(item) if item is not Any else {}}
    if origin is dict:
        return {"type": "object", "additionalProperties": _schema_of(args[1])}
    if hint is float:
        return {"anyOf": [{"type": "number"}, {"enum": ["NaN", "Infinity", "-Infinity"]}]}
    if hint is int:
        return {"type": "integer"}
    if hint is bool:
        return {"type": "boolean"}
    if hint is str:
        return {"type": "string"}
    return {}


def payload_schema(cls: type[Message]) -> dict[str, Any]:
    hints = _hints(cls)
    fs = dataclasses.fields(cls)  # type: ignore[arg-type]
    return {
        "type": "object",
        "title": f"{cls.TYPE}/{cls.VERSION}",
        "properties": {f.name: _schema_of(hints[f.name]) for f in fs},
        "required": [
            f.name for f in fs if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        ],
        "additionalProperties": False,
    }


def event_schema(cls: type[Message]) -> bytes:
    """JSON Schema (bytes) of the enveloped event of one message type, registered in the MCAP file."""
    return _dumps(
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": f"auscultate.{cls.TYPE}/{cls.VERSION}",
            "type": "object",
            "properties": {
                "session_id": {"type": "string"},
                "seq": {"type": "integer", "minimum": 1},
                "t_ns": {"type": "integer", "minimum": 0},
                "type": {"const": cls.TYPE},
                "version": {"const": cls.VERSION},
                "kind": {"const": cls.KIND},
                "cause": {"type": "integer", "minimum": 1},
                "payload": payload_schema(cls),
            },
            "required": ["session_id", "seq", "t_ns", "type", "version", "kind", "payload"],
            "additionalProperties": False,
        }
    )


def all_message_types(kinds: Iterable[Kind] | None = None) -> list[type[Message]]:
    """Every registered message type (all of :mod:`auscultate.logs.messages`, which the package
    ``auscultate.logs`` imports first), optionally only those of the given kinds."""
    ks = set(kinds) if kinds is not None else None
    return [c for c in REGISTRY.values() if ks is None or c.KIND in ks]

"""Encode/decode round-trips of every message type (property-based), envelopes, upcasting, errors."""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from typing import Any, Literal

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import auscultate.logs.messages  # noqa: F401
from auscultate.logs import codec
from auscultate.logs.codec import (
    REGISTRY,
    CodecError,
    Event,
    NewerSchemaVersion,
    decode_event,
    decode_wire,
    encode_event,
    encode_wire,
)

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
TEXT = st.text(max_size=12)


def strategy_for(hint: Any) -> st.SearchStrategy[Any]:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*[strategy_for(a) for a in args])
    if hint is type(None):
        return st.none()
    if origin is Literal:
        return st.sampled_from(args)
    if hint is np.ndarray:
        dtype = st.sampled_from([np.float32, np.float64, np.int64, np.uint8])
        return st.tuples(dtype, st.lists(st.integers(0, 4), min_size=1, max_size=2)).flatmap(
            lambda ds: st.lists(st.integers(0, 200), min_size=int(np.prod(ds[1])), max_size=int(np.prod(ds[1]))).map(
                lambda xs, ds=ds: np.asarray(xs, dtype=ds[0]).reshape(ds[1])
            )
        )
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(strategy_for(args[0]), max_size=4).map(tuple)
        return st.tuples(*[strategy_for(a) for a in args])
    if origin is list:
        return st.lists(strategy_for(args[0]), max_size=4)
    if origin is dict:
        return st.dictionaries(TEXT, strategy_for(args[1]), max_size=3)
    if hint is float:
        return FLOATS
    if hint is int:
        return st.integers(-(2**53), 2**53)
    if hint is bool:
        return st.booleans()
    if hint is str:
        return TEXT
    raise AssertionError(f"no strategy for {hint}")


def message_strategy(cls: type) -> st.SearchStrategy[Any]:
    hints = typing.get_type_hints(cls)
    return st.builds(cls, **{f.name: strategy_for(hints[f.name]) for f in dataclasses.fields(cls)})


ALL = sorted(REGISTRY.values(), key=lambda c: c.TYPE)


def same(a: Any, b: Any) -> bool:
    return codec.encode_payload(a) == codec.encode_payload(b)


@pytest.mark.parametrize("cls", ALL, ids=[c.TYPE for c in ALL])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_message_round_trips_on_the_wire_and_in_the_log(cls, data):
    msg = data.draw(message_strategy(cls))
    back = decode_wire(encode_wire(msg), expect=cls)
    assert type(back) is cls and same(back, msg)
    ev = Event("sess", data.draw(st.integers(1, 10**9)), data.draw(st.integers(0, 2**62)), msg)
    ev2 = decode_event(encode_event(ev))
    assert (ev2.seq, ev2.t_ns, ev2.session_id, ev2.type) == (ev.seq, ev.t_ns, ev.session_id, ev.type)
    assert encode_event(ev2) == encode_event(ev)
    for f in dataclasses.fields(cls):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def test_type_names_are_stable_and_not_module_paths():
    for name, cls in REGISTRY.items():
        assert "." in name and not name.startswith(("logs", "statemachine")) and cls.VERSION >= 1
        assert cls.KIND in ("input", "decision", "request")


def test_malformed_payloads_are_rejected_with_a_clear_message():
    from auscultate.logs.messages import Audio, PressRequest

    with pytest.raises(CodecError, match="not JSON"):
        decode_wire(b"\xff\x00garbage")
    with pytest.raises(CodecError, match="expected an object"):
        decode_wire(b"[1,2,3]")
    with pytest.raises(CodecError, match="unknown message type"):
        decode_wire(json.dumps({"type": "nope.x", "version": 1, "payload": {}}).encode())
    good = json.loads(encode_wire(PressRequest(direction=(0, 0, -1), speed=0.03, force_target=7, force_limit=15, max_travel=0.1)))
    bad = dict(good, payload={**good["payload"], "speed": "fast"})
    with pytest.raises(CodecError, match="speed: expected a number"):
        decode_wire(json.dumps(bad).encode())
    missing = dict(good, payload={k: v for k, v in good["payload"].items() if k != "force_target"})
    with pytest.raises(CodecError, match="missing field 'force_target'"):
        decode_wire(json.dumps(missing).encode())
    with pytest.raises(CodecError, match="expected Audio"):
        decode_wire(json.dumps(good).encode(), expect=Audio)


def test_newer_versions_are_refused_and_older_ones_upcast():
    from auscultate.logs.codec import Message, message, register_upcaster

    @message("test.upcast_demo", 2, "decision")
    class Demo(Message):
        quality: float
        flags: tuple[str, ...]

    register_upcaster("test.upcast_demo", 1, lambda d: {"quality": d["q"], "flags": []})
    try:
        old = json.dumps({"type": "test.upcast_demo", "version": 1, "payload": {"q": 0.25}}).encode()
        got = decode_wire(old)
        assert isinstance(got, Demo) and got.quality == 0.25 and got.flags == ()
        newer = json.dumps({"type": "test.upcast_demo", "version": 3, "payload": {}}).encode()
        with pytest.raises(NewerSchemaVersion, match="newer version"):
            decode_wire(newer)
    finally:
        REGISTRY.pop("test.upcast_demo", None)


def test_quality_estimated_version_1_reads_with_no_window_scores():
    """Logs written before the estimator scored by windows (version 1) still read, as version 2."""
    from auscultate.logs.codec import decode_dict
    from auscultate.logs.messages import QualityEstimated

    v1 = {
        "structure": "heart",
        "region": "heart-aortic",
        "attempt": 1,
        "index": 3,
        "quality": 0.61,
        "flags": [],
        "features": {"kurtosis": 1.5},
    }
    got = decode_dict("exam.quality_estimated", 1, v1)
    assert isinstance(got, QualityEstimated) and got.windows == () and got.quality == 0.61
    now = QualityEstimated("heart", "front", "heart-aortic", 1, 3, 0.61, (), {"kurtosis": 1.5}, (0.7, 0.55, 0.6))
    back = decode_wire(encode_wire(now))
    assert back == now and back.windows == (0.7, 0.55, 0.6)


def test_quality_estimated_version_2_reads_with_the_side_of_its_region():
    """Logs written before the estimate carried its side (version 2) read as the current version (through
    version 3): the region is a landmark name, and the side is that landmark's."""
    from auscultate.logs.codec import decode_dict
    from auscultate.logs.messages import QualityEstimated
    from auscultate.planning.types import BACK_LANDMARKS, FRONT_LANDMARKS, NIPPLE_LANDMARKS

    def v2(region: str, structure: str) -> dict:
        return {
            "structure": structure,
            "region": region,
            "attempt": 2,
            "index": 7,
            "quality": 0.4,
            "flags": ["low_snr"],
            "features": {},
            "windows": [0.4],
        }

    regions = [(r, "front") for r in FRONT_LANDMARKS if r not in NIPPLE_LANDMARKS] + [(r, "back") for r in BACK_LANDMARKS]
    assert {s for _, s in regions} == {"front", "back"}
    for region, side in regions:
        got = decode_dict("exam.quality_estimated", 2, v2(region, region.split("-")[0]))
        assert isinstance(got, QualityEstimated) and got.VERSION == 4
        assert got.side == side, region
        assert got.model == ""  # version 4's model: unknown for a log written before it
        assert (got.region, got.attempt, got.index, got.flags, got.windows) == (region, 2, 7, ("low_snr",), (0.4,))
    # version 1 goes through both upcasters
    v1 = {k: v for k, v in v2("lung-back-lower-l", "lung").items() if k != "windows"}
    got = decode_dict("exam.quality_estimated", 1, v1)
    assert got.side == "back" and got.windows == ()


def test_quality_estimated_version_3_reads_with_an_unknown_model_and_says_what_was_filled():
    """Version 3 has no model: it reads as version 4 with ``model=""``, and the event says the field was
    filled in on read (replay does not compare what the log never held)."""
    from auscultate.logs.codec import Event, decode_event, encode_event
    from auscultate.logs.messages import QualityEstimated

    now = QualityEstimated(
        structure="heart", side="front", region="heart-mitral", attempt=1, index=3, quality=0.5, flags=(),
        features={"snr": 1.0}, windows=(0.5,), model="heart.joblib@sha256:ab",
    )
    raw = json.loads(encode_event(Event("s", 5, 10, now, cause=4)))
    assert raw["cause"] == 4 and raw["version"] == 4
    del raw["payload"]["model"]
    raw["version"] = 3
    back = decode_event(json.dumps(raw).encode())
    assert back.payload.model == "" and back.filled == ("model",) and back.cause == 4
    assert decode_event(encode_event(Event("s", 5, 10, now))).filled == ()


def test_compiled_decoder_builds_what_the_checked_decoder_builds() -> None:
    """The fast path of decode_dict (one compiled decoder per type) gives the objects _build gives, field
    types included, for every message of the replay fixtures; a bad payload still gets _build's error."""
    from pathlib import Path

    from auscultate.logs.integrity import scan_log

    def same(a: Any, b: Any) -> bool:
        if type(a) is not type(b):
            return False
        if isinstance(a, np.ndarray):
            return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
        if dataclasses.is_dataclass(a):
            return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
        if isinstance(a, (list, tuple)):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        return bool(a == b or (a != a and b != b))

    n = 0
    for path in sorted((Path(__file__).parent / "fixtures").glob("*/session.mcap")):
        for m in scan_log(path).messages:
            try:
                obj = json.loads(m.data)
            except ValueError:
                continue
            if not isinstance(obj, dict) or "payload" not in obj:
                continue
            cls = codec.message_class(obj["type"])
            if obj["version"] != cls.VERSION:
                continue
            assert same(codec._fast(cls)(obj["payload"]), codec._build(cls, obj["payload"], obj["type"]))
            n += 1
            if n % 50 == 1:  # a broken copy: the same error as before (the checked path's message)
                bad = dict(obj["payload"], unexpected_field=1)
                with pytest.raises(codec.CodecError, match="unknown field"):
                    codec.decode_dict(obj["type"], obj["version"], bad)
    assert n > 500

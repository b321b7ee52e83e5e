"""Deterministic replay of a logged session, for audit and as a regression test.

The same exam code runs again; a replay implementation of every device contract answers each request
with the reply the log recorded for it (or raises the fault the log recorded), the clock follows the
logged times, and the operator says what it said, at the same point of the exam. Every decision (and
every command sent to a device) of the re-run is compared with the logged one: its structure and every
value that is not a float exactly, its floats (scalars and arrays) to within a relative
:data:`FLOAT_RTOL` (``tolerance=0``: byte for byte). On the machine that wrote the log a replay is bit
for bit; on another CPU NumPy's vector math (``exp``, ``log``, reductions) may round differently in the
last bit (measured: the prior map 3e-16 relative, features 1e-12, later BO decisions up to 2e-11 apart
between two x86-64 machines with the same packages), and that is no change of what the exam decided. The report says
how many decisions were equal only to within the tolerance, and by how much at most.

With another protocol (``--config`` / ``--set``) the same logged inputs are replayed under the new
settings; the report says where the decisions part.
"""

from __future__ import annotations

import base64
import difflib
import json
import math
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from auscultate.adapters.contracts import (
    Arm,
    DepthCamera,
    DeviceError,
    DeviceFault,
    DeviceLost,
    Devices,
    DeviceTimeout,
    Operator,
    PayloadError,
    SimClock,
    Stethoscope,
)
from auscultate.logs import messages as m
from auscultate.logs.codec import Event, Message, encode_event, encode_payload, event_dict
from auscultate.logs.mcap_log import LogError, ReadReport, read_log
from auscultate.replay.memo import DerivationCache
from auscultate.statemachine.config import ExamConfig, config_from_json, load_config
from auscultate.statemachine.exam import Components, Exam, one_blas_thread

COMPARED_KINDS = ("decision", "request")
FLOAT_RTOL = 1e-9
"""Default relative tolerance for floats in a replay: 50x the largest cross-CPU rounding difference
measured on the fixtures (2e-11), far below any physical resolution of the exam (0.1 um, 1 ms, 0.001)."""
FLOAT_ATOL = 1e-12
"""Absolute floor of that tolerance, for values near zero (a skewness of 1e-17 against 3e-17)."""


def _float_close(x: float, y: float, rtol: float) -> tuple[bool, float]:
    if x == y or (math.isnan(x) and math.isnan(y)):
        return True, 0.0
    d = abs(x - y)
    rel = d / max(abs(x), abs(y))
    return bool(d <= rtol * max(abs(x), abs(y)) + FLOAT_ATOL * (rtol > 0)), rel


def _all_close(pairs: Any, rtol: float) -> tuple[bool, float]:
    worst = 0.0
    for x, y in pairs:
        ok, r = json_close(x, y, rtol)
        if not ok:
            return False, r
        worst = max(worst, r)
    return True, worst


def json_close(a: Any, b: Any, rtol: float) -> tuple[bool, float]:
    """Whether two decoded JSON payloads (arrays as ``{"dtype", "shape", "b64"}``) are the same decision:
    equal structure, keys, strings, ints, bools and non-float arrays, floats within ``rtol`` relative.
    Also returns the largest relative float difference seen (0.0 when bit-identical)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return False, math.inf
        if {"dtype", "shape", "b64"} <= a.keys():
            if a["dtype"] != b["dtype"] or a["shape"] != b["shape"]:
                return False, math.inf
            if a["b64"] == b["b64"]:
                return True, 0.0
            dt = np.dtype(a["dtype"])
            x = np.frombuffer(base64.b64decode(a["b64"]), dtype=dt).astype(np.float64, copy=False)
            y = np.frombuffer(base64.b64decode(b["b64"]), dtype=dt).astype(np.float64, copy=False)
            if dt.kind != "f" or x.shape != y.shape:
                return False, math.inf
            both_nan = np.isnan(x) & np.isnan(y)
            d = np.where(both_nan | (x == y), 0.0, np.abs(x - y))
            scale = np.maximum(np.abs(x), np.abs(y))
            with np.errstate(invalid="ignore", divide="ignore"):
                rel = np.where(d > 0, d / scale, 0.0)
            ok = bool(np.all(d <= rtol * scale + FLOAT_ATOL * (rtol > 0)))
            return ok, float(np.nanmax(rel)) if rel.size else 0.0
        return _all_close(((a[k], b[k]) for k in a), rtol)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return False, math.inf
        return _all_close(zip(a, b, strict=True), rtol)
    if isinstance(a, float) and isinstance(b, float):
        return _float_close(a, b, rtol)
    if type(a) is not type(b) or a != b:
        return False, math.inf
    return True, 0.0


class ReplayError(ValueError):
    """The log cannot be replayed (not an exam log, missing metadata)."""


class ReplayStop(BaseException):  # noqa: N818 - control flow out of the exam loop, not an error of the exam
    """The re-run asked for something the log cannot answer; stops the exam at once."""

    def __init__(self, why: str, seq: int, kind: str) -> None:
        super().__init__(why)
        self.why, self.seq, self.kind = why, seq, kind


class ReplayClock(SimClock):
    def set_ns(self, t_ns: int) -> None:
        self._t = int(t_ns)


_FAULTS: dict[str, type[DeviceError]] = {"timeout": DeviceTimeout, "lost": DeviceLost, "malformed": PayloadError}


class ReplayLog:
    """The logged request → reply pairs, per device family, and the operator's inputs by seq."""

    def __init__(
        self,
        events: Sequence[Event],
        clock: ReplayClock,
        next_seq: Callable[[], int],
        rtol: float = FLOAT_RTOL,
    ) -> None:
        self.clock = clock
        self.next_seq = next_seq
        self.rtol = rtol
        self.rounded = 0  # requests that matched the logged one only to within rtol
        self.max_rel_diff = 0.0
        self.pairs: dict[str, deque[tuple[Event, Event]]] = defaultdict(deque)
        self.operator: dict[int, Event] = {}
        self.states: deque[Event] = deque()
        self.histories: dict[int, m.WrenchHistory] = {}  # seq -> the force history logged there
        pending: Event | None = None
        for ev in events:
            p = ev.payload
            if isinstance(p, m.WrenchHistory):
                self.histories[ev.seq] = p
                continue
            if isinstance(p, m.ArmState) or (isinstance(p, m.DeviceFault) and p.request == "arm.state"):
                self.states.append(ev)
                continue
            if p.KIND == "request":
                pending = ev
            elif pending is not None and p.KIND == "input" and isinstance(p, m.DeviceFault | m.MoveResult | m.PressResult | m.Stopped | m.PointCloud | m.Audio):
                fam = pending.payload.TYPE.split(".")[0]
                self.pairs[fam].append((pending, ev))
                pending = None
            if isinstance(p, m.AbortRequest | m.PauseRequest | m.ConfirmPress) or (
                isinstance(p, m.ReviewDecision) and p.operator != "auto"
            ):
                self.operator[ev.seq] = ev

    def answer(self, family: str, req: Message) -> Any:
        seq = self.next_seq()
        q = self.pairs.get(family)
        if not q:
            raise ReplayStop(f"the exam sent {req.TYPE} but the log has no more {family} replies", seq, "exhausted")
        logged_req, reply = q.popleft()
        same = logged_req.payload.TYPE == req.TYPE
        if same and encode_payload(logged_req.payload) != encode_payload(req):
            same, rel = (
                json_close(json.loads(encode_payload(logged_req.payload)), json.loads(encode_payload(req)), self.rtol)
                if self.rtol > 0
                else (False, math.inf)
            )
            if same:
                self.rounded += 1
                self.max_rel_diff = max(self.max_rel_diff, rel)
        if not same:
            raise ReplayStop(
                f"the exam sent {req.TYPE} {_short(req)} where the log has {logged_req.payload.TYPE} {_short(logged_req.payload)}",
                seq,
                "request",
            )
        self.clock.set_ns(reply.t_ns)
        p = reply.payload
        if isinstance(p, m.DeviceFault):
            cls = _FAULTS.get(p.kind)
            if cls is not None:
                raise cls(p.device, p.detail)
            raise DeviceFault(p.device, p.detail, kind=p.kind)
        return p


def _short(msg: Message, n: int = 160) -> str:
    s = encode_payload(msg).decode()
    return s if len(s) <= n else s[:n] + "…"


class _ReplayArm(Arm):
    def __init__(self, log: ReplayLog, device_id: str) -> None:
        self.log, self._id = log, device_id
        self._last: m.ArmState | None = None

    @property
    def device_id(self) -> str:
        return self._id

    def home(self, req: m.HomeRequest) -> m.MoveResult:
        return self.log.answer("arm", req)  # type: ignore[no-any-return]

    def move_linear(self, req: m.MoveLinearRequest) -> m.MoveResult:
        return self.log.answer("arm", req)  # type: ignore[no-any-return]

    def press(self, req: m.PressRequest) -> m.PressResult:
        return self.log.answer("arm", req)  # type: ignore[no-any-return]

    def retract(self, req: m.RetractRequest) -> m.MoveResult:
        return self.log.answer("arm", req)  # type: ignore[no-any-return]

    def stop(self, req: m.StopRequest) -> m.Stopped:
        return self.log.answer("arm", req)  # type: ignore[no-any-return]

    def wrench_history(self, phase: str) -> m.WrenchHistory | None:
        """The force history the log holds at the seq the exam is at (none where the live exam logged none)."""
        h = self.log.histories.get(self.log.next_seq())
        return h if h is not None and h.phase == phase else None

    def state(self) -> m.ArmState:
        if not self.log.states:
            raise ReplayStop("the exam read the arm state but the log has no more samples", self.log.next_seq(), "exhausted")
        p = self.log.states.popleft().payload
        if isinstance(p, m.DeviceFault):
            raise _FAULTS.get(p.kind, DeviceFault)(p.device, p.detail)
        return p  # type: ignore[return-value]


class _ReplayCamera(DepthCamera):
    def __init__(self, log: ReplayLog, device_id: str) -> None:
        self.log, self._id = log, device_id

    @property
    def device_id(self) -> str:
        return self._id

    def scan(self, req: m.ScanRequest) -> m.PointCloud:
        return self.log.answer("camera", req)  # type: ignore[no-any-return]


class _ReplayStethoscope(Stethoscope):
    def __init__(self, log: ReplayLog, device_id: str) -> None:
        self.log, self._id = log, device_id

    @property
    def device_id(self) -> str:
        return self._id

    def record(self, req: m.RecordRequest) -> m.Audio:
        return self.log.answer("stethoscope", req)  # type: ignore[no-any-return]


class _ReplayOperator(Operator):
    def __init__(self, log: ReplayLog, device_id: str) -> None:
        self.log, self._id = log, device_id

    @property
    def device_id(self) -> str:
        return self._id

    def poll(self) -> list[Any]:
        out = []
        seq = self.log.next_seq()
        while seq in self.log.operator:
            out.append(self.log.operator.pop(seq).payload)
            seq += 1
        return out


# ------------------------------------------------------------------------------------------ report
@dataclass
class Divergence:
    seq: int
    type: str
    logged: str
    new: str
    diff: str

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "type": self.type, "logged": self.logged, "new": self.new, "diff": self.diff}


@dataclass
class ReplayReport:
    path: Path
    compared: int = 0
    identical: bool = True
    divergences: list[Divergence] = field(default_factory=list)
    tolerance: float = FLOAT_RTOL
    rounded: int = 0  # decisions (and device requests) equal only to within the float tolerance
    max_rel_diff: float = 0.0
    logged_decisions: int = 0
    stopped: str = ""
    log_note: str = ""
    sim_time_s: float = 0.0
    cut_at: int = 0  # the log ends (cut short) or is damaged at this seq: only the decisions before it were compared
    damaged: bool = False  # events are missing because a chunk is corrupt (not only cut short)

    def to_dict(self) -> dict[str, Any]:
        return {
            "log": str(self.path),
            "identical": self.identical,
            "bit_identical": self.identical and self.rounded == 0,
            "tolerance": self.tolerance,
            "rounded": self.rounded,
            "max_rel_diff": self.max_rel_diff,
            "compared": self.compared,
            "logged_decisions": self.logged_decisions,
            "divergences": [d.to_dict() for d in self.divergences],
            "stopped": self.stopped,
            "log_note": self.log_note,
            "sim_time_s": self.sim_time_s,
            "cut_at": self.cut_at,
            "damaged": self.damaged,
        }


def _pretty(ev: Event | None) -> str:
    if ev is None:
        return "(nothing)"
    return json.dumps(json.loads(encode_event(ev)), sort_keys=True, indent=1)


def _diff(a: Event | None, b: Event | None) -> str:
    la, lb = _pretty(a).splitlines(), _pretty(b).splitlines()
    lines = [ln for ln in difflib.unified_diff(la, lb, "logged", "replayed", lineterm="", n=0) if not ln.startswith("@@")]
    return "\n".join(x if len(x) < 200 else x[:200] + "…" for x in lines[:24])


def _neutral_config(ev: Event) -> Event:
    if isinstance(ev.payload, m.ExamStarted):
        return Event(ev.session_id, ev.seq, ev.t_ns, ev.payload.replace(config_sha256=""), ev.cause, ev.filled)
    return ev


def _as_logged(logged: Event, new: Event) -> bytes:
    """The re-run's event as the logged one's writer would have written it: without a cause where the
    log has none (written before causes were recorded), without the fields an upcaster filled in."""
    d = event_dict(new)
    if logged.cause is None:
        d.pop("cause", None)
    if logged.filled:
        d["payload"] = {k: v for k, v in d["payload"].items() if k not in logged.filled}
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False).encode() if (
        logged.cause is None or logged.filled
    ) else encode_event(new)


def _logged_bytes(ev: Event) -> bytes:
    if not ev.filled:
        return encode_event(ev)
    d = event_dict(ev)
    d["payload"] = {k: v for k, v in d["payload"].items() if k not in ev.filled}
    return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def compare(logged: Sequence[Event], new: Sequence[Event], stop_at_first: bool, rep: ReplayReport,
            changed_config: bool = False) -> None:
    """Compare decisions and commands in order, floats to within ``rep.tolerance`` (module docstring).
    Under a deliberately changed protocol, the config hash in ``exam.started`` is expected to differ and
    is not reported. A log written by an older version is compared on what it holds (see
    :func:`_as_logged`)."""
    a = [e for e in logged if e.kind in COMPARED_KINDS]
    b = [e for e in new if e.kind in COMPARED_KINDS]
    if changed_config:
        a, b = [_neutral_config(e) for e in a], [_neutral_config(e) for e in b]
    rep.logged_decisions = len(a)
    n = min(len(a), len(b))
    for i in range(n):
        ea, eb = a[i], b[i]
        ba, bb = _logged_bytes(ea), _as_logged(ea, eb)
        same, rel = (True, 0.0) if ba == bb else (False, math.inf)
        if not same and rep.tolerance > 0:
            same, rel = json_close(json.loads(ba), json.loads(bb), rep.tolerance)
            if same:
                rep.rounded += 1
                rep.max_rel_diff = max(rep.max_rel_diff, rel)
        if not same:
            rep.divergences.append(Divergence(ea.seq, ea.type, _short(ea.payload), _short(eb.payload), _diff(ea, eb)))
            if stop_at_first:
                break
        else:
            rep.compared += 1
    if not rep.divergences and len(a) != len(b):
        i = n
        la: Event | None = a[i] if i < len(a) else None
        lb: Event | None = b[i] if i < len(b) else None
        first = la if la is not None else lb
        assert first is not None
        rep.divergences.append(
            Divergence(first.seq, first.type, _short(la.payload) if la else "(log ends)",
                       _short(lb.payload) if lb else "(re-run ends)", _diff(la, lb))
        )
    rep.identical = not rep.divergences


def replay_events(
    events: Sequence[Event],
    metadata: dict[str, dict[str, str]],
    *,
    cfg: ExamConfig | None = None,
    components: Components | None = None,
    stop_at_first: bool = True,
    path: Path = Path("<events>"),
    tolerance: float = FLOAT_RTOL,
    cut_at: int = 0,
    cache: DerivationCache | None = None,
) -> tuple[ReplayReport, list[Event]]:
    """Re-run the exam on the logged inputs; returns the report and the re-run's events. ``tolerance``:
    relative tolerance for floats (0: byte for byte). ``cut_at``: the log ends at this seq (cut short or
    damaged): only the events before it are used, only the decisions before it compared, and the re-run
    needing more than the log holds from there on is no divergence. Without ``components`` the exam's
    default components are used, loaded once per process (the models take ~0.8 s to load); ``cache`` lets
    their registrations and scores reuse earlier derivations of the same input by the same code
    (:mod:`auscultate.replay.memo`)."""
    if not (isinstance(tolerance, int | float) and 0.0 <= tolerance < 1e-3):
        raise ReplayError(f"tolerance must be a relative float tolerance in [0, 1e-3), got {tolerance!r}; 0 compares byte for byte")
    try:
        exam_meta = metadata["exam"]
        seed = int(exam_meta["seed"])
        sid = exam_meta["session_id"]
        patient = exam_meta.get("patient", "unknown")
        logged_cfg = config_from_json(metadata["protocol"]["config"])
    except (KeyError, ValueError) as e:
        raise ReplayError(f"{path}: the log lacks the exam metadata needed to replay it ({e}); was it written by `auscultate exam`?") from None
    started = [e.payload for e in events if isinstance(e.payload, m.ExamStarted)]
    if started:
        patient = started[0].patient
    changed = cfg is not None and cfg.sha256() != logged_cfg.sha256()
    cfg = cfg or logged_cfg
    rep = ReplayReport(path, tolerance=float(tolerance), cut_at=int(cut_at))
    if cut_at:
        events = [e for e in events if e.seq < cut_at]
    clock = ReplayClock()
    new: list[Event] = []
    holder: list[Exam] = []
    log = ReplayLog(events, clock, lambda: holder[0]._seq + 1 if holder else 1, rtol=float(tolerance))
    ids = {p.device: p.device_id for p in (e.payload for e in events) if isinstance(p, m.DeviceIdentity)}
    devices = Devices(
        arm=_ReplayArm(log, ids.get("arm", "arm")),
        camera=_ReplayCamera(log, ids.get("camera", "camera")),
        stethoscope=_ReplayStethoscope(log, ids.get("stethoscope", "stethoscope")),
        operator=_ReplayOperator(log, ids.get("operator", "operator")),
    )
    dry_run = exam_meta.get("dry_run") == "true"  # `exam --dry-run`: the same wrapped policy, no presses
    if components is None:
        components = _default_components()
        if cache is not None:
            components = cache.components(components)
    if dry_run:
        from auscultate.statemachine.dryrun import dry_run_components

        components = dry_run_components(components)
    exam = Exam(cfg, devices, clock, seed=seed, session_id=sid, patient=patient, components=components,
                on_event=new.append, dry_run=dry_run)
    holder.append(exam)
    stop_seq = 0
    try:
        with one_blas_thread():
            exam.run()
    except ReplayStop as e:
        rep.stopped = f"stopped at seq {e.seq}: {e.why}"
        stop_seq = e.seq
    rep.sim_time_s = clock.now_ns() / 1e9
    at_the_cut = bool(cut_at) and stop_seq >= cut_at  # the re-run went on to where the log ends: no divergence
    compare(events, [e for e in new if e.seq < cut_at] if cut_at else new, stop_at_first, rep, changed_config=changed)
    rep.rounded += log.rounded
    rep.max_rel_diff = max(rep.max_rel_diff, log.max_rel_diff)
    if rep.stopped and rep.identical and not at_the_cut:
        # everything compared was identical, but the re-run needed more than the log holds
        rep.identical = False
        rep.divergences.append(Divergence(new[-1].seq + 1 if new else 1, "auscultate.replay.stopped", "", rep.stopped, ""))
    return rep, new


_DEFAULT_COMPONENTS: list[Components] = []


def _default_components() -> Components:
    """The exam's default components, made once per process (pure functions and the loaded models)."""
    if not _DEFAULT_COMPONENTS:
        from auscultate.statemachine.exam import default_components

        _DEFAULT_COMPONENTS.append(default_components())
    return _DEFAULT_COMPONENTS[0]


def replay_log(
    path: Path,
    *,
    config: Path | None = None,
    overrides: Sequence[str] = (),
    stop_at_first: bool = True,
    components: Components | None = None,
    tolerance: float = FLOAT_RTOL,
    cache: DerivationCache | None = None,
) -> ReplayReport:
    path = Path(path)
    rr = ReadReport(path)
    try:
        events = read_log(path, rr)
    except LogError:
        raise
    if not events:
        raise ReplayError(f"{path}: the log holds no events; nothing to replay")
    cfg = None
    if config is not None or overrides:
        base = config_from_json(rr.metadata.get("protocol", {}).get("config", "{}")).to_dict() if config is None else None
        cfg = load_config(config, list(overrides), base=_as_toml_dict(base) if base else None)
    rep, _ = replay_events(
        events, rr.metadata, cfg=cfg, components=components, stop_at_first=stop_at_first, path=path, tolerance=tolerance,
        cut_at=rr.cut_at,
        cache=cache,
    )
    rep.damaged = rr.corrupt
    if rr.note:
        rep.log_note = rr.note
    return rep


def _as_toml_dict(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else (_as_toml_dict(v) if isinstance(v, dict) else v)) for k, v in d.items()}


def format_report(rep: ReplayReport, all_: bool = False) -> str:
    lines = []
    if rep.log_note:
        lines.append(f"note: {rep.log_note}")
    if rep.identical and rep.cut_at:
        how = "damaged (a corrupt chunk)" if rep.damaged else "cut short"
        lines.append(f"{how} at seq {rep.cut_at}: {rep.compared} decisions identical"
                     f" (of the {rep.logged_decisions} logged before it; the rest of the exam is not in the log)")
    elif rep.identical:
        lines.append(f"identical: {rep.compared} decisions")
    if rep.identical:
        if rep.rounded:
            lines.append(
                f"  {rep.rounded} of them (decisions or device commands) equal to within {rep.tolerance:g} relative,"
                f" not bit for bit (largest float difference {rep.max_rel_diff:.1e}): floating-point rounding,"
                " as on another CPU; --tolerance 0 compares byte for byte"
            )
        return "\n".join(lines)
    lines.append(f"diverged after {rep.compared} identical decisions (of {rep.logged_decisions} logged)")
    if rep.stopped:
        lines.append(rep.stopped)
    for d in rep.divergences if all_ else rep.divergences[:1]:
        lines.append(f"first divergence at seq {d.seq} ({d.type})" if d is rep.divergences[0] else f"divergence at seq {d.seq} ({d.type})")
        lines.append(f"  logged: {d.logged}")
        lines.append(f"  new:    {d.new}")
        if d.diff:
            lines.append("  diff:")
            lines.extend("    " + ln for ln in d.diff.splitlines())
    if not all_ and len(rep.divergences) > 1:
        lines.append(f"({len(rep.divergences) - 1} more; use --all)")
    return "\n".join(lines)

"""Zenoh clients of the device services: ZenohArm, ZenohCamera, ZenohStethoscope, ZenohOperator.

Each implements its contract of :mod:`auscultate.adapters.contracts` over the key expressions of ``docs/zenoh.md``.
A request is one ``get`` on ``auscultation/<cell>/<device>/<op>`` with ``encode_wire(request)`` as payload:

* no reply within the request's timeout (:class:`Timeouts`) -> :class:`DeviceTimeout`;
* the device's liveliness token ``<device>/alive`` disappears (before or during a request) ->
  :class:`DeviceLost`;
* an error reply (a ``device.fault`` message) -> :class:`DeviceFault` with the device's fault kind, or
  :class:`PayloadError` when the device says our request was malformed;
* a reply that does not decode as the expected message -> :class:`PayloadError`;
* ``connect()`` without a session to the endpoint or without the device's token -> :class:`DeviceNotConnected`.

Simulated time: the exam's clock is advanced by the durations the replies carry (move, press, retract,
home: ``duration_s``; record: ``seconds``; scan: :data:`auscultate.adapters.sim.camera.SCAN_DURATION_S`), exactly as
the in-process simulated devices advance it, so an exam sees the same times either way (a real clock
ignores ``advance``). The arm's state stream (``arm/joint_state``) is buffered by the subscriber callback
and delivered to ``subscribe()`` callbacks on the caller's thread when a request completes, with
``t_ns`` re-based onto the exam's clock.

Waiting uses ``queue.Queue.get`` with a short poll so a lost token interrupts a long request; the wait
is bounded by Zenoh's own query timeout (this module never reads the wall clock).

Replies only from the device server: ``connect()`` asks ``<device>/identity`` of every queryable (query
target ``ALL``, no consolidation) and refuses (:class:`DeviceNotConnected`) when more than one Zenoh session
answers; the one that does is the device server, and every later reply whose ``replier_id`` is another
session's is dropped (counted in ``rejected_replies``), so a client that declares a queryable on a device
key cannot answer for the device (without TLS this is no authentication: it stops forged replies from a
session that appears after the exam connected; ``docs/deployment.md`` has the access list that stops the
rest).

The arm lease (:meth:`ZenohArm.acquire_lease`): the exam declares the liveliness token
``arm/lease/<lease id>`` and asks ``arm/lease``; every arm request then carries the lease id as its Zenoh
attachment (the payloads are unchanged). :class:`LeaseRefused` names the exam that holds the arm.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import zenoh

from auscultate.adapters.contracts import (
    Arm,
    Clock,
    DepthCamera,
    DeviceFault,
    DeviceLost,
    DeviceNotConnected,
    DeviceTimeout,
    Operator,
    OperatorInput,
    PayloadError,
    Stethoscope,
)
from auscultate.adapters.zenoh.config import (
    DEFAULT_ENDPOINT,
    TlsSettings,
    ZenohSettings,
    check_cell,
    device_key,
    open_session,
    undeclare,
)
from auscultate.logs.codec import CodecError, Message, decode_wire, encode_wire
from auscultate.logs.messages import (
    AbortRequest,
    ArmState,
    Audio,
    ConfirmPress,
    DeviceIdentity,
    HomeRequest,
    MoveLinearRequest,
    MoveResult,
    PauseRequest,
    PointCloud,
    PressRequest,
    PressResult,
    RecordRequest,
    RetractRequest,
    ReviewDecision,
    ScanRequest,
    Stopped,
    StopRequest,
)
from auscultate.logs.messages import DeviceFault as FaultMsg

__all__ = [
    "LeaseRefused",
    "Timeouts",
    "ZenohArm",
    "ZenohCamera",
    "ZenohLink",
    "ZenohOperator",
    "ZenohStethoscope",
    "send_operator",
]

T = TypeVar("T", bound=Message)
_POLL_S = 0.02


@dataclass(frozen=True)
class Timeouts:
    """Reply timeouts in seconds (``docs/zenoh.md``): fixed ones, and margins for duration-based ones.

    move / home / retract: ``2 * expected + margin``; press: ``2 * (max_travel / speed + hold_s + 6) +
    margin``; record: ``seconds + record_margin``; scan: ``scan``; stop / state / identity: ``short``.
    """

    scan: float = 10.0
    record_margin: float = 5.0
    margin: float = 2.0
    short: float = 2.0
    connect: float = 5.0
    scale: float = 1.0  # multiply every timeout (tests use < 1)

    def __post_init__(self) -> None:
        for k in ("scan", "record_margin", "margin", "short", "connect", "scale"):
            v = getattr(self, k)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Timeouts.{k}={v!r} must be a positive number of seconds")


class ZenohLink:
    """One Zenoh session shared by the device clients of a process (opened on first ``connect``).

    ``connect`` is the endpoint of the devices process (``tcp/127.0.0.1:7447``); the session is a
    ``client`` by default (everything is routed by the devices process), loopback only unless
    ``allow_non_loopback``.
    """

    def __init__(
        self,
        connect: str | Sequence[str] = DEFAULT_ENDPOINT,
        *,
        mode: str = "client",
        allow_non_loopback: bool = False,
        session: zenoh.Session | None = None,
        tls: TlsSettings | None = None,
    ) -> None:
        self.settings = ZenohSettings.of(mode, connect=connect, allow_non_loopback=allow_non_loopback, tls=tls)  # type: ignore[arg-type]
        self.settings.validate()
        self._session = session
        self._owned = session is None
        self._users = 0
        self._lock = threading.Lock()
        self._halts = 0  # interrupt() count: a query cut short when it changes while the query waits
        self._halt_reason = ""

    def interrupt(self, reason: str) -> None:
        """Cut short every query waiting now (not later ones): each raises a ``safety_stop`` DeviceFault
        within one poll period (20 ms). Called from any thread, e.g. by the exam's stream watch when a
        state sample breaks the limits while it waits for a 10 s recording."""
        with self._lock:
            self._halt_reason = reason
            self._halts += 1

    def halt_mark(self) -> int:
        return self._halts

    def halted_since(self, mark: int) -> str | None:
        """The reason of an interrupt after ``mark`` (from :meth:`halt_mark`), or None."""
        return self._halt_reason if self._halts != mark else None

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise DeviceNotConnected("zenoh", "the link is not open; call connect() first")
        return self._session

    def acquire(self, device: str) -> zenoh.Session:
        with self._lock:
            if self._session is None:
                try:
                    self._session = open_session(self.settings)
                except ConnectionError as e:
                    raise DeviceNotConnected(device, str(e)) from None
            self._users += 1
            return self._session

    def release(self) -> None:
        with self._lock:
            self._users = max(0, self._users - 1)
            if self._users == 0 and self._owned and self._session is not None:
                try:
                    self._session.close()
                except zenoh.ZError:
                    pass
                self._session = None


class LeaseRefused(DeviceFault):
    """The arm is leased by another exam (``holder``); the message names it."""

    kind = "leased"

    def __init__(self, detail: str, holder: str = "") -> None:
        super().__init__("arm", detail, kind="leased")
        self.holder = holder


def _replier(r: zenoh.Reply) -> str | None:
    rid = r.replier_id
    return str(rid.zid) if rid is not None else None


def _query(
    session: zenoh.Session, key: str, payload: bytes | None, timeout_s: float, attachment: bytes | None
) -> queue.Queue[zenoh.Reply | None]:
    """Send one query to every replier (target ALL, no consolidation); its replies arrive on the returned
    queue, then ``None`` when Zenoh ends the query."""
    q: queue.Queue[zenoh.Reply | None] = queue.Queue()
    handler = zenoh.handlers.Callback(q.put, lambda: q.put(None))
    session.get(
        key,
        handler,
        payload=payload,
        timeout=timeout_s,
        attachment=attachment,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    return q


def _get(
    session: zenoh.Session,
    key: str,
    payload: bytes | None,
    timeout_s: float,
    lost: threading.Event | None,
    device: str,
    *,
    attachment: bytes | None = None,
    accept_from: str | None = None,
    on_rejected: Callable[[zenoh.Reply], None] | None = None,
    link: ZenohLink | None = None,
) -> zenoh.Reply:
    """One query; returns the first reply (from session ``accept_from`` only, when given: others are
    passed to ``on_rejected`` and skipped) or raises DeviceTimeout / DeviceLost, or a ``safety_stop``
    DeviceFault when ``link`` is interrupted while it waits."""
    mark = link.halt_mark() if link is not None else 0
    q = _query(session, key, payload, timeout_s, attachment)
    while True:
        if lost is not None and lost.is_set():
            raise DeviceLost(device, f"liveliness token of {device} disappeared while waiting for {key}")
        why = link.halted_since(mark) if link is not None else None
        if why is not None:
            raise DeviceFault(device, f"{why} (the wait for {key} was cut short)", kind="safety_stop")
        try:
            r = q.get(timeout=_POLL_S)
        except queue.Empty:
            continue
        if r is None:
            if lost is not None and lost.is_set():
                raise DeviceLost(device, f"liveliness token of {device} disappeared while waiting for {key}")
            raise DeviceTimeout(
                device, f"no reply from {key} within {timeout_s:.1f} s (or no device answers there)"
            )
        if accept_from is not None:
            who = _replier(r)
            router_timeout = who is None and r.err is not None and r.err.payload.to_bytes() == b"Timeout"
            if who != accept_from and not router_timeout:
                if on_rejected is not None:
                    on_rejected(r)
                continue
        return r


def _get_all(
    session: zenoh.Session, key: str, timeout_s: float, device: str, attachment: bytes | None = None
) -> list[zenoh.Reply]:
    """Every reply to one query (target ALL, no consolidation) until Zenoh ends it."""
    q = _query(session, key, None, timeout_s, attachment)
    out: list[zenoh.Reply] = []
    while True:
        try:
            r = q.get(timeout=timeout_s + 5.0)
        except queue.Empty:
            raise DeviceTimeout(device, f"the query {key} did not end within {timeout_s + 5.0:.1f} s") from None
        if r is None:
            return out
        out.append(r)


def _decode_reply(device: str, key: str, r: zenoh.Reply, expect: type[T]) -> T:
    if r.ok is None:
        err = r.err
        data = err.payload.to_bytes() if err is not None else b""
        if data == b"Timeout":  # a Zenoh router in between answers an expired query with this error
            raise DeviceTimeout(device, f"no reply from {key} within its timeout (expired at the router)")
        try:
            f = decode_wire(data, expect=FaultMsg)
        except CodecError as e:
            raise PayloadError(device, f"undecodable error reply from {key}: {e}") from None
        if f.kind == "malformed":
            raise PayloadError(f.device or device, f.detail, kind="malformed")
        raise DeviceFault(f.device or device, f.detail, kind=f.kind)
    try:
        return decode_wire(r.ok.payload.to_bytes(), expect=expect)  # type: ignore[no-any-return]
    except CodecError as e:
        raise PayloadError(device, f"undecodable reply from {key}: {e}") from None


class _ZenohDevice:
    """Shared machinery of the device clients: session, liveliness, requests."""

    family = "device"

    def __init__(self, link: ZenohLink, cell: str, clock: Clock, timeouts: Timeouts | None = None) -> None:
        self.link = link
        self.cell = check_cell(cell)
        self.clock = clock
        self.timeouts = timeouts or Timeouts()
        self._session: zenoh.Session | None = None
        self._lost = threading.Event()
        self._alive = threading.Event()
        self._liveliness_sub: Any = None
        self._remote_id = ""
        #: the Zenoh session id of the device server (learnt at connect); replies from others are dropped
        self.server_zid: str | None = None
        self.rejected_replies = 0

    @property
    def device_id(self) -> str:
        return self._remote_id or f"{self.family}-zenoh-{self.cell}"

    @property
    def identity(self) -> dict[str, str]:
        """What the device server said of the device it serves (driver, serial, firmware, SDK, the cell
        file's entry), learnt at connect; empty before."""
        import json

        d = getattr(self, "_remote_detail", "")
        try:
            v = json.loads(d) if d else {}
        except ValueError:
            return {"detail": d}
        return {str(k): str(x) for k, x in v.items()} if isinstance(v, dict) else {"detail": d}

    def _key(self, op: str) -> str:
        return device_key(self.cell, self.family, op)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self._lost.set()
            self._alive.clear()
        else:
            self._alive.set()
            self._lost.clear()

    def connect(self) -> None:
        if self._session is not None:
            return
        session = self.link.acquire(self.family)
        try:
            self._liveliness_sub = session.liveliness().declare_subscriber(
                self._key("alive"), self._on_liveliness, history=True
            )
            # The token arrives through the history of the subscriber once the session's routes are up
            # (a liveliness get right after opening a client session can miss it).
            if not self._alive.wait(self.timeouts.connect * self.timeouts.scale):
                raise DeviceNotConnected(
                    self.family,
                    f"no {self.family} is serving under {self._key('')} (no liveliness token within "
                    f"{self.timeouts.connect * self.timeouts.scale:.1f} s)",
                )
            self._session = session
            self.server_zid = self._find_server(session)
            ident = self._request("identity", None, DeviceIdentity, self.timeouts.short)
            self._remote_id = ident.device_id
            self._remote_detail = ident.detail
        except BaseException:
            self._session = None
            undeclare(self._liveliness_sub)
            self._liveliness_sub = None
            self.link.release()
            raise

    def _find_server(self, session: zenoh.Session) -> str | None:
        """The one Zenoh session that answers ``<device>/identity``; two or more: refuse to connect."""
        key = self._key("identity")
        replies = _get_all(session, key, self.timeouts.short * self.timeouts.scale, self.family)
        zids = sorted({z for z in (_replier(r) for r in replies) if z is not None})
        if len(zids) > 1:
            raise DeviceNotConnected(
                self.family,
                f"{len(zids)} Zenoh sessions answer {key} ({', '.join(zids)}): only the device server may; "
                "another process is answering for the device (a forger, or a second device server on this cell)",
            )
        return zids[0] if zids else None

    def _rejected(self, r: zenoh.Reply) -> None:
        self.rejected_replies += 1

    def disconnect(self) -> None:
        if self._session is None:
            return
        undeclare(self._liveliness_sub)
        self._liveliness_sub = None
        self._session = None
        self.link.release()

    def _request(self, op: str, req: Message | None, expect: type[T], timeout_s: float) -> T:
        if self._session is None:
            raise DeviceNotConnected(self.family, "not connected; call connect() first")
        if self._lost.is_set():
            raise DeviceLost(
                self.family, f"the {self.family} left (its liveliness token {self._key('alive')} is gone)"
            )
        key = self._key(op)
        payload = encode_wire(req) if req is not None else None
        r = _get(
            self._session,
            key,
            payload,
            timeout_s * self.timeouts.scale,
            self._lost,
            self.family,
            attachment=self._attachment(),
            accept_from=self.server_zid,
            on_rejected=self._rejected,
            link=self.link,
        )
        return _decode_reply(self.family, key, r, expect)

    def _attachment(self) -> bytes | None:
        return None

    def request_raw(self, op: str, payload: bytes, timeout_s: float = 2.0) -> zenoh.Reply:
        """Send raw bytes to ``op`` (diagnostics and tests of malformed payloads)."""
        if self._session is None:
            raise DeviceNotConnected(self.family, "not connected; call connect() first")
        return _get(
            self._session,
            self._key(op),
            payload,
            timeout_s,
            self._lost,
            self.family,
            attachment=self._attachment(),
            accept_from=self.server_zid,
            on_rejected=self._rejected,
        )


class ZenohArm(_ZenohDevice, Arm):
    """Arm client (see the module docstring)."""

    family = "arm"

    def __init__(self, link: ZenohLink, cell: str, clock: Clock, timeouts: Timeouts | None = None) -> None:
        super().__init__(link, cell, clock, timeouts)
        self._callbacks: list[Callable[[ArmState], None]] = []
        self._watchers: list[Callable[[ArmState], None]] = []  # called on the Zenoh thread (tripwires)
        self._buffer: queue.Queue[ArmState] = queue.Queue()
        self._stream_sub: Any = None
        self._pose: tuple[float, ...] | None = None
        #: the lease id this client's requests carry (``acquire_lease``), and its liveliness token
        self.lease_id: str | None = None
        self._lease_token: Any = None

    def connect(self) -> None:
        super().connect()
        if self._stream_sub is None and self._session is not None:
            self._stream_sub = self._session.declare_subscriber(self._key("joint_state"), self._on_state)

    def disconnect(self) -> None:
        undeclare(self._stream_sub)
        self._stream_sub = None
        self.release_lease()
        super().disconnect()

    def _attachment(self) -> bytes | None:
        return self.lease_id.encode() if self.lease_id else None

    def acquire_lease(self, session_id: str) -> str:
        """Lease the arm for exam ``session_id`` before moving it; returns the lease id.

        Declares the liveliness token ``arm/lease/<session_id>-<this Zenoh session's id>`` (unique even when
        two exams have the same session id) and asks ``arm/lease``. Raises :class:`LeaseRefused` when
        another exam holds the arm (the message names it). The lease lasts as long as the token: until
        :meth:`release_lease`, ``disconnect`` or the end of this process.
        """
        if self._session is None:
            raise DeviceNotConnected(self.family, "not connected; call connect() first")
        if self.lease_id is not None:
            return self.lease_id
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in session_id) or "exam"
        lease_id = f"{safe}-{self._session.zid()}"
        token = self._session.liveliness().declare_token(f"{self._key('lease')}/{lease_id}")
        self.lease_id = lease_id
        self._lease_token = token
        try:
            self._request("lease", None, DeviceIdentity, self.timeouts.short + 2.0)
        except DeviceFault as e:
            self.release_lease()
            if e.kind == "leased":
                holder = e.detail.split("leased by exam ", 1)[-1].split(";", 1)[0]
                raise LeaseRefused(e.detail, holder=holder) from None
            raise
        except BaseException:
            self.release_lease()
            raise
        return lease_id

    def release_lease(self) -> None:
        """Undeclare the lease token (the server stops the arm and frees the lease when it sees it go)."""
        token, self._lease_token = self._lease_token, None
        self.lease_id = None
        undeclare(token)

    def _on_state(self, sample: zenoh.Sample) -> None:  # Zenoh thread: decode and buffer, tripwires now
        try:
            st = decode_wire(sample.payload.to_bytes(), expect=ArmState)
        except CodecError:
            return
        for cb in self._watchers:
            cb(st)
        self._buffer.put(st)

    def subscribe(self, callback: Callable[[ArmState], None]) -> None:
        self._callbacks.append(callback)

    def watch(self, callback: Callable[[ArmState], None]) -> None:
        """On the Zenoh thread, as each sample arrives (``callback`` must not block)."""
        self._watchers.append(callback)

    def _deliver(self) -> None:
        batch: list[ArmState] = []
        while True:
            try:
                batch.append(self._buffer.get_nowait())
            except queue.Empty:
                break
        if not batch:
            return
        self._pose = batch[-1].pose
        offset = self.clock.now_ns() - max(s.t_ns for s in batch)
        for s in batch:
            st = s.replace(t_ns=s.t_ns + offset)
            for cb in list(self._callbacks):
                cb(st)

    def _move(self, op: str, req: Message, expected_s: float) -> MoveResult:
        r = self._request(op, req, MoveResult, 2.0 * expected_s + self.timeouts.margin)
        self.clock.advance(r.duration_s)
        self._pose = r.pose
        self._deliver()
        return r

    def _expected_move(self, pose: Sequence[float], v_max: float, w_max: float) -> float:
        from auscultate.planning.motion import MotionError, linear_move_duration

        cur = self._pose
        try:
            if cur is None:
                cur = self.state().pose
            return linear_move_duration(cur, pose, v_max, w_max)
        except (MotionError, DeviceFault, PayloadError, DeviceTimeout):
            return 1.5 / max(v_max, 1e-3)

    def home(self, req: HomeRequest) -> MoveResult:
        expected = 2.0 * math.pi / max(req.w_max, 1e-3) if math.isfinite(req.w_max) else 60.0
        if math.isfinite(req.v_max) and req.v_max > 0:
            expected = max(expected, 1.5 / req.v_max)
        return self._move("home", req, min(expected, 300.0))

    def move_linear(self, req: MoveLinearRequest) -> MoveResult:
        return self._move("move_linear", req, min(self._expected_move(req.pose, req.v_max, req.w_max), 300.0))

    def retract(self, req: RetractRequest) -> MoveResult:
        expected = (
            req.distance / req.speed if (req.speed > 0 and math.isfinite(req.distance / req.speed)) else 1.0
        )
        return self._move("retract", req, min(abs(expected), 300.0))

    def press(self, req: PressRequest) -> PressResult:
        expected = 60.0
        if req.speed > 0 and math.isfinite(req.max_travel / req.speed) and math.isfinite(req.hold_s):
            expected = req.max_travel / req.speed + max(0.0, req.hold_s) + 6.0
        r = self._request("press", req, PressResult, 2.0 * min(expected, 300.0) + self.timeouts.margin)
        self.clock.advance(r.duration_s)
        self._pose = r.pose
        self._deliver()
        return r

    def stop(self, req: StopRequest) -> Stopped:
        r = self._request("stop", req, Stopped, self.timeouts.short)
        self._deliver()
        return r

    def state(self) -> ArmState:
        st = self._request("state", None, ArmState, self.timeouts.short)
        self._deliver()
        self._pose = st.pose
        return st.replace(t_ns=self.clock.now_ns())


class ZenohCamera(_ZenohDevice, DepthCamera):
    """Depth camera client."""

    family = "camera"

    def scan(self, req: ScanRequest) -> PointCloud:
        from auscultate.adapters.sim.camera import SCAN_DURATION_S

        r = self._request("scan", req, PointCloud, self.timeouts.scan)
        self.clock.advance(SCAN_DURATION_S)
        return r


class ZenohStethoscope(_ZenohDevice, Stethoscope):
    """Stethoscope client."""

    family = "stethoscope"

    def record(self, req: RecordRequest) -> Audio:
        sec = req.seconds if math.isfinite(req.seconds) else 0.0
        r = self._request("record", req, Audio, max(0.0, min(sec, 600.0)) + self.timeouts.record_margin)
        self.clock.advance(req.seconds)
        return r


# ------------------------------------------------------------------------------------------ operator
OPERATOR_INPUTS = (AbortRequest, PauseRequest, ReviewDecision, ConfirmPress)


class ZenohOperator(Operator):
    """The exam's operator inbox on Zenoh: a queryable ``auscultation/<cell>/operator/input``.

    ``auscultate abort --connect ENDPOINT`` (:func:`send_operator`) sends an ``AbortRequest`` (or any
    operator input) there; ``poll()`` returns what arrived since the last call (never blocks).
    ``show(status)`` publishes the exam's status as JSON on ``operator/status``; the token
    ``operator/alive`` tells tools an exam is listening. A malformed input gets an error reply.
    """

    family = "operator"

    def __init__(self, link: ZenohLink, cell: str = "sim", inner: Operator | None = None) -> None:
        self.link = link
        self.cell = check_cell(cell)
        self.inner = inner
        self._inbox: queue.Queue[OperatorInput] = queue.Queue()
        self._entities: list[Any] = []
        self._publisher: Any = None
        self._session: zenoh.Session | None = None

    @property
    def device_id(self) -> str:
        return f"operator-zenoh-{self.cell}"

    def wait(self, seconds: float) -> None:
        """A remote person answers in real time: the exam waits for real while it awaits a decision."""
        from auscultate.adapters.contracts import real_time_wait

        real_time_wait(seconds)

    def connect(self) -> None:
        if self._session is not None:
            return
        s = self.link.acquire("operator")
        self._session = s
        self._entities.append(s.declare_queryable(device_key(self.cell, "operator", "input"), self._on_input))
        self._publisher = s.declare_publisher(device_key(self.cell, "operator", "status"))
        self._entities.append(self._publisher)
        self._entities.append(s.liveliness().declare_token(device_key(self.cell, "operator", "alive")))
        if self.inner is not None:
            self.inner.connect()

    def disconnect(self) -> None:
        undeclare(*self._entities)
        self._entities.clear()
        self._publisher = None
        if self._session is not None:
            self._session = None
            self.link.release()

    def _on_input(self, query: zenoh.Query) -> None:  # Zenoh thread: decode, queue, answer; no blocking
        data = query.payload.to_bytes() if query.payload is not None else b""
        try:
            msg = decode_wire(data, expect=OPERATOR_INPUTS)
        except CodecError as e:
            query.reply_err(
                encode_wire(
                    FaultMsg(device="operator", kind="malformed", detail=str(e), request="operator.input")
                )
            )
            return
        self._inbox.put(msg)
        query.reply(query.key_expr, encode_wire(msg))

    def poll(self) -> list[OperatorInput]:
        out: list[OperatorInput] = list(self.inner.poll()) if self.inner is not None else []
        while True:
            try:
                out.append(self._inbox.get_nowait())
            except queue.Empty:
                return out

    def show(self, status: dict[str, object]) -> None:
        if self.inner is not None:
            self.inner.show(status)
        if self._publisher is not None:
            import json

            self._publisher.put(json.dumps(status, sort_keys=True, default=str).encode())


def send_operator(
    connect: str,
    msg: OperatorInput,
    *,
    cell: str = "sim",
    timeout_s: float = 5.0,
    allow_non_loopback: bool = False,
    tls: TlsSettings | None = None,
) -> OperatorInput:
    """Send an operator input (e.g. ``AbortRequest``) to the exam listening on ``cell`` via ``connect``.

    Returns the exam's acknowledgement (the message echoed). Raises :class:`DeviceNotConnected` when
    nothing listens at ``connect``, :class:`DeviceTimeout` when no exam answers, :class:`PayloadError`
    when the exam rejected the message.
    """
    if not isinstance(msg, OPERATOR_INPUTS):
        raise TypeError(
            f"send_operator takes an operator input ({', '.join(c.__name__ for c in OPERATOR_INPUTS)})"
        )
    link = ZenohLink(connect, allow_non_loopback=allow_non_loopback, tls=tls)
    session = link.acquire("operator")
    try:
        key = device_key(cell, "operator", "input")
        r = _get(session, key, encode_wire(msg), timeout_s, None, "operator")
        return _decode_reply("operator", key, r, type(msg))
    finally:
        link.release()

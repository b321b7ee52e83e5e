"""Serve any Arm / DepthCamera / Stethoscope implementation as Zenoh services (``docs/zenoh.md``).

For each device ``<dev>`` in ``arm``, ``camera``, ``stethoscope`` under ``auscultation/<cell>/<dev>/``:

* queryables ``<op>`` for every request (``arm/home``, ``arm/move_linear``, ``arm/press``,
  ``arm/retract``, ``arm/stop``, ``arm/state``, ``camera/scan``, ``stethoscope/record``) plus
  ``<dev>/identity`` and ``arm/lease``; the query payload is ``auscultate.logs.codec.encode_wire(request)``,
  the reply payload ``encode_wire(reply)``;
* a liveliness token ``<dev>/alive`` while served;
* the arm's state stream as publications on ``arm/joint_state`` (``ArmState``), and the server's safety
  reports (``device.fault`` messages) on ``arm/safety``.

Queries are handed from Zenoh's callback threads to ONE worker thread through a queue (callbacks never
block; the devices, e.g. one simulated world, are served strictly in arrival order, which keeps a seeded
simulation deterministic), except ``arm/stop``: it is served at once on its own thread, never behind the
motion or recording in flight. A payload that does not decode as the expected request type gets an error
reply carrying a ``device.fault`` message with ``kind="malformed"``; a device error gets an error reply
with the device's fault kind; an unexpected exception gets ``kind="internal"``. The server keeps
serving in every case.

Safety at the arm, whoever calls (``docs/zenoh.md``, "Safety at the arm"):

* **Limits.** Every motion request is checked against the server's own :class:`SafetyLimits` (the cell's
  configuration, never the request's numbers) with :func:`auscultate.adapters.safety.check_request`; one
  outside them is refused with ``kind="limit"`` (or ``"invalid_request"``) and a detail naming the limit and
  the value, and the arm is not asked. An arm with ``configure_safety`` (the simulated one) also gets the
  travel limit past the skin surface, which it enforces inside the press.
* **Stream watch.** Every state sample of the arm is checked (:func:`~auscultate.adapters.safety.sample_violation`):
  a force over the limit or a pose outside the box stops the arm at once, then the server retracts it on its
  own (along the measured contact force, by ``approach_distance_m``, shortened to the box) and reports a
  ``kind="safety_stop"`` fault on ``arm/safety``, also as the error reply of the arm request in flight. A press
  reply whose trace breaks the limits is handled the same way.
* **Lease.** An exam declares the liveliness token ``arm/lease/<lease id>`` and asks ``arm/lease`` (attachment:
  the lease id); while a lease is held, ``home`` / ``move_linear`` / ``press`` / ``retract`` are refused
  (``kind="leased"``, naming the holder) unless their attachment is the holder's lease id. When the holder's
  token disappears the arm is stopped, then the lease released. ``stop``, ``state`` and ``identity`` are
  served to anyone.

Every refusal and safety stop is logged (Python logging, logger ``auscultate.devices``), counted in
:class:`ServerStats` and kept in :attr:`DeviceServer.audit` (the latest 1000, as dicts).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from auscultate.adapters.contracts import Arm, DepthCamera, DeviceError, Stethoscope
from auscultate.adapters.safety import SafetyLimits, check_request, ray_box_exit, sample_violation
from auscultate.adapters.zenoh.config import device_key, undeclare
from auscultate.logs.codec import CodecError, Message, decode_wire, encode_wire
from auscultate.logs.messages import (
    ArmState,
    DeviceFault,
    DeviceIdentity,
    HomeRequest,
    MoveLinearRequest,
    PressRequest,
    PressResult,
    RecordRequest,
    RetractRequest,
    ScanRequest,
    StopRequest,
)

__all__ = ["ARM_OPS", "CAMERA_OPS", "MOTION_OPS", "STETHOSCOPE_OPS", "DeviceServer", "ServerStats"]

log = logging.getLogger("auscultate.devices")

#: op name -> request type (None: no payload expected)
ARM_OPS: dict[str, type[Message] | None] = {
    "home": HomeRequest,
    "move_linear": MoveLinearRequest,
    "press": PressRequest,
    "retract": RetractRequest,
    "stop": StopRequest,
    "state": None,
    "identity": None,
    "lease": None,
}
CAMERA_OPS: dict[str, type[Message] | None] = {"scan": ScanRequest, "identity": None}
STETHOSCOPE_OPS: dict[str, type[Message] | None] = {"record": RecordRequest, "identity": None}
#: the arm requests that move it: refused to anyone but the lease holder while a lease is held
MOTION_OPS = frozenset({"home", "move_linear", "press", "retract"})
#: how long ``arm/lease`` waits for the asker's liveliness token to reach the server
LEASE_TOKEN_WAIT_S = 2.0


@dataclass
class ServerStats:
    served: int = 0
    malformed: int = 0
    faults: int = 0
    internal: int = 0
    refused: int = 0  # requests outside the cell's limits
    lease_refused: int = 0  # motion from someone other than the lease holder, or a second lease
    safety_stops: int = 0  # stream or press-trace samples over the limits: stopped and retracted
    by_op: dict[str, int] = field(default_factory=dict)


class DeviceServer:
    """Serves the given devices on ``session`` under ``auscultation/<cell>/``; see the module docstring.

    ``limits``: the cell's safety limits (default :class:`SafetyLimits()`, the exam's defaults).
    """

    def __init__(
        self,
        session: zenoh.Session,
        cell: str,
        *,
        arm: Arm | None = None,
        camera: DepthCamera | None = None,
        stethoscope: Stethoscope | None = None,
        limits: SafetyLimits | None = None,
        describe: dict[str, dict[str, str]] | None = None,
    ) -> None:
        self.session = session
        self.cell = cell
        #: per device, what the identity reply adds to the driver's own ``identity`` (the cell file's entry)
        self.describe = dict(describe or {})
        self.arm = arm
        self.camera = camera
        self.stethoscope = stethoscope
        self.limits = limits if limits is not None else SafetyLimits()
        self.stats = ServerStats()
        self.audit: deque[dict[str, Any]] = deque(maxlen=1000)
        self._queue: queue.Queue[Callable[[], object] | None] = queue.Queue()
        self._entities: list[Any] = []
        self._worker: threading.Thread | None = None
        self._publisher: zenoh.Publisher | None = None
        self._safety_pub: zenoh.Publisher | None = None
        self._lock = threading.Lock()
        # stream watch
        self._trip: tuple[str, ArmState | None] | None = None
        self._reacting = False
        self._last: ArmState | None = None
        self._press_dir: np.ndarray | None = None
        # lease
        self._lease_cv = threading.Condition()
        self._lease_tokens: set[str] = set()
        self.lease_holder: str | None = None

    # ------------------------------------------------------------------------------- lifecycle
    def start(self) -> DeviceServer:
        """Declare queryables, liveliness tokens, the state and safety publishers; start the worker."""
        if self._worker is not None:
            return self
        for dev in ("arm", "camera", "stethoscope"):
            if getattr(self, dev) is not None:
                getattr(self, dev).connect()
        configure = getattr(self.arm, "configure_safety", None)
        if callable(configure):
            configure(self.limits.max_travel_past_surface_m)
        self._worker = threading.Thread(target=self._serve, name=f"zenoh-devices-{self.cell}", daemon=True)
        self._worker.start()
        for dev, ops in (("arm", ARM_OPS), ("camera", CAMERA_OPS), ("stethoscope", STETHOSCOPE_OPS)):
            if getattr(self, dev) is None:
                continue
            for op in ops:
                self._entities.append(
                    self.session.declare_queryable(device_key(self.cell, dev, op), self._enqueue(dev, op))
                )
        if self.arm is not None:
            self._publisher = self.session.declare_publisher(device_key(self.cell, "arm", "joint_state"))
            self._entities.append(self._publisher)
            self._safety_pub = self.session.declare_publisher(device_key(self.cell, "arm", "safety"))
            self._entities.append(self._safety_pub)
            self._entities.append(
                self.session.liveliness().declare_subscriber(
                    device_key(self.cell, "arm", "lease") + "/*", self._on_lease_token, history=True
                )
            )
            self.arm.subscribe(self._on_state)
        for dev in ("arm", "camera", "stethoscope"):
            if getattr(self, dev) is not None:
                self._entities.append(
                    self.session.liveliness().declare_token(device_key(self.cell, dev, "alive"))
                )
        return self

    def close(self) -> None:
        """Undeclare everything (liveliness tokens go first, so clients see the devices leave)."""
        undeclare(*self._entities)
        self._entities.clear()
        self._publisher = self._safety_pub = None
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join(timeout=5.0)
            self._worker = None

    def __enter__(self) -> DeviceServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------------------------- serving
    def _enqueue(self, dev: str, op: str) -> Callable[[zenoh.Query], None]:
        def cb(query: zenoh.Query) -> None:  # runs on a Zenoh thread: never block here
            self._queue.put(lambda: self._serve_query(dev, op, query))

        def stop_now(query: zenoh.Query) -> None:
            # A stop is served at once on its own thread, not behind the motion or recording in flight (a
            # stop is callable while a motion runs): an exam whose wait was cut short by the operator's
            # abort stops the arm this way. The after-trip retract stays on the worker.
            threading.Thread(target=self._serve_query, args=(dev, op, query), name="zenoh-arm-stop", daemon=True).start()

        return stop_now if (dev, op) == ("arm", "stop") else cb

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                item()
            except Exception:  # noqa: BLE001 - the worker must keep serving
                log.exception("internal error in the device server's worker")

    def _serve_query(self, dev: str, op: str, query: zenoh.Query) -> None:
        try:
            self._handle(dev, op, query)
        finally:
            try:
                query.drop()
            except zenoh.ZError:  # pragma: no cover - already finalized
                pass

    def _record(self, event: str, level: int = logging.WARNING, **info: Any) -> None:
        entry = {"event": event, "cell": self.cell, **info}
        self.audit.append(entry)
        log.log(level, "%s: %s", event, "; ".join(f"{k}={v}" for k, v in info.items()))

    def _identity_detail(self, dev: str, device: Any) -> str:
        """JSON: the cell, the served implementation, the driver's ``identity`` (serial, firmware, driver,
        SDK) and ``describe[dev]`` (the cell file's entry); the exam writes it into its log's metadata."""
        ident = getattr(device, "identity", None)
        info: dict[str, Any] = {"cell": self.cell, "served": type(device).__name__, "device_id": device.device_id}
        if isinstance(ident, dict):
            info.update({str(k): str(v) for k, v in ident.items()})
        info.update(self.describe.get(dev, {}))
        return json.dumps(info, sort_keys=True)

    def _reply_err(self, query: zenoh.Query, dev: str, kind: str, detail: str, request: str) -> None:
        fault = DeviceFault(device=dev, kind=kind, detail=detail, request=request)
        try:
            query.reply_err(encode_wire(fault))
        except zenoh.ZError:  # pragma: no cover - the querier went away
            pass

    @staticmethod
    def _who(query: zenoh.Query) -> str:
        att = query.attachment
        if att is None:
            return ""
        try:
            return att.to_bytes().decode("utf-8", errors="replace").strip()[:200]
        except Exception:  # noqa: BLE001 - a strange attachment is just "unknown sender"
            return ""

    def _handle(self, dev: str, op: str, query: zenoh.Query) -> None:
        ops = {"arm": ARM_OPS, "camera": CAMERA_OPS, "stethoscope": STETHOSCOPE_OPS}[dev]
        cls = ops[op]
        req_name = cls.TYPE if cls is not None else f"{dev}.{op}"
        with self._lock:
            self.stats.by_op[f"{dev}/{op}"] = self.stats.by_op.get(f"{dev}/{op}", 0) + 1
        payload = query.payload.to_bytes() if query.payload is not None else b""
        who = self._who(query)
        if dev == "arm" and op == "lease":
            self._handle_lease(query, who)
            return
        req: Message | None = None
        if cls is not None:
            try:
                req = decode_wire(payload, expect=cls)
            except CodecError as e:
                self.stats.malformed += 1
                self._reply_err(query, dev, "malformed", f"request to {dev}/{op} rejected: {e}", req_name)
                return
        if dev == "arm" and op in MOTION_OPS and req is not None:
            refusal = self._refusal(op, req, who)
            if refusal is not None:
                kind, detail = refusal
                self._reply_err(query, dev, kind, detail, req_name)
                return
        device = getattr(self, dev)
        # the after-trip retract runs on the worker only (a stop is served on its own thread)
        react = self._react if (dev, op) != ("arm", "stop") else (lambda: None)
        try:
            if op == "identity":
                reply: Message = DeviceIdentity(
                    device=dev,
                    implementation=type(device).__name__,
                    device_id=device.device_id,
                    detail=self._identity_detail(dev, device),
                )
            elif op == "state":
                reply = device.state()
            else:
                reply = getattr(device, op)(req)
        except DeviceError as e:
            self.stats.faults += 1
            react()
            self._reply_err(query, e.device or dev, e.kind, e.detail, req_name)
            return
        except Exception as e:  # noqa: BLE001 - a device bug must not stop the server
            self.stats.internal += 1
            react()
            self._reply_err(query, dev, "internal", f"{type(e).__name__}: {e}", req_name)
            return
        if isinstance(reply, PressResult):
            self._check_press(reply)
        report = react()
        if report is not None and dev == "arm" and op != "stop":
            self._reply_err(query, "arm", report.kind, report.detail, req_name)
            return
        try:
            data = encode_wire(reply)
        except CodecError as e:
            self.stats.internal += 1
            self._reply_err(query, dev, "internal", f"reply could not be encoded: {e}", req_name)
            return
        self.stats.served += 1
        try:
            query.reply(query.key_expr, data)
        except zenoh.ZError:  # pragma: no cover - the querier went away
            pass

    # ------------------------------------------------------------------------------------ limits
    def _refusal(self, op: str, req: Message, who: str) -> tuple[str, str] | None:
        holder = self.lease_holder
        if holder is not None and who != holder:
            self.stats.lease_refused += 1
            sender = f"lease id {who!r}" if who else "a client without a lease"
            detail = (
                f"the arm of cell {self.cell} is leased by exam {holder}; arm/{op} from {sender} refused "
                "(only stop is served to anyone)"
            )
            self._record("lease_refused", op=op, sender=who or "-", holder=holder)
            return "leased", detail
        position = self._last.pose[:3] if self._last is not None else None
        if position is None and self.arm is not None:
            try:
                position = self.arm.state().pose[:3]
            except DeviceError:
                position = None
        found = check_request(self.limits, req, position)
        if found is None:
            if isinstance(req, PressRequest):
                u = np.asarray(req.direction, dtype=float)
                self._press_dir = u / float(np.linalg.norm(u))
            return None
        kind, detail = found
        self.stats.refused += 1
        detail = f"the device server refused arm/{op}: {detail}"
        self._record("refused", op=op, sender=who or "-", kind=kind, detail=detail)
        self._publish_safety(DeviceFault(device="arm", kind=kind, detail=detail, request=req.TYPE))
        return kind, detail

    def _check_press(self, r: PressResult) -> None:
        """A press trace over the force limit or the travel limit is a safety stop like a stream sample."""
        force = np.asarray(r.trace_force, dtype=float)
        depth = np.asarray(r.trace_depth, dtype=float)
        peak = float(np.max(force)) if force.size else 0.0
        deepest = float(np.max(depth)) if depth.size else 0.0
        why = None
        if not (np.all(np.isfinite(force)) and np.all(np.isfinite(depth))):
            why = "the press trace has non-finite samples"
        elif peak > self.limits.force_limit_n:
            why = f"press force peaked at {peak:.2f} N, over the force limit {self.limits.force_limit_n:g} N"
        elif deepest > self.limits.max_travel_past_surface_m + 1e-3:
            why = (
                f"press indentation reached {deepest:.4f} m, over the limit "
                f"{self.limits.max_travel_past_surface_m:g} m past the surface"
            )
        if why is not None:
            self._trip_now(why, self._last)

    # ------------------------------------------------------------------------------ stream watch
    def _on_state(self, st: ArmState) -> None:
        """Every arm state sample: publish it, then check it (any thread; never blocks on the worker)."""
        pub = self._publisher
        if pub is not None:
            try:
                pub.put(encode_wire(st))
            except (zenoh.ZError, CodecError):  # pragma: no cover - closing
                pass
        self._last = st
        why = sample_violation(self.limits, st)
        if why is not None:
            self._trip_now(why, st)

    def _trip_now(self, why: str, st: ArmState | None) -> None:
        with self._lock:
            if self._reacting or self._trip is not None:
                return
            self._trip = (why, st if st is not None else self._last)
        self.stats.safety_stops += 1
        if self.arm is not None:  # stop at once, on this thread (stop is callable while a motion runs)
            try:
                self.arm.stop(StopRequest(reason=f"device safety stop: {why}"))
            except DeviceError as e:
                log.error("safety stop failed: %s", e)
        self._queue.put(self._react)  # retract once the worker is free (or right after the call in flight)

    def _react(self) -> DeviceFault | None:
        """On the worker: after a trip, retract the arm on our own and report; ``None`` when nothing tripped."""
        with self._lock:
            trip = self._trip
            if trip is None or self._reacting:
                return None
            self._reacting = True
        why, st = trip
        try:
            action = self._retract_after(st)
        finally:
            with self._lock:
                self._reacting = False
                self._trip = None
        detail = f"device safety stop: {why}; the device server stopped the arm and {action}"
        self._record("safety_stop", detail=detail)
        fault = DeviceFault(device="arm", kind="safety_stop", detail=detail, request="arm.state")
        self._publish_safety(fault)
        return fault

    def _retract_after(self, st: ArmState | None) -> str:
        arm = self.arm
        if arm is None:
            return "found no arm to retract"
        u: np.ndarray | None = None
        contact = bool(st.in_contact) if st is not None else False
        if st is not None:
            f = np.asarray(st.wrench[:3], dtype=float)
            n = float(np.linalg.norm(f)) if np.all(np.isfinite(f)) else 0.0
            if n > 0.5:
                u = f / n  # the patient pushes the tool back out: that way is off the patient
                contact = True
        if u is None and contact and self._press_dir is not None:
            u = -self._press_dir
        if u is None:
            return "did not retract (no contact force to retract along)"
        try:
            now = arm.state()
            p = np.asarray(now.pose[:3], dtype=float)
        except DeviceError:
            p = None
        dist = self.limits.approach_distance_m
        if p is not None and self.limits.in_workspace(p):
            lo, hi = np.asarray(self.limits.workspace_min), np.asarray(self.limits.workspace_max)
            dist = min(dist, ray_box_exit(p, u, lo, hi))
        direction = (float(u[0]), float(u[1]), float(u[2]))
        try:
            arm.retract(RetractRequest(direction=direction, distance=dist, speed=self.limits.v_max))
        except DeviceError as e:
            return f"could not retract ({e.kind}: {e.detail})"
        return f"retracted {dist:.3f} m along ({direction[0]:.3f}, {direction[1]:.3f}, {direction[2]:.3f})"

    def _publish_safety(self, fault: DeviceFault) -> None:
        pub = self._safety_pub
        if pub is not None:
            try:
                pub.put(encode_wire(fault))
            except (zenoh.ZError, CodecError):  # pragma: no cover - closing
                pass

    # ------------------------------------------------------------------------------------- lease
    def _on_lease_token(self, sample: zenoh.Sample) -> None:  # Zenoh thread: record, never block
        lease_id = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lease_cv:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._lease_tokens.discard(lease_id)
            else:
                self._lease_tokens.add(lease_id)
            self._lease_cv.notify_all()
        if sample.kind == zenoh.SampleKind.DELETE and lease_id == self.lease_holder:
            if self.arm is not None:  # the arm stops first, at once; the lease goes on the worker
                threading.Thread(target=self._stop_for, args=(lease_id,), daemon=True).start()
            self._queue.put(lambda: self._release(lease_id))

    def _stop_for(self, lease_id: str) -> None:
        try:
            assert self.arm is not None
            self.arm.stop(StopRequest(reason=f"lease holder {lease_id} left"))
        except DeviceError as e:
            log.error("stop on lease loss failed: %s", e)

    def _release(self, lease_id: str) -> None:
        if self.lease_holder != lease_id:
            return
        if self.arm is not None:
            try:
                self.arm.stop(StopRequest(reason=f"lease holder {lease_id} left"))
            except DeviceError as e:
                log.error("stop on lease loss failed: %s", e)
        self.lease_holder = None
        self._record(
            "lease_released", logging.INFO, holder=lease_id, why="its liveliness token disappeared; arm stopped"
        )

    def _handle_lease(self, query: zenoh.Query, who: str) -> None:
        key = device_key(self.cell, "arm", "lease")
        if not who or "/" in who or "*" in who:
            self._reply_err(query, "arm", "invalid_request", f"{key} needs the lease id as the query's attachment", "arm.lease")
            return
        holder = self.lease_holder
        if holder is not None and holder != who:
            self.stats.lease_refused += 1
            self._record("lease_refused", op="lease", sender=who, holder=holder)
            self._reply_err(
                query,
                "arm",
                "leased",
                f"the arm of cell {self.cell} is leased by exam {holder}; wait until that exam ends "
                "(its lease goes with its Zenoh session)",
                "arm.lease",
            )
            return
        deadline = time.monotonic() + LEASE_TOKEN_WAIT_S
        with self._lease_cv:
            while who not in self._lease_tokens:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._lease_cv.wait(left)
            seen = who in self._lease_tokens
        if not seen:
            self._reply_err(
                query,
                "arm",
                "invalid_request",
                f"no liveliness token {key}/{who}: declare it before asking for the lease",
                "arm.lease",
            )
            return
        if holder is None:
            self.lease_holder = who
            self._record("lease_granted", logging.INFO, holder=who)
        reply = DeviceIdentity(device="arm", implementation="lease", device_id=who, detail=f"lease of cell {self.cell} held by {who}")
        try:
            query.reply(query.key_expr, encode_wire(reply))
        except zenoh.ZError:  # pragma: no cover - the querier went away
            pass

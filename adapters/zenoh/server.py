"""Serve any Arm / DepthCamera / Stethoscope implementation as Zenoh services (``docs/zenoh.md``).

For each device ``<dev>`` in ``arm``, ``camera``, ``stethoscope`` under ``auscultation/<cell>/<dev>/``:

* queryables ``<op>`` for every request (``arm/home``, ``arm/move_linear``, ``arm/press``,
  ``arm/retract``, ``arm/stop``, ``arm/state``, ``camera/scan``, ``stethoscope/record``) plus
  ``<dev>/identity``; the query payload is ``auscultate.logs.codec.encode_wire(request)``, the reply payload
  ``encode_wire(reply)``;
* a liveliness token ``<dev>/alive`` while served;
* the arm's state stream as publications on ``arm/joint_state`` (``ArmState``).

Queries are handed from Zenoh's callback threads to ONE worker thread through a queue (callbacks never
block; the devices, e.g. one simulated world, are served strictly in arrival order, which keeps a seeded
simulation deterministic). A payload that does not decode as the expected request type gets an error
reply carrying a ``device.fault`` message with ``kind="malformed"``; a device error gets an error reply
with the device's fault kind; an unexpected exception gets ``kind="internal"``. The server keeps
serving in every case.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from auscultate.adapters.contracts import Arm, DepthCamera, DeviceError, Stethoscope
from auscultate.adapters.zenoh.config import device_key
from auscultate.logs.codec import CodecError, Message, decode_wire, encode_wire
from auscultate.logs.messages import (
    ArmState,
    DeviceFault,
    DeviceIdentity,
    HomeRequest,
    MoveLinearRequest,
    PressRequest,
    RecordRequest,
    RetractRequest,
    ScanRequest,
    StopRequest,
)

__all__ = ["ARM_OPS", "CAMERA_OPS", "STETHOSCOPE_OPS", "DeviceServer"]

#: op name -> request type (None: no payload expected)
ARM_OPS: dict[str, type[Message] | None] = {
    "home": HomeRequest,
    "move_linear": MoveLinearRequest,
    "press": PressRequest,
    "retract": RetractRequest,
    "stop": StopRequest,
    "state": None,
    "identity": None,
}
CAMERA_OPS: dict[str, type[Message] | None] = {"scan": ScanRequest, "identity": None}
STETHOSCOPE_OPS: dict[str, type[Message] | None] = {"record": RecordRequest, "identity": None}


@dataclass
class ServerStats:
    served: int = 0
    malformed: int = 0
    faults: int = 0
    internal: int = 0
    by_op: dict[str, int] = field(default_factory=dict)


class DeviceServer:
    """Serves the given devices on ``session`` under ``auscultation/<cell>/``; see the module docstring."""

    def __init__(
        self,
        session: zenoh.Session,
        cell: str,
        *,
        arm: Arm | None = None,
        camera: DepthCamera | None = None,
        stethoscope: Stethoscope | None = None,
    ) -> None:
        self.session = session
        self.cell = cell
        self.arm = arm
        self.camera = camera
        self.stethoscope = stethoscope
        self.stats = ServerStats()
        self._queue: queue.Queue[tuple[str, str, zenoh.Query] | None] = queue.Queue()
        self._entities: list[Any] = []
        self._worker: threading.Thread | None = None
        self._publisher: zenoh.Publisher | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------------------- lifecycle
    def start(self) -> DeviceServer:
        """Declare queryables, liveliness tokens and the state publisher; start the worker."""
        if self._worker is not None:
            return self
        for dev in ("arm", "camera", "stethoscope"):
            if getattr(self, dev) is not None:
                getattr(self, dev).connect()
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
            self.arm.subscribe(self._publish_state)
        for dev in ("arm", "camera", "stethoscope"):
            if getattr(self, dev) is not None:
                self._entities.append(
                    self.session.liveliness().declare_token(device_key(self.cell, dev, "alive"))
                )
        return self

    def close(self) -> None:
        """Undeclare everything (liveliness tokens go first, so clients see the devices leave)."""
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except zenoh.ZError:
                pass
        self._entities.clear()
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
            self._queue.put((dev, op, query))

        return cb

    def _publish_state(self, st: ArmState) -> None:
        pub = self._publisher
        if pub is not None:
            pub.put(encode_wire(st))

    def _serve(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            dev, op, query = item
            try:
                self._handle(dev, op, query)
            finally:
                try:
                    query.drop()
                except zenoh.ZError:  # pragma: no cover - already finalized
                    pass

    def _reply_err(self, query: zenoh.Query, dev: str, kind: str, detail: str, request: str) -> None:
        fault = DeviceFault(device=dev, kind=kind, detail=detail, request=request)
        try:
            query.reply_err(encode_wire(fault))
        except zenoh.ZError:  # pragma: no cover - the querier went away
            pass

    def _handle(self, dev: str, op: str, query: zenoh.Query) -> None:
        ops = {"arm": ARM_OPS, "camera": CAMERA_OPS, "stethoscope": STETHOSCOPE_OPS}[dev]
        cls = ops[op]
        req_name = cls.TYPE if cls is not None else f"{dev}.{op}"
        with self._lock:
            self.stats.by_op[f"{dev}/{op}"] = self.stats.by_op.get(f"{dev}/{op}", 0) + 1
        payload = query.payload.to_bytes() if query.payload is not None else b""
        req: Message | None = None
        if cls is not None:
            try:
                req = decode_wire(payload, expect=cls)
            except CodecError as e:
                self.stats.malformed += 1
                self._reply_err(query, dev, "malformed", f"request to {dev}/{op} rejected: {e}", req_name)
                return
        device = getattr(self, dev)
        try:
            if op == "identity":
                reply: Message = DeviceIdentity(
                    device=dev,
                    implementation=type(device).__name__,
                    device_id=device.device_id,
                    detail=f"cell {self.cell}",
                )
            elif op == "state":
                reply = device.state()
            else:
                reply = getattr(device, op)(req)
        except DeviceError as e:
            self.stats.faults += 1
            self._reply_err(query, e.device or dev, e.kind, e.detail, req_name)
            return
        except Exception as e:  # noqa: BLE001 - a device bug must not stop the server
            self.stats.internal += 1
            self._reply_err(query, dev, "internal", f"{type(e).__name__}: {e}", req_name)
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

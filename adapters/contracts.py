"""Device contracts: the only way the exam reaches the robot arm, depth camera, stethoscope and operator.

One small abstract interface per device family, with one error family. Implementations are chosen by
a ``type`` name (``sim``, ``zenoh``, ``replay``, and test fakes). Constructing an implementation does
no I/O; ``connect()`` fails early with :class:`DeviceNotConnected`. Every request and reply is a
message of :mod:`auscultate.logs.messages`, so the same definitions serve the log and the wire.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

from auscultate.logs.messages import (
    AbortRequest,
    ArmState,
    Audio,
    ConfirmPress,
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


# ------------------------------------------------------------------------------------------ errors
class DeviceError(Exception):
    """Base of every device error. ``device`` names the device family, ``kind`` the fault."""

    kind = "fault"

    def __init__(self, device: str, detail: str, kind: str | None = None) -> None:
        super().__init__(f"{device}: {detail}")
        self.device = device
        self.detail = detail
        if kind is not None:
            self.kind = kind


class DeviceNotConnected(DeviceError):
    kind = "not_connected"


class DeviceTimeout(DeviceError):
    """No reply within the request's timeout."""

    kind = "timeout"


class DeviceLost(DeviceError):
    """The device's liveliness token disappeared."""

    kind = "lost"


class DeviceFault(DeviceError):
    """The device refused or failed the request (unreachable pose, force limit, empty scan...)."""

    kind = "fault"


class PayloadError(DeviceError):
    """A request or reply payload was malformed; the peer keeps serving."""

    kind = "malformed"


# ----------------------------------------------------------------------------------------- clock
class Clock(abc.ABC):
    """The exam's only source of time. Simulated clocks advance with simulated work."""

    @abc.abstractmethod
    def now_ns(self) -> int: ...

    def advance(self, seconds: float) -> None:  # noqa: B027 - real clocks advance by themselves
        """Simulated clocks move forward by ``seconds`` of device work; real clocks ignore it."""

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` (a simulated clock just advances)."""
        self.advance(seconds)

    def set_ns(self, t_ns: int) -> None:  # noqa: B027
        """Replay only: jump to the logged time of the reply being replayed."""


class SimClock(Clock):
    """A virtual clock: time moves only when simulated work says so."""

    def __init__(self, start_ns: int = 0) -> None:
        self._t = int(start_ns)

    def now_ns(self) -> int:
        return self._t

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError("time cannot go backwards")
        self._t += int(round(seconds * 1e9))

    def set_ns(self, t_ns: int) -> None:
        if t_ns < self._t:
            raise ValueError("time cannot go backwards")
        self._t = int(t_ns)


class WallClock(Clock):
    """The clock of a real cell: monotonic nanoseconds; ``sleep`` really waits."""

    def now_ns(self) -> int:
        import time

        return time.monotonic_ns()

    def sleep(self, seconds: float) -> None:
        import time

        time.sleep(seconds)


# --------------------------------------------------------------------------------------- contracts
class Device(abc.ABC):  # noqa: B024 - the families below declare the abstract methods
    family: str = "device"

    def connect(self) -> None:  # noqa: B027 - in-process devices need nothing
        """Open the connection; raise :class:`DeviceNotConnected` if the device cannot be reached."""

    def disconnect(self) -> None:  # noqa: B027
        """Close the connection. Idempotent."""

    @property
    def device_id(self) -> str:
        return f"{self.family}-{type(self).__name__}"


_D = TypeVar("_D", bound=Device)


class Wrapper(Generic[_D]):
    """What a device that wraps another shares: the identity and the lifecycle are ``inner``'s. Put it
    first among the bases, e.g. ``class SafeArm(Wrapper[Arm], Arm)``, and set ``self.inner``."""

    inner: _D

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    @property
    def device_id(self) -> str:
        return self.inner.device_id


class Arm(Device):
    family = "arm"

    @abc.abstractmethod
    def home(self, req: HomeRequest) -> MoveResult: ...

    @abc.abstractmethod
    def move_linear(self, req: MoveLinearRequest) -> MoveResult: ...

    @abc.abstractmethod
    def press(self, req: PressRequest) -> PressResult: ...

    @abc.abstractmethod
    def retract(self, req: RetractRequest) -> MoveResult: ...

    @abc.abstractmethod
    def stop(self, req: StopRequest) -> Stopped: ...

    @abc.abstractmethod
    def state(self) -> ArmState:
        """The latest sample of the joint-state/wrench stream."""

    def subscribe(self, callback: Callable[[ArmState], None]) -> None:  # noqa: B027
        """Receive the state stream (at the control rate where the implementation has one)."""

    def watch(self, callback: Callable[[ArmState], None]) -> None:
        """Receive every state sample as soon as it arrives, on whatever thread it arrives (for a safety
        tripwire, never for decisions). Where samples already arrive on the caller's thread, as in the
        simulation, this is :meth:`subscribe`."""
        self.subscribe(callback)


class DepthCamera(Device):
    family = "camera"

    @abc.abstractmethod
    def scan(self, req: ScanRequest) -> PointCloud: ...


class Stethoscope(Device):
    family = "stethoscope"

    @abc.abstractmethod
    def record(self, req: RecordRequest) -> Audio: ...


OperatorInput = AbortRequest | PauseRequest | ReviewDecision | ConfirmPress


class Operator(Device):
    """The supervising operator: abort/pause at any time, registration review, press confirmation.

    ``poll()`` never blocks: it returns what the operator said since the last call. The exam owns the
    waiting (it polls while in ``Review`` and sleeps on its clock)."""

    family = "operator"

    @abc.abstractmethod
    def poll(self) -> list[OperatorInput]: ...

    def show(self, status: dict[str, object]) -> None:  # noqa: B027
        """Receive the exam's status for display (state, region, attempt, quality, force...)."""


@dataclass
class Devices:
    """The four devices an exam needs."""

    arm: Arm
    camera: DepthCamera
    stethoscope: Stethoscope
    operator: Operator
    #: cut short the device calls in flight (a reason in words), for devices that block in real time
    #: (over Zenoh): the exam calls it when a state sample breaks the limits; None where calls cannot block
    interrupt: Callable[[str], None] | None = None

    def all(self) -> list[Device]:
        return [self.arm, self.camera, self.stethoscope, self.operator]

    def connect(self) -> None:
        for d in self.all():
            d.connect()

    def disconnect(self) -> None:
        for d in self.all():
            try:
                d.disconnect()
            except DeviceError:
                pass


def real_time_wait(seconds: float) -> None:
    """How an operator that is a person waits for an answer (console, remote console over Zenoh)."""
    import time

    time.sleep(seconds)

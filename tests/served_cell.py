"""A simulated cell served by a real :class:`DeviceServer` on a loopback Zenoh router in this process, and
test-only devices for the safety tests (a patient who coughs into the stethoscope during a recording)."""

from __future__ import annotations

import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from auscultate.adapters.contracts import Devices, SimClock, Stethoscope, Wrapper
from auscultate.adapters.safety import SafetyLimits
from auscultate.adapters.sim import make_sim_devices
from auscultate.adapters.sim.arm import SimArm
from auscultate.adapters.sim.world import SimWorld
from auscultate.adapters.zenoh.config import ZenohSettings, open_session
from auscultate.adapters.zenoh.server import DeviceServer
from auscultate.logs.messages import ArmState, Audio, PressRequest, PressResult, RecordRequest


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class CoughArm(SimArm):
    """A simulated arm whose force sensor can be made to report a push of ``newtons`` along the contact
    normal (``cough``): a patient's cough or movement while the stethoscope rests on the chest. With
    ``spike_n`` set, the next press reply's force trace reads that much at its middle sample (a sensor spike)."""

    spike_n: float | None = None

    def press(self, req: PressRequest) -> PressResult:
        r = super().press(req)
        if self.spike_n is not None and len(r.trace_force):
            f = r.trace_force.copy()
            f[len(f) // 2] = self.spike_n
            r = r.replace(trace_force=f)
            self.spike_n = None
        return r

    def cough(self, newtons: float, pose: tuple[float, ...] | None = None) -> None:
        """Report one state sample: a push of ``newtons`` (and, given ``pose``, the tool there: a drift)."""
        w = self.world
        f = -newtons * w.press_direction  # the patient pushes the tool back out, as in the press stream
        self._emit(
            ArmState(
                joints=tuple(float(q) for q in w.joints),
                pose=w.tool_pose if pose is None else pose,  # type: ignore[arg-type]
                wrench=(float(f[0]), float(f[1]), float(f[2]), 0.0, 0.0, 0.0),
                in_contact=True,
                t_ns=w.clock.now_ns(),
            )
        )


class HookedStethoscope(Wrapper[Stethoscope], Stethoscope):
    """Runs ``hook(n)`` before the n-th recording (n from 1), then records with the inner stethoscope."""

    def __init__(self, inner: Stethoscope, hook: Callable[[int], None]) -> None:
        self.inner = inner
        self.hook = hook
        self.calls = 0

    def record(self, req: RecordRequest) -> Audio:
        self.calls += 1
        self.hook(self.calls)
        return self.inner.record(req)


def sim_devices(seed: int = 4, bmi: float | None = None) -> tuple[Devices, SimWorld, CoughArm]:
    """The simulated devices of patient ``seed`` with a :class:`CoughArm`."""
    devices, world = make_sim_devices(seed, SimClock(), bmi=bmi)
    arm = CoughArm(world)
    devices.arm = arm
    return devices, world, arm


@dataclass
class ServedCell:
    endpoint: str
    session: zenoh.Session
    server: DeviceServer
    world: SimWorld
    arm: CoughArm
    devices: Devices
    samples: list[ArmState] = field(default_factory=list)  # every state sample of the arm, server side
    extra: list[Any] = field(default_factory=list)

    def close(self) -> None:
        self.server.close()
        self.session.close()


def serve_cell(
    seed: int = 4,
    bmi: float | None = None,
    *,
    stethoscope_hook: Callable[[int], None] | None = None,
    limits: SafetyLimits | None = None,
    cell: str = "sim",
) -> ServedCell:
    """Serve a simulated cell on a fresh loopback port (router mode, as ``auscultate devices``)."""
    devices, world, arm = sim_devices(seed, bmi)
    if stethoscope_hook is not None:
        devices.stethoscope = HookedStethoscope(devices.stethoscope, stethoscope_hook)
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(ZenohSettings.of("router", listen=ep))
    served = ServedCell(ep, session, None, world, arm, devices)  # type: ignore[arg-type]
    arm.subscribe(served.samples.append)
    served.server = DeviceServer(
        session, cell, arm=arm, camera=devices.camera, stethoscope=devices.stethoscope, limits=limits
    ).start()
    return served


def max_force(samples: list[ArmState]) -> float:
    return max((float(np.linalg.norm(s.wrench[:3])) for s in samples), default=0.0)

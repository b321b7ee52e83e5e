"""Simulated devices: a seeded patient in front of a UR5e-like arm, a depth camera, a stethoscope.

``make_sim_devices(seed, clock)`` builds the whole simulated cell in-process; see
:mod:`auscultate.adapters.sim.world` for the shared state and each device module for its model.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from auscultate.adapters.contracts import Devices, Operator, SimClock

if TYPE_CHECKING:
    from auscultate.adapters.sim.world import SimWorld

__all__ = ["make_sim_devices"]


def make_sim_devices(
    seed: int,
    clock: SimClock,
    *,
    bmi: float | None = None,
    sample_rate: int = 4000,
    clean_sources: Path | None = None,
    operator: Operator | None = None,
) -> tuple[Devices, SimWorld]:
    """The simulated arm, camera, stethoscope and (scripted, accepting) operator of patient ``seed``.

    Same seed, same BMI -> same patient and the same replies to the same requests.
    """
    from auscultate.adapters.sim.arm import SimArm
    from auscultate.adapters.sim.camera import SimCamera
    from auscultate.adapters.sim.operator import ScriptedOperator
    from auscultate.adapters.sim.stethoscope import SimStethoscope
    from auscultate.adapters.sim.world import SimWorld

    world = SimWorld.generate(seed, clock, bmi=bmi)
    devices = Devices(
        arm=SimArm(world),
        camera=SimCamera(world),
        stethoscope=SimStethoscope(world, sample_rate=sample_rate, clean_sources=clean_sources),
        operator=operator if operator is not None else ScriptedOperator(clock=clock),
    )
    return devices, world

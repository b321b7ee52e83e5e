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

__all__ = ["WORLDS", "make_sim_devices"]

#: the simulated cells: the default one and the physics-engine one
WORLDS: tuple[str, ...] = ("default", "mujoco")


def make_sim_devices(
    seed: int,
    clock: SimClock,
    *,
    bmi: float | None = None,
    sample_rate: int = 4000,
    clean_sources: Path | None = None,
    operator: Operator | None = None,
    world: str = "default",
) -> tuple[Devices, SimWorld]:
    """The simulated arm, camera, stethoscope and (scripted, accepting) operator of patient ``seed``.

    Same seed, same BMI -> same patient and the same replies to the same requests. ``world``:
    ``"default"`` (the kinematic arm and one-axis press of :mod:`auscultate.adapters.sim.arm`) or
    ``"mujoco"`` (the same patient, camera and stethoscope, the arm and contact in MuJoCo:
    :mod:`auscultate.adapters.sim.mujoco_world`).
    """
    if world not in WORLDS:
        raise ValueError(f"world={world!r}: use one of {', '.join(WORLDS)}")
    from auscultate.adapters.sim.arm import SimArm
    from auscultate.adapters.sim.camera import SimCamera
    from auscultate.adapters.sim.operator import ScriptedOperator
    from auscultate.adapters.sim.stethoscope import SimStethoscope
    from auscultate.adapters.sim.world import SimWorld

    arm: SimArm
    if world == "mujoco":
        from auscultate.adapters.sim.mujoco_arm import MujocoArm
        from auscultate.adapters.sim.mujoco_world import MujocoWorld

        mw = MujocoWorld.generate(seed, clock, bmi=bmi)
        sim_world: SimWorld = mw
        arm = MujocoArm(mw)
    else:
        sim_world = SimWorld.generate(seed, clock, bmi=bmi)
        arm = SimArm(sim_world)
    devices = Devices(
        arm=arm,
        camera=SimCamera(sim_world),
        stethoscope=SimStethoscope(sim_world, sample_rate=sample_rate, clean_sources=clean_sources),
        operator=operator if operator is not None else ScriptedOperator(clock=clock),
    )
    return devices, sim_world

"""The device contract suite against the MuJoCo cell (arm dynamics, contact and tissue in MuJoCo)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

pytest.importorskip("mujoco")

from auscultate.adapters.contracts import SimClock  # noqa: E402
from auscultate.adapters.sim import make_sim_devices  # noqa: E402
from auscultate.adapters.sim.camera import SCAN_DURATION_S  # noqa: E402
from tests.contract_suite import Cell, DeviceContract  # noqa: E402


class TestMujocoDevices(DeviceContract):
    @pytest.fixture
    def cell(self) -> Iterator[Cell]:
        clock = SimClock()
        devices, _world = make_sim_devices(11, clock, bmi=27.0, world="mujoco")
        devices.connect()
        yield Cell(devices=devices, clock=clock, scan_duration_s=SCAN_DURATION_S)
        devices.disconnect()

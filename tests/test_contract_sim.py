"""The device contract suite against the in-process simulated devices."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from auscultate.adapters.contracts import SimClock
from auscultate.adapters.sim import make_sim_devices
from auscultate.adapters.sim.camera import SCAN_DURATION_S
from tests.contract_suite import Cell, DeviceContract


class TestSimDevices(DeviceContract):
    @pytest.fixture
    def cell(self) -> Iterator[Cell]:
        clock = SimClock()
        devices, _world = make_sim_devices(11, clock, bmi=27.0)
        devices.connect()
        yield Cell(devices=devices, clock=clock, scan_duration_s=SCAN_DURATION_S)
        devices.disconnect()

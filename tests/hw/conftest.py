"""Shared fixtures of the hardware tests: an emulated six-servo bus and a bus client on it."""

import pytest
from hw_helpers import GENEROUS_MARGIN_S

from jaxact.hw.emulator import FeetechEmulator
from jaxact.hw.feetech import FeetechBus


@pytest.fixture
def emu():
    with FeetechEmulator(ids=range(1, 7), time_scale=20.0) as emulator:
        yield emulator


@pytest.fixture
def bus(emu):
    with FeetechBus(emu.port, latency_margin_s=GENEROUS_MARGIN_S) as client:
        yield client

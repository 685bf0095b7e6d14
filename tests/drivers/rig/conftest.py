from __future__ import annotations

import pytest

from riftd.sim.servo import ServoSim


@pytest.fixture
def servo_sim():
    sim = ServoSim().start()
    yield sim
    sim.close()

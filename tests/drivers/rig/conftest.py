from __future__ import annotations

from collections.abc import Iterator

import pytest

from riftd.sim.servo import ServoSim


@pytest.fixture
def servo_sim() -> Iterator[ServoSim]:
    sim = ServoSim()
    sim.start()
    yield sim
    sim.close()

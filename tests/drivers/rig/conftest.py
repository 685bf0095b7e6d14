from __future__ import annotations

import pytest

from riftd.sim.grbl import GrblSim
from riftd.sim.servo import ServoSim


@pytest.fixture
def grbl_sim():
    sims = []

    def make(**kw):
        sim = GrblSim(**kw).start()
        sims.append(sim)
        return sim

    yield make
    for s in sims:
        s.close()


@pytest.fixture
def servo_sim():
    sim = ServoSim().start()
    yield sim
    sim.close()

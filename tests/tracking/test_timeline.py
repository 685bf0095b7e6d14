"""Device time -> VQF steps: what each kind of timestamp does, and the rates that bridge a short gap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from riftd.tracking.params import COUNTER_NAMES, WRAP_S, Counters
from riftd.tracking.timeline import Admission, Admit, Timeline, bridge_rates

TS = 0.001


def _timeline() -> tuple[Timeline, Counters]:
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    tl = Timeline(TS, 0.5, counters)
    tl.t_last = 10.0  # a sample at t = 10 s was fused
    return tl, counters


@pytest.mark.parametrize(
    ("t", "expect", "counter"),
    [
        (10.001, Admission(Admit.STEP, 1, False), None),
        (10.0014, Admission(Admit.STEP, 1, False), None),  # jitter within Ts/2
        (10.0, Admission(Admit.SKIP, 0, False), "duplicates"),
        (9.9995, Admission(Admit.SKIP, 0, False), "out_of_order"),
        (10.0003, Admission(Admit.SKIP, 0, False), "early"),
        (10.003, Admission(Admit.BRIDGE, 3, False), "gaps"),
        (10.5, Admission(Admit.BRIDGE, 500, False), "gaps"),
        (10.6, Admission(Admit.STEP, 1, True), "long_gaps"),
        (math.nan, Admission(Admit.SKIP, 0, False), "time_rejected"),
        (math.inf, Admission(Admit.SKIP, 0, False), "time_rejected"),
    ],
)
def test_each_kind_of_timestamp(t: float, expect: Admission, counter: str | None) -> None:
    tl, counters = _timeline()
    assert tl.admit(t) == expect
    assert tl.offset == 0.0
    counted = {k for k, v in counters.items() if v}
    assert counted == (
        set() if counter is None else {counter} | ({"bridged_samples"} if counter == "gaps" else set())
    )
    if counter == "gaps":
        assert counters["bridged_samples"] == expect.steps - 1


def test_the_first_sample_is_one_step() -> None:
    tl = Timeline(TS, 0.5, dict.fromkeys(COUNTER_NAMES, 0))
    assert tl.admit(123.0) == Admission(Admit.STEP, 1, False)


def test_a_32_bit_wrap_is_unwrapped_into_a_short_step() -> None:
    tl, counters = _timeline()
    t_raw = 10.001 - WRAP_S  # the device counter wrapped between the two samples
    assert tl.admit(t_raw) == Admission(Admit.STEP, 1, False)
    assert counters["time_wraps"] == 1 and tl.offset == WRAP_S
    assert tl.caller_time(t_raw + tl.offset) == pytest.approx(t_raw)


def test_a_backward_jump_that_is_no_wrap_resets_the_timeline_one_step_on() -> None:
    tl, counters = _timeline()
    assert tl.admit(2.0) == Admission(Admit.STEP, 1, True)
    assert counters["time_resets"] == 1
    assert 2.0 + tl.offset == pytest.approx(10.0 + TS)  # the internal time goes on, one step later
    assert tl.caller_time(10.0 + TS) == pytest.approx(2.0)


def test_bridge_rates_interpolate_between_the_samples_either_side() -> None:
    last, following = np.array([0.0, 1.0, 2.0]), np.array([4.0, 1.0, -2.0])
    g = bridge_rates(last, following, 4)
    np.testing.assert_allclose(g, [[1.0, 1.0, 1.0], [2.0, 1.0, 0.0], [3.0, 1.0, -1.0]])
    assert g.flags["C_CONTIGUOUS"]

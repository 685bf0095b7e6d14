"""Accelerometer clipping episodes: where they open and resolve is the same whether the flags come a batch
or a sample at a time, whatever the batch boundaries; a plateau is abandoned, not rebuilt."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from riftd.tracking.accel_clip import ClipEpisodes
from riftd.tracking.params import COUNTER_NAMES, GRAVITY_MS2
from riftd.tracking.vqf_filter import VqfFilter


def _episodes() -> ClipEpisodes:
    return ClipEpisodes(0.001, 1000.0, 4 * GRAVITY_MS2, True, dict.fromkeys(COUNTER_NAMES, 0))


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_batch_and_sample_edges_agree_across_any_boundaries(seed: int) -> None:
    rng = np.random.default_rng(seed)
    flags = rng.random(500) < 0.3
    one = _episodes()
    expect = [one.edge(bool(f)) for f in flags]
    batched = _episodes()
    cuts = [0, *sorted(rng.choice(np.arange(1, 500), size=60, replace=False).tolist()), 500]
    got: list[tuple[bool, bool]] = []
    for a, b in itertools.pairwise(cuts):
        edges = batched.edges(flags[a:b])
        got += (
            [(False, False)] * (b - a)
            if edges is None
            else list(zip(*(e.tolist() for e in edges), strict=True))
        )
    assert got == expect
    assert any(o for o, _ in expect) and any(r for _, r in expect)


def test_edges_follow_the_definition() -> None:
    """Opens at a clipped sample after an unclipped one; resolves at the second unclipped one in a row."""
    ep = _episodes()
    flags = [False, True, True, False, False, False, True, False, True, False, False]
    assert [ep.edge(f) for f in flags] == [
        (False, False),
        (True, False),
        (False, False),
        (False, False),
        (False, True),
        (False, False),
        (True, False),
        (False, False),
        (True, False),  # clipped again after one unclipped sample: ``open`` keeps the episode already open
        (False, False),
        (False, True),
    ]


def test_disabled_never_opens() -> None:
    ep = ClipEpisodes(0.001, 1000.0, 4 * GRAVITY_MS2, False, dict.fromkeys(COUNTER_NAMES, 0))
    assert ep.edges(np.array([False, True, True, False, False])) is None
    assert ep.edge(True) == (False, False)


def test_a_plateau_is_abandoned_and_counted() -> None:
    counters = dict.fromkeys(COUNTER_NAMES, 0)
    ep = ClipEpisodes(0.001, 1000.0, 4 * GRAVITY_MS2, True, counters)
    f = VqfFilter(0.001, False)
    ep.open(f, adjacent=False)
    assert ep.active
    rows = 2 * round(0.1 * 1000.0) + 3  # longer than any peak the rebuild handles
    g, a = np.zeros((rows, 3)), np.tile([4 * GRAVITY_MS2, 0.0, 0.0], (rows, 1))
    clip = np.tile([True, False, False], (rows, 1))
    assert ep.record(f, g, a, np.zeros((rows, 3)), clip, resolve=False) is None
    assert (ep.active, counters["accel_rebuild_abandoned"]) == (False, 1)

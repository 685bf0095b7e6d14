"""The binned-SAH BVH: structure invariants, traversal completeness, extreme inputs and the disk cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from riftd.render import bvh as bvh_mod
from riftd.render.bvh import MAX_DEPTH, MAX_LEAF, Bvh, build, build_cached, reachable_primitives
from riftd.render.meshes import generated_mesh

F64 = NDArray[np.float64]


def _check_tree(t: Bvh, lo: F64, hi: F64) -> None:
    """Every primitive in exactly one leaf, every box holds what is below it, children are adjacent."""
    assert sorted(t.prims.tolist()) == list(range(len(lo)))
    leaves = np.flatnonzero(t.n > 0)
    assert t.n[leaves].sum() == len(lo)
    for i in leaves:
        p = t.prims[t.a[i] : t.a[i] + t.n[i]]
        assert (t.lo[i] <= lo[p]).all() and (t.hi[i] >= hi[p]).all()
    inner = np.flatnonzero(t.n == 0)
    for i in inner:
        for c in (t.a[i], t.a[i] + 1):
            assert c > i and (t.lo[i] <= t.lo[c]).all() and (t.hi[i] >= t.hi[c]).all()
    assert t.depth <= MAX_DEPTH


def _bounds(tris: F64) -> tuple[F64, F64]:
    """Bounds [N, 3] of triangles [N, 3, 3] as their float32 vertices."""
    t = tris.astype(np.float32).astype(np.float64)
    return t.min(axis=1), t.max(axis=1)


def test_tree_invariants_on_a_generated_mesh() -> None:
    lo, hi = _bounds(generated_mesh(5000).triangles)
    t = build(lo, hi)
    _check_tree(t, lo, hi)
    assert t.n[t.n > 0].max() <= MAX_LEAF
    assert t.depth < 30  # SAH on a smooth surface: close to log2(5000 / leaf size)


def test_every_primitive_a_ray_can_reach_is_in_a_visited_leaf() -> None:
    rng = np.random.default_rng(1)
    c = rng.uniform(-5, 5, (400, 3))
    lo, hi = c - rng.uniform(0.05, 1.0, (400, 3)), c + rng.uniform(0.05, 1.0, (400, 3))
    t = build(lo, hi)
    o = rng.uniform(-8, 8, (150, 3))
    d = rng.normal(size=(150, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    reach = reachable_primitives(t, lo, hi, o, d)
    inv = 1.0 / d
    t1 = (lo[None] - o[:, None]) * inv[:, None]
    t2 = (hi[None] - o[:, None]) * inv[:, None]
    own = (np.minimum(t1, t2).max(-1) <= np.maximum(t1, t2).min(-1)) & (np.maximum(t1, t2).min(-1) >= 0)
    assert own.sum() > 50  # the check is not vacuous
    assert not (own & ~reach).any()


@pytest.mark.parametrize("case", ["one", "identical", "degenerate", "huge", "tiny"])
def test_extreme_inputs_build_valid_trees(case: str) -> None:
    base = generated_mesh(200).triangles
    if case == "one":
        tris = base[:1]
    elif case == "identical":  # every centroid equal: no SAH split exists, split by position
        tris = np.repeat(base[:1], 300, axis=0)
    elif case == "degenerate":  # zero-area slivers and points mixed in
        tris = base.copy()
        tris[::3, 1] = tris[::3, 0]
        tris[::3, 2] = tris[::3, 0]
    elif case == "huge":
        tris = base + 1e6
    else:
        tris = base * 1e-6
    lo, hi = _bounds(tris)
    t = build(lo, hi)
    _check_tree(t, lo, hi)
    if case == "identical":
        assert t.n[t.n > 0].max() <= MAX_LEAF


def test_bounds_are_rounded_outward_to_float32() -> None:
    lo = np.array([[0.1, 0.2, 0.3]])
    hi = np.array([[0.7, 0.8, 0.9]])
    t = build(lo, hi)
    assert (t.lo.astype(np.float64) <= lo).all() and (t.hi.astype(np.float64) >= hi).all()


def test_gpu_node_rows_carry_the_ints_bit_exactly() -> None:
    lo, hi = _bounds(generated_mesh(300).triangles)
    t = build(lo, hi)
    rows = t.gpu_nodes()
    assert rows.shape == (t.node_count, 8) and rows.dtype == np.float32
    assert np.array_equal(rows[:, 3].view(np.int32), t.a) and np.array_equal(rows[:, 7].view(np.int32), t.n)
    assert t.nbytes == t.node_count * 32 + len(lo) * 4


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one"):
        build(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        build(np.array([[0, 0, np.nan]]), np.ones((1, 3)))


def test_disk_cache_reuses_rebuilds_on_change_and_survives_corruption(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    lo, hi = _bounds(generated_mesh(800).triangles)
    first, cached = build_cached(lo, hi)
    assert not cached and bvh_mod.cache_dir() == tmp_path / "riftd" / "bvh"
    again, cached = build_cached(lo, hi)
    assert cached and np.array_equal(again.prims, first.prims) and np.array_equal(again.lo, first.lo)
    _, cached = build_cached(lo + 1.0, hi + 1.0)  # moved primitives: another key
    assert not cached
    (f,) = [p for p in bvh_mod.cache_dir().iterdir() if p.name.startswith(bvh_mod.content_key(lo, hi))]
    f.write_bytes(b"not an npz")
    rebuilt, cached = build_cached(lo, hi)
    assert not cached and np.array_equal(rebuilt.prims, first.prims)
    assert build_cached(lo, hi)[1]  # and the rebuilt file is good again


def test_bench_fit_exponent_recovers_known_slopes() -> None:
    from riftd.cli.bench.bvh import fit_exponent

    n = [1e3, 1e4, 1e5, 1e6]
    assert fit_exponent(n, [2.0 * x**0.5 for x in n]) == pytest.approx(0.5)
    assert fit_exponent(n, [3.0 * x for x in n]) == pytest.approx(1.0)
    assert np.isnan(fit_exponent([1e3], [1.0]))

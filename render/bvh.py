"""Bounding volume hierarchy over a scene's primitives: binned SAH, built on the CPU with numpy.

The build is level-synchronous: all nodes of one tree level are binned, scored and partitioned together
with segment reductions (``np.minimum.reduceat``) and one stable sort, so the Python loop runs once per
level rather than once per node. Each node tries ``BINS`` centroid bins on each axis and takes the split
with the lowest surface area heuristic cost (MacDonald and Booth 1990; binning as in Wald 2007, "On fast
Construction of SAH-based Bounding Volume Hierarchies"), or becomes a leaf when that is cheaper.

The flattened tree (``Bvh.gpu_nodes``) is what render/shaders/bvh.glsl traverses: two vec4 per node,
``(min.xyz, a)`` and ``(max.xyz, n)`` with a and n as int bits; n == 0: inner node whose children are
a and a + 1; n > 0: leaf holding ``prims[a : a + n]``. Bounds are rounded outward to float32, so a box
always contains its primitives' float32 vertices. Builds are cached on disk (``build_cached``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from riftd.render.scene import Box, SceneMesh, Sphere

log = logging.getLogger(__name__)

BINS = 16
SMALL_NODE = 8  # nodes of at most this many primitives are binned with SMALL_BINS
SMALL_BINS = 4
MAX_LEAF = 4  # leaves may hold up to this many primitives when SAH prefers it
MAX_DEPTH = 48  # the GLSL traversal stack (bvh.glsl BVH_STACK) holds this many entries
COST_TRAVERSAL = 1.0  # SAH: cost of one node visit relative to one primitive test
CACHE_VERSION = 2  # bump when the layout or the build changes, so old cache files are not reused

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Bvh:
    """A flattened BVH: ``lo``/``hi`` float32 [M, 3], ``a``/``n`` int32 [M], ``prims`` int32 [N]."""

    lo: NDArray[np.float32]
    hi: NDArray[np.float32]
    a: NDArray[np.int32]
    n: NDArray[np.int32]
    prims: NDArray[np.int32]
    depth: int
    build_s: float

    @property
    def node_count(self) -> int:
        return len(self.a)

    def gpu_nodes(self) -> NDArray[np.float32]:
        """float32 [M, 8] rows for the std430 node buffer (ints stored as their bits)."""
        out = np.zeros((self.node_count, 8), np.float32)
        out[:, 0:3] = self.lo
        out[:, 4:7] = self.hi
        out[:, 3] = self.a.astype(np.int32).view(np.float32)
        out[:, 7] = self.n.astype(np.int32).view(np.float32)
        return out

    @property
    def nbytes(self) -> int:
        """Bytes on the GPU for the tree (nodes + primitive references)."""
        return self.node_count * 32 + len(self.prims) * 4


def _outward_f32(lo: F64, hi: F64) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    lo32, hi32 = lo.astype(np.float32), hi.astype(np.float32)
    lo32 = np.where(lo32.astype(np.float64) > lo, np.nextafter(lo32, np.float32(-np.inf)), lo32)
    hi32 = np.where(hi32.astype(np.float64) < hi, np.nextafter(hi32, np.float32(np.inf)), hi32)
    return lo32, hi32


def _half_area(lo: F64, hi: F64) -> F64:
    d = np.maximum(hi - lo, 0.0)
    area: F64 = d[..., 0] * d[..., 1] + d[..., 1] * d[..., 2] + d[..., 2] * d[..., 0]
    return area


def _best_splits(
    nid: NDArray[np.int64], rel: F64, ext: F64, plo: F64, phi: F64, k: int, nbins: int
) -> tuple[F64, NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Binned SAH for ``k`` nodes: per node the cost (A_l n_l + A_r n_r, inf where no split exists), axis
    and split bin (primitives with bin >= split go right), plus each primitive's bins [n, 3].

    ``nid``: node (0..k-1) of each primitive; ``rel``: centroid minus its node's centroid minimum.
    """
    scale = np.divide(nbins * (1 - 1e-9), ext, out=np.zeros_like(ext), where=ext > 0)
    bins = np.clip((rel * scale[nid]).astype(np.int64), 0, nbins - 1)  # all in bin 0 on a flat axis
    best_cost = np.full(k, np.inf)
    best_axis = np.zeros(k, np.int64)
    best_split = np.zeros(k, np.int64)
    for axis in range(3):
        key = nid * nbins + bins[:, axis]
        cnt = np.bincount(key, minlength=k * nbins).reshape(k, nbins)
        b_lo = np.full((3, k * nbins), np.inf)
        b_hi = np.full((3, k * nbins), -np.inf)
        for col in range(3):
            np.minimum.at(b_lo[col], key, plo[:, col])
            np.maximum.at(b_hi[col], key, phi[:, col])
        bl = b_lo.T.reshape(k, nbins, 3)
        bh = b_hi.T.reshape(k, nbins, 3)
        n_l = np.cumsum(cnt, axis=1)[:, :-1]
        n_r = np.cumsum(cnt[:, ::-1], axis=1)[:, ::-1][:, 1:]
        a_l = _half_area(np.minimum.accumulate(bl, axis=1), np.maximum.accumulate(bh, axis=1))[:, :-1]
        a_r = _half_area(
            np.minimum.accumulate(bl[:, ::-1], axis=1)[:, ::-1],
            np.maximum.accumulate(bh[:, ::-1], axis=1)[:, ::-1],
        )[:, 1:]
        with np.errstate(invalid="ignore"):
            cost = np.where((n_l > 0) & (n_r > 0), a_l * n_l + a_r * n_r, np.inf)
        split = np.argmin(cost, axis=1)
        c_best = cost[np.arange(k), split]
        better = c_best < best_cost
        best_cost = np.where(better, c_best, best_cost)
        best_axis = np.where(better, axis, best_axis)
        best_split = np.where(better, split + 1, best_split)
    return best_cost, best_axis, best_split, bins


@dataclass
class _Tree:
    """A build in progress: the primitives in tree order (``order`` [N] their ids, ``lo``/``hi``/``cen``
    [N, 3]), and each finished level's nodes."""

    order: NDArray[np.int64]
    lo: F64
    hi: F64
    cen: F64
    node_lo: list[F64] = field(default_factory=list)
    node_hi: list[F64] = field(default_factory=list)
    node_a: list[NDArray[np.int64]] = field(default_factory=list)
    node_n: list[NDArray[np.int64]] = field(default_factory=list)


def build(lo: ArrayLike, hi: ArrayLike, max_leaf: int = MAX_LEAF) -> Bvh:
    """Build over primitives with bounds ``lo``/``hi`` [N, 3] (finite); primitive i keeps id i."""
    t0 = time.perf_counter()
    lo_a = np.asarray(lo, np.float64)
    hi_a = np.asarray(hi, np.float64)
    count = len(lo_a)
    if count == 0:
        raise ValueError("a BVH needs at least one primitive")
    if not (np.isfinite(lo_a).all() and np.isfinite(hi_a).all()):
        raise ValueError("primitive bounds must be finite")
    # primitive data kept in tree order (permuted with `order`), so each level reads it sequentially
    tree = _Tree(np.arange(count, dtype=np.int64), lo_a.copy(), hi_a.copy(), 0.5 * (lo_a + hi_a))
    starts = np.zeros(1, np.int64)
    counts = np.full(1, count, np.int64)
    offset = 0  # global id of this level's first node
    depth = 0
    while len(starts):
        starts, counts = _build_level(tree, starts, counts, offset, depth, max_leaf)
        offset += len(tree.node_a[-1])
        depth += 1
    node_lo32, node_hi32 = _outward_f32(np.concatenate(tree.node_lo), np.concatenate(tree.node_hi))
    return Bvh(
        lo=node_lo32,
        hi=node_hi32,
        a=np.concatenate(tree.node_a).astype(np.int32),
        n=np.concatenate(tree.node_n).astype(np.int32),
        prims=tree.order.astype(np.int32),
        depth=depth,
        build_s=time.perf_counter() - t0,
    )


def _build_level(
    tree: _Tree,
    starts: NDArray[np.int64],
    counts: NDArray[np.int64],
    offset: int,
    depth: int,
    max_leaf: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """One tree level: its nodes (``starts``/``counts`` into the tree-order arrays, the first with
    global id ``offset``) are bounded, scored, made leaves or split in place. Returns the next level's
    (starts, counts), the children in order."""
    k = len(starts)
    seg = np.cumsum(counts) - counts  # where each node's primitives begin in the level's arrays
    total = int(counts.sum())
    nid = np.repeat(np.arange(k), counts)
    pos = starts[nid] + (np.arange(total) - seg[nid])
    plo, phi, c = tree.lo[pos], tree.hi[pos], tree.cen[pos]
    node_lo = np.minimum.reduceat(plo, seg)
    node_hi = np.maximum.reduceat(phi, seg)
    c_lo = np.minimum.reduceat(c, seg)
    ext = np.maximum.reduceat(c, seg) - c_lo
    best_cost, side = _score_level(counts, nid, c - c_lo[nid], ext, plo, phi)
    area = _half_area(node_lo, node_hi)
    split_cost = COST_TRAVERSAL + np.divide(best_cost, area, out=np.zeros_like(area), where=area > 0)
    has_split = np.isfinite(best_cost)
    leaf = (counts <= 1) | ((counts <= max_leaf) & ((split_cost >= counts) | ~has_split))
    leaf |= depth >= MAX_DEPTH - 1
    median = ~leaf & ~has_split  # identical centroids and too many primitives: split by position
    split_nodes = np.flatnonzero(~leaf)
    # partition split nodes in place: left (bin below the split) first, order kept within each side
    rank = np.arange(total) - seg[nid]
    side = np.where(median[nid], rank >= counts[nid] // 2, side)
    right = side.astype(np.int64)
    cr = np.cumsum(right) - right
    rank_r = cr - cr[seg][nid]
    n_left = counts - np.add.reduceat(right, seg)
    dest = starts[nid] + np.where(side, n_left[nid] + rank_r, rank - rank_r)
    sel = ~leaf[nid]
    d = dest[sel]
    tree.order[d] = tree.order[pos[sel]]
    tree.lo[d], tree.hi[d], tree.cen[d] = plo[sel], phi[sel], c[sel]
    a = np.where(leaf, starts, 0)
    a[split_nodes] = offset + k + 2 * np.arange(len(split_nodes))
    tree.node_lo.append(node_lo)
    tree.node_hi.append(node_hi)
    tree.node_a.append(a)
    tree.node_n.append(np.where(leaf, counts, 0))
    s = starts[split_nodes]
    nl = n_left[split_nodes]
    return np.stack([s, s + nl], axis=1).reshape(-1), np.stack(
        [nl, counts[split_nodes] - nl], axis=1
    ).reshape(-1)


def _score_level(
    counts: NDArray[np.int64], nid: NDArray[np.int64], rel: F64, ext: F64, plo: F64, phi: F64
) -> tuple[F64, NDArray[np.bool_]]:
    """Per node its best split's SAH cost (inf: none), and per primitive whether it goes right of it.

    Nodes are scored in two groups: small ones (most nodes of the deep levels) with fewer bins, as a node
    of n primitives has at most n - 1 distinct splits anyway."""
    k, total = len(counts), len(nid)
    best_cost = np.full(k, np.inf)
    side = np.zeros(total, bool)  # the primitive goes right of its node's best split
    small = counts <= SMALL_NODE
    for group, nbins in ((small, SMALL_BINS), (~small, BINS)):
        nodes = np.flatnonzero(group)
        if not len(nodes):
            continue
        pm = group[nid]
        local = (np.cumsum(group) - 1)[nid[pm]]
        cost, axis, split, prim_bins = _best_splits(
            local, rel[pm], ext[nodes], plo[pm], phi[pm], len(nodes), nbins
        )
        best_cost[nodes] = cost
        side[pm] = prim_bins[np.arange(len(local)), axis[local]] >= split[local]
    return best_cost, side


# ---------------------------------------------------------------------------------------------- cache


def cache_dir() -> Path:
    """$XDG_CACHE_HOME/riftd/bvh (default ~/.cache/riftd/bvh)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "riftd" / "bvh"


def content_key(lo: ArrayLike, hi: ArrayLike, max_leaf: int = MAX_LEAF) -> str:
    """Hash of everything the tree depends on: the primitives' bounds, the build parameters, the layout."""
    h = hashlib.sha256(
        f"riftd-bvh v{CACHE_VERSION} bins={BINS}/{SMALL_BINS}@{SMALL_NODE} leaf={max_leaf} depth={MAX_DEPTH}".encode()
    )
    h.update(np.ascontiguousarray(lo, np.float64).tobytes())
    h.update(np.ascontiguousarray(hi, np.float64).tobytes())
    return h.hexdigest()[:32]


def build_cached(lo: F64, hi: F64, max_leaf: int = MAX_LEAF, use_cache: bool = True) -> tuple[Bvh, bool]:
    """``(bvh, from_cache)``: the tree from the disk cache when the same primitives were built before.

    Keyed by ``content_key`` (the hash of the transformed primitives, so a changed mesh file or scene
    transform never reuses a stale tree). A cache file that cannot be read is rebuilt and replaced.
    """
    if not use_cache:
        return build(lo, hi, max_leaf), False
    path = cache_dir() / f"{content_key(lo, hi, max_leaf)}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                t = Bvh(z["lo"], z["hi"], z["a"], z["n"], z["prims"], int(z["depth"]), float(z["build_s"]))
            if len(t.prims) == len(lo) and t.node_count > 0:
                return t, True
            log.warning("bvh cache %s does not match the scene; rebuilding", path)
        except (OSError, ValueError, KeyError) as exc:
            log.warning("bvh cache %s unreadable (%s); rebuilding", path, exc)
    if len(lo) >= 100_000:  # a build of 1M primitives takes about a minute: say what is happening
        log.info("building the BVH over %d primitives (cached afterwards in %s)", len(lo), path.parent)
    t = build(lo, hi, max_leaf)
    log.info("BVH: %d nodes, depth %d, built in %.2f s", t.node_count, t.depth, t.build_s)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, lo=t.lo, hi=t.hi, a=t.a, n=t.n, prims=t.prims, depth=t.depth, build_s=t.build_s)
        os.replace(tmp, path)
    except OSError as exc:  # a read-only cache is not an error: the tree is simply built each time
        log.info("bvh cache not written (%s)", exc)
    return t, False


# ------------------------------------------------------------------------------------------ reference


def reachable_primitives(bvh: Bvh, lo: F64, hi: F64, o: F64, d: F64) -> NDArray[np.bool_]:
    """Per ray (numpy, slow; for tests of the layout): which primitives a traversal would test.

    Returns bool [rays, N]: the primitive sits in a leaf the ray reaches (every box on the way entered at
    t >= 0). A correct tree reaches every primitive whose own box the ray hits.
    """
    nrays = len(o)
    reach = np.zeros((nrays, len(bvh.prims)), bool)
    inv = 1.0 / np.where(np.abs(d) < 1e-30, 1e-30, d)
    for r in range(nrays):
        stack = [0]
        while stack:
            i = stack.pop()
            t1 = (bvh.lo[i] - o[r]) * inv[r]
            t2 = (bvh.hi[i] - o[r]) * inv[r]
            tn = np.minimum(t1, t2).max()
            tf = np.maximum(t1, t2).min()
            if tn > tf * (1 + 1e-6) + 1e-12 or tf < 0:
                continue
            if bvh.n[i] > 0:
                reach[r, bvh.prims[bvh.a[i] : bvh.a[i] + bvh.n[i]]] = True
            else:
                stack += [int(bvh.a[i]), int(bvh.a[i]) + 1]
    return reach


# ------------------------------------------------------------------------------------ scene buffers


class SceneLike(Protocol):
    """What the scene buffers need from ``render.scene.Scene`` (read-only, as its frozen fields are)."""

    @property
    def spheres(self) -> tuple[Sphere, ...]: ...
    @property
    def boxes(self) -> tuple[Box, ...]: ...
    @property
    def meshes(self) -> tuple[SceneMesh, ...]: ...

    def triangles(self) -> NDArray[np.float32]: ...


def primitive_bounds(scene: SceneLike) -> tuple[F64, F64]:
    """Bounds [N, 3] of the tree's primitives in id order: triangles (export order), spheres, boxes."""
    tris = scene.triangles().astype(np.float64)  # the float32 vertices the GPU tests, exactly
    los = [tris.min(axis=1)] if len(tris) else []
    his = [tris.max(axis=1)] if len(tris) else []
    if scene.spheres:
        c = np.array([s.center for s in scene.spheres], np.float64)
        r = np.array([s.radius for s in scene.spheres], np.float64)[:, None]
        los.append(c - r)
        his.append(c + r)
    if scene.boxes:
        los.append(np.array([b.min for b in scene.boxes], np.float64))
        his.append(np.array([b.max for b in scene.boxes], np.float64))
    if not los:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(los), np.concatenate(his)


def pack_half2(uv: ArrayLike) -> NDArray[np.float32]:
    """float32 words holding two float16 (x low, y high), as GLSL unpackHalf2x16 reads them."""
    h = np.ascontiguousarray(uv, np.float32).astype(np.float16).view(np.uint16).astype(np.uint32)
    words: NDArray[np.float32] = (h[..., 0] | (h[..., 1] << 16)).view(np.float32)
    return words


def triangle_buffers(scene: SceneLike, first_mesh_id: int) -> dict[str, NDArray[np.float32]]:
    """``tris`` float32 [N, 12] (p0, material, p1, object id, p2, texture layer or -1) and
    ``tri_normals`` float32 [N * 3, 4] (unit normal, the vertex's uv as two float16 in w)."""
    tris = scene.triangles()
    n = len(tris)
    rows = np.zeros((max(n, 1), 12), np.float32)
    nrm = np.zeros((max(n, 1) * 3, 4), np.float32)
    if n:
        rows[:n, 0:3], rows[:n, 4:7], rows[:n, 8:11] = tris[:, 0], tris[:, 1], tris[:, 2]
        rows[:n, 3] = np.concatenate([m.material for m in scene.meshes])
        rows[:n, 7] = np.concatenate(
            [np.full(len(m.material), first_mesh_id + i) for i, m in enumerate(scene.meshes)]
        )
        rows[:n, 11] = np.concatenate([m.texture for m in scene.meshes])
        nrm[: 3 * n, :3] = np.concatenate([m.data.normals for m in scene.meshes]).reshape(-1, 3)
        uvs = [
            m.data.uvs if m.data.uvs is not None else np.zeros((len(m.material), 3, 2)) for m in scene.meshes
        ]
        nrm[: 3 * n, 3] = pack_half2(np.concatenate(uvs).reshape(-1, 2))
    return {"tris": rows, "tri_normals": nrm}


def scene_tree(scene: SceneLike, use_cache: bool = True) -> tuple[Bvh, bool]:
    """The scene's BVH over triangles, spheres and boxes (``(bvh, from_cache)``)."""
    lo, hi = primitive_bounds(scene)
    if len(lo) == 0:
        lo, hi = np.zeros((1, 3)), np.zeros((1, 3))  # planes only: one empty leaf the traversal skips
    return build_cached(lo, hi, use_cache=use_cache)

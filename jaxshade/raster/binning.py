"""Binning of triangles into fixed-size pixel windows, with static capacities.

Each raster triangle's pixel box is tiled by square windows of one of the
static sizes in :data:`WINDOW_SIZES`; the size is chosen per triangle to
minimize ``windows * (S^2 + WINDOW_OVERHEAD)`` (candidate pixels plus a
per-window cost), so work stays proportional to covered pixels for tiny,
large and needle-shaped triangles alike. The number of windows of each size is
a *capacity*: a static shape, chosen on the host by a cheap counting pass
(:func:`plan_raster`) so that jitted code never sees a data-dependent shape.
A window beyond its capacity is never silently dropped: the count is returned
next to the fragments and checked (see :mod:`jaxshade.raster.hard`).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from .setup import pixel_bbox

__all__ = ["WINDOW_SIZES", "ALL_SIZES", "RasterPlan", "window_layout", "enumerate_windows", "window_pixels",
           "round_capacity"]

#: Window sizes, a factor of 4 apart. Each size a plan uses is one bucket of the compiled rasterizer
#: (its own candidate, z-buffer and id passes): ~0.3-0.6 CPU s of XLA:CPU compile time per bucket.
#: Measured against (1, 2, 4, 8, 16, 32, 64) on an idle 2-core machine, interleaved in one process
#: (hard render; the cat at 512^2 and 1024^2, spheres of 5k and 80k triangles, a 320-face sphere
#: seen from close by): compile 9-41% less CPU time, warm renders within +-5% except the 5k
#: sphere at 256^2 (3.05 -> 3.42 ms); soft forward+backward: compile 2-9% less, warm -6 to +6%.
WINDOW_SIZES = (1, 4, 16, 64)
WINDOW_OVERHEAD = 12  # per-window cost in candidate-pixel units (gathers, index math)
#: indices into :data:`WINDOW_SIZES` of every size: a plan's default :attr:`RasterPlan.sizes`
ALL_SIZES = tuple(range(len(WINDOW_SIZES)))


@dataclasses.dataclass(frozen=True)
class RasterPlan:
    """Static raster capacities (hashable; part of the jit key).

    Attributes:
      capacities: number of windows of each size in :data:`WINDOW_SIZES`.
      clip: whether near-plane clipping is needed (some face crosses ``near``).
      margin: pixels added around every triangle's box (the soft support radius).
      fragments: soft coverage only: capacity for the candidates whose mask is
        nonzero; they are compacted before shading and blending, so shading and
        gradients cost only what the support covers. 0: no compaction.
      cull: back faces are skipped (``cull_backfaces=True``); the capacities
        were counted that way.
      triangles: hard coverage only: capacity for the raster triangles left
        after near clipping, culling and degenerate faces; they are compacted
        (in order) before the screen setup, so setup and binning cost what is
        drawn (a third of a closed mesh seen from outside). 0: no compaction
        (every raster triangle is set up).
      edges: soft coverage, edge mode only: capacity for the pixel pairs that
        may straddle a silhouette edge (:mod:`jaxshade.raster.edges`); 0: the
        plan was not made for edge-mode soft coverage.
      topology: edge mode: the digest of the mesh's welded topology
        (:func:`jaxshade.raster.edges.register_topology`); "" for none.
      sizes: indices into :data:`WINDOW_SIZES` of the sizes a triangle may use (default: all; each picks
        the cheapest of them). ``plan_raster(..., window_sizes="fewest")`` leaves out sizes that barely
        cut the cost: fewer buckets, a smaller program to compile. Capacities of the other sizes are 0.
    """

    capacities: tuple
    clip: bool = True
    margin: float = 0.0
    fragments: int = 0
    cull: bool = False
    triangles: int = 0
    edges: int = 0
    topology: str = ""
    sizes: tuple = ALL_SIZES

    def __post_init__(self):
        sizes = tuple(self.sizes)
        if not sizes or list(sizes) != sorted(set(sizes)) or not set(sizes) <= set(ALL_SIZES):
            raise ValueError(f"RasterPlan.sizes must be increasing indices into WINDOW_SIZES {ALL_SIZES}, "
                             f"got {self.sizes}")
        object.__setattr__(self, "sizes", sizes)
        if any(c for b, c in enumerate(self.capacities) if b not in sizes):
            raise ValueError(f"RasterPlan.capacities {self.capacities} has windows of a size outside sizes={sizes}")
        if len(self.capacities) != len(WINDOW_SIZES) or any(int(c) != c or c < 0 for c in self.capacities):
            raise ValueError(f"RasterPlan.capacities must be {len(WINDOW_SIZES)} non-negative integers, "
                             f"got {self.capacities}")
        if int(self.triangles) != self.triangles or self.triangles < 0:
            raise ValueError(f"RasterPlan.triangles must be a non-negative integer, got {self.triangles}")
        if int(self.edges) != self.edges or self.edges < 0:
            raise ValueError(f"RasterPlan.edges must be a non-negative integer, got {self.edges}")

    @property
    def windows(self) -> int:
        return int(sum(self.capacities))

    @property
    def candidates(self) -> int:
        """Candidate pixels evaluated per image (the work of the coverage stage)."""
        return int(sum(c * s * s for c, s in zip(self.capacities, WINDOW_SIZES)))

    def union(self, other: "RasterPlan") -> "RasterPlan":
        """A plan large enough for both (for batches of cameras or scenes)."""
        if self.cull != other.cull:
            raise ValueError("cannot unite a plan that culls back faces with one that does not: make every plan "
                             "with the same explicit cull_backfaces=True or False (jaxshade.batch.batch_plan does)")
        if self.sizes != other.sizes:  # a triangle's size depends on the sizes allowed: the counts would not hold
            raise ValueError(f"cannot unite plans counted with different window sizes ({self.sizes} and "
                             f"{other.sizes}): make every plan with plan_raster(..., window_sizes='all'), the default")
        # 0 triangles means "no compaction" (all of them), which covers any capacity
        triangles = 0 if 0 in (self.triangles, other.triangles) else max(self.triangles, other.triangles)
        return RasterPlan(tuple(max(a, b) for a, b in zip(self.capacities, other.capacities)),
                          self.clip or other.clip, max(self.margin, other.margin), max(self.fragments, other.fragments),
                          self.cull, triangles, max(self.edges, other.edges),
                          self.topology if self.topology == other.topology else "", self.sizes)


def round_capacity(count: int, headroom: float = 1.0) -> int:
    """Round ``count * headroom`` up to the next of 2^k * {1, 1.25, 1.5, 1.75}.

    Keeps the set of compiled shapes small when geometry changes a little.
    """
    c = int(math.ceil(count * headroom))
    if c <= 0:
        return 0
    if c <= 8:
        return 8
    base = 2 ** (c.bit_length() - 1)
    for f in (1.0, 1.25, 1.5, 1.75, 2.0):
        if base * f >= c:
            return int(base * f)
    return 2 * base  # unreachable


def window_layout(xy, valid, resolution, margin=0.0, sizes=ALL_SIZES):
    """Per-triangle window size index, window grid and pixel box.

    Args:
      xy: float [T, 3, 2]; valid: bool [T].
      sizes: static indices into :data:`WINDOW_SIZES` a triangle may choose from (the cheapest wins).
    Returns:
      size_idx int32 [T]; nx, ny int32 [T] windows across / down (0 if empty);
      bbox int32 [T, 4] (jmin, jmax, imin, imax).
    """
    bbox = pixel_bbox(xy, valid, resolution, margin)
    w = jnp.maximum(bbox[:, 1] - bbox[:, 0] + 1, 0)
    h = jnp.maximum(bbox[:, 3] - bbox[:, 2] + 1, 0)
    # Unrolled argmin over the sizes (first minimum wins): elementwise integer
    # ops only, which vectorize; an argmin over a [T, S] array does not.
    best = None
    for b in sizes:
        S = WINDOW_SIZES[b]
        shift = S.bit_length() - 1  # sizes are powers of two
        nx, ny = (w + S - 1) >> shift, (h + S - 1) >> shift
        cand = ((nx * ny).astype(jnp.float32) * float(S * S + WINDOW_OVERHEAD), jnp.full_like(w, b), nx, ny)
        if best is None:
            best = cand
        else:
            take = cand[0] < best[0]
            best = tuple(jnp.where(take, c, o) for c, o in zip(cand, best))
    _, size_idx, nx, ny = best
    return size_idx, nx, ny, bbox


def window_counts(size_idx, nx, ny):
    """int32 [len(WINDOW_SIZES)]: windows needed of each size."""
    return jax.ops.segment_sum(nx * ny, size_idx, num_segments=len(WINDOW_SIZES))


def enumerate_windows(capacities, size_idx, nx, ny, bbox):
    """The windows of every size with nonzero capacity, in one flat array, bucket after bucket.

    Bucket ``i`` (the ``i``-th size with nonzero capacity) occupies ``[offset_i, offset_i + C_i)``.
    One pass for all sizes (a prefix sum per size over the triangles, one scatter, one running max
    and one set of gathers) instead of one per size: each size's pass was ~18 kernels for XLA to
    compile (the cat at 512^2 uses 5 sizes).

    Args:
      capacities: static, windows of each size in :data:`WINDOW_SIZES`.
      size_idx, nx, ny: int32 [T] (see :func:`window_layout`); bbox: int32 [T, 4].
    Returns:
      buckets: static list of (size index b, offset, capacity C) for the nonzero capacities;
      t int32 [W] triangle of each window (W = sum of the capacities); x0, y0 int32 [W] its top-left
      pixel; ok bool [W] a real (not padding) window; needed int32 [len(buckets)] windows each size
      actually needs (``needed > capacity`` means overflow); orphans int32 [] windows needed by triangles
      whose size has no capacity at all (a reused plan whose view or geometry has changed): dropped, and
      counted.
    """
    buckets, off = [], 0
    for b, cap in enumerate(capacities):
        if cap:
            buckets.append((b, off, int(cap)))
            off += int(cap)
    W, T = off, size_idx.shape[0]
    sizes = np.array([b for b, _, _ in buckets], np.int32)
    n = nx * ny
    member = size_idx[None, :] == sizes[:, None]  # [B, T]
    cum = jnp.cumsum(jnp.where(member, n[None, :], 0), axis=1)  # per size, over the triangles
    needed = cum[:, -1]
    orphans = jnp.sum(jnp.where(jnp.any(member, axis=0), 0, n)).astype(jnp.int32)
    row = jnp.argmax(member, axis=0)  # the triangle's bucket (0 where its size has no capacity: not member)
    start = jnp.take_along_axis(cum, row[None, :], axis=0)[0] - n  # first window within its bucket
    offsets = jnp.asarray(np.array([o for _, o, _ in buckets], np.int32))
    caps = jnp.asarray(np.array([c for _, _, c in buckets], np.int32))
    mine = jnp.any(member, axis=0) & (n > 0) & (start < caps[row])
    # window k belongs to the last triangle starting at or before k: mark each start with its triangle,
    # then a running max (O(T + W), no binary search); every nonempty bucket's first window is a start,
    # and the marks carry bucket * T + triangle so that they increase across buckets too
    mark = jnp.zeros((W,), jnp.int32).at[jnp.where(mine, offsets[row] + start, W)].max(
        row.astype(jnp.int32) * T + jnp.arange(T, dtype=jnp.int32), mode="drop")
    t = jax.lax.cummax(mark) % T
    bucket_of = np.repeat(np.arange(len(buckets)), [c for _, _, c in buckets])  # static [W]
    local_k = jnp.asarray(np.arange(W, dtype=np.int32) - np.repeat([o for _, o, _ in buckets],
                                                                   [c for _, _, c in buckets]).astype(np.int32))
    ok = local_k < needed[bucket_of]
    local = local_k - start[t]
    nxt = jnp.maximum(nx[t], 1)
    S = jnp.asarray(np.array(WINDOW_SIZES, np.int32)[sizes[bucket_of]])
    x0 = bbox[t, 0] + (local % nxt) * S
    y0 = bbox[t, 2] + (local // nxt) * S
    return buckets, t, x0, y0, ok, needed, orphans


#: compact the drawn raster triangles only when their capacity is at most this fraction of all of them
#: (compaction costs a prefix sum, a scatter and a gather per triangle)
COMPACT_FRACTION = 0.75


def plan_from_counts(counts, clip: bool, margin: float, headroom: float, cull: bool = False,
                     drawn: int | None = None, total: int = 0, sizes: tuple = ALL_SIZES) -> RasterPlan:
    """A plan from window counts (of the window ``sizes`` used) and, optionally, the number of drawn raster
    triangles of ``total``."""
    counts = np.asarray(counts)
    triangles = 0
    if drawn is not None:
        triangles = max(round_capacity(int(drawn), headroom), 8)
        triangles = triangles if triangles <= COMPACT_FRACTION * total else 0
    return RasterPlan(tuple(round_capacity(int(c), headroom) for c in counts), bool(clip), float(margin), cull=cull,
                      triangles=triangles, sizes=tuple(sizes))


def window_pixels(xy, valid, resolution, plan: RasterPlan):
    """The candidate pixels of every window, bucket by bucket.

    Args:
      xy: float [T, 3, 2] pixel-space vertices; valid: bool [T].
      plan: capacities (and the margin around each triangle's box).
    Yields, per bucket with nonzero capacity C and window size S:
      t int32 [C] triangle of each window; jx int32 [C, 1, S] and iy int32
      [C, S, 1] pixel column and row indices; inb bool [C, S, S] the pixel is in
      its triangle's (margin-expanded, image-clipped) box and the window is
      real; overflow int32 [] windows needed beyond capacity (> 0: dropped; the first bucket's also counts
      the windows of sizes the plan has no capacity for).
    A plan without any window yields one empty bucket (C = 0, S = 1) whose overflow counts every window
    the view needs.
    """
    size_idx, nx, ny, bbox = window_layout(xy, valid, resolution, plan.margin, plan.sizes)
    if plan.windows == 0:
        empty = jnp.zeros((0, 1, 1), jnp.int32)
        yield jnp.zeros((0,), jnp.int32), empty, empty, empty > 0, jnp.sum(nx * ny).astype(jnp.int32)
        return
    buckets, t_all, x0_all, y0_all, ok_all, needed, orphans = enumerate_windows(plan.capacities, size_idx, nx, ny,
                                                                               bbox)
    for i, (b, off, cap) in enumerate(buckets):
        S = WINDOW_SIZES[b]
        t, x0, y0, ok = (a[off:off + cap] for a in (t_all, x0_all, y0_all, ok_all))
        off_s = jnp.arange(S, dtype=jnp.int32)
        jx = (x0[:, None] + off_s[None, :])[:, None, :]
        iy = (y0[:, None] + off_s[None, :])[:, :, None]
        box = bbox[t]
        inb = ok[:, None, None] & (jx <= box[:, 1, None, None]) & (iy <= box[:, 3, None, None])
        yield t, jx, iy, inb, jnp.maximum(needed[i] - cap, 0) + (orphans if i == 0 else 0)

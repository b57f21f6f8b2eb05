"""Screen-space triangle setup and the fill rule shared by every coverage path.

Edge functions. For raster triangle t with pixel-space vertices v0, v1, v2 and
edge i running from v_i to v_{i+1}, ``e_i(p) = s_i * cross(d_i, p - a_i)``,
where (a_i, d_i) is the edge written from its lexicographically smaller
endpoint (canonical form) and ``s_i = +-1`` makes ``e_i > 0`` inside the
triangle whatever its winding. Because two triangles sharing an edge evaluate
the same canonical expression on the same floats, their ``e`` values there are
exact negatives of each other.

Fill rule. A pixel center p is covered when every ``e_i(p) > 0``, or
``e_i(p) == 0`` on an edge the triangle *owns*: its top and right edges. In
pixel coordinates (x right, y down), with the edge direction D oriented so that
``cross(D, interior - a) > 0``, the edge is owned when D points down (dy > 0)
or exactly right (dy == 0, dx > 0): a horizontal edge with the interior below
it (a top edge) or an edge with the interior to its left (a right edge). The
neighbor across a shared edge has the opposite D, so exactly one of the two
owns it: a pixel center on a shared edge is covered exactly once (no cracks,
no double coverage). Degenerate (zero-area) triangles cover nothing.
"""
from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..camera import camera_to_pixels
from ..numerics import safe_div, safe_reciprocal
from ..types import Camera
from .clip import RasterTriangles

__all__ = ["ScreenTriangles", "screen_setup", "gather_edges", "coverage", "pixel_bbox", "pixel_centers", "EDGE_COLUMNS"]


@pytree_dataclass
class ScreenTriangles:
    """Per raster triangle screen data.

    Attributes:
      xy: float [T, 3, 2] pixel coordinates (x = column, y = row) of the vertices.
      invz: float [T, 3] 1 / camera depth of the vertices.
      valid: bool [T] in front of the near plane, finite and of nonzero area.
      table: float [T, 21] the edge data, seven columns per edge i
        (:data:`EDGE_COLUMNS`): canonical start point (ax, ay) and direction
        (dx, dy), sign s making the edge function positive inside, ownership
        (1.0 if the fill rule gives the edge to this triangle), and 1/Z of
        vertex i. Computed from plain [T] arrays (XLA:CPU handles a minor axis
        of 3 or 2 badly: interleaving [T, 3] columns took 33 ms for 327k
        triangles, stacking [T] columns 11 ms) and read by one row gather per
        window (:func:`gather_edges`; one gather per column compiles ~2 s slower).
    """

    xy: jnp.ndarray
    invz: jnp.ndarray
    valid: jnp.ndarray
    table: jnp.ndarray


EDGE_COLUMNS = ("ax", "ay", "dx", "dy", "s", "owned", "invz")


def screen_setup(tris: RasterTriangles, camera: Camera) -> ScreenTriangles:
    """Project raster triangles to pixels and build their edge data.

    Args:
      tris: :class:`RasterTriangles` with T triangles.
    Returns:
      :class:`ScreenTriangles`.
    """
    xy = camera_to_pixels(tris.cam, camera)  # [T, 3, 2]
    invz = safe_reciprocal(tris.cam[..., 2])
    x = [xy[:, i, 0] for i in range(3)]
    y = [xy[:, i, 1] for i in range(3)]
    iz = [invz[:, i] for i in range(3)]
    area2 = (x[1] - x[0]) * (y[2] - y[0]) - (y[1] - y[0]) * (x[2] - x[0])  # twice the signed area
    finite = jnp.all(jnp.isfinite(xy), axis=(1, 2))
    valid = tris.valid & finite & (area2 != 0)
    orient = jnp.where(area2 >= 0, 1.0, -1.0).astype(xy.dtype)
    rows = []
    for i in range(3):  # edge i: v_i -> v_{i+1}
        j = (i + 1) % 3
        lex = (x[i] < x[j]) | ((x[i] == x[j]) & (y[i] < y[j]))
        ax, ay = jnp.where(lex, x[i], x[j]), jnp.where(lex, y[i], y[j])
        dx, dy = jnp.where(lex, x[j] - x[i], x[i] - x[j]), jnp.where(lex, y[j] - y[i], y[i] - y[j])
        sign = jnp.where(lex, 1.0, -1.0).astype(xy.dtype) * orient
        Dx, Dy = (x[j] - x[i]) * orient, (y[j] - y[i]) * orient  # edge direction with cross(D, interior) > 0
        owned = (Dy > 0) | ((Dy == 0) & (Dx > 0))
        rows += [ax, ay, dx, dy, sign, owned.astype(xy.dtype), iz[i]]
    return ScreenTriangles(xy=xy, invz=invz, valid=valid, table=jnp.stack(rows, axis=1))


def gather_edges(table, idx):
    """The edge data of raster triangles ``idx`` as per-edge column tuples.

    Args:
      table: float [T, 21] (:attr:`ScreenTriangles.table`); idx: int [...].
    Returns:
      three tuples (ax, ay, dx, dy, s, owned, invz), each entry float [...].
    """
    rows = table[idx]
    k = len(EDGE_COLUMNS)
    return tuple(tuple(rows[..., i * k + c] for c in range(k)) for i in range(3))


def coverage(edges, px, py):
    """Fill rule, screen barycentrics and interpolated 1/Z at pixel positions.

    Args:
      edges: the output of :func:`gather_edges` (entries broadcastable with px).
      px, py: float [...] pixel-space positions.
    Returns:
      inside bool [...], (e0, e1, e2) float [...] edge values, invz float [...].
    """
    es = []
    inside = None
    for ax, ay, dx, dy, s, owned, _ in edges:
        e = s * (dx * (py - ay) - dy * (px - ax))
        ok = (e > 0) | ((e == 0) & (owned > 0))
        inside = ok if inside is None else inside & ok
        es.append(e)
    e0, e1, e2 = es
    total = e0 + e1 + e2
    # screen barycentric of vertex i is e_{i+1} / total
    num = e1 * edges[0][6] + e2 * edges[1][6] + e0 * edges[2][6]
    invz = safe_div(num, total)
    return inside, (e0, e1, e2), invz


def pixel_bbox(xy, valid, resolution, margin=0.0):
    """Inclusive ranges of pixel indices whose centers lie in each triangle's box.

    Args:
      xy: float [T, 3, 2]; valid: bool [T]; resolution: (M, N).
      margin: extra distance in pixels around the box (soft coverage support).
    Returns:
      int32 [T, 4]: (jmin, jmax, imin, imax), clipped to the image;
      empty (jmax < jmin) for invalid triangles.
    """
    M, N = resolution
    lo = jnp.min(xy, axis=1) - margin - 0.5
    hi = jnp.max(xy, axis=1) + margin - 0.5
    lim = jnp.array([N, M], dtype=xy.dtype)
    lo = jnp.clip(jnp.ceil(lo), -1, lim)  # clip in float first: coordinates may be huge
    hi = jnp.clip(jnp.floor(hi), -1, lim)
    lo = jnp.maximum(lo, 0).astype(jnp.int32)
    hi = jnp.minimum(hi, lim - 1).astype(jnp.int32)
    hi = jnp.where(valid[:, None], hi, lo - 1)
    return jnp.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=-1)


def pixel_centers(resolution, dtype):
    """float [M, N] x and y pixel-center coordinates (j + 0.5, i + 0.5)."""
    M, N = resolution
    py, px = jnp.meshgrid(jnp.arange(M, dtype=dtype) + 0.5, jnp.arange(N, dtype=dtype) + 0.5, indexing="ij")
    return px, py

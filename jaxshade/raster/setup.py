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

from .._fence import fenced
from .._pytree import pytree_dataclass
from ..camera import camera_to_pixels
from ..numerics import safe_div, safe_reciprocal
from ..types import Camera
from .clip import RasterTriangles

__all__ = ["ScreenTriangles", "screen_setup", "unpack", "coverage", "pixel_bbox", "pixel_centers", "EDGE_COLUMNS"]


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
        vertex i. Structure-of-arrays so that candidate evaluation runs on
        plain [C, ...] arrays (a minor axis of 3 or 2 defeats vectorization).
    """

    xy: jnp.ndarray
    invz: jnp.ndarray
    valid: jnp.ndarray
    table: jnp.ndarray


EDGE_COLUMNS = ("ax", "ay", "dx", "dy", "s", "owned", "invz")


def _cross2(u, v):
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def screen_setup(tris: RasterTriangles, camera: Camera) -> ScreenTriangles:
    """Project raster triangles to pixels and build their edge data.

    Args:
      tris: :class:`RasterTriangles` with T triangles.
    Returns:
      :class:`ScreenTriangles`.
    """
    xy = camera_to_pixels(tris.cam, camera)  # [T, 3, 2]
    invz = safe_reciprocal(tris.cam[..., 2])
    area2 = _cross2(xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0])  # twice the signed area
    finite = jnp.all(jnp.isfinite(xy), axis=(1, 2))
    valid = tris.valid & finite & (area2 != 0)
    # the columns are materialized before they are interleaved into the table: fused into the stack,
    # XLA:CPU recomputes the whole setup once per column (measured 3.3 ms of 4.8 for 80k triangles)
    cols = fenced(_edge_columns)(xy, invz, area2)
    table = jnp.stack(cols, axis=-1).reshape(-1, 3 * len(EDGE_COLUMNS))
    return ScreenTriangles(xy=xy, invz=invz, valid=valid, table=table)


def _edge_columns(xy, invz, area2):
    """The :data:`EDGE_COLUMNS` of every edge, each float [T, 3]."""
    p0, p1 = xy, jnp.roll(xy, -1, axis=1)  # edge i: v_i -> v_{i+1}
    orient = jnp.where(area2 >= 0, 1.0, -1.0).astype(xy.dtype)
    lex = (p0[..., 0] < p1[..., 0]) | ((p0[..., 0] == p1[..., 0]) & (p0[..., 1] < p1[..., 1]))
    a = jnp.where(lex[..., None], p0, p1)
    d = jnp.where(lex[..., None], p1 - p0, p0 - p1)
    s = jnp.where(lex, 1.0, -1.0).astype(xy.dtype) * orient[:, None]
    D = (p1 - p0) * orient[:, None, None]  # edge direction with cross(D, interior) > 0
    owned = (D[..., 1] > 0) | ((D[..., 1] == 0) & (D[..., 0] > 0))
    return [a[..., 0], a[..., 1], d[..., 0], d[..., 1], s, owned.astype(xy.dtype), invz]


def unpack(rows):
    """Split gathered table rows float [..., 21] into per-edge column tuples.

    Returns:
      three tuples (ax, ay, dx, dy, s, owned, invz), each entry float [...].
    """
    k = len(EDGE_COLUMNS)
    return tuple(tuple(rows[..., i * k + c] for c in range(k)) for i in range(3))


def coverage(edges, px, py):
    """Fill rule, screen barycentrics and interpolated 1/Z at pixel positions.

    Args:
      edges: the output of :func:`unpack` (entries broadcastable with px).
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

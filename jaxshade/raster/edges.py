"""Soft coverage, edge mode: analytic antialiasing of silhouette edges on the exact z-buffer.

The default soft coverage (``Soft(mode="edge")``). It starts from the hard
image -- exact coverage, exact depth test, every pixel shaded at its own
center -- and changes only the pixels whose centers straddle a *silhouette
edge*, in the spirit of nvdiffrast's ``antialias`` (Laine et al. 2020):

1. **Topology, once per mesh** (:func:`edge_topology`, :func:`register_topology`):
   for every edge of every face, the neighboring face and its vertex opposite
   the edge (-1 on a boundary or non-manifold edge). Computed on the host when
   a plan is made, with vertices at equal positions welded (uv seams are not
   boundaries), and recorded in the plan; without a plan, from the face
   indices alone (in the program when the faces are traced).
2. **Silhouette edges, per view** (:func:`silhouette_edges`): an edge of a face
   is a silhouette when the neighbor folds over it on screen (the opposite
   vertex lies on the face's own side of the edge: one of the two faces points
   away from the eye), or when there is no neighbor. Edges inside a continuous
   surface are never silhouettes, so a surface is never blended across its own
   triangle edges.
3. **Candidate pixel pairs** (:func:`edge_candidates`): horizontally and
   vertically adjacent pixels that show different faces (or one shows the
   background). The *front* face of the pair is the one covering a pixel (the
   closer one when both do); the pair is a candidate when that face has a
   silhouette edge at all. Candidates are compacted into a static capacity
   (``RasterPlan.edges``, counted by :func:`jaxshade.plan_raster`); overflow is
   counted in ``dropped``, never silent.
4. **Analytic coverage** (:func:`antialias`): along the segment from the front
   face's pixel center to the other one, find where the front face's boundary
   leaves it (the nearest crossing edge in that direction). If that edge is a
   silhouette edge, closer to perpendicular to the segment than parallel (an
   edge is handled by horizontal pairs or by vertical ones, never both), and
   crosses at distance ``dc`` in [0, 1] (:data:`CROSSING_SLACK` of slack), each pixel is
   treated as a box of width ``w = Soft.width`` along the segment:

       other pixel:  c_o += f_o (c_t - c_o),  f_o = clip((dc - 1 + w/2) / w, 0, 1)
       front pixel:  c_t += f_t (c_o - c_t),  f_t = clip((w/2 - dc) / w, 0, 1)

   (``c_t`` the front pixel's hard color, ``c_o`` the other's; with ``w = 1``
   this is nvdiffrast's blend; for ``w <= 1`` at most one of the two moves).
   ``dc`` is a differentiable function of the front face's projected vertices,
   so the image has gradients w.r.t. vertex positions and the camera at
   silhouettes and occlusion edges, and the colors' gradients reach the shading.
   For an edge shifted by ``delta``, ``f`` changes continuously, including when
   the edge crosses a pixel center (the pair moves on with the same value), so
   the image is continuous in the geometry. Against a hard target, the
   residual of a crossing at ``dc`` is odd about the pixel boundary, so the
   loss gradient of a translated edge averages to zero at the true position:
   the loss minimum is at the truth up to the sampling of the crossings.

Pixels of no candidate pair are untouched: bit-identical to hard coverage. As
``width`` goes to 0 the image converges to the hard one; at 0 it is the hard image, value and derivative
(a width of data: a hard stage of a fit runs its soft stages' program). Faces with a vertex
behind the near plane are not antialiased (no edge of theirs moves a pixel).
The result is clipped to [0, 1] (blends of in-range colors stay in range except
where a pixel receives several blends).
"""
from __future__ import annotations

import collections
import hashlib

import jax
import jax.numpy as jnp
import numpy as np

from .._cache import IdentityCache
from .._fence import fenced
from ..camera import camera_to_pixels, world_to_camera
from ..numerics import safe_div
from ..types import Camera
from .common import compact

__all__ = ["edge_topology", "register_topology", "plan_topology", "silhouette_edges", "edge_candidates",
           "near_silhouettes", "edge_blends", "antialias", "count_edge_candidates"]

#: silhouette edges are searched this many faces beyond the front face along a pixel pair's segment,
#: across the non-silhouette edges of one surface (faces smaller than a pixel cover no pixel center)
WALK_HOPS = 4

#: crossings up to this far beyond the segment's ends still count (rounding slack, in pixels). Kept tiny: a
#: crossing well beyond the other pixel's center means that pixel shows a surface in front of the walked one
#: (which the hard image resolved), and blending it would keep the image from converging to the hard one as
#: the width goes to 0 (measured: 5% of the cat's blended pairs at 96^2 with nvdiffrast's 1/16 px)
CROSSING_SLACK = 1e-3

_topology = IdentityCache(size=8)

#: welded topologies registered by plans, by content digest (see :func:`register_topology`)
_registry: "collections.OrderedDict[str, jnp.ndarray]" = collections.OrderedDict()
REGISTRY_SIZE = 64


def _edge_arrays(faces, xp):
    """Per face-edge (i: v_i -> v_{i+1}) its endpoints' min / max index and the face's third vertex, flat [3F]."""
    a = faces
    v0 = xp.stack([a[:, 0], a[:, 1], a[:, 2]], axis=1).reshape(-1)
    v1 = xp.stack([a[:, 1], a[:, 2], a[:, 0]], axis=1).reshape(-1)
    third = xp.stack([a[:, 2], a[:, 0], a[:, 1]], axis=1).reshape(-1)
    return xp.minimum(v0, v1), xp.maximum(v0, v1), third


def _topology_numpy(faces: np.ndarray, weld: np.ndarray | None = None) -> np.ndarray:
    """Topology from vertex indices, or from welded ids ``weld[v]`` when given (opposite vertices stay original)."""
    F = faces.shape[0]
    faces = faces.astype(np.int64)
    lo, hi, _ = _edge_arrays(faces if weld is None else weld[faces], np)
    third = _edge_arrays(faces, np)[2]
    order = np.lexsort((hi, lo))
    slo, shi = lo[order], hi[order]
    same = (slo[1:] == slo[:-1]) & (shi[1:] == shi[:-1])  # entry s and s + 1 share an edge
    prev = np.concatenate([[False], same[:-1]])
    nxt = np.concatenate([same[1:], [False]])
    pair = same & ~prev & ~nxt & (slo[:-1] != shi[:-1])  # exactly two face-edges, not a degenerate edge
    s = np.nonzero(pair)[0]
    out = np.full((2, 3 * F), -1, np.int64)
    for a, b in ((order[s], order[s + 1]), (order[s + 1], order[s])):
        out[0, a] = b // 3
        out[1, a] = third[b]
    return out.reshape(2, F, 3).astype(np.int32)


def _topology_jax(faces):
    F = faces.shape[0]
    lo, hi, third = _edge_arrays(faces, jnp)
    order = jnp.lexsort((hi, lo)).astype(jnp.int32)
    slo, shi = lo[order], hi[order]
    same = (slo[1:] == slo[:-1]) & (shi[1:] == shi[:-1])
    false = jnp.zeros((1,), bool)
    prev = jnp.concatenate([false, same[:-1]])
    nxt = jnp.concatenate([same[1:], false])
    pair = same & ~prev & ~nxt & (slo[:-1] != shi[:-1])
    n = 3 * F
    out = jnp.full((2, n), -1, jnp.int32)
    for a, b in ((order[:-1], order[1:]), (order[1:], order[:-1])):
        at = jnp.where(pair, a, n)
        out = out.at[0, at].set(b // 3, mode="drop").at[1, at].set(third[b], mode="drop")
    return out.reshape(2, F, 3)


def edge_topology(faces) -> jnp.ndarray:
    """Each face edge's neighbor face and the neighbor's vertex opposite the edge.

    Edge i of face f runs from ``faces[f, i]`` to ``faces[f, (i + 1) % 3]``.
    Two faces are neighbors across an edge when they are the only two faces
    using both its vertex indices (either winding). Concrete faces are
    analyzed on the host once per face array (cached by identity); traced
    faces in the program (a sort of the 3F edges).

    Args:
      faces: int32 [F, 3].
    Returns:
      int32 [2, F, 3]: ``[0]`` the neighbor face across edge i, ``[1]`` its
      vertex opposite the edge; -1 where the edge is on the boundary, shared
      by more than two faces, or degenerate.
    """
    if isinstance(faces, jax.core.Tracer):
        return _topology_jax(faces)
    return _topology.get(faces, (), lambda: jnp.asarray(_topology_numpy(np.asarray(faces))))


def register_topology(verts, faces) -> str:
    """Compute the topology of a concrete mesh with vertices at equal positions welded, and register it.

    Meshes often repeat a vertex at one position with different indices (uv or
    normal seams); welded, such a seam is an interior edge, not a boundary (which
    would be antialiased as a silhouette). The topology is kept in a small
    registry under a digest of its content, which :func:`jaxshade.plan_raster`
    records in ``RasterPlan.topology``, so that renders with that plan use the
    welded topology also when the vertices are traced (an optimizer moving them).

    Args: verts float [V, 3], faces int32 [F, 3] (concrete).
    Returns: the digest (str).
    """
    v, f = np.asarray(verts), np.asarray(faces)
    _, weld = np.unique(v.reshape(-1, 3), axis=0, return_inverse=True)
    topo = _topology_numpy(f, weld.reshape(-1))
    key = hashlib.sha1(topo.tobytes() + np.asarray(topo.shape).tobytes()).hexdigest()[:20]
    _registry[key] = jnp.asarray(topo)
    _registry.move_to_end(key)
    while len(_registry) > REGISTRY_SIZE:
        _registry.popitem(last=False)
    return key


def plan_topology(plan, faces) -> jnp.ndarray:
    """The topology a render uses: the plan's registered (welded) one, else :func:`edge_topology` of the faces.

    Raises OptionError if the plan's topology is no longer registered or belongs to another mesh.
    """
    from ..errors import OptionError

    key = "" if plan is None else plan.topology
    if not key:
        return edge_topology(faces)
    topo = _registry.get(key)
    if topo is None:
        raise OptionError("the plan's mesh topology is no longer registered (more than "
                          f"{REGISTRY_SIZE} meshes planned since): make the plan again with jaxshade.plan_raster")
    if topo.shape[1] != faces.shape[0]:
        raise OptionError(f"the plan was made for a mesh of {topo.shape[1]} faces, this one has {faces.shape[0]}")
    return topo


def _vertex_pixels(verts, camera: Camera):
    """Pixel positions float [V, 2] of the vertices and bool [V] whether each is in front of the near plane.

    NaN shim: vertices at or behind the near plane are projected with depth 1 (their faces are not
    antialiased; the value is never used), so neither value nor gradient divides by Z <= 0.
    """
    cam = world_to_camera(verts, camera)
    ok = cam[:, 2] >= camera.near
    z = jnp.where(ok, cam[:, 2], 1.0)
    return camera_to_pixels(jnp.concatenate([cam[:, :2], z[:, None]], axis=1), camera), ok


def _cross2(ax, ay, bx, by):
    return ax * by - ay * bx


def silhouette_edges(xy, front_ok, faces, opposites):
    """Which face edges are silhouettes in this view (no gradient: a discrete decision).

    Args:
      xy: float [V, 2] vertex pixel positions; front_ok: bool [V] in front of the near plane;
      faces: int32 [F, 3]; opposites: int32 [F, 3] from :func:`edge_opposites`.
    Returns:
      (face_ok bool [F]: the face can be antialiased -- every vertex in front of the near plane,
      distinct indices, nonzero screen area; sil bool [F, 3]: edge i is a silhouette edge).
    """
    xy = jax.lax.stop_gradient(xy)
    p = xy[faces]  # [F, 3, 2]
    x, y = [p[:, i, 0] for i in range(3)], [p[:, i, 1] for i in range(3)]
    area = _cross2(x[1] - x[0], y[1] - y[0], x[2] - x[0], y[2] - y[0])
    distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    ok = front_ok[faces]
    face_ok = ok[:, 0] & ok[:, 1] & ok[:, 2] & distinct & (area != 0)
    has = opposites >= 0
    o = jnp.maximum(opposites, 0)
    ox, oy = xy[o, 0], xy[o, 1]  # [F, 3]
    sil = []
    for i in range(3):
        j = (i + 1) % 3
        ex, ey = x[j] - x[i], y[j] - y[i]
        wing = _cross2(ex, ey, ox[:, i] - x[i], oy[:, i] - y[i])  # the opposite vertex's side of the edge
        # same side as the face's own third vertex (or edge-on): the neighbor folds over the edge
        folded = wing * jnp.sign(area) >= 0
        sil.append(~has[:, i] | ~front_ok[o[:, i]] | folded)
    return face_ok, jnp.stack(sil, axis=1)


def _pair_fronts(face_id, depth):
    """Front face of every pixel pair, both directions.

    Args: face_id int32 [M, N]; depth float [M, N].
    Returns: (front int32 [2, M, N]: the front face of the pair (p, right neighbor) / (p, lower
    neighbor), -1 for no pair; second bool [2, M, N]: the front face is the neighbor's.)
    """
    M, N = face_id.shape
    pad_c = lambda a, v: jnp.concatenate([a[:, 1:], jnp.full((M, 1), v, a.dtype)], axis=1)  # noqa: E731
    pad_r = lambda a, v: jnp.concatenate([a[1:], jnp.full((1, N), v, a.dtype)], axis=0)  # noqa: E731
    fronts, seconds = [], []
    for f1, z1, real in ((pad_c(face_id, -1), pad_c(depth, 0), jnp.arange(N) < N - 1),
                         (pad_r(face_id, -1), pad_r(depth, 0), (jnp.arange(M) < M - 1)[:, None])):
        f0, z0 = face_id, depth
        take1 = (f0 < 0) | ((f1 >= 0) & (z1 < z0))
        front = jnp.where(take1, f1, f0)
        fronts.append(jnp.where((f0 != f1) & real, front, -1))
        seconds.append(take1)
    return jnp.stack(fronts), jnp.stack(seconds)


def edge_candidates(face_id, depth, near_silhouette):
    """bool [2, M, N]: pixel pairs (p, right) / (p, down) that may straddle a silhouette edge.

    Args: face_id int32 [M, N]; depth float [M, N]; near_silhouette: bool [F] faces within
    :data:`WALK_HOPS` neighbors of a silhouette edge (:func:`near_silhouettes`).
    """
    front, _ = _pair_fronts(face_id, jax.lax.stop_gradient(depth))
    return (front >= 0) & near_silhouette[jnp.maximum(front, 0)]


def _grow(near, face_ok, sil, neighbors):
    across = near[jnp.maximum(neighbors, 0)] & (neighbors >= 0) & ~sil  # [F, 3]
    return near | (face_ok & _any3(across))


def near_silhouettes(face_ok, sil, neighbors, hops: int):
    """bool [F]: faces at most ``hops`` neighbors (across non-silhouette edges) from a silhouette edge.

    Each hop is materialized (:func:`jaxshade._fence.fenced`, the CPU backend only): fused, XLA:CPU
    recomputes the previous hop once per gathered neighbor, 3^hops times the silhouette test per face
    (measured on the 5k sphere at 256^2, 4 hops, the pass jitted alone on a loaded machine: 15.3 -> 3.2 ms;
    in the whole soft render on the idle machine the forward+backward went from 13.8 to 10.7 ms, two runs
    apart).
    """
    near = face_ok & _any3(sil)
    for _ in range(hops):
        near = fenced(_grow)(near, face_ok, sil, neighbors)
    return near


def _view(face_id, depth, verts, faces, camera, topology):
    xy, front_ok = _vertex_pixels(verts, camera)
    face_ok, sil = silhouette_edges(xy, front_ok, faces, topology[1])
    cand = edge_candidates(face_id, depth, near_silhouettes(face_ok, sil, topology[0], WALK_HOPS))
    return xy, face_ok, sil, cand


def count_edge_candidates(face_id, depth, verts, faces, camera, topology):
    """int32 []: candidate pixel pairs of a view (the ``edges`` capacity a plan needs)."""
    return jnp.sum(_view(face_id, depth, verts, faces, camera, topology)[3]).astype(jnp.int32)


def _pick3(a, edge):
    """``a[k, edge[k]]`` of a [K, 3] array (or of a list of three [K] arrays) as selects: XLA:CPU runs a
    gather or a reduction over an axis of 3 as a loop of its own (about 0.1 ms per use for 2560 pairs)."""
    a0, a1, a2 = (a[:, i] for i in range(3)) if hasattr(a, "shape") else a
    return jnp.where(edge == 0, a0, jnp.where(edge == 1, a1, a2))


def _any3(a):
    """bool [K]: any of the three columns of a bool [K, 3] (see :func:`_pick3`)."""
    return a[:, 0] | a[:, 1] | a[:, 2]


def _exit_crossing(xy, faces, f, cx, cy, down, ds):
    """Where the segment from the front pixel center leaves face ``f`` (per candidate, [K]).

    Returns (t float [K]: distance along the segment toward the other pixel, differentiable;
    edge int32 [K]: the edge crossed; steep bool [K]: the edge is closer to perpendicular to the
    segment than parallel; found bool [K]: some edge crosses the segment's line).
    """
    vx = xy[faces[f]]  # [K, 3, 2], differentiable in the vertices and the camera
    X, Y = vx[..., 0] - cx[:, None], vx[..., 1] - cy[:, None]
    u = jnp.where(down[:, None], Y, X)  # along the segment
    v = jnp.where(down[:, None], X, Y)  # across it
    ts, crosses, steep = [], [], []
    for i in range(3):
        j = (i + 1) % 3
        du, dv = u[:, j] - u[:, i], v[:, j] - v[:, i]
        c = (v[:, i] >= 0) != (v[:, j] >= 0)
        inter = u[:, i] - safe_div(v[:, i] * du, dv)  # where the edge meets the segment's line
        ts.append(jnp.where(c, ds * inter, 0.0))
        crosses.append(c)
        steep.append(jnp.abs(dv) >= jnp.abs(du))
    # the point leaving toward the other pixel has the largest signed intercept (the first on ties)
    m = [jnp.where(c, jax.lax.stop_gradient(t), -jnp.inf) for c, t in zip(crosses, ts)]
    edge = jnp.where(m[1] > m[0], 1, 0)
    edge = jnp.where(m[2] > jnp.maximum(m[0], m[1]), 2, edge).astype(jnp.int32)
    found = crosses[0] | crosses[1] | crosses[2]
    return _pick3(ts, edge), edge, found & _pick3(steep, edge), found


def edge_blends(face_id, depth, verts, faces, camera: Camera, topology, *, width, capacity: int | None):
    """The blends of the edge-mode antialiasing: ``image[dst] += f * (image[src] - image[dst])``.

    Args: as :func:`antialias` (less the image).
    Returns:
      (dst int32 [2K]: the pixel changed, M N for none; src int32 [2K]: the pixel it blends toward;
      f float [2K]: the blend fraction in [0, 1/2], differentiable in the vertices and the camera;
      dropped int32 []), with K = ``capacity`` (2 M N if None).
    """
    M, N = face_id.shape
    P = M * N
    dt = verts.dtype
    xy, face_ok, sil, cand = _view(face_id, depth, verts, faces, camera, topology)
    front, second = _pair_fronts(face_id, jax.lax.stop_gradient(depth))
    cand, front, second = cand.reshape(-1), front.reshape(-1), second.reshape(-1)
    if capacity is None or capacity >= 2 * P:
        q = jnp.arange(2 * P, dtype=jnp.int32)
        real = cand
        dropped = jnp.zeros((), jnp.int32)
    else:
        q, n = compact(cand, capacity)
        real = jnp.arange(capacity) < n
        dropped = jnp.maximum(n - capacity, 0)
    down = q >= P  # the pair's direction: (p, p + N) instead of (p, p + 1)
    p0 = q % P
    p1 = p0 + jnp.where(down, N, 1)
    sec = second[q]
    pt, po = jnp.where(sec, p1, p0), jnp.where(sec, p0, p1)  # the front face's pixel and the other one
    ds = jnp.where(sec, -1.0, 1.0).astype(dt)  # the other pixel lies at +1 (ds = 1) or -1 along the segment
    cx = (pt % N).astype(dt) + 0.5
    cy = (pt // N).astype(dt) + 0.5
    # walk along the segment from the front face across non-silhouette edges (one continuous surface,
    # triangles that cover no pixel center) until a silhouette edge is left. A lax.fori_loop of one hop: every
    # soft program traces and compiles one hop instead of WALK_HOPS + 1 unrolled ones (a first camera fit of the
    # framed cat at 128^2, 2026-12-25, one run each: 57.1 s against 67.3 s, 42.5 s compiling against 50.6 s; its
    # blends round about 1e-5 apart from the unrolled walk's, which docs/performance.md compares on the
    # geometry benchmark)
    def hop(_, carry):
        f, alive, hit, dc = carry
        t, edge, steep, crossing = _exit_crossing(xy, faces, f, cx, cy, down, ds)
        at = _pick3(sil[f], edge)
        new = alive & crossing & at
        hit = hit | (new & steep)
        dc = jnp.where(new, t, dc)
        nxt = _pick3(topology[0][f], edge)
        alive = alive & crossing & ~at & (nxt >= 0) & (jax.lax.stop_gradient(t) < 1.0 + CROSSING_SLACK)
        f = jnp.maximum(nxt, 0)
        return f, alive & face_ok[f], hit, dc

    f = jnp.maximum(front[q], 0)
    carry = (f, real & face_ok[f], jnp.zeros(q.shape, bool), jnp.zeros(q.shape, dt))
    _, _, hit, dc = jax.lax.fori_loop(0, WALK_HOPS + 1, hop, carry)
    ok = hit & (dc > -CROSSING_SLACK) & (dc < 1.0 + CROSSING_SLACK)
    dc = jnp.clip(dc, 0.0, 1.0)
    w = jnp.asarray(width, dt)
    ok = ok & (w > 0)  # width 0: hard coverage, no blend (and a divisor of 1, so that no derivative is NaN)
    w = jnp.where(w > 0, w, 1.0)
    f_o = jnp.where(ok, jnp.clip((dc - 1.0 + 0.5 * w) / w, 0.0, 1.0), 0.0)  # the other pixel, toward the front's
    f_t = jnp.where(ok, jnp.clip((0.5 * w - dc) / w, 0.0, 1.0), 0.0)  # the front pixel, toward the other's
    dst = jnp.concatenate([jnp.where(ok, po, P), jnp.where(ok, pt, P)])
    return dst, jnp.concatenate([pt, po]), jnp.concatenate([f_o, f_t]), dropped


def antialias(image, face_id, depth, verts, faces, camera: Camera, topology, *, width, capacity: int | None,
              straight_through: bool = False):
    """Analytic antialiasing of silhouette edges (see the module docstring).

    Args:
      image: float [M, N, 3] the hard image (clipped colors, background).
      face_id: int32 [M, N], depth: float [M, N]: the hard fragments (:class:`jaxshade.Fragments`).
      verts: float [V, 3] world positions (differentiated); faces: int32 [F, 3];
      camera: :class:`jaxshade.Camera` (differentiated);
      topology: int32 [2, F, 3] from :func:`edge_topology`;
      width: float [] box-filter width in pixels, in [0, 1] (0: ``image`` itself, value and derivative);
      capacity: static number of candidate pairs processed (None: all 2 M N pairs, no compaction).
      straight_through: bool [] (data): True returns ``image`` itself as the value, with the antialiased
        image's derivative (``aa - stop_gradient(aa - image)``: exactly ``image`` where it is 1, ``aa`` where 0).
    Returns:
      (image float [M, N, 3] in [0, 1], int32 [] candidate pairs dropped for lack of capacity).
    """
    M, N = face_id.shape
    P = M * N
    # materialized before the scatter (jaxshade._fence): fused into its update computation, XLA:CPU may re-run
    # the walk once per pixel pair and channel
    dst, src, f, dropped = fenced(lambda *a: edge_blends(*a, width=width, capacity=capacity))(
        face_id, depth, verts, faces, camera, topology)
    flat = image.reshape(P, 3)
    delta = f.astype(image.dtype)[:, None] * (flat[src] - flat[jnp.minimum(dst, P - 1)])
    out = flat.at[dst].add(delta, mode="drop")
    aa = jnp.clip(out, 0.0, 1.0).reshape(M, N, 3)
    # straight_through: value image + (aa - aa) = image exactly, derivative the antialiased image's (as without)
    aa = jnp.where(straight_through, jax.lax.stop_gradient(image) + (aa - jax.lax.stop_gradient(aa)), aa)
    # width 0: the hard image, bit for bit, and its derivative (without the select, the clip's derivative at a
    # saturated color would be halved)
    return jnp.where(jnp.asarray(width) > 0, aa, image), dropped

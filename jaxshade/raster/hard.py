"""Exact hard coverage: a z-buffer over pixel centers.

Pipeline: faces -> camera space -> near-plane clipping (:mod:`.clip`) ->
screen setup and fill rule (:mod:`.setup`) -> candidates -> z-buffer ->
per-pixel barycentrics (differentiable in the vertex positions).

Two ways to produce candidates, with identical results:

* **windows** (default): each triangle's pixel box is tiled by fixed-size
  windows (:mod:`.binning`) whose capacities come from a :class:`RasterPlan`;
  cost grows with pixels plus candidate fragments.
* **dense** fallback, used when geometry is traced (inside ``jit`` or
  ``vmap``) and no plan was given: every pixel is tested against every
  triangle, in chunks of triangles under ``lax.scan``, so memory stays
  bounded; cost grows with pixels x triangles. Pass ``plan=`` to avoid it.

Depth test and tie-break: the closest fragment wins (largest interpolated
1/Z, the quantity that is exactly affine in screen space); among fragments at
exactly equal depth the lowest face index wins (then the lower raster
triangle of a clipped face), so the image never depends on the order of the
triangle list otherwise.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import _jit
from .._fence import fenced
from .._jit import program_jit
from .._pytree import pytree_dataclass
from ..camera import world_to_camera
from ..errors import OptionError
from ..numerics import safe_div
from ..types import Camera, Mesh
from ..validate import validate_geometry
from .binning import (
    ALL_SIZES,
    WINDOW_SIZES,
    RasterPlan,
    plan_from_counts,
    round_capacity,
    window_counts,
    window_layout,
    window_pixels,
)
from .clip import RasterTriangles
from .common import (
    DENSE_CHUNK,
    compact,
    concrete,
    front_facing,
    gather_columns,
    is_concrete,
    parse_check_capacity,
    raster_triangles,
    report_dropped,
)
from .cull import culling_is_exact, parse_cull
from .hostplan import WINDOW_SIZE_MODES, host_counts
from .setup import ScreenTriangles, coverage, gather_edges, pixel_centers, screen_setup
from .soft import count_live

__all__ = ["Fragments", "rasterize", "plan_raster"]

@pytree_dataclass
class Fragments:
    """What the hard rasterizer leaves at each pixel.

    Attributes:
      face_id: int32 [M, N] index of the visible face, -1 where no face covers the pixel center.
      bary: float [M, N, 3] perspective-correct barycentrics of the pixel center with
        respect to the visible face's vertices (1/3 each where ``face_id == -1``).
      depth: float [M, N] camera depth Z of the visible point (0 where ``face_id == -1``).
      dropped: int32 [] windows or faces dropped because a plan's capacities were
        exceeded (always 0 with an automatic plan; nonzero triggers a CapacityWarning).
    """

    face_id: jnp.ndarray
    bary: jnp.ndarray
    depth: jnp.ndarray
    dropped: jnp.ndarray

    @property
    def mask(self) -> jnp.ndarray:
        """bool [M, N]: pixel centers covered by some face."""
        return self.face_id >= 0


@functools.partial(program_jit, static_argnames="cull")
def _count(verts, faces, camera, margin, cull=False):
    tris, _ = raster_triangles(verts, faces, camera, clip=True, cull=cull)
    st = screen_setup(tris, camera)
    size_idx, nx, ny, _ = window_layout(st.xy, st.valid, camera.resolution, margin)
    cam = world_to_camera(verts, camera)[faces]
    n_in = jnp.sum(cam[..., 2] >= camera.near, axis=-1)
    crossing = (n_in > 0) & (n_in < 3) & (front_facing(cam) if cull else True)
    return window_counts(size_idx, nx, ny), jnp.any(crossing), jnp.sum(tris.valid)


def plan_raster(mesh: Mesh, camera: Camera, *, headroom: float = 1.0, margin: float = 0.0, soft=None,
                cull_backfaces="auto", window_sizes: str = "all") -> RasterPlan:
    """Count the windows a view needs and return static capacities.

    On the CPU backend the count runs on the host in NumPy, as an upper bound of the device's
    (:mod:`jaxshade.raster.hostplan`); where that bound does not apply (a face near or across the near
    plane, other backends) a compiled counting pass counts exactly.

    Args:
      mesh, camera: concrete (not traced) geometry.
      headroom: factor applied to the counts, for reusing the plan while the
        geometry or camera moves (e.g. 1.5 under an optimizer).
      margin: extra pixels around every triangle (soft coverage support radius).
      soft: a :class:`jaxshade.Soft`: plan for soft coverage. Edge mode (the
        default): the hard capacities plus the capacity for the pixel pairs
        that may straddle a silhouette edge (``plan.edges``, counted on the
        hard image of this view). Blur mode: margin = its support radius, plus
        the capacity for live fragments.
      cull_backfaces: True: count front faces only (the plan then culls back
        faces); False: every face; "auto": True exactly when culling cannot
        change the hard image (:func:`jaxshade.raster.cull.culling_is_exact`;
        also for edge-mode soft coverage, which antialiases the hard image;
        never for blur-mode soft coverage). The decision is recorded in ``plan.cull``.
      window_sizes: "all" (default): every triangle picks the cheapest of every window size; plans can be
        united (:meth:`RasterPlan.union`). "fewest": only the fewest sizes within 5% of the best candidate
        cost (:func:`jaxshade.raster.hostplan.choose_sizes`), for a smaller program that compiles faster
        (eager renders plan so); with the host count only, else every size.
    Returns:
      :class:`RasterPlan`.
    """
    if window_sizes not in WINDOW_SIZE_MODES:
        raise OptionError(f"unknown window_sizes {window_sizes!r}: choose one of {WINDOW_SIZE_MODES}")
    vals = concrete((mesh.verts, mesh.faces, camera))
    if vals is None:
        raise ValueError("plan_raster needs concrete geometry: call it outside jit/vmap, on the initial scene")
    blur = soft is not None and soft.mode == "blur"
    if blur:
        margin = max(float(margin), soft.support())
    cull = resolve_cull(cull_backfaces, mesh, camera, soft=blur)
    if mesh.num_faces == 0:
        return RasterPlan((0,) * len(WINDOW_SIZES), False, float(margin), cull=cull)
    dtypes = [x.dtype for x in jax.tree_util.tree_leaves((vals[0], vals[2])) if jnp.issubdtype(x.dtype, jnp.floating)]
    counted = None
    if _jit.platform() == "cpu":
        counted = host_counts(vals[0], vals[1], vals[2], float(margin), cull,
                              max(dtypes, key=lambda d: np.finfo(d).eps), window_sizes)
    if counted is None:  # the compiled pass: exact, every window size
        counts, needs_clip, drawn = _count(mesh.verts, mesh.faces, camera, float(margin), cull)
        needs_clip, sizes = bool(needs_clip), ALL_SIZES
    else:
        (counts, drawn, sizes), needs_clip = counted, False
    T = mesh.num_faces * (2 if needs_clip else 1)
    plan = plan_from_counts(counts, needs_clip, margin, headroom, cull, drawn=None if blur else int(drawn), total=T,
                            sizes=sizes)
    if blur:
        live = int(count_live(mesh.verts, mesh.faces, camera, soft, plan))
        plan = dataclasses.replace(plan, fragments=max(round_capacity(live, headroom), 8))
    elif soft is not None:  # edge mode: the pixel pairs that may straddle a silhouette edge
        from .edges import plan_topology, register_topology

        plan = dataclasses.replace(plan, topology=register_topology(vals[0], vals[1]))
        pairs = int(_count_edges(mesh.verts, mesh.faces, camera, plan_topology(plan, mesh.faces), plan))
        plan = dataclasses.replace(plan, edges=max(round_capacity(pairs, headroom), 8))
    return plan


@functools.partial(program_jit, static_argnames="plan")
def _count_edges(verts, faces, camera, topology, plan):
    from .edges import count_edge_candidates

    frags = _rasterize(verts, faces, camera, plan)
    return count_edge_candidates(frags.face_id, frags.depth, verts, faces, camera, topology)


def _window_candidates(st: ScreenTriangles, resolution, plan: RasterPlan):
    """Candidate fragments of every window, bucket by bucket.

    Returns a list over buckets of (invz float [C, S, S]: interpolated 1/Z where
    the pixel center is covered, 0 elsewhere; t int32 [C] raster triangle of
    each window; jx int32 [C, 1, S], iy int32 [C, S, 1] pixel column and row;
    windows dropped for lack of capacity).
    """
    out = []
    for t, jx, iy, inb, over in window_pixels(st.xy, st.valid, resolution, plan):
        edges = gather_edges(st.table, t[:, None, None])  # per-window columns, [C, 1, 1] each
        inside, _, invz = coverage(edges, (jx + 0.5).astype(st.xy.dtype), (iy + 0.5).astype(st.xy.dtype))
        out.append((jnp.where(inside & inb, invz, 0), t, jx, iy, over))
    return out


def _zbuffer_windows(st: ScreenTriangles, resolution, plan: RasterPlan):
    """Closest raster triangle per pixel via window candidates. Returns (rid [M*N], dropped []).

    A covered candidate has 1/Z > 0 (every raster triangle lies beyond the near
    plane), so 1/Z = 0 marks the others: they leave the z-buffer unchanged and
    need neither a masked pixel index nor a materialized triangle id.
    """
    M, N = resolution
    P = M * N
    T = st.valid.shape[0]
    # Materialize the candidates' 1/Z (4 bytes a candidate) before the scatters: fused into a
    # scatter, the coverage test would run serially inside its loop, once per scatter (measured
    # 2x slower for 80k triangles at 512 x 512; see jaxshade._fence). Pixel indices and triangle
    # ids are cheap functions of the per-window data and are recomputed inside the scatters.
    cands = fenced(lambda st: _window_candidates(st, resolution, plan))(st)
    dropped = sum((c[4] for c in cands), jnp.zeros((), jnp.int32))
    lins = [iy * N + jx for _, _, jx, iy, _ in cands]  # [C, S, S]; beyond the image only where 1/Z = 0
    zbuf = jnp.zeros((P,), st.xy.dtype)
    for (invz, _, _, _, _), lin in zip(cands, lins):
        zbuf = zbuf.at[lin].max(invz, mode="drop")
    rid = jnp.full((P,), T, jnp.int32)
    for (invz, t, _, _, _), lin in zip(cands, lins):
        win = (invz > 0) & (invz == zbuf[jnp.minimum(lin, P - 1)])
        rid = rid.at[jnp.where(win, lin, P)].min(jnp.broadcast_to(t[:, None, None], invz.shape), mode="drop")
    return rid, dropped


def _zbuffer_dense(st: ScreenTriangles, resolution):
    """Closest raster triangle per pixel by testing every triangle (chunked scan). rid [M*N]."""
    T = st.valid.shape[0]
    px, py = pixel_centers(resolution, st.xy.dtype)
    px, py = px.reshape(-1, 1), py.reshape(-1, 1)
    pad = (-T) % DENSE_CHUNK
    ids = jnp.concatenate([jnp.arange(T, dtype=jnp.int32), jnp.zeros((pad,), jnp.int32)]).reshape(-1, DENSE_CHUNK)
    real = (jnp.arange(T + pad) < T).reshape(-1, DENSE_CHUNK)

    def step(carry, chunk):
        best, rid = carry
        t, r = chunk
        inside, _, invz = coverage(gather_edges(st.table, t[None]), px, py)  # [P, K]
        inside = inside & (st.valid[t] & r)[None]
        invz = jnp.where(inside, invz, 0)
        m = jnp.max(invz, axis=1)
        first = jnp.min(jnp.where(inside & (invz == m[:, None]), t[None], T), axis=1)
        take = m > best
        return (jnp.where(take, m, best), jnp.where(take, first, rid)), None

    P = px.shape[0]
    init = (jnp.zeros((P,), st.xy.dtype), jnp.full((P,), T, jnp.int32))
    (_, rid), _ = jax.lax.scan(step, init, (ids, real))
    return rid


def _bary_columns(x, y, iz, px, py):
    """Perspective-correct barycentrics (three arrays) and depth from per-vertex columns."""
    e = [(x[(i + 1) % 3] - x[i]) * (py - y[i]) - (y[(i + 1) % 3] - y[i]) * (px - x[i]) for i in range(3)]
    w = [e[1] * iz[0], e[2] * iz[1], e[0] * iz[2]]  # unnormalized perspective weights
    total_w = w[0] + w[1] + w[2]
    lam = [safe_div(wi, total_w) for wi in w]
    return lam, safe_div(e[0] + e[1] + e[2], total_w)


def perspective_barycentrics(xy, invz, basis, px, py):
    """Perspective-correct barycentrics and depth of points inside raster triangles.

    Differentiable in ``xy`` and ``invz`` (the coverage decision is made elsewhere).

    Args:
      xy: float [..., 3, 2] pixel-space vertices; invz: float [..., 3];
      basis: float [..., 3, 3] barycentric basis to the parent face;
      px, py: float [...] the points.
    Returns:
      bary float [..., 3] w.r.t. the parent face; depth float [...].
    """
    lam, depth = _bary_columns([xy[..., i, 0] for i in range(3)], [xy[..., i, 1] for i in range(3)],
                               [invz[..., i] for i in range(3)], px, py)
    bary = sum(lam[j][..., None] * basis[..., j, :] for j in range(3))
    return bary, depth


def resolve(tris: RasterTriangles, st: ScreenTriangles, rid, resolution, clipped: bool = True) -> Fragments:
    """Per-pixel barycentrics and depth of the visible raster triangle (differentiable in ``st``).

    Args:
      rid: int32 [M*N] visible raster triangle, T where none.
      clipped: the raster triangles came from near clipping (else they are the faces).
    """
    M, N = resolution
    T = st.valid.shape[0]
    covered = rid < T
    r = jnp.where(covered, rid, 0)

    def columns(xy, invz, basis, r):
        px, py = pixel_centers(resolution, xy.dtype)
        xy = gather_columns(xy, r)
        lam, depth = _bary_columns([c[0] for c in xy], [c[1] for c in xy], gather_columns(invz, r),
                                   px.reshape(-1), py.reshape(-1))
        if clipped:
            B = gather_columns(basis, r)  # [3][3] of [P]
            lam = [lam[0] * B[0][i] + lam[1] * B[1][i] + lam[2] * B[2][i] for i in range(3)]
        return lam, depth

    # materialized before the stack: fused into it, XLA:CPU evaluates the whole barycentric
    # expression (gathers included) once per component (measured 5 ms for 80k triangles at 512^2)
    lam, depth = fenced(columns)(st.xy, st.invz, tris.basis, r)
    bary = jnp.stack(lam, axis=-1)
    bary = jnp.where(covered[:, None], bary, jnp.asarray(1.0 / 3.0, bary.dtype))
    depth = jnp.where(covered, depth, 0.0)
    face = jnp.where(covered, tris.parent[r], -1)
    return Fragments(face_id=face.reshape(M, N), bary=bary.reshape(M, N, 3), depth=depth.reshape(M, N),
                     dropped=jnp.zeros((), jnp.int32))


def rasterize(mesh: Mesh, camera: Camera, *, plan: RasterPlan | None = None, cull_backfaces="auto",
              check_capacity: bool = True) -> Fragments:
    """Exact hard rasterization of a mesh seen by a camera.

    Args:
      mesh: :class:`Mesh` (its verts may be traced; coverage itself carries no gradient).
      camera: :class:`Camera`.
      plan: static capacities from :func:`plan_raster`. If omitted, one is
        computed from the concrete geometry (also under ``jax.grad``); when the
        geometry is traced by ``jit``/``vmap`` and no plan is given, the dense
        fallback is used (correct, slower: pixels x triangles).
      cull_backfaces: skip faces whose normal (right-hand rule) points away
        from the eye. Exact for closed, consistently outward-oriented meshes
        seen from outside (their back faces are always hidden), about half the
        rasterization work; wrong for open or inconsistently wound meshes.
        True or False: a given plan must have been made with the same setting.
        "auto" (default): cull when it is exact (see :mod:`jaxshade.raster.cull`):
        the plan's recorded decision, or the decision for this concrete view;
        no culling for traced geometry without a plan.
      check_capacity: warn from inside a compiled program (see :func:`jaxshade.render`).
    Returns:
      :class:`Fragments` [M, N].
    """
    cull = check_cull(plan, cull_backfaces)
    check_capacity = parse_check_capacity(check_capacity)
    M, N = camera.resolution
    if mesh.num_faces == 0:
        return Fragments(face_id=jnp.full((M, N), -1, jnp.int32), bary=jnp.full((M, N, 3), 1 / 3, mesh.verts.dtype),
                         depth=jnp.zeros((M, N), mesh.verts.dtype), dropped=jnp.zeros((), jnp.int32))
    known = is_concrete((mesh.verts, camera))
    if known:
        validate_geometry(mesh, camera)
    if plan is None and known:
        plan = plan_raster(mesh, camera, cull_backfaces=cull, window_sizes="fewest")
    frags = _rasterize_jit(mesh.verts, mesh.faces, camera, plan, cull is True)
    if plan is not None:
        report_dropped(frags.dropped, check_capacity)
    return frags


def check_cull(plan, cull_backfaces):
    """The validated option (True, False or "auto"); a plan counted with one explicit culling
    setting cannot serve the other."""
    cull_backfaces = parse_cull(cull_backfaces)
    if plan is not None and cull_backfaces != "auto" and plan.cull != cull_backfaces:
        raise OptionError(f"the plan was made with cull_backfaces={plan.cull}, the call asks for "
                          f"cull_backfaces={cull_backfaces}: pass the same value to plan_raster, or 'auto'")
    return cull_backfaces


def resolve_cull(cull_backfaces, mesh: Mesh, camera: Camera, *, soft: bool = False) -> bool:
    """The culling decision for a concrete view: the given bool, or for "auto" whether it is exact."""
    cull_backfaces = parse_cull(cull_backfaces)
    if cull_backfaces != "auto":
        return cull_backfaces
    if soft:
        return False
    vals = concrete((mesh.verts, camera))
    return vals is not None and culling_is_exact(vals[0], mesh.faces, vals[1])


def compact_triangles(tris: RasterTriangles, capacity: int) -> tuple[RasterTriangles, jnp.ndarray]:
    """The valid raster triangles, in their order, padded (invalid) to ``capacity``.

    Order is kept, so the depth tie-break by raster id is unchanged.
    Returns: (:class:`RasterTriangles` [capacity], int32 [] valid triangles beyond the capacity).
    """
    idx, n = compact(tris.valid, capacity)
    ok = jnp.arange(capacity, dtype=jnp.int32) < n
    return (RasterTriangles(cam=tris.cam[idx], basis=tris.basis[idx], valid=ok, parent=tris.parent[idx]),
            jnp.maximum(n - capacity, 0).astype(jnp.int32))


def _rasterize(verts, faces, camera, plan, cull=False):
    """Fragments of a view; ``cull`` is used by the plan-free path (a plan carries its own)."""
    cull = plan.cull if plan is not None else cull
    # lost: faces crossing the near plane without clipping, plus drawn triangles beyond the plan's capacity
    tris, lost = raster_triangles(verts, faces, camera, clip=True if plan is None else plan.clip, cull=cull)
    if plan is not None and plan.triangles:
        tris, over = compact_triangles(tris, plan.triangles)
        lost = lost + over
    st = fenced(screen_setup)(tris, camera)  # materialized before the gathers (jaxshade._fence)
    st_ng = jax.lax.stop_gradient(st)
    if plan is None:
        rid, dropped = _zbuffer_dense(st_ng, camera.resolution), jnp.zeros((), jnp.int32)
    else:
        rid, dropped = _zbuffer_windows(st_ng, camera.resolution, plan)
    frags = resolve(tris, st, jax.lax.stop_gradient(rid), camera.resolution, clipped=plan is None or plan.clip)
    dropped = dropped + lost
    return Fragments(face_id=frags.face_id, bary=frags.bary, depth=frags.depth, dropped=dropped)


_rasterize_jit = program_jit(_rasterize, static_argnames=("plan", "cull"))

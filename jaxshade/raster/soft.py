"""Soft coverage settings (:class:`Soft`) and the blur mode: masks from signed distances, depth-aware blending.

The default soft coverage (``Soft(mode="edge")``) is in :mod:`jaxshade.raster.edges`; this module holds
the settings class and the ``mode="blur"`` algorithm described below.

For a pixel center p and a raster triangle t (pixel-space vertices), let
``d_t(p)`` be the signed Euclidean distance from p to the triangle's boundary
(positive inside). Its *mask* is

    m_t(p) = clip((sigmoid(d_t(p) / sigma) - eps) / (1 - 2 eps), 0, 1),

with ``sigma`` in pixels, so the same setting means the same blur at any
resolution. The mask is exactly 0 beyond the support radius
``r = sigma * log((1 - eps) / eps)`` outside the triangle and exactly 1 deeper
than r inside it (``eps = 1e-3``: r = 6.9 sigma), so a triangle contributes
only to the pixels within r of it: candidates come from the same fixed-size
windows as the hard path, with each triangle's box grown by r, and cost grows
with the fragments inside the support. Because ``sigmoid(x) + sigmoid(-x) = 1``
and the rescaling is symmetric, ``m(d) + m(-d) = 1`` exactly (up to rounding).

The signed distance is computed so that its gradient is the edge normal also
for pixel centers exactly on an edge: inside, ``d = min_i e_i / |edge_i|``
(the distance to the nearest edge line, exact for a convex polygon); outside,
``d = -min_i dist(p, edge_i)``, with the perpendicular ``|e_i| / |edge_i|``
where p projects onto the segment and the distance to the nearer endpoint
elsewhere. (A square root of the squared distance would have gradient 0, not
the normal, on the boundary.)

Blending (per pixel, over *all* triangles in the support -- no top-K):

    zeta_t = (z_far - z_t) / (z_far - z_near)          normalized closeness, ~[0, 1]
    w_t    = m_t exp((zeta_t - max_k zeta_k) / gamma)   depth-aware weights
    C      = sum_t w_t c_t / sum_t w_t                 surface color (c_t clipped)
    A      = min(1, sum_t m_t)                         coverage
    image  = A C + (1 - A) background

``z_near``/``z_far`` bracket the mesh's bounding sphere along the optical axis;
they are functions of the vertices and the camera like everything else, and
gradients flow through them (so the gradient is the derivative of the image
that is rendered; the shift ``max_k zeta_k`` cancels in the ratio and carries
no gradient). ``A`` uses the *sum* of masks: across an edge shared by two
triangles the two masks add up to exactly 1, and around an interior vertex of
a watertight mesh to at least 1, so interior edges stay opaque (a
probabilistic union ``1 - prod(1 - m)`` would leave a 0.75-alpha seam on every
interior edge). As sigma and gamma go to 0 the masks become the coverage
indicator and the weights select the closest triangle: the image converges to
the hard one (pixels farther than r from every edge exactly).

A property of the depth softmax worth knowing: the weights compare closeness
before coverage, so at small gamma a closer triangle takes over the *color*
wherever its mask is nonzero, however small -- its silhouette bleeds over the
surfaces behind it by up to the support radius r (its mask still scales the
coverage ``A``, not its share of ``C``). The effect shrinks with sigma; keep
gamma well above the closeness gaps across silhouettes if that matters.

Fragments outside their triangle (within the support) are shaded at the
triangle point given by their clamped screen barycentrics (negative ones set
to 0, renormalized): a point on the boundary, continuous in p. One limit:
when a triangle turns edge-on on screen (its projected area changes sign), the
map from screen to surface is singular and that shading point jumps between
the apex and the opposite edge (different 3D points, colors and depths); the
masks, hence coverage, stay continuous. Finite differences taken across such
an event disagree with the gradient; shading at the closest screen point has
the same jump (both points coincide on screen, not on the surface).

The per-pixel maximum and sums are scatter reductions, so the blend needs no
sorting and no K nearest candidates.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._fence import fenced
from .._jit import program_jit
from .._pytree import pytree_dataclass
from ..camera import world_to_camera
from ..errors import OptionError
from ..numerics import safe_div, safe_norm, safe_reciprocal, safe_rsqrt
from ..types import Camera
from .binning import RasterPlan, window_pixels
from .clip import RasterTriangles
from .common import DENSE_CHUNK, compact, gather_columns, raster_triangles
from .setup import ScreenTriangles, pixel_centers, screen_setup

__all__ = ["Soft", "SOFT_MODES", "SoftFragments", "soft_fragments", "composite_soft", "DEFAULT_SOFT"]


SOFT_MODES = ("edge", "blur")

#: per-mode defaults of the settings (a setting of the other mode may not be given)
_MODE_SETTINGS = {"edge": {"width": 1.0}, "blur": {"sigma": 0.3, "gamma": 1e-2}}


@pytree_dataclass(static=("mode", "eps"))
class Soft:
    """Soft (differentiable) coverage settings (``render(..., coverage=Soft(...))``).

    Two algorithms (``mode``, static):

    * ``"edge"`` (default; :mod:`jaxshade.raster.edges`): the exact hard image,
      with analytic antialiasing of silhouette and occlusion edges between
      neighboring pixel centers (nvdiffrast's ``antialias``). Pixels next to no
      silhouette edge are bit-identical to hard coverage; gradients reach the
      vertices and the camera through the edges' positions. Cost: the hard path
      plus one pass over the pixel pairs that straddle a silhouette.
    * ``"blur"`` (this module): a SoftRas-style blend of every triangle within
      the support radius of each pixel, with depth-aware weights: wide basins
      for coarse alignment, biased against hard targets, costly.

    Attributes:
      mode: static, "edge" or "blur".
      width: edge mode: width in pixels of the box filter across an edge, in
        [0, 1]. 1 (default) is nvdiffrast's antialiasing; as it goes to 0 the
        image converges to the hard one (and fewer pixels carry a gradient);
        0 is hard coverage, image and derivative: no pixel is blended. Data,
        not static: a fit whose stages switch between antialiased and hard
        coverage (:mod:`fitting.geometry`'s hard stage) runs one compiled program.
      sigma: blur mode: edge softness in pixels (sigmoid scale of the signed distance). Default 0.3.
      gamma: blur mode: depth softness (fraction of the scene's depth range). Default 0.01.
      eps: static float, blur mode: mask threshold defining the support radius. Default 1e-3.
      straight_through: bool, edge mode: the image's *value* is the exact hard image and only its
        derivative is the antialiased one's (a straight-through estimator). Data, not static (one
        select on the image): a fit that switches it between stages reuses one compiled program. Against a
        hard target the loss is then exactly 0 at the true parameters, so its minimum is there however
        coarse the image, while the antialiased model's minimum lies a fraction of a pixel away (the
        target's point sampling is not a box filter); the loss is piecewise constant between pixel flips.
        Default False.
    Settings of the other mode may not be given (an OptionError names them).
    """

    mode: str = "edge"
    width: float = None
    sigma: float = None
    gamma: float = None
    eps: float = 1e-3
    straight_through: bool = False

    def __post_init__(self):
        if self.mode not in SOFT_MODES:
            raise OptionError(f"unknown Soft mode {self.mode!r}: choose one of {SOFT_MODES}")
        if not isinstance(self.straight_through, (bool, np.bool_, jax.core.Tracer)):
            raise OptionError(f"Soft.straight_through must be True or False, got {self.straight_through!r}")
        if (self.mode != "edge" and not isinstance(self.straight_through, jax.core.Tracer)
                and bool(self.straight_through)):
            raise OptionError("Soft.straight_through is a setting of mode='edge', not of mode='blur'")
        for mode, settings in _MODE_SETTINGS.items():
            for name, default in settings.items():
                value = getattr(self, name)
                if value is None:
                    object.__setattr__(self, name, default)
                elif mode != self.mode and not (isinstance(value, (int, float)) and value == default):
                    # (the filled-in default of the other mode is accepted, so that .replace works)
                    raise OptionError(f"Soft.{name} is a setting of mode={mode!r}, not of mode={self.mode!r}: "
                                      f"pass Soft(mode={mode!r}, {name}=...)")
        if not (0 < float(self.eps) < 0.5):
            raise OptionError(f"Soft.eps must be in (0, 0.5), got {self.eps!r}")
        for name in ("sigma", "gamma", "width"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer):
                try:
                    fv = float(v)
                except (TypeError, ValueError):
                    raise OptionError(f"Soft.{name} must be a positive number, got {v!r}") from None
                if name == "width":
                    if not 0 <= fv <= 1:
                        raise OptionError(f"Soft.width must be in [0, 1] pixels (0: hard coverage), got {v!r}")
                elif not (fv > 0 and math.isfinite(fv)):
                    raise OptionError(f"Soft.{name} must be positive and finite, got {v!r}")

    def support(self, sigma=None) -> float:
        """Pixels beyond this distance (in pixels) from every edge are exactly the hard ones.

        Blur mode: the support radius ``sigma log((1-eps)/eps)`` for a concrete
        sigma. ``sigma`` may be differentiated (``jax.grad``): its value is read
        through ``stop_gradient`` (regression: ``test_soft_gradient_in_sigma_eager``;
        ``float`` of a JVP tracer raised). Under ``jit`` it is unknown: plan
        with a concrete value instead. Edge mode: 1 (only the two pixels whose
        centers straddle an edge change).
        """
        if self.mode == "edge":
            return 1.0
        sigma = self.sigma if sigma is None else sigma
        try:
            sigma = float(np.asarray(jax.lax.stop_gradient(sigma)))
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            raise OptionError("Soft.support needs a concrete sigma (it is traced by jit/vmap here): plan with a "
                              "concrete Soft, e.g. plan_raster(mesh, camera, soft=Soft(mode='blur', "
                              "sigma=max_sigma))") from None
        return sigma * math.log((1 - self.eps) / self.eps)


DEFAULT_SOFT = Soft()


@pytree_dataclass
class SoftFragments:
    """Candidate fragments of the soft path (a flat list).

    Attributes:
      pixel: int32 [Q] linear pixel index i * N + j (M * N for padding).
      face_id: int32 [Q] parent face (-1 for padding).
      bary: float [Q, 3] perspective-correct barycentrics, w.r.t. the parent face,
        of the triangle point that shades the fragment (the center itself when
        inside, its clamped-barycentric point on the boundary when outside).
      mask: float [Q] soft coverage in [0, 1] (0 for padding).
      zeta: float [Q] normalized closeness (1 near, 0 far).
      dropped: int32 [] windows dropped for lack of capacity, or 1 if the
        support radius exceeded the plan's margin.
    """

    pixel: jnp.ndarray
    face_id: jnp.ndarray
    bary: jnp.ndarray
    mask: jnp.ndarray
    zeta: jnp.ndarray
    dropped: jnp.ndarray


def _depth_range(verts, camera: Camera):
    """(z_near, z_far) bracketing the mesh's bounding sphere along the optical axis.

    Differentiable in ``verts`` and the camera (the blend weights depend on the
    range, so treating it as a constant would make the vertex gradient differ
    from the derivative of the rendered image; see the regression test
    ``test_soft_vertex_gradient_includes_depth_range``).
    """
    lo, hi = jnp.min(verts, axis=0), jnp.max(verts, axis=0)
    center = 0.5 * (lo + hi)
    radius = 0.5 * safe_norm(hi - lo)  # NaN shim: a single-point mesh has radius 0 (sqrt'(0) = inf)
    zc = world_to_camera(center, camera)[2]
    far = zc + radius
    near = jnp.maximum(zc - radius, camera.near)
    far = jnp.maximum(far, near * (1 + 1e-3) + 1e-6)
    return near, far


def _soft_terms(st: ScreenTriangles, tris: RasterTriangles, t, px, py, soft: Soft, zrange, clipped=True):
    """Mask, closeness and face barycentrics of candidate (triangle t, pixel center (px, py)).

    All inputs flat [Q]; differentiable in ``st`` (vertex positions, camera) and ``soft``.
    """
    dt = st.xy.dtype
    xy = gather_columns(st.xy, t)  # per-column gathers: a fast backward on CPU (see gather_columns)
    x = [xy[i][0] for i in range(3)]
    y = [xy[i][1] for i in range(3)]
    iz = gather_columns(st.invz, t)
    area2 = (x[1] - x[0]) * (y[2] - y[0]) - (y[1] - y[0]) * (x[2] - x[0])
    orient = jnp.where(area2 >= 0, 1.0, -1.0).astype(dt)
    e, d_in, d_out = [], [], []
    for i in range(3):
        j = (i + 1) % 3
        ex, ey = x[j] - x[i], y[j] - y[i]
        rx, ry = px - x[i], py - y[i]
        len2 = ex * ex + ey * ey
        inv_len = safe_rsqrt(len2)  # NaN shim: zero-length edges (their triangle is invalid, masked below)
        ei = orient * (ex * ry - ey * rx)  # twice the signed area of (edge, p): > 0 inside
        e.append(ei)
        d_in.append(ei * inv_len)  # signed distance to the edge's line
        tau = safe_div(rx * ex + ry * ey, len2)
        on_segment = (tau >= 0) & (tau <= 1)
        tc = jnp.clip(tau, 0.0, 1.0)
        qx, qy = rx - tc * ex, ry - tc * ey
        q2 = qx * qx + qy * qy
        # NaN shim: the endpoint distance is used only off the segment, where q2 > 0; sqrt'(0) = inf elsewhere
        d_out.append(jnp.where(on_segment, jnp.abs(ei) * inv_len, q2 * safe_rsqrt(q2)))
    inside = (e[0] >= 0) & (e[1] >= 0) & (e[2] >= 0)
    # Inside, the distance to the boundary of a convex polygon is the distance to the nearest edge line; its
    # gradient is the edge normal also exactly on the edge (regression: test_soft_gradient_pixel_center_on_edge).
    sd_in = jnp.minimum(jnp.minimum(d_in[0], d_in[1]), d_in[2])
    sd_out = -jnp.minimum(jnp.minimum(d_out[0], d_out[1]), d_out[2])
    sd = jnp.where(inside, sd_in, sd_out)
    sigma = jnp.asarray(soft.sigma, dt)
    m = jax.nn.sigmoid(sd / sigma)
    # symmetric rescaling: m(d) + m(-d) = 1, so shared edges stay opaque (regression: test_soft_shared_edge_opaque)
    m = jnp.clip((m - soft.eps) / (1.0 - 2.0 * soft.eps), 0.0, 1.0)
    # shading point: the screen barycentrics clamped to the triangle (the center itself when inside)
    b = [jnp.maximum(e[1], 0.0), jnp.maximum(e[2], 0.0), jnp.maximum(e[0], 0.0)]
    bsum = b[0] + b[1] + b[2]
    b = [safe_div(bi, bsum, 1.0 / 3.0) for bi in b]
    w = [b[i] * iz[i] for i in range(3)]
    wsum = w[0] + w[1] + w[2]
    lam = [safe_div(wi, wsum, 1.0 / 3.0) for wi in w]
    if clipped:  # map to the parent face's barycentrics
        basis = tris.basis[t]  # [Q, 3, 3]
        bary = lam[0][:, None] * basis[:, 0] + lam[1][:, None] * basis[:, 1] + lam[2][:, None] * basis[:, 2]
    else:  # no clipping: raster triangle == face
        bary = jnp.stack(lam, axis=-1)
    z = safe_reciprocal(wsum)
    near, far = zrange
    zeta = (far - z) / (far - near)
    valid = st.valid[t] & (area2 != 0)
    return jnp.where(valid, m, 0.0), zeta, bary, valid


def _candidates(verts, faces, camera: Camera, soft: Soft, plan: RasterPlan):
    """Window candidates and, per candidate, its live-ness (mask > 0), without gradients."""
    M, N = camera.resolution
    P = M * N
    tris, crossing = raster_triangles(verts, faces, camera, clip=plan.clip, cull=plan.cull)
    st = fenced(screen_setup)(tris, camera)  # materialized before the gathers (jaxshade._fence)
    st_ng = jax.lax.stop_gradient(st)
    ts, pix, pxs, pys = [], [], [], []
    dropped = crossing
    for t, jx, iy, inb, over in window_pixels(st_ng.xy, st_ng.valid, camera.resolution, plan):
        shape = inb.shape
        ts.append(jnp.broadcast_to(t[:, None, None], shape).reshape(-1))
        pix.append(jnp.where(inb, iy * N + jx, P).reshape(-1))
        pxs.append(jnp.broadcast_to(jx, shape).reshape(-1))
        pys.append(jnp.broadcast_to(iy, shape).reshape(-1))
        dropped = dropped + over
    if not ts:  # a plan with no windows (nothing in view): one padding candidate keeps every shape non-empty
        # (regression: test_soft_mesh_entirely_behind -- plan_raster(soft=) raised on an empty concatenate)
        zero = [jnp.zeros((1,), jnp.int32)]
        ts, pix, pxs, pys = zero, [jnp.full((1,), P, jnp.int32)], zero, zero
    t = jnp.concatenate(ts)
    pixel = jnp.concatenate(pix)
    px = jnp.concatenate(pxs).astype(st.xy.dtype) + 0.5
    py = jnp.concatenate(pys).astype(st.xy.dtype) + 0.5
    # the support must fit in the plan's margin (sigma may be traced)
    radius = jnp.asarray(jax.lax.stop_gradient(soft.sigma), st.xy.dtype) * math.log((1 - soft.eps) / soft.eps)
    dropped = dropped + (radius > plan.margin + 1e-6).astype(jnp.int32)
    zrange = _depth_range(verts, camera)
    m, _, _, valid = _soft_terms(st_ng, jax.lax.stop_gradient(tris), t, px, py,
                                 jax.lax.stop_gradient(soft), zrange, plan.clip)
    live = valid & (pixel < P) & (m > 0)
    return tris, st, t, pixel, px, py, live, zrange, dropped


def _count_live(verts, faces, camera, soft, plan):
    """int32 []: candidates with a nonzero mask (the ``fragments`` capacity a plan needs)."""
    return jnp.sum(_candidates(verts, faces, camera, soft, plan)[6])


count_live = program_jit(_count_live, static_argnames="plan")


def soft_fragments(verts, faces, camera: Camera, soft: Soft, plan: RasterPlan) -> SoftFragments:
    """All fragments within the soft support (windowed; needs a plan with margin >= support).

    With ``plan.fragments > 0`` the candidates with a nonzero mask are first
    found without gradients and compacted to that capacity; masks,
    barycentrics and closeness are then recomputed (differentiably) on the
    compacted list only.

    Args:
      verts: float [V, 3]; faces: int32 [F, 3]; camera; soft: :class:`Soft`;
      plan: from ``plan_raster(..., soft=soft)``.
    Returns:
      :class:`SoftFragments` with Q = ``plan.fragments`` (or all window candidates).
    """
    M, N = camera.resolution
    P = M * N
    tris, st, t, pixel, px, py, live, zrange, dropped = _candidates(verts, faces, camera, soft, plan)
    if plan.fragments > 0:
        Q = t.shape[0]
        idx, n = compact(live, plan.fragments, fill=Q)
        dropped = dropped + jnp.maximum(n - plan.fragments, 0)
        keep = idx < Q
        idx = jnp.minimum(idx, Q - 1)
        t, px, py = t[idx], px[idx], py[idx]
        pixel = jnp.where(keep, pixel[idx], P)
        live = keep
    m, zeta, bary, valid = _soft_terms(st, tris, t, px, py, soft, zrange, plan.clip)
    live = live & valid
    return SoftFragments(pixel=jnp.where(live, pixel, P), face_id=jnp.where(live, tris.parent[t], -1),
                         bary=bary, mask=jnp.where(live, m, 0.0), zeta=zeta, dropped=dropped)


def composite_soft(colors, frags: SoftFragments, background, soft: Soft, resolution):
    """Blend soft fragments into an image (see the module docstring).

    Args:
      colors: float [Q, 3] shaded fragment colors (clipped here).
      frags: :class:`SoftFragments`; background: float [3]; resolution: (M, N).
    Returns:
      float [M, N, 3] in [0, 1].
    """
    M, N = resolution
    P = M * N
    dt = colors.dtype
    gamma = jnp.asarray(soft.gamma, dt)
    live = frags.mask > 0
    zeta = jnp.where(live, frags.zeta, -jnp.inf)
    zmax = jnp.full((P + 1,), -jnp.inf, dt).at[frags.pixel].max(jax.lax.stop_gradient(zeta))
    zref = jnp.where(live, zmax[frags.pixel], 0.0)
    # NaN shim: exp of (-inf) - (-inf) for dead fragments; they use 0 instead.
    w = frags.mask * jnp.exp(jnp.where(live, (frags.zeta - zref) / gamma, -jnp.inf))
    c = jnp.clip(colors, 0.0, 1.0)
    acc = jnp.zeros((P + 1, 5), dt).at[frags.pixel].add(
        jnp.concatenate([w[:, None] * c, w[:, None], frags.mask[:, None]], axis=1))[:P]
    den = acc[:, 3:4]
    surf = safe_div(acc[:, :3], den)
    alpha = jnp.minimum(acc[:, 4:5], 1.0)
    img = alpha * surf + (1.0 - alpha) * background.astype(dt)
    return img.reshape(M, N, 3)


def soft_fragments_dense(verts, faces, camera: Camera, soft: Soft, shade_fn, background, cull: bool = False):
    """Plan-free soft render for traced geometry: every pixel against every triangle, in chunks.

    ``shade_fn(face_id [Q], bary [Q, 3]) -> colors [Q, 3]``. Blends with an
    online (running-maximum) depth softmax under ``lax.scan``, so memory is
    bounded by pixels x chunk; cost grows with pixels x triangles. ``cull``
    skips back faces (see :func:`jaxshade.raster.hard.front_facing`).
    Returns the image float [M, N, 3].
    """
    M, N = camera.resolution
    P = M * N
    tris, _ = raster_triangles(verts, faces, camera, clip=True, cull=cull)
    st = screen_setup(tris, camera)
    T = st.valid.shape[0]
    dt = st.xy.dtype
    gamma = jnp.asarray(soft.gamma, dt)
    zrange = _depth_range(verts, camera)
    pxg, pyg = pixel_centers(camera.resolution, dt)
    pad = (-T) % DENSE_CHUNK
    ids = jnp.concatenate([jnp.arange(T, dtype=jnp.int32), jnp.zeros((pad,), jnp.int32)]).reshape(-1, DENSE_CHUNK)
    real = (jnp.arange(T + pad) < T).reshape(-1, DENSE_CHUNK)
    px = jnp.broadcast_to(pxg.reshape(-1, 1), (P, DENSE_CHUNK)).reshape(-1)
    py = jnp.broadcast_to(pyg.reshape(-1, 1), (P, DENSE_CHUNK)).reshape(-1)

    def step(carry, chunk):
        zmax, num, den, msum = carry
        t, r = chunk
        tq = jnp.broadcast_to(t[None], (P, DENSE_CHUNK)).reshape(-1)
        m, zeta, bary, valid = _soft_terms(st, tris, tq, px, py, soft, zrange)
        m = jnp.where(valid & jnp.broadcast_to(r[None], (P, DENSE_CHUNK)).reshape(-1), m, 0.0)
        c = jnp.clip(shade_fn(jnp.where(m > 0, tris.parent[tq], 0), bary), 0.0, 1.0)
        m = m.reshape(P, DENSE_CHUNK)
        zeta = jnp.where(m > 0, zeta.reshape(P, DENSE_CHUNK), -jnp.inf)
        znew = jnp.maximum(zmax, jax.lax.stop_gradient(jnp.max(zeta, axis=1)))
        had = jnp.isfinite(zmax)  # then znew is finite too; NaN shim for (-inf) - (-inf)
        scale = jnp.where(had, jnp.exp((jnp.where(had, zmax, 0.0) - jnp.where(had, znew, 0.0)) / gamma), 0.0)
        zref = jnp.where(jnp.isfinite(znew), znew, 0.0)
        w = m * jnp.exp(jnp.where(m > 0, (zeta - zref[:, None]) / gamma, -jnp.inf))
        c = c.reshape(P, DENSE_CHUNK, 3)
        num = num * scale[:, None] + jnp.sum(w[..., None] * c, axis=1)
        den = den * scale + jnp.sum(w, axis=1)
        return (znew, num, den, msum + jnp.sum(m, axis=1)), None

    init = (jnp.full((P,), -jnp.inf, dt), jnp.zeros((P, 3), dt), jnp.zeros((P,), dt), jnp.zeros((P,), dt))
    (_, num, den, msum), _ = jax.lax.scan(step, init, (ids, real))
    surf = safe_div(num, den[:, None])
    alpha = jnp.minimum(msum, 1.0)[:, None]
    return (alpha * surf + (1 - alpha) * background.astype(dt)).reshape(M, N, 3)

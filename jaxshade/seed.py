"""The classic assignment's function names and argument orders, on the vectorized core.

People who know the "Viewing and Lighting" assignment (triangle filling, then
camera and projection, then Phong lighting) can call its functions by their
usual names and arguments::

    from jaxshade import seed
    d = seed.load_scene("cat_h3.npy")
    img = seed.render_object("phong", d["focal"], d["cam_eye"], d["cam_lookat"], d["cam_up"],
                             d["bg_color"], d["M"], d["N"], d["H"], d["W"], d["verts"],
                             d["vertex_colors"], d["face_indices"], d["ka"], d["kd"], d["ks"], d["n"],
                             d["light_positions"], d["light_intensities"], d["Ia"], "Combined")

Nothing here is a second renderer: :func:`render_object` runs the core stages
(:func:`jaxshade.rasterize`, :func:`jaxshade.shade`, :func:`jaxshade.composite`),
:func:`light` is :func:`jaxshade.light_factors`, and :func:`shade_gouraud` /
:func:`shade_phong` fill their triangle with the core's fill rule and
barycentrics. The functions return JAX arrays (``np.asarray`` them if needed),
:func:`load_scene` a dict of NumPy arrays.

Color model (this module only). The classic one, as in the public solutions:
``I = clip(c * (ka I_a + sum_j I_j (kd max(N.L_j, 0) + ks max(R_j.V, 0)^n)), 0, 1)``
-- the vertex color ``c`` also tints the highlight, and a light behind the
surface (``N.L_j <= 0``) still gives a highlight when ``R_j.V > 0`` (no gate).
Core: ``shade(..., tint_specular=True, gate_specular=False)``. The main API
(:func:`jaxshade.render`) leaves the highlight the light's color and gates it.

``lightOption``: ``'Combined'`` (all terms), ``'Ambient'``, ``'Diffusion'``
(diffuse only) or ``'Specular'``; any other value raises
:class:`jaxshade.OptionError`.

Layouts. The assignment stores one item per *column* (``verts`` 3 x Nv,
``faces`` 3 x Nt, ``vert_colors`` 3 x Nv, ``uvs`` 2 x T, pixel coordinates
2 x 3); one item per row (Nv x 3 ...) is accepted too.

* Mesh and triangle arrays (``verts``, ``vert_colors``, ``faces``, ``uvs``,
  ``face_uv_indices``; ``vertsp``, ``vertsn``, ``vertsc``, ``bcoords`` of the
  shaders): read as columns when the first axis is 3 (2 for uvs and pixel
  coordinates), so a square 3 x 3 array is read as columns, as in the
  assignment; an N x 3 array (N != 3) is read as rows.
* Points and lights (``light``'s point/normal/color, ``lpos``, ``lint``,
  ``bilerp``'s uv, ...): one item per row; an array is transposed only when its
  first axis is 3 (2 for uv) and its second is not, so a square array is read
  as rows -- as ``np.array(d["light_positions"])`` of the cat scene is.
  Light lists (a list of L arrays of shape (3,) or (3, 1)) are accepted.

Pixel coordinates are jaxshade's (:func:`jaxshade.to_pixels`): x is the
column, y the row, pixel (row i, column j) covers ``[j, j+1] x [i, i+1]`` with
its center at ``(j + 0.5, i + 0.5)``, ``image[i, j]``, row 0 at the top.

What differs from the original (deliberately):

* A depth buffer instead of the painter's algorithm: intersecting or
  cyclically overlapping triangles come out right; exact depth ties go to the
  lowest face index.
* Perspective-correct barycentric interpolation instead of screen-space
  linear interpolation along scanlines (:func:`shade_gouraud` and
  :func:`shade_phong`, which work on 2D pixel coordinates, interpolate
  linearly in screen space, as the original; Phong normals are renormalized
  once per pixel, not after each scanline stage).
* :func:`render_object` lights every pixel (Phong) or vertex (Gouraud) at its
  own 3D point, not at the triangle's centroid; ``lighting_point="centroid"``
  reproduces the original's rule (and its faceted highlights).
* Colors are clipped to [0, 1] after interpolation (the core's rule) in
  :func:`render_object`; the original clipped each vertex's color in
  ``light`` before Gouraud interpolation. :func:`shade_gouraud` and
  ``lighting_point="centroid"`` keep the original's per-vertex clipping.
* Pixel centers and a strict fill rule (shared edges covered exactly once),
  near-plane clipping of triangles that cross the camera plane.
* Errors (:class:`jaxshade.OptionError`, :class:`jaxshade.SceneError`) instead
  of returning None or drawing garbage; zero normals give no diffuse or
  specular light instead of NaN; NaN uv sample the texel at (0, 0).
* :func:`shade_gouraud` / :func:`shade_phong` return the new image (and also
  update ``X`` in place when it is a writeable NumPy array, as the original
  did); their cost is one pass over the image per call, so rendering a whole
  mesh triangle by triangle is slow -- use :func:`render_object`.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from ._jit import program_jit
from .errors import OptionError, SceneError
from .interpolate import interpolate, interpolate_corners
from .lighting import light_factors
from .mesh import vertex_normals
from .raster import rasterize
from .raster.clip import no_clip
from .raster.hard import perspective_barycentrics
from .raster.setup import coverage, gather_edges, pixel_centers, screen_setup
from .render import composite
from .scenes import load_classic_npy
from .shading import face_corner_uvs, shade
from .texture import sample_bilinear
from .types import Camera, Material, Mesh, PointLights, Scene
from .validate import validate_scene

__all__ = ["LIGHT_OPTIONS", "SHADERS", "light", "calculate_normals", "render_object", "shade_gouraud",
           "shade_phong", "bilerp", "barycentric_coordinates", "interpolate_uv", "render_object_texture",
           "load_scene", "scene_from_npy", "light_option_terms"]

LIGHT_OPTIONS = {"Combined": ("ambient", "diffuse", "specular"), "Ambient": ("ambient",),
                 "Diffusion": ("diffuse",), "Specular": ("specular",)}
SHADERS = ("gouraud", "phong", "flat")
LIGHTING_POINTS = ("pixel", "centroid")

scene_from_npy = load_classic_npy  # the classic .npy dict as a jaxshade.Scene


def light_option_terms(lightOption: str) -> tuple:
    """The core ``terms`` tuple of a classic ``lightOption`` (raises :class:`OptionError`)."""
    if isinstance(lightOption, str) and lightOption in LIGHT_OPTIONS:
        return LIGHT_OPTIONS[lightOption]
    raise OptionError(f"unknown lightOption {lightOption!r}: choose one of {tuple(LIGHT_OPTIONS)}")


# ----------------------------------------------------------------------------- layouts

def _float_dtype(*xs):
    """float64 only when x64 is enabled and an input is float64; else float32."""
    dts = []
    for x in xs:
        d = getattr(x, "dtype", None)
        if d is None:
            d = np.asarray(x).dtype
        if jnp.issubdtype(d, jnp.floating):
            dts.append(d)
    return jax.dtypes.canonicalize_dtype(np.result_type(*dts) if dts else float)


def _array(x, name, dtype=None):
    try:
        a = jnp.asarray(x) if dtype is None else jnp.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise SceneError(f"{name} could not be converted to an array: {e}") from None
    return a


def _items(x, k, name, *, square: str, dtype=None):
    """Classic arrays to one item per row.

    Returns (rows [..., k], layout) with layout "single" (one item: (k,), (k, 1)
    or (1, k)), "columns" (a k x N input) or "rows".
    ``square`` ("columns" or "rows") decides how a k x k array is read.
    """
    a = _array(x, name, dtype)
    if a.ndim == 1 and a.shape[0] == k:
        return a, "single"
    if a.ndim == 2 and a.shape in ((k, 1), (1, k)):
        return a.reshape(k), "single"
    if a.ndim == 2 and a.shape[0] == k and (a.shape[1] != k or square == "columns"):
        return a.T, "columns"
    if a.ndim >= 2 and a.shape[-1] == k:
        return a, "rows"
    raise SceneError(f"{name} must hold {k}-vectors as {k} x N columns or N x {k} rows, got shape {tuple(a.shape)}")


def _out(rows, layout):
    """Inverse of :func:`_items` for results with 3 channels (single -> 1 x 3)."""
    if layout == "single":
        return rows.reshape(1, -1)
    return rows.T if layout == "columns" else rows


def _vec(x, name, dtype, k=3):
    rows, layout = _items(x, k, name, square="rows", dtype=dtype)
    if layout != "single":
        raise SceneError(f"{name} must be a single {k}-vector, got shape {tuple(jnp.shape(rows))}")
    return rows


def _lights(lpos, lint, dtype) -> PointLights:
    def stack(x, name):
        if isinstance(x, (list, tuple)) and len(x) and all(np.ndim(v) >= 1 for v in x):
            try:
                x = jnp.stack([_array(v, name, dtype).reshape(-1) for v in x])
            except (TypeError, ValueError) as e:
                raise SceneError(f"{name}: a list of lights must hold 3-vectors: {e}") from None
        rows, _ = _items(x, 3, name, square="rows", dtype=dtype)
        return rows.reshape(-1, 3)

    pos, inten = stack(lpos, "lpos"), stack(lint, "lint")
    if pos.shape != inten.shape:
        raise SceneError(f"lpos and lint must describe the same number of lights, got {pos.shape[0]} positions "
                         f"and {inten.shape[0]} intensities")
    return PointLights(positions=pos, intensities=inten)


def _ambient(lamb, dtype):
    a = _array(lamb, "lamb", dtype)
    if a.size not in (1, 3):
        raise SceneError(f"lamb (I_a) must be a scalar or an RGB triple, got shape {tuple(a.shape)}")
    return a.reshape(()) if a.size == 1 else a.reshape(3)


def _material(ka, kd, ks, n, dtype):
    def coef(x, name):
        a = _array(x, name, dtype)
        if a.size not in (1, 3):
            raise SceneError(f"{name} must be a scalar or an RGB triple, got shape {tuple(a.shape)}")
        return a.reshape(()) if a.size == 1 else a.reshape(3)

    return Material(ka=coef(ka, "ka"), kd=coef(kd, "kd"), ks=coef(ks, "ks"), n=_array(n, "n", dtype).reshape(()))


# ----------------------------------------------------------------------------- lighting

def _classic(factors: dict, color):
    """The classic color model: ``c * (ambient + diffuse + specular)`` (not clipped)."""
    return color * sum(factors.values())


def _light_rows(points, normals, colors, eye, lights, material, ambient, terms):
    f = light_factors(points, normals, eye, lights, material, ambient, terms=terms, gate_specular=False)
    return jnp.clip(_classic(f, colors), 0.0, 1.0)


_light_rows_jit = program_jit(_light_rows, static_argnames="terms")
_sample_jit = program_jit(sample_bilinear, static_argnames="wrap")


def light(point, normal, vcolor, cam_pos, ka, kd, ks, n, lpos, lint, lamb, lightOption="Combined"):
    """Phong illumination of a point, classic color model (see the module docstring).

    Args:
      point: float (3,), (3, 1) or (1, 3): the surface point; or N points as
        N x 3 (or [..., 3]) rows or 3 x N columns (N != 3).
      normal: the surface normal(s), same layouts (normalized here).
      vcolor: the surface color(s) RGB, same layouts.
      cam_pos: float (3,): the eye.
      ka, kd, ks: scalars or RGB triples; n: the Phong exponent.
      lpos, lint: light positions and RGB intensities: a list of L 3-vectors,
        an L x 3 array (or 3 x L with L != 3), or one 3-vector.
      lamb: ambient intensity I_a, scalar or RGB.
      lightOption: 'Combined', 'Ambient', 'Diffusion' or 'Specular'.
    Returns:
      float 1 x 3 for one point; N x 3 (or [..., 3]) for rows, 3 x N for columns
      (the layout of the first of point, normal, vcolor that holds several).
      Clipped to [0, 1]. Differentiable; works under ``jit``.
    """
    terms = light_option_terms(lightOption)
    dt = _float_dtype(point, normal)
    items = [_items(x, 3, name, square="rows", dtype=dt)
             for x, name in ((point, "point"), (normal, "normal"), (vcolor, "vcolor"))]
    layout = next((lay for _, lay in items if lay != "single"), "single")
    P, Nn, C = jnp.broadcast_arrays(*[r for r, _ in items])
    eye = _vec(cam_pos, "cam_pos", dt)
    I = _light_rows_jit(P, Nn, C, eye, _lights(lpos, lint, dt), _material(ka, kd, ks, n, dt), _ambient(lamb, dt), terms)
    return _out(I, layout)


# ----------------------------------------------------------------------------- geometry

def calculate_normals(verts, faces):
    """Vertex normals by the classic rule (:func:`jaxshade.vertex_normals`).

    Face normal ``normalize(B - A) x normalize(C - A)``, summed per vertex,
    normalized; unused vertices get the zero vector.

    Args:
      verts: float 3 x Nv (or Nv x 3, Nv != 3).
      faces: int 3 x Nt (or Nt x 3, Nt != 3), 0-based vertex indices.
    Returns:
      float 3 x Nv.
    """
    dt = _float_dtype(verts)
    V, _ = _items(verts, 3, "verts", square="columns", dtype=dt)
    F = _faces(faces, "faces", V.shape[0])
    return _vertex_normals_jit(V.reshape(-1, 3), F).T


_vertex_normals_jit = program_jit(vertex_normals)


def _faces(faces, name, n):
    a = faces
    if not isinstance(a, jax.Array):
        a = np.asarray(a)
        if not jnp.issubdtype(a.dtype, jnp.integer):
            if not (jnp.issubdtype(a.dtype, jnp.floating) and np.all(np.isfinite(a)) and np.all(a == np.round(a))):
                raise SceneError(f"{name} must hold integer indices, got dtype {a.dtype}")
        if a.size and (a.min() < 0 or a.max() >= n):
            raise SceneError(f"{name} has indices outside [0, {n}) (they are 0-based), "
                             f"got range [{a.min()}, {a.max()}]")
    F, _ = _items(jnp.asarray(a).astype(jnp.int32), 3, name, square="columns")
    return F.reshape(-1, 3)


def barycentric_coordinates(p, p1, p2, p3):
    """Barycentric coordinates of p in the triangle (p1, p2, p3), by area ratios.

    ``l1 = |PP2 x PP3| / |P1P2 x P1P3|``, ``l2 = |P1P x P1P3| / |P1P2 x P1P3|``,
    ``l3 = 1 - l1 - l2`` as in the assignment, but with *signed* areas
    (measured along the triangle's normal): identical inside the triangle,
    and still exact outside it, so ``l1 p1 + l2 p2 + l3 p3 = p`` for every p in
    the triangle's plane. A degenerate triangle gives (1/3, 1/3, 1/3).

    Args:
      p: float (D,) or [..., D] with D = 2 or 3 (a (D, 1) column is accepted).
      p1, p2, p3: float (D,) (broadcast against p).
    Returns:
      (l1, l2, l3), each float [...].
    """
    dt = _float_dtype(p, p1, p2, p3)

    def vec(x, name):
        a = _array(x, name, dt)
        return a.reshape(-1) if a.ndim == 2 and a.shape[1] == 1 and a.shape[0] in (2, 3) else a

    p, p1, p2, p3 = (vec(x, nm) for x, nm in ((p, "p"), (p1, "p1"), (p2, "p2"), (p3, "p3")))
    D = p.shape[-1]
    if D not in (2, 3) or any(q.shape[-1] != D for q in (p1, p2, p3)):
        raise SceneError(f"barycentric_coordinates needs 2D or 3D points of one dimension, got shapes "
                         f"{tuple(p.shape)}, {tuple(p1.shape)}, {tuple(p2.shape)}, {tuple(p3.shape)}")
    return _barycentric_jit(p, p1, p2, p3)


@program_jit
def _barycentric_jit(p, p1, p2, p3):
    if p.shape[-1] == 2:
        pad = lambda a: jnp.concatenate([a, jnp.zeros(a.shape[:-1] + (1,), a.dtype)], -1)  # noqa: E731
        p, p1, p2, p3 = pad(p), pad(p1), pad(p2), pad(p3)
    nrm = jnp.cross(p2 - p1, p3 - p1)
    area = jnp.sum(nrm * nrm, -1)
    ok = area > 0
    safe = jnp.where(ok, area, 1.0)  # NaN shim: degenerate triangle
    l1 = jnp.where(ok, jnp.sum(jnp.cross(p2 - p, p3 - p) * nrm, -1) / safe, 1 / 3)
    l2 = jnp.where(ok, jnp.sum(jnp.cross(p - p1, p3 - p1) * nrm, -1) / safe, 1 / 3)
    return l1, l2, 1 - l1 - l2


def interpolate_uv(uv1, uv2, uv3, w1, w2, w3):
    """Barycentric blend ``w1 uv1 + w2 uv2 + w3 uv3`` of three texture coordinates.

    Args:
      uv1, uv2, uv3: float (2,) (or (2, 1), or [..., 2]).
      w1, w2, w3: float scalars or [...] weights.
    Returns:
      float (2,) or [..., 2].
    """
    dt = _float_dtype(uv1, uv2, uv3)

    def uv(x, name):
        a = _array(x, name, dt)
        a = a.reshape(2) if a.shape in ((2, 1), (1, 2)) else a
        if a.shape[-1:] != (2,):
            raise SceneError(f"{name} must be a uv pair (2,), got shape {tuple(a.shape)}")
        return a

    us = [uv(x, f"uv{k + 1}") for k, x in enumerate((uv1, uv2, uv3))]
    ws = [_array(w, f"w{k + 1}", dt)[..., None] for k, w in enumerate((w1, w2, w3))]
    return ws[0] * us[0] + ws[1] * us[1] + ws[2] * us[2]


def _texture(texture_map, dtype):
    t = texture_map
    if not isinstance(t, jax.Array) and np.asarray(t).dtype == np.uint8:
        t = np.asarray(t, np.float32) / 255.0
    t = _array(t, "texture_map", dtype)
    if t.ndim == 3 and t.shape[-1] == 4:
        t = t[..., :3]
    if t.ndim != 3 or t.shape[-1] != 3 or min(t.shape[:2]) < 1:
        raise SceneError(f"texture_map must have shape [h, w, 3] (RGB), got {tuple(t.shape)}")
    return t


def bilerp(uv, texture_map, *, wrap="clamp"):
    """Bilinear texture lookup (:func:`jaxshade.sample_bilinear`).

    ``x = u (w - 1)`` (columns), ``y = v (h - 1)`` (rows, top-down), texels
    blended as ``c00 (1-dx)(1-dy) + c10 dx (1-dy) + c01 (1-dx) dy + c11 dx dy``.
    NaN or infinite uv sample at (0, 0).

    Args:
      uv: float (2,) / (2, 1) for one lookup, K x 2 (or [..., 2]) rows, or 2 x K columns (K != 2).
      texture_map: float [h, w, 3] in [0, 1] (uint8 is scaled by 1/255).
      wrap: "clamp" (uv clipped to [0, 1], the assignment's range) or "repeat".
    Returns:
      float (3,) for one lookup, else K x 3 (3 x K for columns).
    """
    tex = _texture(texture_map, _float_dtype(uv, texture_map))
    rows, layout = _items(uv, 2, "uv", square="rows", dtype=tex.dtype)
    c = _sample_jit(tex, rows, wrap=wrap)
    return c.T if layout == "columns" else c


# ----------------------------------------------------------------------------- one triangle

def _pixel_fill(vp, M: int, N: int):
    """Coverage and screen-space barycentrics of one pixel-space triangle over an M x N image.

    Uses the core's fill rule and barycentric code: the triangle is placed at
    camera depth 1 in front of a camera whose projection is the identity on
    pixel coordinates (x - N/2 + N/2: exact for integer and half-integer
    coordinates, within one rounding otherwise).

    Args:
      vp: float [3, 2] pixel coordinates (x = column, y = row).
    Returns:
      inside bool [M, N], bary float [M, N, 3].
    """
    dt = vp.dtype
    cam = Camera(eye=jnp.zeros(3, dt), target=jnp.array([0, 0, 1], dt), up=jnp.array([0, -1, 0], dt),
                 focal=jnp.ones((), dt), sensor=jnp.array([M, N], dt), resolution=(M, N))
    pts = jnp.stack([vp[:, 0] - N / 2, vp[:, 1] - M / 2, jnp.ones(3, dt)], axis=-1)
    tris = no_clip(pts[None], cam.near)
    st = screen_setup(tris, cam)
    px, py = pixel_centers((M, N), dt)
    inside, _, _ = coverage(gather_edges(st.table, 0), px, py)
    bary, _ = perspective_barycentrics(st.xy[0], st.invz[0], tris.basis[0], px, py)
    return inside & st.valid[0], bary


def _blend(bary, rows):
    """bary [..., 3] x per-vertex rows [3, C] -> [..., C]."""
    return bary[..., 0, None] * rows[0] + bary[..., 1, None] * rows[1] + bary[..., 2, None] * rows[2]


def _shade_triangle(vp, vn, vc, bc, eye, lights, material, ambient, X, *, shader, terms, per_vertex_point):
    inside, bary = _pixel_fill(vp, X.shape[0], X.shape[1])
    if shader == "gouraud":  # light the three vertices (clipped, as `light`), then interpolate
        lit = _light_rows(bc, vn, vc, eye, lights, material, ambient, terms)  # [3, 3]
        color = _blend(bary, lit)
    else:
        points = _blend(bary, bc) if per_vertex_point else jnp.broadcast_to(bc[0], bary.shape)
        color = _light_rows(points, _blend(bary, vn), _blend(bary, vc), eye, lights, material, ambient, terms)
    return jnp.where(inside[..., None], color.astype(X.dtype), X), inside


_shade_triangle_jit = program_jit(_shade_triangle, static_argnames=("shader", "terms", "per_vertex_point"))


def _shade_one(shader, vertsp, vertsn, vertsc, bcoords, cam_pos, ka, kd, ks, n, lpos, lint, lamb, X, lightOption):
    terms = light_option_terms(lightOption)
    Xa = _array(X, "X")
    if Xa.ndim != 3 or Xa.shape[-1] != 3 or min(Xa.shape[:2]) < 1:
        raise SceneError(f"X must be an M x N x 3 image, got shape {tuple(Xa.shape)}")
    dt = _float_dtype(vertsn, bcoords)
    if not jnp.issubdtype(Xa.dtype, jnp.floating):
        Xa = Xa.astype(dt)
    vp, _ = _items(vertsp, 2, "vertsp", square="columns", dtype=dt)
    vn, _ = _items(vertsn, 3, "vertsn", square="columns", dtype=dt)
    vc, _ = _items(vertsc, 3, "vertsc", square="columns", dtype=dt)
    bc, lay = _items(bcoords, 3, "bcoords", square="columns", dtype=dt)
    for a, name in ((vp, "vertsp"), (vn, "vertsn"), (vc, "vertsc")):
        if a.shape[0] != 3 or a.ndim != 2:
            raise SceneError(f"{name} must describe the triangle's 3 vertices, got shape {tuple(jnp.shape(a))}")
    per_vertex = lay != "single"
    if per_vertex and bc.shape != (3, 3):
        raise SceneError(f"bcoords must be one 3D point or one per vertex (3 x 3), got shape {tuple(bc.shape)}")
    bc = bc if per_vertex else jnp.broadcast_to(bc, (3, 3))
    out, inside = _shade_triangle_jit(vp, vn, vc, bc, _vec(cam_pos, "cam_pos", dt), _lights(lpos, lint, dt),
                              _material(ka, kd, ks, n, dt), _ambient(lamb, dt), Xa, shader=shader, terms=terms,
                              per_vertex_point=per_vertex)
    if isinstance(X, np.ndarray) and X.flags.writeable and jnp.issubdtype(X.dtype, jnp.floating):
        inside = np.asarray(inside)
        X[inside] = np.asarray(out)[inside]  # the original drew into X in place
    return out


def shade_gouraud(vertsp, vertsn, vertsc, bcoords, cam_pos, ka, kd, ks, n, lpos, lint, lamb, X, lightOption):
    """Fill one triangle of an image by Gouraud shading.

    Each vertex is lit with :func:`light` (classic model, clipped) and the
    three colors are interpolated linearly over the pixels the triangle covers
    (core fill rule: pixel centers strictly inside or on an owned edge).

    Args:
      vertsp: float 2 x 3 pixel coordinates of the vertices (column k = vertex k;
        x = image column, y = image row; 3 x 2 rows accepted).
      vertsn: float 3 x 3 vertex normals (columns). vertsc: float 3 x 3 vertex colors (columns).
      bcoords: float (3,): the 3D point every vertex is lit at (the original
        passes the triangle's centroid), or 3 x 3 (column k: vertex k's own 3D position).
      cam_pos, ka, kd, ks, n, lpos, lint, lamb, lightOption: as for :func:`light`.
      X: float M x N x 3 image.
    Returns:
      float M x N x 3: X with the triangle drawn; pixels outside keep their
      values. A writeable NumPy ``X`` is also updated in place.
    """
    return _shade_one("gouraud", vertsp, vertsn, vertsc, bcoords, cam_pos, ka, kd, ks, n, lpos, lint, lamb, X,
                      lightOption)


def shade_phong(vertsp, vertsn, vertsc, bcoords, cam_pos, ka, kd, ks, n, lpos, lint, lamb, X, lightOption):
    """Fill one triangle of an image by Phong shading.

    Normals and colors are interpolated linearly over the covered pixels, the
    normal renormalized, and every pixel lit with the classic model.

    Args:
      as :func:`shade_gouraud`; with a 3 x 3 ``bcoords`` (vertex positions)
      each pixel is lit at its interpolated 3D point, with a single point
      (the original's centroid) every pixel is lit there.
    Returns:
      float M x N x 3 (see :func:`shade_gouraud`).
    """
    return _shade_one("phong", vertsp, vertsn, vertsc, bcoords, cam_pos, ka, kd, ks, n, lpos, lint, lamb, X,
                      lightOption)


# ----------------------------------------------------------------------------- whole objects

def _build_scene(focal, eye, lookat, up, bg_color, M, N, H, W, verts, vert_colors, faces, ka, kd, ks, n, lpos,
                 lint, lamb, uvs=None, face_uv_indices=None, texture_map=None, wrap="clamp") -> Scene:
    dt = _float_dtype(verts)
    V, _ = _items(verts, 3, "verts", square="columns", dtype=dt)
    V = V.reshape(-1, 3)
    F = _faces(faces, "faces", V.shape[0])
    colors = None
    if vert_colors is not None:
        colors, _ = _items(vert_colors, 3, "vert_colors", square="columns", dtype=dt)
        colors = colors.reshape(-1, 3)
        if colors.shape != V.shape:
            raise SceneError(f"vert_colors must hold one color per vertex ({V.shape[0]}), got {colors.shape[0]}")
    tex_kw = {}
    if texture_map is not None:
        UV, _ = _items(uvs, 2, "uvs", square="columns", dtype=dt)
        UV = UV.reshape(-1, 2)
        FUV = _faces(face_uv_indices, "face_uv_indices", UV.shape[0])
        if FUV.shape != F.shape:
            raise SceneError(f"face_uv_indices must have one uv triple per face ({F.shape[0]}), got {FUV.shape[0]}")
        tex_kw = dict(uvs=UV, face_uvs=FUV, texture=_texture(texture_map, dt), texture_wrap=wrap)
    try:
        res = (int(M), int(N))
    except (TypeError, ValueError):
        raise SceneError(f"M and N must be integers, got {M!r}, {N!r}") from None
    cam = Camera(eye=_vec(eye, "eye", dt), target=_vec(lookat, "lookat", dt), up=_vec(up, "up", dt),
                 focal=_array(focal, "focal", dt).reshape(()),
                 sensor=jnp.stack([_array(H, "H", dt).reshape(()), _array(W, "W", dt).reshape(())]),
                 resolution=res)
    mesh = Mesh(verts=V, faces=F, colors=colors, **tex_kw)
    bg = _array(bg_color, "bg_color", dt).reshape(-1)
    scene = Scene(mesh=mesh, camera=cam, lights=_lights(lpos, lint, dt), material=_material(ka, kd, ks, n, dt),
                  ambient=_ambient(lamb, dt), background=jnp.broadcast_to(bg, (3,)) if bg.size == 1 else bg)
    validate_scene(scene)
    return scene


def _centroid_colors(scene: Scene, face_id, bary, *, shader, terms):
    """The original's lighting point: every fragment (Phong) or corner (Gouraud) lit at its face's centroid."""
    mesh = scene.mesh
    verts, faces = mesh.verts, mesh.faces
    cen = jnp.mean(verts[faces], axis=1)  # [F, 3]
    vn = vertex_normals(verts, faces)
    colors = jnp.ones_like(verts) if mesh.colors is None else mesh.colors.astype(verts.dtype)
    args = (scene.camera.eye, scene.lights, scene.material, scene.ambient, terms)
    if shader == "gouraud":  # corner colors clipped before interpolation, as the original's `light`
        lit = _light_rows(jnp.broadcast_to(cen[:, None], (faces.shape[0], 3, 3)), vn[faces], colors[faces], *args)
        return interpolate_corners(lit, face_id, bary)
    if shader == "texture":
        uv = interpolate_corners(face_corner_uvs(mesh), face_id, bary)
        color = sample_bilinear(mesh.texture.astype(verts.dtype), uv, wrap=mesh.texture_wrap)
    else:
        color = interpolate(colors, faces, face_id, bary)
    return _light_rows(cen[jnp.maximum(face_id, 0)], interpolate(vn, faces, face_id, bary), color, *args)


def _shade_composite(scene: Scene, face_id, bary, *, shader, terms, lighting_point):
    if lighting_point == "centroid" and shader != "flat":
        colors = _centroid_colors(scene, face_id, bary, shader=shader, terms=terms)
    else:
        colors = shade(scene, face_id, bary, shader=shader, terms=terms, tint_specular=True, gate_specular=False)
    return composite(colors, face_id >= 0, scene.background)


_shade_composite_jit = program_jit(_shade_composite, static_argnames=("shader", "terms", "lighting_point"))


def _render(scene: Scene, shader, terms, lighting_point):
    if lighting_point not in LIGHTING_POINTS:
        raise OptionError(f"unknown lighting_point {lighting_point!r}: choose one of {LIGHTING_POINTS}")
    M, N = scene.camera.resolution
    if scene.mesh.num_faces == 0:
        return jnp.broadcast_to(scene.background, (M, N, 3))
    frags = rasterize(scene.mesh, scene.camera)
    return _shade_composite_jit(scene, frags.face_id, frags.bary, shader=shader, terms=terms,
                                lighting_point=lighting_point)


def render_object(shader, focal, eye, lookat, up, bg_color, M, N, H, W, verts, vert_colors, faces, ka, kd, ks, n,
                  lpos, lint, lamb, lightOption="Combined", *, lighting_point="pixel"):
    """Render a vertex-colored mesh with the classic arguments, through the core pipeline.

    ``rasterize`` (z-buffer, perspective-correct barycentrics) -> ``shade``
    (classic color model) -> ``composite`` over ``bg_color``.

    Args:
      shader: 'gouraud' or 'phong' (or 'flat').
      focal: focal length; eye, lookat, up: float (3,) camera (look-at);
      bg_color: RGB background; M, N: image rows and columns; H, W: image-plane size.
      verts: float 3 x Nv; vert_colors: float 3 x Nv RGB (or None: white);
      faces: int 3 x Nt, 0-based (N x 3 layouts accepted, see the module docstring).
      ka, kd, ks, n, lpos, lint, lamb, lightOption: as for :func:`light`.
      lighting_point: keyword-only; "pixel" (each pixel or vertex lit at its own
        3D point) or "centroid" (the original's rule: lit at the triangle's centroid).
    Returns:
      float M x N x 3 in [0, 1].
    Raises:
      OptionError: unknown shader, lightOption or lighting_point.
      SceneError: malformed inputs (shapes, out-of-range indices, NaN, ...).
    """
    if shader not in SHADERS:
        raise OptionError(f"unknown shader {shader!r}: choose one of {SHADERS} (textures: render_object_texture)")
    terms = light_option_terms(lightOption)
    scene = _build_scene(focal, eye, lookat, up, bg_color, M, N, H, W, verts, vert_colors, faces, ka, kd, ks, n,
                         lpos, lint, lamb)
    return _render(scene, shader, terms, lighting_point)


def render_object_texture(shader, focal, eye, lookat, up, bg_color, M, N, H, W, verts, vert_colors, faces, ka, kd, ks,
                          n, lpos, lint, lamb, uvs, face_uv_indices, texture_map, lightOption="Combined", *,
                          lighting_point="pixel", wrap="clamp"):
    """Render a textured mesh: the surface color is the texture sampled at the interpolated uv, Phong-lit.

    Args:
      shader: 'texture'.
      uvs: float 2 x T texture coordinates; face_uv_indices: int 3 x Nt (row of
        ``uvs`` for each corner, 0-based); texture_map: float [h, w, 3] in [0, 1]
        (uint8 scaled by 1/255).
      wrap: keyword-only, "clamp" (uv clipped to [0, 1]) or "repeat".
      Other arguments as for :func:`render_object` (``vert_colors`` is not used for the color).
    Returns:
      float M x N x 3 in [0, 1].
    """
    if shader != "texture":
        raise OptionError(f"unknown shader {shader!r} for render_object_texture: choose 'texture'")
    terms = light_option_terms(lightOption)
    if uvs is None or face_uv_indices is None or texture_map is None:
        raise SceneError("render_object_texture needs uvs, face_uv_indices and texture_map")
    scene = _build_scene(focal, eye, lookat, up, bg_color, M, N, H, W, verts, vert_colors, faces, ka, kd, ks, n,
                         lpos, lint, lamb, uvs=uvs, face_uv_indices=face_uv_indices, texture_map=texture_map,
                         wrap=wrap)
    return _render(scene, "texture", terms, lighting_point)


# ----------------------------------------------------------------------------- data

_FLOAT_KEYS = ("verts", "vertex_colors", "uvs", "cam_eye", "cam_up", "cam_lookat", "Ia", "bg_color")
_INT_KEYS = ("face_indices", "face_uv_indices")


def load_scene(path, *, texture=None, dtype=None) -> dict:
    """Load the assignment's ``.npy`` scene dict, with its values as NumPy arrays.

    The classic keys keep their names and 3 x N layouts; lists become arrays:
    ``light_positions`` and ``light_intensities`` L x 3, ``Ia`` and
    ``bg_color`` (3,), ``cam_*`` (3,), index arrays int32; ``M``, ``N`` stay
    ints, ``ka kd ks n focal H W`` floats. When a texture image is given (or
    ``cat_diff.png`` lies next to the file), ``texture_map`` holds it as float
    [h, w, 3] in [0, 1]. Other keys are passed through. For a
    :class:`jaxshade.Scene` use :func:`scene_from_npy` (:func:`jaxshade.load_classic_npy`).

    Args:
      path: the ``.npy`` file (a pickled dict).
      texture: optional image file for ``texture_map``.
      dtype: optional float dtype for every float array.
    Raises:
      SceneError: unreadable file, not a dict, missing texture file.
    """
    path = os.fspath(path)
    try:
        d = np.load(path, allow_pickle=True).item()
    except Exception as e:  # np.load raises many types for broken files
        raise SceneError(f"could not read classic scene {path}: {type(e).__name__}: {e}") from None
    if not isinstance(d, dict):
        raise SceneError(f"classic scene {path} is not a pickled dict")
    out = dict(d)
    fl = lambda x: np.asarray(x) if dtype is None else np.asarray(x, dtype)  # noqa: E731
    for k in _FLOAT_KEYS:
        if k in out:
            out[k] = fl(out[k])
            if k in ("cam_eye", "cam_up", "cam_lookat", "Ia", "bg_color"):
                out[k] = out[k].reshape(-1)
    for k in ("light_positions", "light_intensities"):
        if k in out:
            a = np.stack([np.asarray(v).reshape(-1) for v in out[k]]) if isinstance(out[k], (list, tuple)) \
                else np.asarray(out[k])
            out[k] = fl(a).reshape(-1, 3) if a.ndim != 2 or a.shape[-1] == 3 else fl(a).T
    for k in _INT_KEYS:
        if k in out:
            out[k] = np.asarray(out[k]).astype(np.int32)
    for k in ("M", "N"):
        if k in out:
            out[k] = int(out[k])
    for k in ("ka", "kd", "ks", "n", "focal", "H", "W"):
        if k in out and np.ndim(out[k]) == 0:
            out[k] = float(out[k])
    tex_path = texture or os.path.join(os.path.dirname(path), "cat_diff.png")
    if texture is not None and not os.path.exists(tex_path):
        raise SceneError(f"texture file not found: {tex_path}")
    if os.path.exists(tex_path):
        import imageio.v3 as iio

        img = np.asarray(iio.imread(tex_path))[..., :3]
        out["texture_map"] = img.astype(dtype or np.float32) / 255.0
    return out

"""The bounce light: radiosity between surface patches, gathered at the shaded points (Lambertian or coated).

A scene with ``Scene(interreflection=Interreflection(...))`` adds to the diffuse factor of every shaded point
x (normal n_x) the light that reaches it from Q surface patches q (position, normal n_q, area A_q, color c_q):

* the patches' direct light ``e_q`` [Q, 3] is shaded with the scene's own lighting code
  (:func:`jaxshade.light_factors`, diffuse term with kd = 1: point and directional lights, their falloff,
  spot cones and shadow maps; a patch is one more point to the lights) and the environment's irradiance
  (through its visibility where the shadows have it), no ambient;
* their radiosity ``L = rho (e + G_pp L)`` (``rho = kd c_q``) by ``bounces - 1`` Jacobi sweeps from
  ``L = rho e`` (``bounces`` reflections counted in L);
* the gathered light ``G_xq L`` joins the diffuse sum, so a point's radiance gains ``kd c_x G_xq L``.

The form factor of patch q at x is ``G = max(n_x.w, 0) max(-n_q.w, 0) A_q / (pi r^2 + A_q)`` (w = (q - x) / r,
the on-axis disk of area A_q: finite at r = 0, and a patch gives itself nothing) with no visibility term:
exact for a convex object on a plane, an overestimate where a concave mesh hides patches from a point.
``kd`` (the bounce is quadratic in it), the light positions, directions and intensities get exact gradients;
the patches and their form factors are fixed geometry (no gradient flows to them).

A coated surface (a rough plastic: ``Interreflection(coating=)``, the scene's ``Material.coating``, which
:class:`jaxshade.Scene` checks) sees the bounce through its coating as it sees the lights: the patch's direct
light enters with ``f(n_q.l)``, and each form factor (``G_pp`` and the shaded points') carries the
transmittance into the receiver along w and out of the patch toward it, ``G f(n_x.w) f(-n_q.w)``
(:func:`jaxshade.coating_factor`; the receiver's way out ``f(n_x.V)`` is the diffuse term's own). With
``Material(specular="ggx")`` the patches are also seen in the coating's GGX lobe: a patch is a light of
intensity ``L_q dw / pi`` from w, so the specular term gains ``ks S_xq L`` with
``S = g(w, V) max(-n_q.w, 0) A_q / (pi r^2 + A_q) f(-n_q.w)`` (:func:`specular_form_factors`, ``g``
:func:`jaxshade.ggx_specular`; ``Interreflection(specular=False)`` leaves it out). The coating's factors are built
into the form factors once (the coating is fixed, not fitted); without a coating none of it is traced.

Measured against Mitsuba 3's ``roughplastic`` (``benchmarks/photo``, the truth's own parameters, object pixels;
``benchmarks/results/photo_bounce_plastic_model.md``): the coated diffuse bounce is 0.99-1.00 of Mitsuba's
diffuse-to-diffuse indirect light on the convex objects over a plane (the Lambertian bounce 1.19-1.22: it
over-lights the grazing directions the plane arrives from), 1.05 and 1.17 on the concave ones (no visibility;
Lambertian 1.28 and 1.47); the GGX view of the patches is most of the rest (1.1-3.3% of the object's radiance,
23-42% of the indirect light on its sides and underside); what is left out is the plane's own GGX reflection
of the lights onto the object (0.1-0.8% of its radiance).

Cost: ``G_pp`` is [Q, Q] (built once, :meth:`Interreflection.from_patches`); a render computes the form factors
of its shaded points on the fly, ``chunk`` points at a time, and a fit of fixed geometry once
(:func:`sample_form_factors`; with the GGX lobe a second [points, k] matrix of the views' weights). With
``top_k`` each point keeps its k largest form factors only (the rest of the gathered light is dropped: an
underestimate; the GGX lobe's weights are of the same patches).
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._jit import program_jit
from ._pytree import pytree_dataclass
from .errors import SceneError
from .lighting import _coating_factor, _coating_terms, _ggx, _ggx_terms, light_factors
from .numerics import safe_normalize, safe_rsqrt
from .types import Coating, Material, Mesh, _float_array

__all__ = ["Interreflection", "PatchFormFactors", "form_factors", "specular_form_factors", "radiosity",
           "reflects_patches", "sample_form_factors", "gather", "gather_specular", "gather_at", "gather_specular_at"]

#: shaded points whose form factors are computed at once (a chunk's [chunk, Q] matrix)
CHUNK = 1024


@pytree_dataclass(static=("bounces", "top_k", "specular"))
class Interreflection:
    """Q surface patches and their form factors, for the bounce light (:mod:`jaxshade.interreflection`).

    Build it with :meth:`from_mesh` (area-weighted samples of a mesh) or :meth:`from_patches`. The arrays are
    leaves (two patch sets of the same Q share one compiled program); ``bounces`` and ``top_k`` are static.

    Attributes:
      positions: float [Q, 3] patch centers; normals: float [Q, 3] unit normals; areas: float [Q] > 0;
      colors: float [Q, 3] surface colors (the vertex colors: rho = kd c).
      g_pp: float [Q, Q] their form factors (:func:`form_factors` of the patches at themselves).
      bounces: static int >= 1: reflections counted in the patches' radiosity (1: the direct light's
        first bounce only).
      top_k: static int or None: each shaded point gathers from its ``top_k`` largest form factors only
        (None: from every patch).
      coating: optional :class:`jaxshade.Coating`: the surfaces' coating (a plastic; the scene's
        ``Material.coating``, which a :class:`jaxshade.Scene` checks): every form factor carries its transmittance
        at both ends, ``f(n_x.w) f(-n_q.w)`` (:func:`jaxshade.coating_factor`), and the patches' direct light
        its transmittance on the way in. None (default): Lambertian surfaces, and no coating is traced. Its
        factors are built into ``g_pp`` (and a fit's form factors) once: a coating is fixed, not fitted.
      specular: static bool: with a coating and ``Material(specular="ggx")``, the patches are also seen in the
        coating's GGX lobe (:func:`specular_form_factors`, joining the specular term); False: the diffuse bounce
        only. Nothing of it is traced without a coating or a GGX lobe.
    """

    positions: jnp.ndarray
    normals: jnp.ndarray
    areas: jnp.ndarray
    colors: jnp.ndarray
    g_pp: jnp.ndarray
    bounces: int = 3
    top_k: Optional[int] = None
    coating: Optional[Coating] = None
    specular: bool = True

    def __post_init__(self):
        pos, nrm, col = (_float_array(getattr(self, k), f"Interreflection.{k}")
                         for k in ("positions", "normals", "colors"))
        areas, g = _float_array(self.areas, "Interreflection.areas"), _float_array(self.g_pp, "Interreflection.g_pp")
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
            raise SceneError(f"Interreflection.positions must be float [Q, 3] with Q >= 1, got {tuple(pos.shape)}")
        Q = pos.shape[0]
        for name, a, shape in (("normals", nrm, (Q, 3)), ("colors", col, (Q, 3)), ("areas", areas, (Q,)),
                               ("g_pp", g, (Q, Q))):
            if tuple(a.shape) != shape:
                raise SceneError(f"Interreflection.{name} must have shape {list(shape)} (Q = {Q} patches), "
                                 f"got {tuple(a.shape)}")
        v = None if isinstance(areas, jax.core.Tracer) else float(np.min(np.asarray(areas)))
        if v is not None and not v > 0:
            raise SceneError(f"Interreflection.areas must be > 0 (a patch's area), got a minimum of {v}")
        if not (isinstance(self.bounces, int) and self.bounces >= 1):
            raise SceneError(f"Interreflection.bounces must be an int >= 1, got {self.bounces!r}")
        if self.top_k is not None and not (isinstance(self.top_k, int) and 1 <= self.top_k):
            raise SceneError(f"Interreflection.top_k must be None or an int >= 1, got {self.top_k!r}")
        if self.coating is not None and not isinstance(self.coating, Coating):
            raise SceneError(f"Interreflection.coating must be a jaxshade.Coating or None, got "
                             f"{type(self.coating).__name__}")
        for name, a in (("positions", pos), ("normals", nrm), ("areas", areas), ("colors", col), ("g_pp", g)):
            object.__setattr__(self, name, a)

    @property
    def num_patches(self) -> int:
        return int(self.positions.shape[0])

    @classmethod
    def from_patches(cls, positions, normals, areas, colors, *, bounces: int = 3, top_k: Optional[int] = None,
                     coating: Optional[Coating] = None, specular: bool = True) -> "Interreflection":
        """The patches (float [Q, 3] positions, normals, colors; [Q] areas) with their form factors ``g_pp``
        computed here (:func:`form_factors`, through ``coating`` if given; normals normalized)."""
        pos = _float_array(positions, "Interreflection.positions")
        nrm = _float_array(normals, "Interreflection.normals")
        area = _float_array(areas, "Interreflection.areas")
        Q = pos.shape[0] if pos.ndim else 0
        cls(positions=pos, normals=nrm, areas=area, colors=colors, g_pp=jnp.zeros((Q, Q), pos.dtype),  # the checks
            coating=coating)
        nrm = safe_normalize(nrm)
        return cls(positions=pos, normals=nrm, areas=area, colors=colors,
                   g_pp=form_factors(pos, nrm, pos, nrm, area, coating=coating), bounces=bounces, top_k=top_k,
                   coating=coating, specular=specular)

    @classmethod
    def from_mesh(cls, mesh: Mesh, *, patches: int = 1024, bounces: int = 3, top_k: Optional[int] = None,
                  faces=None, seed: int = 0, coating: Optional[Coating] = None,
                  specular: bool = True) -> "Interreflection":
        """``patches`` area-weighted random samples of a concrete mesh's triangles (of ``faces``, int [F'] face
        indices, if given): each a point of a triangle drawn with probability proportional to its area, the
        interpolated vertex normal and color there, and an equal share of the total area. NumPy, on the host,
        once (the patches do not follow the mesh: build them again after it moves)."""
        from .mesh import vertex_normals

        if not (isinstance(patches, (int, np.integer)) and patches >= 1):
            raise SceneError(f"Interreflection.from_mesh: patches must be an int >= 1, got {patches!r}")
        verts, tri_idx = np.asarray(mesh.verts, np.float64), np.asarray(mesh.faces)
        idx = np.arange(len(tri_idx)) if faces is None else np.asarray(faces).reshape(-1)
        if len(idx) == 0 or idx.min(initial=0) < 0 or idx.max(initial=0) >= len(tri_idx):
            raise SceneError(f"Interreflection.from_mesh: faces must be indices into the mesh's {len(tri_idx)} "
                             "faces, at least one")
        tri = verts[tri_idx[idx]]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
        if not area.sum() > 0:
            raise SceneError("Interreflection.from_mesh: the faces have no area")
        rng = np.random.default_rng(seed)
        f = rng.choice(len(idx), size=int(patches), p=area / area.sum())
        b = rng.dirichlet(np.ones(3), size=int(patches))
        corners = tri_idx[idx[f]]
        vn = np.asarray(vertex_normals(mesh.verts, mesh.faces), np.float64)
        col = np.ones_like(verts) if mesh.colors is None else np.asarray(mesh.colors, np.float64)
        dt = mesh.verts.dtype
        at = lambda a: np.einsum("pk,pkc->pc", b, a[corners]).astype(dt)  # noqa: E731
        return cls.from_patches(at(verts), at(vn), np.full(int(patches), area.sum() / patches, dt), at(col),
                                bounces=bounces, top_k=top_k, coating=coating, specular=specular)


def _geometry(x, q):
    """(w float [X, Q, 3] unit directions from points x [X, 3] to patches q [Q, 3], r2 [X, Q] squared distances)."""
    d = q[None] - x[:, None]  # [X, Q, 3]
    r2 = jnp.sum(d * d, -1)
    return d * safe_rsqrt(r2)[..., None], r2  # NaN shim: a patch at the point (r = 0) has w = 0: no contribution


def form_factors(x, nx, q, nq, areas, *, coating: Optional[Coating] = None):
    """float [X, Q]: ``max(n_x.w, 0) max(-n_q.w, 0) A_q / (pi r^2 + A_q)`` of points x float [X, 3] (unit
    normals nx [X, 3]) and patches q [Q, 3] (unit normals nq [Q, 3], areas [Q]), ``w = (q - x) / r``; with a
    ``coating``, times its transmittance on the way into x and out of q, ``f(n_x.w) f(-n_q.w)``
    (:func:`jaxshade.coating_factor`)."""
    w, r2 = _geometry(x, q)
    cx = jnp.maximum(jnp.sum(w * nx[:, None], -1), 0)
    cq = jnp.maximum(-jnp.sum(w * nq[None], -1), 0)
    g = cx * cq * areas[None] / (jnp.pi * r2 + areas[None])  # the areas are > 0: no 0 / 0
    if coating is None:
        return g
    terms = _coating_terms(coating, g.dtype)
    return g * _coating_factor(cx, terms) * _coating_factor(cq, terms)


def specular_form_factors(x, nx, views, q, nq, areas, coating: Coating):
    """float [X, Q]: the weights of the patches' radiance seen in the coating's GGX lobe at points x float
    [X, 3] (unit normals nx [X, 3], unit directions to the eye ``views`` [X, 3]): a patch of radiance L_q is a
    light of intensity ``L_q dw / pi`` from ``w`` (its solid angle ``dw = max(-n_q.w, 0) A_q / r^2``, on-axis
    disk as :func:`form_factors`), leaving q through the coating, so the weight is
    ``g(w, V) max(-n_q.w, 0) A_q / (pi r^2 + A_q) f(-n_q.w)`` with ``g`` :func:`jaxshade.ggx_specular` (which
    holds ``n_x.w``; 0 below either surface)."""
    w, r2 = _geometry(x, q)
    dt = w.dtype
    cq = jnp.maximum(-jnp.sum(w * nq[None], -1), 0)
    V = views[:, None]
    h = safe_normalize(w + V)  # (w = -V: a zero half vector; the lobe is gated to 0 there: n_x.w < 0 or n_x.V < 0)
    dot = lambda a, b: jnp.sum(a * b, -1)  # noqa: E731
    lobe = _ggx(dot(w, nx[:, None]), dot(V, nx[:, None]), dot(h, nx[:, None]), dot(h, V), _ggx_terms(coating, dt))
    return lobe * cq * areas[None] / (jnp.pi * r2 + areas[None]) * _coating_factor(cq, _coating_terms(coating, dt))


def radiosity(inter: Interreflection, lights, kd, *, directional=None, shadow_maps=None, environment=None,
              transfer=None):
    """The patches' radiosity float [Q, 3] under ``lights`` (:class:`jaxshade.PointLights`),
    ``directional`` (or None) and ``environment`` (:class:`jaxshade.Environment` or None: its irradiance at the
    patches, through the environment's visibility when ``shadow_maps`` has it), shadowed by ``shadow_maps`` (or
    None), of diffuse reflectance ``kd`` (float [] or [3]) times the patch colors; in the patches' dtype. With the
    patches' coating their direct light enters through it (the way out is in the form factors). ``transfer``:
    optional float [Q, 9], the environment's visibility transfer at the patches computed once
    (:attr:`PatchFormFactors.transfer`), used instead of drawing it from ``shadow_maps``."""
    dt = inter.positions.dtype
    white = Material(ka=0.0, kd=1.0, ks=0.0, coating=inter.coating)
    e = light_factors(inter.positions, inter.normals, jnp.zeros(3, dt), lights, white, 0.0, terms=("diffuse",),
                      directional=directional, environment=environment, shadow_maps=shadow_maps,
                      transfer=transfer, exitant=False)["diffuse"]
    rho = jnp.asarray(kd, dt) * inter.colors.astype(dt)
    L = rho * e
    g = inter.g_pp.astype(dt)
    for _ in range(inter.bounces - 1):
        L = rho * (e + g @ L)
    return L


def reflects_patches(inter: Optional[Interreflection], material: Material) -> bool:
    """Static: whether the patches are seen in ``material``'s GGX lobe (a coating, ``Interreflection.specular``
    and ``Material(specular="ggx")``)."""
    return inter is not None and inter.coating is not None and inter.specular and material.specular == "ggx"


@pytree_dataclass
class PatchFormFactors:
    """The form factors of S fixed shaded points (a fit's samples), computed once (:func:`sample_form_factors`).

    Attributes:
      interreflection: the :class:`Interreflection` they gather from.
      weights: float [S, k] (k = Q, or the patches' ``top_k``).
      index: int32 [S, k] the patch of each weight, or None (``top_k`` None: weights are every patch's, in order).
      specular: float [S, k] the GGX lobe's weights of the same patches (:func:`specular_form_factors`), or None
        (the patches are not seen in a GGX lobe).
      transfer: float [Q, 9] the environment's visibility transfer at the patches
        (:func:`jaxshade.environment_transfer`: fixed geometry, computed once), or None (no environment, or one
        seen unoccluded: :func:`radiosity` then lights the patches with its plain irradiance).
    """

    interreflection: Interreflection
    weights: jnp.ndarray
    index: Optional[jnp.ndarray] = None
    specular: Optional[jnp.ndarray] = None
    transfer: Optional[jnp.ndarray] = None

    def take(self, rows) -> "PatchFormFactors":
        """The form factors of the points ``rows`` (int [S']; the patches' own transfer stays whole)."""
        return PatchFormFactors(interreflection=self.interreflection, weights=self.weights[rows],
                                index=None if self.index is None else self.index[rows],
                                specular=None if self.specular is None else self.specular[rows],
                                transfer=self.transfer)


def _weights(inter: Interreflection, points, normals):
    """(weights [X, k], index [X, k] or None) of points [X, 3] (normals [X, 3], any length)."""
    dt = points.dtype
    g = form_factors(points, safe_normalize(normals), inter.positions.astype(dt), inter.normals.astype(dt),
                     inter.areas.astype(dt), coating=inter.coating)
    if inter.top_k is None or inter.top_k >= g.shape[1]:
        return g, None
    return jax.lax.top_k(g, inter.top_k)


def _specular_weights(inter: Interreflection, points, normals, views, index):
    """float [X, k]: :func:`specular_form_factors` of points [X, 3] (normals, directions to the eye [X, 3], any
    length) to the patches of ``index`` [X, k] (None: every patch)."""
    dt = points.dtype
    s = specular_form_factors(points, safe_normalize(normals), safe_normalize(views), inter.positions.astype(dt),
                              inter.normals.astype(dt), inter.areas.astype(dt), inter.coating)
    return s if index is None else jnp.take_along_axis(s, index, axis=1)


def _contract(weights, index, L):
    """float [X, 3]: the light gathered through weights [X, k] (index [X, k] or None) from L [Q, 3]."""
    if index is None:
        return weights @ L
    return jnp.einsum("xk,xkc->xc", weights, L[index])


def _chunked(fn, arrays, chunk: int):
    """``fn(*arrays)`` of flat arrays [X, 3], ``chunk`` rows at a time (jax.lax.map; padding rows 0)."""
    X = arrays[0].shape[0]
    n = max(1, -(-X // chunk))
    pad = n * chunk - X
    parts = tuple(jnp.pad(a, ((0, pad), (0, 0))).reshape(n, chunk, 3) for a in arrays)
    out = jax.lax.map(lambda a: fn(*a), parts)
    return jax.tree_util.tree_map(lambda o: o.reshape((n * chunk,) + o.shape[2:])[:X], out)


def _sample_weights(inter: Interreflection, points, normals, eyes, chunk: int):
    """(weights, index, specular or None) of :func:`sample_form_factors` (``eyes`` None: no specular weights)."""
    if eyes is None:
        (w, i), s = _chunked(lambda p, n: _weights(inter, p, n), (points, normals), chunk), None
    else:
        def body(p, n, e):
            w, i = _weights(inter, p, n)
            return w, i, _specular_weights(inter, p, n, e - p, i)

        w, i, s = _chunked(body, (points, normals, eyes), chunk)
    return w, i, s


def sample_form_factors(inter: Interreflection, points, normals, *, eyes=None, chunk: int = CHUNK) -> PatchFormFactors:
    """The form factors of fixed points float [S, 3] (normals [S, 3]) to the patches, ``chunk`` points at a
    time: what a fit of fixed geometry computes once (its G-buffer's samples). With ``eyes`` (float [S, 3] or
    [3], the camera of each point) and patches seen in a GGX lobe (a coating, ``Interreflection.specular``;
    the caller asks for it only with ``Material(specular="ggx")``), also their specular weights (of the patches
    the diffuse weights keep, with ``top_k``). One compiled program per shape, with jaxshade's XLA:CPU options
    (measured on 12,288 samples and 1,792 patches, 2-core CPU: 42-56 ms warm, where a plain ``jax.jit`` of the
    same function took 0.66-0.70 s, and a fresh ``jax.jit`` per call, as before, retraced and recompiled it
    every fit: 1.05-1.1 s a call)."""
    if eyes is not None and inter.coating is not None and inter.specular:
        eyes = jnp.broadcast_to(jnp.asarray(eyes, points.dtype), points.shape)
    else:
        eyes = None
    w, i, s = _sample_weights_jit(inter, points, normals, eyes, chunk=chunk)
    return PatchFormFactors(interreflection=inter, weights=w, index=i, specular=s)


_sample_weights_jit = program_jit(_sample_weights, static_argnames="chunk")


def gather(ff: PatchFormFactors, L):
    """float [S, 3]: the light gathered at the points of ``ff`` from the radiosity L [Q, 3]."""
    return _contract(ff.weights.astype(L.dtype), ff.index, L)


def gather_specular(ff: PatchFormFactors, L):
    """float [S, 3]: the radiosity L [Q, 3] seen in the GGX lobe at the points of ``ff`` (its ``specular``
    weights: :func:`sample_form_factors` with ``eyes``), per unit ``ks``."""
    return _contract(ff.specular.astype(L.dtype), ff.index, L)


def gather_at(inter: Interreflection, L, points, normals, *, chunk: int = CHUNK):
    """float [..., 3]: the light gathered at points float [..., 3] (normals [..., 3]) from the radiosity L [Q, 3],
    the form factors computed on the fly ``chunk`` points at a time (rematerialized in the backward pass: no
    [points, Q] matrix is kept)."""
    shape = points.shape
    body = jax.checkpoint(lambda p, n: _contract(*_weights(inter, p, n), L))
    out = _chunked(body, (points.reshape(-1, 3), normals.reshape(-1, 3)), chunk)
    return out.reshape(shape)


def gather_specular_at(inter: Interreflection, L, points, normals, eye, *, chunk: int = CHUNK):
    """float [..., 3]: the radiosity L [Q, 3] seen in the coating's GGX lobe at points float [..., 3] (normals
    [..., 3]) from the camera at ``eye`` float [3], per unit ``ks`` (the patches' coating; with ``top_k``, of
    the patches the diffuse form factors keep); on the fly as :func:`gather_at`."""
    shape = points.shape

    def one(p, n):
        w, i = _weights(inter, p, n)
        return _contract(_specular_weights(inter, p, n, eye.astype(p.dtype) - p, i), i, L)

    out = _chunked(jax.checkpoint(one), (points.reshape(-1, 3), normals.reshape(-1, 3)), chunk)
    return out.reshape(shape)

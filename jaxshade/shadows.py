"""Cast shadows of point and directional lights: shadow maps drawn by the hard rasterizer.

A scene with ``Scene(..., shadows=Shadows(...))`` multiplies each point and directional light's diffuse and
specular contribution at a shaded point by a visibility in [0, 1]; ambient light stays unshadowed, and so does
the environment unless ``Shadows(environment=K)`` (below, "Environment visibility"). Without ``shadows`` (the
default) nothing of this module is traced.

Maps. Everything happens in the scene's *normalized frame*: the mesh's bounding sphere (center ``c``: the
middle of its bounding box, radius ``r``, both from the vertices without gradient) mapped to the unit sphere,
``x' = (x - c) / r``; distances and biases are then scale-free. Each map is drawn by the hard rasterizer
(:func:`jaxshade.raster.hard._rasterize`, one :class:`RasterPlan` for all maps) and keeps, per texel, the
*metric* of the visible surface point ``q'`` (interpolated from the barycentrics):

* a point light at ``l'`` gets a cube map: six square cameras at ``l'`` looking along +-x, +-y, +-z. Each face
  has ``resolution`` texels across its 90 degrees plus ``pad = ceil(filter / 2) + 2`` texels of margin on
  every side (a slightly wider field of view), so that the filter of a point looked up in the face of its
  dominant axis never leaves the face. Metric: the Euclidean distance ``|q' - l'|``.
* a directional light towards ``d`` gets one map from a camera at ``FAR d`` (``FAR`` = 4096 scene radii)
  looking at the center, framing the unit sphere in ``resolution`` texels (plus the pad): a perspective
  stand-in for an orthographic view. Its rays spread over at most ``1 / (FAR - 1)`` radians, so a shadow cast
  across the whole scene (2 radii) lands at most ``2 / (FAR - 1)`` radii, i.e. ``resolution / (FAR - 1)``
  texels (0.06 at 256) from the true directional shadow. Metric: ``-q' . d`` (larger is farther from the light).

Texels no triangle covers are lit (an infinite metric). Geometry closer to a point light than ``near`` scene
radii is clipped by the cube cameras' near plane and casts no shadow.

Lookup. A shaded point ``p'`` is projected into its map (for a point light, the cube face of the dominant axis
of ``p' - l'``); every texel of the filter footprint is compared with the point's metric: the texel shadows
the point when ``metric(q') < metric(p') - b`` with the bias

    b = texel * (bias + slope_bias * min(tan(theta), 100)),   cos(theta) = N . L,

``texel`` the map's texel footprint at the point (``2 |p' - l'| / resolution`` for a cube map,
``2 / resolution`` for a directional map, in scene radii): ``bias`` and ``slope_bias`` are in texels. The
visibility is one minus the filtered fraction of shadowing texels. The filter is percentage-closer filtering
with a box of ``filter`` texels convolved with the bilinear tent (``filter = 0``: a bilinear-weighted
comparison of the 2 x 2 nearest texels): texel ``(i, j)`` has the weight ``B(i - a) B(j - b)`` at the lookup
point ``(a, b)`` (texel units), ``B = box_filter * tent``, piecewise quadratic, with continuous first
derivatives for ``filter > 0``; the weights of the ``(ceil(filter) + 2)^2`` texels of the footprint sum to 1.
The visibility is therefore continuous in the shaded point's position and in the light.

Gradients. The maps carry no gradient (they are drawn from stopped values, and a comparison's step has
none); the visibility's gradient comes from the filter weights, through the lookup coordinate. Moving a
light moves both the receiver's and the occluder's projections in the map, and the shadow moves with their
*difference*: the lookup coordinate is ``u(p') - u(q*) + stop_gradient(u(q*))``, with ``u`` the map projection
(differentiable in the light) and ``q*`` a fixed point (no gradient) on the light's ray through ``p'`` at the
largest metric among the footprint's shadowing texels (the occluder's side of its outline, where the edge
is, along that ray). Its value is ``u(p')``; its derivative is the receiver's motion relative to the
occluder's edge. (Measured against ray casting, tests/test_shadows.py: within 6-14%. The mean point of the
shadowing texels instead sits a texel or two inside the outline, and its motion differs from the edge's by
that offset: it halved the gradient of a light above an occluder; the mean metric, closer to the light than
an outline on a side face, overestimated lateral gradients by 20%.)

Environment visibility. With ``Shadows(environment=K)`` and a scene environment, ``K`` more directional maps
are drawn, one towards each of ``K`` Fibonacci-sphere directions ``w_k`` (:func:`environment_directions`,
equal areas ``4 pi / K``), with the settings of the lights' maps. The environment's diffuse irradiance at a
sample ``x`` of unit normal ``n`` becomes ``E(x) = sum_lm L_lm T_lm(x)``, linear in the SH coefficients, with
the transfer vector (:func:`environment_transfer`)

    T_lm(x) = A_l Y_lm(n) - (4 pi / K) sum_k (1 - V_k(x)) max(n . w_k, 0) Y_lm(w_k),

``V_k`` the filtered visibility of ``x`` in map ``k`` (as for a directional light towards ``w_k``, with
``N . L = n . w_k``), ``A_l Y_lm(n)`` the unshadowed transfer (:func:`jaxshade.environment.sh_irradiance`,
exact). Where nothing is hidden (``V = 1``) it is the unshadowed irradiance exactly; the quadrature's error is
in the hidden part only (``int (1 - V) max(n . w, 0) Y(w) dw`` on ``K`` points: the term of the plain
quadrature ``(4 pi / K) sum_k V_k max(n . w_k, 0) Y(w_k)``, which is also off by the clamped cosine's own
quadrature error where nothing is hidden: up to 1.3% of ``E`` at K = 64, 0.2% at 256, on a constant
environment). The maps do not depend on the environment's coefficients, nor on anything but the geometry: a
fit of fixed geometry computes ``T`` once (:mod:`fitting.objective`). Like every map, they carry no gradient;
``T``'s gradient in the sample's position comes from the filter weights, in its normal from the cosines.
A hidden direction is hidden whatever the environment's radiance there: the light that the occluder itself
reflects (the ground's bounce) is not modelled.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from ._cache import IdentityCache
from ._jit import program_jit
from ._pytree import pytree_dataclass
from .conventions import look_at
from .environment import fibonacci_directions, sh_basis, sh_weights
from .errors import OptionError
from .numerics import safe_div, safe_norm, safe_normalize
from .raster.binning import RasterPlan, round_capacity
from .raster.common import is_concrete, report_dropped
from .raster.hard import _rasterize, plan_raster
from .types import Camera, Mesh, Scene

__all__ = ["Shadows", "ShadowMaps", "plan_shadows", "shadow_maps", "shadow_visibility", "environment_transfer",
           "environment_directions", "FAR"]

#: distance of a directional light's map camera from the scene's center, in scene radii
FAR = 4096.0
#: the slope-scaled bias uses ``min(tan(theta), MAX_SLOPE)`` (grazing light: N . L down to 0.01)
MAX_SLOPE = 100.0
_LIT = 1e30  # the metric of texels no triangle covers ("infinitely far"; compared, never computed with)


@dataclasses.dataclass(frozen=True, init=False)
class Shadows:
    """Static shadow-map configuration (hashable; part of the jit key): ``Scene(..., shadows=Shadows())``.

    See :mod:`jaxshade.shadows` for how the maps are drawn and compared.

    Attributes:
      resolution: int >= 1, texels across each map (a cube face's 90 degrees; a directional map's scene
        diameter). The maps have ``resolution + 2 pad`` texels a side, ``pad = ceil(filter / 2) + 2``.
      bias: float >= 0, constant depth bias, in texels (the map's texel footprint at the shaded point).
      slope_bias: float >= 0, slope-scaled bias, in texels per unit of ``tan(theta)`` (theta: the angle
        between the normal and the light). The filter compares texels up to ``filter / 2 + 1`` texels away,
        whose depth on a plane tilted by theta differs by that many texels times ``tan(theta)``: keep
        ``slope_bias >= filter / 2 + 1`` against shadow acne.
      filter: float >= 0, the percentage-closer filter's box width in texels (0: bilinear comparisons only).
      near: float > 0, near plane of the cube cameras, in scene radii.
      environment: int >= 0, directions of the environment's visibility maps (0 or None: the environment is
        unshadowed, and none of it is traced). A scene without an environment draws none either.
      plan: optional :class:`RasterPlan` for every map (:func:`plan_shadows`); None: planned by ``render``
        for a concrete scene, an error for a traced one.

    Options are keyword-only; an unknown or invalid one raises :class:`OptionError`.
    """

    resolution: int
    bias: float
    slope_bias: float
    filter: float
    near: float
    environment: int
    plan: Optional[RasterPlan]

    def __init__(self, *, resolution: int = 256, bias: float = 1.0, slope_bias: float = 2.0, filter: float = 2.0,
                 near: float = 1e-3, environment: Optional[int] = 0, plan: Optional[RasterPlan] = None, **unknown):
        if unknown:
            raise OptionError(f"unknown Shadows options {sorted(unknown)}: choose among resolution, bias, "
                              "slope_bias, filter, near, environment, plan")
        if isinstance(resolution, (bool, np.bool_)) or not isinstance(resolution, (int, np.integer)) \
                or resolution < 1:
            raise OptionError(f"Shadows.resolution must be a positive integer (texels), got {resolution!r}")
        set_ = object.__setattr__
        set_(self, "resolution", int(resolution))
        for name, value in (("bias", bias), ("slope_bias", slope_bias), ("filter", filter)):
            set_(self, name, _option_float(name, value, lambda v: v >= 0, "finite and >= 0"))
        set_(self, "near", _option_float("near", near, lambda v: 0 < v < 1, "in (0, 1) scene radii"))
        environment = 0 if environment is None else environment
        if isinstance(environment, (bool, np.bool_)) or not isinstance(environment, (int, np.integer)) \
                or environment < 0:
            raise OptionError("Shadows.environment must be a number of directions, an integer >= 0 (0 or None: "
                              f"off), got {environment!r}")
        set_(self, "environment", int(environment))
        if plan is not None and not isinstance(plan, RasterPlan):
            raise OptionError(f"Shadows.plan must be a jaxshade.RasterPlan or None, got {type(plan).__name__}")
        set_(self, "plan", plan)

    @property
    def pad(self) -> int:
        """Texels of margin on each side of a map (the filter's reach beyond a cube face's 90 degrees)."""
        return int(math.ceil(self.filter / 2)) + 2

    @property
    def size(self) -> int:
        """Texels a side of each map."""
        return self.resolution + 2 * self.pad


def _option_float(name, value, ok, what) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise OptionError(f"Shadows.{name} must be a number {what}, got {value!r}") from None
    if isinstance(value, (bool, np.bool_)) or not (np.isfinite(v) and ok(v)):
        raise OptionError(f"Shadows.{name} must be {what}, got {value!r}")
    return v


@pytree_dataclass(static=("settings",))
class ShadowMaps:
    """The drawn maps of a scene's lights (:func:`shadow_maps`), in its normalized frame.

    Attributes:
      point: float [Lp, 6, S, S] per cube face texel the metric of the visible point (``_LIT``, 1e30, where
        nothing is drawn); None without point lights.
      directional: float [Ld, S, S], the same for directional lights; None without them.
      environment: float [K, S, S], the same for the environment's directions (:func:`environment_directions`);
        None without ``settings.environment`` or without an environment.
      center: float [3], radius: float []: the normalized frame (``x' = (x - center) / radius``).
      dropped: int32 [] raster work dropped because the plan's capacities were exceeded.
      settings: static :class:`Shadows`.
    """

    point: Optional[jnp.ndarray]
    directional: Optional[jnp.ndarray]
    center: jnp.ndarray
    radius: jnp.ndarray
    dropped: jnp.ndarray
    settings: Shadows
    environment: Optional[jnp.ndarray] = None


# ----------------------------------------------------------------------------------------------- the cameras
def _face_frames() -> tuple[np.ndarray, np.ndarray]:
    """(forward [6, 3], up [6, 3]) of the cube faces +x, -x, +y, -y, +z, -z (face ``2 axis + negative``)."""
    fwd = np.repeat(np.eye(3), 2, axis=0) * np.tile([1.0, -1.0], 3)[:, None]
    up = np.array([[0, 1, 0]] * 2 + [[0, 0, 1]] * 2 + [[0, 1, 0]] * 2, np.float64)
    return fwd, up


def _face_rotations() -> np.ndarray:
    """float64 [6, 3, 3] world-to-camera rotations of the cube faces (rows x, y, z, as :func:`look_at`)."""
    fwd, up = _face_frames()
    x = np.cross(fwd, up)
    return np.stack([x, np.cross(fwd, x), fwd], axis=1)


def _frame(verts):
    """(center [3], radius []) of the normalized frame, without gradient (see the module docstring)."""
    v = jax.lax.stop_gradient(verts)
    c = (jnp.min(v, axis=0) + jnp.max(v, axis=0)) / 2
    r = jnp.max(safe_norm(v - c, axis=-1)) * 1.001
    return c, jnp.maximum(r, jnp.finfo(v.dtype).tiny ** 0.5)  # a single point: any positive radius


def _directional_camera(d):
    """(unit direction, eye, up) of a directional light's map camera (looking at the origin)."""
    d = safe_normalize(d)
    up = jnp.where(jnp.abs(d[1]) < 0.9, jnp.array([0.0, 1.0, 0.0], d.dtype), jnp.array([1.0, 0.0, 0.0], d.dtype))
    return d, FAR * d, up


def environment_directions(settings: Shadows) -> np.ndarray:
    """float64 [K, 3]: the unit directions of the environment's visibility maps (``K = settings.environment``
    Fibonacci-sphere directions, :func:`jaxshade.environment.fibonacci_directions`; equal areas ``4 pi / K``)."""
    return fibonacci_directions(settings.environment)


def _map_cameras(settings: Shadows, lpos, ldir, lenv, dt):
    """The map cameras of normalized light positions [Lp, 3], directions [Ld, 3] and environment directions
    [K, 3] (any may be None): ((eyes [6 Lp, 3], targets, ups, focal, near) or None, the same for the
    directional maps or None, the same for the environment's maps or None)."""
    out = []
    if lpos is not None:
        fwd, up = (jnp.asarray(a, dt) for a in _face_frames())
        eyes = jnp.repeat(lpos, 6, axis=0)
        out.append((eyes, eyes + jnp.tile(fwd, (lpos.shape[0], 1)), jnp.tile(up, (lpos.shape[0], 1)),
                    settings.resolution / 2, settings.near))
    else:
        out.append(None)
    for d in (ldir, lenv):
        if d is not None:
            _, eyes, ups = jax.vmap(_directional_camera)(d)
            out.append((eyes, jnp.zeros_like(eyes), ups, settings.resolution / 2 * FAR, FAR - 1.5))
        else:
            out.append(None)
    return out


def _camera(settings: Shadows, eye, target, up, focal, near) -> Camera:
    S = settings.size
    return Camera(eye=eye, target=target, up=up, focal=jnp.asarray(focal, eye.dtype),
                  sensor=jnp.full((2,), S, eye.dtype), resolution=(S, S), near=near)


def draws_environment(scene: Scene) -> bool:
    """Whether the scene's shadows draw the environment's visibility maps (an environment, and
    ``Shadows.environment`` directions)."""
    return scene.shadows is not None and bool(scene.shadows.environment) and scene.environment is not None


def _normalized(scene: Scene):
    """(center, radius, normalized verts, light positions [Lp, 3] or None, directions [Ld, 3] or None,
    environment directions [K, 3] or None)."""
    verts = scene.mesh.verts
    c, r = _frame(verts)
    lp = scene.lights.positions if scene.lights.num_lights else None
    d = scene.directional
    ld = d.directions.astype(verts.dtype) if d is not None and d.num_lights else None
    lp = None if lp is None else (jax.lax.stop_gradient(lp.astype(verts.dtype)) - c) / r
    le = jnp.asarray(environment_directions(scene.shadows), verts.dtype) if draws_environment(scene) else None
    return c, r, (verts - c) / r, lp, None if ld is None else jax.lax.stop_gradient(ld), le


# ----------------------------------------------------------------------------------------------- planning
def plan_shadows(scene: Scene, *, headroom: float = 1.0) -> Scene:
    """The scene with the raster plan of every shadow map counted (``scene.shadows.plan``).

    Args:
      scene: a concrete :class:`Scene` (not traced) with ``shadows``.
      headroom: factor on the counted capacities, for lights that move under ``jit`` (e.g. 2 for a fit of
        light positions; docs/concepts.md, "Cast shadows", says how far a light may then move). Above 1, each
        window size also holds the windows of the size below it (at least 8): a light coming closer moves
        triangles to larger windows.
    Returns:
      :class:`Scene` whose ``shadows.plan`` serves every map (one plan, the union of the maps' plans).
    """
    if not isinstance(scene, Scene):
        raise OptionError(f"plan_shadows expects a jaxshade.Scene, got {type(scene).__name__}")
    if scene.shadows is None:
        raise OptionError("plan_shadows: the scene has no shadows (Scene(..., shadows=jaxshade.Shadows()))")
    if not _concrete_inputs(scene):
        raise OptionError("plan_shadows needs a concrete scene (mesh and lights not traced): call it outside "
                          "jit/vmap, on the initial scene")
    settings = dataclasses.replace(scene.shadows, plan=None)
    return scene.replace(shadows=dataclasses.replace(settings, plan=_count(scene, settings, float(headroom))))


def _count(scene: Scene, settings: Shadows, headroom: float) -> Optional[RasterPlan]:
    if scene.mesh.num_faces == 0:
        return None
    _, _, verts, lp, ld, le = _normalized(scene)
    mesh = Mesh(verts=verts, faces=scene.mesh.faces)
    plan = None
    for cams in _map_cameras(settings, lp, ld, le, verts.dtype):
        if cams is None:
            continue
        eyes, targets, ups, focal, near = cams
        for k in range(eyes.shape[0]):
            p = plan_raster(mesh, _camera(settings, eyes[k], targets[k], ups[k], focal, near), headroom=headroom,
                            cull_backfaces=False)
            plan = p if plan is None else plan.union(p)
    if plan is not None and headroom > 1:
        # a light that comes closer (or turns a triangle towards a cube face's corner, where the projection
        # magnifies up to 5x) moves triangles to the next window size: each size also holds, with the
        # headroom, the windows of the size below it (at least 8)
        c = plan.capacities  # counted with the headroom already
        plan = dataclasses.replace(plan, capacities=tuple(
            max(round_capacity(c[b] + (c[b - 1] if b else 0)), 8) if b in plan.sizes else 0 for b in range(len(c))))
    return plan


def _concrete_inputs(scene: Scene) -> bool:
    d = scene.directional
    return is_concrete((scene.mesh.verts, scene.mesh.faces, scene.lights.positions,
                        None if d is None else d.directions))


#: automatic plans by geometry and lights (identity of the leaves) and settings
_plans = IdentityCache()


def with_plan(scene: Scene) -> Scene:
    """The scene with a shadow plan: its own, or one counted for a concrete scene (cached); a traced scene
    without one raises :class:`OptionError` (it would need the dense, pixels x triangles path per map)."""
    s, d = scene.shadows, scene.directional
    env = draws_environment(scene)
    if s is None or s.plan is not None or scene.mesh.num_faces == 0 or not (
            scene.lights.num_lights or (d is not None and d.num_lights) or env):  # no map to draw
        return scene
    if not _concrete_inputs(scene):
        raise OptionError("the scene's Shadows has no raster plan and its mesh or lights are traced (jit/vmap): "
                          "call scene = jaxshade.plan_shadows(scene, headroom=2.0) on the concrete scene first")
    key = (scene.mesh.verts, scene.mesh.faces, scene.lights.positions, None if d is None else d.directions)
    plan = _plans.get(key, (s, env), lambda: _count(scene, s, 1.0))
    return scene.replace(shadows=dataclasses.replace(s, plan=plan))


# ----------------------------------------------------------------------------------------------- drawing
def _texels(frags, verts, faces, metric):
    """float [..., S, S]: the metric of the visible point per texel (_LIT where none)."""
    corners = verts[faces[jnp.maximum(frags.face_id, 0)]]  # [..., S, S, 3, 3]
    return jnp.where(frags.face_id >= 0, metric(jnp.sum(frags.bary[..., None] * corners, axis=-2)), _LIT)


def shadow_maps(scene: Scene) -> ShadowMaps:
    """Draw the shadow maps of a scene's point and directional lights, and of its environment with
    ``Shadows(environment=K)`` (``scene.shadows`` must be set).

    The plan is ``scene.shadows.plan`` (or counted now for a concrete scene, see :func:`with_plan`).
    Returns: :class:`ShadowMaps` (no gradient flows into them).
    """
    if scene.shadows is None:
        raise OptionError("shadow_maps: the scene has no shadows (Scene(..., shadows=jaxshade.Shadows()))")
    return _draw_jit(with_plan(scene))


def _draw(scene: Scene) -> ShadowMaps:
    settings = scene.shadows
    c, r, verts, lp, ld, le = _normalized(scene)
    verts = jax.lax.stop_gradient(verts)
    faces, plan = scene.mesh.faces, settings.plan
    dropped = jnp.zeros((), jnp.int32)
    maps = []
    towards = lambda d: (lambda q: -jnp.sum(q * safe_normalize(d), axis=-1))  # noqa: E731
    light_kinds = ((lp, lambda L: (lambda q: safe_norm(q - L, axis=-1))), (ld, towards), (le, towards))
    for cams, (lights, metric) in zip(_map_cameras(settings, lp, ld, le, verts.dtype), light_kinds):
        if cams is None or faces.shape[0] == 0:
            maps.append(None)
            continue
        eyes, targets, ups, focal, near = cams

        def draw(eye, target, up, light, focal=focal, near=near, metric=metric):
            frags = _rasterize(verts, faces, _camera(settings, eye, target, up, focal, near), plan)
            return _texels(frags, verts, faces, metric(light)), frags.dropped

        per = eyes.shape[0] // lights.shape[0]  # cameras per light: 6 or 1
        tex, drop = jax.lax.map(lambda a: draw(*a), (eyes, targets, ups, jnp.repeat(lights, per, axis=0)))
        S = settings.size
        maps.append(tex.reshape((lights.shape[0],) + ((per,) if per > 1 else ()) + (S, S)))
        dropped = dropped + jnp.sum(drop).astype(jnp.int32)
    return ShadowMaps(point=maps[0], directional=maps[1], center=c, radius=r, dropped=dropped, settings=settings,
                      environment=maps[2])


_draw_jit = program_jit(_draw)


def draw_for(scene: Scene, *, report: bool = False) -> Optional[ShadowMaps]:
    """:func:`shadow_maps` of a scene with shadows and faces, else None; ``report``: check the capacity now
    (a host callback under jit, see :func:`jaxshade.raster.common.report_dropped`)."""
    if scene.shadows is None or scene.mesh.num_faces == 0:
        return None
    maps = shadow_maps(scene)
    if report:
        report_dropped(maps.dropped)
    return maps


# ----------------------------------------------------------------------------------------------- lookup
def _tent_cdf(s):
    s = jnp.clip(s, -1.0, 1.0)
    return jnp.where(s < 0, (1 + s) ** 2 / 2, 1 - (1 - s) ** 2 / 2)


def _filter_weight(x, width: float):
    """``B(x)``: the bilinear tent convolved with a box of ``width`` texels (the tent itself for 0)."""
    if width == 0:
        return jnp.maximum(1 - jnp.abs(x), 0.0)
    return (_tent_cdf(x + width / 2) - _tent_cdf(x - width / 2)) / width


def _lookup(flat, base, project, along, p, recv, cos, texel, settings: Shadows):
    """Visibility [Q] of points p' [Q, 3] in one light's maps.

    Args:
      flat: float [K S S] the light's map texels; base: int32 [Q] first texel of each point's map;
      project: normalized world points [Q, 3] -> continuous map pixel coordinates [Q, 2] (column, row),
        differentiable in the light; along: metric [Q] -> the points [Q, 3] at that metric on the light's
        rays through p' (no gradient); recv: float [Q] the points' metric; cos: float [Q] N . L;
      texel: float [Q] texel footprint at the points.
    """
    S, width = settings.size, settings.filter
    F = int(math.ceil(width)) + 2  # texels of the footprint along each axis
    h = width / 2 + 1  # the filter's support radius
    a0 = jax.lax.stop_gradient(project(p)) - 0.5  # texel-index coordinates (texel i centered at i)
    # NaN shim: a point at the light (no direction) projects through a zero depth: non-finite -> texel 0
    a0 = jnp.where(jnp.isfinite(a0), a0, 0.0)
    i0 = (jnp.floor(a0 - h) + 1).astype(jnp.int32)  # [Q, 2]: the footprint's first texel
    idx = i0[:, None, :] + jnp.arange(F, dtype=jnp.int32)[None, :, None]  # [Q, F, 2]
    ix, iy = (jnp.clip(idx[..., k], 0, S - 1) for k in range(2))
    tex = jax.lax.stop_gradient(flat[base[:, None, None] + iy[:, :, None] * S + ix[:, None, :]])  # [Q, F, F]
    c = jnp.clip(jax.lax.stop_gradient(cos), 1.0 / MAX_SLOPE, 1.0)
    tan = jnp.sqrt(1 - c * c) / c
    bias = jax.lax.stop_gradient(texel) * (settings.bias + settings.slope_bias * tan)
    recv = jax.lax.stop_gradient(recv)
    s = (tex < (recv - bias)[:, None, None]).astype(p.dtype)  # shadowing texels
    ns = jnp.sum(s, axis=(1, 2))
    # the farthest shadowing texel's metric (the outline's side of the occluder); none: q* = p', no correction
    occluder = jnp.where(ns > 0, jnp.max(jnp.where(s > 0, tex, -_LIT), axis=(1, 2)), recv)
    uq = project(jax.lax.stop_gradient(along(occluder)))
    a = project(p) - uq + jax.lax.stop_gradient(uq) - 0.5  # value a0; derivative: receiver minus occluder
    a = jnp.where(jnp.isfinite(a0 + a), a, 0.0)  # NaN shim: as for a0 (double where: a0 is finite there)
    w = [_filter_weight(idx[..., k].astype(p.dtype) - a[:, None, k], width) for k in range(2)]  # [Q, F] each
    return 1 - jnp.einsum("qyx,qy,qx->q", s, w[1], w[0])


def _point_visibility(maps, light, p, cos, settings: Shadows):
    """Visibility [Q] of normalized points [Q, 3] for one point light (maps [6, S, S], light [3])."""
    S = settings.size
    D = jax.lax.stop_gradient(p - light)
    axis = jnp.argmax(jnp.abs(D), axis=-1)
    face = 2 * axis + (jnp.take_along_axis(D, axis[:, None], -1)[:, 0] < 0)
    rot = jnp.asarray(_face_rotations(), p.dtype)[face]  # [Q, 3, 3]

    def project(x):
        cam = jnp.einsum("qij,qj->qi", rot, x - light)
        # NaN shim: a point at the light has depth 0 (safe_div gives 0; _lookup guards the texel index)
        return settings.resolution / 2 * jnp.stack([safe_div(cam[:, 0], cam[:, 2]),
                                                    safe_div(cam[:, 1], cam[:, 2])], -1) + S / 2

    dist = safe_norm(p - light, axis=-1)
    along = lambda m: light + D * safe_div(m, dist)[:, None]  # noqa: E731  (a point at the light: the light)
    return _lookup(maps.reshape(-1), face * S * S, project, along, p, dist, cos, 2 * dist / settings.resolution,
                   settings)


def _directional_visibility(maps, direction, p, cos, settings: Shadows):
    """Visibility [Q] of normalized points [Q, 3] for one directional light (maps [S, S], direction [3])."""
    S = settings.size
    d, eye, up = _directional_camera(direction)
    R, t = look_at(eye, jnp.zeros_like(eye), up)

    def project(x):
        cam = x @ R.T + t  # depth FAR - 1 and more: no guard needed
        return settings.resolution / 2 * FAR * cam[:, :2] / cam[:, 2:3] + S / 2

    recv = -p @ d
    along = lambda m: p + (recv - m)[:, None] * d  # noqa: E731
    return _lookup(maps.reshape(-1), jnp.zeros(p.shape[:1], jnp.int32), project, along, p, recv, cos,
                   jnp.full(p.shape[:1], 2 / settings.resolution, p.dtype), settings)


def visibility(maps: ShadowMaps, points, cosines, *, lights=None, directional=None) -> list:
    """Visibility of surface points from each light kind (the hook of :func:`jaxshade.lighting.light_factors`;
    :func:`shadow_visibility` is its compiled form).

    Args:
      maps: :class:`ShadowMaps` of the scene the lights belong to.
      points: float [..., 3] world positions.
      cosines: list of float [L, ...] ``N . L`` per light kind, in the order point lights (if any), directional
        lights (if any) -- the order of the light groups.
      lights: :class:`jaxshade.PointLights`; directional: optional :class:`jaxshade.DirectionalLights`.
    Returns:
      list of float [L, ...] visibilities in [0, 1], one per entry of ``cosines``.
    """
    dt = points.dtype
    batch = points.shape[:-1]
    p = ((points.reshape(-1, 3) - maps.center.astype(dt)) / maps.radius.astype(dt))
    out, kinds = [], []
    if lights is not None and lights.num_lights:
        kinds.append((maps.point, (lights.positions.astype(dt) - maps.center.astype(dt)) / maps.radius.astype(dt),
                      _point_visibility))
    if directional is not None and directional.num_lights:
        kinds.append((maps.directional, directional.directions.astype(dt), _directional_visibility))
    for (m, light, fn), cos in zip(kinds, cosines):
        L = light.shape[0]
        cos = jnp.broadcast_to(cos, (L,) + batch).reshape(L, -1)
        vis = jax.vmap(lambda mj, lj, cj: fn(mj.astype(dt), lj, p, cj, maps.settings))(m, light, cos)
        out.append(vis.reshape((L,) + batch))
    return out


shadow_visibility = program_jit(visibility)


def environment_transfer(maps: ShadowMaps, points, normals, *, lobe=None):
    """The environment's visibility-weighted SH transfer at surface points (module docstring, "Environment
    visibility"): the diffuse irradiance is ``E = sum_lm L_lm T_lm`` for any coefficients ``L_lm``.

    Args:
      maps: :class:`ShadowMaps` with ``environment`` maps (``Shadows(environment=K)``, a scene environment).
      points: float [..., 3] world positions; normals: float [..., 3] (normalized here; a zero normal gets the
        unshadowed transfer of the zero vector, which :func:`jaxshade.lighting.light_factors` then zeroes).
      lobe: None for the clamped cosine, or another zonal lobe ``f(c) max(c, 0)`` as (band weights float [3],
        ``f``: cosines [...] -> [...]): a coated diffuse lobe (:func:`jaxshade.lighting.coated_lobe`).
    Returns:
      float [..., 9] in the coefficient order of :mod:`jaxshade.environment`, the dtype of ``points``.
    """
    if maps.environment is None:
        raise OptionError("environment_transfer needs the maps of an environment: a scene with an environment and "
                          "Shadows(environment=K), K > 0 directions")
    dt = points.dtype
    batch = points.shape[:-1]
    settings = maps.settings
    p = (points.reshape(-1, 3) - maps.center.astype(dt)) / maps.radius.astype(dt)
    n = safe_normalize(normals.reshape(-1, 3).astype(dt))
    W = jnp.asarray(environment_directions(settings), dt)  # [K, 3]
    cos = W @ n.T  # [K, Q]

    def hidden(args):  # one direction at a time: [Q] of (1 - V) max(n . w, 0)
        m, w, c = args
        k = jnp.maximum(c, 0) if lobe is None else lobe[1](c) * jnp.maximum(c, 0)
        return (1 - _directional_visibility(m.astype(dt), w, p, c, settings)) * k

    occluded = jax.lax.map(hidden, (maps.environment, W, cos))  # [K, Q]
    Y = jnp.stack(sh_basis(W[:, 0], W[:, 1], W[:, 2]))  # [9, K]
    weights = sh_weights(dt, None if lobe is None else lobe[0])
    free = weights[:, None] * jnp.stack(sh_basis(n[:, 0], n[:, 1], n[:, 2]))  # [9, Q]: A_l Y_lm(n), unshadowed
    T = free - (4 * math.pi / W.shape[0]) * (Y @ occluded)
    return T.T.reshape(batch + (9,))

"""The Phong illumination model, written for points in any batch shape.

For a surface point p with unit normal N, eye position e and point lights
(position l_j, RGB intensity I_j):

* ambient:  ``ka * I_a``
* diffuse:  ``kd * sum_j a_j I_j * max(N . L_j, 0)``,  ``L_j = normalize(l_j - p)``
* specular: ``ks * sum_j a_j I_j * max(R_j . V, 0) ** n``, ``R_j = 2 (N . L_j) N - L_j``,
  ``V = normalize(e - p)``; with ``gate_specular`` (the default) a light
  behind the surface (``N . L_j <= 0``) gives no highlight.

``a_j`` is the light's falloff ``1 / (c + l d_j + q d_j^2)`` at distance ``d_j = |l_j - p|`` when the
lights have ``attenuation`` rows ``(c, l, q)`` (``"inverse_square"``: ``1 / d^2``), else 1 (the classic
model), times a spot light's cone factor (:func:`spot_factor`). Directional lights add the same two sums with
a fixed ``L_j`` and ``a_j = 1``; an environment (:mod:`jaxshade.environment`) adds ``kd E(N) / pi`` to the
diffuse factor, and the bounce light (:mod:`jaxshade.interreflection`) ``kd G L`` (and, seen in a coating's GGX
lobe, ``ks S L`` to the specular one).

A material with a :class:`jaxshade.Coating` (a plastic) sees its diffuse term through the coating: each light's
``max(N . L_j, 0)`` is multiplied by ``f(N . L_j)`` and the whole diffuse factor by ``f(N . V)``
(:func:`coating_factor`, 1 at normal incidence); the environment's irradiance is then that of the lobe
``f(c) max(c, 0)`` (:func:`coated_band_weights`). The highlight stays the Phong lobe unless the material asks
for the coating's own reflection, ``Material(specular="ggx")``: ``ks * sum_j a_j I_j * g_j`` with the
Cook-Torrance lobe ``g = pi D(H) F(V . H) G(L, V) / (4 N . V)`` (:func:`ggx_specular`). With that lobe an
environment is reflected too: ``ks sum_lm L_lm S_lm`` with the reflection transfer ``S_lm = int Y_lm(w) g(w) / pi
dw`` (:func:`ggx_reflection_transfer`, a fixed quadrature of the lobe; the environment's band limit makes it
smooth). The Phong highlight reflects no environment.

The functions return the three light *factors* separately; how they combine
with the surface color is the shader's business (:mod:`jaxshade.shading`):
the main API tints ambient and diffuse by the surface color and leaves the
highlight the light's color; the classic compatibility layer tints all three.

Only the requested terms are computed: a term that is not asked for is absent
from the traced program (no power operation in a diffuse-only render).

Each factor is capped at ``sqrt(finfo.max)`` (1.8e19 in float32, 1.3e154 in
float64). A factor that large saturates every color above 1e-19, so images do
not change; but an uncapped sum of huge intensities overflows to inf, and
``0 * inf`` (a black surface, a zero coefficient, or the zero cotangent of a
clipped pixel) would then be NaN in the image or its gradient (regression:
``test_huge_light_intensity``).
"""
from __future__ import annotations

import math
from typing import Iterable

import jax.numpy as jnp
import numpy as np

from .environment import sh_basis, sh_irradiance
from .errors import OptionError
from .numerics import safe_pow, safe_rsqrt, tiny
from .shadows import environment_transfer, visibility
from .types import Coating, Material, PointLights

__all__ = ["TERMS", "parse_terms", "light_factors", "fresnel_transmittance", "coating_factor", "coated_band_weights",
           "coated_lobe", "COATING_FIT", "ggx_specular", "GGX_MIN_ALPHA", "ggx_reflection_transfer",
           "GGX_REFLECTION_SAMPLES", "spot_factor"]

TERMS = ("ambient", "diffuse", "specular")


def parse_terms(terms: str | Iterable[str]) -> tuple[str, ...]:
    """Normalize a ``terms`` option to a sorted tuple of term names.

    Accepts "combined" (all three), "ambient", "diffuse", "specular", or a
    tuple/list of the last three.
    """
    if isinstance(terms, str):
        if terms == "combined":
            return TERMS
        terms = (terms,)
    try:
        terms = tuple(terms)
    except TypeError:
        raise OptionError(f"terms must be 'combined', a term name or a tuple of {TERMS}, got {terms!r}") from None
    bad = [t for t in terms if t not in TERMS]
    if bad or not terms:
        raise OptionError(f"unknown light terms {bad or terms!r}: choose 'combined' or any of {TERMS}")
    return tuple(t for t in TERMS if t in terms)


def _components(x):
    return [x[..., k] for k in range(3)]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cap(x):
    """``min(x, sqrt(finfo.max))`` for x >= 0 (see the module docstring); gradient 0 where capped."""
    return jnp.minimum(x, jnp.asarray(jnp.sqrt(jnp.finfo(x.dtype).max), x.dtype))


def _normalize(v):
    """Component-wise :func:`jaxshade.numerics.safe_normalize` (same guard)."""
    sq = _dot(v, v)
    return [c * inv for c, inv in zip(v, [safe_rsqrt(sq)] * 3)]


def _falloff(att, sq, inv, batch):
    """``1 / (c + l d + q d^2)`` [L, ...] of the light distances d (squared ``sq``, ``inv = 1 / d``).

    NaN shim: the denominator is floored at ``tiny`` (a light on the surface under inverse-square falloff);
    the capped factor then saturates, and its gradient there is 0.
    """
    c, lin, q = (att[:, k].reshape((-1,) + batch) for k in range(3))
    denom = c + lin * (sq * inv) + q * sq
    return 1.0 / jnp.maximum(denom, tiny(sq.dtype))


# ----------------------------------------------------------------------------- the coating's transmittance
#: (GGX alpha, spread s, loss b) of :func:`coating_factor`: s and b fitted (least squares weighted by the cosine,
#: 13 angles 0-89 degrees) to Mitsuba 3.9.1's ``roughplastic`` diffuse lobe (IOR 1.5, ``nonlinear=False``) at
#: each alpha; linear in between, the last row's beyond 0.5 (docs/materials-and-lights.md: the table, the errors)
COATING_FIT = ((0.0, 0.0, 0.0), (0.02, 0.0017, 0.0014), (0.05, 0.0075, 0.0054), (0.1, 0.0210, 0.0128),
               (0.15, 0.0359, 0.0199), (0.2, 0.0483, 0.0264), (0.25, 0.0558, 0.0328), (0.3, 0.0575, 0.0396),
               (0.35, 0.0547, 0.0476), (0.4, 0.0492, 0.0573), (0.5, 0.0364, 0.0831))
_FIT_ALPHA, _FIT_SPREAD, _FIT_LOSS = (np.asarray(v) for v in zip(*COATING_FIT))
# the 32-point Gauss-Legendre rule moved to [0, 1] (nodes, weights) for the coated lobe's band weights
_GL_X, _GL_W = np.polynomial.legendre.leggauss(32)
_GL_C, _GL_W = (_GL_X + 1) / 2, _GL_W / 2


def fresnel_transmittance(cos, eta):
    """``1 - F``: the unpolarized transmittance float [...] of a smooth dielectric interface of relative index
    ``eta`` > 1 for light arriving from outside at ``cos`` float [...] in [0, 1] (Fresnel's equations, as
    ``2 eta c c_t (1 / (c + eta c_t)^2 + 1 / (eta c + c_t)^2)`` with ``c_t`` the refracted cosine: no
    cancellation near normal incidence). 0 at ``cos = 0``, ``4 eta / (1 + eta)^2`` at 1."""
    st2 = (1 - cos * cos) / (eta * eta)
    # NaN shim: c_t^2 >= 1 - 1 / eta^2 > 0 for eta > 1; floored for a traced eta <= 1 (sqrt'(0), 0 / 0)
    ct = jnp.sqrt(jnp.maximum(1 - st2, tiny(cos.dtype)))
    return 2 * eta * cos * ct * (1 / (cos + eta * ct) ** 2 + 1 / (eta * cos + ct) ** 2)


def coating_factor(cos, coating: Coating):
    """The coating's angular factor ``f(cos)`` float [...] of cosines float [...] (``N . L`` or ``N . V``).

    ``f(c) = T(c_e) / T(1) (1 - b (1 - c^2))`` with ``T`` the smooth interface's :func:`fresnel_transmittance`
    at the coating's ``ior``, ``c`` clipped to [0, 1] and the *spread* cosine ``c_e^2 = c^2 + s (1 - c^2)``.
    ``s`` and the loss ``b`` grow with the roughness (:data:`COATING_FIT`): a rough coating's transmittance falls
    less at grazing angles than a smooth one's (its microfacets face the light at other angles) and a little
    more at middle ones (their shadowing), as that of Mitsuba's ``roughplastic`` does. A smooth coating
    (roughness 0) is exactly the Fresnel factor. ``f(1) = 1``; for a smooth coating ``f(0) = 0``.
    Differentiable in ``cos``, ``ior`` and ``roughness``.
    """
    return _coating_factor(cos, _coating_terms(coating, cos.dtype))


def _coating_terms(coating: Coating, dt):
    """(eta, s, b) of :func:`coating_factor`: the table is looked up once per shading call."""
    alpha = coating.roughness.astype(dt)
    knots = jnp.asarray(_FIT_ALPHA, dt)
    return (coating.ior.astype(dt), jnp.interp(alpha, knots, jnp.asarray(_FIT_SPREAD, dt)),
            jnp.interp(alpha, knots, jnp.asarray(_FIT_LOSS, dt)))


def _coating_factor(cos, terms):
    eta, s, b = terms
    c = jnp.clip(cos, 0.0, 1.0)
    sin2 = 1 - c * c
    # NaN shim: sqrt'(0) = inf at a grazing angle of a smooth coating (c = s = 0); floored there (f ~ 0)
    ce = jnp.sqrt(jnp.maximum(c * c + s * sin2, tiny(cos.dtype)))
    return fresnel_transmittance(ce, eta) * ((1 + eta) ** 2 / (4 * eta)) * (1 - b * sin2)


def coated_lobe(coating, dtype, terms=None):
    """The coated diffuse lobe ``f(c) max(c, 0)`` as :func:`jaxshade.environment_transfer` takes it: (band
    weights float [3], ``f``), or None without a coating (the clamped cosine)."""
    if coating is None:
        return None
    terms = terms or _coating_terms(coating, dtype)
    return coated_band_weights(coating, dtype, terms), lambda c: _coating_factor(c, terms)


def coated_band_weights(coating: Coating, dtype, terms=None):
    """float [3]: the band weights ``A_l = 2 pi int_0^1 f(c) c P_l(c) dc`` (l = 0, 1, 2) of the coated diffuse
    lobe ``f(c) max(c, 0)`` (:func:`coating_factor`), for :func:`jaxshade.environment.sh_irradiance`; by a
    32-point Gauss-Legendre rule (the lobe is smooth). Without a coating they are the clamped cosine's
    ``pi, 2 pi / 3, pi / 4``. ``terms``: the coating's looked-up terms, if at hand."""
    c = jnp.asarray(_GL_C, dtype)
    k = 2 * jnp.pi * jnp.asarray(_GL_W, dtype) * _coating_factor(c, terms or _coating_terms(coating, dtype)) * c
    return jnp.stack([jnp.sum(k), jnp.sum(k * c), jnp.sum(k * (3 * c * c - 1) / 2)])


#: the smallest GGX alpha the lobe is evaluated at (a smooth coating's delta lobe is out of reach: 1e-3 is a spike
#: a thousandth of a radian wide)
GGX_MIN_ALPHA = 1e-3


def ggx_specular(n_dot_l, n_dot_v, n_dot_h, v_dot_h, coating: Coating):
    """The coating's microfacet reflection float [...] per unit light intensity, in jaxshade's units (a
    Lambertian surface of reflectance 1 reflects ``N . L``): ``pi D(H) F(V . H) G1(L) G1(V) / (4 N . V)``,
    Cook-Torrance's BRDF times ``N . L`` times pi (Mitsuba's ``roughplastic`` with ``specular_reflectance`` 1,
    whose intensities are pi times jaxshade's).

    ``D(H) = alpha^2 / (pi ((N . H)^2 (alpha^2 - 1) + 1)^2)`` (Trowbridge-Reitz), ``F`` the smooth dielectric's
    unpolarized Fresnel reflectance ``1 -`` :func:`fresnel_transmittance` at the coating's ``ior``, and Smith's
    separable shadowing-masking ``G1(c) = 2 c / (c + sqrt(c^2 + alpha^2 (1 - c^2)))``; written so that ``N . V``
    cancels: ``pi D F (N . L) / ((c_l + s_l) (c_v + s_v))``. 0 where ``N . L <= 0`` or ``N . V <= 0`` (light or
    eye below the surface). ``alpha`` is the coating's roughness floored at :data:`GGX_MIN_ALPHA`.

    Args:
      n_dot_l, n_dot_v, n_dot_h, v_dot_h: float [...]: cosines between the unit normal N, the directions to the
        light L and the eye V, and their half vector ``H = normalize(L + V)``.
      coating: :class:`Coating`: its roughness (GGX alpha) and IOR (leaves: differentiable).
    """
    return _ggx(n_dot_l, n_dot_v, n_dot_h, v_dot_h, _ggx_terms(coating, jnp.result_type(n_dot_l)))


def _ggx_terms(coating: Coating, dt):
    """(alpha^2, eta) of :func:`ggx_specular`, once per shading call."""
    alpha = jnp.maximum(coating.roughness.astype(dt), GGX_MIN_ALPHA)
    return alpha * alpha, coating.ior.astype(dt)


def _ggx(ndl, ndv, ndh, vdh, terms):
    a2, eta = terms
    # the cosines are clipped to [0, 1] first: every factor is then finite with finite gradients (the lobe's
    # denominators are at least alpha^2 > 0), and the gate below discards only finite values (no double-where
    # needed)
    cl, cv, ch = (jnp.clip(c, 0.0, 1.0) for c in (ndl, ndv, ndh))
    d = 1 - (1 - a2) * ch * ch  # >= alpha^2
    smith = lambda c: c + jnp.sqrt(c * c + a2 * (1 - c * c))  # noqa: E731  (c + s): >= alpha
    F = 1 - fresnel_transmittance(jnp.clip(vdh, 0.0, 1.0), eta)
    lobe = a2 * F * cl / (d * d * smith(cl) * smith(cv))
    return jnp.where((ndl > 0) & (ndv > 0), lobe, 0.0)


#: half vectors per point of :func:`ggx_reflection_transfer`'s quadrature (a fixed lattice: the same at every point)
GGX_REFLECTION_SAMPLES = 64
_GOLDEN = (math.sqrt(5) - 1) / 2


def _lobe_lattice(samples: int):
    """(r, cos phi, sin phi) float64 [S]: a 2-D Fibonacci lattice on the unit disk (``r = sqrt(u)``, ``u`` and
    ``phi / 2 pi`` the lattice on [0, 1)^2: low discrepancy, deterministic)."""
    i = np.arange(samples)
    phi = 2 * np.pi * np.mod(i * _GOLDEN, 1.0)
    return np.sqrt((i + 0.5) / samples), np.cos(phi), np.sin(phi)


def ggx_reflection_transfer(normals, views, coating: Coating, *, samples: int = GGX_REFLECTION_SAMPLES):
    """The environment's reflection transfer float [..., 9] of the coating's GGX lobe: ``S_lm = int Y_lm(w)
    g(w) / pi dw`` with ``g`` :func:`ggx_specular` (per unit radiance, jaxshade's units), so that an environment
    of coefficients ``L`` [9, 3] reflects the radiance ``sum_lm S_lm L_lm`` (times ``ks``). No visibility: the
    reflected directions see the environment (an object's reflection of itself or of a plane is left out).

    Quadrature: ``samples`` half vectors ``H`` drawn from the distribution of the normals visible from ``V``
    (Heitz 2018, "Sampling the GGX distribution of visible normals") by a fixed lattice (the same at every
    point), ``w = reflect(V, H)``, each weighted by ``g / (pi pdf(w)) = F(V . H) G1(w)`` (0 where ``N . w <= 0``),
    a weight in [0, 1]. The integrand is that weight times a polynomial of degree 2 (the basis), so a few dozen
    samples come close to the integral (the test bounds the error against a dense quadrature); the lattice
    moves smoothly with the roughness, so the transfer is differentiable in it, in the IOR, the normals and the
    views.

    Args:
      normals: float [..., 3] normals (normalized here; a zero normal reflects nothing).
      views: float [..., 3] directions to the eye (normalized here).
      coating: :class:`Coating`: its roughness (GGX alpha, floored at :data:`GGX_MIN_ALPHA`) and IOR.
      samples: static, the quadrature's size.
    """
    dt = jnp.result_type(normals)
    N = [c[None] for c in _normalize(_components(normals))]  # [1, ...]
    V = [c[None] for c in _normalize(_components(views.astype(dt)))]
    return _reflection(N, V, _ggx_terms(coating, dt), int(samples))


def _reflection(N, V, terms, samples):
    """:func:`ggx_reflection_transfer` of unit normals and view directions (x, y, z lists of [1, ...] arrays)."""
    a2, eta = terms
    alpha = jnp.sqrt(a2)
    dt = N[0].dtype
    r, cphi, sphi = (jnp.asarray(x, dt).reshape((-1,) + (1,) * (N[0].ndim - 1)) for x in _lobe_lattice(samples))
    # an orthonormal frame (T, B, N) per point (Duff et al. 2017: no division by a small number, either sign)
    sign = jnp.where(N[2] >= 0, 1.0, -1.0).astype(dt)
    a = -1 / (sign + N[2])
    b = N[0] * N[1] * a
    T = [1 + sign * N[0] * N[0] * a, sign * b, -sign * N[0]]
    B = [b, sign + N[1] * N[1] * a, -N[1]]
    ndv = _dot(N, V)
    # the visible normals' distribution (Heitz 2018): the view stretched by alpha, a disk warped toward it
    vh = _normalize([alpha * _dot(V, T), alpha * _dot(V, B), jnp.maximum(ndv, 0.0)])
    len2 = vh[0] * vh[0] + vh[1] * vh[1]
    # NaN shim: the view along the normal has no azimuth (len2 = 0); any tangent serves there
    turn = len2 > tiny(dt)
    inv = safe_rsqrt(jnp.maximum(len2, tiny(dt)))
    t1 = [jnp.where(turn, -vh[1] * inv, 1.0), jnp.where(turn, vh[0] * inv, 0.0), jnp.zeros_like(len2)]
    t2 = [vh[1] * t1[2] - vh[2] * t1[1], vh[2] * t1[0] - vh[0] * t1[2], vh[0] * t1[1] - vh[1] * t1[0]]
    p1, p2 = r * cphi, r * sphi
    mix = (1 + vh[2]) / 2
    p2 = (1 - mix) * jnp.sqrt(jnp.maximum(1 - p1 * p1, 0.0)) + mix * p2
    p3 = jnp.sqrt(jnp.maximum(1 - p1 * p1 - p2 * p2, 0.0))
    hn = [p1 * t1[k] + p2 * t2[k] + p3 * vh[k] for k in range(3)]  # the stretched normal, local frame
    hl = _normalize([alpha * hn[0], alpha * hn[1], jnp.maximum(hn[2], 0.0)])
    H = [hl[0] * T[k] + hl[1] * B[k] + hl[2] * N[k] for k in range(3)]  # [S, ...]
    vdh = _dot(V, H)
    W = [2 * vdh * H[k] - V[k] for k in range(3)]
    ndl = _dot(N, W)
    cl = jnp.clip(ndl, 0.0, 1.0)
    # the estimator of int L g / pi under this sampling: F(V . H) G1(w), in [0, 1]
    weight = (1 - fresnel_transmittance(jnp.clip(vdh, 0.0, 1.0), eta)) * 2 * cl / (
        cl + jnp.sqrt(cl * cl + a2 * (1 - cl * cl)))
    weight = jnp.where((ndl > 0) & (ndv > 0), weight, 0.0)
    Y = sh_basis(*W)
    return jnp.stack([jnp.mean(weight * y, axis=0) for y in Y], -1)


def spot_factor(cos_theta, inner, outer):
    """A spot light's cone factor ``smoothstep(cos outer, cos inner, cos theta)`` float [...] (three.js's
    ``SpotLight``, with penumbra ``1 - inner / outer``): 1 within ``inner`` of the axis, 0 beyond ``outer``,
    ``t^2 (3 - 2 t)`` of ``t = (cos theta - cos outer) / (cos inner - cos outer)`` between (continuous with its
    first derivative at both edges). ``inner = outer`` is a hard edge (1 where ``cos theta >= cos outer``).

    Args:
      cos_theta: float [...]: cosine of the angle between the light's axis and the direction to the point.
      inner, outer: float, broadcastable: the cone's half-angles in radians, ``inner <= outer``.
    """
    ci, co = jnp.cos(inner), jnp.cos(outer)
    width = ci - co
    soft = width > tiny(cos_theta.dtype)
    # NaN shim: a hard edge (inner = outer) divides by 0; the step there, on a substituted width of 1
    t = jnp.clip((cos_theta - co) / jnp.where(soft, width, 1.0), 0.0, 1.0)
    t = jnp.where(soft, t, (cos_theta >= co).astype(cos_theta.dtype))
    return t * t * (3 - 2 * t)


def _light_groups(P, batch, lights: PointLights, directional, dt):
    """(unit directions to the lights [x, y, z] of [L, ...] arrays, intensities [L, 3], weights [L, ...] or
    None) of each light kind the scene has (point lights, directional lights)."""
    groups = []
    if lights.num_lights:
        lpos = lights.positions.astype(dt)
        D = [lpos[:, k].reshape((-1,) + batch) - P[k] for k in range(3)]
        sq = _dot(D, D)
        inv = safe_rsqrt(sq)
        w = None if lights.attenuation is None else _falloff(lights.attenuation.astype(dt), sq, inv, batch)
        L = [c * inv for c in D]
        if lights.spot_directions is not None:  # the cone: theta between the axis and the light-to-point ray
            axis = _normalize([lights.spot_directions[:, k].astype(dt).reshape((-1,) + batch) for k in range(3)])
            ang = lights.spot_angles.astype(dt)
            cone = spot_factor(-_dot(axis, L), ang[:, 0].reshape((-1,) + batch), ang[:, 1].reshape((-1,) + batch))
            w = cone if w is None else w * cone
        groups.append((L, lights.intensities.astype(dt), w))
    if directional is not None and directional.num_lights:
        d = directional.directions.astype(dt)
        L = _normalize([d[:, k].reshape((-1,) + batch) for k in range(3)])  # [L, 1...]: the same at every point
        groups.append((L, directional.intensities.astype(dt), None))
    return groups


def light_factors(points, normals, eye, lights: PointLights, material: Material, ambient, *,
                  terms: tuple[str, ...] = TERMS, gate_specular: bool = True, directional=None, environment=None,
                  shadow_maps=None, transfer=None, indirect=None, reflection=None, indirect_specular=None,
                  exitant: bool = True):
    """Ambient, diffuse and specular light factors at surface points.

    Args:
      points: float [..., 3] world positions.
      normals: float [..., 3] normals, normalized here (zero vectors give no diffuse/specular).
      eye: float [3] camera position.
      lights: :class:`PointLights` with L lights (L may be 0), with or without falloff.
      material: :class:`Material`.
      ambient: float [] or [3] ambient intensity I_a.
      terms: static tuple, a subset of :data:`TERMS`.
      gate_specular: static; zero the Phong highlight of lights behind the surface (the GGX lobe is always
        gated).
      directional: optional :class:`jaxshade.DirectionalLights` (lit like point lights, with a fixed direction).
      environment: optional :class:`jaxshade.Environment`: ``kd E(N) / pi`` joins the diffuse factor
        (:mod:`jaxshade.environment`), and with ``Material(specular="ggx")`` its reflection the specular one
        (:func:`ggx_reflection_transfer`; the Phong highlight reflects no environment).
      shadow_maps: optional :class:`jaxshade.ShadowMaps` of these lights: each point and directional light's
        diffuse and specular parts are multiplied by its visibility (:mod:`jaxshade.shadows`); with environment
        maps (``Shadows(environment=K)``) the environment's irradiance is ``sum_lm L_lm T_lm`` of the transfer
        ``T`` (:func:`jaxshade.shadows.environment_transfer`).
      transfer: optional float [..., 9], that transfer precomputed (a fit of fixed geometry): used instead of
        the maps' (or the unshadowed irradiance), with an environment.
      indirect: optional float [..., 3]: the light other surfaces send to the points (the bounce light,
        :mod:`jaxshade.interreflection`), added to the diffuse factor's sum (so times kd).
      reflection: optional float [..., 9], the GGX reflection transfer precomputed (a fit of fixed geometry and
        coating): used instead of computing it, with an environment and ``Material(specular="ggx")``.
      indirect_specular: optional float [..., 3]: the bounce light's patches seen in the GGX lobe
        (:func:`jaxshade.interreflection.gather_specular`), added to the specular factor's sum (so times ks).
      exitant: static; False: a coated material's diffuse factor without the coating's way out ``f(N . V)``
        (the bounce light's patches, whose way out toward each point is in their form factors).
    Returns:
      dict term -> float [..., 3] for each requested term (RGB factors, not clipped).

    Only the light kinds given are traced: no distance without falloff, no spherical harmonics without an
    environment.

    Implementation note: vectors are handled as separate x, y, z arrays and
    per-light quantities as [L, ...] arrays, and the light colors are mixed
    in by one contraction over L. Building [..., 3] arrays by stacking
    computed components inside a fused loop makes XLA's CPU backend
    recompute the whole expression per component (measured 10-20x slower).
    """
    out = {}
    dt = points.dtype
    if "ambient" in terms:
        ka_ia = jnp.broadcast_to(_cap(jnp.asarray(material.ka * ambient, dt)), (3,))
        out["ambient"] = jnp.broadcast_to(ka_ia, points.shape)
    want_d, want_s = "diffuse" in terms, "specular" in terms
    if not (want_d or want_s):
        return out
    batch = (1,) * (points.ndim - 1)
    P = [c[None] for c in _components(points)]  # [1, ...]
    Nrm = [c[None] for c in _normalize(_components(normals))]
    groups = _light_groups(P, batch, lights, directional, dt)
    # NaN shim: the sum over lights may overflow to inf; capped before any product that could be 0 * inf
    mix = lambda w, I: _cap(jnp.einsum("l...,lc->...c", w, I))  # noqa: E731  [L, ...] -> [..., 3]
    weighted = lambda x, w: x if w is None else x * w  # noqa: E731

    def total(parts):
        if not parts:
            return jnp.zeros(points.shape, dt)
        return parts[0] if len(parts) == 1 else _cap(sum(parts[1:], parts[0]))

    ndotls = [_dot(Nrm, L) for L, _, _ in groups]
    if shadow_maps is not None:  # the visibility joins each light's weight
        vis = visibility(shadow_maps, points, ndotls, lights=lights, directional=directional)
        groups = [(L, I, v if w is None else w * v) for (L, I, w), v in zip(groups, vis)]
    coat = material.coating if want_d else None
    coat_terms = None if coat is None else _coating_terms(coat, dt)
    V = _normalize([eye[k].astype(dt) - P[k] for k in range(3)]) if want_s or (coat is not None and exitant) \
        else None
    if want_d:
        lobes = [jnp.maximum(ndl, 0) for ndl in ndotls]
        if coat is not None:  # the coating's transmittance on the way in
            lobes = [x * _coating_factor(ndl, coat_terms) for x, ndl in zip(lobes, ndotls)]
        parts = [mix(weighted(x, w), I) for x, (_, I, w) in zip(lobes, groups)]
        if environment is not None:
            n0 = [c[0] for c in Nrm]
            sh = environment.sh.astype(dt)
            lobe = coated_lobe(coat, dt, coat_terms)
            if transfer is None and shadow_maps is not None and shadow_maps.environment is not None:
                transfer = environment_transfer(shadow_maps, points, normals, lobe=lobe)
            if transfer is None:
                irr = sh_irradiance(sh, *n0, None if lobe is None else lobe[0])
            else:
                irr = jnp.einsum("...k,kc->...c", transfer.astype(dt), sh)
            # a zero normal (n0 = 0) gets no light:
            parts.append(_cap(jnp.where((_dot(n0, n0) > 0)[..., None], jnp.maximum(irr, 0) / jnp.pi, 0.0)))
        if indirect is not None:
            parts.append(_cap(indirect.astype(dt)))
        diffuse = total(parts)
        if coat is not None and exitant:  # and on the way out
            diffuse = diffuse * _coating_factor(_dot(Nrm, V)[0], coat_terms)[..., None]
        out["diffuse"] = _cap(jnp.asarray(material.kd, dt) * diffuse)
    if want_s:
        parts = []
        ggx = material.specular == "ggx"  # the coating's microfacet lobe
        if ggx:
            ggx_terms, ndotv = _ggx_terms(material.coating, dt), _dot(Nrm, V)
        for ndotl, (L, I, w) in zip(ndotls, groups):
            if ggx:  # always gated: no reflection of a light below the surface
                H = _normalize([L[k] + V[k] for k in range(3)])
                lobe = _ggx(ndotl, ndotv, _dot(Nrm, H), _dot(V, H), ggx_terms)
                parts.append(mix(weighted(lobe, w), I))
                continue
            R = [2 * ndotl * Nrm[k] - L[k] for k in range(3)]
            lobe = safe_pow(_dot(R, V), material.n.astype(dt))
            if gate_specular:
                lobe = jnp.where(ndotl > 0, lobe, 0.0)
            else:  # a zero normal reflects nothing (R would be -L; regression: test_zero_normal_reflects_nothing)
                lobe = jnp.where(_dot(Nrm, Nrm) > 0, lobe, 0.0)
            parts.append(mix(weighted(lobe, w), I))
        if ggx and environment is not None:  # the environment seen in the coating
            if reflection is None:
                reflection = _reflection(Nrm, V, ggx_terms, GGX_REFLECTION_SAMPLES)
            refl = jnp.einsum("...k,kc->...c", reflection.astype(dt), environment.sh.astype(dt))
            parts.append(_cap(jnp.maximum(refl, 0)))
        if indirect_specular is not None:
            parts.append(_cap(indirect_specular.astype(dt)))
        out["specular"] = _cap(jnp.asarray(material.ks, dt) * total(parts))
    return out

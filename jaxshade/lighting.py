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
model). Directional lights add the same two sums with a fixed ``L_j`` and ``a_j = 1``; an environment
(:mod:`jaxshade.environment`) adds ``kd E(N) / pi`` to the diffuse factor.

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

from typing import Iterable

import jax.numpy as jnp

from .environment import sh_irradiance
from .errors import OptionError
from .numerics import safe_pow, safe_rsqrt, tiny
from .shadows import environment_transfer, visibility
from .types import Material, PointLights

__all__ = ["TERMS", "parse_terms", "light_factors"]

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
        groups.append(([c * inv for c in D], lights.intensities.astype(dt), w))
    if directional is not None and directional.num_lights:
        d = directional.directions.astype(dt)
        L = _normalize([d[:, k].reshape((-1,) + batch) for k in range(3)])  # [L, 1...]: the same at every point
        groups.append((L, directional.intensities.astype(dt), None))
    return groups


def light_factors(points, normals, eye, lights: PointLights, material: Material, ambient, *,
                  terms: tuple[str, ...] = TERMS, gate_specular: bool = True, directional=None, environment=None,
                  shadow_maps=None, transfer=None):
    """Ambient, diffuse and specular light factors at surface points.

    Args:
      points: float [..., 3] world positions.
      normals: float [..., 3] normals, normalized here (zero vectors give no diffuse/specular).
      eye: float [3] camera position.
      lights: :class:`PointLights` with L lights (L may be 0), with or without falloff.
      material: :class:`Material`.
      ambient: float [] or [3] ambient intensity I_a.
      terms: static tuple, a subset of :data:`TERMS`.
      gate_specular: static; zero the highlight of lights behind the surface.
      directional: optional :class:`jaxshade.DirectionalLights` (lit like point lights, with a fixed direction).
      environment: optional :class:`jaxshade.Environment`: ``kd E(N) / pi`` joins the diffuse factor
        (:mod:`jaxshade.environment`; no highlight).
      shadow_maps: optional :class:`jaxshade.ShadowMaps` of these lights: each point and directional light's
        diffuse and specular parts are multiplied by its visibility (:mod:`jaxshade.shadows`); with environment
        maps (``Shadows(environment=K)``) the environment's irradiance is ``sum_lm L_lm T_lm`` of the transfer
        ``T`` (:func:`jaxshade.shadows.environment_transfer`).
      transfer: optional float [..., 9], that transfer precomputed (a fit of fixed geometry): used instead of
        the maps' (or the unshadowed irradiance), with an environment.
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
    if want_d:
        parts = [mix(weighted(jnp.maximum(ndl, 0), w), I) for ndl, (_, I, w) in zip(ndotls, groups)]
        if environment is not None:
            n0 = [c[0] for c in Nrm]
            sh = environment.sh.astype(dt)
            if transfer is None and shadow_maps is not None and shadow_maps.environment is not None:
                transfer = environment_transfer(shadow_maps, points, normals)
            irr = sh_irradiance(sh, *n0) if transfer is None else jnp.einsum("...k,kc->...c", transfer.astype(dt), sh)
            # a zero normal (n0 = 0) gets no light:
            parts.append(_cap(jnp.where((_dot(n0, n0) > 0)[..., None], jnp.maximum(irr, 0) / jnp.pi, 0.0)))
        out["diffuse"] = _cap(jnp.asarray(material.kd, dt) * total(parts))
    if want_s:
        V = _normalize([eye[k].astype(dt) - P[k] for k in range(3)])
        parts = []
        for ndotl, (L, I, w) in zip(ndotls, groups):
            R = [2 * ndotl * Nrm[k] - L[k] for k in range(3)]
            lobe = safe_pow(_dot(R, V), material.n.astype(dt))
            if gate_specular:
                lobe = jnp.where(ndotl > 0, lobe, 0.0)
            else:  # a zero normal reflects nothing (R would be -L; regression: test_zero_normal_reflects_nothing)
                lobe = jnp.where(_dot(Nrm, Nrm) > 0, lobe, 0.0)
            parts.append(mix(weighted(lobe, w), I))
        out["specular"] = _cap(jnp.asarray(material.ks, dt) * total(parts))
    return out

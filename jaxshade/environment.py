"""Environment light (:class:`jaxshade.Environment`) as order-2 spherical harmonics, and its diffuse irradiance.

A distant environment of radiance ``L(w)`` (RGB, from direction ``w`` in world space) is kept as its
projection onto the 9 real spherical harmonics of bands 0-2, ``L_lm = int L(w) Y_lm(w) dw``. Ramamoorthi and
Hanrahan (2001, "An efficient representation for irradiance environment maps") show that the irradiance
``E(n) = int L(w) max(n . w, 0) dw`` is, to within a few percent for any environment and exactly for one of
bands 0-2, ``E(n) = sum_lm A_l L_lm Y_lm(n)`` with ``A_0 = pi``, ``A_1 = 2 pi / 3``, ``A_2 = pi / 4``: the
clamped cosine is a low-pass filter whose higher bands are small (``A_3 = 0``, ``A_4 = -pi / 24``).

A Lambertian surface of albedo ``kd`` reflects the radiance ``kd E(n) / pi``: that is the environment's part of
the diffuse term (:func:`jaxshade.lighting.light_factors`). A constant environment of radiance ``c`` gives
``E = pi c`` and so reflects ``kd c``: the same scale as a point light of intensity ``c`` facing the surface.

Coefficient order (``Environment.sh`` rows): ``(l, m) = (0, 0), (1, -1), (1, 0), (1, 1), (2, -2), (2, -1),
(2, 0), (2, 1), (2, 2)``, with the real basis ``Y_00 = 0.2821``, ``Y_1-1 = 0.4886 y``, ``Y_10 = 0.4886 z``,
``Y_11 = 0.4886 x``, ``Y_2-2 = 1.0925 xy``, ``Y_2-1 = 1.0925 yz``, ``Y_20 = 0.3154 (3 z^2 - 1)``,
``Y_21 = 1.0925 xz``, ``Y_22 = 0.5463 (x^2 - y^2)`` of a unit direction ``(x, y, z)`` in world coordinates.
"""
from __future__ import annotations

import math
from typing import Callable

import jax.numpy as jnp
import numpy as np

from .errors import SceneError

__all__ = ["sh_basis", "sh_radiance", "sh_irradiance", "sh_weights", "project_function", "constant_coefficients",
           "fibonacci_directions", "SH_BAND_WEIGHTS"]

#: the clamped cosine's band weights A_0, A_1, A_2 (Ramamoorthi and Hanrahan 2001, eq. 8)
SH_BAND_WEIGHTS = (math.pi, 2 * math.pi / 3, math.pi / 4)
_BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)
_C0 = 0.5 * math.sqrt(1 / math.pi)
_C1 = math.sqrt(3 / (4 * math.pi))
_C2 = 0.5 * math.sqrt(15 / math.pi)
_C20 = 0.25 * math.sqrt(5 / math.pi)
_C22 = 0.25 * math.sqrt(15 / math.pi)


def sh_basis(x, y, z, xp=jnp):
    """The 9 real spherical harmonics of bands 0-2 at unit directions (x, y, z): a list of 9 arrays [...]."""
    one = xp.ones_like(x)
    return [_C0 * one, _C1 * y, _C1 * z, _C1 * x, _C2 * x * y, _C2 * y * z, _C20 * (3 * z * z - 1), _C2 * x * z,
            _C22 * (x * x - y * y)]


def sh_radiance(sh, x, y, z):
    """The band-limited radiance ``sum_k sh_k Y_k(w)`` [..., 3] from unit directions (x, y, z) [...]."""
    return jnp.einsum("k...,kc->...c", jnp.stack(sh_basis(x, y, z)), sh)


def sh_weights(dtype, band_weights=None):
    """Each coefficient's weight float [9] of ``dtype``: ``A_l`` of its band, the clamped cosine's
    (:data:`SH_BAND_WEIGHTS`) or ``band_weights`` float [3] of another zonal lobe."""
    if band_weights is None:
        return jnp.asarray([SH_BAND_WEIGHTS[b] for b in _BAND], dtype)
    return jnp.asarray(band_weights, dtype)[np.asarray(_BAND)]


def sh_irradiance(sh, x, y, z, band_weights=None):
    """Irradiance ``E(n)`` [..., 3] at unit normals (x, y, z) [...] of the environment ``sh`` [9, 3].

    ``band_weights``: optional float [3], the band weights ``A_l = 2 pi int_0^1 k(c) P_l(c) dc`` of another zonal
    lobe ``k(n . w)`` than the clamped cosine (:data:`SH_BAND_WEIGHTS`; a coated diffuse lobe,
    :func:`jaxshade.lighting.coated_band_weights`): by the Funk-Hecke theorem ``int L(w) k(n . w) dw`` is then
    exact for an environment of bands 0-2, as the clamped cosine's is.
    """
    return sh_radiance(sh_weights(sh.dtype, band_weights)[:, None] * sh, x, y, z)


def project_function(radiance: Callable[[np.ndarray], np.ndarray], samples: int) -> np.ndarray:
    """Bands 0-2 coefficients float64 [9, 3] of ``radiance(w)`` (unit directions [K, 3] -> RGB [K, 3] or grey
    [K]) by quadrature on ``samples`` Fibonacci-sphere directions (equal areas ``4 pi / samples``)."""
    samples = int(samples)
    if samples < 9:
        raise SceneError(f"Environment.from_function needs at least 9 samples, got {samples}")
    w = fibonacci_directions(samples)
    L = np.asarray(radiance(w), np.float64)
    if L.shape == (samples,):
        L = np.repeat(L[:, None], 3, axis=1)
    if L.shape != (samples, 3) or not np.all(np.isfinite(L)):
        raise SceneError(f"the radiance function must return finite [K] or [K, 3] values for K = {samples} "
                         f"directions, got shape {L.shape}")
    Y = np.stack(sh_basis(w[:, 0], w[:, 1], w[:, 2], xp=np))  # [9, K]
    return Y @ L * (4 * math.pi / samples)


def constant_coefficients(radiance) -> np.ndarray:
    """Bands 0-2 coefficients float64 [9, 3] of a constant radiance (scalar or RGB [3])."""
    sh = np.zeros((9, 3))
    sh[0] = np.broadcast_to(np.asarray(radiance, np.float64), (3,)) * _C0 * 4 * math.pi  # L_00 = int c Y_00 dw
    return sh


def fibonacci_directions(count: int) -> np.ndarray:
    """``count`` near-uniform unit directions float64 [count, 3] (a Fibonacci lattice, equal areas; also the
    light-search directions of :mod:`fitting.params`)."""
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    phi = np.pi * (1 + 5 ** 0.5) * i
    rho = np.sqrt(1 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], -1)

"""Bilinear texture sampling.

Convention (the classic one): ``u`` runs along the texture's columns and
``v`` along its rows, ``x = u (w - 1)``, ``y = v (h - 1)``, so (0, 0) is the
center of texel ``texture[0, 0]`` and (1, 1) the center of ``texture[h-1, w-1]``.
Mesh files with the OpenGL convention (v up) are flipped on loading.

Wrap modes: ``"repeat"`` uses the fractional part of u and v; ``"clamp"``
clips them to [0, 1]. A uv with a NaN or infinite component (e.g. from a broken
file) samples at (0, 0), i.e. ``texture[0, 0]``: the result stays finite and so
do the gradients (0 with respect to that uv).
"""
from __future__ import annotations

import jax.numpy as jnp

from .errors import OptionError
from .types import TEXTURE_WRAPS

__all__ = ["sample_bilinear"]


def sample_bilinear(texture: jnp.ndarray, uv: jnp.ndarray, *, wrap: str = "repeat") -> jnp.ndarray:
    """Sample ``texture`` at ``uv`` with bilinear filtering.

    Args:
      texture: float [h, w, C].
      uv: float [..., 2].
      wrap: static, "repeat" or "clamp".
    Returns:
      float [..., C]. Differentiable in ``texture`` and ``uv``.
    """
    if wrap not in TEXTURE_WRAPS:
        raise OptionError(f"unknown texture wrap mode {wrap!r}: choose one of {TEXTURE_WRAPS}")
    h, w = texture.shape[0], texture.shape[1]
    # NaN shim: a NaN uv would propagate through floor() into the gather index. A sample with any non-finite
    # component goes to (0, 0) as a whole (not (0, v): regression test_nan_uv_texture_lookup), and it is replaced
    # before any arithmetic (even the dtype cast), so that jax_debug_nans sees no NaN produced here; the gradient
    # with respect to a non-finite uv is 0.
    uv = jnp.where(jnp.all(jnp.isfinite(uv), axis=-1, keepdims=True), uv, 0.0).astype(texture.dtype)
    uv = uv - jnp.floor(uv) if wrap == "repeat" else jnp.clip(uv, 0.0, 1.0)
    x = uv[..., 0] * (w - 1)
    y = uv[..., 1] * (h - 1)
    x0 = jnp.clip(jnp.floor(x), 0, max(w - 2, 0))
    y0 = jnp.clip(jnp.floor(y), 0, max(h - 2, 0))
    dx = (x - x0)[..., None]
    dy = (y - y0)[..., None]
    xi = x0.astype(jnp.int32)
    yi = y0.astype(jnp.int32)
    x1 = jnp.minimum(xi + 1, w - 1)
    y1 = jnp.minimum(yi + 1, h - 1)
    flat = texture.reshape(h * w, -1)
    c00 = flat[yi * w + xi]
    c10 = flat[yi * w + x1]
    c01 = flat[y1 * w + xi]
    c11 = flat[y1 * w + x1]
    return c00 * (1 - dx) * (1 - dy) + c10 * dx * (1 - dy) + c01 * (1 - dx) * dy + c11 * dx * dy

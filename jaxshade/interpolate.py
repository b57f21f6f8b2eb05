"""Barycentric attribute interpolation (the G-buffer stage)."""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["interpolate", "interpolate_corners"]


def interpolate_corners(corner_attr: jnp.ndarray, face_id: jnp.ndarray, bary: jnp.ndarray) -> jnp.ndarray:
    """Blend per-corner attributes with barycentrics.

    Args:
      corner_attr: float [F, 3, C] the attribute at each corner of each face.
      face_id: int32 [...] face per fragment (-1 reads face 0; mask it later).
      bary: float [..., 3] barycentrics w.r.t. that face.
    Returns:
      float [..., C].
    """
    g = corner_attr[jnp.maximum(face_id, 0)]  # [..., 3, C]
    b = bary.astype(g.dtype)
    # explicit sum, not einsum: a batched 1x3 @ 3xC dot is slow on CPU
    return b[..., 0, None] * g[..., 0, :] + b[..., 1, None] * g[..., 1, :] + b[..., 2, None] * g[..., 2, :]


def interpolate(attr: jnp.ndarray, faces: jnp.ndarray, face_id: jnp.ndarray, bary: jnp.ndarray) -> jnp.ndarray:
    """Interpolate a per-vertex attribute at fragments.

    Args:
      attr: float [V, C] per-vertex values (positions, normals, colors, lit colors, uvs...).
      faces: int32 [F, 3] vertex (or uv) index per corner.
      face_id: int32 [...]; bary: float [..., 3] (perspective-correct, from the rasterizer).
    Returns:
      float [..., C].
    """
    return interpolate_corners(attr[faces], face_id, bary)

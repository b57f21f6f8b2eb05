"""Barycentric attribute interpolation (the G-buffer stage)."""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["interpolate", "interpolate_corners", "interpolate_vertices", "fragment_vertices"]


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


def fragment_vertices(faces: jnp.ndarray, face_id: jnp.ndarray) -> jnp.ndarray:
    """int32 [..., 3]: the vertex indices of each fragment's face (face 0's for ``face_id == -1``)."""
    return faces[jnp.maximum(face_id, 0)]


def interpolate_vertices(attr: jnp.ndarray, corners: jnp.ndarray, bary: jnp.ndarray) -> jnp.ndarray:
    """Blend per-vertex attributes at fragments whose face vertices are known.

    Args:
      attr: float [V, C]; corners: int32 [..., 3] from :func:`fragment_vertices`;
      bary: float [..., 3].
    Returns:
      float [..., C].
    """
    b = bary.astype(attr.dtype)
    g = [attr[corners[..., k]] for k in range(3)]  # [..., C] each
    return b[..., 0, None] * g[0] + b[..., 1, None] * g[1] + b[..., 2, None] * g[2]


def interpolate(attr: jnp.ndarray, faces: jnp.ndarray, face_id: jnp.ndarray, bary: jnp.ndarray) -> jnp.ndarray:
    """Interpolate a per-vertex attribute at fragments.

    Args:
      attr: float [V, C] per-vertex values (positions, normals, colors, lit colors, uvs...).
      faces: int32 [F, 3] vertex (or uv) index per corner.
      face_id: int32 [...]; bary: float [..., 3] (perspective-correct, from the rasterizer).
    Returns:
      float [..., C].
    """
    return interpolate_vertices(attr, fragment_vertices(faces, face_id), bary)

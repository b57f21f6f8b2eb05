"""Near-plane clipping of triangles in camera space.

Rule (documented in docs/concepts.md): every triangle is clipped against the plane
``Z = camera.near``; the part in front is kept, the part behind is discarded.
A triangle with one vertex in front becomes one smaller triangle, one with two
vertices in front becomes a quad split into two triangles, one with no vertex
in front is dropped. So nothing behind the camera is ever drawn, no vertex is
ever projected with ``Z <= 0``, and no triangle wraps around.

Each face ``f`` yields two *raster triangles* with ids ``2 f`` and ``2 f + 1``
(the second is invalid unless the face was cut into a quad), so ordering by
raster id orders by face id (the depth tie-break). A raster triangle carries a
barycentric basis ``B`` [3, 3]: row j holds the barycentric coordinates of its
vertex j with respect to the parent face, so a point with barycentrics ``w``
in the raster triangle has barycentrics ``w @ B`` in the face.

Intersection points are computed from the vertex in front towards the vertex
behind, so two faces sharing a clipped edge get bit-identical points there
(no cracks along the near plane).
"""
from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..numerics import safe_div

__all__ = ["RasterTriangles", "clip_near", "no_clip"]


@pytree_dataclass
class RasterTriangles:
    """Triangles ready for rasterization, in camera space.

    Attributes:
      cam: float [T, 3, 3] camera-space vertices (Z >= near for valid ones).
      basis: float [T, 3, 3] barycentric basis relative to the parent face.
      valid: bool [T].
      parent: int32 [T] face id of each raster triangle.
    """

    cam: jnp.ndarray
    basis: jnp.ndarray
    valid: jnp.ndarray
    parent: jnp.ndarray


def no_clip(cam: jnp.ndarray, near: float) -> RasterTriangles:
    """One raster triangle per face; faces with any vertex behind ``near`` are dropped.

    Used when a plan has established that no face crosses the near plane.
    Args: cam: float [F, 3, 3].
    """
    F = cam.shape[0]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=cam.dtype), (F, 3, 3))
    valid = jnp.all(cam[..., 2] >= near, axis=-1)
    return RasterTriangles(cam=_safe_cam(cam, valid, near), basis=eye, valid=valid,
                           parent=jnp.arange(F, dtype=jnp.int32))


def _safe_cam(cam, valid, near):
    # NaN shim: invalid triangles are projected too (then masked); give them a
    # harmless depth so that no 1/Z is ever evaluated at Z <= 0.
    return cam.at[..., 2].set(jnp.where(valid[:, None], cam[..., 2], near))


def clip_near(cam: jnp.ndarray, near: float) -> RasterTriangles:
    """Clip faces against ``Z = near``; two raster triangles per face (ids 2f, 2f+1).

    Args:
      cam: float [F, 3, 3] camera-space vertices of each face.
      near: the near-plane depth.
    Returns:
      :class:`RasterTriangles` with T = 2F.
    """
    F = cam.shape[0]
    dt = cam.dtype
    z = cam[..., 2]
    inside = z >= near  # [F, 3]
    count = jnp.sum(inside, axis=-1)
    # Rotation k puts the "odd" vertex first: the single vertex in front
    # (count 1) or the single vertex behind (count 2).
    odd = jnp.where((count == 1)[:, None], inside, ~inside)
    k = jnp.argmax(odd, axis=-1)  # [F]
    idx = (k[:, None] + jnp.arange(3)[None, :]) % 3  # [F, 3]
    A, Bv, C = (jnp.take_along_axis(cam, idx[:, j, None, None], axis=1)[:, 0] for j in range(3))
    eye3 = jnp.eye(3, dtype=dt)
    eA, eB, eC = (eye3[idx[:, j]] for j in range(3))  # one-hot barycentrics [F, 3]

    def cut(P, Q, eP, eQ):
        """Point on segment P (in front) -> Q (behind) where Z = near, and its barycentrics."""
        t = safe_div(near - P[:, 2], Q[:, 2] - P[:, 2])[:, None]
        return P + t * (Q - P), eP + t * (eQ - eP)

    # count == 1: A in front -> (A, AB cut, AC cut); winding kept.
    pab, bab = cut(A, Bv, eA, eB)
    pac, bac = cut(A, C, eA, eC)
    # count == 2: A behind -> quad (BA cut, B, C, CA cut) -> (BA, B, C), (BA, C, CA).
    pba, bba = cut(Bv, A, eB, eA)
    pca, bca = cut(C, A, eC, eA)

    one = (count == 1)[:, None, None]
    three = (count == 3)[:, None, None]
    stack = lambda *vs: jnp.stack(vs, axis=1)  # noqa: E731
    id_b = jnp.broadcast_to(eye3, (F, 3, 3))
    tri0 = jnp.where(three, cam, jnp.where(one, stack(A, pab, pac), stack(pba, Bv, C)))
    bas0 = jnp.where(three, id_b, jnp.where(one, stack(eA, bab, bac), stack(bba, eB, eC)))
    tri1 = stack(pba, C, pca)
    bas1 = stack(bba, eC, bca)
    valid0 = count >= 1
    valid1 = count == 2
    cam_r = jnp.stack([tri0, tri1], axis=1).reshape(2 * F, 3, 3)
    basis = jnp.stack([bas0, bas1], axis=1).reshape(2 * F, 3, 3)
    valid = jnp.stack([valid0, valid1], axis=1).reshape(2 * F)
    parent = jnp.repeat(jnp.arange(F, dtype=jnp.int32), 2)
    return RasterTriangles(cam=_safe_cam(cam_r, valid, near), basis=basis, valid=valid, parent=parent)

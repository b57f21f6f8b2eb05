"""Camera transforms: world -> camera -> image plane -> pixels.

See :mod:`jaxshade.types` for the conventions (camera x right, y down, z
forward; pixel centers at half-integers, row 0 at the top).
"""
from __future__ import annotations

import jax.numpy as jnp

from .conventions import look_at
from .types import Camera

__all__ = ["look_at", "world_to_camera", "project", "to_pixels", "camera_to_pixels"]


def world_to_camera(points: jnp.ndarray, camera: Camera) -> jnp.ndarray:
    """Camera-space coordinates (X right, Y down, Z = depth along the optical axis).

    Args:
      points: float [..., 3] world positions.
    Returns:
      float [..., 3].
    """
    R, t = look_at(camera.eye, camera.target, camera.up)
    return points @ R.T + t


def project(points_cam: jnp.ndarray, focal: jnp.ndarray, *, distortion: jnp.ndarray | None = None) -> jnp.ndarray:
    """Pinhole projection onto the image plane: ``focal * (X/Z, Y/Z)``, radially distorted if asked.

    With ``distortion = (k1, k2)`` (OpenCV's radial model) the normalized coordinates
    ``(x, y) = (X/Z, Y/Z)`` become ``(x, y) (1 + k1 r^2 + k2 r^4)``, ``r^2 = x^2 + y^2``, before the
    focal scaling. None (the default) traces none of it.

    The caller guarantees Z > 0 (the rasterizers clip at ``camera.near``
    before projecting), so no guard is needed here.

    Args:
      points_cam: float [..., 3] with Z > 0.
      focal: float []; distortion: optional float [2] (k1, k2).
    Returns:
      float [..., 2] image-plane coordinates (sensor units, origin on the axis).
    """
    if distortion is None:
        return focal * points_cam[..., :2] / points_cam[..., 2:3]
    xy = points_cam[..., :2] / points_cam[..., 2:3]
    k = distortion.astype(xy.dtype)
    r2 = jnp.sum(xy * xy, axis=-1, keepdims=True)
    return focal * xy * (1 + r2 * (k[0] + k[1] * r2))


def to_pixels(points_img: jnp.ndarray, camera: Camera) -> jnp.ndarray:
    """Image-plane coordinates to continuous pixel coordinates (column x, row y).

    The H x W plane maps onto [0, N] x [0, M], the optical axis ``camera.principal``
    (sensor units, x right, y down) from the plane's center, so the axis lands on
    ``(camera.cx, camera.cy)``; pixel (i, j) has its center at (x, y) = (j + 0.5, i + 0.5).

    Args:
      points_img: float [..., 2].
    Returns:
      float [..., 2]: (x = column coordinate, y = row coordinate).
    """
    M, N = camera.resolution
    H, W = camera.sensor[0], camera.sensor[1]
    scale = jnp.stack([N / W, M / H]).astype(points_img.dtype)
    offset = (jnp.stack([W / 2, H / 2]) + camera.principal).astype(points_img.dtype)
    return (points_img + offset) * scale


def camera_to_pixels(points_cam: jnp.ndarray, camera: Camera) -> jnp.ndarray:
    """``to_pixels(project(points_cam))`` with the camera's distortion. float [..., 3] (Z > 0) -> float [..., 2]."""
    return to_pixels(project(points_cam, camera.focal.astype(points_cam.dtype), distortion=camera.distortion), camera)

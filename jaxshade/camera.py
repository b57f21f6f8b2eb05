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


def project(points_cam: jnp.ndarray, focal: jnp.ndarray) -> jnp.ndarray:
    """Pinhole projection onto the image plane: ``focal * (X/Z, Y/Z)``.

    The caller guarantees Z > 0 (the rasterizers clip at ``camera.near``
    before projecting), so no guard is needed here.

    Args:
      points_cam: float [..., 3] with Z > 0.
    Returns:
      float [..., 2] image-plane coordinates (sensor units, origin on the axis).
    """
    return focal * points_cam[..., :2] / points_cam[..., 2:3]


def to_pixels(points_img: jnp.ndarray, camera: Camera) -> jnp.ndarray:
    """Image-plane coordinates to continuous pixel coordinates (column x, row y).

    The H x W plane centered on the axis maps onto [0, N] x [0, M]; pixel
    (i, j) has its center at (x, y) = (j + 0.5, i + 0.5).

    Args:
      points_img: float [..., 2].
    Returns:
      float [..., 2]: (x = column coordinate, y = row coordinate).
    """
    M, N = camera.resolution
    H, W = camera.sensor[0], camera.sensor[1]
    scale = jnp.stack([N / W, M / H]).astype(points_img.dtype)
    offset = jnp.stack([W / 2, H / 2]).astype(points_img.dtype)
    return (points_img + offset) * scale


def camera_to_pixels(points_cam: jnp.ndarray, camera: Camera) -> jnp.ndarray:
    """``to_pixels(project(points_cam))``. float [..., 3] (Z > 0) -> float [..., 2]."""
    return to_pixels(project(points_cam, camera.focal.astype(points_cam.dtype)), camera)

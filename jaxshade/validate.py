"""Value checks on concrete scenes, run by ``render`` before any work.

Shape and dtype checks happen in the constructors (:mod:`jaxshade.types`) and
also apply to traced values. The checks here need concrete data: JAX clamps
out-of-range indices silently and propagates NaN silently, so both are caught
here, with a message naming the input. Under ``jit`` the values are tracers
and these checks are skipped: validate the initial scene once outside.
"""
from __future__ import annotations

import numpy as np

from . import conventions as C
from .errors import SceneError
from .raster.common import concrete
from .types import Scene

__all__ = ["validate_scene"]


def _finite(name, x):
    x = np.asarray(x)
    if x.size and not np.all(np.isfinite(x)):
        bad = np.argwhere(~np.isfinite(x))
        raise SceneError(f"{name} contains NaN or Inf (first at index {tuple(int(i) for i in bad[0])})")


def _indices(name, idx, n, what):
    idx = np.asarray(idx)
    if idx.size == 0:
        return
    lo, hi = int(idx.min()), int(idx.max())
    if lo < 0 or hi >= n:
        k = int(np.argmax((idx < 0) | (idx >= n)))
        row = k // idx.shape[-1]
        raise SceneError(f"{name} has index {idx.reshape(-1)[k]} out of range [0, {n}) for {what} "
                         f"(row {row}); indices are 0-based")


def validate_geometry(mesh, camera) -> None:
    """The mesh and camera checks of :func:`validate_scene` (for the ``rasterize`` stage)."""
    m, c = concrete((mesh, camera))
    _check_mesh(m)
    _check_camera(c)


def _check_mesh(m):
    _finite("Mesh.verts", m.verts)
    _indices("Mesh.faces", m.faces, m.verts.shape[-2], f"{m.verts.shape[-2]} vertices")
    if m.colors is not None:
        _finite("Mesh.colors", m.colors)
    if m.uvs is not None:
        _indices("Mesh.face_uvs", m.face_uvs, m.uvs.shape[-2], f"{m.uvs.shape[-2]} uvs")
    if m.texture is not None:
        _finite("Mesh.texture", m.texture)


def _check_camera(c):
    for name in ("eye", "target", "up", "focal", "sensor", "principal"):
        _finite(f"Camera.{name}", getattr(c, name))
    if float(np.asarray(c.focal)) <= 0:
        raise SceneError(f"Camera.focal must be positive, got {float(c.focal)}")
    if np.any(np.asarray(c.sensor) <= 0):
        raise SceneError(f"Camera.sensor (H, W) must be positive, got {tuple(np.asarray(c.sensor))}")
    cx, cy = C.pixel_principal(np.asarray(c.principal, np.float64), np.asarray(c.sensor, np.float64), c.resolution)
    C.check_principal_point(cx, cy, c.resolution, "Camera.principal")
    if c.distortion is not None:
        _finite("Camera.distortion", c.distortion)
        _check_distortion(c)
    fwd = np.asarray(c.target, np.float64) - np.asarray(c.eye, np.float64)
    if np.linalg.norm(fwd) == 0:
        raise SceneError("Camera.eye and Camera.target coincide: the viewing direction is undefined")
    if np.linalg.norm(np.cross(fwd, np.asarray(c.up, np.float64))) <= 1e-12 * np.linalg.norm(fwd) * max(
            np.linalg.norm(c.up), 1e-300):
        raise SceneError("Camera.up is parallel to the viewing direction (or zero): the camera roll is undefined")


def _check_distortion(c):
    """The radial map ``r -> r (1 + k1 r^2 + k2 r^4)`` must increase until it reaches the image's farthest corner
    (normalized distorted radius): else the image folds over itself (a strong negative k1)."""
    k1, k2 = (float(k) for k in np.asarray(c.distortion, np.float64))
    M, N = c.resolution
    sensor = np.asarray(c.sensor, np.float64)
    fx, fy = C.pixel_focals(float(np.asarray(c.focal)), sensor, c.resolution)
    cx, cy = C.pixel_principal(np.asarray(c.principal, np.float64), sensor, c.resolution)
    corner = max(np.hypot((u - cx) / fx, (v - cy) / fy) for u in (0, N) for v in (0, M))
    r = np.linspace(0.0, 4.0 * corner, 4097)
    slope = 1 + 3 * k1 * r ** 2 + 5 * k2 * r ** 4
    reached = np.nonzero(r * (1 + k1 * r ** 2 + k2 * r ** 4) >= corner)[0]
    if len(reached) == 0 or np.any(slope[: reached[0] + 1] <= 0):
        raise SceneError(f"Camera.distortion (k1, k2) = ({k1:g}, {k2:g}) folds the image: the radial map "
                         "r (1 + k1 r^2 + k2 r^4) stops increasing before it reaches the image's corner "
                         f"(normalized radius {corner:.3g}); such a lens cannot be drawn by moving vertices")


def validate_scene(scene: Scene) -> bool:
    """Raise :class:`SceneError` if a concrete scene holds invalid values.

    Returns:
      True if the scene was checked, False if it holds tracers (nothing checked).
    """
    s = concrete(scene)
    if s is None:
        return False
    _check_mesh(s.mesh)
    _check_camera(s.camera)
    _finite("PointLights.positions", s.lights.positions)
    _finite("PointLights.intensities", s.lights.intensities)
    if np.any(np.asarray(s.lights.intensities) < 0):
        raise SceneError("PointLights.intensities must be non-negative")
    if s.lights.attenuation is not None:
        _finite("PointLights.attenuation", s.lights.attenuation)
    if s.directional is not None:
        _finite("DirectionalLights.intensities", s.directional.intensities)
        if np.any(np.asarray(s.directional.intensities) < 0):
            raise SceneError("DirectionalLights.intensities must be non-negative")
    if s.environment is not None:
        _finite("Environment.sh", s.environment.sh)
    for name in ("ka", "kd", "ks", "n"):
        v = getattr(s.material, name)
        _finite(f"Material.{name}", v)
        if np.any(np.asarray(v) < 0):
            raise SceneError(f"Material.{name} must be non-negative, got {np.asarray(v)}")
    if float(np.asarray(s.material.n)) <= 0:
        raise SceneError(f"Material.n (shininess) must be positive, got {float(s.material.n)}")
    _finite("Scene.ambient", s.ambient)
    _finite("Scene.background", s.background)
    return True

"""Camera conventions: jaxshade's look-at camera to and from matrices, OpenCV, OpenGL and PyTorch3D.

jaxshade's camera (see :mod:`jaxshade.types`): the camera frame has x right,
y down, z forward; ``X_cam = R @ X_world + t`` (column vectors, rows of R are
the camera axes in world coordinates, det R = +1); a camera point lands on
the continuous pixel coordinates

    u = fx X / Z + cx,   v = fy Y / Z + cy

(u along columns, v along rows, (0, 0) the top-left corner of the image, pixel
(i, j) centered at (j + 0.5, i + 0.5)), with ``fx = focal N / W``,
``fy = focal M / H`` for the sensor (H, W) and resolution (M, N), and the
principal point ``cx = N / 2 + px N / W``, ``cy = M / 2 + py M / H`` for the
camera's ``principal = (px, py)`` (the principal point's offset from the
sensor center, in sensor units, x right and y down; (0, 0): the image center).
So:

* the principal point may be anywhere inside the image (``0 <= cx <= N``,
  ``0 <= cy <= M``); outside it raises :class:`SceneError`. Skew cannot be
  represented (:class:`SceneError`);
* fx and fy may differ (non-square pixels): the sensor's aspect ratio then
  differs from the resolution's. Cameras built here have ``focal = fy`` and
  sensor ``(M, N fy / fx)``: sensor units are (vertical) pixels, and
  ``principal = ((cx - N / 2) fy / fx, cy - M / 2)``;
* a K matrix uses the same pixel coordinates: a centered camera has
  ``cx = N / 2``. **OpenCV**'s K puts pixel centers at integers (a centered
  camera has ``cx = (N - 1) / 2``): ``cx = cx_opencv + 0.5`` and
  ``cy = cy_opencv + 0.5`` (:func:`from_opencv_intrinsics`); OpenCV's radial
  distortion ``x_d = x (1 + k1 r^2 + k2 r^4)`` on the normalized coordinates
  ``x = X / Z``, ``y = Y / Z`` (``r^2 = x^2 + y^2``) is the camera's
  ``distortion = (k1, k2)``; tangential (p1, p2) and higher-order (k3, ...)
  coefficients must be zero.

From (R, t) the look-at form is ``eye = -R^T t``, ``target = eye + s R[2]``
(any s > 0; s = max(1, |eye|_inf) keeps the rounding of ``target - eye`` at a
few ulps) and ``up = -R[1]`` (minus the camera's y axis, which points down), and
:func:`look_at` of them gives R back to float rounding (tested).

Other conventions, converted here exactly:

* **OpenGL** (column vectors, ``clip = proj @ view @ [X, 1]``, matrices as the
  OpenGL documentation writes them; a buffer read from ``glGetFloatv`` is the
  transpose): the eye frame has x right, y up, z backward (the camera looks
  down -z), so ``view[:3] = diag(1, -1, -1) @ [R | t]``; ``proj`` is the
  perspective frustum ``[[2 fx/N, 0, 1 - 2 cx/N, 0], [0, 2 fy/M, 2 cy/M - 1, 0],
  [0, 0, -(f+n)/(f-n), -2fn/(f-n)], [0, 0, -1, 0]]`` (``glFrustum``'s
  ``(r + l)/(r - l)`` and ``(t + b)/(t - b)`` in the third column: zero for a
  symmetric frustum); NDC y points up, so ``u = (x_ndc + 1) N / 2`` and
  ``v = (1 - y_ndc) M / 2``.
* **PyTorch3D** (row vectors, ``X_view = X_world @ R + T``; view frame x left,
  y up, z forward): ``R_p3d = R^T diag(-1, -1, 1)``, ``T_p3d = diag(-1, -1, 1) t``.
  Its NDC spans [-1, 1] along the shorter image side, so with
  ``s = min(M, N) / 2`` an NDC focal length f is ``s f`` pixels;
  ``FoVPerspectiveCameras(fov, aspect_ratio)`` has NDC focals
  ``(1 / (tan(fov/2) aspect_ratio), 1 / tan(fov/2))`` -- its fov spans the
  shorter image side, its principal point is the center;
  ``PerspectiveCameras(focal_length, principal_point)`` has them in NDC
  (``in_ndc=True``: ``principal_point = ((N/2 - cx) / s, (M/2 - cy) / s)``,
  x left and y up) or in pixels (``in_ndc=False``: ``principal_point = (cx, cy)``).

Value checks (rotation, principal point inside the image, frustum shape) run on
concrete inputs; traced inputs are converted unchecked (and differentiably).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .errors import SceneError
from .numerics import safe_normalize

__all__ = ["look_at", "frame_from_rt", "pixel_focals", "pixel_principal", "sensor_principal", "intrinsic_matrix",
           "to_opengl", "from_opengl", "to_pytorch3d", "from_pytorch3d", "from_opencv_intrinsics",
           "to_opencv_intrinsics", "opencv_distortion", "check_rotation", "check_principal_point", "check_intrinsics",
           "matrix_arg", "OPENCV_SHIFT"]

#: camera frame -> OpenGL eye frame (y up, z backward)
GL_FLIP = (1.0, -1.0, -1.0)
#: camera frame -> PyTorch3D view frame (x left, y up)
P3D_FLIP = (-1.0, -1.0, 1.0)
#: jaxshade's continuous pixel coordinates minus OpenCV's (whose pixel centers are at integers)
OPENCV_SHIFT = 0.5


def look_at(eye: jnp.ndarray, target: jnp.ndarray, up: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """World-to-camera rotation and translation of a look-at camera.

    ``X_cam = R @ X_world + t``. Rows of R are the camera axes in world
    coordinates: x (right) = normalize(forward x up), y (down) = forward x x,
    z (forward) = normalize(target - eye). R is proper (det +1).

    Args:
      eye, target, up: float [3].
    Returns:
      R: float [3, 3]; t: float [3].
    """
    z = safe_normalize(target - eye)
    x = safe_normalize(jnp.cross(z, up))
    y = jnp.cross(z, x)
    R = jnp.stack([x, y, z])
    return R, -R @ eye


def _concrete(x):
    """NumPy float64 copy of ``x``, or None when it is traced."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x, np.float64)


def matrix_arg(x, shape, name) -> jnp.ndarray:
    """A float JAX array of ``shape`` (a leading batch axis of one is dropped)."""
    a = jnp.asarray(x)
    if a.ndim == len(shape) + 1 and a.shape[0] == 1:
        a = a[0]
    if a.shape != shape:
        raise SceneError(f"{name} must have shape {list(shape)}, got {tuple(a.shape)}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    return a


def check_rotation(R, name: str = "R", tol: float = 1e-4) -> None:
    """Raise :class:`SceneError` unless a concrete R [3, 3] is a proper rotation (to ``tol``)."""
    r = _concrete(R)
    if r is None:
        return
    if not np.all(np.isfinite(r)):
        raise SceneError(f"{name} contains NaN or Inf")
    err = float(np.max(np.abs(r @ r.T - np.eye(3))))
    if err > tol:
        raise SceneError(f"{name} is not a rotation: R R^T differs from the identity by {err:.2e} (scale or shear?)")
    if np.linalg.det(r) < 0:
        raise SceneError(f"{name} has determinant -1: a reflection, not a rotation (is the convention's handedness "
                         "right? jaxshade's camera frame is x right, y down, z forward)")


def check_principal_point(cx, cy, resolution, what: str) -> None:
    """Raise :class:`SceneError` unless concrete (cx, cy) (pixels) lies inside the image, [0, N] x [0, M]."""
    if isinstance(cx, jax.core.Tracer) or isinstance(cy, jax.core.Tracer):
        return
    c = np.array([np.asarray(cx, np.float64), np.asarray(cy, np.float64)])  # on the host: no device program
    M, N = resolution
    if not np.all(np.isfinite(c)):
        raise SceneError(f"{what}: the principal point ({c[0]:g}, {c[1]:g}) is not finite")
    if not (0 <= c[0] <= N and 0 <= c[1] <= M):
        raise SceneError(
            f"{what}: the principal point is at pixel ({c[0]:g}, {c[1]:g}), outside the {M} x {N} image "
            f"([0, {N}] x [0, {M}] in jaxshade's pixel coordinates, pixel (i, j) centered at (j + 0.5, i + 0.5)); "
            "a calibrated camera's principal point lies inside its image: check the units (pixels, not NDC or "
            "normalized), the image size (M rows, N columns) and the order (cx along columns)")


def _check_positive(x, name):
    v = _concrete(x)
    if v is not None and not np.all(v > 0):
        raise SceneError(f"{name} must be positive, got {v}")


def frame_from_rt(R, t) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The look-at form (eye, target, up) of a world-to-camera R [3, 3] (proper rotation) and t [3].

    ``eye = -R^T t``, ``target = eye + s R[2]`` with ``s = max(1, |eye|_inf)``, ``up = -R[1]``.
    """
    eye = -(R.T @ t)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(eye)))
    return eye, eye + scale * R[2], -R[1]


def pixel_focals(focal, sensor, resolution) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(fx, fy) in pixels of a camera: ``focal N / W`` and ``focal M / H``."""
    M, N = resolution
    return focal * N / sensor[1], focal * M / sensor[0]


def pixel_principal(principal, sensor, resolution) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(cx, cy) in pixels of a camera's principal-point offset ``principal`` float [2] (sensor units):
    ``N / 2 + px N / W`` and ``M / 2 + py M / H``."""
    M, N = resolution
    return N / 2 + principal[0] * N / sensor[1], M / 2 + principal[1] * M / sensor[0]


def sensor_principal(cx, cy, fx, fy, resolution) -> jnp.ndarray:
    """The inverse of :func:`pixel_principal` for the sensor of cameras built here, ``(M, N fy / fx)``:
    float [2] ``((cx - N / 2) fy / fx, cy - M / 2)``."""
    M, N = resolution
    return jnp.stack([(cx - N / 2) * fy / fx, cy - M / 2])


def intrinsic_matrix(fx, fy, cx, cy) -> jnp.ndarray:
    """K [3, 3] = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (continuous pixel coordinates)."""
    z = jnp.zeros_like(fx)
    one = jnp.ones_like(fx)
    return jnp.stack([jnp.stack([fx, z, z + cx]), jnp.stack([z, fy, z + cy]), jnp.stack([z, z, one])])


def _opencv_shift(K, sign: float) -> jnp.ndarray:
    return K.at[:2, 2].add(sign * OPENCV_SHIFT)


def from_opencv_intrinsics(K) -> jnp.ndarray:
    """jaxshade's K [3, 3] of an OpenCV K [3, 3] (pixel centers at integers): cx, cy + :data:`OPENCV_SHIFT`."""
    return _opencv_shift(K, 1.0)


def to_opencv_intrinsics(K) -> jnp.ndarray:
    """OpenCV's K [3, 3] of jaxshade's: cx, cy - :data:`OPENCV_SHIFT`."""
    return _opencv_shift(K, -1.0)


def opencv_distortion(dist, dtype) -> jnp.ndarray | None:
    """(k1, k2) float [2] of OpenCV's ``distCoeffs`` (k1, k2[, p1, p2[, k3[, k4, k5, k6[, ...]]]]), or None.

    None (or all zero) is no distortion: the camera then traces none. Tangential (p1, p2) and higher-order
    terms cannot be represented: nonzero ones raise :class:`SceneError`.
    """
    if dist is None:
        return None
    d = jnp.asarray(dist, dtype).reshape(-1)
    if d.shape[0] < 2:
        raise SceneError(f"OpenCV distCoeffs must hold at least (k1, k2), got shape {tuple(np.shape(dist))}")
    c = _concrete(d)
    if c is not None:
        if not np.all(np.isfinite(c)):
            raise SceneError(f"OpenCV distCoeffs contains NaN or Inf: {c.tolist()}")
        if np.any(c[2:] != 0):
            raise SceneError(f"OpenCV distCoeffs {c.tolist()}: only radial k1, k2 are supported; tangential "
                             "(p1, p2) and higher-order (k3, ...) coefficients must be zero")
        if np.all(c[:2] == 0):
            return None
    return d[:2]


def check_intrinsics(K, resolution) -> None:
    """A concrete K [3, 3] must be a pinhole matrix without skew, positive focals, principal point in the image."""
    k = _concrete(K)
    if k is None:
        return
    scale = max(abs(k[0, 0]), abs(k[1, 1]), 1.0)
    if abs(k[0, 1]) > 1e-6 * scale or abs(k[1, 0]) > 1e-6 * scale or np.max(np.abs(k[2] - (0, 0, 1))) > 1e-6:
        raise SceneError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew: jaxshade's pixels are "
                         f"rectangular), got {k.tolist()}")
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise SceneError(f"K's focal lengths fx, fy must be positive, got {k[0, 0]:g}, {k[1, 1]:g}")
    check_principal_point(k[0, 2], k[1, 2], resolution, "K")


def _diag(v, dtype):
    return jnp.diag(jnp.asarray(v, dtype))


def to_opengl(R, t, fx, fy, cx, cy, resolution, *, near: float, far: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(view [4, 4], proj [4, 4]) of a camera given by R, t, pixel focals and principal point (see the module
    docstring)."""
    if not (0 < near < far):
        raise SceneError(f"need 0 < near < far, got near={near}, far={far}")
    M, N = resolution
    dt = R.dtype
    F = _diag(GL_FLIP, dt)
    view = jnp.zeros((4, 4), dt).at[:3, :3].set(F @ R).at[:3, 3].set(F @ t).at[3, 3].set(1.0)
    proj = (jnp.zeros((4, 4), dt).at[0, 0].set(2 * fx / N).at[1, 1].set(2 * fy / M)
            .at[0, 2].set(1 - 2 * cx / N).at[1, 2].set(2 * cy / M - 1)
            .at[2, 2].set(-(far + near) / (far - near)).at[2, 3].set(-2 * far * near / (far - near))
            .at[3, 2].set(-1.0))
    return view, proj


def from_opengl(view, proj, resolution):
    """(R, t, fx, fy, cx, cy, near) of an OpenGL view [4, 4] and perspective proj [4, 4] (off-center frusta too)."""
    view = matrix_arg(view, (4, 4), "the OpenGL view matrix")
    proj = matrix_arg(proj, (4, 4), "the OpenGL projection matrix")
    v, p = _concrete(view), _concrete(proj)
    if v is not None and np.max(np.abs(v[3] - (0, 0, 0, 1))) > 1e-6:
        raise SceneError(f"the OpenGL view matrix's last row must be (0, 0, 0, 1), got {v[3].tolist()}")
    if p is not None:
        if np.max(np.abs(p[3] - (0, 0, -1, 0))) > 1e-6:
            raise SceneError(f"the OpenGL projection must be a perspective one with last row (0, 0, -1, 0) "
                             f"(column-vector convention; transpose a row-major buffer), got {p[3].tolist()}")
        scale = max(abs(p[0, 0]), abs(p[1, 1]), 1.0)
        if max(abs(p[0, 1]), abs(p[1, 0]), abs(p[0, 3]), abs(p[1, 3]), abs(p[2, 0]), abs(p[2, 1])) > 1e-6 * scale:
            raise SceneError(f"the OpenGL projection has unexpected nonzero entries: {p.tolist()}")
    F = _diag(GL_FLIP, view.dtype)
    R, t = F @ view[:3, :3], F @ view[:3, 3]
    check_rotation(R, "the OpenGL view matrix's rotation")
    M, N = resolution
    fx, fy = proj[0, 0] * N / 2, proj[1, 1] * M / 2
    cx, cy = (1 - proj[0, 2]) * N / 2, (1 + proj[1, 2]) * M / 2
    _check_positive(jnp.stack([fx, fy]), "the OpenGL projection's proj[0, 0] and proj[1, 1]")
    check_principal_point(cx, cy, resolution, "the OpenGL frustum (proj[0, 2], proj[1, 2])")
    near = None
    if p is not None:
        near = p[2, 3] / (p[2, 2] - 1.0)
        far = p[2, 3] / (p[2, 2] + 1.0)
        if not (0 < near < far):
            raise SceneError(f"the OpenGL projection's clip planes are not 0 < near < far: near={near:g}, far={far:g}")
    return R, t, fx, fy, cx, cy, near


def to_pytorch3d(R, t, fx, fy, cx, cy, resolution, *, in_ndc: bool = True) -> dict:
    """PyTorch3D ``PerspectiveCameras`` arguments of a camera (see :meth:`jaxshade.Camera.as_pytorch3d`)."""
    M, N = resolution
    G = _diag(P3D_FLIP, R.dtype)
    if in_ndc:
        s = min(M, N) / 2
        focal, pp = jnp.stack([fx / s, fy / s]), jnp.stack([(N / 2 - cx) / s, (M / 2 - cy) / s])
    else:
        focal, pp = jnp.stack([fx, fy]), jnp.stack([cx, cy])
    return {"R": R.T @ G, "T": G @ t, "focal_length": focal, "principal_point": pp, "image_size": (M, N),
            "in_ndc": bool(in_ndc)}


def from_pytorch3d(R, T, resolution, *, fov=None, focal_length=None, principal_point=None, in_ndc: bool = True,
                   aspect_ratio=1.0, degrees: bool = True):
    """(R, t, fx, fy, cx, cy) of a PyTorch3D camera (see :meth:`jaxshade.Camera.from_pytorch3d`)."""
    R = matrix_arg(R, (3, 3), "PyTorch3D's R")
    T = matrix_arg(T, (3,), "PyTorch3D's T").astype(R.dtype)
    check_rotation(R, "PyTorch3D's R")
    G = _diag(P3D_FLIP, R.dtype)
    M, N = resolution
    s = min(M, N) / 2
    cx, cy = jnp.asarray(N / 2, R.dtype), jnp.asarray(M / 2, R.dtype)
    if (fov is None) == (focal_length is None):
        raise SceneError("give exactly one of fov (FoVPerspectiveCameras) and focal_length (PerspectiveCameras)")
    if fov is not None:
        if principal_point is not None:
            raise SceneError("principal_point belongs to PerspectiveCameras (focal_length=), not to a fov camera")
        half = jnp.asarray(fov, R.dtype) * (math.pi / 360 if degrees else 0.5)
        _check_positive(half, "fov")
        fy = s / jnp.tan(half)
        fx = fy / jnp.asarray(aspect_ratio, R.dtype)
    else:
        f = jnp.broadcast_to(jnp.asarray(focal_length, R.dtype).reshape(-1), (2,))
        fx, fy = (f[0] * s, f[1] * s) if in_ndc else (f[0], f[1])
        if principal_point is not None:
            pp = jnp.asarray(principal_point, R.dtype).reshape(-1)
            if pp.shape != (2,):
                raise SceneError(f"principal_point must be (px, py), got shape {tuple(pp.shape)}")
            # in NDC (x left, y up): pixel u = N/2 - s px; in screen space it is the pixel position itself
            cx, cy = (N / 2 - s * pp[0], M / 2 - s * pp[1]) if in_ndc else (pp[0], pp[1])
            check_principal_point(cx, cy, resolution, "PyTorch3D's principal_point" + (" (NDC)" if in_ndc else ""))
    _check_positive(jnp.stack([fx, fy]), "the PyTorch3D focal lengths")
    return G @ R.T, G @ T, fx, fy, cx, cy

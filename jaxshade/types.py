"""Scene types: immutable pytrees with static configuration kept static.

Conventions (fixed for the whole project):

* World space is right-handed. The camera frame has x to the right, y down and
  z forward (the viewing direction); its rotation is proper (det +1).
* A point at camera coordinates (X, Y, Z) lands on the image plane at
  ``(focal x, focal y)``, ``(x, y) = (X / Z, Y / Z)`` (times ``1 + k1 r^2 + k2 r^4``,
  ``r^2 = x^2 + y^2``, for a camera with radial ``distortion``); the H x W
  plane's center is offset from the optical axis by the camera's ``principal``
  point offset (default (0, 0): centered); pixel (row i, column j) covers
  ``[j, j+1] x [i, i+1]`` in pixel units with its center at ``(j + 0.5, i + 0.5)``;
  ``image[i, j]``, row 0 at the top.
* Images are float arrays [M, N, 3] in [0, 1].
* Arrays are leaves (traced, differentiable, batchable with ``vmap``); options
  that decide shapes or code paths (resolution, texture wrap mode, near plane)
  are static (hashable, part of the jit key).

Constructors convert array-likes to JAX arrays and check shapes and dtypes
(static properties, so the checks also run on tracers). Value checks that need
concrete data (NaN, index ranges) live in :mod:`jaxshade.validate`, which
``render`` calls before any work whenever the inputs are concrete.
"""
from __future__ import annotations

import sys
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import conventions as C
from . import environment as ENV
from ._pytree import pytree_dataclass
from .errors import OptionError, SceneError

__all__ = ["Mesh", "Camera", "PointLights", "DirectionalLights", "Environment", "Coating", "Material", "Scene",
           "TEXTURE_WRAPS", "FALLOFFS", "SPECULAR_LOBES"]

TEXTURE_WRAPS = ("repeat", "clamp")


def _host_to_device(a: np.ndarray) -> jnp.ndarray:
    """A NumPy array on JAX's default device, in JAX's canonical dtype (float64 -> float32 unless x64 is on).

    ``jax.device_put`` compiles nothing; ``jnp.asarray`` of host data compiles a small copy program per shape
    and dtype (~15 ms each: the cat scene's construction compiled seven of them).
    """
    return jax.device_put(a.astype(jax.dtypes.canonicalize_dtype(a.dtype), copy=False))


def _float_array(x: Any, name: str) -> jnp.ndarray:
    """Convert to a floating JAX array; integers become the default float dtype."""
    if x is None:
        raise SceneError(f"{name} is required")
    if isinstance(x, jax.Array):  # device arrays and tracers
        a = x
    elif isinstance(x, (int, float)) and not isinstance(x, bool):
        return jax.device_put(float(x))  # a weakly typed scalar, as jnp.asarray(float) gives
    else:
        try:
            a = np.asarray(x)
        except jax.errors.TracerArrayConversionError:  # a sequence holding traced values
            a = jnp.asarray(x)
        except (TypeError, ValueError) as e:
            raise SceneError(f"{name} could not be converted to an array: {e}") from None
        if a.dtype.kind in ("U", "S"):
            raise SceneError(f"{name} must be numeric, got strings (dtype {a.dtype})")
    if a.dtype == np.bool_ or not (jnp.issubdtype(a.dtype, jnp.floating) or jnp.issubdtype(a.dtype, jnp.integer)):
        raise SceneError(f"{name} must be numeric, got dtype {a.dtype}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        a = a.astype(jnp.result_type(float))
    return _host_to_device(a) if isinstance(a, np.ndarray) else a


def _int_array(x: Any, name: str) -> jnp.ndarray:
    a = np.asarray(x) if not isinstance(x, jax.Array) else x
    if not jnp.issubdtype(a.dtype, jnp.integer):
        if jnp.issubdtype(a.dtype, jnp.floating) and not isinstance(a, jax.core.Tracer):
            an = np.asarray(a)
            if an.size and not np.all(np.isfinite(an) & (an == np.round(an))):
                raise SceneError(f"{name} must hold integer indices, got non-integral values of dtype {a.dtype}")
        else:
            raise SceneError(f"{name} must be an integer array, got dtype {a.dtype}")
    if not isinstance(a, jax.core.Tracer):
        an = np.asarray(a)
        lim = np.iinfo(np.int32)
        if an.size and (an.min() < lim.min or an.max() > lim.max):  # the int32 cast would wrap silently
            raise SceneError(f"{name} has index {an.max() if an.max() > lim.max else an.min()} outside the int32 range")
    if isinstance(a, np.ndarray):
        return _host_to_device(a.astype(np.int32, copy=False))
    return jnp.asarray(a, dtype=jnp.int32)


def _check_indices(idx: jnp.ndarray, n: int, name: str, what: str) -> None:
    """Concrete indices must lie in [0, n): JAX gathers would clamp them silently."""
    if isinstance(idx, jax.core.Tracer) or idx.size == 0:
        return
    a = np.asarray(idx)
    bad = ((a < 0) | (a >= n)).reshape(-1)
    if bad.any():
        k = int(np.argmax(bad))
        raise SceneError(f"{name} has index {a.reshape(-1)[k]} out of range [0, {n}) for {n} {what} "
                         f"(row {k // a.shape[-1]}); indices are 0-based")


def _check_last(a: jnp.ndarray, name: str, last: int, ndim: int, what: str) -> None:
    if a.ndim < ndim or a.shape[-1] != last:
        raise SceneError(f"{name} must have shape {what}, got {tuple(a.shape)}")


def _vec3(x: Any, name: str) -> jnp.ndarray:
    a = _float_array(x, name)
    if a.ndim == 2 and a.shape[-1] == 1 and a.shape[0] == 3:  # classic 3 x 1 column
        a = a[:, 0]
    _check_last(a, name, 3, 1, "[3]")
    return a


def _rgb(x: Any, name: str) -> jnp.ndarray:
    """A scalar or an RGB triple (broadcast over the last axis)."""
    a = _float_array(x, name)
    if a.ndim >= 1 and a.shape[-1] not in (1, 3):
        raise SceneError(f"{name} must be a scalar or an RGB triple [3], got shape {tuple(a.shape)}")
    return a


def _resolution(resolution) -> tuple[int, int]:
    """(M, N) as two positive Python ints."""
    try:
        res = tuple(int(r) for r in resolution)
        ok = len(res) == 2 and all(r == q for r, q in zip(res, resolution))
    except (TypeError, ValueError):
        ok = False
    if not ok or min(res) < 1:
        raise SceneError(f"Camera.resolution must be two positive integers (M, N), got {resolution!r}")
    return res


def _concrete_value(x) -> float | None:
    """float(x) for a concrete scalar, None when traced."""
    return None if isinstance(x, jax.core.Tracer) else float(np.asarray(x))


@pytree_dataclass(static=("texture_wrap",))
class Mesh:
    """A triangle mesh.

    Attributes:
      verts: float [V, 3] world-space vertex positions.
      faces: int32 [F, 3] vertex indices of each triangle (counter-clockwise
        seen from the side the normals point to, right-hand rule).
      colors: optional float [V, 3] per-vertex RGB in [0, 1] (white if absent).
      uvs: optional float [T, 2] texture coordinates (u right, v up, in [0, 1]).
      face_uvs: optional int32 [F, 3] row of ``uvs`` for each triangle corner
        (defaults to ``faces`` when ``uvs`` has one row per vertex).
      texture: optional float [h, w, 3] RGB in [0, 1] (uint8 is scaled by 1/255).
      texture_wrap: static, ``"repeat"`` or ``"clamp"``: how uv outside [0, 1] is sampled.
    """

    verts: jnp.ndarray
    faces: jnp.ndarray
    colors: Optional[jnp.ndarray] = None
    uvs: Optional[jnp.ndarray] = None
    face_uvs: Optional[jnp.ndarray] = None
    texture: Optional[jnp.ndarray] = None
    texture_wrap: str = "repeat"

    def __post_init__(self):
        set_ = object.__setattr__
        verts = _float_array(self.verts, "Mesh.verts")
        _check_last(verts, "Mesh.verts", 3, 2, "[V, 3]")
        faces = _int_array(self.faces, "Mesh.faces")
        if faces.ndim < 2 or faces.shape[-1] != 3:
            raise SceneError(
                "Mesh.faces must have shape [F, 3] (triangles only; triangulate polygons first), "
                f"got {tuple(faces.shape)}"
            )
        _check_indices(faces, verts.shape[-2], "Mesh.faces", "vertices")
        set_(self, "verts", verts)
        set_(self, "faces", faces)
        if self.colors is not None:
            colors = _float_array(self.colors, "Mesh.colors")
            if colors.shape != verts.shape:
                raise SceneError(f"Mesh.colors must have shape [V, 3] = {tuple(verts.shape)}, "
                                 f"got {tuple(colors.shape)}")
            set_(self, "colors", colors)
        if self.uvs is not None:
            uvs = _float_array(self.uvs, "Mesh.uvs")
            _check_last(uvs, "Mesh.uvs", 2, 2, "[T, 2]")
            set_(self, "uvs", uvs)
            if self.face_uvs is None:
                if uvs.shape[-2] != verts.shape[-2]:
                    raise SceneError("Mesh.face_uvs is required when uvs does not have one row per vertex")
                set_(self, "face_uvs", faces)
        if self.face_uvs is not None:
            if self.uvs is None:
                raise SceneError("Mesh.face_uvs given without Mesh.uvs")
            face_uvs = _int_array(self.face_uvs, "Mesh.face_uvs")
            _check_indices(face_uvs, self.uvs.shape[-2], "Mesh.face_uvs", "uvs")
            if face_uvs.shape != faces.shape:
                raise SceneError(f"Mesh.face_uvs must have the shape of faces {tuple(faces.shape)}, "
                                 f"got {tuple(face_uvs.shape)}")
            set_(self, "face_uvs", face_uvs)
        if self.texture is not None:
            tex = self.texture
            if not isinstance(tex, jax.Array) and np.asarray(tex).dtype == np.uint8:
                tex = np.asarray(tex, dtype=np.float32) / 255.0
            tex = _float_array(tex, "Mesh.texture")
            if tex.ndim == 3 and tex.shape[-1] == 4:
                tex = tex[..., :3]
            if tex.ndim != 3 or tex.shape[-1] != 3 or tex.shape[0] < 1 or tex.shape[1] < 1:
                raise SceneError(f"Mesh.texture must have shape [h, w, 3], got {tuple(tex.shape)}")
            set_(self, "texture", tex)
        if self.texture_wrap not in TEXTURE_WRAPS:
            raise SceneError(f"Mesh.texture_wrap must be one of {TEXTURE_WRAPS}, got {self.texture_wrap!r}")

    @property
    def num_verts(self) -> int:
        return self.verts.shape[-2]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[-2]

    @property
    def textured(self) -> bool:
        return self.texture is not None and self.uvs is not None


@pytree_dataclass(static=("resolution", "near"))
class Camera:
    """A look-at pinhole camera (see the module docstring for the conventions).

    Other forms convert exactly (:mod:`jaxshade.conventions`):
    :meth:`from_matrices` / :meth:`as_matrices` (R, t, K), :meth:`from_opencv` /
    :meth:`as_opencv`, :meth:`from_fov`, :meth:`from_opengl` / :meth:`as_opengl`
    and :meth:`from_pytorch3d` / :meth:`as_pytorch3d`. The principal point may be
    anywhere inside the image (outside: :class:`SceneError`); skew cannot be
    represented (:class:`SceneError`).

    Attributes:
      eye: float [3] camera center in world space.
      target: float [3] point the optical axis passes through.
      up: float [3] world "up"; image rows run against it (row 0 at the top).
      focal: float [] distance from the center to the image plane, in sensor units.
      sensor: float [2] size (H, W) of the image plane, in sensor units.
      resolution: static (M, N): image height and width in pixels.
      near: static float > 0: triangles are clipped against the plane
        Z = near (camera depth). Geometry behind it is never drawn.
      principal: float [2] (px, py) offset of the principal point (where the
        optical axis meets the image plane) from the sensor's center, in sensor
        units, x right and y down; default (0, 0), the image center. In pixels
        :attr:`cx` ``= N / 2 + px N / W``, :attr:`cy` ``= M / 2 + py M / H``
        (sensor units, so a change of resolution keeps the point where it is on
        the sensor). A leaf: differentiable, batchable, and it costs one add.
        It must lie inside the image (:func:`jaxshade.validate_scene`).
      distortion: optional float [2] (k1, k2), OpenCV's radial distortion
        ``x_d = x (1 + k1 r^2 + k2 r^4)`` of the normalized coordinates
        ``x = X / Z``, ``y = Y / Z``. It moves the projected vertices; triangles
        stay straight between them (exact for the vertices, an approximation
        inside long triangles: see docs/concepts.md). None (default): no
        distortion, and none is traced.
    """

    eye: jnp.ndarray
    target: jnp.ndarray
    up: jnp.ndarray
    focal: jnp.ndarray
    sensor: jnp.ndarray
    resolution: tuple = (512, 512)
    near: float = 1e-2
    principal: jnp.ndarray = None
    distortion: Optional[jnp.ndarray] = None

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "eye", _vec3(self.eye, "Camera.eye"))
        set_(self, "target", _vec3(self.target, "Camera.target"))
        set_(self, "up", _vec3(self.up, "Camera.up"))
        focal = _float_array(self.focal, "Camera.focal")
        if focal.ndim != 0:
            raise SceneError(f"Camera.focal must be a scalar, got shape {tuple(focal.shape)}")
        set_(self, "focal", focal)
        sensor = _float_array(self.sensor, "Camera.sensor")
        if sensor.ndim == 0:
            sensor = jnp.stack([sensor, sensor])
        if sensor.shape != (2,):
            raise SceneError(f"Camera.sensor must be (H, W), got shape {tuple(sensor.shape)}")
        set_(self, "sensor", sensor)
        if self.principal is None:  # host zeros: no device program for the default
            principal = _host_to_device(np.zeros(2, focal.dtype))
        else:
            principal = _float_array(self.principal, "Camera.principal")
            if principal.shape != (2,):
                raise SceneError(f"Camera.principal must be (px, py), got shape {tuple(principal.shape)}")
        set_(self, "principal", principal)
        if self.distortion is not None:
            distortion = _float_array(self.distortion, "Camera.distortion")
            if distortion.shape != (2,):
                raise SceneError(f"Camera.distortion must be (k1, k2), got shape {tuple(distortion.shape)}")
            set_(self, "distortion", distortion)
        set_(self, "resolution", _resolution(self.resolution))
        near = float(self.near)
        if not (near > 0 and np.isfinite(near)):
            raise SceneError(f"Camera.near must be a positive finite float, got {self.near!r}")
        set_(self, "near", near)

    # ------------------------------------------------------------------ other conventions
    @classmethod
    def _from_frame(cls, R, t, fx, fy, cx, cy, resolution, near, distortion=None) -> "Camera":
        """The look-at camera of world-to-camera R, t (jaxshade's frame), pixel focals fx, fy and principal
        point cx, cy (pixels)."""
        res = _resolution(resolution)
        eye, target, up = C.frame_from_rt(R, t)
        sensor = jnp.stack([jnp.asarray(res[0], fy.dtype), res[1] * fy / fx])
        return cls(eye=eye, target=target, up=up, focal=fy, sensor=sensor, resolution=res, near=near,
                   principal=C.sensor_principal(cx, cy, fx, fy, res).astype(fy.dtype), distortion=distortion)

    @classmethod
    def from_matrices(cls, R, t, K, resolution, *, near: float = 1e-2, distortion=None) -> "Camera":
        """The camera ``x ~ K (R X + t)`` in jaxshade's frame (x right, y down, z forward).

        Args:
          R: float [3, 3] world-to-camera rotation (proper); t: float [3].
          K: float [3, 3] ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels, continuous pixel
            coordinates (pixel (i, j) centered at (j + 0.5, i + 0.5); for OpenCV's K, whose pixel
            centers are at integers, use :meth:`from_opencv`). cx, cy anywhere inside the image
            ([0, N] x [0, M]), else :class:`SceneError`; fx != fy (non-square pixels) is fine; skew
            raises :class:`SceneError`.
          resolution: (M, N).
          distortion: optional (k1, k2), radial (see :attr:`distortion`).
        """
        R = C.matrix_arg(R, (3, 3), "R")
        t = C.matrix_arg(t, (3,), "t").astype(R.dtype)
        K = C.matrix_arg(K, (3, 3), "K").astype(R.dtype)
        C.check_rotation(R)
        res = _resolution(resolution)
        C.check_intrinsics(K, res)
        return cls._from_frame(R, t, K[0, 0], K[1, 1], K[0, 2], K[1, 2], res, near, distortion)

    @classmethod
    def from_opencv(cls, R, t, K, resolution, dist=None, *, near: float = 1e-2) -> "Camera":
        """The camera of OpenCV's ``R``, ``t`` (``X_cam = R X + t``, x right, y down, z forward: jaxshade's
        frame), camera matrix ``K`` and ``distCoeffs`` ``dist``.

        OpenCV's K puts pixel centers at integer coordinates: ``cx = cx_opencv + 0.5``, ``cy = cy_opencv + 0.5``
        (:data:`jaxshade.conventions.OPENCV_SHIFT`). ``dist`` (k1, k2[, p1, p2[, k3, ...]]) may be None or
        radial only: nonzero tangential or higher-order terms raise :class:`SceneError`. (For ``rvec``, use
        ``cv2.Rodrigues(rvec)[0]`` as R.)

        Args:
          R: float [3, 3]; t: float [3] (``tvec``); K: float [3, 3]; resolution: (M, N) = (rows, columns);
          dist: optional float [>= 2].
        """
        K = C.matrix_arg(K, (3, 3), "K")
        dt = C.matrix_arg(R, (3, 3), "R").dtype
        return cls.from_matrices(R, t, C.from_opencv_intrinsics(K.astype(dt)), resolution, near=near,
                                 distortion=C.opencv_distortion(dist, dt))

    @classmethod
    def from_fov(cls, eye, target, up, fov_y_degrees, resolution, *, near: float = 1e-2) -> "Camera":
        """A look-at camera with a vertical field of view (degrees, spanning the M rows) and square pixels.

        The sensor is measured in pixels: ``sensor = (M, N)``, ``focal = (M / 2) / tan(fov_y / 2)``.
        """
        res = _resolution(resolution)
        fov = _float_array(fov_y_degrees, "fov_y_degrees")
        f = _concrete_value(fov)
        if f is not None and not 0 < f < 180:
            raise SceneError(f"fov_y_degrees must lie in (0, 180), got {f:g}")
        focal = (res[0] / 2) / jnp.tan(fov * (np.pi / 360))
        return cls(eye=eye, target=target, up=up, focal=focal, sensor=jnp.asarray(res, focal.dtype),
                   resolution=res, near=near)

    @classmethod
    def from_opengl(cls, view, proj, resolution, *, near: float | None = None) -> "Camera":
        """The camera of an OpenGL view matrix and perspective projection (both [4, 4], column-vector
        convention: ``clip = proj @ view @ [X, 1]``; the camera looks down -z, y up).

        ``near`` defaults to the projection's near plane. An off-center frustum (``glFrustum`` with
        ``l != -r`` or ``b != -t``: proj[0, 2], proj[1, 2] nonzero) gives the principal point
        ``cx = (1 - proj[0, 2]) N / 2``, ``cy = (1 + proj[1, 2]) M / 2``.
        """
        res = _resolution(resolution)
        R, t, fx, fy, cx, cy, gl_near = C.from_opengl(view, proj, res)
        near = gl_near if near is None else near
        if near is None:
            raise SceneError("the projection is traced: give near= (the static near plane) explicitly")
        return cls._from_frame(R, t, fx, fy, cx, cy, res, near)

    @classmethod
    def from_pytorch3d(cls, R, T, resolution, *, fov=None, focal_length=None, principal_point=None,
                       in_ndc: bool = True, aspect_ratio=1.0, degrees: bool = True, near: float = 1e-2) -> "Camera":
        """The camera of PyTorch3D's convention (``X_view = X_world @ R + T``; view x left, y up, z forward).

        Args:
          R: float [3, 3] (or [1, 3, 3]); T: float [3] (or [1, 3]); resolution: (M, N) = PyTorch3D's image_size.
          fov: ``FoVPerspectiveCameras``'s field of view (degrees unless ``degrees=False``; it spans
            the shorter image side) with its ``aspect_ratio``; or
          focal_length: ``PerspectiveCameras``'s, a scalar or (fx, fy), in NDC units (``in_ndc=True``,
            the shorter side spans [-1, 1]) or pixels (``in_ndc=False``), with ``principal_point``
            (default: centered) in the same units: NDC (x left, y up, (0, 0) the center) or pixels (cx, cy).
        """
        res = _resolution(resolution)
        R, t, fx, fy, cx, cy = C.from_pytorch3d(R, T, res, fov=fov, focal_length=focal_length,
                                                principal_point=principal_point, in_ndc=in_ndc,
                                                aspect_ratio=aspect_ratio, degrees=degrees)
        return cls._from_frame(R, t, fx, fy, cx, cy, res, near)

    # ------------------------------------------------------------------ intrinsics in pixels
    @property
    def cx(self) -> jnp.ndarray:
        """float []: the principal point's column coordinate in pixels, ``N / 2 + principal[0] N / W``."""
        return C.pixel_principal(self.principal, self.sensor, self.resolution)[0]

    @property
    def cy(self) -> jnp.ndarray:
        """float []: the principal point's row coordinate in pixels, ``M / 2 + principal[1] M / H``."""
        return C.pixel_principal(self.principal, self.sensor, self.resolution)[1]

    def _pixel_intrinsics(self):
        """(R, t, fx, fy, cx, cy): the look-at frame, the focals and the principal point in pixels."""
        R, t = C.look_at(self.eye, self.target, self.up)
        fx, fy = C.pixel_focals(self.focal, self.sensor, self.resolution)
        cx, cy = C.pixel_principal(self.principal, self.sensor, self.resolution)
        return R, t, fx, fy, cx, cy

    def as_matrices(self) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """(R [3, 3], t [3], K [3, 3]): ``X_cam = R X + t`` and pixel ``(u, v, 1) ~ K X_cam``
        (see :meth:`from_matrices`; the distortion, if any, is :attr:`distortion`)."""
        R, t, fx, fy, cx, cy = self._pixel_intrinsics()
        return R, t, C.intrinsic_matrix(fx, fy, cx, cy)

    def as_opencv(self) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        """(R [3, 3], t [3], K [3, 3], dist [5]) in OpenCV's convention (see :meth:`from_opencv`): K's
        principal point is ``(cx - 0.5, cy - 0.5)``; ``dist = (k1, k2, 0, 0, 0)`` (zeros without distortion),
        ready for ``cv2.projectPoints(X, cv2.Rodrigues(R)[0], t, K, dist)``."""
        R, t, K = self.as_matrices()
        k = jnp.zeros((2,), K.dtype) if self.distortion is None else self.distortion.astype(K.dtype)
        return R, t, C.to_opencv_intrinsics(K), jnp.concatenate([k, jnp.zeros((3,), K.dtype)])

    def as_opengl(self, *, far: float, near: float | None = None) -> tuple[jnp.ndarray, jnp.ndarray]:
        """(view [4, 4], proj [4, 4]) in OpenGL's convention (see :meth:`from_opengl`; an off-center principal
        point gives an off-center frustum); ``near`` defaults to ``self.near``. OpenGL has no lens distortion:
        a camera with :attr:`distortion` raises :class:`SceneError`."""
        self._no_distortion("OpenGL")
        return C.to_opengl(*self._pixel_intrinsics(), self.resolution, near=self.near if near is None else float(near),
                           far=float(far))

    def _no_distortion(self, what: str) -> None:
        if self.distortion is not None:
            raise SceneError(f"{what} cameras have no lens distortion: this camera's distortion (k1, k2) cannot be "
                             "converted (set distortion=None first to convert the pinhole part)")

    def as_pytorch3d(self, *, in_ndc: bool = True) -> dict:
        """PyTorch3D ``PerspectiveCameras`` arguments: {"R" [3, 3], "T" [3], "focal_length" [2],
        "principal_point" [2], "image_size" (M, N), "in_ndc"} (add a leading batch axis for PyTorch3D);
        ``principal_point`` in NDC (``(N/2 - cx) / s, (M/2 - cy) / s``, ``s = min(M, N) / 2``) or pixels (cx, cy).

        For ``FoVPerspectiveCameras``: ``fov = 2 atan(1 / focal_length[1])`` (NDC) and
        ``aspect_ratio = focal_length[1] / focal_length[0]``.
        """
        self._no_distortion("PyTorch3D")
        return C.to_pytorch3d(*self._pixel_intrinsics(), self.resolution, in_ndc=in_ndc)


#: named point-light falloffs (``PointLights(attenuation=...)``): (constant, linear, quadratic) coefficients
FALLOFFS = {"inverse_square": (0.0, 0.0, 1.0)}


def _light_rgb(x: Any, name: str, shape: tuple) -> jnp.ndarray:
    """Per-light RGB of ``shape`` ([..., L, 3], that of the positions or directions) from a scalar (grey, every
    light), an [L] (grey per light) or a [3] (one light)."""
    a = _float_array(x, name)
    if a.ndim == 0:
        a = jnp.broadcast_to(a, shape)
    elif a.ndim == 1 and shape[-2] == 1 and a.shape[0] == 3:
        a = a[None]
    elif a.ndim == 1:
        a = jnp.broadcast_to(a[:, None], a.shape + (3,))
    if a.shape != tuple(shape):
        raise SceneError(f"{name} must have shape [L, 3] = {tuple(shape)}, got {tuple(a.shape)}")
    return a


def _attenuation(x: Any, shape: tuple, dtype) -> Optional[jnp.ndarray]:
    """None (no falloff), a name of :data:`FALLOFFS`, or (constant, linear, quadratic) [3] / [L, 3]."""
    if x is None or (isinstance(x, str) and x == "none"):
        return None
    if isinstance(x, str):
        if x not in FALLOFFS:
            raise SceneError(f"PointLights.attenuation: unknown falloff {x!r}: choose None, 'none', "
                             f"{', '.join(repr(k) for k in FALLOFFS)} or (constant, linear, quadratic) coefficients")
        x = np.asarray(FALLOFFS[x], np.dtype(dtype))
    a = _float_array(x, "PointLights.attenuation")
    if a.ndim == 1 and a.shape[0] == 3:
        a = jnp.broadcast_to(a, shape)
    if a.shape != tuple(shape):
        raise SceneError("PointLights.attenuation must be (constant, linear, quadratic) [3] or one row per light "
                         f"[L, 3] = {tuple(shape)}, got shape {tuple(a.shape)}")
    v = None if isinstance(a, jax.core.Tracer) else np.asarray(a)
    if v is not None and v.size:
        if not np.all(np.isfinite(v)) or np.any(v < 0):
            raise SceneError(f"PointLights.attenuation coefficients must be finite and non-negative, got {v.tolist()}")
        if np.any(np.all(v == 0, axis=-1)):
            raise SceneError("PointLights.attenuation: a light has all three coefficients zero (1 / 0 at every "
                             "distance); use None for no falloff or 'inverse_square'")
    return a


def _check_directions(d: jnp.ndarray, name: str, what: str) -> None:
    """Concrete directions [L, 3] must be finite and non-zero."""
    v = None if isinstance(d, jax.core.Tracer) else np.asarray(d)
    if v is not None and v.size:
        if not np.all(np.isfinite(v)):
            raise SceneError(f"{name} contains NaN or Inf")
        zero = np.linalg.norm(v.astype(np.float64), axis=-1) == 0
        if zero.any():
            raise SceneError(f"{name}[{int(np.argmax(zero))}] is the zero vector: {what} is needed")


def _spot(directions: Any, angles: Any, shape: tuple) -> tuple:
    """(spot_directions [L, 3], spot_angles [L, 2]) checked, or (None, None)."""
    if directions is None and angles is None:
        return None, None
    if directions is None or angles is None:
        given, missing = ("spot_angles", "spot_directions") if directions is None else ("spot_directions",
                                                                                         "spot_angles")
        raise SceneError(f"PointLights.{given} given without PointLights.{missing}: a spot light needs both its "
                         "direction and its (inner, outer) cone angles")
    d = _float_array(directions, "PointLights.spot_directions")
    if d.ndim == 1 and shape[-2] == 1:
        d = d[None]
    if d.shape != tuple(shape):
        raise SceneError(f"PointLights.spot_directions must have shape [L, 3] = {tuple(shape)}, got {tuple(d.shape)}")
    _check_directions(d, "PointLights.spot_directions", "the direction the spot light points in")
    a = _float_array(angles, "PointLights.spot_angles")
    if a.shape == (2,):
        a = jnp.broadcast_to(a, (shape[-2], 2))
    if a.shape != (shape[-2], 2):
        raise SceneError(f"PointLights.spot_angles must be (inner, outer) [2] or one row per light [L, 2] = "
                         f"{(shape[-2], 2)}, got shape {tuple(a.shape)}")
    v = None if isinstance(a, jax.core.Tracer) else np.asarray(a, np.float64)
    if v is not None and v.size:
        if not np.all(np.isfinite(v)) or np.any(v[:, 0] < 0) or np.any(v[:, 1] <= 0) or np.any(v > np.pi):
            raise SceneError("PointLights.spot_angles must be cone half-angles in radians, 0 <= inner, 0 < outer "
                             f"<= pi, got {[[float(f'{x:.6g}') for x in row] for row in v]}")
        bad = v[:, 0] > v[:, 1]
        if bad.any():
            k = int(np.argmax(bad))
            raise SceneError(f"PointLights.spot_angles[{k}]: the inner angle {v[k, 0]:.6g} is larger than the outer "
                             f"angle {v[k, 1]:.6g} (inner <= outer)")
    return d, a


@pytree_dataclass
class PointLights:
    """Point lights, optionally with distance falloff, optionally spot lights.

    A light at distance d from a surface point delivers ``intensity * a(d)``, with
    ``a(d) = 1 / (c + l d + q d^2)`` for ``attenuation`` rows ``(c, l, q)`` and ``a = 1`` without
    attenuation (the classic model, the default). A spot light (``spot_directions`` and ``spot_angles``)
    also multiplies it by its cone's ``smoothstep(cos outer, cos inner, cos theta)``, theta the angle between
    its direction and the direction from the light to the point (three.js's convention:
    :func:`jaxshade.lighting.spot_factor`). Shadows of a spot light are those of its point light.

    Attributes:
      positions: float [L, 3] world-space positions.
      intensities: float [L, 3] RGB intensities (a [L] or scalar input is grey).
      attenuation: optional float [L, 3] ``(constant, linear, quadratic)`` coefficients, non-negative and not
        all zero; ``"inverse_square"`` is ``(0, 0, 1)`` (physical falloff: ``intensity`` is then a radiant
        intensity, the irradiance at distance 1 facing the light). None (default): no falloff, and no
        distance is computed.
      spot_directions: optional float [L, 3]: the direction each light points in (its cone's axis, from the
        light; need not be unit length; zero is an error). None (default): point lights, and no cone is traced.
      spot_angles: float [L, 2] (a [2] input is every light's): the cone's ``(inner, outer)`` half-angles in
        radians, ``0 <= inner <= outer <= pi``: full intensity within ``inner`` of the axis, none beyond
        ``outer`` (``inner = outer``: a hard edge; ``outer = pi``: no cone). Required with ``spot_directions``.
    """

    positions: jnp.ndarray
    intensities: jnp.ndarray
    attenuation: Optional[jnp.ndarray] = None
    spot_directions: Optional[jnp.ndarray] = None
    spot_angles: Optional[jnp.ndarray] = None

    def __post_init__(self):
        pos = _float_array(self.positions, "PointLights.positions")
        if pos.ndim == 1:
            pos = pos[None]
        _check_last(pos, "PointLights.positions", 3, 2, "[L, 3]")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "intensities", _light_rgb(self.intensities, "PointLights.intensities", pos.shape))
        object.__setattr__(self, "attenuation", _attenuation(self.attenuation, pos.shape, pos.dtype))
        d, a = _spot(self.spot_directions, self.spot_angles, pos.shape)
        object.__setattr__(self, "spot_directions", d)
        object.__setattr__(self, "spot_angles", a)

    @property
    def num_lights(self) -> int:
        return self.positions.shape[-2]

    @classmethod
    def empty(cls, dtype=None) -> "PointLights":
        """No point lights (a scene lit by directional lights or an environment only)."""
        dt = np.dtype(dtype or jax.dtypes.canonicalize_dtype(np.float64))
        return cls(positions=np.zeros((0, 3), dt), intensities=np.zeros((0, 3), dt))


@pytree_dataclass
class DirectionalLights:
    """Lights at infinity: the same direction and irradiance at every surface point (the sun).

    Attributes:
      directions: float [L, 3] direction *towards* each light, from the surface (PyTorch3D's convention;
        Mitsuba's ``directional`` emitter takes the opposite, the direction the light travels). Need not be
        unit length; a zero direction is an error.
      intensities: float [L, 3] RGB irradiance on a surface facing the light (a [L] or scalar input is grey).
    """

    directions: jnp.ndarray
    intensities: jnp.ndarray

    def __post_init__(self):
        d = _float_array(self.directions, "DirectionalLights.directions")
        if d.ndim == 1:
            d = d[None]
        _check_last(d, "DirectionalLights.directions", 3, 2, "[L, 3]")
        _check_directions(d, "DirectionalLights.directions", "a direction towards the light")
        object.__setattr__(self, "directions", d)
        object.__setattr__(self, "intensities",
                           _light_rgb(self.intensities, "DirectionalLights.intensities", d.shape))

    @property
    def num_lights(self) -> int:
        return self.directions.shape[-2]


def _scalar(x: Any, name: str) -> jnp.ndarray:
    a = _float_array(x, name)
    if a.ndim != 0:
        raise SceneError(f"{name} must be a scalar, got shape {tuple(a.shape)}")
    return a


@pytree_dataclass
class Coating:
    """A dielectric coating over the diffuse base (a plastic): the diffuse term is multiplied by the coating's
    transmittance factors ``f(N . L) f(N . V)`` at the incident and outgoing angles, normalized to 1 at normal
    incidence (so ``Material.kd`` stays the reflectance lit and seen along the normal). The form and its
    measured match to Mitsuba's ``roughplastic`` are in :func:`jaxshade.lighting.coating_factor`.

    Both fields are leaves (differentiable, batchable; two coatings share one compiled program).

    Attributes:
      ior: float []: the coating's index of refraction relative to the outside, finite and > 1 (plastic: 1.5).
      roughness: float []: the interface's GGX roughness alpha in [0, 1] (0: smooth); it widens the angles
        the transmittance falls at (fitted to Mitsuba for alpha <= 0.5; constant beyond).
    """

    ior: jnp.ndarray = 1.5
    roughness: jnp.ndarray = 0.0

    def __post_init__(self):
        ior, rough = _scalar(self.ior, "Coating.ior"), _scalar(self.roughness, "Coating.roughness")
        v = _concrete_value(ior)
        if v is not None and not (np.isfinite(v) and v > 1):
            raise SceneError(f"Coating.ior must be finite and > 1 (relative to the outside; plastic 1.5), got {v}")
        v = _concrete_value(rough)
        if v is not None and not (np.isfinite(v) and 0 <= v <= 1):
            raise SceneError(f"Coating.roughness must be a GGX alpha in [0, 1], got {v}")
        object.__setattr__(self, "ior", ior)
        object.__setattr__(self, "roughness", rough)


def _check_bounce_coating(patches: Optional[Coating], material: Optional[Coating]) -> None:
    """The bounce light's patches are the scene's surfaces: coated like its material (both or neither; equal
    values where they are concrete)."""
    if (patches is None) != (material is None):
        have = "a coating" if material is not None else "no coating"
        raise SceneError(f"Scene.interreflection's patches must be coated like Scene.material, which has {have}: "
                         "build them with Interreflection.from_patches/from_mesh(..., coating=material.coating)")
    if patches is None:
        return
    for name in ("ior", "roughness"):
        a, b = _concrete_value(getattr(patches, name)), _concrete_value(getattr(material, name))
        if a is not None and b is not None and not np.isclose(a, b, rtol=1e-6, atol=0.0):
            raise SceneError(f"Scene.interreflection's coating {name} {a} differs from Scene.material's {b}")


#: the specular lobes of :attr:`Material.specular`
SPECULAR_LOBES = ("phong", "ggx")


@pytree_dataclass(static=("specular",))
class Material:
    """A Phong material.

    Attributes:
      ka, kd, ks: float [] or [3]: ambient, diffuse, specular reflection coefficients.
      n: float []: shininess (Phong exponent), > 0 (unused by the GGX lobe).
      coating: optional :class:`Coating`: the diffuse term is seen through a dielectric coating (its
        transmittance at both angles, :func:`jaxshade.lighting.coating_factor`). None (default): Lambertian
        diffuse, and no coating is traced.
      specular: static, one of :data:`SPECULAR_LOBES`: ``"phong"`` (default), or ``"ggx"``: the coating's
        microfacet reflection (:func:`jaxshade.lighting.ggx_specular`, Cook-Torrance with the coating's
        roughness and IOR, ``ks`` its scale: 1 is Mitsuba's ``roughplastic`` with ``specular_reflectance``
        1); it needs a coating. Only the chosen lobe is traced.
    """

    ka: jnp.ndarray = 0.1
    kd: jnp.ndarray = 0.8
    ks: jnp.ndarray = 0.5
    n: jnp.ndarray = 10.0
    coating: Optional[Coating] = None
    specular: str = "phong"

    def __post_init__(self):
        for name in ("ka", "kd", "ks"):
            object.__setattr__(self, name, _rgb(getattr(self, name), f"Material.{name}"))
        object.__setattr__(self, "n", _scalar(self.n, "Material.n"))
        if self.coating is not None and not isinstance(self.coating, Coating):
            raise SceneError(f"Material.coating must be a jaxshade.Coating or None, got {type(self.coating).__name__}")
        if self.specular not in SPECULAR_LOBES:
            raise OptionError(f"Material.specular must be one of {SPECULAR_LOBES}, got {self.specular!r}")
        if self.specular == "ggx" and self.coating is None:
            raise SceneError("Material(specular='ggx') needs a coating: the GGX lobe takes its roughness and IOR "
                             "from Material.coating (jaxshade.Coating(ior, roughness))")


@pytree_dataclass
class Environment:
    """Distant light from every direction: order-2 spherical-harmonic radiance (see :mod:`jaxshade.environment`).

    Attributes:
      sh: float [9, 3] RGB coefficients ``L_lm`` of the radiance, in the module's order.

    Build one from coefficients, or with :meth:`constant` or :meth:`from_function`.
    """

    sh: jnp.ndarray

    def __post_init__(self):
        sh = _float_array(self.sh, "Environment.sh")
        if sh.ndim == 1 and sh.shape[0] == 9:  # grey
            sh = jnp.broadcast_to(sh[:, None], (9, 3))
        if sh.shape != (9, 3):
            raise SceneError(f"Environment.sh must have shape [9, 3] (bands 0-2, RGB), got {tuple(sh.shape)}")
        object.__setattr__(self, "sh", sh)

    @classmethod
    def constant(cls, radiance) -> "Environment":
        """The environment of constant radiance (a scalar or RGB [3]) from every direction."""
        return cls(sh=ENV.constant_coefficients(radiance))

    @classmethod
    def from_function(cls, radiance: Callable[[np.ndarray], np.ndarray], samples: int = 20000) -> "Environment":
        """Project ``radiance(w)`` (unit directions float64 [K, 3] -> RGB [K, 3] or grey [K]) onto bands 0-2.

        Quadrature on ``samples`` Fibonacci-sphere directions (equal areas ``4 pi / samples``): the error of a
        smooth environment's coefficients falls like ``1 / samples``.
        """
        return cls(sh=ENV.project_function(radiance, samples))

    def radiance(self, directions) -> jnp.ndarray:
        """The (band-limited) radiance [..., 3] from unit directions [..., 3]."""
        d = jnp.asarray(directions, self.sh.dtype)
        return ENV.sh_radiance(self.sh, d[..., 0], d[..., 1], d[..., 2])

    def irradiance(self, normals) -> jnp.ndarray:
        """Irradiance ``E(n)`` [..., 3] at unit normals [..., 3]."""
        n = jnp.asarray(normals, self.sh.dtype)
        return ENV.sh_irradiance(self.sh, n[..., 0], n[..., 1], n[..., 2])


@pytree_dataclass(static=("shadows",))
class Scene:
    """Everything ``render`` needs.

    Attributes:
      mesh: :class:`Mesh`.
      camera: :class:`Camera`.
      lights: :class:`PointLights`.
      material: :class:`Material`.
      ambient: float [] or [3]: ambient light intensity I_a.
      background: float [3]: RGB of pixels no triangle covers.
      directional: optional :class:`DirectionalLights`.
      environment: optional :class:`Environment` (distant light from every direction, as
        spherical harmonics; its diffuse irradiance joins the diffuse term).
      shadows: static, optional :class:`jaxshade.Shadows`: point and directional lights cast shadows
        (shadow maps, :mod:`jaxshade.shadows`); None (default): no shadows, and no shadow pass is traced.
      interreflection: optional :class:`jaxshade.Interreflection`: the bounce light between surface patches
        joins the diffuse term (:mod:`jaxshade.interreflection`); None (default): none of it is traced.

    ``lights=None`` is a scene without point lights (:meth:`PointLights.empty`). A light kind a scene does not
    have (no point lights, no directional lights, no environment) is absent from its compiled programs.
    """

    mesh: Mesh
    camera: Camera
    lights: PointLights = None
    material: Material = None
    ambient: jnp.ndarray = 0.2
    background: jnp.ndarray = (1.0, 1.0, 1.0)
    directional: Optional[DirectionalLights] = None
    environment: Optional[Environment] = None
    shadows: Any = None
    interreflection: Any = None

    def __post_init__(self):
        # jaxshade.Shadows lives with the shadow pass, which imports the rasterizer, which imports this module:
        # looked up, not imported (no Shadows instance can exist before its module is loaded)
        shadows = sys.modules.get(f"{__package__}.shadows")
        if self.shadows is not None and (shadows is None or not isinstance(self.shadows, shadows.Shadows)):
            raise SceneError(f"Scene.shadows must be a jaxshade.Shadows or None, got {type(self.shadows).__name__}")
        inter = sys.modules.get(f"{__package__}.interreflection")  # (the same: it imports this module)
        if self.interreflection is not None and (inter is None or not isinstance(self.interreflection,
                                                                                  inter.Interreflection)):
            raise SceneError("Scene.interreflection must be a jaxshade.Interreflection or None, got "
                             f"{type(self.interreflection).__name__}")
        if self.lights is None:
            object.__setattr__(self, "lights", PointLights.empty())
        for name, cls in (("directional", DirectionalLights), ("environment", Environment)):
            if getattr(self, name) is not None and not isinstance(getattr(self, name), cls):
                raise SceneError(f"Scene.{name} must be a jaxshade.{cls.__name__} or None, got "
                                 f"{type(getattr(self, name)).__name__}")
        for name, cls in (("mesh", Mesh), ("camera", Camera), ("lights", PointLights)):
            if not isinstance(getattr(self, name), cls):
                raise SceneError(f"Scene.{name} must be a jaxshade.{cls.__name__}, "
                                 f"got {type(getattr(self, name)).__name__}")
        if self.material is None:
            object.__setattr__(self, "material", Material())
        elif not isinstance(self.material, Material):
            raise SceneError(f"Scene.material must be a jaxshade.Material, got {type(self.material).__name__}")
        if self.interreflection is not None:
            _check_bounce_coating(self.interreflection.coating, self.material.coating)
        object.__setattr__(self, "ambient", _rgb(self.ambient, "Scene.ambient"))
        bg = _float_array(self.background, "Scene.background")
        if bg.ndim == 0:
            bg = jnp.broadcast_to(bg, (3,))
        _check_last(bg, "Scene.background", 3, 1, "[3]")
        object.__setattr__(self, "background", bg)

"""Fitting geometry: camera poses, the object's pose and vertex positions, jointly with material and lights.

``fitting.fit(scene, targets, cameras=cams, free=(..., "camera"))`` comes here
whenever ``free`` names one of :data:`GEOMETRY_NAMES`:

==============  ==========  ============================================================
name            shape       parameter (physical units, the report's)
==============  ==========  ============================================================
``"camera"``    [V, 6]      per view, a rigid correction of the look-at camera: a
                            rotation vector ``omega`` (radians) turning the camera about
                            its look-at target (an orbit), then a translation ``tau`` in
                            units of the view's initial eye-target distance ``d``:
                            ``eye' = target + R(omega) (eye - target) + d tau``,
                            ``target' = target + d tau``, ``up' = R(omega) up`` (every rigid
                            pose is reachable; orbiting and shifting the image are nearly
                            independent directions, turning about the eye and shifting
                            sideways are not)
``"pose"``      [6]         the object's rotation vector about its bounding-box center
                            and translation in bounding radii:
                            ``x' = R(omega) (x - c) + c + r t``
``"vertices"``  [Vn, 3]     per-vertex offsets in bounding radii, regularized (see
                            :func:`regularizer`)
==============  ==========  ============================================================

The appearance names of :mod:`fitting.params` can be free at the same time;
they start from the scene's values (this is a local refinement: the given
cameras, pose and appearance are the starting point), except free light
positions, which are searched first (``light_search``, :func:`_search_lights_first`).

Model and loss. Each view is rendered by :func:`jaxshade.render_with_fragments`
with soft coverage (``coverage``, default ``"soft"``; hard coverage has no
gradient through silhouettes: only a Gauss-Newton stage may use it, to refine
the pixels no silhouette edge blends) and compared with its target:
the mean squared error of every pixel and channel, averaged over the views;
with ``masks=`` (target silhouettes in [0, 1]) plus ``silhouette_weight`` times
the mean squared error of the rendered coverage (the same render with a
white, unlit material on a black background); with free vertices plus
``regularizer_weight`` times the regularizer, and the shape terms of :mod:`fitting.shape` that
``normal_weight`` and ``points`` ask for (normal consistency, Chamfer distance to target points).

Optimization. A schedule of :class:`Stage` s runs damped Gauss-Newton or Adam (optax
``scale_by_adam``, per-group learning rates :data:`DEFAULT_LR`, cosine decay
within each stage; geometry in units of pixels of image motion, so that one
learning rate balances orbit and translation, pose and vertices, at every
resolution) from coarse to fine: a stage may render at a fraction of
the resolution against box-downsampled targets (``scale``) and with its own
coverage (a wide ``Soft(mode="blur")`` first, for example) and a Gaussian blur of the
residual images (``blur``). The default (:func:`default_schedule`) is Gauss-Newton at every level
of the pyramid for cameras and pose, then straight-through and hard stages at full size; Adam
when vertices are free. Then damped
Gauss-Newton (Levenberg-Marquardt) refines every free parameter but the
vertices at full resolution with the last stage's coverage; for cameras and pose,
restarts of the last stages from the best point moved a little
(``restarts``, :func:`_restart_stages`) while the loss is above the noise floor
leave the local minima a sub-pixel part or an aliased texture makes; and the report
(:func:`fitting.report.build_report`) gives the uncertainty and
identifiability of the pose parameters like the appearance ones (tolerances:
1e-3 rad for rotations, 1e-3 of the camera distance for camera translations,
1e-3 bounding radii for the object's translation).

Capacities. Every render gets a plan (never the dense fallback). Each stage's
step is a :class:`jaxshade.Replanner`: planned with headroom from the current
geometry, its ``dropped`` count read after every step, and re-planned from
the current geometry (the step discarded and re-run) when something was
dropped, so no ``CapacityWarning`` reaches the user and the step compiles once
per plan (:data:`TRACE_COUNTS` counts the traces; a test checks them).

Robustness. After every step the new parameters are checked: non-finite
vertices, pose, camera or appearance values, or a camera whose eye reaches
its target, stop the fit with :class:`FitDiverged`, which names the
parameter and the step and carries the best parameters so far (``.best``, a
:class:`GeometryResult`). Ctrl-C returns the best so far with
``interrupted=True``.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxshade as js
from jaxshade import Camera, Material, Mesh, OptionError, PointLights, Scene, SceneError
from jaxshade._jit import check_mappings
from jaxshade.color import check_encoding
from jaxshade.numerics import safe_div
from jaxshade.render import parse_coverage
from jaxshade.replan import plan_views

from . import params as P
from ._lm import damped_steps
from .objective import as_camera_list, check_no_shadows, check_targets
from .poses import camera_correction, correct_camera, pose_vertices, rotation_matrix
from .report import Report, _scales, build_report
from .shape import check_shape_options, roomy_plans, shape_loss, shape_loss_data

__all__ = ["GEOMETRY_NAMES", "REGULARIZERS", "STAGE_METHODS", "DEFAULT_LR", "TRACE_COUNTS", "Stage", "GeometryResult",
           "FitDiverged", "wants_geometry", "fit_geometry", "rotation_matrix", "correct_camera", "camera_correction",
           "pose_vertices", "regularizer", "default_schedule", "blur_schedule", "GeometrySpec", "chamfer_and_normals",
           "gaussian_kernel", "blur_image"]

GEOMETRY_NAMES = ("camera", "pose", "vertices")
REGULARIZERS = ("laplacian", "cotangent", "edge")
STAGE_METHODS = ("adam", "gauss-newton")
#: Adam learning rates per parameter group: geometry in pixels of image motion per step at the stage's
#: resolution (see _pixel_scales); appearance in the unconstrained units of fitting.params. ``lr=`` overrides them.
#: Vertices: 0.5 (measured on the geometry benchmark's shape fit, 300 full-size steps: Chamfer 0.0102 at 0.1,
#: 0.0074 at 0.5, 0.0075 at 1.0).
DEFAULT_LR = {"camera": 0.3, "pose": 0.3, "vertices": 0.5, "appearance": 0.05}
#: Traces of the jitted functions (a Python side effect at trace time; tests check one per plan).
TRACE_COUNTS = {"geometry_step": 0, "geometry_jacobian": 0}


class FitDiverged(RuntimeError):
    """An optimization step produced an invalid geometry (NaN, or a camera whose eye reached its target).

    Attributes: parameter (e.g. "vertices", "camera[1]"), step (index in the whole schedule), phase,
    best (:class:`GeometryResult` with the best parameters so far).
    """

    def __init__(self, message, *, parameter, step, phase, best):
        super().__init__(message)
        self.parameter, self.step, self.phase, self.best = parameter, step, phase, best


def wants_geometry(free) -> bool:
    """Whether ``free`` names a geometry parameter (then :func:`fitting.fit` runs :func:`fit_geometry`)."""
    names = (free,) if isinstance(free, str) else free
    try:
        return any(n in GEOMETRY_NAMES for n in names)
    except TypeError:
        return False


# ----------------------------------------------------------------------------- rigid motions
# ----------------------------------------------------------------------------- regularizers
def _edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges int [E, 2] of the faces (degenerate faces' repeated vertices skipped)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def _cotangent_weights(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Edges [E, 2] and their cotangent weights [E] (``(cot a + cot b) / 2``, clamped >= 0) from the initial mesh."""
    w = {}
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # the angle at k is opposite edge (i, j)
        a, b, c = verts[faces[:, i]], verts[faces[:, j]], verts[faces[:, k]]
        u, v = a - c, b - c
        cot = np.sum(u * v, 1) / np.maximum(np.linalg.norm(np.cross(u, v), axis=1), 1e-12)
        for (p, q), ct in zip(np.sort(faces[:, [i, j]], axis=1), cot):
            if p != q:
                w[(p, q)] = w.get((p, q), 0.0) + 0.5 * ct
    edges = np.asarray(sorted(w), np.int64).reshape(-1, 2)
    return edges, np.maximum(np.asarray([w[tuple(e)] for e in edges], np.float64), 0.0)


def regularizer_data(kind: str, verts: np.ndarray, faces: np.ndarray, num_verts: int) -> dict:
    """Precomputed arrays of a regularizer (from the initial mesh): edges, weights, rest lengths."""
    if kind == "cotangent":
        edges, w = _cotangent_weights(verts, faces)
    else:
        edges = _edges(faces)
        w = np.ones(len(edges))
    deg = np.zeros(num_verts)
    np.add.at(deg, edges[:, 0], w)
    np.add.at(deg, edges[:, 1], w)
    rest = np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    return {"edges": edges.astype(np.int32), "weights": w, "degree": deg, "rest": rest,
            "used": (deg > 0).astype(np.float64)}


def regularizer(kind: str, verts, reg: Mapping[str, jnp.ndarray], radius):
    """Shape regularizer of vertex positions ``verts`` [Vn, 3] (dimensionless, ~1 per bounding radius squared).

    * ``"laplacian"``: mean squared norm of the uniform Laplacian ``x_i - mean of its neighbors``;
    * ``"cotangent"``: the same with cotangent weights (computed once, from the initial mesh);
    * ``"edge"``: mean squared change of the edge lengths from the initial mesh.
    Lengths are in bounding radii.
    """
    e, w = reg["edges"], reg["weights"]
    d = verts[e[:, 0]] - verts[e[:, 1]]  # [E, 3]
    if kind == "edge":
        length = jnp.sqrt(jnp.sum(d * d, axis=1) + (1e-12 * radius) ** 2)
        return jnp.mean(((length - reg["rest"]) / radius) ** 2)
    acc = jnp.zeros_like(verts).at[e[:, 0]].add(w[:, None] * d).at[e[:, 1]].add(-w[:, None] * d)
    lap = safe_div(acc, reg["degree"][:, None]) / radius  # x_i - weighted mean of the neighbors
    return jnp.sum(reg["used"] * jnp.sum(lap * lap, axis=1)) / jnp.maximum(jnp.sum(reg["used"]), 1.0)


# ----------------------------------------------------------------------------- schedule
@dataclasses.dataclass(frozen=True)
class Stage:
    """One stage of the coarse-to-fine schedule.

    Attributes:
      steps: Adam steps, or the most Gauss-Newton iterations (``method="gauss-newton"``).
      coverage: "soft" or a :class:`jaxshade.Soft` (None: the fit's ``coverage``), or "hard" in a
        Gauss-Newton stage: it fits the pixels the last soft coverage does not blend
        (:func:`_interior_rows`), in rounds (:data:`HARD_ROUNDS`) as those pixels change.
      scale: integer: render at resolution / scale against targets box-averaged by scale x scale
        (it must divide every view's resolution).
      lr: multiplier of the group learning rates in this stage (Adam).
      method: "adam" or "gauss-newton" (damped Gauss-Newton, Levenberg-Marquardt, on every free parameter
        but the vertices, which it leaves as they are; it stops early when no damping lowers the loss).
      blur: standard deviation, in pixels of the stage's resolution, of a Gaussian that blurs the residual
        images (model minus target, both channels and silhouettes) before they are squared: a wider basin
        for every edge and texture feature, not only silhouettes (0: none).
    """

    steps: int
    coverage: Any = None
    scale: int = 1
    lr: float = 1.0
    method: str = "adam"
    blur: float = 0.0


def _divides(k: int, cams) -> bool:
    return all(c.resolution[0] % k == 0 and c.resolution[1] % k == 0 for c in cams)


def _levels(cameras: Sequence[Camera]) -> list:
    """The coarse levels (4, 2) whose factor divides every resolution and leaves at least 32 pixels a side."""
    small = min(min(c.resolution) for c in cameras)
    return [k for k in (4, 2) if _divides(k, cameras) and small // k >= 32]


def default_schedule(steps: int, cameras: Sequence[Camera], *, method: str = "adam",
                     coverage=None) -> tuple[Stage, ...]:
    """The default coarse-to-fine schedule: a resolution pyramid with the fit's coverage.

    Box-averaged hard targets at a coarse size are what edge-antialiased soft
    coverage models (a pixel's coverage of a box), so each level is consistent,
    and a coarse level sees the same motion as a fraction of fewer pixels: a
    wider basin for the same edge support, at a fraction of the cost.
    Levels whose factor does not divide every resolution (or leaves fewer than
    32 pixels a side) are skipped.

    * ``method="adam"`` (the fitter's choice when vertices are free): every step at full size, one stage:
      each stage is a program of its own to compile (four views of a 1280-face mesh: about a minute on
      2 shared cores), and the pyramid did not fit better (measured on the geometry benchmark's shape
      fit, 300 steps, the same weights and learning rate: 1/4, 1/2 and full size, 941 s, Chamfer 0.0094;
      full size only, 0.0095).
    * ``method="gauss-newton"`` (cameras and pose, a few parameters each): Levenberg-Marquardt at every
      level, each coarse level first against residuals blurred by a Gaussian of 2 pixels at 1/4 size and
      1 pixel at 1/2 (:attr:`Stage.blur`), then unblurred; at most ``max(10, steps // 4)`` iterations a
      stage (each stops once no damping lowers the loss). With edge-mode ``coverage`` (the default), a
      full-size stage uses it with ``straight_through=True``: the hard image's value with the
      antialiased derivative, whose loss against a hard target is exactly 0 at the truth (the
      antialiased model's own minimum lies a fraction of a pixel away), first against residuals
      blurred by 1 pixel, then unblurred. The blur lets the Jacobian rows of a pixel's neighbors see a
      flip the soft model does not blend (a part thinner than a pixel): measured on the cat, a start
      that the unblurred stage left 0.16% of the distance away ended at 1e-7. Last, a hard stage
      (``coverage="hard"``): once the silhouettes are right to a fraction of a pixel, the remaining
      error lies along directions the silhouettes barely see (an orbit of a round object, a distant
      object's shift against a turn), which the shading inside the object decides; a hard stage fits
      the pixels no silhouette edge blends (:func:`_interior_rows`), where the hard image is smooth and
      its Jacobian exact. The final refinement (``refine``) continues with the last stage's coverage.
    """
    steps = int(steps)
    levels = _levels(cameras)
    if method == "gauss-newton":
        n = max(10, steps // 4)
        out = []
        for k in levels:
            out += [Stage(steps=n, scale=k, blur=k / 2, method=method), Stage(steps=n, scale=k, method=method)]
        out.append(Stage(steps=n, scale=1, method=method))
        soft = None if coverage is None else _soft_coverage(coverage)
        if soft is not None and soft.mode == "edge" and not soft.straight_through:
            st = soft.replace(straight_through=True)
            out += [Stage(steps=n, scale=1, method=method, coverage=st, blur=1.0),
                    Stage(steps=n, scale=1, method=method, coverage=st)]
        out.append(Stage(steps=n, scale=1, method=method, coverage="hard"))
        return tuple(out)
    if method != "adam":
        raise OptionError(f"unknown method {method!r}: choose from {STAGE_METHODS}")
    return (Stage(steps=steps, scale=1),)


def blur_schedule(steps: int, sigmas: Sequence[float] = (1.0, 0.5), *, gamma: float = 1e-2,
                  final="soft") -> tuple[Stage, ...]:
    """Decreasing blur (``Soft(mode="blur", sigma)`` for each sigma), then ``final``: equal shares of the steps.

    Blur cost grows with triangles x support area (support 6.9 sigma pixels): keep sigma
    near a pixel for meshes of thousands of triangles.
    """
    k = len(sigmas) + 1
    n = [int(steps) // k] * (k - 1)
    stages = [Stage(steps=s, coverage=_blur(sig, gamma)) for s, sig in zip(n, sigmas)]
    return tuple(stages) + (Stage(steps=int(steps) - sum(n), coverage=final),)


def _blur(sigma: float, gamma: float):
    return js.Soft(mode="blur", sigma=sigma, gamma=gamma)


def _check_schedule(schedule, cams) -> tuple[Stage, ...]:
    try:
        stages = tuple(schedule)
    except TypeError:
        raise OptionError(f"schedule must be a sequence of fitting.geometry.Stage, got {schedule!r}") from None
    if not stages or not all(isinstance(s, Stage) for s in stages):
        raise OptionError(f"schedule must be a non-empty sequence of fitting.geometry.Stage, got {schedule!r}")
    for i, s in enumerate(stages):
        if int(s.steps) != s.steps or s.steps < 0:
            raise OptionError(f"schedule stage {i}: steps must be a non-negative integer, got {s.steps!r}")
        if int(s.scale) != s.scale or s.scale < 1 or not _divides(int(s.scale), cams):
            raise OptionError(f"schedule stage {i}: scale {s.scale!r} must be a positive integer dividing every "
                              f"view's resolution {[c.resolution for c in cams]}")
        if not (float(s.lr) > 0 and math.isfinite(float(s.lr))):
            raise OptionError(f"schedule stage {i}: lr must be a positive number, got {s.lr!r}")
        if not (float(s.blur) >= 0 and math.isfinite(float(s.blur))):
            raise OptionError(f"schedule stage {i}: blur must be a non-negative number of pixels, got {s.blur!r}")
        if s.method not in STAGE_METHODS:
            raise OptionError(f"schedule stage {i}: unknown method {s.method!r}: choose from {STAGE_METHODS}")
        if s.coverage is not None:
            _soft_coverage(s.coverage, f"schedule stage {i}: coverage", hard=s.method == "gauss-newton")
    return stages


def _soft_coverage(coverage, what="coverage", *, hard: bool = False):
    """The :class:`jaxshade.Soft` of ``coverage``; None for ``"hard"`` where ``hard`` allows it (a Gauss-Newton
    stage), else an error."""
    try:
        soft = parse_coverage(coverage)
    except OptionError as e:
        raise OptionError(f"{what}: {e}") from None
    if soft is None and not hard:
        raise OptionError(f"{what} is 'hard': the hard path has no gradient through silhouettes, so only a "
                          "Gauss-Newton stage (a last refinement) may use it; use 'soft' or a jaxshade.Soft")
    return soft


def _coverage_arg(soft):
    """The ``coverage=`` argument of a stage's :class:`jaxshade.Soft` or None (hard)."""
    return "hard" if soft is None else soft


# ----------------------------------------------------------------------------- parameters
@dataclasses.dataclass(frozen=True)
class GeometrySpec:
    """The free parameters of a geometry fit (static, hashable), with the report interface of
    :class:`fitting.params.ParamSpec` (``owners``, ``labels``, ``unflatten``, ``free``, ``num_lights``).

    Attributes:
      appearance: :class:`fitting.params.ParamSpec` of the free appearance names (free may be empty).
      geometry: free geometry names (order of :data:`GEOMETRY_NAMES`).
      views: number of views; num_verts: mesh vertices.
      reported: geometry names in the flat physical vector (``vertices`` is left out: Adam only).
    """

    appearance: P.ParamSpec
    geometry: tuple
    views: int
    num_verts: int

    @property
    def free(self) -> tuple:
        return self.appearance.free + tuple(g for g in self.geometry if g != "vertices")

    @property
    def num_lights(self) -> int:
        return self.appearance.num_lights

    def _geo_shape(self, name):
        return {"camera": (self.views, 6), "pose": (6,), "vertices": (self.num_verts, 3)}[name]

    @property
    def size(self) -> int:
        return self.appearance.size + sum(int(np.prod(self._geo_shape(g))) for g in self.geometry if g != "vertices")

    def flatten(self, phys):
        parts = [self.appearance.flatten(phys)] if self.appearance.free else []
        parts += [jnp.ravel(phys[g]) for g in self.geometry if g != "vertices"]
        return jnp.concatenate(parts) if parts else jnp.zeros((0,))

    def unflatten(self, vec) -> dict:
        k = self.appearance.size
        out = self.appearance.unflatten(vec[:k]) if self.appearance.free else {}
        for g in self.geometry:
            if g == "vertices":
                continue
            shp = self._geo_shape(g)
            n = int(np.prod(shp))
            out[g] = jnp.reshape(vec[k:k + n], shp)
            k += n
        return out

    def owners(self) -> list:
        out = list(self.appearance.owners()) if self.appearance.free else []
        for g in self.geometry:
            if g == "camera":
                out += [(f"camera_{kind}", v, c) for v in range(self.views) for kind in ("rotation", "translation")
                        for c in range(3)]
            elif g == "pose":
                out += [(f"pose_{kind}", None, c) for kind in ("rotation", "translation") for c in range(3)]
        return out

    def labels(self) -> list:
        out = list(self.appearance.labels()) if self.appearance.free else []
        for g in self.geometry:
            views = [f"camera[{v}]" for v in range(self.views)] if g == "camera" else ["pose"] if g == "pose" else []
            for head in views:
                out += [f"{head}.rotation.{a}" for a in "xyz"]
                out += [f"{head}.translation.{a}" for a in "xyz"]
        return out

    def bounds(self):
        lo, hi = self.appearance.bounds() if self.appearance.free else (np.zeros(0), np.zeros(0))
        extra = self.size - self.appearance.size
        return np.concatenate([lo, np.full(extra, -np.inf)]), np.concatenate([hi, np.full(extra, np.inf)])


def _split_free(free, fixed):
    if isinstance(free, str):
        free = (free,)
    try:
        free = tuple(free)
    except TypeError:
        raise OptionError(f"free must be a sequence of parameter names, got {free!r}") from None
    bad = [n for n in free if n not in P.NAMES and n not in GEOMETRY_NAMES]
    if bad:
        raise OptionError(f"unknown free parameter(s) {bad}: choose from {P.NAMES + GEOMETRY_NAMES}")
    dup = sorted({n for n in free if free.count(n) > 1})
    if dup:
        raise OptionError(f"parameter(s) {dup} listed more than once in free")
    badfix = [n for n in (fixed or {}) if n in GEOMETRY_NAMES]
    if badfix:
        raise OptionError(f"geometry parameter(s) {badfix} cannot be fixed=: leave them out of free (the scene's "
                          "mesh and the cameras are then held as given)")
    app = tuple(n for n in P.NAMES if n in free)
    geo = tuple(n for n in GEOMETRY_NAMES if n in free)
    later = [n for n in (*app, *(fixed or {})) if n not in P.CLASSIC_NAMES]
    if geo and later:
        raise OptionError(f"parameter(s) {later} cannot be fitted or fixed together with geometry yet: a geometry "
                          "fit keeps the scene's directional lights, environment and falloff as they are; fit "
                          "them with the geometry held (fitting.fit without a geometry name) before or after")
    if app:
        P.check_names(app, fixed)
    else:
        P.check_names(("ka",), {k: v for k, v in (fixed or {}).items() if k != "ka"})  # validates fixed's names
    return app, geo


def _check_lr(lr) -> dict:
    out = dict(DEFAULT_LR)
    if lr is None:
        return out
    if not isinstance(lr, Mapping):
        raise OptionError(f"lr must be a dict {{group: rate}} with groups {tuple(DEFAULT_LR)}, got {lr!r}")
    for k, v in lr.items():
        if k not in DEFAULT_LR:
            raise OptionError(f"unknown lr group {k!r}: choose from {tuple(DEFAULT_LR)}")
        if not (isinstance(v, (int, float, np.floating)) and v > 0 and math.isfinite(v)):
            raise OptionError(f"lr[{k!r}] must be a positive number, got {v!r}")
        out[k] = float(v)
    return out


# ----------------------------------------------------------------------------- the model
@dataclasses.dataclass(frozen=True)
class _Static:
    """The jit key of a stage besides its plans."""

    spec: GeometrySpec
    shader: str
    terms: tuple
    regularizer: str
    silhouettes: bool
    rgb: bool
    encoding: str = "linear"
    normals: bool = False  # the normal-consistency term (normal_weight > 0) is traced
    chamfer: bool = False  # the Chamfer term (points given) is traced


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Data:
    """Arrays of a stage (pytree): base mesh, base cameras at the stage resolution, targets, weights."""

    mesh: Mesh
    cameras: tuple
    distances: jnp.ndarray
    targets: tuple
    masks: tuple
    fixed: dict
    frame: P.Frame
    soft: Any
    background: jnp.ndarray
    reg: dict
    weights: jnp.ndarray  # [3]: rgb, silhouette, regularizer
    pixels: dict  # geometry name -> pixels of image motion per physical unit (Adam's units, see _pixel_scales)
    kernel: jnp.ndarray  # [K]: the stage's normalized Gaussian residual blur ([1.0]: none)
    directional: Any = None  # the scene's directional lights and environment, held fixed (None: absent)
    environment: Any = None
    shape: Any = None  # the shape loss terms' arrays and weights (fitting.shape.loss_data; None: none)


def gaussian_kernel(sigma: float) -> np.ndarray:
    """Normalized 1-D Gaussian taps float64 [2 ceil(3 sigma) + 1] (``[1.0]`` for sigma 0)."""
    if sigma <= 0:
        return np.ones(1)
    x = np.arange(-math.ceil(3 * sigma), math.ceil(3 * sigma) + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def blur_image(img, kernel):
    """Separable convolution of ``img`` [M, N, ...] with the taps ``kernel`` [K] on both axes (zero outside)."""
    K = kernel.shape[0]
    if K == 1:
        return img
    h = K // 2
    for axis in (0, 1):
        pad = [(0, 0)] * img.ndim
        pad[axis] = (h, h)
        p = jnp.pad(img, pad)
        n = img.shape[axis]
        img = sum(kernel[k] * jax.lax.slice_in_dim(p, k, k + n, axis=axis) for k in range(K))
    return img


def _pixel_scales(spec: GeometrySpec, cams, frame: P.Frame, distances) -> dict:
    """Pixels of image motion per physical unit of each geometry parameter, at the resolution of ``cams``.

    Adam moves every coordinate by about its learning rate per step, so its units decide the
    balance between parameters: a camera translation of 1% of the distance shifts the image about
    four times more than an orbit of 0.01 rad for an object of radius d/4. In pixel units
    (``u = p * scale``) the learning rates are pixels per step for every parameter and every level of
    the resolution pyramid (a coarse level moves more of the full-size image per step). Per view:
    ``f N / W`` pixels per camera translation unit (the distance), ``r f N / (d W)`` per radian of an
    orbit, per radian of the object's rotation and per bounding radius of its translation or a vertex
    offset (``f`` focal, ``N`` columns, ``W`` sensor width, ``d`` distance, ``r`` bounding radius).
    """
    r = float(frame.radius)
    per = []
    for c, d in zip(cams, np.asarray(distances, np.float64)):
        f, W, N = float(c.focal), float(c.sensor[1]), c.resolution[1]
        per.append((f * N / W, r * f * N / (d * W)))
    per = np.asarray(per)
    out = {}
    if "camera" in spec.geometry:
        out["camera"] = np.concatenate([np.repeat(per[:, 1:2], 3, 1), np.repeat(per[:, 0:1], 3, 1)], axis=1)
    if "pose" in spec.geometry:
        out["pose"] = np.full(6, per[:, 1].mean())
    if "vertices" in spec.geometry:
        out["vertices"] = np.asarray(per[:, 1].mean())
    return out


def _physical(spec: GeometrySpec, u, data: "_Data"):
    """Adam's units -> physical: the appearance map of fitting.params; geometry divided by its pixel scale."""
    phys = P.to_physical({k: v for k, v in u.items() if k in P.NAMES}, data.frame)
    phys.update({k: v / data.pixels[k] for k, v in u.items() if k in GEOMETRY_NAMES})
    return phys


def _unconstrained(phys, data: "_Data"):
    u = P.to_unconstrained({k: v for k, v in phys.items() if k in P.NAMES}, data.frame)
    u.update({k: v * data.pixels[k] for k, v in phys.items() if k in GEOMETRY_NAMES})
    return u


def _geometry(spec: GeometrySpec, phys, data: _Data):
    """(vertex positions [Vn, 3], cameras) of physical parameters."""
    verts = data.mesh.verts
    if "vertices" in phys:
        verts = verts + data.frame.radius * phys["vertices"]
    if "pose" in phys:
        verts = pose_vertices(verts, phys["pose"], data.frame.center, data.frame.radius)
    cams = data.cameras
    if "camera" in phys:
        cams = tuple(correct_camera(c, phys["camera"][v], data.distances[v]) for v, c in enumerate(cams))
    return verts, cams


def _views(spec: GeometrySpec, phys, data: _Data):
    verts, cams = _geometry(spec, phys, data)
    mesh = dataclasses.replace(data.mesh, verts=verts)
    return [(mesh, c) for c in cams]


def _objective(static: _Static, plans, phys, data: _Data):
    """(loss, (dropped [V], residuals per view)) of physical parameters; residuals are weighted so that
    ``loss = sum of squares of every residual`` (+ the regularizer)."""
    spec = static.spec
    mat, lights, amb = P.assemble({k: v for k, v in phys.items() if k in P.NAMES}, data.fixed)
    views = _views(spec, phys, data)
    V = len(views)
    dropped, res = [], []
    for v, ((mesh, cam), plan) in enumerate(zip(views, plans)):
        M, N = cam.resolution
        d = jnp.zeros((), jnp.int32)
        parts = []
        if static.rgb:
            sc = Scene(mesh=mesh, camera=cam, lights=lights, material=mat, ambient=amb, background=data.background,
                       directional=data.directional, environment=data.environment)
            img, fr = js.render_with_fragments(sc, shader=static.shader, terms=static.terms, encoding=static.encoding,
                                               coverage=_coverage_arg(data.soft), plan=plan, check_capacity=False)
            d = d + fr.dropped
            diff = blur_image(img - data.targets[v], data.kernel)
            parts.append(jnp.sqrt(data.weights[0] / (V * M * N * 3)) * diff.reshape(-1))
        if static.silhouettes:
            white = Mesh(verts=mesh.verts, faces=mesh.faces)
            dt = mesh.verts.dtype
            sil = Scene(mesh=white, camera=cam, lights=lights, material=Material(ka=jnp.ones((), dt), kd=0.0, ks=0.0,
                                                                                 n=1.0),
                        ambient=jnp.ones((), dt), background=jnp.zeros((3,), dt))
            a, fr = js.render_with_fragments(sil, shader="flat", terms="ambient", coverage=_coverage_arg(data.soft),
                                             plan=plan, check_capacity=False)
            d = d + fr.dropped
            diff = blur_image(a[..., 0] - data.masks[v], data.kernel)
            parts.append(jnp.sqrt(data.weights[1] / (V * M * N)) * diff.reshape(-1))
        dropped.append(d)
        res.append(jnp.concatenate(parts))
    loss = sum(jnp.sum(r * r) for r in res)
    if "vertices" in phys:
        verts, _ = _geometry(spec, phys, data)
        loss = loss + data.weights[2] * regularizer(static.regularizer, verts, data.reg, data.frame.radius)
        loss = loss + shape_loss(verts, data.mesh.faces, data.shape, data.frame.radius, normals=static.normals,
                                 chamfer=static.chamfer)
    return loss, (jnp.stack(dropped), res)


def _residual_scale(static: _Static, cams, weights) -> np.ndarray:
    """float [R]: the weight of each residual of :func:`_objective` (residual = weight * pixel difference)."""
    w = np.asarray(weights, np.float64)
    V = len(cams)
    out = []
    for c in cams:
        M, N = c.resolution
        if static.rgb:
            out.append(np.full(M * N * 3, np.sqrt(w[0] / (V * M * N * 3))))
        if static.silhouettes:
            out.append(np.full(M * N, np.sqrt(w[1] / (V * M * N))))
    return np.concatenate(out)


def _adam_step(plans, static: _Static, u, opt_state, lrs, data: _Data):
    TRACE_COUNTS["geometry_step"] += 1  # runs at trace time only

    def loss(u):
        val, (dropped, _) = _objective(static, plans, _physical(static.spec, u, data), data)
        return val, dropped

    (val, dropped), g = jax.value_and_grad(loss, has_aux=True)(u)
    updates, opt_state = optax.scale_by_adam().update(g, opt_state, u)
    u_new = {k: u[k] - lrs[k] * updates[k] for k in u}
    return (u_new, opt_state, val), dropped


def _residuals_and_jacobian(plans, static: _Static, phi, rest, data: _Data):
    """Residuals [R] and their Jacobian [R, p] w.r.t. the flat physical vector ``phi`` (vertices in ``rest``)."""
    TRACE_COUNTS["geometry_jacobian"] += 1

    def resid(phi):
        phys = dict(static.spec.unflatten(phi), **rest)
        _, (dropped, res) = _objective(static, plans, phys, data)
        return jnp.concatenate(res), dropped

    r, dropped = resid(phi)
    J = jax.jacfwd(lambda p: resid(p)[0])(phi)
    return (r, J), dropped


#: the last plans of each kind of step (static configuration, resolution, views, coverage mode): the next fit of
#: the same kind starts from them, so a series of fits (a benchmark, a batch of images) compiles once per plan
#: growth instead of once per fit (a plan that proves too small is re-planned as usual)
_LAST_PLANS: dict = {}


def _remember(key, plan):
    if plan is not None:
        _LAST_PLANS[key] = plan
        while len(_LAST_PLANS) > 32:
            _LAST_PLANS.pop(next(iter(_LAST_PLANS)))


# ----------------------------------------------------------------------------- result
@dataclasses.dataclass
class GeometryResult:
    """The outcome of a geometry fit.

    Attributes:
      scene: the input scene with the fitted mesh (vertices after pose and offsets), material, lights, ambient.
      cameras: fitted cameras, one per view.
      material, lights, ambient: the fitted appearance (fixed values where not free).
      physical: {name: NumPy value} of every free parameter (camera [V, 6], pose [6], vertices [Vn, 3] offsets
        in radii, appearance names).
      loss: objective at the returned parameters (full resolution, last stage's coverage).
      history: float [steps + iterations] objective per Adam step (at that stage's resolution) and per
        Gauss-Newton iteration; stage_ends: index in ``history`` after each stage; times: seconds since the
        start at each history entry.
      report: :class:`fitting.report.Report` of every free parameter but the vertices, with the verdict (with
        vertices alone: no estimates, the verdict); None if not requested.
      plans: the plan tuples used, per stage (and "refine"); traces: compiles of each stage's step.
      interrupted: a KeyboardInterrupt stopped the fit (best parameters so far).
      seconds: wall time; timings: {"prepare", "adam", "refine", "restarts", "report"}.
      restarts: how many restarts of the last stages ran (see ``restarts`` of :func:`fit_geometry`).
      search: with ``light_search`` (free light positions), the losses of its first two fits and their
        seconds (:func:`_search_lights_first`); None otherwise.
    """

    scene: Scene
    cameras: list
    material: Material
    lights: PointLights
    ambient: Any
    physical: dict
    loss: float
    history: np.ndarray
    stage_ends: list
    times: np.ndarray
    report: Report | None
    plans: dict
    traces: dict
    interrupted: bool
    seconds: float
    timings: dict
    spec: GeometrySpec = None
    iterations: int = 0
    restarts: int = 0
    search: dict | None = None

    def camera_errors(self, true_cameras) -> np.ndarray:
        """float [V]: distance of each fitted eye from the true one, in units of the true eye-target distance."""
        out = []
        for c, t in zip(self.cameras, as_camera_list(true_cameras)):
            te, tt = np.asarray(t.eye, np.float64), np.asarray(t.target, np.float64)
            out.append(np.linalg.norm(np.asarray(c.eye, np.float64) - te) / np.linalg.norm(te - tt))
        return np.asarray(out)

    def images(self, *, coverage="hard", shader="phong", terms="combined", encoding="linear") -> list:
        """The fitted scene rendered by every fitted camera (NumPy [M, N, 3] each, in ``encoding``)."""
        return [np.asarray(js.render(self.scene.replace(camera=c), coverage=coverage, shader=shader, terms=terms,
                                     encoding=encoding)) for c in self.cameras]

    def summary(self) -> str:
        head = (f"geometry fit: loss {self.loss:.3e} after {self.stage_ends[-1] if self.stage_ends else 0} steps "
                f"in {len(self.stage_ends)} stage(s) + {self.iterations} Gauss-Newton iterations"
                + (f", {self.restarts} restart(s)" if self.restarts else "") + f", {self.seconds:.1f} s"
                + (" (INTERRUPTED: best so far)" if self.interrupted else ""))
        return head + ("\n" + str(self.report) if self.report is not None else "")


# ----------------------------------------------------------------------------- checks between steps
def _check_step(spec: GeometrySpec, phys, data: _Data, step: int, phase: str, best_fn):
    """Raise :class:`FitDiverged` if the physical parameters after ``step`` are not finite or a camera degenerated."""
    for name, val in phys.items():
        a = np.asarray(val)
        if not np.all(np.isfinite(a)):
            where = ""
            if name == "camera":
                where = f"[{int(np.argwhere(~np.isfinite(a))[0][0])}]"
            label = ("vertices" if name == "vertices" else name + where)
            raise FitDiverged(f"{phase} step {step} made {label} non-finite (NaN or Inf): the learning rate may be "
                              f"too large for this problem; the best parameters so far are on .best",
                              parameter=label, step=step, phase=phase, best=best_fn())
    if "camera" in phys or "pose" in phys or "vertices" in phys:
        verts, cams = _geometry(spec, phys, data)
        if not np.all(np.isfinite(np.asarray(verts))):
            raise FitDiverged(f"{phase} step {step} made the vertices non-finite", parameter="vertices", step=step,
                              phase=phase, best=best_fn())
        for v, c in enumerate(cams):
            eye, tgt = np.asarray(c.eye, np.float64), np.asarray(c.target, np.float64)
            d = float(np.asarray(data.distances[v]))
            if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(tgt))) or np.linalg.norm(eye - tgt) <= 1e-9 * d:
                raise FitDiverged(f"{phase} step {step} made camera[{v}] degenerate (eye {eye} equal to its target "
                                  f"{tgt}, or not finite); the best parameters so far are on .best",
                                  parameter=f"camera[{v}]", step=step, phase=phase, best=best_fn())


# ----------------------------------------------------------------------------- the fit
def _box_down(img: np.ndarray, k: int) -> np.ndarray:
    if k == 1:
        return img
    M, N = img.shape[:2]
    return img.reshape(M // k, k, N // k, k, *img.shape[2:]).mean(axis=(1, 3))


def _scaled(cam: Camera, k: int) -> Camera:
    M, N = cam.resolution
    return cam if k == 1 else dataclasses.replace(cam, resolution=(M // k, N // k))


def _geometry_init(name: str, value, shape: tuple, dtype) -> jnp.ndarray:
    """The start of a geometry parameter: zeros (no correction) or ``value`` (OptionError if malformed)."""
    if value is None:
        return jnp.zeros(shape, dtype)
    a = np.asarray(value, np.float64)
    if a.shape != shape:
        raise OptionError(f"init for {name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise OptionError(f"init for {name} must be finite, got {value!r}")
    return jnp.asarray(a, dtype)


def _check_masks(masks, cams):
    if masks is None:
        return None
    arr = list(masks) if isinstance(masks, (list, tuple)) else list(np.asarray(masks)[None]
                                                                     if np.ndim(masks) == 2 else np.asarray(masks))
    if len(arr) != len(cams):
        raise SceneError(f"got {len(arr)} mask(s) for {len(cams)} camera(s): give one silhouette per view")
    out = []
    for v, (m, c) in enumerate(zip(arr, cams)):
        m = np.asarray(m)
        if m.dtype == np.bool_:
            m = m.astype(np.float64)
        if m.ndim != 2 or m.shape != tuple(c.resolution):
            raise SceneError(f"mask {v} must have shape {tuple(c.resolution)} (the camera resolution), got {m.shape}")
        m = np.asarray(m, np.float64)
        if not np.all(np.isfinite(m)) or m.min() < 0 or m.max() > 1:
            raise SceneError(f"mask {v} must hold finite values in [0, 1]")
        out.append(m)
    return out


def fit_geometry(scene: Scene, targets, *, free: Sequence[str], fixed: Mapping[str, Any] | None = None,
                 init: Mapping[str, Any] | None = None, cameras=None, coverage="soft", schedule=None,
                 steps: int = 150, refine: int = 15, lr: Mapping[str, float] | None = None, masks=None,
                 silhouette_weight: float = 1.0, regularizer: str = "laplacian", regularizer_weight: float = 1.0,
                 shader: str = "phong", terms="combined", rgb=None, headroom: float = 1.5, report: bool = True,
                 noise_floor: float = 1 / 255, tolerances: Mapping[str, float] | None = None,
                 callback: Callable[[dict], None] | None = None, progress: bool = False, restarts: int = 4,
                 restart_scale: float = 5e-4, seed: int = 0, light_search: bool = True, noise: float | None = None,
                 encoding: str = "linear", normal_weight: float = 0.0, points=None, chamfer_weight: float = 1.0,
                 **unsupported):
    """Fit cameras, pose and/or vertices (and appearance) to target images (see the module docstring).

    Args:
      scene: mesh, background, and the start of every free parameter (the camera if ``cameras`` is None).
      targets: [M, N, 3], [V, M, N, 3] or a list, one per camera (hard renders or photographs), or None
        with ``masks`` (silhouettes only).
      free: names from :data:`GEOMETRY_NAMES` and :data:`fitting.params.NAMES`.
      fixed, rgb: as :func:`fitting.fit` (appearance names only).
      init: {name: start value} of free parameters (default: the scene's values; for "camera" [V, 6],
        "pose" [6] and "vertices" [Vn, 3], zeros: the corrections of ``physical``).
      cameras: the starting cameras (None: ``scene.camera``).
      coverage: "soft" (default) or a :class:`jaxshade.Soft`: the model's coverage (stages may override).
      schedule: sequence of :class:`Stage` (default :func:`default_schedule` of ``steps``: Gauss-Newton
        stages for cameras and pose, Adam stages when vertices are free).
      steps: total Adam steps of the default schedule.
      refine: Gauss-Newton iterations after Adam on every free parameter but the vertices (0: none).
      lr: {group: Adam learning rate} overriding :data:`DEFAULT_LR`.
      masks: optional target silhouettes [M, N] per view in [0, 1]; silhouette_weight: their weight.
      regularizer: "laplacian" (uniform), "cotangent" or "edge" (free vertices); regularizer_weight: its weight.
      normal_weight: free vertices: the weight of the fitted mesh's normal consistency
        (:func:`fitting.shape.normal_consistency`, PyTorch3D's: 1 - cos between neighboring faces' normals,
        averaged over interior edges); 0: the term is not computed.
      points: free vertices: target points float [P, 3] (scene units; a scan, a point cloud, another mesh's
        vertices): adds ``chamfer_weight`` times the Chamfer distance (:func:`fitting.shape.chamfer_distance`,
        in squared bounding radii) between the fitted surface (4 points a face, area-weighted:
        :func:`fitting.shape.surface_points`) and them, beside the images; None: no such term.
      shader, terms: the forward model (as :func:`jaxshade.render`).
      headroom: capacity factor of every plan.
      report: compute the uncertainty report and its verdict (:func:`fitting.geometry_verdict.geometry_verdict`:
        a suspect fit calls no parameter identifiable); noise_floor, tolerances: as
        :func:`fitting.report.build_report`.
      noise: the targets' noise standard deviation, if known (the verdict's; default: estimated from the
        targets).
      restarts: cameras and pose: while the loss is above ``(0.1 * noise_floor) ** 2`` (a residual RMS
        of a tenth of the noise floor), run the schedule's last stages (:func:`_restart_stages`) and the
        refinement again, at most this many times, each from the best point so far moved by a random
        ``restart_scale`` per coordinate (standard deviation, physical units: radians, camera distances,
        bounding radii; 5e-4 moves an eye by about 1e-3 of its distance); the lowest loss is kept (0: none).
        A fit of a noisy photograph never reaches that loss, so it runs them all.
      seed: the restarts' random moves (and the light search's starts).
      light_search: with free light positions, cameras or pose, and target images: first fit everything
        but the light positions from the scene's lights, then search the appearance (lights included) with
        :func:`fitting.fit`'s global light search on the views so found, then fit everything from there
        (the schedule's last stages, :func:`_restart_stages`): see :func:`_search_lights_first`.
        False: one local fit of everything from the scene's values.
      callback: called after every step with {"phase", "stage", "step", "loss" (before the step),
        "physical" (the parameters after it)}; raising
        KeyboardInterrupt stops the fit (best so far, ``interrupted=True``).
    Returns:
      :class:`GeometryResult`.
    Raises:
      OptionError / SceneError for bad input; :class:`FitDiverged` when a step produced an invalid geometry;
      :class:`jaxshade.CompileLimitError` when the process is too near Linux's memory-mapping limit to
      compile the fit's programs (a fresh process per mesh avoids it).
    """
    t_start = time.perf_counter()
    check_mappings(what="this geometry fit")
    for k in ("starts", "keep", "explore", "polish", "adam_pixels", "robust", "raster", "pad_to", "truth"):
        unsupported.pop(k, None)  # options of the appearance fit that a geometry fit has no use for
    if unsupported:
        raise OptionError(f"option(s) {sorted(unsupported)} are not options of a geometry fit")
    if not isinstance(scene, Scene):
        raise OptionError(f"fit expects a jaxshade.Scene, got {type(scene).__name__}")
    app_free, geo_free = _split_free(free, fixed)
    if not geo_free:
        raise OptionError("fit_geometry needs a geometry name in free: one of " + str(GEOMETRY_NAMES))
    soft = _soft_coverage(coverage)
    cams = as_camera_list(cameras, scene)
    if len({c.near for c in cams}) > 1:
        raise OptionError("all cameras of a fit must share one near plane")
    if int(steps) != steps or steps < 0 or int(refine) != refine or refine < 0:
        raise OptionError(f"need integer steps >= 0 and refine >= 0, got steps={steps!r}, refine={refine!r}")
    if regularizer not in REGULARIZERS:
        raise OptionError(f"unknown regularizer {regularizer!r}: choose from {REGULARIZERS}")
    for name, w in (("regularizer_weight", regularizer_weight), ("silhouette_weight", silhouette_weight),
                    ("headroom", headroom)):
        if not (isinstance(w, (int, float, np.floating)) and w >= 0 and math.isfinite(w)):
            raise OptionError(f"{name} must be a non-negative number, got {w!r}")
    if headroom < 1:
        raise OptionError(f"headroom must be >= 1, got {headroom!r}")
    lrs = _check_lr(lr)
    if int(restarts) != restarts or restarts < 0:
        raise OptionError(f"restarts must be an integer >= 0, got {restarts!r}")
    if not (isinstance(restart_scale, (int, float, np.floating)) and 0 < restart_scale < math.inf):
        raise OptionError(f"restart_scale must be a positive number, got {restart_scale!r}")
    if init is not None and not isinstance(init, Mapping):
        raise OptionError(f"init must be a dict {{name: value}} for a geometry fit, got {init!r}")
    if init:
        bad = [n for n in init if n not in app_free and n not in geo_free]
        if bad:
            raise OptionError(f"init given for {bad}, which are not free parameters")
    imgs = None if targets is None else check_targets(targets, cams)
    mks = _check_masks(masks, cams)
    target_points = check_shape_options(normal_weight=normal_weight, points=points, chamfer_weight=chamfer_weight,
                                        vertices="vertices" in geo_free)
    if imgs is None and mks is None:
        raise OptionError("give targets, masks, or both")
    method = "adam" if "vertices" in geo_free else "gauss-newton"
    stages = _check_schedule(default_schedule(steps, cams, method=method, coverage=soft) if schedule is None
                             else schedule, cams)
    from jaxshade.lighting import parse_terms
    from jaxshade.shading import check_shader

    check_shader(shader, scene)
    check_no_shadows(scene)
    terms = parse_terms(terms)
    for cam in cams:
        js.validate_scene(scene.replace(camera=cam))
    if not isinstance(light_search, bool):
        raise OptionError(f"light_search must be True or False, got {light_search!r}")
    if check_encoding(encoding) != "linear":  # measured: a 5% camera fit of the cat's sRGB target diverges (12%)
        raise OptionError("geometry fits (camera, pose, vertices) take linear targets for now: decode sRGB targets "
                          "with jaxshade.srgb_to_linear first (jaxshade fit: --encoding linear for linear PNGs)")
    if noise is not None and not (isinstance(noise, (int, float, np.floating)) and 0 <= noise < math.inf):
        raise OptionError(f"noise must be a standard deviation >= 0, got {noise!r}")
    if light_search and "light_positions" in app_free and "vertices" not in geo_free and imgs is not None:
        return _search_lights_first(
            scene, targets, t_start=t_start, stages=stages, free=free, fixed=fixed, init=init, cameras=cams,
            coverage=coverage, steps=steps, refine=refine, lr=lr, masks=masks, silhouette_weight=silhouette_weight,
            shader=shader, terms=terms, rgb=rgb, headroom=headroom, report=report, noise_floor=noise_floor,
            tolerances=tolerances, callback=callback, progress=progress, restarts=restarts,
            restart_scale=restart_scale, seed=seed, noise=noise, encoding=encoding)

    dt = scene.mesh.verts.dtype
    frame = P.object_frame(scene)
    aspec, values = P.make_spec(scene, app_free or ("ka",), fixed=fixed, rgb=rgb)
    if not app_free:
        aspec = dataclasses.replace(aspec, free=())
    spec = GeometrySpec(appearance=aspec, geometry=geo_free, views=len(cams), num_verts=scene.mesh.num_verts)
    phys0 = {n: jnp.asarray(values[n] if not (init and n in init) else
                            P._coerce(n, init[n], aspec.shape(n), dt), dt) for n in app_free}
    for n in geo_free:
        phys0[n] = _geometry_init(n, (init or {}).get(n), spec._geo_shape(n), dt)
    fixed_vals = {k: jnp.asarray(v, dt) for k, v in values.items()}
    reg_np = regularizer_data(regularizer, np.asarray(scene.mesh.verts, np.float64), np.asarray(scene.mesh.faces),
                              scene.mesh.num_verts)
    reg = {k: jnp.asarray(v, dt) if v.dtype.kind == "f" else jnp.asarray(v) for k, v in reg_np.items()}
    distances = jnp.asarray([np.linalg.norm(np.asarray(c.eye, np.float64) - np.asarray(c.target, np.float64))
                             for c in cams], dt)
    weights = jnp.asarray([1.0, float(silhouette_weight), float(regularizer_weight)], dt)
    static = _Static(spec=spec, shader=shader, terms=terms, regularizer=regularizer, silhouettes=mks is not None,
                     rgb=imgs is not None, encoding=encoding, normals=float(normal_weight) > 0,
                     chamfer=target_points is not None)
    shape_data = shape_loss_data(scene.mesh.faces, points=target_points, normal_weight=normal_weight,
                                 chamfer_weight=chamfer_weight, normals=static.normals, dtype=dt)

    def stage_data(k: int, cover, blur: float = 0.0):
        scaled = tuple(_scaled(c, k) for c in cams)
        pixels = {n: jnp.asarray(v, dt) for n, v in _pixel_scales(spec, scaled, frame, distances).items()}
        return _Data(mesh=scene.mesh, cameras=scaled, distances=distances,
                     targets=tuple(jnp.asarray(_box_down(t, k), dt) for t in imgs) if imgs is not None else (),
                     masks=tuple(jnp.asarray(_box_down(m, k), dt) for m in mks) if mks is not None else (),
                     fixed=fixed_vals, frame=frame, soft=cover, background=jnp.asarray(scene.background, dt), reg=reg,
                     weights=weights, pixels=pixels, kernel=jnp.asarray(gaussian_kernel(float(blur)), dt),
                     directional=scene.directional, environment=scene.environment, shape=shape_data)

    t_prep = time.perf_counter() - t_start
    phys = {k: jnp.asarray(v, dt) for k, v in phys0.items()}  # the state between stages (physical)
    group = {k: ("appearance" if k in P.NAMES else k) for k in phys}
    history, times, stage_ends, plans_used, traces = [], [], [], {}, {}
    best = {"loss": np.inf, "phys": phys, "stage": None}
    interrupted = False
    final_data = None
    last_soft = soft  # the coverage of the last soft stage (the report's Jacobian after a hard one)
    global_step = 0

    def result_of(phys, loss, rep=None, iterations=0, timings=None, restarts_run=0):
        verts, fitted = _geometry(spec, phys, stage_data(1, soft))
        mat, lights, amb = P.assemble({k: v for k, v in phys.items() if k in P.NAMES}, fixed_vals)
        sc = scene.replace(mesh=dataclasses.replace(scene.mesh, verts=verts), material=mat, lights=lights,
                           ambient=amb, camera=fitted[0])
        return GeometryResult(scene=sc, cameras=list(fitted), material=mat, lights=lights, ambient=amb,
                              physical={k: np.asarray(v) for k, v in phys.items()}, loss=float(loss),
                              history=np.asarray(history, np.float64), stage_ends=list(stage_ends),
                              times=np.asarray(times, np.float64), report=rep, plans=dict(plans_used),
                              traces=dict(traces), interrupted=interrupted, seconds=time.perf_counter() - t_start,
                              timings=timings or {}, spec=spec, iterations=iterations, restarts=restarts_run)

    def best_so_far():
        return result_of(best["phys"], best["loss"])

    def notify(info):
        if callback is not None:
            callback(info)

    def gauss_newton(data, phys, iters, stage, level=(1, 0.0)):
        """Levenberg-Marquardt from ``phys`` on ``data``, made by ``stage_data(*level)`` (scale, blur):
        (phi, residuals, Jacobian, iterations, rows): a hard stage fits interior rows (:func:`_interior_rows`,
        bool [R]; rows None: every residual)."""
        rest = {k: v for k, v in phys.items() if k == "vertices"}
        res = data.cameras[0].resolution
        jkey = ("jacobian", static, res, len(cams), type(data.soft), getattr(data.soft, "mode", None))
        jac = js.Replanner(_residuals_and_jacobian,
                           lambda st, phi, rest, d: _views(spec, dict(spec.unflatten(phi), **rest), d),
                           coverage=_coverage_arg(data.soft), headroom=headroom, static_argnums=(0,),
                           plan=_LAST_PLANS.get(jkey))

        def evaluate(phi):
            r, J = jac(static, jnp.asarray(phi, dt), rest, data)
            return np.asarray(r, np.float64), np.asarray(J, np.float64)

        phi = np.asarray(spec.flatten(phys), np.float64)
        try:
            r, J = evaluate(phi)
            it = 0
            keep = None
            if iters > 0 and data.soft is not None:
                phi, r, J, it = _levenberg_marquardt(spec, phi, r, J, evaluate, iters, data, rest, global_step,
                                                     best_so_far, notify, history, times, t_start, stage=stage)
            elif iters > 0:  # a hard stage: rounds of interior rows (the rows change as the fit moves)
                edge = last_soft.replace(straight_through=False)
                scale = _residual_scale(static, data.cameras, weights)
                for _ in range(HARD_ROUNDS):
                    at = dict(spec.unflatten(jnp.asarray(phi, dt)), **rest)
                    # the soft residuals through the soft stages' compiled Jacobian program (its Jacobian is
                    # not needed; a residual-only program would cost a compile of its own)
                    _, r_soft, *_ = gauss_newton(stage_data(level[0], edge, level[1]), at, 0, f"{stage} (edges)",
                                                   level)
                    new_keep = _interior_rows(r, r_soft, scale)
                    if keep is not None and np.array_equal(new_keep, keep):
                        break
                    keep = new_keep
                    phi, r, J, n = _levenberg_marquardt(spec, phi, r, J, evaluate, iters - it, data, rest,
                                                        global_step + it, best_so_far, notify, history, times,
                                                        t_start, stage=stage, keep=keep)
                    it += n
                    if it >= iters:
                        break
        finally:
            _remember(jkey, jac.plan)
            plans_used[stage] = list(jac.plans)
            traces[stage] = jac.traces
        return phi, r, J, it, keep

    def run_stages(indexed, phys):
        """Run the stages ``[(index, Stage)]`` from ``phys``; returns the parameters after the last."""
        nonlocal final_data, last_soft, global_step
        for si, stage in indexed:
            cover = soft if stage.coverage is None else _soft_coverage(stage.coverage, hard=True)
            data = stage_data(int(stage.scale), cover, float(stage.blur))
            final_data = data
            last_soft = last_soft if cover is None else cover
            if stage.method == "gauss-newton":
                if spec.size:
                    phi, _, _, it, _ = gauss_newton(data, phys, int(stage.steps), si,
                                                    (int(stage.scale), float(stage.blur)))
                    phys = dict(spec.unflatten(jnp.asarray(phi, dt)), **{k: v for k, v in phys.items()
                                                                        if k == "vertices"})
                    global_step += it
                stage_ends.append(len(history))
                continue
            key = (static, data.cameras[0].resolution, len(cams), type(cover), getattr(cover, "mode", None))
            first = _LAST_PLANS.get(key)
            if first is None and "vertices" in spec.geometry:  # room for the deforming mesh (fitting.shape)
                first = roomy_plans(plan_views(_views(spec, phys, data), soft=cover, headroom=headroom), data.cameras)
            step = js.Replanner(_adam_step, lambda st, u, o, l, d: _views(spec, _physical(spec, u, d), d),
                                coverage=cover, headroom=headroom, static_argnums=(0,), plan=first)
            u = {k: jnp.asarray(v, dt) for k, v in _unconstrained(phys, data).items()}
            opt_state = optax.scale_by_adam().init(u)
            n = int(stage.steps)
            sched = optax.cosine_decay_schedule(1.0, max(n, 1), alpha=0.05)
            for t in range(n):
                f = float(stage.lr) * float(sched(t))
                lr_t = {k: jnp.asarray(lrs[group[k]] * f, dt) for k in u}
                u_new, opt_new, val = step(static, u, opt_state, lr_t, data)
                val = float(val)
                history.append(val)
                times.append(time.perf_counter() - t_start)
                if val < best["loss"] or best["stage"] != si:  # a coarser stage's loss is not comparable
                    best.update(loss=val, phys=phys, stage=si)
                phys_new = _physical(spec, u_new, data)
                _check_step(spec, phys_new, data, global_step, f"Adam (stage {si})", best_so_far)
                u, opt_state, phys = u_new, opt_new, phys_new
                global_step += 1
                notify({"phase": "adam", "stage": si, "step": t, "loss": val, "physical": phys})
            _remember(key, step.plan)
            plans_used[si] = list(step.plans)
            traces[si] = step.traces
            stage_ends.append(len(history))
        return phys

    t0 = time.perf_counter()
    try:
        phys = run_stages(list(enumerate(stages)), phys)
    except KeyboardInterrupt:
        interrupted = True
    t_adam = time.perf_counter() - t0

    # final point of the Adam phase: the last iterate (its loss was not evaluated) or the best seen
    phys = phys if not interrupted else best["phys"]
    t1 = time.perf_counter()
    data = stage_data(1, final_data.soft if final_data is not None else soft)
    rest = {k: v for k, v in phys.items() if k == "vertices"}
    phi = np.asarray(spec.flatten(phys), np.float64)
    iterations = 0
    r = J = rows = None
    candidates = []  # (phi, residuals) of the refinement and of every restart: the verdict's gap
    if spec.size and not interrupted and (refine > 0 or report):
        try:
            phi, r, J, iterations, rows = gauss_newton(data, phys, refine, "refine")
            candidates.append((phi, r))
        except KeyboardInterrupt:
            interrupted = True
    t_refine = time.perf_counter() - t1
    t_restart = time.perf_counter()
    restarts_run = 0
    tail = _restart_stages(stages)
    restart_below = (0.1 * float(noise_floor)) ** 2
    if (restarts and tail and r is not None and not interrupted and "vertices" not in geo_free
            and float(r @ r) > restart_below):
        # the last stages again from the best point moved by about restart_scale (physical units): a stop a
        # fraction of a pixel from the truth (a part thinner than a pixel on the wrong side of a pixel
        # center, a bump of an aliased texture) is a local minimum, and a new start nearby often leaves it
        rng = np.random.default_rng(seed)
        best_fit = (float(r @ r), phi, r, J, rows)
        try:
            for _ in range(int(restarts)):
                start = dict(spec.unflatten(jnp.asarray(best_fit[1], dt)))
                for k in ("camera", "pose"):
                    if k in start:
                        jump = rng.normal(size=start[k].shape) * float(restart_scale)
                        start[k] = start[k] + jnp.asarray(jump, dt)
                moved = run_stages(tail, start)
                phi2, r2, J2, it2, rows2 = gauss_newton(data, moved, refine, "refine")
                candidates.append((phi2, r2))
                iterations += it2
                restarts_run += 1
                if float(r2 @ r2) < best_fit[0]:
                    best_fit = (float(r2 @ r2), phi2, r2, J2, rows2)
                if best_fit[0] <= restart_below:
                    break
        except KeyboardInterrupt:
            interrupted = True
        _, phi, r, J, rows = best_fit
    t_restart = time.perf_counter() - t_restart
    if spec.size:
        phys = dict(spec.unflatten(jnp.asarray(phi, dt)), **rest)
    t2 = time.perf_counter()
    rep = None
    if report and r is not None and not interrupted and data.soft is None:
        # the hard image's Jacobian has no silhouette term: the report's comes from the last soft coverage
        # (with straight_through, the residuals are the same hard-image ones)
        _, r, J, *_ = gauss_newton(stage_data(1, last_soft), phys, 0, "report")
    if report and not interrupted and (r is not None or not spec.size):  # vertices alone: the verdict only
        rep = _report(spec, phi, r, J, rows, candidates, scale=_residual_scale(static, cams, weights),
                      layout=_layout(static, cams), fitted=result_of(phys, np.nan), cameras=cams,
                      distances=np.asarray(distances, np.float64), targets=imgs, masks=mks, noise=noise,
                      shader=shader, terms=terms, frame=frame, fixed=values, noise_floor=noise_floor,
                      tolerances=tolerances, encoding=static.encoding)
    reg_term = 0.0
    if "vertices" in phys:
        verts, _ = _geometry(spec, phys, data)
        # the module's regularizer function (the argument of the same name is its kind)
        reg_term = float(regularizer_weight) * float(globals()["regularizer"](static.regularizer, verts, data.reg,
                                                                              frame.radius))
        reg_term += float(shape_loss(verts, data.mesh.faces, data.shape, frame.radius, normals=static.normals,
                                     chamfer=static.chamfer))
    loss = float(r @ r) + reg_term if r is not None else (history[-1] if history else float("nan"))
    timings = {"prepare": t_prep, "adam": t_adam, "refine": t_refine, "restarts": t_restart,
               "report": time.perf_counter() - t2}
    return result_of(phys, loss, rep, iterations, timings, restarts_run)


def _layout(static: _Static, cams) -> list:
    """Per view, the residual blocks of :func:`_objective` in order ("rgb", "silhouette")."""
    return [["rgb"] * static.rgb + ["silhouette"] * static.silhouettes for _ in cams]


def _restart_gap(spec: GeometrySpec, phi, candidates, pixel, frame: P.Frame):
    """The chi-square numerator of the verdict's gap: the pixel residual sum of squares of the best candidate
    (refinement or restart: (phi, weighted residuals)) that ended more than two tolerances from ``phi`` in
    some parameter, minus that of the kept one; None when every candidate ended within them."""
    tol = _scales(spec, np.asarray(phi, np.float64), np.asarray(frame.center, np.float64))
    rss = [(float(np.sum((np.asarray(rc, np.float64) * pixel) ** 2)), np.asarray(pc, np.float64))
           for pc, rc in candidates]
    if not rss:
        return None
    kept = min(rss, key=lambda c: float(np.max(np.abs(c[1] - phi) / tol, initial=0.0)))[0]
    others = [c for c, pc in rss if np.max(np.abs(pc - phi) / tol, initial=0.0) > 2.0]
    return min(others) - kept if others else None


def _report(spec: GeometrySpec, phi, r, J, rows, candidates, *, scale, layout, fitted: "GeometryResult", cameras,
            distances, targets, masks, noise, shader, terms, frame: P.Frame, fixed, noise_floor,
            tolerances, encoding: str = "linear") -> Report:
    """The report of a geometry fit at ``phi``: the uncertainty of the residuals the last refinement fitted
    (``rows``, bool [R], or None: every one; ``r``, ``J`` weighted, ``scale`` [R] their weights), the verdict
    (:func:`fitting.geometry_verdict.geometry_verdict`, with the gap to the ``candidates`` that ended
    elsewhere and, for 8-bit targets, their rounding patterns in the covariance) and the fit in scene units
    (:func:`fitting.geometry_verdict.scene_units`, on ``report.geometry``)."""
    from .geometry_verdict import geometry_verdict, scene_units, systematic_rows

    pixel = np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0), 0.0)  # weighted residuals -> pixel units
    verdict, renders = geometry_verdict(fitted.scene, fitted.cameras, targets, masks=masks, shader=shader,
                                        terms=terms, noise=noise, encoding=encoding,
                                        rss_gap=_restart_gap(spec, phi, candidates, pixel, frame))
    if r is None:  # nothing but vertices free (not in the report): the hard residuals, no parameter
        judged = targets if targets is not None else [np.asarray(m, np.float64)[..., None] for m in masks]
        r = np.concatenate([(img if targets is not None else cov[..., None].astype(np.float64)).reshape(-1)
                            - np.asarray(t, np.float64).reshape(-1) for (img, cov, _), t in zip(renders, judged)])
        scale, rows, J, layout = np.ones_like(r), None, np.zeros((r.size, 0)), None
        pixel = scale
    used = scale > 0 if rows is None else (np.asarray(rows, bool) & (scale > 0))
    S = systematic_rows(renders, targets, layout) if targets is not None and layout is not None else None
    rep = build_report(spec, phi, r[used] * pixel[used], J[used] * pixel[used, None], frame=frame, fixed=fixed,
                       noise_floor=noise_floor, tolerances=tolerances, verdict=verdict,
                       systematic=None if S is None else S[used])
    rep.geometry = scene_units(spec, phi, rep.covariance, cameras, distances, frame)
    return rep


def _search_lights_first(scene: Scene, targets, *, t_start: float, stages, free, fixed, init, cameras, seed,
                         report, progress, callback, restarts, **options) -> "GeometryResult":
    """A geometry fit with free light positions in three fits (``light_search=True`` of :func:`fit_geometry`).

    A local fit of lights and geometry together stalls where a light's start is wrong: the camera or pose
    turns to explain the light's highlights and shadows, and both stop in a wrong minimum (measured on the
    cat, a 5% camera error and lights moved by 10%: 4 of 5 starts failed, with lights off by 28% to 800x
    of their distance). Instead:

    1. everything but the light positions, from the scene's lights (the schedule ``stages``, no restarts:
       with wrong lights the loss does not reach the restart threshold): silhouettes and shading place
       the views to a fraction of a pixel;
    2. the appearance (all free appearance names) on the views of 1, by :func:`fitting.fit`: its global
       light search (lighting-basis guesses, many starts) does not start from the scene's lights;
    3. everything, from 1's geometry and 2's appearance: the last stages of the schedule
       (:func:`_restart_stages`, all of it if none) and the refinement, restarts and report as usual.

    Returns 3's :class:`GeometryResult`, with ``seconds`` of all three, ``timings["light_search"]`` (1 and
    2) and ``search`` {"geometry_loss", "appearance_loss", "seconds"}; after an interrupt in 1, 1's.
    """
    from .solve import fit as fit_appearance

    first = tuple(n for n in free if n != "light_positions")
    init = dict(init or {})
    common = dict(options, fixed=fixed, cameras=cameras, light_search=False, seed=seed, progress=progress,
                  callback=callback)
    geo = fit_geometry(scene, targets, free=first, init={k: v for k, v in init.items() if k in first} or None,
                       schedule=stages, report=False, restarts=0, **common)
    if geo.interrupted:  # a KeyboardInterrupt (the callback's): the best so far, lights as given
        return dataclasses.replace(geo, seconds=time.perf_counter() - t_start)
    app_free = tuple(n for n in free if n in P.NAMES)
    app = fit_appearance(geo.scene, targets, free=app_free, fixed=fixed, cameras=geo.cameras,
                         shader=options["shader"], terms=options["terms"], rgb=options["rgb"], seed=seed,
                         report=False, progress=progress, encoding=options["encoding"])
    t_search = time.perf_counter() - t_start
    start = scene.replace(material=app.material, lights=app.lights, ambient=app.ambient)
    tail = [st for _, st in _restart_stages(stages)] or list(stages)
    out = fit_geometry(start, targets, free=free, init={k: geo.physical[k] for k in geo.physical
                                                        if k in GEOMETRY_NAMES},
                       schedule=tail, report=report, restarts=restarts, **common)
    return dataclasses.replace(out, seconds=time.perf_counter() - t_start,
                               timings=dict(out.timings, light_search=t_search),
                               search={"geometry_loss": geo.loss, "appearance_loss": app.loss, "seconds": t_search})


def _restart_stages(stages) -> list:
    """[(index, Stage)]: what a restart runs again: the trailing full-size Gauss-Newton stages, from the first
    of them with straight-through or hard coverage (the default schedule's last three) if there is one."""
    tail = []
    for si in range(len(stages) - 1, -1, -1):
        st = stages[si]
        if st.method != "gauss-newton" or int(st.scale) != 1:
            break
        tail.insert(0, (si, st))

    def sharp(st):
        cov = None if st.coverage is None else _soft_coverage(st.coverage, hard=True)
        return st.coverage is not None and (cov is None or bool(getattr(cov, "straight_through", False)))

    first = next((i for i, (_, st) in enumerate(tail) if sharp(st)), 0)
    return tail[first:]


#: rounds of a hard stage: its rows are chosen again where the last round converged (at most this many rounds)
HARD_ROUNDS = 3
#: a hard stage leaves out residuals above ``max(k sigma, floor)`` (pixel units; sigma: 1.4826 times the
#: median of the interior nonzero ones): pixels that show another face than the target's
HARD_OUTLIER_K, HARD_OUTLIER_FLOOR = 6.0, 0.1


def _interior_rows(r_hard, r_soft, scale, tol: float = 1e-6):
    """bool [n]: the residuals of pixels no silhouette edge blends (soft equals hard to ``tol`` in pixel units)
    and not outliers (:data:`HARD_OUTLIER_K`: a sub-pixel part on the wrong side of a pixel center, which
    no edge blend sees).

    What a hard stage fits: there the hard image is smooth in the geometry and its Jacobian exact (the
    shading of each pixel), and its residuals vanish at the truth. Pixels next to a silhouette are left out:
    a pixel on the wrong side of one has a large residual and no gradient toward the change, and its
    neighbors' (soft) rows with residual 0 would pin every step (measured on the generated blob: the
    straight-through stage moves 7% of the remaining error per iteration; one hard iteration on every pixel,
    a first version of this stage, brought it from 1.6e-3 to 5e-5 of the distance).
    """
    safe = np.where(scale > 0, scale, 1.0)
    interior = (np.abs(r_hard - r_soft) <= tol * scale) & (scale > 0)
    px = np.abs(r_hard) / safe
    nz = px[interior & (px > 0)]
    sigma = 1.4826 * float(np.median(nz)) if nz.size else 0.0
    return interior & (px <= max(HARD_OUTLIER_K * sigma, HARD_OUTLIER_FLOOR))


def _levenberg_marquardt(spec, phi, r, J, evaluate, iters, data, rest, step0, best_fn, notify, history, times,
                         t_start, tol: float = 1e-12, stage=None, keep=None):
    """Projected Levenberg-Marquardt (Marquardt scaling) from ``phi``; returns (phi, r, J, iterations).

    ``keep``: None (every residual), or bool [n]: the residuals the cost and the steps use (a hard stage's
    interior pixels, see :func:`_interior_rows`); ``history`` records the full cost either way.
    """
    lo, hi = spec.bounds()
    w = np.ones_like(r) if keep is None else keep.astype(np.float64)
    cost = float((r * w) @ (r * w))
    mu = 1e-3
    it = 0
    while it < iters:
        for delta, mu in damped_steps(J * w[:, None], r * w, mu, tries=10):  # noqa: B007, B020 (the damping carries over)
            new = np.clip(phi + delta, lo, hi)
            _check_step(spec, dict(spec.unflatten(jnp.asarray(new)), **rest), data, step0 + it, "Gauss-Newton",
                        best_fn)
            r2, J2 = evaluate(new)
            cost2 = float((r2 * w) @ (r2 * w))
            if np.isfinite(cost2) and cost2 < cost:
                break  # accepted
        else:  # no damping decreases the cost
            break
        decrease = cost - cost2
        phi, r, J, cost = new, r2, J2, cost2
        mu = max(mu / 4, 1e-12)
        it += 1
        history.append(float(r @ r))
        times.append(time.perf_counter() - t_start)
        notify({"phase": "refine", "stage": None if stage == "refine" else stage, "step": it - 1,
                "loss": history[-1], "physical": dict(spec.unflatten(jnp.asarray(phi)), **rest)})
        if decrease <= tol * max(cost, 1e-300) or cost <= 1e-20:
            break
    return phi, r, J, it


# ----------------------------------------------------------------------------- shape metrics
def chamfer_and_normals(verts_a, faces_a, verts_b, faces_b, *, samples: int = 5000, seed: int = 0):
    """Symmetric Chamfer distance (mean squared nearest-neighbor distance, both ways, as PyTorch3D's
    ``chamfer_distance``) and normal consistency (mean |cos| between the normals of nearest neighbors) of
    points sampled uniformly on two meshes. NumPy; returns (chamfer, normal_consistency)."""
    rng = np.random.default_rng(seed)

    def sample(v, f):
        v, f = np.asarray(v, np.float64), np.asarray(f)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        cr = np.cross(b - a, c - a)
        area = np.linalg.norm(cr, axis=1)
        k = rng.choice(len(f), samples, p=area / area.sum())
        s, t = rng.uniform(size=(2, samples))
        su = np.sqrt(s)
        pts = (1 - su)[:, None] * a[k] + (su * (1 - t))[:, None] * b[k] + (su * t)[:, None] * c[k]
        return pts, cr[k] / np.maximum(area[k], 1e-300)[:, None]

    pa, na = sample(verts_a, faces_a)
    pb, nb = sample(verts_b, faces_b)

    def nearest(p, q):
        out = np.empty(len(p), int)
        for i in range(0, len(p), 1024):
            d = ((p[i:i + 1024, None, :] - q[None]) ** 2).sum(-1)
            out[i:i + 1024] = np.argmin(d, axis=1)
        return out

    ab, ba = nearest(pa, pb), nearest(pb, pa)
    chamfer = float(np.mean(np.sum((pa - pb[ab]) ** 2, 1)) + np.mean(np.sum((pb - pa[ba]) ** 2, 1)))
    normal = float(0.5 * (np.mean(np.abs(np.sum(na * nb[ab], 1))) + np.mean(np.abs(np.sum(nb * na[ba], 1)))))
    return chamfer, normal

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
residual images (``blur``). The default (:func:`default_schedule`) is Gauss-Newton at a coarse level
and at full size for cameras and pose, then straight-through and hard stages at full size; Adam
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
from .poses import camera_correction, correct_camera, corrected_view, pose_vertices, rotation_matrix
from .report import Report, _scales, build_report
from .shape import (
    SMOOTH_MAX_VERTICES,
    check_shape_options,
    mesh_edges,
    roomy_plans,
    shape_loss,
    shape_loss_data,
    smooth_parametrization,
)

__all__ = ["GEOMETRY_NAMES", "REGULARIZERS", "STAGE_METHODS", "DEFAULT_LR", "DEFAULT_LARGE_STEPS", "LARGE_STEPS_LR",
           "TRACE_COUNTS", "Stage", "GeometryResult",
           "GeometryOptions",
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
#: the default ``large_steps`` (lambda of the vertices' smooth parametrization) and the vertices' default
#: learning rate with it (pixels a step of ``u = A x``). Measured on the geometry benchmark's shape fit
#: (642 vertices, 4 views at 128^2, one light), Chamfer / normal consistency after 300 steps: no smoothing,
#: lr 0.5: 0.0072 / 0.975; lambda 10: lr 0.5 0.0041, 1 0.0037, 2 0.0036, 4 0.0028 / 0.993 (200 steps:
#: 0.0029), 8 0.0030; lambda 30, lr 0.5: 0.0045.
DEFAULT_LARGE_STEPS = 10.0
LARGE_STEPS_LR = 4.0
#: Traces of the jitted functions (a Python side effect at trace time; tests check one per plan).
TRACE_COUNTS = {"geometry_step": 0, "geometry_jacobian": 0, "geometry_residuals": 0}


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
        edges = mesh_edges(faces)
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
    """The coarse level: the first factor of (4, 2) that divides every resolution and leaves at least 32 pixels
    a side ([] where none does).

    One level, not both: each level is a Gauss-Newton program of its own to compile (11-12.5 s each at
    128^2 on the 2-core CPU with the edge walk unrolled). Measured on the framed cat at 128^2 (2026-12-25,
    a fresh process, one run each): with the 1/4 level alone a first camera fit took 28.2 s (16 programs,
    19.9 s compiling; 40.4 s in a second run at a higher load), with 1/4 and 1/2 57.1 s (18 programs,
    42.5 s), warm fits alike;
    the geometry benchmark's camera fits were 80/80 at the truth either way (docs/performance.md).
    """
    small = min(min(c.resolution) for c in cameras)
    return [k for k in (4, 2) if _divides(k, cameras) and small // k >= 32][:1]


def default_schedule(steps: int, cameras: Sequence[Camera], *, method: str = "adam",
                     coverage=None) -> tuple[Stage, ...]:
    """The default coarse-to-fine schedule: a coarse level, then full size, with the fit's coverage.

    Box-averaged hard targets at a coarse size are what edge-antialiased soft
    coverage models (a pixel's coverage of a box), so the level is consistent,
    and it sees the same motion as a fraction of fewer pixels: a wider basin
    for the same edge support, at a fraction of the cost. The coarse level is
    1/4 size, else 1/2, whichever first divides every resolution and leaves at
    least 32 pixels a side (:func:`_levels`; none where neither does).

    * ``method="adam"`` (the fitter's choice when vertices are free): every step at full size, one stage:
      each stage is a program of its own to compile (four views of a 1280-face mesh: about a minute on
      2 shared cores), and the pyramid did not fit better (measured on the geometry benchmark's shape
      fit, 300 steps, the same weights and learning rate: 1/4, 1/2 and full size, 941 s, Chamfer 0.0094;
      full size only, 0.0095).
    * ``method="gauss-newton"`` (cameras and pose, a few parameters each): Levenberg-Marquardt at every
      level, the coarse level first against residuals blurred by a Gaussian of 2 pixels at 1/4 size or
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
            out[g] = vec[k:k + n].reshape(shp)  # a NumPy vector stays NumPy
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


def _model_spec(spec: GeometrySpec) -> tuple[GeometrySpec, np.ndarray | None]:
    """(the spec the Gauss-Newton programs render, float64 [n, p] the embedding of the free vector in its vector).

    A fit of cameras or pose or both (no vertices) renders every view with a camera correction and the object
    with a pose, the free ones from ``phi`` and the others 0 (which changes nothing, bit for bit:
    :func:`fitting.poses.rotation_minus_identity`): the model is the same for a camera fit and a pose fit of
    one mesh, and with as many free parameters (6 for one view) their Jacobian programs are one program,
    its columns the directions of the free parameters (``jacfwd`` through ``embed @ phi``). With vertices
    free: the spec itself, no embedding."""
    if "vertices" in spec.geometry:
        return spec, None
    model = dataclasses.replace(spec, geometry=("camera", "pose"))
    labels, full = spec.labels(), model.labels()
    embed = np.zeros((model.size, spec.size))
    for j, name in enumerate(labels):
        embed[full.index(name), j] = 1.0
    return model, embed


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


def _check_lr(lr, smooth: bool = False) -> dict:
    """{group: learning rate}: :data:`DEFAULT_LR` (the vertices' :data:`LARGE_STEPS_LR` when ``smooth``) updated
    by ``lr``'s (checked)."""
    out = dict(DEFAULT_LR, **({"vertices": LARGE_STEPS_LR} if smooth else {}))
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
    kernel: jnp.ndarray  # [K]: the stage's normalized Gaussian residual blur (a single 1 in the middle: none)
    directional: Any = None  # the scene's directional lights and environment, held fixed (None: absent)
    environment: Any = None
    embed: Any = None  # [n, k]: the Gauss-Newton programs' model vector is ``embed @ phi`` (see _model_spec)
    shape: Any = None  # the shape loss terms' arrays and weights (fitting.shape.loss_data; None: none)
    smooth: Any = None  # (A, A^-1) [Vn, Vn] of the vertices' smooth parametrization (large_steps; None: none)


def gaussian_kernel(sigma: float, *, taps: int | None = None) -> np.ndarray:
    """Normalized 1-D Gaussian taps float64 [2 ceil(3 sigma) + 1] (``[1.0]`` for sigma 0), or [taps] (odd, at
    least that many) with zeros at both ends: every stage of a fit blurs with kernels of one length, so
    that a blurred and an unblurred stage run one compiled program (the kernel is data)."""
    h = math.ceil(3 * sigma) if sigma > 0 else 0
    if sigma <= 0:
        w = np.ones(1)
    else:
        x = np.arange(-h, h + 1, dtype=np.float64)
        w = np.exp(-0.5 * (x / sigma) ** 2)
        w = w / w.sum()
    if taps is None:
        return w
    if taps % 2 != 1 or taps < w.size:
        raise OptionError(f"a Gaussian of sigma {sigma} needs an odd number of taps >= {w.size}, got {taps}")
    pad = (taps - w.size) // 2
    return np.pad(w, pad)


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
    if data.smooth is not None and "vertices" in phys:  # u = A x: the vertex offsets x = A^-1 u
        phys["vertices"] = data.smooth[1] @ phys["vertices"]
    return phys


def _unconstrained(phys, data: "_Data"):
    u = P.to_unconstrained({k: v for k, v in phys.items() if k in P.NAMES}, data.frame)
    u.update({k: v * data.pixels[k] for k, v in phys.items() if k in GEOMETRY_NAMES})
    if data.smooth is not None and "vertices" in u:
        u["vertices"] = data.smooth[0] @ u["vertices"]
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


def _model_residuals(plans, static: _Static, phi, rest, data: _Data):
    """(residuals [R], dropped [V]) of the flat physical vector ``phi`` [p] of the free parameters (vertices in
    ``rest``): :func:`_objective` of ``static.spec``'s model vector ``data.embed @ phi`` (see :func:`_model_spec`)."""
    x = phi if data.embed is None else data.embed @ phi
    phys = dict(static.spec.unflatten(x), **rest)
    _, (dropped, res) = _objective(static, plans, phys, data)
    return jnp.concatenate(res), dropped


def _residuals_and_jacobian(plans, static: _Static, phi, rest, data: _Data):
    """Residuals [R] and their Jacobian [R, p] w.r.t. the flat physical vector ``phi`` [p] of the free parameters
    (vertices in ``rest``): the program renders ``static.spec``'s model vector ``data.embed @ phi`` (see
    :func:`_model_spec`), so camera and pose fits of one mesh run one program."""
    TRACE_COUNTS["geometry_jacobian"] += 1
    r, dropped = _model_residuals(plans, static, phi, rest, data)
    J = jax.jacfwd(lambda p: _model_residuals(plans, static, p, rest, data)[0])(phi)
    return (r, J), dropped


def _residuals(plans, static: _Static, phi, rest, data: _Data):
    """The residuals [R] of :func:`_residuals_and_jacobian` alone: what a Levenberg-Marquardt trial needs to be
    accepted or rejected (measured on the framed cat at 128^2, one view: 8 ms where the Jacobian program takes
    48 ms; see :data:`TRIAL_PROGRAM_PIXELS`)."""
    TRACE_COUNTS["geometry_residuals"] += 1
    return _model_residuals(plans, static, phi, rest, data)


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
@dataclasses.dataclass(frozen=True)
class _Host:
    """NumPy float64 copies of what the checks between steps read (no device dispatch in a step's check).

    verts [Vn, 3]; eyes, targets, ups [V, 3] of the starting cameras; distances [V]; center [3]; radius."""

    verts: np.ndarray
    eyes: np.ndarray
    targets: np.ndarray
    ups: np.ndarray
    distances: np.ndarray
    center: np.ndarray
    radius: float

    @classmethod
    def of(cls, mesh: Mesh, cams, distances, frame: P.Frame) -> "_Host":
        f = lambda a: np.asarray(a, np.float64)  # noqa: E731
        return cls(verts=f(mesh.verts), eyes=np.stack([f(c.eye) for c in cams]),
                   targets=np.stack([f(c.target) for c in cams]), ups=np.stack([f(c.up) for c in cams]),
                   distances=f(distances), center=f(frame.center), radius=float(frame.radius))


def _check_step(phys, host: _Host, step: int, phase: str, best_fn):
    """Raise :class:`FitDiverged` if the physical parameters after ``step`` are not finite or a camera degenerated
    (computed on the host in float64, :class:`_Host`)."""
    phys = {k: np.asarray(v, np.float64) for k, v in phys.items()}
    for name, a in phys.items():
        if not np.all(np.isfinite(a)):
            where = ""
            if name == "camera":
                where = f"[{int(np.argwhere(~np.isfinite(a))[0][0])}]"
            label = ("vertices" if name == "vertices" else name + where)
            raise FitDiverged(f"{phase} step {step} made {label} non-finite (NaN or Inf): the learning rate may be "
                              f"too large for this problem; the best parameters so far are on .best",
                              parameter=label, step=step, phase=phase, best=best_fn())
    verts, views = _host_geometry(phys, host)
    if not np.all(np.isfinite(verts)):
        raise FitDiverged(f"{phase} step {step} made the vertices non-finite", parameter="vertices", step=step,
                          phase=phase, best=best_fn())
    for v, (eye, tgt, _) in enumerate(views):
        if not (np.all(np.isfinite(eye)) and np.all(np.isfinite(tgt))) or \
                np.linalg.norm(eye - tgt) <= 1e-9 * float(host.distances[v]):
            raise FitDiverged(f"{phase} step {step} made camera[{v}] degenerate (eye {eye} equal to its target "
                              f"{tgt}, or not finite); the best parameters so far are on .best",
                              parameter=f"camera[{v}]", step=step, phase=phase, best=best_fn())


def _host_geometry(phys, host: _Host):
    """:func:`_geometry` on the host in float64: (vertices [Vn, 3], [(eye, target, up) [3] each per view])."""
    phys = {k: np.asarray(v, np.float64) for k, v in phys.items() if k in GEOMETRY_NAMES}
    verts = host.verts + host.radius * phys["vertices"] if "vertices" in phys else host.verts
    if "pose" in phys:
        verts = pose_vertices(verts, phys["pose"], host.center, host.radius, xp=np)
    views = list(zip(host.eyes, host.targets, host.ups))
    if "camera" in phys:
        views = [corrected_view(e, t, u, phys["camera"][v], float(host.distances[v]), xp=np)
                 for v, (e, t, u) in enumerate(views)]
    return verts, views


# ----------------------------------------------------------------------------- the fit
def _box_down(img: np.ndarray, k: int) -> np.ndarray:
    if k == 1:
        return img
    M, N = img.shape[:2]
    return img.reshape(M // k, k, N // k, k, *img.shape[2:]).mean(axis=(1, 3))


def _scaled(cam: Camera, k: int) -> Camera:
    M, N = cam.resolution
    return cam if k == 1 else dataclasses.replace(cam, resolution=(M // k, N // k))


def _device(x, dtype) -> jnp.ndarray:
    """``x`` as an array of ``dtype`` on the default device, cast on the host: ``jnp.asarray(x, dtype)`` and
    ``jnp.zeros`` compile a small conversion program for every new shape (about 20 of a first camera fit's
    programs were such), ``jax.device_put`` of a NumPy array none; the cast rounds as the device's does."""
    return jax.device_put(np.asarray(x, dtype))


def _unflattened(spec: "GeometrySpec", phi, dtype) -> dict:
    """``spec.unflatten(phi)`` of a NumPy vector, each part on the device as ``dtype`` (:func:`_device`: no slice
    or reshape program)."""
    return {k: _device(v, dtype) for k, v in spec.unflatten(np.asarray(phi)).items()}


def _geometry_init(name: str, value, shape: tuple, dtype) -> jnp.ndarray:
    """The start of a geometry parameter: zeros (no correction) or ``value`` (OptionError if malformed)."""
    if value is None:
        return _device(np.zeros(shape), dtype)
    a = np.asarray(value, np.float64)
    if a.shape != shape:
        raise OptionError(f"init for {name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise OptionError(f"init for {name} must be finite, got {value!r}")
    return _device(a, dtype)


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


@dataclasses.dataclass(frozen=True)
class GeometryOptions:
    """The options of :func:`fit_geometry`, checked when made (a bad value is an :class:`OptionError` naming it).

    Attributes:
      coverage: "soft" (default) or a :class:`jaxshade.Soft`: the model's coverage (stages may override).
      steps: total Adam steps of the default schedule (Gauss-Newton stages: ``max(10, steps // 4)``
        iterations each).
      refine: Gauss-Newton iterations after the schedule on every free parameter but the vertices (0: none).
      lr: {group: Adam learning rate} overriding :data:`DEFAULT_LR`.
      silhouette_weight: the weight of the masks' term.
      regularizer: "laplacian" (uniform), "cotangent" or "edge" (free vertices); regularizer_weight: its weight.
      normal_weight: free vertices: the weight of the fitted mesh's normal consistency
        (:func:`fitting.shape.normal_consistency`, PyTorch3D's: 1 - cos between neighboring faces' normals,
        averaged over interior edges); 0: the term is not computed.
      points: free vertices: target points float [P, 3] (scene units; a scan, a point cloud, another mesh's
        vertices): adds ``chamfer_weight`` times the Chamfer distance (:func:`fitting.shape.chamfer_distance`,
        in squared bounding radii) between the fitted surface (4 points a face, area-weighted:
        :func:`fitting.shape.surface_points`) and them, beside the images; None: no such term.
      large_steps: free vertices: lambda of the smooth parametrization of Nicolet et al.'s "Large Steps in
        Inverse Rendering of Geometry" (:func:`fitting.shape.smooth_parametrization`): Adam moves
        ``u = (I + lambda L) x`` and the fit renders ``x``, a step filtered over the mesh, with the vertices'
        learning rate :data:`LARGE_STEPS_LR` unless ``lr`` gives one; None: :data:`DEFAULT_LARGE_STEPS` on meshes
        of at most :data:`fitting.shape.SMOOTH_MAX_VERTICES` vertices (a dense inverse), else 0; 0:
        Adam moves the vertex offsets themselves (learning rate ``DEFAULT_LR["vertices"]``).
      shader, terms: the forward model (as :func:`jaxshade.render`); rgb: as :func:`fitting.fit`.
      headroom: capacity factor of every plan (>= 1).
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
      encoding: the targets' encoding: "linear" only for now (a named error otherwise).
      progress: show a progress bar (appearance fits of the light search).
    """

    coverage: Any = "soft"
    steps: int = 150
    refine: int = 15
    lr: Mapping[str, float] | None = None
    silhouette_weight: float = 1.0
    regularizer: str = "laplacian"
    regularizer_weight: float = 1.0
    shader: str = "phong"
    terms: Any = "combined"
    rgb: Any = None
    headroom: float = 1.5
    report: bool = True
    noise_floor: float = 1 / 255
    tolerances: Mapping[str, float] | None = None
    restarts: int = 4
    restart_scale: float = 5e-4
    seed: int = 0
    light_search: bool = True
    noise: float | None = None
    encoding: str = "linear"
    progress: bool = False
    normal_weight: float = 0.0
    points: Any = None
    chamfer_weight: float = 1.0
    large_steps: float | None = None

    def __post_init__(self):
        from jaxshade.lighting import parse_terms

        _soft_coverage(self.coverage)
        for name in ("steps", "refine", "restarts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise OptionError(f"{name} must be an integer >= 0, got {v!r}")
        if self.regularizer not in REGULARIZERS:
            raise OptionError(f"unknown regularizer {self.regularizer!r}: choose from {REGULARIZERS}")
        for name in ("regularizer_weight", "silhouette_weight", "headroom", "large_steps"):
            w = getattr(self, name)
            if w is None and name == "large_steps":
                continue
            if not (isinstance(w, (int, float, np.floating)) and w >= 0 and math.isfinite(w)):
                raise OptionError(f"{name} must be a non-negative number, got {w!r}")
        if self.headroom < 1:
            raise OptionError(f"headroom must be >= 1, got {self.headroom!r}")
        _check_lr(self.lr)
        if not (isinstance(self.restart_scale, (int, float, np.floating)) and 0 < self.restart_scale < math.inf):
            raise OptionError(f"restart_scale must be a positive number, got {self.restart_scale!r}")
        if not isinstance(self.light_search, bool):
            raise OptionError(f"light_search must be True or False, got {self.light_search!r}")
        if check_encoding(self.encoding) != "linear":  # measured: a 5% camera fit of the cat's sRGB target diverges
            raise OptionError("geometry fits (camera, pose, vertices) take linear targets for now: decode sRGB "
                              "targets with jaxshade.srgb_to_linear first (jaxshade fit: --encoding linear for "
                              "linear PNGs)")
        if self.noise is not None and not (isinstance(self.noise, (int, float, np.floating))
                                           and 0 <= self.noise < math.inf):
            raise OptionError(f"noise must be a standard deviation >= 0, got {self.noise!r}")
        object.__setattr__(self, "terms", parse_terms(self.terms))

    @classmethod
    def of(cls, options: Mapping[str, Any]) -> "GeometryOptions":
        """The options of ``options`` ({name: value}); the appearance fit's options a geometry fit has no use for
        (:data:`APPEARANCE_ONLY`) are dropped, any other unknown name is an :class:`OptionError`."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(k for k in options if k not in known and k not in APPEARANCE_ONLY)
        if unknown:
            raise OptionError(f"option(s) {unknown} are not options of a geometry fit")
        return cls(**{k: v for k, v in options.items() if k in known})


#: options of :func:`fitting.fit`'s appearance fit that a geometry fit accepts and ignores
APPEARANCE_ONLY = ("starts", "keep", "explore", "polish", "adam_pixels", "robust", "raster", "pad_to", "truth")


@dataclasses.dataclass(frozen=True)
class _Problem:
    """What a geometry fit fits: its inputs, checked, and the model's fixed parts (see :func:`_prepare`)."""

    scene: Scene
    cameras: tuple
    targets: list | None  # float64 [M, N, 3] per view
    masks: list | None  # float64 [M, N] per view
    free: tuple
    spec: GeometrySpec
    static: _Static
    start: dict  # {name: physical start value}
    values: dict  # the appearance values of the scene and fixed= (float64)
    fixed: dict  # the same as arrays of the scene's dtype
    reg: dict
    distances: jnp.ndarray  # [V]
    weights: jnp.ndarray  # [3]
    frame: P.Frame
    stages: tuple
    soft: Any  # the fit's coverage (a jaxshade.Soft)
    taps: int  # the length of every stage's residual blur kernel (one program for blurred and unblurred stages)
    embed: np.ndarray | None  # [n, p]: the free vector in the model's (_model_spec)
    shape: Any  # the shape loss terms' arrays and weights (fitting.shape.shape_loss_data)
    smooth: Any = None  # (A, A^-1) of the vertices' smooth parametrization (fitting.shape.smooth_parametrization)


def fit_geometry(scene: Scene, targets, *, free: Sequence[str], fixed: Mapping[str, Any] | None = None,
                 init: Mapping[str, Any] | None = None, cameras=None, masks=None, schedule=None,
                 callback: Callable[[dict], None] | None = None, **options) -> "GeometryResult":
    """Fit cameras, pose and/or vertices (and appearance) to target images (see the module docstring).

    Args:
      scene: mesh, background, and the start of every free parameter (the camera if ``cameras`` is None).
      targets: [M, N, 3], [V, M, N, 3] or a list, one per camera (hard renders or photographs), or None
        with ``masks`` (silhouettes only).
      free: names from :data:`GEOMETRY_NAMES` and :data:`fitting.params.NAMES`.
      fixed: as :func:`fitting.fit` (appearance names only).
      init: {name: start value} of free parameters (default: the scene's values; for "camera" [V, 6],
        "pose" [6] and "vertices" [Vn, 3], zeros: the corrections of ``physical``).
      cameras: the starting cameras (None: ``scene.camera``).
      masks: optional target silhouettes [M, N] per view in [0, 1].
      schedule: sequence of :class:`Stage` (default :func:`default_schedule` of ``steps``: Gauss-Newton
        stages for cameras and pose, Adam stages when vertices are free).
      callback: called after every step with {"phase", "stage", "step", "loss" (before the step),
        "physical" (the parameters after it)}; raising KeyboardInterrupt stops the fit (best so far,
        ``interrupted=True``).
      options: the fields of :class:`GeometryOptions` (coverage, steps, refine, lr, silhouette_weight,
        regularizer, regularizer_weight, shader, terms, rgb, headroom, report, noise_floor, tolerances,
        restarts, restart_scale, seed, light_search, noise, encoding, progress).
    Returns:
      :class:`GeometryResult`.
    Raises:
      OptionError / SceneError for bad input; :class:`FitDiverged` when a step produced an invalid geometry;
      :class:`jaxshade.CompileLimitError` when the process is too near Linux's memory-mapping limit to
      compile the fit's programs even after releasing jaxshade's programs (:func:`jaxshade.release_programs`).
    """
    t_start = time.perf_counter()
    check_mappings(what="this geometry fit")
    opts = GeometryOptions.of(options)
    if not isinstance(scene, Scene):
        raise OptionError(f"fit expects a jaxshade.Scene, got {type(scene).__name__}")
    app_free, geo_free = _split_free(free, fixed)
    if not geo_free:
        raise OptionError("fit_geometry needs a geometry name in free: one of " + str(GEOMETRY_NAMES))
    cams = as_camera_list(cameras, scene)
    imgs = None if targets is None else check_targets(targets, cams)
    if opts.light_search and "light_positions" in app_free and "vertices" not in geo_free and imgs is not None:
        stages = _check_schedule(_schedule_of(schedule, opts, geo_free, cams), cams)
        return _search_lights_first(scene, targets, t_start=t_start, stages=stages, free=free, fixed=fixed,
                                    init=init, cameras=cams, masks=masks, callback=callback, options=opts)
    problem = _prepare(scene, imgs, masks, cams, app_free, geo_free, fixed=fixed, init=init, schedule=schedule,
                       opts=opts)
    return _GeometryFit(problem, opts, callback, t_start).run()


def _schedule_of(schedule, opts: GeometryOptions, geo_free, cams):
    if schedule is not None:
        return schedule
    method = "adam" if "vertices" in geo_free else "gauss-newton"
    return default_schedule(opts.steps, cams, method=method, coverage=_soft_coverage(opts.coverage))


def _prepare(scene: Scene, imgs, masks, cams, app_free, geo_free, *, fixed, init, schedule,
             opts: GeometryOptions) -> _Problem:
    """The checked inputs of a fit and the fixed parts of its model (:class:`_Problem`)."""
    from jaxshade.shading import check_shader

    if len({c.near for c in cams}) > 1:
        raise OptionError("all cameras of a fit must share one near plane")
    if init is not None and not isinstance(init, Mapping):
        raise OptionError(f"init must be a dict {{name: value}} for a geometry fit, got {init!r}")
    bad = [n for n in (init or {}) if n not in app_free and n not in geo_free]
    if bad:
        raise OptionError(f"init given for {bad}, which are not free parameters")
    mks = _check_masks(masks, cams)
    target_points = check_shape_options(normal_weight=opts.normal_weight, points=opts.points,
                                        chamfer_weight=opts.chamfer_weight, vertices="vertices" in geo_free)
    if imgs is None and mks is None:
        raise OptionError("give targets, masks, or both")
    stages = _check_schedule(_schedule_of(schedule, opts, geo_free, cams), cams)
    check_shader(opts.shader, scene)
    check_no_shadows(scene)
    for cam in cams:
        js.validate_scene(scene.replace(camera=cam))
    dt = scene.mesh.verts.dtype
    aspec, values = P.make_spec(scene, app_free or ("ka",), fixed=fixed, rgb=opts.rgb)
    if not app_free:
        aspec = dataclasses.replace(aspec, free=())
    spec = GeometrySpec(appearance=aspec, geometry=geo_free, views=len(cams), num_verts=scene.mesh.num_verts)
    start = {n: _device(values[n] if not (init and n in init) else P._coerce(n, init[n], aspec.shape(n), dt), dt)
             for n in app_free}
    for n in geo_free:
        start[n] = _geometry_init(n, (init or {}).get(n), spec._geo_shape(n), dt)
    reg_np = regularizer_data(opts.regularizer, np.asarray(scene.mesh.verts, np.float64),
                              np.asarray(scene.mesh.faces), scene.mesh.num_verts)
    distances = np.asarray([np.linalg.norm(np.asarray(c.eye, np.float64) - np.asarray(c.target, np.float64))
                            for c in cams])
    model, embed = _model_spec(spec)
    static = _Static(spec=model, shader=opts.shader, terms=opts.terms, regularizer=opts.regularizer,
                     silhouettes=mks is not None, rgb=imgs is not None, encoding=opts.encoding,
                     normals=float(opts.normal_weight) > 0, chamfer=target_points is not None)
    return _Problem(scene=scene, cameras=tuple(cams), targets=imgs, masks=mks, free=app_free + geo_free, spec=spec,
                    static=static, start=start, values=values, fixed={k: _device(v, dt) for k, v in values.items()},
                    reg={k: _device(v, dt if v.dtype.kind == "f" else jax.dtypes.canonicalize_dtype(v.dtype))
                         for k, v in reg_np.items()},
                    distances=_device(distances, dt),
                    weights=_device([1.0, float(opts.silhouette_weight), float(opts.regularizer_weight)], dt),
                    frame=P.object_frame(scene), stages=stages, soft=_soft_coverage(opts.coverage), embed=embed,
                    taps=max(len(gaussian_kernel(float(s.blur))) for s in stages),
                    shape=shape_loss_data(scene.mesh.faces, points=target_points, normal_weight=opts.normal_weight,
                                          chamfer_weight=opts.chamfer_weight, normals=static.normals, dtype=dt),
                    smooth=_smooth_data(scene.mesh, opts, geo_free, dt))


def _smooth_data(mesh: Mesh, opts: GeometryOptions, geo_free, dt):
    """(A, A^-1) of :func:`fitting.shape.smooth_parametrization` as device arrays, or None (no free vertices,
    ``large_steps`` 0, or the default on a mesh of more than :data:`fitting.shape.SMOOTH_MAX_VERTICES`)."""
    lam = opts.large_steps
    if lam and "vertices" not in geo_free:
        raise OptionError(f"large_steps={lam!r} smooths the steps of free vertices: it needs 'vertices' in free")
    if lam is None:
        lam = DEFAULT_LARGE_STEPS if mesh.num_verts <= SMOOTH_MAX_VERTICES else 0.0
    if "vertices" not in geo_free or not lam:
        return None
    return tuple(_device(m, dt) for m in smooth_parametrization(np.asarray(mesh.faces), mesh.num_verts, lam))


class _GeometryFit:
    """One run of a geometry fit: its state between phases and one method per phase (schedule stages, a
    Gauss-Newton stage, an Adam stage, refinement, restarts, report). Made and run by :func:`fit_geometry`."""

    def __init__(self, problem: _Problem, opts: GeometryOptions, callback, t_start: float):
        self.pb, self.opts, self.callback, self.t_start = problem, opts, callback, t_start
        self.spec, self.static = problem.spec, problem.static
        self.dt = problem.scene.mesh.verts.dtype
        self.lrs = _check_lr(opts.lr, smooth=problem.smooth is not None)
        self.history, self.times, self.stage_ends, self.plans_used, self.traces = [], [], [], {}, {}
        self.best = {"loss": np.inf, "phys": dict(problem.start), "stage": None}
        self.interrupted = False
        self.last = (problem.soft, False)  # the last stage's (program coverage, hard): the refinement's
        self.last_soft = problem.soft  # the coverage of the last soft stage (a hard stage's edges)
        self.global_step = 0
        self.timings = {}
        self.hard_key = None  # the program key (:meth:`jacobian_key`) of the last full-size hard stage run
        self.host = _Host.of(problem.scene.mesh, problem.cameras, problem.distances, problem.frame)

    # ------------------------------------------------------------------ data, results
    def level(self, k: int, cover, blur: float = 0.0) -> _Data:
        """The arrays of a stage at 1/``k`` of the resolution with coverage ``cover`` and residual blur ``blur``."""
        pb, dt = self.pb, self.dt
        scaled = tuple(_scaled(c, k) for c in pb.cameras)
        # the model's names (camera and pose both in a camera or a pose fit: one data structure, one program)
        pixels = {n: _device(v, dt) for n, v in _pixel_scales(self.static.spec, scaled, pb.frame,
                                                                  pb.distances).items()}
        return _Data(mesh=pb.scene.mesh, cameras=scaled, distances=pb.distances,
                     targets=tuple(_device(_box_down(t, k), dt) for t in pb.targets) if pb.targets else (),
                     masks=tuple(_device(_box_down(m, k), dt) for m in pb.masks) if pb.masks else (),
                     fixed=pb.fixed, frame=pb.frame, soft=cover, background=_device(pb.scene.background, dt),
                     reg=pb.reg, weights=pb.weights, pixels=pixels,
                     kernel=_device(gaussian_kernel(float(blur), taps=pb.taps), dt),
                     directional=pb.scene.directional, environment=pb.scene.environment,
                     embed=None if pb.embed is None else _device(pb.embed, dt), shape=pb.shape, smooth=pb.smooth)

    def program_coverage(self, cover):
        """(the coverage a stage's program renders with, whether it is a hard stage) of a stage's ``cover``
        (None: hard).

        A hard stage renders the last soft stage's edge coverage with width 0 (:class:`jaxshade.Soft`: the hard
        image and its derivative exactly, the width being data), so that it runs the soft stages' compiled
        programs of its resolution: a first camera fit of the framed cat at 128^2 compiled two programs fewer
        (the hard Jacobian and residual programs, 8.7 and 5.5 s of its compile when measured on 2026-12-25).
        Where the last soft stage is blur mode, a hard program of its own. (Straight-through edge coverage,
        whose value is the hard image but whose derivative is the antialiased one, was tried for the hard stage
        and not kept: a camera fit of the cat at 64^2 from a 5% start (tests/test_geometry_verdict.py) then
        stopped, after every restart, with the eye right and the view turned by about 1e-3 rad.)"""
        if cover is not None:
            return cover, False
        if self.last_soft.mode == "edge":
            return self.last_soft.replace(width=0.0, straight_through=False), True
        return None, True

    def result(self, phys, loss, rep=None, iterations=0, restarts_run=0) -> "GeometryResult":
        pb, dt = self.pb, self.dt
        verts, views = _host_geometry(phys, self.host)
        verts = verts.astype(dt) if {"pose", "vertices"} & set(phys) else pb.scene.mesh.verts
        fitted = [dataclasses.replace(c, eye=e.astype(dt), target=t.astype(dt), up=u.astype(dt))
                  for c, (e, t, u) in zip(pb.cameras, views)] if "camera" in phys else list(pb.cameras)
        mat, lights, amb = P.assemble({k: v for k, v in phys.items() if k in P.NAMES}, pb.fixed)
        sc = pb.scene.replace(mesh=dataclasses.replace(pb.scene.mesh, verts=verts), material=mat, lights=lights,
                              ambient=amb, camera=fitted[0])
        return GeometryResult(scene=sc, cameras=list(fitted), material=mat, lights=lights, ambient=amb,
                              physical={k: np.asarray(v) for k, v in phys.items()}, loss=float(loss),
                              history=np.asarray(self.history, np.float64), stage_ends=list(self.stage_ends),
                              times=np.asarray(self.times, np.float64), report=rep, plans=dict(self.plans_used),
                              traces=dict(self.traces), interrupted=self.interrupted,
                              seconds=time.perf_counter() - self.t_start, timings=dict(self.timings),
                              spec=self.spec, iterations=iterations, restarts=restarts_run)

    def views_at(self, phys, data: _Data) -> list:
        """[(mesh, camera)] of ``phys`` at ``data``'s resolution, computed on the host (what a plan counts)."""
        verts, views = _host_geometry(phys, self.host)
        mesh = dataclasses.replace(data.mesh, verts=verts.astype(self.dt))
        return [(mesh, dataclasses.replace(c, eye=e.astype(self.dt), target=t.astype(self.dt), up=u.astype(self.dt)))
                for c, (e, t, u) in zip(data.cameras, views)]

    def first_plan(self, key, phys, data: _Data, **room) -> tuple:
        """The plans a step's :class:`jaxshade.Replanner` starts from: the last ones of its kind (``key``,
        :data:`_LAST_PLANS`), else counted at ``phys`` with room (:func:`fitting.shape.roomy_plans` with
        ``room``'s keywords: a deforming mesh's by default)."""
        if key in _LAST_PLANS:
            return _LAST_PLANS[key]
        counted = plan_views(self.views_at(phys, data), soft=data.soft, headroom=self.opts.headroom)
        return roomy_plans(counted, data.cameras, **room)

    def best_so_far(self) -> "GeometryResult":
        return self.result(self.best["phys"], self.best["loss"])

    def notify(self, info):
        if self.callback is not None:
            self.callback(info)

    # ------------------------------------------------------------------ Gauss-Newton
    def jacobian_key(self, cams, soft) -> tuple:
        """The :data:`_LAST_PLANS` key of the Gauss-Newton programs at ``cams`` (resolution, views) with
        coverage ``soft`` (its type and mode: every width, blur and straight-through setting shares it)."""
        return ("jacobian", self.static, cams[0].resolution, len(cams), type(soft), getattr(soft, "mode", None))

    def gauss_newton(self, data: _Data, phys, iters: int, stage, level=(1, 0.0), hard: bool = False,
                     jacobian: bool = True):
        """Levenberg-Marquardt from ``phys`` on ``data``, made by ``self.level(*level, ...)`` (scale, blur):
        (phi, residuals, Jacobian, iterations, rows); a ``hard`` stage fits interior rows (:meth:`hard_rounds`;
        rows None: every residual). Views of :data:`TRIAL_PROGRAM_PIXELS` or more evaluate the trial steps with
        the residual program (:func:`_residuals`, the same plan); there ``jacobian=False`` with ``iters=0``
        returns the residuals at ``phys`` alone (Jacobian None)."""
        spec, dt = self.spec, self.dt
        rest = {k: v for k, v in phys.items() if k == "vertices"}
        key = self.jacobian_key(data.cameras, data.soft)
        views = lambda st, phi, rest, d: self.views_at(dict(spec.unflatten(np.asarray(phi)), **rest), d)  # noqa: E731
        jac = js.Replanner(_residuals_and_jacobian, views, coverage=_coverage_arg(data.soft),
                           headroom=self.opts.headroom, static_argnums=(0,),
                           plan=self.first_plan(key, phys, data, **GN_ROOM))
        res, residuals = None, None
        if _trial_program(data.cameras):
            res = js.Replanner(_residuals, views, coverage=_coverage_arg(data.soft), headroom=self.opts.headroom,
                               static_argnums=(0,), plan=jac.plan)

            def residuals(phi):
                res.plan = jac.plan  # one plan for both programs: a re-plan of either carries over to the other
                r = res(self.static, _device(phi, dt), rest, data)
                if res.plan is not jac.plan:
                    jac.plan = res.plan
                    jac.plans.append(res.plan)
                return np.asarray(r, np.float64)

        def evaluate(phi):
            r, J = jac(self.static, _device(phi, dt), rest, data)
            return np.asarray(r, np.float64), np.asarray(J, np.float64)

        phi = np.asarray(spec.flatten(phys), np.float64)
        try:
            it, keep = 0, None
            if not jacobian and iters == 0 and residuals is not None:
                r, J = residuals(phi), None
            else:
                r, J = evaluate(phi)
            if iters > 0 and not hard:
                phi, r, J, it, _ = self.lm(phi, r, J, evaluate, iters, stage, rest, self.global_step,
                                        residuals=residuals)
            elif iters > 0:
                phi, r, J, it, keep = self.hard_rounds(data, phi, r, J, evaluate, iters, stage, level, rest,
                                                       residuals)
        finally:
            _remember(key, jac.plan)
            self.plans_used[stage] = list(dict.fromkeys(jac.plans))
            self.traces[stage] = jac.traces + (res.traces if res is not None else 0)
        return phi, r, J, it, keep

    def lm(self, phi, r, J, evaluate, iters: int, stage, rest, step0: int, keep=None, residuals=None, cap=None):
        """:func:`_levenberg_marquardt` with this fit's checks, history and callback."""
        spec = self.spec

        def check(new, it):
            _check_step(dict(spec.unflatten(new), **rest), self.host, step0 + it, "Gauss-Newton", self.best_so_far)

        def record(phi, cost, it):
            self.history.append(cost)
            self.times.append(time.perf_counter() - self.t_start)
            self.notify({"phase": "refine", "stage": None if stage == "refine" else stage, "step": it, "loss": cost,
                         "physical": dict(spec.unflatten(np.asarray(phi, self.dt)), **rest)})

        tiny = STEP_TOLERANCE * _scales(spec, phi, np.asarray(self.pb.frame.center, np.float64))
        return _levenberg_marquardt(phi, r, J, evaluate, iters, bounds=spec.bounds(), check=check, record=record,
                                    keep=keep, tiny=tiny, residuals=residuals, cap=cap)

    def hard_rounds(self, data: _Data, phi, r, J, evaluate, iters: int, stage, level, rest, residuals=None):
        """A hard stage: rounds (:data:`HARD_ROUNDS`) of Levenberg-Marquardt on the rows no silhouette edge
        blends (:func:`_interior_rows`, chosen again as the fit moves); (phi, r, J, iterations, rows)."""
        spec, dt = self.spec, self.dt
        edge = self.last_soft.replace(straight_through=False)
        scale = _residual_scale(self.static, data.cameras, self.pb.weights)
        it, keep, chosen = 0, None, None
        for _ in range(HARD_ROUNDS):
            at = dict(_unflattened(spec, phi, dt), **rest)
            # the soft residuals through the soft stages' compiled programs (the residual program where the
            # trials have one, else the Jacobian program: no compile of its own)
            _, r_soft, *_ = self.gauss_newton(self.level(level[0], edge, level[1]), at, 0, f"{stage} (edges)",
                                              level, jacobian=False)
            new_keep, cap = _interior_rows(r, r_soft, scale)
            if chosen is not None and np.array_equal(new_keep, chosen):
                break
            chosen = new_keep
            phi, r, J, n, keep = self.lm(phi, r, J, evaluate, iters - it, stage, rest, self.global_step + it,
                                         new_keep, residuals=residuals, cap=cap)
            it += n
            if it >= iters:
                break
        return phi, r, J, it, keep

    # ------------------------------------------------------------------ the schedule
    def run_stages(self, indexed, phys):
        """Run the stages ``[(index, Stage)]`` from ``phys``; returns the parameters after the last."""
        for si, stage in indexed:
            cover = self.pb.soft if stage.coverage is None else _soft_coverage(stage.coverage, hard=True)
            program, hard = self.program_coverage(cover)
            data = self.level(int(stage.scale), program, float(stage.blur))
            self.last = (program, hard)
            if hard and int(stage.scale) == 1:
                self.hard_key = self.jacobian_key(data.cameras, program)
            self.last_soft = self.last_soft if cover is None else cover
            if stage.method == "gauss-newton":
                if self.spec.size:
                    phi, _, _, it, _ = self.gauss_newton(data, phys, int(stage.steps), si,
                                                         (int(stage.scale), float(stage.blur)), hard=hard)
                    phys = dict(_unflattened(self.spec, phi, self.dt),
                                **{k: v for k, v in phys.items() if k == "vertices"})
                    self.global_step += it
            else:
                phys = self.adam(si, stage, data, phys)
            self.stage_ends.append(len(self.history))
        return phys

    def adam(self, si: int, stage: Stage, data: _Data, phys):
        """An Adam stage (cosine-decayed per-group learning rates, :func:`_adam_step`); the parameters after it."""
        spec, dt = self.spec, self.dt
        key = (self.static, data.cameras[0].resolution, len(data.cameras), type(data.soft),
               getattr(data.soft, "mode", None))
        views = lambda st, u, o, l, d: self.views_at(_physical(spec, u, d), d)  # noqa: E731
        first = self.first_plan(key, phys, data) if "vertices" in spec.geometry else _LAST_PLANS.get(key)
        step = js.Replanner(_adam_step, views, coverage=data.soft, headroom=self.opts.headroom, static_argnums=(0,),
                            plan=first)
        group = {k: ("appearance" if k in P.NAMES else k) for k in phys}
        u = {k: jnp.asarray(v, dt) for k, v in _unconstrained(phys, data).items()}
        opt_state = optax.scale_by_adam().init(u)
        n = int(stage.steps)
        sched = optax.cosine_decay_schedule(1.0, max(n, 1), alpha=0.05)
        for t in range(n):
            f = float(stage.lr) * float(sched(t))
            lr_t = {k: jnp.asarray(self.lrs[group[k]] * f, dt) for k in u}
            u_new, opt_new, val = step(self.static, u, opt_state, lr_t, data)
            val = float(val)
            self.history.append(val)
            self.times.append(time.perf_counter() - self.t_start)
            if val < self.best["loss"] or self.best["stage"] != si:  # a coarser stage's loss is not comparable
                self.best.update(loss=val, phys=phys, stage=si)
            phys_new = _physical(spec, u_new, data)
            _check_step(phys_new, self.host, self.global_step, f"Adam (stage {si})", self.best_so_far)
            u, opt_state, phys = u_new, opt_new, phys_new
            self.global_step += 1
            self.notify({"phase": "adam", "stage": si, "step": t, "loss": val, "physical": phys})
        _remember(key, step.plan)
        self.plans_used[si] = list(step.plans)
        self.traces[si] = step.traces
        return phys

    # ------------------------------------------------------------------ refinement, restarts, report
    def refine(self, phys):
        """The final Gauss-Newton refinement at full size with the last stage's coverage; (phi, r, J, iterations,
        rows), r None when there is nothing to refine."""
        if not (self.spec.size and (self.opts.refine > 0 or self.opts.report)):
            return np.asarray(self.spec.flatten(phys), np.float64), None, None, 0, None
        program, hard = self.last
        return self.gauss_newton(self.level(1, program), phys, self.opts.refine, "refine", hard=hard)

    def restart(self, candidates) -> int:
        """Restarts of the last stages from the best point (``self.best_fit``: cost, phi, r, J, rows, iterations)
        moved by about ``restart_scale`` (physical units): a stop a fraction of a pixel from the truth (a part
        thinner than a pixel on the wrong side of a pixel center, a bump of an aliased texture) is a local
        minimum, and a new start nearby often leaves it. Keeps the best in ``self.best_fit``; returns the
        restarts run."""
        opts, spec = self.opts, self.spec
        tail = _restart_stages(self.pb.stages)
        below = (0.1 * float(opts.noise_floor)) ** 2
        if not (opts.restarts and tail and "vertices" not in spec.geometry and self.best_fit[0] > below):
            return 0
        rng = np.random.default_rng(opts.seed)
        run = 0
        for _ in range(int(opts.restarts)):
            start = _unflattened(spec, self.best_fit[1], self.dt)
            for k in ("camera", "pose"):
                if k in start:  # the float32 sum of float32 terms, as on the device
                    start[k] = _device(np.asarray(start[k]) + np.asarray(
                        rng.normal(size=start[k].shape) * float(opts.restart_scale), self.dt), self.dt)
            phi2, r2, J2, it2, rows2 = self.refine(self.run_stages(tail, start))
            candidates.append((phi2, r2))
            run += 1
            cost, its = float(r2 @ r2), self.best_fit[5] + it2
            self.best_fit = (cost, phi2, r2, J2, rows2, its) if cost < self.best_fit[0] else \
                self.best_fit[:5] + (its,)
            if self.best_fit[0] <= below:
                break
        return run

    def report(self, phi, r, J, rows, candidates, phys) -> Report:
        pb, hard = self.pb, self.last[1]
        if hard and r is not None:
            # a hard stage's Jacobian has no silhouette term: the report's comes from the last soft coverage
            # (with straight_through, the residuals are the same hard-image ones)
            _, r, J, *_ = self.gauss_newton(self.level(1, self.last_soft), phys, 0, "report")
        return _report(self.spec, phi, r, J, rows, candidates,
                       scale=_residual_scale(self.static, pb.cameras, pb.weights), layout=_layout(self.static,
                                                                                                  pb.cameras),
                       fitted=self.result(phys, np.nan), cameras=list(pb.cameras),
                       distances=np.asarray(pb.distances, np.float64), targets=pb.targets, masks=pb.masks,
                       noise=self.opts.noise, shader=self.opts.shader, terms=self.opts.terms, frame=pb.frame,
                       fixed=pb.values, noise_floor=self.opts.noise_floor, tolerances=self.opts.tolerances,
                       encoding=self.static.encoding, plans=self.hard_plans())

    def hard_plans(self):
        """The full-size hard stage's last plans (:data:`_LAST_PLANS`) as hard plans (None without a hard stage):
        the verdict's renders use them first (:func:`fitting.geometry_verdict.fitted_images`), so that a fit whose
        hard stage kept the plans of the fit before it compiles no render of its own."""
        plans = None if self.hard_key is None else _LAST_PLANS.get(self.hard_key)
        return None if plans is None else [dataclasses.replace(p, edges=0, topology="") for p in plans]

    def clock(self, phase: str, since: float) -> float:
        """Record the seconds of ``phase`` since ``since``; returns now."""
        now = time.perf_counter()
        self.timings[phase] = now - since
        return now

    def run(self) -> "GeometryResult":
        """The whole fit: schedule, refinement, restarts, report."""
        spec, opts = self.spec, self.opts
        t = self.clock("prepare", self.t_start)
        phys = dict(self.pb.start)
        try:
            phys = self.run_stages(list(enumerate(self.pb.stages)), phys)
        except KeyboardInterrupt:
            self.interrupted = True
            phys = self.best["phys"]  # the last iterate (its loss was not evaluated) or, interrupted, the best
        t = self.clock("adam", t)
        rest = {k: v for k, v in phys.items() if k == "vertices"}
        self.best_fit = (np.inf, np.asarray(spec.flatten(phys), np.float64), None, None, None, 0)
        candidates, restarts_run = [], 0  # (phi, residuals) of the refinement and of every restart: the verdict's
        try:
            if not self.interrupted:
                phi, r, J, it, rows = self.refine(phys)
                if r is not None:
                    candidates.append((phi, r))
                    self.best_fit = (float(r @ r), phi, r, J, rows, it)
            t = self.clock("refine", t)
            if self.best_fit[2] is not None:
                restarts_run = self.restart(candidates)
        except KeyboardInterrupt:
            self.interrupted = True
        self.timings.setdefault("refine", 0.0)
        t = self.clock("restarts", t)
        _, phi, r, J, rows, iterations = self.best_fit
        if spec.size:
            phys = dict(_unflattened(spec, phi, self.dt), **rest)
        rep = None
        if opts.report and not self.interrupted and (r is not None or not spec.size):  # vertices alone: verdict
            rep = self.report(phi, r, J, rows, candidates, phys)
        loss = self.history[-1] if self.history else float("nan")  # the Adam loss: with the regularizer
        if r is not None:
            loss = float(r @ r)
            if "vertices" in phys:  # the module's regularizer function (the option of the same name is its kind)
                verts = jnp.asarray(_host_geometry(phys, self.host)[0], self.dt)  # (no stage data needed)
                loss += float(opts.regularizer_weight) * float(globals()["regularizer"](
                    self.static.regularizer, verts, self.pb.reg, self.pb.frame.radius))
                loss += float(shape_loss(verts, self.pb.scene.mesh.faces, self.pb.shape, self.pb.frame.radius,
                                         normals=self.static.normals, chamfer=self.static.chamfer))
        self.clock("report", t)
        return self.result(phys, loss, rep, iterations, restarts_run)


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
            tolerances, encoding: str = "linear", plans=None) -> Report:
    """The report of a geometry fit at ``phi``: the uncertainty of the residuals the last refinement fitted
    (``rows``, bool [R], or None: every one; ``r``, ``J`` weighted, ``scale`` [R] their weights), the verdict
    (:func:`fitting.geometry_verdict.geometry_verdict`, with the gap to the ``candidates`` that ended
    elsewhere and, for 8-bit targets, their rounding patterns in the covariance) and the fit in scene units
    (:func:`fitting.geometry_verdict.scene_units`, on ``report.geometry``); ``plans``: the verdict's renders' first
    plans (:func:`fitting.geometry_verdict.fitted_images`)."""
    from .geometry_verdict import geometry_verdict, scene_units, systematic_rows

    pixel = np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0), 0.0)  # weighted residuals -> pixel units
    verdict, renders = geometry_verdict(fitted.scene, fitted.cameras, targets, masks=masks, shader=shader,
                                        terms=terms, noise=noise, encoding=encoding,
                                        rss_gap=_restart_gap(spec, phi, candidates, pixel, frame), plans=plans)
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


def _search_lights_first(scene: Scene, targets, *, t_start: float, stages, free, fixed, init, cameras, masks,
                         callback, options: GeometryOptions) -> "GeometryResult":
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
    common = dict({f.name: getattr(options, f.name) for f in dataclasses.fields(options)}, light_search=False)
    inputs = dict(fixed=fixed, cameras=cameras, masks=masks, callback=callback)
    geo = fit_geometry(scene, targets, free=first, init={k: v for k, v in init.items() if k in first} or None,
                       schedule=stages, **inputs, **dict(common, report=False, restarts=0))
    if geo.interrupted:  # a KeyboardInterrupt (the callback's): the best so far, lights as given
        return dataclasses.replace(geo, seconds=time.perf_counter() - t_start)
    app_free = tuple(n for n in free if n in P.NAMES)
    app = fit_appearance(geo.scene, targets, free=app_free, fixed=fixed, cameras=geo.cameras, shader=options.shader,
                         terms=options.terms, rgb=options.rgb, seed=options.seed, report=False,
                         progress=options.progress, encoding=options.encoding)
    t_search = time.perf_counter() - t_start
    start = scene.replace(material=app.material, lights=app.lights, ambient=app.ambient)
    tail = [st for _, st in _restart_stages(stages)] or list(stages)
    out = fit_geometry(start, targets, free=free, init={k: geo.physical[k] for k in geo.physical
                                                        if k in GEOMETRY_NAMES},
                       schedule=tail, **inputs, **common)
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


#: A Gauss-Newton stage (:func:`_levenberg_marquardt`) ends when its next step would move every parameter by at
#: most this fraction of its tolerance (the report's, :data:`fitting.report.DEFAULT_TOLERANCES`, as the
#: appearance fit's :data:`fitting.solve.STEP_TOLERANCE`), without evaluating that step. Measured on the framed
#: cat at 128^2 (noise-free targets): 1e-3 left a camera fit's residual RMS at 1.26e-5, above the verdict's limit
#: for noise-free targets (1e-5), where 1e-4 leaves 2e-6 - 8e-6; 1e-2 in the stages before the restarts' ones
#: stopped a pose fit's coarse stages while they still crawled (steps of 1e-5 - 1e-3 each) and it ended suspect.
STEP_TOLERANCE = 1e-4
#: the room of the Gauss-Newton programs' first plans (:func:`fitting.shape.roomy_plans`' keywords): a pose fit
#: after a camera fit of one mesh starts from the camera fit's plans (:data:`_LAST_PLANS`), and the object's
#: turn changes the window and silhouette-pair counts the camera plans were counted for (measured on the framed
#: cat at 128^2: the 1/2-size plan's 4-pixel windows 40 -> 64 and silhouette pairs 512 -> 640, a re-plan and a
#: compile of 25 s at load 7; with this room, none). The room's cost was not measurable beside the load's noise
#: (full-size Jacobians of 60-110 ms either way).
GN_ROOM = {"room": 1.25, "edge_floor": 0.0}
#: the least damping of :func:`_levenberg_marquardt` after an accepted step (Marquardt-scaled: 1e-4 changes a
#: Gauss-Newton step by about 1e-4 of itself). Measured on the framed cat at 128^2: from a floor of 1e-12, the
#: ten trials that end a stage (no damping lowers the loss) had nearly the same step (a damping of 6^k 1e-12 does
#: not shorten it), each a Jacobian evaluated for nothing; from 1e-4 they shorten from the second on and the
#: stage stops at :data:`STEP_TOLERANCE`.
MIN_DAMPING = 1e-4
#: views of at least this many pixels in all evaluate Levenberg-Marquardt trials with a residual program
#: (:func:`_residuals`, one more program per plan: compiled for full-size stages of large images only): a
#: rejected trial needs no Jacobian, and an accepted one gets it at once. Measured on the framed cat at 128^2
#: (one view, camera fit, load average 11 on the 2 cores): the residual program 8 ms and the Jacobian program 48 ms
#: a call (5 and 30 ms of CPU), and about half of a warm fit's evaluations were rejected trials; its compile 7 s
#: of CPU (the Jacobian program's 16 s). The residuals are bitwise the Jacobian program's (checked at 128^2, soft
#: and hard), so the fit takes the same steps. Without it at 128^2 (2026-12-25, load 0.6-2.1, one run each) a
#: first camera fit took 64.7 s instead of 71.9 (one program fewer) and the warm ones 7.1-8.0 s instead of 4.2-4.6.
TRIAL_PROGRAM_PIXELS = 128 * 128


def _trial_program(cams) -> bool:
    """Whether a Gauss-Newton stage at these cameras' resolution evaluates trials with :func:`_residuals`."""
    return sum(int(c.resolution[0]) * int(c.resolution[1]) for c in cams) >= TRIAL_PROGRAM_PIXELS


#: rounds of a hard stage: its rows are chosen again where the last round converged (at most this many rounds)
HARD_ROUNDS = 3
#: a hard stage leaves out residuals above ``max(k sigma, floor)`` (pixel units; sigma: 1.4826 times the
#: median of the interior nonzero ones): pixels that show another face than the target's
HARD_OUTLIER_K, HARD_OUTLIER_FLOOR = 6.0, 0.1
#: the most retries of one :func:`_levenberg_marquardt` run after rows found discontinuous (its ``cap``)
JUMP_RETRIES = 8


def _interior_rows(r_hard, r_soft, scale, tol: float = 1e-6):
    """(keep, cap): keep, bool [n], the residuals of pixels no silhouette edge blends (soft equals hard to
    ``tol`` in pixel units) and not outliers (:data:`HARD_OUTLIER_K`: a sub-pixel part on the wrong side of a
    pixel center, which no edge blend sees); cap, float [n], the outlier limit in the residuals' (weighted)
    units: a kept residual that a trial step moves farther than that from its linear prediction leaves the
    rows (:func:`_levenberg_marquardt`'s ``cap``).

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
    limit = max(HARD_OUTLIER_K * sigma, HARD_OUTLIER_FLOOR)
    return interior & (px <= limit), limit * scale


def _levenberg_marquardt(phi, r, J, evaluate, iters: int, *, bounds, check, record, tol: float = 1e-12,
                         keep=None, tiny=None, residuals=None, cap=None):
    """Projected Levenberg-Marquardt (Marquardt scaling) from ``phi``; returns (phi, r, J, iterations, keep).

    ``evaluate(phi) -> (r, J)``; ``residuals(phi) -> r`` or None: a trial step's residuals alone (then
    ``evaluate`` runs only at accepted points: a rejected trial costs no Jacobian); ``bounds``: (lo, hi) of
    ``phi``; ``check(phi, it)`` raises for a diverged trial point; ``record(phi, cost, it)`` after each
    accepted step (the full cost). ``keep``: None (every residual), or bool [n]: the residuals the cost and the
    steps use (a hard stage's interior pixels, see :func:`_interior_rows`). ``tiny``: float [p] or None:
    converged when a trial step moves every parameter by at most that much (no evaluation for it:
    :data:`STEP_TOLERANCE`).

    ``cap`` (float [n] or None, with ``keep``: a hard stage's outlier limit, :func:`_interior_rows`): a kept
    residual that a rejected trial moves farther than its cap from its linear prediction (``r + J delta``) is
    discontinuous here (a pixel that flips with the step: a sub-pixel part crossing its center, or a silhouette
    the edge pass does not blend), and leaves the rows (the returned ``keep``, None without ``keep``), after
    which the step is tried again (at most :data:`JUMP_RETRIES` times). Measured on the geometry benchmark's
    cat with its own camera: such a pixel held a hard stage at a flip boundary 1.3e-3 of the distance from the
    truth, every trial rejected (4 rows jumped, the cost 1.8e-6 -> 7e-6). Where no rejected trial has such a
    row, the steps are exactly those without ``cap``.

    Damping: an accepted step divides ``mu`` by 4, down to :data:`MIN_DAMPING`; a rejected one multiplies it
    (:func:`damped_steps`). Nielsen's update by the gain ratio (actual over predicted decrease) was tried and
    not kept: it accepted a few more trials on the framed cat's camera fits at 128^2, but the geometry
    benchmark's first cat_framed start (10.6% away) then stopped 2e-3 of the distance away, where this rule
    reaches 7e-8.
    """
    lo, hi = bounds
    w = np.ones_like(r) if keep is None else keep.astype(np.float64)
    cost = float((r * w) @ (r * w))
    mu = 1e-3
    it, retries = 0, 0
    while it < iters:
        accepted = retry = False
        for delta, mu in damped_steps(J * w[:, None], r * w, mu, tries=10):  # noqa: B007, B020 (the damping carries over)
            new = np.clip(phi + delta, lo, hi)
            if tiny is not None and np.all(np.abs(new - phi) <= tiny):
                break  # converged: a step no report resolves is not worth a Jacobian
            check(new, it)
            r2, J2 = evaluate(new) if residuals is None else (residuals(new), None)
            cost2 = float((r2 * w) @ (r2 * w))
            if np.isfinite(cost2) and cost2 < cost:
                accepted = True
                break
            if cap is not None and retries < JUMP_RETRIES and np.isfinite(cost2):
                jumped = (w > 0) & (np.abs(r2 - r - J @ (new - phi)) > cap)
                if jumped.any():
                    w = np.where(jumped, 0.0, w)
                    cost, retry, retries = float((r * w) @ (r * w)), True, retries + 1
                    break
        if retry:
            continue
        if not accepted:  # no damping decreases the cost
            break
        if J2 is None:  # the accepted point's Jacobian (and its residuals, the Jacobian program's)
            r2, J2 = evaluate(new)
            cost2 = float((r2 * w) @ (r2 * w))
        decrease = cost - cost2
        phi, r, J, cost = new, r2, J2, cost2
        mu = max(mu / 4, MIN_DAMPING)
        it += 1
        record(phi, float(r @ r), it - 1)
        if decrease <= tol * max(cost, 1e-300) or cost <= 1e-20:
            break
    return phi, r, J, it, None if keep is None else w > 0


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

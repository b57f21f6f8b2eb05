"""``fit``: recover material, lights and ambient from images of known geometry.

Algorithm (every step documented in :func:`fit`):

1. Validate the options and the targets; rasterize every view once
   (:func:`fitting.objective.make_renderer`).
2. Light starts that know light identity (:func:`_light_guesses`): a lighting-basis guess of the
   positions from the target's diffuse shading; when the lights are not interchangeable (fixed
   intensities that differ: colored lights) the guess is colored (one candidate set per light) and a
   start is positions *and* an assignment of lights to them: the guess under every assignment (all
   ``L!`` for L <= 4, sampled beyond) and mirrored, ranked by a diffuse least-squares misfit, lead the
   starts (:func:`fitting.params.ranked_assignments`); random starts are drawn with every light lit.
3. Multi-start Adam (optax ``scale_by_adam`` with a warm-up + cosine learning
   rate schedule) on the unconstrained parameters (:mod:`fitting.params`),
   all starts at once (``vmap``) in one jitted step, tracking the best
   parameters of every start. Between the exploration and the rest, the weaker
   starts are dropped and every *dead* light (one that lights no sample, so it
   gets no gradient) is moved to a lit place (:func:`fitting.params.revive_dead_lights`).
4. The best starts are refined by projected, damped Gauss-Newton
   (Levenberg-Marquardt with Marquardt scaling) on the physical parameters,
   using the Jacobian of the residuals (``jax.jacfwd``): near the optimum it
   converges quadratically, which is what recovery to 1% needs. It stops when its next step moves every
   parameter by less than :data:`STEP_TOLERANCE` of its tolerance.
5. The report (:mod:`fitting.report`) uses the same Jacobian at the optimum, and its verdict
   (:func:`fitting.report.goodness_of_fit`: converged or suspect) the residual images, a noise level
   given or estimated from the targets, and the gap to the best other refined start.

Loss: mean squared error over all pixels and channels of all views (see
:mod:`fitting.objective`).
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import time
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxshade import Material, OptionError, PointLights, Scene, plan_shadows
from jaxshade._jit import check_mappings, program_jit
from jaxshade.color import srgb_to_linear_numpy
from jaxshade.raster.binning import round_capacity

from . import params as P
from ._lm import damped_steps
from ._progress import FitProgress
from .objective import (
    RenderConfig,
    RenderData,
    Renderer,
    as_camera_list,
    check_targets,
    draw_maps,
    make_renderer,
    predict,
    target_encoding,
    target_masks,
)
from .report import (
    Report,
    Truth,
    _scales,
    assign,
    build_report,
    goodness_of_fit,
    pixel_blocks,
    pixel_weights,
    quantization_patterns,
)

__all__ = ["fit", "FitResult", "StepInfo", "TRACE_COUNTS", "FitData", "FitStatic", "prepare", "adam_step",
           "residuals_and_jacobian", "loss_fn", "fit_steps", "Step", "STEP_FUNCTIONS", "run_steps", "truth_report",
           "robust_cost"]

#: Number of times each jitted function was traced (a Python side effect at trace time; tests use it).
TRACE_COUNTS = {"adam_step": 0, "residuals_and_jacobian": 0, "residuals": 0}


@dataclasses.dataclass(frozen=True)
class FitStatic:
    """Static part of a fit (hashable; the jit key): renderer configuration and parameter spec."""

    config: RenderConfig
    spec: P.ParamSpec


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FitData:
    """Array part of a fit (pytree).

    Attributes:
      render: :class:`fitting.objective.RenderData`.
      target: float [V, P, 3] target colors at the samples (0 at padding).
      fixed: {name: physical value} of every parameter (free ones unused).
      frame: :class:`fitting.params.Frame`.
      const: float [] squared error of the pixels that show the background whatever the parameters.
      count: float [] number of pixel-channels of all views (the MSE denominator).
      scale: float [] weight of the sample errors (1; the sampling ratio for a pixel subset, so that
        the loss estimates the full-image MSE).
      weight: float [V, P, 3] each sample's residual weight (:func:`fitting.report.pixel_weights`: sRGB targets
        with ``weighting="noise"``; 0 at padding), or None: every residual alike (no multiply compiled).
    """

    render: RenderData
    target: jnp.ndarray
    fixed: dict
    frame: P.Frame
    const: jnp.ndarray
    count: jnp.ndarray
    scale: jnp.ndarray
    weight: jnp.ndarray | None = None


def _residuals_phys(static: FitStatic, phys: Mapping[str, jnp.ndarray], data: FitData, maps=None):
    mat, lights, amb = P.assemble(phys, data.fixed)
    extra = P.assemble_extra(phys, data.fixed)
    if maps is not None:
        extra["shadow_maps"] = maps
    r = predict(static.config, data.render, mat, lights, amb, extra) - data.target  # [V, P, 3]
    return r if data.weight is None else r * data.weight


def _maps_at(static: FitStatic, phys: Mapping[str, jnp.ndarray], data: FitData):
    """The shadow maps of the lights of ``phys`` (None without shadows), drawn from stopped values."""
    if static.config.shadows is None:
        return None
    phys = jax.lax.stop_gradient(phys)
    _, lights, _ = P.assemble(phys, data.fixed)
    directional = P.assemble_extra(phys, data.fixed).get("directional", data.render.directional)
    return draw_maps(static.config, data.render, lights, directional)


def loss_fn(static: FitStatic, u: Mapping[str, jnp.ndarray], data: FitData):
    """Image MSE of unconstrained parameters ``u`` (one start)."""
    r = _residuals_phys(static, P.to_physical(u, data.frame), data)
    return (data.scale * jnp.sum(r * r) + data.const) / data.count


def _adam_step(static: FitStatic, u, opt_state, best_u, best_loss, lr, data: FitData):
    TRACE_COUNTS["adam_step"] += 1  # runs at trace time only

    def total(u):
        losses = jax.vmap(lambda ui: loss_fn(static, ui, data))(u)
        return jnp.sum(losses), losses

    (_, losses), grads = jax.value_and_grad(total, has_aux=True)(u)
    improved = losses < best_loss
    best_u = jax.tree_util.tree_map(
        lambda a, b: jnp.where(improved.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), u, best_u)
    best_loss = jnp.where(improved, losses, best_loss)
    updates, opt_state = optax.scale_by_adam().update(grads, opt_state, u)
    u = jax.tree_util.tree_map(lambda x, d: x - lr * d, u, updates)
    phys = jax.vmap(lambda ui: static.spec.flatten(P.to_physical(ui, data.frame)))(u)
    return u, opt_state, best_u, best_loss, losses, phys


#: One Adam step for all starts: (static, u, opt_state, best_u, best_loss, lr, data) ->
#: (u, opt_state, best_u, best_loss, losses [S] at the input u, physical values [S, p] after the step).
adam_step = program_jit(_adam_step, static_argnames="static")


def _residuals_and_jacobian(static: FitStatic, phi, data: FitData):
    TRACE_COUNTS["residuals_and_jacobian"] += 1

    maps = _maps_at(static, static.spec.unflatten(phi), data)  # drawn once, outside the derivative
    resid = lambda p: _residuals_at(static, p, data, maps)  # noqa: E731
    return resid(phi), jax.jacfwd(resid)(phi)


def _residuals_at(static: FitStatic, phi, data: FitData, maps):
    """The flat residuals [V*P*3] at ``phi`` [p] with the shadow ``maps`` given (or None)."""
    return _residuals_phys(static, static.spec.unflatten(phi), data, maps).reshape(-1)


#: (static, phi [p] physical, data) -> (residuals [V*P*3], Jacobian [V*P*3, p]).
residuals_and_jacobian = program_jit(_residuals_and_jacobian, static_argnames="static")

def _residuals(static: FitStatic, phi, data: FitData):
    """The residuals [V*P*3] of :func:`_residuals_and_jacobian` alone: what a Levenberg-Marquardt trial needs to be
    accepted or rejected (see :data:`TRIAL_PROGRAM_SAMPLES`)."""
    TRACE_COUNTS["residuals"] += 1
    return _residuals_at(static, phi, data, _maps_at(static, static.spec.unflatten(phi), data))


#: (static, phi [p] physical, data) -> residuals [V*P*3].
residuals_only = program_jit(_residuals, static_argnames="static")

#: The refinement tries its Levenberg-Marquardt steps with the residual program (:func:`residuals_only`) when the
#: fit has at least this many samples (all views), and computes the Jacobian of an accepted one only: near the
#: optimum most trials are rejected (on the benchmark's icosphere over a plane, 20, 32 of 37 in a warm fit, each
#: a Jacobian of 44 ms where the residuals take 18 ms; on 14, the box under an environment, 129 and 37 ms). Below
#: it a second program's compilation costs more than the trials save.
TRIAL_PROGRAM_SAMPLES = 4096

#: The per-problem device work of a fit, un-jitted: kind -> function(static, *args) (fitting.batch vmaps them).
STEP_FUNCTIONS = {"adam": _adam_step, "jacobian": _residuals_and_jacobian, "residuals": _residuals}


@dataclasses.dataclass(frozen=True)
class Step:
    """A request :func:`fit_steps` yields: run ``STEP_FUNCTIONS[kind](static, *args)`` and send back the result."""

    kind: str
    static: FitStatic
    args: tuple


def _run_step(step: Step):
    # module attributes looked up at call time (tests replace adam_step)
    fn = {"adam": adam_step, "jacobian": residuals_and_jacobian, "residuals": residuals_only}[step.kind]
    return fn(step.static, *step.args)


def run_steps(gen):
    """Drive a :func:`fit_steps` generator one problem at a time; returns its :class:`FitResult`.

    A KeyboardInterrupt while a step runs is thrown into the generator at its
    yield, where the fit handles it (best parameters so far).
    """
    try:
        step = next(gen)
        while True:
            try:
                out = _run_step(step)
            except KeyboardInterrupt:
                step = gen.throw(KeyboardInterrupt())
                continue
            step = gen.send(out)
    except StopIteration as stop:
        return stop.value


@dataclasses.dataclass
class StepInfo:
    """What a progress callback receives after every step.

    Attributes:
      phase: "adam" or "refine".
      step: index within the phase.
      loss: best loss so far (all starts).
      losses: float [S] current loss of every start (adam), or None.
    """

    phase: str
    step: int
    loss: float
    losses: np.ndarray | None = None


@dataclasses.dataclass
class FitResult:
    """The outcome of :func:`fit`.

    Attributes:
      material, lights, ambient: recovered :class:`jaxshade.Material`,
        :class:`jaxshade.PointLights` and ambient intensity (fixed values where not free).
      scene: the input scene with the recovered values.
      loss: image MSE of the returned parameters (after an interrupt before the refinement: the best
        Adam loss, measured on the Adam pixel subset when one was used).
      history: float [steps + refine iterations] loss per step of the kept
        start (Adam steps, then Gauss-Newton iterations).
      history_starts: float [steps, S] loss of every start per Adam step.
      param_history: float [steps + iterations, p] free physical values of the kept start.
      labels: names of the free scalars (columns of ``param_history``).
      start_losses: float [S] best loss reached by each start; best_start: the kept one.
      seconds: wall time of the whole fit; timings: {"prepare", "adam", "refine", "report"} seconds.
      interrupted: True if a KeyboardInterrupt stopped the fit (the best parameters so far are returned).
      report: :class:`fitting.report.Report` (None if ``report=False`` or interrupted before the end).
      renderer: the deferred renderer (for :meth:`images`).
      iterations: Gauss-Newton iterations done.
      start_params: float [S, p] best free physical values each start reached in the Adam phase.
      search: what the global search did: "assignments" (light sets from the lighting-basis guess under every
        assignment of distinct lights, mirrored included, leading the starts; 0 for interchangeable lights),
        "dead_lights_moved" (lights that lit no sample, moved between the phases).
      extra: the rest of the fitted model, {"directional": DirectionalLights, "environment": Environment,
        "gain": float [] or [3]}, each where the fit has it (:func:`fitting.params.assemble_extra`).
    """

    material: Material
    lights: PointLights
    ambient: jnp.ndarray
    scene: Scene
    loss: float
    history: np.ndarray
    history_starts: np.ndarray
    param_history: np.ndarray
    labels: list
    start_losses: np.ndarray
    best_start: int
    seconds: float
    timings: dict
    interrupted: bool
    report: Report | None
    spec: P.ParamSpec
    physical: dict
    renderer: Renderer
    targets: list
    iterations: int = 0
    start_params: np.ndarray | None = None
    search: dict | None = None
    extra: dict = dataclasses.field(default_factory=dict)

    def images(self) -> np.ndarray:
        """The fitted images [V, M, N, 3] (deferred renderer, identical to :func:`jaxshade.render`)."""
        return self.renderer.render(self.material, self.lights, self.ambient, self.extra or None)

    def compare(self, truth) -> Report:
        """The report with the errors against ``truth`` (a Scene, :class:`fitting.report.Truth` or problem)."""
        if self.report is None:
            raise ValueError("this result has no report (fit(report=False) or interrupted)")
        return self.report.compare(truth)

    def summary(self) -> str:
        head = (f"loss {self.loss:.3e} after {len(self.history_starts)} Adam steps x {len(self.start_losses)} starts "
                f"+ {self.iterations} Gauss-Newton iterations, {self.seconds:.1f} s"
                + (" (INTERRUPTED: best so far)" if self.interrupted else ""))
        return head + ("\n" + str(self.report) if self.report is not None else "")


def prepare(scene: Scene, targets, *, free=P.DEFAULT_FREE, fixed=None, cameras=None, coverage="hard",
            shader="phong", terms="combined", rgb=None, raster="auto", pad_to=None, encoding="auto", masks=None,
            weighting="noise"):
    """Validate and set up a fit: returns (static, data, renderer, spec values, target images, cameras).

    Exposed for tests and benchmarks; :func:`fit` calls it (``weighting``: see there).
    """
    encoding = target_encoding(targets, encoding)
    if weighting not in WEIGHTINGS:
        raise OptionError(f"unknown weighting {weighting!r}: choose one of {WEIGHTINGS}")
    cams = as_camera_list(cameras, scene)
    spec, values = P.make_spec(scene, free, fixed=fixed, rgb=rgb, basis=P.view_basis(scene, cams))
    mks = target_masks(targets, cams, masks)
    imgs = check_targets(targets, cams)
    renderer = make_renderer(scene, cams, coverage=coverage, shader=shader, terms=terms, raster=raster,
                             pad_to=None if mks else pad_to, encoding=encoding)
    if mks is not None:
        renderer = renderer.masked(mks, pad_to=pad_to)
    if renderer.config.shadows is not None and renderer.config.shadows.plan is None:  # planned at the scene's lights
        config = dataclasses.replace(renderer.config, shadows=plan_shadows(scene.replace(
            shadows=renderer.config.shadows)).shadows)
        renderer = dataclasses.replace(renderer, config=config)
    dt = scene.mesh.verts.dtype
    tgt = renderer.samples_of(imgs)
    bg = renderer.background()
    wimgs = _weight_images(renderer, imgs, mks) if encoding == "srgb" and weighting == "noise" else None
    const, count = 0.0, 0
    for v, img in enumerate(imgs):
        flat = img.reshape(-1, 3)
        outside = np.ones(len(flat), bool) if mks is None else mks[v].reshape(-1).copy()
        outside[renderer.pixel[v, :renderer.counts[v]]] = False
        w = 1.0 if wimgs is None else wimgs[v].reshape(-1, 3)[outside]
        const += float(np.sum((w * (flat[outside] - bg)) ** 2))
        count += flat.size if mks is None else 3 * int(mks[v].sum())
    frame = P.object_frame(scene, cams)
    data = FitData(render=renderer.data, target=jnp.asarray(tgt, dt), fixed={k: jnp.asarray(v, dt) for k, v in
                                                                              values.items()},
                   frame=frame, const=jnp.asarray(const, dt), count=jnp.asarray(count, dt),
                   scale=jnp.asarray(1.0, dt),
                   weight=None if wimgs is None else jnp.asarray(renderer.samples_of(wimgs), dt))
    static = FitStatic(config=renderer.config, spec=spec)
    return static, data, renderer, values, imgs, cams


#: how :func:`fit` weighs the residuals: "noise", by each pixel's noise (sRGB targets:
#: :func:`fitting.report.pixel_weights`; linear targets are weighted alike either way), or "uniform"
WEIGHTINGS = ("noise", "uniform")


def _weight_images(renderer: Renderer, imgs, masks) -> list:
    """:func:`fitting.report.pixel_weights` of the targets ``imgs``, over the object's pixels (``masks``, else the
    pixels the start covers): float [M, N, 3] per view."""
    if masks is None:
        V, Ps = renderer.pixel.shape
        covered = renderer.images(np.ones((V, Ps, 3)), background=np.zeros(3))
        masks = [np.asarray(c)[..., 0] > 0.5 for c in covered]
    return pixel_weights(imgs, masks)


def subset_data(data: FitData, renderer: Renderer, imgs, max_per_view: int | None,
                pad_to: int | None = None) -> FitData:
    """The fit data restricted to a regular subset of at most ``max_per_view`` samples per view.

    With ``pad_to`` (the samples per view of ``data``, shared by a batch) the shapes depend on
    ``pad_to`` and ``max_per_view`` only: ``data`` itself if ``pad_to <= max_per_view``, else a subset
    padded to exactly ``max_per_view`` samples per view.
    """
    if max_per_view is None or (max(renderer.counts) <= max_per_view if pad_to is None else pad_to <= max_per_view):
        return data
    sub = renderer.subset(max_per_view, pad_to=None if pad_to is None else max_per_view)
    dt = data.target.dtype
    weight = None
    if data.weight is not None:  # the full set's weights, as images, gathered at the subset's samples
        weight = jnp.asarray(sub.samples_of(renderer.images(np.asarray(data.weight), background=np.ones(3))), dt)
    return dataclasses.replace(data, render=sub.data, target=jnp.asarray(sub.samples_of(imgs), dt),
                               scale=jnp.asarray(sum(renderer.counts) / sum(sub.counts), dt), weight=weight)


def _light_guesses(spec: P.ParamSpec, data: FitData, values, cams, *, seed: int, use_data: bool = True,
                   encoding: str = "linear"):
    """The data-driven light starts: (surface, guess, candidates).

    surface: (points, normals) of the G-buffer samples (for :func:`fitting.params.dead_lights`); guess: the
    lighting-basis guess [L, 3] (None without ``use_data`` or when it finds nothing); candidates: when the
    lights are not interchangeable (:func:`fitting.params.distinct_lights`), the guess under every assignment
    of the lights and mirrored, best first (:func:`fitting.params.ranked_assignments`), else None.
    """
    points, normals, colors, tgt = _samples_for_guess(data, encoding)
    surface = (points, normals)
    if not use_data:
        return surface, None, None
    distinct = P.distinct_lights(spec, values)
    guess = P.lighting_basis_guess(points, normals, colors, tgt, data.frame, spec.num_lights, seed=seed,
                                   intensities=values["light_intensities"] if distinct else None)
    cands = None
    if guess is not None and distinct:
        cands = P.ranked_assignments(guess, points, normals, colors, tgt, data.frame, cams,
                                     values["light_intensities"], values["ambient"], seed=seed)
    return surface, guess, cands


def _samples_for_guess(data: FitData, encoding: str):
    """(points, normals, colors, linear target) float64 [Q, 3] of the G-buffer samples."""
    rd = data.render
    tgt = np.take_along_axis(np.asarray(data.target), np.asarray(rd.slot)[..., None], axis=1).reshape(-1, 3)
    if encoding == "srgb":  # the lighting basis is linear in radiance
        tgt = srgb_to_linear_numpy(tgt)
    return (np.asarray(rd.mesh.verts, np.float64), np.asarray(rd.normals, np.float64),
            np.asarray(rd.mesh.colors, np.float64), tgt)


def _direction_guess(spec: P.ParamSpec, data: FitData, *, seed: int, encoding: str) -> np.ndarray | None:
    """The lighting-basis guess (:func:`fitting.params.lighting_basis_guess`) of the directional lights'
    directions [D, 3]: candidate lights 10^4 bounding radii away are directional to 1e-4."""
    points, normals, colors, tgt = _samples_for_guess(data, encoding)
    far = P.lighting_basis_guess(points, normals, colors, tgt, data.frame, spec.shape("light_directions")[0],
                                 radii=(1e4,), seed=seed)
    return None if far is None else far - np.asarray(data.frame.center, np.float64)


def _revive(u: dict, frame: P.Frame, surface: tuple, preferred, seed: int):
    """:func:`fitting.params.revive_dead_lights` on the unconstrained light positions of every start [S, L, 3]."""
    lp = np.asarray(P.to_physical({"light_positions": u["light_positions"]}, frame)["light_positions"], np.float64)
    new, moved = P.revive_dead_lights(lp, surface, frame, preferred=preferred, seed=seed)
    if not moved:
        return u, 0
    dt = u["light_positions"].dtype
    return {**u, "light_positions": jnp.asarray(P.to_unconstrained({"light_positions": new}, frame)["light_positions"],
                                                dt)}, moved


def _match_lights_to(spec: P.ParamSpec, other: np.ndarray, phi: np.ndarray, interchangeable: bool) -> np.ndarray:
    """``other`` [p] with its lights reordered to match those of ``phi`` [p] (nearest positions, optimal
    assignment) when the lights are interchangeable (a permutation of them is the same solution)."""
    if not interchangeable or "light_positions" not in spec.free or spec.num_lights < 2:
        return other
    a, b = spec.unflatten(np.asarray(other)), spec.unflatten(np.asarray(phi))
    pa, pb = np.asarray(a["light_positions"]), np.asarray(b["light_positions"])
    perm = assign(np.linalg.norm(pb[:, None] - pa[None], axis=-1))  # light i of phi <-> light perm[i] of other
    out = {n: (np.asarray(v)[perm] if n in ("light_positions", "light_intensities") else np.asarray(v))
           for n, v in a.items()}
    return np.concatenate([out[n].reshape(-1) for n in spec.free])


def _verdict(renderer: Renderer, imgs, r, mask, spec: P.ParamSpec, phi, frame: P.Frame, refined: list, *,
             noise: float | None, interchangeable: bool = False):
    """The report's :class:`fitting.report.Verdict` from the residuals at the samples (r [V*P*3], mask [V*P*3]).

    The gap is to the best other refined start whose parameters differ from the kept ones by more than two
    tolerances in some parameter (``refined``: the refinement states, each with "phi" and "cost"), lights
    matched first when they are ``interchangeable`` (the same solution with two lights swapped is no other).
    """
    V, Ps = renderer.pixel.shape
    res = renderer.images(np.asarray(r, np.float64).reshape(V, Ps, 3), background=np.zeros(3))
    kept = renderer.images(np.asarray(mask, np.float64).reshape(V, Ps, 3), background=np.zeros(3))
    covered = renderer.images(np.ones((V, Ps, 3)), background=np.zeros(3))
    keep = [np.asarray(k)[..., 0] > 0.5 for k in kept]
    masks = [np.asarray(c)[..., 0] > 0.5 for c in covered]
    scale = _scales(spec, np.asarray(phi, np.float64), np.asarray(frame.center, np.float64))
    others = [lm for lm in refined if np.max(
        np.abs(_match_lights_to(spec, np.asarray(lm["phi"]), phi, interchangeable) - phi) / scale) > 2.0]
    gap = other_loss = None
    if others:
        o = min(others, key=lambda lm: lm["cost"])
        gap = o["cost"] - min(lm["cost"] for lm in refined)  # on one measure: the refinements' scores
        other_loss = o["hist"][-1] if o["hist"] else None
    return goodness_of_fit(list(res), keep, imgs, masks, noise=noise, rss_gap=gap, other_loss=other_loss)


def _polish_candidates(s_best: int, losses: np.ndarray, start_phys: np.ndarray, polish: int) -> list[int]:
    """The starts the refinement polishes: the kept one, then the best others by Adam loss ``losses`` [S],
    skipping near-duplicates of a chosen one (all physical values ``start_phys`` [S, p] within 0.1%), at most
    ``polish`` in all."""
    out = [s_best]
    for s in np.argsort(np.where(np.isfinite(losses), losses, np.inf)):
        if len(out) >= max(1, int(polish)) or not np.isfinite(losses[s]):
            break
        if all(np.max(np.abs(start_phys[s] - start_phys[c]) / np.maximum(np.abs(start_phys[c]), 1e-2)) > 1e-3
               for c in out):
            out.append(int(s))
    return out


def _schedule(lr: float, steps: int):
    warm = max(1, min(20, steps // 10))
    return optax.warmup_cosine_decay_schedule(init_value=0.1 * lr, peak_value=lr, warmup_steps=warm,
                                              decay_steps=max(steps, warm + 1), end_value=0.02 * lr)


def _systematic(data: FitData, r: np.ndarray, real: np.ndarray, m: np.ndarray) -> np.ndarray | None:
    """The 8-bit rounding patterns of the targets (:func:`fitting.report.quantization_patterns`, drawn from
    the model ``target + r``) on the kept residual entries ``m`` [V*P*3]; None for targets not 8-bit."""
    target = np.asarray(data.target, np.float64)
    w = np.ones_like(target) if data.weight is None else np.asarray(data.weight, np.float64)
    model = target + np.asarray(r, np.float64).reshape(target.shape) / np.where(w > 0, w, 1.0)
    S = quantization_patterns(target, model, real)
    return None if S is None else S * (m * w.reshape(-1))[:, None]


def _real_pixels(data: FitData) -> np.ndarray:
    """bool [V, P]: samples that are pixels (not padding)."""
    return np.asarray(data.render.real)


def _outlier_threshold(pix: np.ndarray, real: np.ndarray, k: float, floor: float) -> float:
    """``max(k * sigma, floor)``, ``sigma = 1.4826 * median`` of the real pixels' largest channel residual ``pix``."""
    vals = pix[real]
    sigma = 1.4826 * float(np.median(vals)) if vals.size else 0.0
    return max(k * sigma, floor)


def outlier_mask(r: np.ndarray, real: np.ndarray, *, k: float = 6.0, floor: float = 5 / 255) -> np.ndarray:
    """bool [V*P*3]: residual entries of pixels kept (False: an outlier pixel, or padding).

    A pixel is an outlier when its largest channel residual exceeds
    ``max(k * sigma, floor)``, with ``sigma = 1.4826 * median`` of the pixels'
    largest channel residuals (a robust noise scale).
    """
    pix = np.abs(r.reshape(real.shape + (3,))).max(-1)
    keep = real & (pix <= _outlier_threshold(pix, real, k, floor))
    return np.repeat(keep.reshape(-1), 3)


def robust_cost(r: np.ndarray, real: np.ndarray, *, k: float = 6.0, floor: float = 5 / 255) -> float:
    """Sum over the real residual entries of ``min(r^2, tau^2)``, ``tau`` the threshold of :func:`outlier_mask`.

    What refinements and starts are compared by: a pixel the model cannot reproduce whatever its
    parameters (an edge pixel another renderer rasterized differently) costs at most ``tau^2``, so a
    point that bends every other pixel toward it does not win; pixels on the wrong side of a jump of the
    model (the specular gate) cost their full error up to ``tau`` and still count.
    """
    pix = np.abs(r.reshape(real.shape + (3,))).max(-1)
    tau = _outlier_threshold(pix, real, k, floor)
    rr = np.where(np.repeat(real.reshape(-1), 3), r, 0.0)
    return float(np.sum(np.minimum(rr * rr, tau * tau)))


#: the refinement stops when its next Gauss-Newton step moves every parameter by less than this fraction of its
#: tolerance (:data:`fitting.report.DEFAULT_TOLERANCES`): a step that no report resolves is not worth the
#: Jacobian it costs (on path-traced targets, where shadow-map texels make the cost rough at that scale, the
#: last iterations and their rejected trials were most of the refinement's time)
STEP_TOLERANCE = 1e-3


def _refine(static: FitStatic, data: FitData, state: dict, iters: int, on_step, *, robust: bool = True,
            rounds: int = 3, tol: float = 1e-10):
    """Projected Levenberg-Marquardt on the physical parameters, with outlier rounds (a generator of
    :class:`Step` requests, driven by :func:`fit_steps`' driver).

    ``state`` holds "phi" (the start) and receives, as the refinement goes,
    "phi", "r", "J" (residuals and Jacobian at phi, all pixels), "mask" (the
    residual entries kept), "hist", "phist" and "iterations" -- so that an
    interrupt keeps the last accepted point.

    Outlier rounds (``robust``): the hard-path image is discontinuous in the
    light positions where the specular gate switches (N.L = 0 with the
    reflection still toward the eye), so a few pixels can sit on the wrong side
    of a jump that no gradient sees, and hold the least-squares fit away from
    the optimum. After the iterations converge, pixels whose residual is an
    outlier (:func:`outlier_mask`) are left out and the iterations resume;
    the point with the lowest :func:`robust_cost` (without ``robust``: the lowest full image error) is kept.
    """
    lo, hi = static.spec.bounds()
    dt = data.target.dtype
    real = _real_pixels(data)

    def evaluate(phi):
        r, J = yield Step("jacobian", static, (jnp.asarray(phi, dt), data))
        return np.asarray(r, np.float64), np.asarray(J, np.float64)

    def trial(phi):  # (residuals, Jacobian or None: computed if the trial is accepted)
        if real.size < TRIAL_PROGRAM_SAMPLES:
            return (yield from evaluate(phi))
        r = yield Step("residuals", static, (jnp.asarray(phi, dt), data))
        return np.asarray(r, np.float64), None

    const, count = float(data.const), float(data.count)
    center = np.asarray(data.frame.center, np.float64)
    phi = np.clip(np.asarray(state["phi"], np.float64), lo, hi)
    r, J = yield from evaluate(phi)
    mask = np.repeat(real.reshape(-1), 3)
    score = (lambda r: robust_cost(r, real)) if robust else (lambda r: float(r @ r))
    best = (score(r), phi, r, J)
    state.update(phi=phi, r=r, J=J, mask=mask, cost=best[0])
    it_total = 0
    for _round in range(rounds if robust else 1):
        m = mask.astype(np.float64)
        cost = float((r * m) @ (r * m))
        mu = 1e-3
        while it_total < iters:
            tiny = STEP_TOLERANCE * _scales(static.spec, phi, center)
            for delta, mu in damped_steps(J * m[:, None], r * m, mu, tries=12):  # noqa: B007, B020 (the damping carries over)
                new = np.clip(phi + delta, lo, hi)
                if np.all(np.abs(new - phi) <= tiny):  # converged: a step no report resolves, not worth a Jacobian
                    break
                r2, J2 = yield from trial(new)
                cost2 = float((r2 * m) @ (r2 * m))
                if np.isfinite(cost2) and cost2 < cost:
                    if J2 is None:  # the Jacobian program's residuals from here on (the same to rounding)
                        r2, J2 = yield from evaluate(new)
                        cost2 = float((r2 * m) @ (r2 * m))
                    break  # accepted
            else:  # no damping decreases the cost
                break
            if np.all(np.abs(new - phi) <= tiny):
                break
            decrease = cost - cost2
            step = np.abs(new - phi) / np.maximum(np.abs(new), 1e-3)
            phi, r, J, cost = new, r2, J2, cost2
            mu = max(mu / 4, 1e-12)
            it_total += 1
            full, sc = float(r @ r), score(r)
            if sc < best[0]:
                best = (sc, phi, r, J)
            state["hist"].append((full + const) / count)
            state["phist"].append(phi.copy())
            state.update(phi=phi, r=r, J=J, iterations=it_total, cost=sc)
            on_step(it_total - 1, state["hist"][-1])
            if decrease <= tol * cost or float(step.max(initial=0.0)) < 1e-9 or cost <= 1e-16 * count:
                break
        if not robust or it_total >= iters:
            break
        new_mask = outlier_mask(r, real)
        if np.array_equal(new_mask, mask):
            break
        mask = new_mask
    cost, phi, r, J = best
    state.update(phi=phi, r=r, J=J, cost=cost,
                 mask=outlier_mask(r, real) if robust else np.repeat(real.reshape(-1), 3))


def _kept_rms(lm: dict) -> float:
    """RMS of a refinement state's kept residual entries."""
    m = lm["mask"]
    return math.sqrt(float(np.sum(np.where(m, lm["r"], 0.0) ** 2)) / max(int(m.sum()), 1))


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """The search, refinement and report options of :func:`fit_steps`, checked (:func:`_check_options`; each
    documented there). ``tolerances``: sorted ({name: relative tolerance}) items, or None (the defaults)."""

    steps: int
    starts: int
    keep: int
    explore: float
    lr: float
    refine: int
    seed: int
    polish: int
    robust: bool
    restarts: int
    noise_floor: float
    noise: float | None
    tolerances: tuple | None
    report: bool

    @property
    def tolerance_map(self) -> dict | None:
        return None if self.tolerances is None else dict(self.tolerances)


def _check_options(*, restarts, steps, starts, refine, keep, lr, explore, free, fixed, init, seed=0, polish=2,
                   robust=True, noise_floor=1 / 255, noise=None, tolerances=None, report=True) -> FitOptions:
    """Check :func:`fit_steps`' options (OptionError naming the bad one) and the free, fixed and init names;
    returns the :class:`FitOptions` (counts as ints, keep at least 1)."""
    if int(restarts) < 0:
        raise OptionError(f"restarts must be >= 0, got {restarts!r}")
    if int(steps) < 0 or int(starts) < 1 or int(refine) < 0:
        raise OptionError(f"need steps >= 0, starts >= 1, refine >= 0; got steps={steps}, starts={starts}, "
                          f"refine={refine}")
    if not (lr > 0 and np.isfinite(lr)):
        raise OptionError(f"lr must be a positive number, got {lr!r}")
    free_c, _ = P.check_names(free, fixed)
    P.check_init(init, free_c)
    if not 0.0 <= explore <= 1.0:
        raise OptionError(f"explore must be a fraction in [0, 1], got {explore!r}")
    return FitOptions(steps=int(steps), starts=int(starts), keep=max(1, int(keep)), explore=float(explore),
                      lr=float(lr), refine=int(refine), seed=int(seed), polish=int(polish), robust=bool(robust),
                      restarts=int(restarts), noise_floor=float(noise_floor), noise=noise, report=bool(report),
                      tolerances=None if tolerances is None else tuple(sorted(dict(tolerances).items())))


@dataclasses.dataclass
class _Setup:
    """A prepared fit (:func:`_setup`): what :func:`prepare` returns, the Adam phase's data (a pixel subset of
    ``data``, :func:`subset_data`), the light starts of :func:`_light_guesses` (None where light positions are
    not free or the renderer has no G-buffer) and the initial unconstrained values ``u`` ({name: [S, ...]})."""

    static: FitStatic
    data: FitData
    data_adam: FitData
    renderer: Renderer
    values: dict
    imgs: list
    cams: list
    surface: tuple | None
    guess: np.ndarray | None
    cands: list | None
    u: dict


def _setup(scene: Scene, targets, *, free, fixed, cameras, coverage, shader, terms, rgb, raster, pad_to,
           adam_pixels, init, starts: int, seed: int, encoding: str = "auto", masks=None,
           weighting: str = "noise") -> _Setup:
    """Prepare a fit (:func:`prepare`) and draw its ``starts`` initial values (:func:`fitting.params.default_init`)."""
    encoding = target_encoding(targets, encoding)
    static, data, renderer, values, imgs, cams = prepare(scene, targets, free=free, fixed=fixed, cameras=cameras,
                                                         coverage=coverage, shader=shader, terms=terms, rgb=rgb,
                                                         raster=raster, pad_to=pad_to, encoding=encoding,
                                                         masks=masks, weighting=weighting)
    spec = static.spec
    if static.config.shadows is not None:  # the search's model casts no shadows (_refining: the refinement's does)
        static = dataclasses.replace(static, config=dataclasses.replace(static.config, shadows=None))
    data_adam = subset_data(data, renderer, imgs, adam_pixels, pad_to=pad_to)
    guess = cands = surface = dguess = None
    given = lambda name: init == "scene" or (isinstance(init, Mapping) and name in init)  # noqa: E731
    if "light_positions" in spec.free and renderer.config.gbuffer:
        surface, guess, cands = _light_guesses(spec, data_adam, values, cams, seed=seed, encoding=encoding,
                                               use_data=not given("light_positions"))
    if "light_directions" in spec.free and renderer.config.gbuffer and not given("light_directions"):
        dguess = _direction_guess(spec, data_adam, seed=seed, encoding=encoding)
    init_phys = P.default_init(spec, values, data.frame, cams, starts=starts, seed=seed, init=init, guess=guess,
                               candidates=cands, surface=surface, direction_guess=dguess)
    dt = data.target.dtype
    u = P.to_unconstrained(init_phys, data.frame)
    u = {k: jnp.asarray(v, dt) for k, v in u.items()}
    return _Setup(static=static, data=data, data_adam=data_adam, renderer=renderer, values=values, imgs=imgs,
                  cams=cams, surface=surface, guess=guess, cands=cands, u=u)


#: headroom of the shadow maps' plan counted for the refinement (the lights move a little in it: each capacity
#: scaled, without :func:`jaxshade.plan_shadows`' room for triangles changing window size, which made the
#: refinement's Jacobian 7x slower on the benchmark's torus over a plane), and the refinements run again at most
#: after a re-plan (:func:`_shadows_fit`)
SHADOW_HEADROOM, SHADOW_REPLANS = 1.25, 2
#: the plan holds the maps of each candidate's point lights at these multiples of their distance from the center
#: (a light beyond SHADOW_FAR bounding radii is planned there: its object is a few texels wide)
SHADOW_DISTANCES, SHADOW_FAR = (0.7, 1.0, 1.4), 1e3


def _shadow_plan(scene: Scene, shadows, spec: P.ParamSpec, fixed: dict, phis, headroom: float = SHADOW_HEADROOM,
                 base=None, distances=SHADOW_DISTANCES):
    """``shadows`` with the plan of its maps for the lights of every free-parameter vector in ``phis`` (each
    [p]), the point lights also at ``distances`` times their distance from the center, united
    (:meth:`jaxshade.RasterPlan.union`), and with the plan ``base`` if given, with ``headroom``."""
    plan = None
    frame = P.object_frame(scene)
    center, radius = np.asarray(frame.center, np.float64), float(frame.radius)
    for phi in phis:
        phys = spec.unflatten(jnp.asarray(np.asarray(phi, np.float64), scene.mesh.verts.dtype))
        _, lights, _ = P.assemble(phys, fixed)
        directional = P.assemble_extra(phys, fixed).get("directional", scene.directional)
        off = np.asarray(lights.positions, np.float64) - center
        far = np.linalg.norm(off, axis=-1, keepdims=True) / radius
        off = off * np.minimum(1.0, SHADOW_FAR / np.maximum(far, 1e-300))  # planned no farther than SHADOW_FAR
        for scale in distances:  # the point lights nearer and farther: the refinement's steps move them
            pos = center + scale * off
            moved = PointLights(positions=pos.astype(lights.positions.dtype), intensities=lights.intensities,
                                attenuation=lights.attenuation)
            sc = scene.replace(lights=moved, directional=directional, shadows=dataclasses.replace(shadows, plan=None))
            p = plan_shadows(sc).shadows.plan
            plan = p if plan is None or p is None else plan.union(p)
            if not lights.num_lights:
                break
    if plan is not None and headroom != 1:
        plan = dataclasses.replace(plan, capacities=tuple(round_capacity(c, headroom) if c else 0
                                                          for c in plan.capacities))
    if base is not None and plan is not None:
        plan = base.union(plan)
    return dataclasses.replace(shadows, plan=plan)


def _shadows_fit(setup: _Setup, scene: Scene, phi) -> bool:
    """Whether the maps of the lights of ``phi`` [p] fit the plan of the setup's shadows (True without shadows).

    The refinement's maps are drawn with a plan counted at its start (:func:`_refining`): a light that moved
    beyond it drops work in its maps (not reported from inside the step); the kept point is checked here, on
    the host, and refined again with a new plan when it does not fit."""
    shadows = setup.static.config.shadows
    if shadows is None or shadows.plan is None:
        return True
    need = _shadow_plan(scene, dataclasses.replace(shadows, plan=None), setup.static.spec, setup.data.fixed, [phi],
                        headroom=1.0, distances=(1.0,)).plan
    return need is None or shadows.plan.union(need) == shadows.plan


def _refining(setup: _Setup, scene: Scene, phis, grow: bool = False) -> _Setup:
    """The setup of the refinement and the report: the scene's shadows, planned at the lights of the
    candidates ``phis`` (the search ran without them; ``grow``: united with the refinement's plan so far), or
    ``setup`` itself for a scene without shadows."""
    shadows = setup.renderer.config.shadows
    if shadows is None:
        return setup
    shadows = _shadow_plan(scene, shadows, setup.static.spec, setup.data.fixed, phis,
                           base=setup.static.config.shadows.plan if grow else None)
    config = dataclasses.replace(setup.renderer.config, shadows=shadows)
    return dataclasses.replace(setup, static=dataclasses.replace(setup.static, config=config),
                               renderer=dataclasses.replace(setup.renderer, config=config))


def _start_values(spec: P.ParamSpec, frame: P.Frame, u: dict) -> np.ndarray:
    """float64 [S, p]: the free physical values of every start of the unconstrained ``u`` ({name: [S, ...]})."""
    return np.asarray(jax.vmap(lambda ui: spec.flatten(P.to_physical(ui, frame)))(u), np.float64)


@dataclasses.dataclass
class _Search:
    """What the Adam phase (:func:`_adam_search`) leaves; S starts, S' of them still optimized at the end.

    Attributes:
      u, best_u: {name: [S', ...]} current and best unconstrained values of the starts still optimized;
        best_loss: [S'] the best loss of each; alive: int [S'] their indices among all S starts.
      start_phys: float [S, p] best physical values of every start (NaN: not yet recorded; the kept
        starts' are recorded by :func:`_kept_start`); record: float [S] best loss of every start.
      hist_starts: per step float [S] loss of every start (NaN: dropped); phys_hist: per step [S, p].
      best_seen: lowest loss seen (all starts); search: the counts of ``FitResult.search``;
      interrupted: a KeyboardInterrupt stopped the phase.
    """

    u: dict
    best_u: dict
    best_loss: jnp.ndarray
    alive: np.ndarray
    start_phys: np.ndarray
    record: np.ndarray
    hist_starts: list
    phys_hist: list
    best_seen: float
    search: dict
    interrupted: bool


def _adam_search(setup: _Setup, opts: FitOptions, notify):
    """The search phase: multi-start Adam (a generator of :class:`Step` requests; returns a :class:`_Search`).

    All ``opts.starts`` run together for the first ``opts.explore`` fraction of the ``opts.steps``, then only
    the ``opts.keep`` best continue (successive halving); between the phases every dead light is moved to a lit
    place (:func:`_revive`). ``notify`` receives a :class:`StepInfo` after every step. A KeyboardInterrupt (at
    a step or from ``notify``) ends the phase with the best values so far.
    """
    static, data, data_adam, surface = setup.static, setup.data, setup.data_adam, setup.surface
    spec, dt = static.spec, data.target.dtype
    steps, starts, keep, explore, seed = opts.steps, opts.starts, opts.keep, opts.explore, opts.seed
    sched = _schedule(opts.lr, steps)
    u = setup.u
    opt_state = optax.scale_by_adam().init(u)
    best_u = u
    best_loss = jnp.full((starts,), jnp.inf, dt)
    hist_starts, phys_hist = [], []
    interrupted = False
    best_seen = np.inf
    alive = np.arange(starts)  # original index of every start still optimized
    start_phys = np.full((starts, spec.size), np.nan)  # best physical values of every start
    record = np.full((starts,), np.inf)  # best loss of every start (dropped ones keep theirs)
    prune_at = int(round(explore * steps)) if starts > keep else -1
    revive_at = int(round(explore * steps))
    preferred = setup.cands[0] if setup.cands else setup.guess
    search = {"assignments": len(setup.cands) if setup.cands else 0, "dead_lights_moved": 0, "restarts": 0}
    try:
        for t in range(steps):
            if t == prune_at:  # successive halving: keep the `keep` best starts
                bl = np.asarray(best_loss, np.float64)
                order = np.argsort(bl)[:keep]
                sel = jnp.asarray(order)
                take = lambda x: x[sel] if getattr(x, "ndim", 0) >= 1 else x  # noqa: E731
                start_phys[alive] = _start_values(spec, data.frame, best_u)
                u, best_u, best_loss = (jax.tree_util.tree_map(take, x) for x in (u, best_u, best_loss))
                opt_state = jax.tree_util.tree_map(take, opt_state)
                alive = alive[order]
            if t == revive_at and surface is not None:  # between the phases: no light left in the dark
                u, moved = _revive(u, data.frame, surface, preferred, seed)
                search["dead_lights_moved"] += moved
            out = yield Step("adam", static, (u, opt_state, best_u, best_loss, jnp.asarray(sched(t), dt), data_adam))
            u, opt_state, best_u, best_loss, losses, phys = out
            losses = np.asarray(losses, np.float64)
            row = np.full((starts,), np.nan)
            row[alive] = losses
            hist_starts.append(row)
            prow = np.full((starts, spec.size), np.nan)
            prow[alive] = np.asarray(phys, np.float64)
            phys_hist.append(prow)
            record[alive] = np.minimum(record[alive], losses)
            best_seen = min(best_seen, float(losses.min()))
            notify(StepInfo("adam", t, best_seen, row))
    except KeyboardInterrupt:
        interrupted = True
    return _Search(u=u, best_u=best_u, best_loss=best_loss, alive=alive, start_phys=start_phys, record=record,
                   hist_starts=hist_starts, phys_hist=phys_hist, best_seen=best_seen, search=search,
                   interrupted=interrupted)


def _kept_start(spec: P.ParamSpec, frame: P.Frame, found: _Search, steps: int):
    """The start the Adam phase keeps: (index, its physical values phi [p], start losses [S] (NaN: none)).

    Records the best physical values of the starts still optimized in ``found.start_phys``.
    """
    bl = np.asarray(found.best_loss, np.float64)
    if steps > 0 and np.isfinite(bl).any():
        k_best = int(np.argmin(bl))
        s_best = int(found.alive[k_best])
        u_best = jax.tree_util.tree_map(lambda x: x[k_best], found.best_u)
    else:
        s_best = 0
        u_best = jax.tree_util.tree_map(lambda x: x[0], found.u)
    start_losses = np.where(np.isfinite(found.record), found.record, np.nan)
    if steps > 0:
        found.start_phys[found.alive] = _start_values(spec, frame, found.best_u)
    phi = np.asarray(spec.flatten(P.to_physical(u_best, frame)), np.float64)
    return s_best, phi, start_losses


@dataclasses.dataclass
class _Refined:
    """What the refinement phase (:func:`_refinement`) leaves.

    Attributes:
      start: the kept start's index; phi: float64 [p] its physical values (refined, or the search's);
      start_losses: float [S] the best Adam loss of every start (NaN: none);
      best: the refinement state of ``phi`` (:func:`_polish`; None without a refinement); refined: every
      refinement's state; interrupted: a KeyboardInterrupt stopped the search or the refinement.
    """

    start: int
    phi: np.ndarray
    start_losses: np.ndarray
    best: dict | None
    refined: list
    interrupted: bool

    def _get(self, key: str):
        return None if self.best is None else self.best.get(key)

    r = property(lambda self: self._get("r"), doc="float64 [V*P*3] residuals at phi (None without a refinement)")
    J = property(lambda self: self._get("J"), doc="float64 [V*P*3, p] their Jacobian (None likewise)")
    mask = property(lambda self: self._get("mask"), doc="bool [V*P*3] the residual entries kept (None likewise)")


def _refinement(setup: _Setup, scene: Scene, found: _Search, opts: FitOptions, notify):
    """The refinement phase: Gauss-Newton from the kept start and up to ``opts.polish - 1`` others
    (:func:`_polish`), with the scene's shadows planned at their lights (:func:`_refining`); a kept point
    whose shadow maps do not fit that plan is refined again with a larger one, at most :data:`SHADOW_REPLANS`
    times (a generator of :class:`Step` requests; returns the refinement's setup and a :class:`_Refined`)."""
    static, data = setup.static, setup.data
    s_best, phi, start_losses = _kept_start(static.spec, data.frame, found, opts.steps)
    interrupted = found.interrupted
    lm_best, refined = None, []
    candidates = (_polish_candidates(s_best, start_losses, found.start_phys, opts.polish)
                  if opts.steps > 0 and opts.refine > 0 else [s_best])
    if not interrupted:
        setup = _refining(setup, scene, [phi if c == s_best else found.start_phys[c] for c in candidates])

    def polish(candidates, s_best, phi):
        return _polish(setup.static, data, candidates, s_best, phi, found.start_phys, refine=opts.refine,
                       robust=opts.robust, noise_floor=opts.noise_floor,
                       on_step=lambda it, loss: notify(StepInfo("refine", it, min(found.best_seen, loss))))

    if opts.refine > 0 and not interrupted:
        lm_best, refined, interrupted = yield from polish(candidates, s_best, phi)
        for _ in range(SHADOW_REPLANS):  # the kept point's maps must fit their plan: else re-plan, refine again
            if lm_best is None or interrupted or _shadows_fit(setup, scene, lm_best["phi"]):
                break
            setup = _refining(setup, scene, [lm_best["phi"]], grow=True)
            again, more, interrupted = yield from polish([lm_best["start"]], lm_best["start"], lm_best["phi"])
            refined += more
            lm_best = again if again is not None else lm_best
    if lm_best is not None:
        s_best, phi = lm_best["start"], lm_best["phi"]
    return setup, _Refined(start=s_best, phi=phi, start_losses=start_losses, best=lm_best, refined=refined,
                           interrupted=interrupted)


def _polish(static: FitStatic, data: FitData, candidates: list[int], s_best: int, phi: np.ndarray,
            start_phys: np.ndarray, *, refine: int, robust: bool, noise_floor: float, on_step):
    """Gauss-Newton refinement (:func:`_refine`) of the ``candidates`` (start indices, the kept one ``s_best``
    from ``phi`` [p], the others from ``start_phys`` [S, p]) in turn, until one reproduces the images to a
    tenth of ``noise_floor`` (a generator of :class:`Step` requests).

    Returns (best, refined, interrupted): the refinement state of the lowest cost (None if none ran),
    all of them (each a dict with "phi", "r", "J", "mask", "hist", "phist", "iterations", "start", "cost"),
    and whether a KeyboardInterrupt stopped it.
    """
    lm_best, refined, interrupted = None, [], False
    for s in candidates:
        start = phi if s == s_best else start_phys[s]
        lm = {"phi": start, "hist": [], "phist": [], "iterations": 0, "start": s}
        try:
            yield from _refine(static, data, lm, refine, on_step, robust=robust)
        except KeyboardInterrupt:
            interrupted = True
        if lm.get("r") is not None:  # its "cost": _refine's score of the point it kept
            refined.append(lm)
            if lm_best is None or lm["cost"] < lm_best["cost"]:
                lm_best = lm
        if interrupted:
            break
        # the images are reproduced to a tenth of the noise floor (an 8-bit level): no other start can do
        # meaningfully better, skip the remaining candidates
        if lm_best is not None and _kept_rms(lm_best) < 0.1 * noise_floor:
            break
    return lm_best, refined, interrupted


def _report_steps(setup: _Setup, kept: _Refined, opts: FitOptions, *, truth):
    """The report phase: the uncertainty report at the kept point ``kept.phi`` [p] (a generator of :class:`Step`
    requests: the Jacobian when the refinement left none), compared with ``truth`` if given.

    Returns (report, r, interrupted): the :class:`fitting.report.Report` (None if interrupted), the
    residuals at the kept point [V*P*3] (those computed here when there were none) and whether a
    KeyboardInterrupt stopped it.
    """
    static, data, spec, phi = setup.static, setup.data, setup.static.spec, kept.phi
    r, J, mask = kept.r, kept.J, kept.mask
    try:
        if J is None:
            rr, JJ = yield Step("jacobian", static, (jnp.asarray(phi, data.target.dtype), data))
            r, J = np.asarray(rr, np.float64), np.asarray(JJ, np.float64)
        real = _real_pixels(data)
        if mask is None:
            mask = outlier_mask(r, real) if opts.robust else np.repeat(real.reshape(-1), 3)
        m = mask.astype(np.float64)
        verdict = _verdict(setup.renderer, setup.imgs, r, mask, spec, phi, data.frame, kept.refined, noise=opts.noise,
                           interchangeable=not P.distinct_lights(spec, setup.values))
        rep = build_report(spec, phi, r * m, J * m[:, None], frame=data.frame, fixed=setup.values,
                           n_data=int(mask.sum()), noise_floor=opts.noise_floor, tolerances=opts.tolerance_map,
                           excluded=int(real.sum() - mask.reshape(real.shape + (3,))[..., 0].sum()),
                           verdict=verdict, systematic=_systematic(data, r, real, m),
                           blocks=pixel_blocks(setup.renderer.pixel, [n for _, n in setup.renderer.resolutions]))
        if truth is not None:
            rep = rep.compare(truth)
    except KeyboardInterrupt:
        return None, r, True
    return rep, r, False


def _result(scene: Scene, setup: _Setup, found: _Search, kept: _Refined, r, *, starts: int, report: Report | None,
            interrupted: bool, timings: dict, seconds: float) -> FitResult:
    """The :class:`FitResult` of the kept point ``kept.phi`` [p] (``r``: its residuals [V*P*3] or None)."""
    spec, data = setup.static.spec, setup.data
    s_best, phi, start_losses, lm_best = kept.start, kept.phi, kept.start_losses, kept.best
    history = [h[s_best] for h in found.hist_starts]
    param_history = [p[s_best] for p in found.phys_hist]
    if lm_best is not None:
        history += lm_best["hist"]
        param_history += lm_best["phist"]
    phys_final = spec.unflatten(jnp.asarray(phi, data.target.dtype))
    mat, lights, amb = P.assemble(phys_final, data.fixed)
    extra = P.assemble_extra(phys_final, data.fixed)
    # the loss of the returned parameters: the last Gauss-Newton residuals, else the best Adam loss (on the
    # Adam pixel subset when one was used)
    loss = float(np.nanmin(start_losses)) if np.isfinite(start_losses).any() else float(np.nan)
    if r is not None:
        loss = (float(np.asarray(r) @ np.asarray(r)) + float(data.const)) / float(data.count)
    kinds = {k: v for k, v in extra.items() if k in ("directional", "environment")}
    return FitResult(material=mat, lights=lights, ambient=amb, extra=extra,
                     scene=scene.replace(material=mat, lights=lights, ambient=amb, **kinds),
                     loss=loss, history=np.asarray(history, np.float64),
                     history_starts=np.asarray(found.hist_starts, np.float64).reshape(-1, starts),
                     param_history=np.asarray(param_history, np.float64).reshape(-1, spec.size),
                     labels=spec.labels(), start_losses=start_losses, best_start=s_best, seconds=seconds,
                     timings=timings, interrupted=interrupted, report=report, spec=spec,
                     physical={k: np.asarray(v) for k, v in phys_final.items()}, renderer=setup.renderer,
                     targets=setup.imgs, iterations=lm_best["iterations"] if lm_best is not None else 0,
                     start_params=found.start_phys, search=found.search)


def fit_steps(scene: Scene, targets, *, free: Sequence[str] = P.DEFAULT_FREE, fixed: Mapping[str, Any] | None = None,
        init: Any = None, cameras=None, steps: int = 200, starts: int = 32, keep: int = 4, explore: float = 0.2,
        lr: float = 0.05, refine: int = 30,
        seed: int = 0, shader: str = "phong", terms="combined", coverage: str = "hard",
        rgb: Sequence[str] | None = None, truth=None, report: bool = True, progress: bool | None = None,
        callback: Callable[[StepInfo], None] | None = None, noise_floor: float = 1 / 255,
        tolerances: Mapping[str, float] | None = None, raster: str = "auto",
        adam_pixels: int | None = 1024, robust: bool = True, polish: int = 2, pad_to: int | None = None,
        noise: float | None = None, restarts: int = 4, encoding: str = "auto", masks=None, weighting: str = "noise"):
    """Recover material, light and ambient parameters from target images of known geometry.

    Model: the images :func:`jaxshade.render` makes of ``scene`` seen by
    ``cameras`` with the free parameters replaced (Phong color model,
    ``shader``, ``terms``; hard coverage). Loss: the mean squared error over all
    pixels and all three channels of all views,
    ``sum_v sum_pixels sum_rgb (render - target)^2 / (V * M * N * 3)``.

    Args:
      scene: geometry (mesh with colors or texture), the camera when
        ``cameras`` is None, the background, and the value of every parameter
        that is neither free nor in ``fixed`` (free values in the scene are
        ignored unless ``init="scene"``).
      targets: float [M, N, 3] (one view), [V, M, N, 3], or a list of [M_v, N_v, 3]
        images in [0, 1] (uint8 is scaled by 1/255, uint16 by 1/65535), one per camera. Sizes must
        match the camera resolutions; NaN or Inf pixels are rejected.
      free: names of the parameters to recover, from "ka", "kd", "ks", "n",
        "light_positions", "light_intensities", "ambient", and where the scene has what they describe
        "light_directions" and "directional_intensities" (its DirectionalLights), "environment" (its
        Environment's SH coefficients), "light_attenuation" (its point lights' falloff), and "gain" (exposure
        and white balance per channel); see :mod:`fitting.params`.
      fixed: {name: value} for parameters held at a given value instead of the scene's.
      init: None (defaults: ka 0.3, kd 0.5, ks 0.5, n 10, intensities 1,
        ambient 0.3, lights on a shell of 3 bounding radii), "scene", or {name: value}.
      cameras: None, a :class:`jaxshade.Camera` (optionally with a leading
        batch axis of views), or a list of cameras.
      steps: Adam steps. starts: number of starts (light positions differ
        between starts, see :func:`fitting.params.light_starts`); all run
        together (one vmapped step) for the first ``explore`` fraction of the
        steps, then only the ``keep`` best continue (successive halving).
      lr: peak learning rate of Adam in unconstrained units (warm-up + cosine decay).
      refine: maximum Gauss-Newton (Levenberg-Marquardt) iterations after Adam (0: none).
      seed: seed of the random light starts.
      shader, terms: forward model options (as :func:`jaxshade.render`).
      coverage: "hard", "soft" or a :class:`jaxshade.Soft` (see :data:`fitting.objective.COVERAGES`): how
        pixels blend fragments (fixed during the fit, as the geometry is). Use the coverage the targets
        were made with: photographs and hard-path renders call for "hard" (soft coverage blurs silhouettes
        and, with sub-pixel triangles, widens them, so a soft model of a hard target is biased; with fixed
        geometry soft coverage adds no gradient information, only cost).
      rgb: names among ka, kd, ks, ambient fitted per channel (default: the scene value's shape).
      truth: optional ground truth (Scene, :class:`fitting.report.Truth`); the
        report then holds the error of every parameter.
      report: compute the uncertainty report.
      progress: a tqdm progress bar (if tqdm is installed): None (default) when stderr is a terminal or
        a notebook, True always, False never (see :mod:`fitting._progress`).
      callback: called with a :class:`StepInfo` after every step; raising
        KeyboardInterrupt from it stops the fit like Ctrl-C.
      noise_floor, tolerances: identifiability settings (:func:`fitting.report.build_report`).
      raster: rasterizer choice for the one-time rasterization ("auto", "dense", "windows").
      adam_pixels: the Adam phase uses a regular subset of at most this many
        covered pixels per view (None: all); the Gauss-Newton refinement and the
        report always use every pixel. Finding the basin needs far fewer pixels
        than the final precision, and the step then costs the same for every
        image size.
      polish: number of Adam starts refined by Gauss-Newton (the best ones,
        skipping near-duplicates); the lowest final loss is kept. The next
        candidate is skipped once the residual RMS is below a tenth of
        ``noise_floor`` (the targets are reproduced exactly). More than
        one guards against a start that sits near the optimum but on the wrong
        side of a discontinuity of the model (the specular gate), where
        Gauss-Newton stalls.
      pad_to: samples per view after padding (default: a bucket of the largest view's count); problems
        of equal ``pad_to``, views, lights and free set have equal step shapes (:mod:`fitting.batch`).
      robust: outlier rounds in the refinement (see :func:`_refine`): pixels
        stuck on the wrong side of a discontinuity of the model (the specular
        gate) are left out of the Gauss-Newton steps and of the report, and
        the point with the lowest full image MSE is kept.
      noise: standard deviation of the targets' noise, if known; the report's verdict
        (:func:`fitting.report.goodness_of_fit`) compares the residuals with it (default: estimated from
        the targets' own high-frequency content, :func:`fitting.report.estimate_noise`).
      restarts: when the verdict is suspect, the whole search runs again with the next seed (other random
        starts and samples), up to this many times (default 4: on the recovery benchmark's 4-light problems
        a search lands in the true basin or not by the luck of its random starts, about one search in three
        or four for the hardest; more starts per search did not help, since successive halving then keeps
        the wrong basins' early leaders; a converged fit pays for no restart); the result with
        the lowest loss is returned (``FitResult.search["restarts"]`` counts the rounds run). When
        :data:`SAME_ANSWERS` restarts in a row end within two tolerances of the search before each, the
        search is not what is wrong (the model does not explain the targets, as on a photograph with light
        the model lacks) and no further restart runs.
      encoding: the targets' color encoding: "auto" (default: uint8 and uint16 arrays, as 8-bit PNG and JPEG
        files and 16-bit PNGs load, are "srgb", float arrays "linear"; :func:`fitting.objective.target_encoding`,
        the rule of ``jaxshade fit --encoding auto``), "linear" (float renders, EXR) or "srgb" (values in [0, 1]
        of an sRGB file). The model shades in linear radiance and is encoded before it is compared, so
        residuals, noise and the verdict are in the targets' values. Float arrays of an sRGB file (a PNG
        divided by 255) need ``encoding="srgb"``.
      weighting: how the residuals of sRGB targets are weighted: "noise" (default), by the inverse of each
        pixel's noise under the rounding-plus-radiance-noise model of :func:`fitting.report.pixel_weights` (the
        encoding stretches what a model gets wrong in the dark up to 12.92 / 0.44 times; these weights take it
        back, and give a noise-free render's PNG equal weights), or "uniform" (every pixel alike, in the
        encoding). Linear targets are weighted alike either way. A given ``noise`` is then the level of the
        weighted residuals (the weights are 1 where a pixel's noise is the targets' typical level).
      masks: the pixels to compare (:func:`fitting.objective.target_masks`): bool [M, N] per view; default: a
        target's alpha channel (> 0.5), else every pixel. Photographs have real backgrounds: mask the object.
    Returns:
      :class:`FitResult`. On KeyboardInterrupt (Ctrl-C) the best parameters
      found so far are returned with ``interrupted=True``.

    Raises:
      jaxshade.OptionError: unknown parameter names, a name both free and
        fixed, bad option values. jaxshade.SceneError: targets that do not match
        the cameras or hold NaN. jaxshade.CompileLimitError: the process is too near Linux's memory-mapping
        limit to compile the fit's programs (start a fresh process).
    """
    options = dict(locals())  # (the arguments, for a restart)
    t_start = time.perf_counter()
    check_mappings(what="this fit")
    opts = _check_options(restarts=restarts, steps=steps, starts=starts, refine=refine, keep=keep, lr=lr,
                          explore=explore, free=free, fixed=fixed, init=init, seed=seed, polish=polish, robust=robust,
                          noise_floor=noise_floor, noise=noise, tolerances=tolerances, report=report)
    setup = _setup(scene, targets, free=free, fixed=fixed, cameras=cameras, coverage=coverage, shader=shader,
                   terms=terms, rgb=rgb, raster=raster, pad_to=pad_to, adam_pixels=adam_pixels, init=init,
                   starts=opts.starts, seed=opts.seed, encoding=encoding, masks=masks, weighting=weighting)
    timings = {"prepare": time.perf_counter() - t_start}
    bar = FitProgress(opts.steps, opts.refine, progress)

    def notify(info: StepInfo):
        if bar is not None:
            bar.step(info.phase, info.step, info.loss)
        if callback is not None:
            callback(info)

    t0 = time.perf_counter()
    try:
        found = yield from _adam_search(setup, opts, notify)
        timings["adam"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        setup, kept = yield from _refinement(setup, scene, found, opts, notify)
        timings["refine"] = time.perf_counter() - t1
    finally:
        if bar is not None:
            bar.close()
    t2 = time.perf_counter()
    rep, r, interrupted = None, kept.r, kept.interrupted
    if opts.report and not interrupted:
        rep, r, interrupted = yield from _report_steps(setup, kept, opts, truth=truth)
    timings["report"] = time.perf_counter() - t2
    result = _result(scene, setup, found, kept, r, starts=opts.starts, report=rep, interrupted=interrupted,
                     seconds=time.perf_counter() - t_start, timings=timings)
    return (yield from _restarts(result, setup, opts, options, t_start))


#: restarts stop after this many in a row end within two tolerances of the search before them
SAME_ANSWERS = 2


def _restarts(result: FitResult, setup: _Setup, opts: FitOptions, options: dict, t_start: float):
    """The restarts phase: while the verdict is suspect, the whole fit again with the next seed (``options``:
    :func:`fit_steps`' arguments), up to ``opts.restarts`` times; the lowest loss is kept (a generator of
    :class:`Step` requests; returns the :class:`FitResult`, ``search["restarts"]`` the rounds run).

    A deterministic restart: when :data:`SAME_ANSWERS` restarts in a row end where the search before them did,
    the search is not stuck (the model does not match the targets) and no further restart runs.
    """
    result.search["restarts"] = 0
    if not (opts.steps > 0 and result.report is not None and result.report.verdict is not None):
        return result
    spec, frame = setup.static.spec, setup.data.frame
    kept, k, repeats = result, 0, 0
    while k < opts.restarts and not kept.interrupted and not kept.report.verdict.converged:
        k += 1
        again = yield from fit_steps(**{**options, "seed": opts.seed + k, "restarts": 0})
        repeats = repeats + 1 if _same_answer(spec, frame, again, kept) else 0
        if not again.interrupted and again.loss < result.loss:
            result = again
        kept = again
        if repeats >= SAME_ANSWERS:
            break
    result.search["restarts"] = k
    result.seconds = time.perf_counter() - t_start
    return result


def _same_answer(spec: P.ParamSpec, frame: P.Frame, a: FitResult, b: FitResult) -> bool:
    """Whether two fits ended within two tolerances of each other in every free parameter (lights matched)."""
    pa, pb = (spec.flatten({k: jnp.asarray(v) for k, v in r.physical.items()}) for r in (a, b))
    pa, pb = np.asarray(pa, np.float64), np.asarray(pb, np.float64)
    pa = _match_lights_to(spec, pa, pb, True)
    scale = _scales(spec, pb, np.asarray(frame.center, np.float64))
    return bool(np.max(np.abs(pa - pb) / scale) <= 2.0) if pa.size else True


def truth_report(scene: Scene, targets, truth, *, free: Sequence[str] = P.DEFAULT_FREE,
                 fixed: Mapping[str, Any] | None = None, cameras=None, rgb: Sequence[str] | None = None,
                 shader: str = "phong", terms="combined", coverage: str = "hard", noise_floor: float = 1 / 255,
                 tolerances: Mapping[str, float] | None = None, robust: bool = True, encoding: str = "auto",
                 weighting: str = "noise") -> Report:
    """The report at the *truth*: what the images can determine, from the Jacobian at the true values.

    The benchmark's strict criterion exempts only what this calls not identifiable (:meth:`Report.failures`);
    a fit's own report never decides it. Same model options as :func:`fit`; ``truth``: a Scene,
    :class:`fitting.report.Truth` or problem. Residuals at the truth are noise (and, for targets of another
    renderer, its differences: outlier pixels are left out as in :func:`fit`). ``encoding``: the targets' color
    encoding, and ``weighting``, as :func:`fit` takes them.
    """
    static, data, renderer, values, imgs, cams = prepare(scene, targets, free=free, fixed=fixed, cameras=cameras,
                                                         coverage=coverage, shader=shader, terms=terms, rgb=rgb,
                                                         encoding=encoding, weighting=weighting)
    spec, t = static.spec, Truth.of(truth)
    phi = np.concatenate([np.broadcast_to(np.asarray(getattr(t, n), np.float64), spec.shape(n)).reshape(-1)
                          for n in spec.free])
    rr, JJ = residuals_and_jacobian(static, jnp.asarray(phi, data.target.dtype), data)
    r, J = np.asarray(rr, np.float64), np.asarray(JJ, np.float64)
    real = _real_pixels(data)
    mask = outlier_mask(r, real) if robust else np.repeat(real.reshape(-1), 3)
    m = mask.astype(np.float64)
    return build_report(spec, phi, r * m, J * m[:, None], frame=data.frame, fixed=values, n_data=int(mask.sum()),
                        noise_floor=noise_floor, tolerances=tolerances,
                        systematic=_systematic(data, r, real, m)).compare(t)


def fit(*args, **kwargs) -> FitResult:
    return run_steps(fit_steps(*args, **kwargs))


fit.__doc__ = fit_steps.__doc__
fit.__signature__ = inspect.signature(fit_steps).replace(return_annotation=FitResult)
fit_steps.__doc__ = """The generator form of :func:`fit` (same arguments; ``fit`` runs it with :func:`run_steps`).

    It yields a :class:`Step` for every device computation and receives the step's result, so
    that :func:`fitting.batch.fit_batch` can run the steps of many problems as one vmapped program.
    Its return value (``StopIteration.value``) is the :class:`FitResult`.
""" + fit.__doc__.split("\n", 1)[1]

"""The verdict of a geometry fit, and its report in the scene's units.

A geometry fit (cameras, pose, vertices; :mod:`fitting.geometry`) is judged by the rules of the
appearance fit (:func:`fitting.report.goodness_of_fit`): the residual images of the fitted scene,
rendered by the exact hard path, against a noise level that does not come from them (given, or
estimated from the targets), their spatial structure, the gap to the best restart that ended elsewhere,
and for 8-bit targets the rounding model. Two things differ from an appearance fit:

* **Which pixels are judged.** The pixels next to the fitted silhouette and to occlusion edges (a depth
  jump between neighbors), the *edge band*, are left out: there a motion of a fraction of a pixel flips
  a pixel between two surfaces. Of the others, the residual level and structure are judged inside the
  fitted silhouettes (a background of exact zeros would dilute them), and a fit off by more than a pixel
  leaves pixels of the wrong surface there. Within the band, the pixels whose target shows the surface
  across the edge are counted (:func:`flipped`): more than :data:`FLIP_FRACTION` of the band says the
  edges are off by a fraction of a pixel.
* **The noise level**, when not given, is the lower of the targets' own estimate and the RMS residual
  of the kept background (:func:`background_noise`), where the model is a flat color.
* **Misalignment** (:func:`gradient_excess`). A camera or pose off leaves residuals where the image changes
  fast; noise does not. Residuals clearly larger in the steepest quarter of the fitted image than in its
  flattest half make the fit suspect, whatever the noise level (an estimate from a textured target holds
  the texture: measured 0.09 for the framed cat at 64^2 with noise 0.01).
* **A mismatch hint** (:func:`shader_hint`). When the fit is suspect, the fitted scene is rendered with
  the scene's other shaders; one that explains the targets clearly better (a textured model fitted to
  untextured images, or the reverse) is named in the verdict's reasons, with the option to try.

:func:`scene_units` turns the report's correction parameters into what a user measures: each view's
fitted eye, look-at target and up, with the eye's and the target's standard errors in scene units, and
the object's pose as an angle and a shift in scene units.
"""
from __future__ import annotations

import functools
import math

import numpy as np

import jaxshade as js
from jaxshade.replan import plan_views

from .poses import corrected_view
from .report import Verdict, format_scene_units, goodness_of_fit, quantization_patterns, quantized

__all__ = ["edge_band", "flipped", "fitted_images", "geometry_verdict", "shader_hint", "scene_units",
           "format_scene_units", "systematic_rows", "united_plan", "OCCLUSION_JUMP", "HINT_RATIO", "FLIP_FRACTION",
           "FLIP_MIN",
           "gradient_excess", "GRADIENT_RATIO", "GRADIENT_FLOOR",
           "background_noise", "MIN_INSIDE", "MIN_BACKGROUND"]

#: neighbors whose depths differ by more than this fraction of the nearer depth lie on two surfaces
#: (an occlusion edge); within one surface neighboring pixels differ by the slope times a pixel footprint
OCCLUSION_JUMP = 0.1
#: an other shader is named when its median absolute residual is below this fraction of the fitted shader's
HINT_RATIO = 0.6
#: a fit is suspect when more than this fraction of its edge band is flipped (:func:`flipped`), and more than
#: :data:`FLIP_MIN` pixels: a silhouette off by ``x`` pixels flips about ``x / 2`` of the band (which spans both
#: sides of every edge), a converged fit a few pixels at most
FLIP_FRACTION, FLIP_MIN = 0.02, 3
#: a fit is suspect when the mean squared residual of its steepest quarter of pixels exceeds this many times
#: that of its flattest half (and 5 standard errors, and an excess RMS of GRADIENT_FLOOR or half an 8-bit level):
#: see :func:`gradient_excess`
GRADIENT_RATIO, GRADIENT_FLOOR = 1.1, 1e-5
#: the residual level is judged on the kept pixels inside the fitted silhouettes when there are at least this
#: many (else on every kept pixel): a background of exact zeros would dilute it
MIN_INSIDE = 16
#: kept background pixels needed for the background's noise estimate (:func:`background_noise`)
MIN_BACKGROUND = 64


def fitted_images(scene: js.Scene, cameras, *, shader: str, terms, encoding: str = "linear", plans=None) -> list:
    """Hard renders of the fitted scene by each camera: [(image float64 [M, N, 3] in ``encoding``, covered bool
    [M, N], depth float64 [M, N])].

    ``plans``: None, or a hard :class:`jaxshade.RasterPlan` per camera to render with first (a fit's hard stage's:
    the render program compiled for it serves every later fit that keeps the plan, where a plan counted for each
    fitted geometry can differ in a capacity and compile again); a view without one, or whose plan drops
    anything, is rendered with one plan counted for every view (:func:`united_plan`: one render program for
    all of them, where each view's own plan could compile a program of its own: measured on the geometry
    benchmark's shape fit, four views at 128^2, the fit's programs 34 -> 28 and its report 13-16 s -> 4-9 s;
    the images are the same, bit for bit, checked on the four views of its true mesh), or last with a plan
    counted for it alone."""
    out, united = [], None
    for v, cam in enumerate(cameras):
        sc = scene.replace(camera=cam)
        render = functools.partial(js.render_with_fragments, sc, shader=shader, terms=terms, encoding=encoding)
        img, frags = render(plan=plans[v], check_capacity=False) if plans is not None else (None, None)
        if frags is None or int(frags.dropped) > 0:
            united = united_plan(scene, cameras) if united is None else united
            if united:
                img, frags = render(plan=united, check_capacity=False)
        if frags is None or int(frags.dropped) > 0:
            img, frags = render()
        out.append((np.asarray(img, np.float64), np.asarray(frags.mask), np.asarray(frags.depth, np.float64)))
    return out


def united_plan(scene: js.Scene, cameras):
    """One hard :class:`jaxshade.RasterPlan` for every camera's view of ``scene`` (the union of their counted
    plans), or False where the views' plans cannot be united (a culling decision that differs)."""
    plans = plan_views([(scene.mesh, c) for c in cameras], headroom=1.0)
    try:
        return functools.reduce(lambda a, b: a.union(b), plans)
    except ValueError:
        return False


_NEIGHBORS = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]


def _shifted(a: np.ndarray, di: int, dj: int) -> np.ndarray:
    """``a`` [M, N, ...] seen from each pixel's neighbor at (di, dj) (edge pixels repeat)."""
    M, N = a.shape[:2]
    p = np.pad(a, [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2), mode="edge")
    return p[1 + di:1 + di + M, 1 + dj:1 + dj + N]


def _edges(covered: np.ndarray, depth: np.ndarray, jump: float):
    """For each of the 8 neighbors: bool [M, N], the neighbor lies across a silhouette or occlusion edge."""
    dep = np.where(covered, depth, 0.0)
    out = []
    for di, dj in _NEIGHBORS:
        c2, d2 = _shifted(covered, di, dj), _shifted(dep, di, dj)
        near = np.minimum(np.abs(dep), np.abs(d2))
        out.append((c2 != covered) | (covered & c2 & (np.abs(d2 - dep) > jump * np.maximum(near, 1e-30))))
    return out


def edge_band(covered: np.ndarray, depth: np.ndarray, *, jump: float = OCCLUSION_JUMP, edges=None) -> np.ndarray:
    """bool [M, N]: pixels next to the silhouette or to an occlusion edge (covered [M, N], depth [M, N]).

    A pixel is in the band when one of its 8 neighbors differs in coverage, or both are covered and their
    depths differ by more than ``jump`` times the nearer one. ``edges``: ``_edges`` of the view, if at hand.
    """
    return np.logical_or.reduce(_edges(covered, depth, jump) if edges is None else edges)


def flipped(img: np.ndarray, covered: np.ndarray, depth: np.ndarray, target: np.ndarray, *, contrast: float,
            jump: float = OCCLUSION_JUMP, edges=None) -> np.ndarray:
    """bool [M, N]: band pixels whose target shows the surface across the edge.

    A pixel is flipped when, for a neighbor across a silhouette or occlusion edge whose fitted value differs
    from the pixel's by more than ``contrast`` (largest channel), the target lies within a quarter of that
    difference of the neighbor's value: a pixel center on the wrong side of the edge. An antialiased target
    (a photograph, a path tracer's image) mixes the two sides in proportion to coverage, which puts it
    within a quarter of the other side only where that side covers most of the pixel. ``edges``: as
    :func:`edge_band`.
    """
    out = np.zeros(covered.shape, bool)
    for (di, dj), across in zip(_NEIGHBORS, _edges(covered, depth, jump) if edges is None else edges):
        other = _shifted(img, di, dj)
        step = np.abs(img - other).max(-1)
        out |= across & (step > contrast) & (np.abs(target - other).max(-1) < 0.25 * step)
    return out


def gradient_excess(renders, res, keep) -> tuple[float, float, float]:
    """How much the residuals grow with the fitted image's gradient: (v_high, v_low, se).

    A misaligned fit (a camera or pose off, a texture shifted) leaves residuals where the image changes
    fast, about the gradient times the local displacement; noise, 8-bit rounding and a wrong shade of a flat
    region do not depend on the gradient. ``v_high`` is the mean squared residual over the kept pixels in the
    top quarter of the fitted image's gradient magnitude (central differences, largest channel; pixels whose
    4 neighbors are kept), ``v_low`` over the bottom half; ``se``: the standard error of ``v_high`` if the
    residuals there were white noise of variance ``v_low``.
    """
    g_all, r2_all = [], []
    for (img, _, _), r, k in zip(renders, res, keep):
        inner = k[1:-1, 1:-1] & k[:-2, 1:-1] & k[2:, 1:-1] & k[1:-1, :-2] & k[1:-1, 2:]
        gy = 0.5 * (img[2:, 1:-1] - img[:-2, 1:-1])
        gx = 0.5 * (img[1:-1, 2:] - img[1:-1, :-2])
        g_all.append(np.sqrt(gx * gx + gy * gy).max(-1)[inner])
        r2_all.append((r[1:-1, 1:-1] ** 2).mean(-1)[inner])
    g, r2 = np.concatenate(g_all), np.concatenate(r2_all)
    if g.size < 16:
        return 0.0, 0.0, math.inf
    order = np.argsort(g, kind="stable")
    lo, hi = r2[order[: g.size // 2]], r2[order[-(g.size // 4):]]
    v_lo, v_hi = float(np.mean(lo)), float(np.mean(hi))
    return v_hi, v_lo, v_lo * math.sqrt(2.0 / (3 * hi.size))


def background_noise(res, keep, covered, targets) -> tuple[float, str]:
    """The noise level for the verdict when none is given, and where it came from.

    :func:`fitting.report.estimate_noise` of the targets inside the fitted silhouettes (their Laplacian),
    or, where lower, the RMS of the residuals of at least :data:`MIN_BACKGROUND` kept background pixels
    (where the model is the flat background color, so the residual is the target's noise, or a background
    the model does not have, which only raises it); at least an 8-bit level's rounding error for 8-bit
    targets. A textured target's Laplacian holds its texture (measured: 0.09 for the framed cat at 64^2
    with noise 0.01, whose background gives 0.0100).
    """
    from .report import QUANTIZATION_SIGMA, estimate_noise

    est, source = estimate_noise(targets, covered), "estimated from the target"
    bg = np.concatenate([r[k & ~c].reshape(-1) for r, k, c in zip(res, keep, covered)])
    if bg.size >= 3 * MIN_BACKGROUND:
        rms = math.sqrt(float(np.mean(bg * bg)))
        rms = max(rms, QUANTIZATION_SIGMA) if quantized(targets, covered) else rms
        if rms < est:
            est, source = rms, "estimated from the background"
    return est, source


def _judged(renders, targets):
    """(residual images [M, N, 3], kept pixels [M, N], covered [M, N], the 8 neighbors' edges of
    ``_edges``) per view; each view's edges are found once."""
    res, keep, cov, edges = [], [], [], []
    for (img, covered, depth), t in zip(renders, targets):
        res.append(img - np.asarray(t, np.float64))
        edges.append(_edges(covered, depth, OCCLUSION_JUMP))
        keep.append(~edge_band(covered, depth, edges=edges[-1]))
        cov.append(covered)
    return res, keep, cov, edges


def _median_abs(res, keep) -> float:
    flat = np.concatenate([np.abs(r[k]).reshape(-1) for r, k in zip(res, keep)])
    return float(np.median(flat)) if flat.size else 0.0


def shader_hint(scene: js.Scene, cameras, targets, keep, level: float, *, shader: str, terms,
                encoding: str = "linear") -> str | None:
    """The reason to add when other shaders explain the targets clearly better (a median absolute residual
    below :data:`HINT_RATIO` times the fitted shader's, ``level``, on the ``keep`` pixels) at the fitted
    parameters, else None.

    The median, not the RMS: a stuck fit is misaligned too, and at its camera every shader's residual RMS is
    dominated by the edges and gradients it misplaces (measured: the textured cat's stuck camera fit of a
    Phong target, 2.3% off, RMS 0.124 textured against 0.093 Phong; medians 0.059 against 0.014).

    The reason lists them and suggests the default shader "phong" when it is among them (at parameters fitted
    with the wrong model, Gouraud and Phong shading differ little, and the fit has to run again anyway),
    else the best.
    """
    others = [s for s in js.SHADERS if s != shader and (s != "texture" or scene.mesh.textured)]
    scored = []
    for s in others:
        res = [img - np.asarray(t, np.float64) for (img, _, _), t in
               zip(fitted_images(scene, cameras, shader=s, terms=terms, encoding=encoding), targets)]
        scored.append((_median_abs(res, keep), s))
    better = sorted(x for x in scored if x[0] < HINT_RATIO * level)
    if not better:
        return None
    s = "phong" if any(name == "phong" for _, name in better) else better[0][1]
    what = ""
    if shader == "texture":
        what = "the targets look untextured: "
    elif s == "texture":
        what = "the targets look textured: "
    listed = ", ".join(f"{name!r} {val:.3g}" for val, name in better)
    return (f"{what}other shaders explain the targets better than {shader!r} ({level:.3g}) at the fitted "
            f"parameters (median absolute residual {listed}): try shader={s!r} (jaxshade fit --shader {s})")


def geometry_verdict(scene: js.Scene, cameras, targets, *, masks=None, shader: str, terms,
                     noise: float | None = None, rss_gap: float | None = None,
                     other_loss: float | None = None, encoding: str = "linear",
                     plans=None) -> tuple[Verdict, list]:
    """The verdict of a geometry fit of ``targets`` (float [M, N, 3] per view), and the fitted renders.

    Args:
      scene: the fitted scene (vertices after pose and offsets, fitted appearance); cameras: fitted, per view.
      targets: the target images, or None for a fit of silhouettes alone: then the fitted coverage is
        judged against ``masks`` (float [M, N] per view in [0, 1]), where every kept pixel that disagrees
        is a silhouette off by more than the edge band.
      shader, terms: the fit's forward model; encoding: the targets' (the renders are in it).
      noise: the targets' noise standard deviation if known (else :func:`background_noise`).
      rss_gap, other_loss: as :func:`fitting.report.goodness_of_fit` (the best restart that ended elsewhere).
      plans: the renders' first plans (:func:`fitted_images`).
    Returns:
      (:class:`fitting.report.Verdict`, the renders of :func:`fitted_images`).
    """
    renders = fitted_images(scene, cameras, shader=shader, terms=terms, encoding=encoding, plans=plans)
    silhouettes = targets is None
    if targets is None:  # silhouettes: coverage against the masks, as 3-channel images
        renders = [(np.repeat(cov[..., None].astype(np.float64), 3, -1), cov, depth) for _, cov, depth in renders]
        targets = [np.repeat(np.asarray(m, np.float64)[..., None], 3, -1) for m in masks]
    res, keep, cov, edges = _judged(renders, targets)
    source = None
    if noise is None:
        noise, source = background_noise(res, keep, cov, targets)
    inside = [k & c for k, c in zip(keep, cov)]
    judged = inside if sum(int(m.sum()) for m in inside) >= MIN_INSIDE else keep
    verdict = goodness_of_fit(res, judged, targets, cov, noise=noise, rss_gap=rss_gap, other_loss=other_loss,
                              noise_source=source)
    contrast = max(6 * verdict.noise, 0.05)
    flips = sum(int(flipped(img, c, dep, np.asarray(t, np.float64), contrast=contrast, edges=e).sum())
                for (img, c, dep), t, e in zip(renders, targets, edges))
    band = sum(int((~k).sum()) for k in keep)
    verdict.flips, verdict.band = flips, band
    v_hi, v_lo, se = gradient_excess(renders, res, keep)
    quant = 0.5 / 255 if quantized(targets, cov) else 0.0
    excess = math.sqrt(max(v_hi - v_lo, 0.0))
    if v_hi > GRADIENT_RATIO * v_lo + 5 * se and excess > max(GRADIENT_FLOOR, quant):
        verdict.status = "suspect"
        verdict.reasons.append(f"the residuals grow with the image gradient (RMS {math.sqrt(v_hi):.3g} where the "
                               f"fitted image changes fastest against {math.sqrt(v_lo):.3g} where it is flattest): "
                               "the images are misaligned, a camera, pose or texture is off")
    if flips > max(FLIP_MIN, FLIP_FRACTION * band):
        verdict.status = "suspect"
        verdict.reasons.append(f"{flips} of the {band} pixels along the fitted silhouettes and occlusion edges show "
                               f"the surface across the edge ({flips / band:.1%}, > {FLIP_FRACTION:.0%}): the edges "
                               "are off by a fraction of a pixel or more")
    if not verdict.converged and not silhouettes:
        # judged on the pixels the verdict's residual RMS is of
        hint = shader_hint(scene, cameras, targets, judged, _median_abs(res, judged), shader=shader, terms=terms,
                           encoding=encoding)
        if hint:
            verdict.reasons.append(hint)
    return verdict, renders


def systematic_rows(renders, targets, layout: list) -> np.ndarray | None:
    """8-bit rounding patterns (:func:`fitting.report.quantization_patterns`) in the fit's residual layout.

    Args:
      renders: :func:`fitted_images`; targets: float [M, N, 3] per view.
      layout: per view, the residual blocks of :func:`fitting.geometry._objective` in order: "rgb"
        (M * N * 3 entries) and/or "silhouette" (M * N entries, no rounding pattern).
    Returns:
      float [R, B] (R every residual of the fit), or None when the targets are not 8-bit.
    """
    blocks = []
    for v, ((img, _, _), t, parts) in enumerate(zip(renders, targets, layout)):
        M, N = img.shape[:2]
        for part in parts:
            if part == "rgb":
                S = quantization_patterns(np.asarray(t, np.float64).reshape(1, M * N, 3), img.reshape(1, M * N, 3),
                                          np.ones((1, M * N), bool), seed=v)
                if S is None:
                    return None
                blocks.append(S)
            else:
                blocks.append(None)
    B = next(b.shape[1] for b in blocks if b is not None) if any(b is not None for b in blocks) else 0
    if not B:
        return None
    sizes = [(img.shape[0] * img.shape[1]) for (img, _, _), parts in zip(renders, layout) for _ in parts]
    return np.concatenate([b if b is not None else np.zeros((n, B)) for b, n in zip(blocks, sizes)])


def _se(J: np.ndarray, C: np.ndarray) -> np.ndarray:
    return np.sqrt(np.maximum(np.diag(J @ C @ J.T), 0.0))


def scene_units(spec, phi: np.ndarray, covariance: np.ndarray, cameras, distances, frame) -> dict:
    """The fit in the scene's units: {"cameras": [per view], "pose": {...} or None}.

    Per view: "eye", "target", "up" (float [3]) and, where the view's camera is free, "eye_se" and
    "target_se" (float [3], standard errors in scene units, from the report's ``covariance`` through the
    correction's Jacobian). "pose": "angle_deg" and "axis" of the rotation, "shift" (float [3], scene units)
    and their standard errors ("angle_se_deg", "shift_se").

    Args:
      spec: :class:`fitting.geometry.GeometrySpec`; phi: float [p] the fitted physical vector;
      covariance: float [p, p] (the report's); cameras: the *starting* cameras; distances: float [V] their
      eye-target distances; frame: the object frame (bounding radius).
    """
    labels = spec.labels()
    phi = np.asarray(phi, np.float64)
    C = np.asarray(covariance, np.float64)
    views = []
    for v, cam in enumerate(cameras):
        entry = {}
        idx = [labels.index(f"camera[{v}].{k}.{a}") for k in ("rotation", "translation") for a in "xyz"] \
            if "camera" in spec.geometry else []
        corr = phi[idx] if idx else np.zeros(6)
        d = float(distances[v])
        view = [np.asarray(a, np.float64) for a in (cam.eye, cam.target, cam.up)]
        eye, target, up = corrected_view(*view, corr, d, xp=np)  # float64 on the host: no device programs
        entry.update(eye=eye, target=target, up=up)
        if idx:
            Cv = C[np.ix_(idx, idx)]
            # the correction's Jacobian by central differences in float64 (the map is smooth; h = 1e-6 leaves
            # an error near 1e-10 of the entries, far below what a standard error needs)
            h = 1e-6
            cols = [[(a - b) / (2 * h) for a, b in zip(corrected_view(*view, corr + h * e, d, xp=np)[:2],
                                                          corrected_view(*view, corr - h * e, d, xp=np)[:2])]
                    for e in np.eye(6)]
            Je, Jt = (np.stack([c[k] for c in cols], axis=1) for k in (0, 1))
            entry.update(eye_se=_se(Je, Cv), target_se=_se(Jt, Cv))
        views.append(entry)
    pose = None
    if "pose" in spec.geometry:
        idx = [labels.index(f"pose.{k}.{a}") for k in ("rotation", "translation") for a in "xyz"]
        omega, t = phi[idx[:3]], phi[idx[3:]]
        Cp = C[np.ix_(idx, idx)]
        angle = float(np.linalg.norm(omega))
        axis = omega / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
        radius = float(frame.radius)
        pose = {"angle_deg": math.degrees(angle), "axis": axis,
                "angle_se_deg": math.degrees(float(np.sqrt(max(axis @ Cp[:3, :3] @ axis, 0.0)))),
                "shift": radius * t, "shift_se": radius * np.sqrt(np.maximum(np.diag(Cp[3:, 3:]), 0.0))}
    return {"cameras": views, "pose": pose}

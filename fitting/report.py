"""Uncertainty, identifiability and errors against the truth.

Uncertainty (Gauss-Newton / Laplace). With residuals ``r`` (fitted minus
target, every channel of every covered pixel) and their Jacobian ``J`` with
respect to the free physical parameters at the optimum, the covariance of the
estimate under i.i.d. Gaussian pixel noise is ``sigma^2 (J^T J)^-1``, with the
noise variance estimated from the residuals, ``sigma^2 = |r|^2 / (n - p)``.
The 95% interval is ``value +- 1.96 se``.

Identifiability (eigen-analysis of the normalized curvature). Each parameter
is measured in units of its *tolerance* ``tol_i * scale_i`` (1% of the value
for coefficients, intensities and ambient, 3% for the shininess, 1% of the
light's distance to the object center for a light position; values near
zero use a floor). In these units ``H = D J^T J D`` has eigenpairs
``(lambda_k, v_k)``: moving the parameters by one tolerance along ``v_k``
changes the images by ``sqrt(lambda_k)`` (root of the summed squared pixel
change). A direction is *near-null* when that change is below the image noise
``z * sigma_use`` (``sigma_use = max(sigma, noise_floor)``, the floor standing
for the quantisation of 8-bit images, so noise-free targets do not make
everything look determined): the images cannot tell the parameters apart
along it. A parameter is flagged **not identifiable** when the near-null
directions carry enough of it that its marginal 95% half-width
``z * sigma_use * sqrt(sum_k v_ik^2 / lambda_k)`` exceeds one tolerance. Typical cases: ks
and n with no visible highlight (their columns of J vanish), ka with a free
ambient (only the product is seen), the distance of a far light (only its
direction is seen).

Goodness of fit (:func:`goodness_of_fit`, the report's :class:`Verdict`). The curvature at an optimum
says nothing when the optimum is the wrong one, and the residual variance of a stuck fit absorbs the
misfit. So the verdict compares the residuals with a noise level that does not come from them -- given
(``fit(noise=)``) or estimated from the targets' own high-frequency content (:func:`estimate_noise`:
robust MAD of the Laplacian inside the object) -- and looks at their structure: white noise leaves no
smooth pattern (:func:`residual_structure`: 4 x 4 block means), a misplaced light or a wrong shininess
does. A fit whose residual level exceeds 1.5 times the noise, whose residuals keep a smooth pattern, or
which another start with different parameters matches about as well (chi-square gap < 9) is
**suspect**, and then no parameter is called identifiable.

Model error (:func:`block_sandwich`). A model that lacks an effect of the images (the light a concave surface
sends to itself, a lobe of the wrong shape) can leave residuals of noise level that look white, yet bias the
parameters: the fit absorbs the missing part. Residuals that are spatially organized pull the estimate in
different directions in different parts of the image; the cluster-robust (sandwich) covariance over 8 x 8
pixel blocks, ``H^-1 (sum_b g_b g_b^T) H^-1`` with ``g_b = J_b^T r_b``, measures that spread, and equals the
noise's ``sigma^2 H^-1`` in expectation when the residuals are independent noise. When it puts a parameter
beyond one tolerance (95%) and at more than :data:`PATTERN_RATIO` times what noise gives, the fit is
**suspect** as well: the images do not pin that parameter to its tolerance under this model.

Errors against the truth. Lights are matched to the true lights by an
optimal assignment (:func:`assign`, Hungarian algorithm) of relative
position distance; lights whose intensities differ are not interchangeable
(unless intensities are free, when the intensity distance is added).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, Mapping

import numpy as np

from .params import chart_to_direction, direction_to_chart

__all__ = ["Truth", "Estimate", "LightEstimate", "DirectionEstimate", "chart_jacobian", "Report", "build_report",
           "assign", "DEFAULT_TOLERANCES",
           "Z95", "Verdict", "goodness_of_fit", "estimate_noise", "radiance_noise", "pixel_weights",
           "residual_structure", "QUANTIZATION_SIGMA",
           "quantized", "quantization_patterns", "block_sandwich", "pixel_blocks", "PATTERN_RATIO", "PATTERN_BLOCK"]

Z95 = 1.959963984540054
#: near-null directions printed by ``str(report)`` (all are in ``Report.near_null``), and components of each
NEAR_NULL_SHOWN = 6
#: Relative tolerance per parameter (the success criteria of the recovery benchmark).
DEFAULT_TOLERANCES = {"ka": 0.01, "kd": 0.01, "ks": 0.01, "n": 0.03, "light_positions": 0.01,
                      "light_intensities": 0.01, "ambient": 0.01,
                      # light_directions: radians of direction; the others relative
                      "light_directions": 0.01, "directional_intensities": 0.01, "environment": 0.01, "gain": 0.01,
                      "light_attenuation": 0.01,
                      # geometry (fitting.geometry): radians; camera distances; bounding radii
                      "camera_rotation": 1e-3, "camera_translation": 1e-3, "pose_rotation": 1e-3,
                      "pose_translation": 1e-3}
#: Floors of the scale of a parameter whose value is near zero (absolute units).
SCALE_FLOORS = {"ka": 0.02, "kd": 0.02, "ks": 0.02, "n": 1.0, "light_intensities": 0.02, "ambient": 0.02,
                "directional_intensities": 0.02, "environment": 0.02, "gain": 0.02, "light_attenuation": 0.02,
                "camera_rotation": 1.0, "camera_translation": 1.0, "pose_rotation": 1.0, "pose_translation": 1.0}


#: Truth fields a scene has only when it has what they describe (None otherwise)
OPTIONAL_TRUTH = ("light_directions", "directional_intensities", "environment", "gain", "light_attenuation")


@dataclasses.dataclass
class Truth:
    """Ground-truth values: material, lights, ambient (NumPy); and where the scene has them, the directional
    lights (unit ``light_directions`` [D, 3], ``directional_intensities``), the environment's SH coefficients,
    the point lights' falloff and the gain (1 for a scene)."""

    ka: np.ndarray
    kd: np.ndarray
    ks: np.ndarray
    n: np.ndarray
    light_positions: np.ndarray
    light_intensities: np.ndarray
    ambient: np.ndarray
    light_directions: np.ndarray | None = None
    directional_intensities: np.ndarray | None = None
    environment: np.ndarray | None = None
    gain: np.ndarray | None = None
    light_attenuation: np.ndarray | None = None

    @classmethod
    def of(cls, obj) -> "Truth":
        """A Truth from a Truth, a jaxshade.Scene, an object with ``.truth`` (a problem) or a dict of values."""
        if isinstance(obj, Truth):
            return obj
        if hasattr(obj, "truth") and not hasattr(obj, "material"):
            return cls.of(obj.truth)
        f64 = lambda x: None if x is None else np.asarray(x, np.float64)  # noqa: E731
        if isinstance(obj, Mapping):
            return cls(**{k: np.asarray(obj[k], np.float64) for k in
                          ("ka", "kd", "ks", "n", "light_positions", "light_intensities", "ambient")},
                       **{k: f64(obj.get(k)) for k in OPTIONAL_TRUTH})
        if hasattr(obj, "material") and hasattr(obj, "lights"):
            m = obj.material
            d = getattr(obj, "directional", None)
            env = getattr(obj, "environment", None)
            dirs = None if d is None else np.asarray(d.directions, np.float64)
            return cls(ka=np.asarray(m.ka, np.float64), kd=np.asarray(m.kd, np.float64),
                       ks=np.asarray(m.ks, np.float64), n=np.asarray(m.n, np.float64),
                       light_positions=np.asarray(obj.lights.positions, np.float64),
                       light_intensities=np.asarray(obj.lights.intensities, np.float64),
                       ambient=np.asarray(obj.ambient, np.float64),
                       light_directions=None if dirs is None else dirs / np.linalg.norm(dirs, axis=-1, keepdims=True),
                       directional_intensities=None if d is None else f64(d.intensities),
                       environment=None if env is None else f64(env.sh), gain=np.ones(()),
                       light_attenuation=f64(obj.lights.attenuation))
        raise TypeError(f"cannot read ground truth from {type(obj).__name__}")


@dataclasses.dataclass
class Estimate:
    """One free scalar.

    Attributes:
      label: e.g. "kd[g]", "light_positions[1].z"; name, light, component: its parameter, light and component index.
      value, se, lo, hi: estimate, standard error, 95% interval (physical units).
      sd_tol: 95% half-width at the identifiability noise level, in tolerances (> 1: not identifiable).
      identifiable: the images determine it to within its tolerance.
      truth, error (value - truth), rel_error (|error| / scale: |truth|, or the
      true light distance for positions), covered (truth inside the 95% interval).
    """

    label: str
    name: str
    light: int | None
    component: int | None
    value: float
    se: float
    lo: float
    hi: float
    sd_tol: float
    identifiable: bool
    truth: float | None = None
    error: float | None = None
    rel_error: float | None = None
    covered: bool | None = None


@dataclasses.dataclass
class LightEstimate:
    """A light position (when light positions are free).

    Attributes:
      index: light index in the fit; position [3], se [3].
      distance: distance to the object center; distance_se; direction_se_deg: angular standard error.
      identifiable: the whole position is determined to within 1% of the distance
        (worst direction of its 3x3 covariance); distance_identifiable, direction_identifiable.
      truth_index (matched true light), truth [3], error (|position - truth|),
      rel_error (error / true distance to the center), direction_error_deg, covered (every coordinate in its interval).
    """

    index: int
    position: np.ndarray
    se: np.ndarray
    distance: float
    distance_se: float
    direction_se_deg: float
    identifiable: bool
    distance_identifiable: bool
    direction_identifiable: bool
    truth_index: int | None = None
    truth: np.ndarray | None = None
    error: float | None = None
    rel_error: float | None = None
    direction_error_deg: float | None = None
    covered: bool | None = None


@dataclasses.dataclass
class DirectionEstimate:
    """A directional light's direction (when ``light_directions`` are free).

    Attributes:
      index: the light's index; direction: unit [3] (towards the light); se_deg: angular standard error
      (worst direction); identifiable: the direction is determined to within its tolerance (radians).
      truth_index (matched true light), truth [3], error_deg: the angle to it.
    """

    index: int
    direction: np.ndarray
    se_deg: float
    identifiable: bool
    truth_index: int | None = None
    truth: np.ndarray | None = None
    error_deg: float | None = None


def chart_jacobian(s, basis) -> np.ndarray:
    """d direction / d chart [3, 2] of :func:`fitting.params.chart_to_direction` at ``s`` [2] (float64)."""
    s = np.asarray(s, np.float64)
    e1, e2, a = np.asarray(basis, np.float64)
    q = float(s @ s)
    d = np.asarray(chart_to_direction(s, basis), np.float64)
    cols = []
    for k, e in enumerate((e1, e2)):
        cols.append((2 * e - 2 * s[k] * a) / (1 + q) - d * 2 * s[k] / (1 + q))
    return np.stack(cols, axis=1)


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c = float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def assign(cost: np.ndarray) -> np.ndarray:
    """Optimal assignment (Hungarian algorithm, O(n^3)) for a square cost matrix.

    Args:
      cost: float [n, n], finite.
    Returns:
      int [n]: ``perm[i]`` is the column assigned to row i; sum of ``cost[i, perm[i]]`` is minimal.
    """
    C = np.asarray(cost, np.float64)
    n = C.shape[0]
    if C.shape != (n, n):
        raise ValueError(f"cost must be square, got {C.shape}")
    if n == 0:
        return np.zeros((0,), int)
    INF = np.inf
    u = np.zeros(n + 1)
    v = np.zeros(n + 1)
    p = np.zeros(n + 1, int)  # p[j]: row matched to column j (1-based, 0 = none)
    way = np.zeros(n + 1, int)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(n + 1, INF)
        used = np.zeros(n + 1, bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            delta, j1 = INF, 0
            for j in range(1, n + 1):
                if not used[j]:
                    cur = C[i0 - 1, j - 1] - u[i0] - v[j]
                    if cur < minv[j]:
                        minv[j] = cur
                        way[j] = j0
                    if minv[j] < delta:
                        delta, j1 = minv[j], j
            for j in range(n + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while True:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
            if j0 == 0:
                break
    perm = np.zeros(n, int)
    for j in range(1, n + 1):
        perm[p[j] - 1] = j - 1
    return perm


def assign_bruteforce(cost: np.ndarray) -> np.ndarray:
    """Reference for :func:`assign` (all permutations; n <= 8)."""
    C = np.asarray(cost, np.float64)
    n = C.shape[0]
    best = min(itertools.permutations(range(n)), key=lambda q: sum(C[i, q[i]] for i in range(n)))
    return np.asarray(best, int)


def match_lights(pos, true_pos, center, *, intensities=None, true_intensities=None,
                 intensities_free: bool = False) -> np.ndarray:
    """Fitted light i <-> true light perm[i], minimizing the summed relative position error.

    Lights with different intensities are only matched to each other when the
    intensities are free (then the relative intensity distance is added).
    """
    pos, true_pos = np.asarray(pos, np.float64), np.asarray(true_pos, np.float64)
    d_true = np.maximum(np.linalg.norm(true_pos - np.asarray(center, np.float64), axis=1), 1e-12)
    cost = np.linalg.norm(pos[:, None] - true_pos[None], axis=2) / d_true[None]
    if intensities is not None and true_intensities is not None:
        I, T = np.asarray(intensities, np.float64), np.asarray(true_intensities, np.float64)
        diff = np.linalg.norm(I[:, None] - T[None], axis=2) / np.maximum(np.linalg.norm(T, axis=1), 1e-12)[None]
        if intensities_free:
            cost = cost + diff
        else:
            cost = cost + 1e6 * (diff > 1e-6)
    return assign(cost)


#: One 8-bit quantization step's standard deviation (uniform rounding error of 1/255).
QUANTIZATION_SIGMA = 1 / 255 / math.sqrt(12)


@dataclasses.dataclass
class Verdict:
    """Goodness of fit: is the optimum the answer the images call for, or a fit stuck somewhere else?

    Attributes:
      status: "converged" or "suspect" (then ``reasons`` says why, and no parameter is called identifiable).
      reasons: list of str.
      noise: the noise level the residuals are compared with; noise_source: "given" (``fit(noise=)``) or
        "estimated from the target" (:func:`estimate_noise`; never from the residuals).
      residual_rms: RMS of the residuals kept (outliers left out).
      smooth_rms: RMS of the residual's smooth part (:func:`residual_structure`: what 4 x 4 pixel blocks
        keep; white noise leaves almost none); smooth_limit: the level above which the fit is suspect.
      correlation: correlation of horizontally / vertically neighboring residuals (white noise: ~0).
      gap: the image MSE of the best other start (refined, different parameters) minus the kept one's, in
        units of noise^2 per residual x residuals (a chi-square gap); None when no other start was refined.
      other_loss: that start's image MSE (None likewise).
      flips, band: a geometry fit's flipped pixels and the size of its edge band
        (:func:`fitting.geometry_verdict.flipped`); None for appearance fits.
    """

    status: str
    reasons: list
    noise: float
    noise_source: str
    residual_rms: float
    smooth_rms: float
    smooth_limit: float
    correlation: float
    gap: float | None = None
    other_loss: float | None = None
    flips: int | None = None
    band: int | None = None

    @property
    def converged(self) -> bool:
        return self.status == "converged"

    def __str__(self) -> str:
        head = (f"verdict: {self.status.upper()} (residual RMS {self.residual_rms:.3g}, noise {self.noise:.3g} "
                f"{self.noise_source}; smooth residual {self.smooth_rms:.2g} (limit {self.smooth_limit:.2g}), "
                f"neighbor correlation {self.correlation:.2f}")
        head += f"; gap to the best other start {self.gap:.3g} (chi-square)" if self.gap is not None else ""
        head += f"; {self.flips} of {self.band} edge pixels flipped" if self.band is not None else ""
        head += ")"
        return head + "".join(f"\n  suspect: {r}" for r in self.reasons)


def _grid_stack(images, masks):
    imgs = [np.asarray(x, np.float64) for x in images]
    ms = [np.asarray(m, bool) for m in masks]
    return imgs, ms


def estimate_noise(images, masks) -> float:
    """The targets' noise level from their own high-frequency content (never from a fit's residuals).

    The discrete Laplacian (4 neighbors) of white noise of standard deviation ``s`` has standard deviation
    ``s sqrt(20)``; smooth shading contributes little to it. The estimate is ``1.4826 median|lap| / sqrt(20)``
    over the pixels whose 4 neighbors are inside the object (robust to silhouettes, texture edges and
    highlights), at least :data:`QUANTIZATION_SIGMA` when the targets are 8-bit (all values on the 1/255 grid).

    Args:
      images: float [M, N, 3] per view; masks: bool [M, N] per view (pixels the object covers).
    """
    imgs, ms = _grid_stack(images, masks)
    v = _laplacians(imgs, ms)[0].reshape(-1)
    est = 1.4826 * float(np.median(v)) / math.sqrt(20) if v.size else 0.0
    return max(est, QUANTIZATION_SIGMA) if quantized(imgs, ms) else est


def _laplacians(imgs, ms):
    """(|Laplacian| float [Q, 3], the center pixels' values [Q, 3]) over the pixels whose 4 neighbors are inside."""
    laps, centers = [], []
    for img, m in zip(imgs, ms):
        inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
        lap = (img[:-2, 1:-1] + img[2:, 1:-1] + img[1:-1, :-2] + img[1:-1, 2:] - 4 * img[1:-1, 1:-1])
        laps.append(np.abs(lap[inner]).reshape(-1, 3))
        centers.append(img[1:-1, 1:-1][inner].reshape(-1, 3))
    empty = np.zeros((0, 3))
    return (np.concatenate(laps) if laps else empty), (np.concatenate(centers) if centers else empty)


def srgb_pixel_noise(codes, sigma_r: float):
    """The noise standard deviation of 8-bit sRGB pixels of codes ``codes`` (float array in [0, 1]) under
    :func:`radiance_noise`'s model: ``sqrt(QUANTIZATION_SIGMA^2 + (s(t) sigma_r)^2)``, same shape."""
    return _model_sigma(_srgb_slope(codes), sigma_r)


def _srgb_slope(codes):
    from jaxshade.color import srgb_slope_numpy, srgb_to_linear_numpy

    return srgb_slope_numpy(srgb_to_linear_numpy(np.asarray(codes, np.float64)))


def _model_sigma(slope, sigma_r: float):
    return np.sqrt(QUANTIZATION_SIGMA ** 2 + (slope * float(sigma_r)) ** 2)


def radiance_noise(images, masks) -> float:
    """The radiance noise of sRGB targets, in linear units: what a camera's shot noise or a path tracer's
    sampling noise is before the encoding stretches it.

    The noise model of an 8-bit sRGB pixel of code ``t``: ``sigma(t)^2 = QUANTIZATION_SIGMA^2 + (s(t) sigma_r)^2``,
    the rounding (uniform in the code) and a radiance noise ``sigma_r`` (uniform in linear radiance) through the
    encoding's slope ``s`` at the pixel's linear value (:func:`jaxshade.color.srgb_slope_numpy`: up to 12.92
    in the dark). ``sigma_r`` is the one unknown; it is where the targets' own 4-neighbor Laplacians, each
    divided by the ``sqrt(20) sigma(t)`` it would have under the model, have the median of the absolute value of a
    unit normal (0.6745), as :func:`estimate_noise` estimates a uniform level (0 when rounding alone explains
    them). Bisection in ``log sigma_r``.

    Args:
      images: float [M, N, 3] per view, sRGB codes in [0, 1]; masks: bool [M, N] per view (the object's pixels).
    """
    lap, center = _laplacians(*_grid_stack(images, masks))
    if not lap.size:
        return 0.0
    half = 0.6745 * math.sqrt(20)
    slope = _srgb_slope(center)

    def median_ratio(sr: float) -> float:
        return float(np.median(lap / _model_sigma(slope, sr)))

    if median_ratio(0.0) <= half:
        return 0.0
    lo, hi = math.log(1e-7), math.log(1.0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if median_ratio(math.exp(mid)) > half else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def pixel_weights(images, masks) -> list:
    """Per-pixel residual weights of sRGB targets: ``w = sigma_bar / sigma(t)``, the inverse of each pixel's
    noise under :func:`radiance_noise`'s model, scaled by the targets' noise level ``sigma_bar``
    (:func:`estimate_noise`), so that the weighted residuals of a right fit have that one level everywhere and
    the verdict's checks read them as before.

    Why: compared in the encoding with equal weights, the dark pixels (shadows, the bounce light, the unlit side)
    count up to 12.92 / 0.44 times the bright ones, and what a model gets wrong in the dark (a shadow map's
    texels, a bounce light without visibility) pulls kd and the lights; their noise is stretched as much, so
    the weights take it back. Where rounding is all the noise (``sigma_r`` = 0) the weights are equal; the
    shading of a small faceted render reads as a little radiance noise (1.7e-4 on a 32 x 32 icosphere: weights
    0.6-2.1). Measured on path-traced PNGs (``make bench-photo``), ``sigma_r`` is the noise estimated from the
    same image's linear EXR to within 5% (0.0010 and 0.00099, 0.0067 and 0.0069, 0.0031 and 0.0032).

    Args:
      images: float [M, N, 3] per view (sRGB codes); masks: bool [M, N] per view (the object's pixels).
    Returns:
      float [M, N, 3] per view.
    """
    imgs, ms = _grid_stack(images, masks)
    sr = radiance_noise(imgs, ms)
    bar = estimate_noise(imgs, ms)
    return [max(bar, QUANTIZATION_SIGMA) / srgb_pixel_noise(img, sr) for img in imgs]


def quantized(images, masks) -> bool:
    """Whether the targets are 8-bit images: every object pixel on the 1/255 grid (float [M, N, 3], bool [M, N])."""
    imgs, ms = _grid_stack(images, masks)
    obj = np.concatenate([img[m].reshape(-1) for img, m in zip(imgs, ms)]) if imgs else np.zeros(0)
    return _on_8bit_grid(obj)


def _on_8bit_grid(values) -> bool:
    """Whether there are values and every one is on the 1/255 grid."""
    v = np.asarray(values, np.float64)
    return bool(v.size) and bool(np.all(np.abs(v * 255 - np.round(v * 255)) < 1e-3))


def quantization_patterns(target, model, real, *, samples: int = 16, seed: int = 0) -> np.ndarray | None:
    """The rounding errors 8-bit targets like these carry, as error patterns; None when they are not 8-bit.

    Rounding to 8 bits makes an error of up to half a level per pixel, but not an independent one: pixels
    of equal true value (a flat ambient-only region, a saturated highlight) share it, and along a shading
    gradient it follows the gradient; it does not average out over pixels as noise does, and it biases the
    parameters those pixels determine (ka from a region of 14 levels: up to 4%). Its patterns are drawn
    from the model image itself: ``e_k = round(x_k) - x_k`` for ``x_k = model + u_k``, where ``u_k`` is a
    sub-level offset per view and channel (the unknown phase of the rounding), uniform in half a level.

    Args:
      target: float [V, P, 3] target samples; model: float [V, P, 3] the model's values there (at the
        estimate, or at the truth); real: bool [V, P] samples that are pixels.
      samples: number of patterns.
    Returns:
      float [V*P*3, samples]: pattern k is ``e_k / sqrt(samples)`` (so that the patterns' outer products
      sum to the errors' second moment), 0 off the real samples.
    """
    real = np.asarray(real, bool)
    if not _on_8bit_grid(np.asarray(target, np.float64)[real]):
        return None
    x = np.clip(np.asarray(model, np.float64), 0.0, 1.0) * 255  # in levels
    V = real.shape[0]
    rng = np.random.default_rng(seed)
    cols = []
    for _ in range(samples):
        xk = x + rng.uniform(-0.5, 0.5, (V, 1, 3))
        e = (np.clip(np.round(xk), 0, 255) - xk) / 255
        cols.append(np.where(real[..., None], e, 0.0).reshape(-1))
    return np.stack(cols, axis=1) / math.sqrt(samples)


def residual_structure(residuals, keep, *, block: int = 4) -> tuple[float, float, float]:
    """What of the residuals is not white noise: (smooth_rms, white_limit, correlation).

    ``smooth_rms``: the RMS of the residual's smooth part, from the means of ``block x block`` pixel blocks
    whose pixels are all kept: with ``b = block^2``, white noise of variance ``s^2`` gives block means of
    variance ``s^2 / b``, a smooth misfit ``a`` keeps its ``a^2``, so ``a^2 = (mean(m^2) - mean(r^2) / b) /
    (1 - 1 / b)`` (0 when negative). ``white_limit``: the ``smooth_rms`` that white noise of the residuals'
    variance stays below (5 standard errors of its ``a^2``). ``correlation``: of horizontally and vertically
    neighboring residuals.

    Args:
      residuals: float [M, N, 3] per view (fit - target); keep: bool [M, N] per view (pixels used).
    """
    res, ks = _grid_stack(residuals, keep)
    means, sq, pairs_ab, pairs_aa, pairs_bb = [], [], 0.0, 0.0, 0.0
    for r, k in zip(res, ks):
        r = np.where(k[..., None], r, 0.0)
        sq.append(r[k].reshape(-1))
        for a, b, ok in ((r[:, :-1], r[:, 1:], k[:, :-1] & k[:, 1:]), (r[:-1], r[1:], k[:-1] & k[1:])):
            a, b = a[ok], b[ok]
            pairs_ab += float(np.sum(a * b))
            pairs_aa += float(np.sum(a * a))
            pairs_bb += float(np.sum(b * b))
        M, N = (k.shape[0] // block) * block, (k.shape[1] // block) * block
        kb = k[:M, :N].reshape(M // block, block, N // block, block).all(axis=(1, 3))
        rb = r[:M, :N].reshape(M // block, block, N // block, block, 3).mean(axis=(1, 3))
        means.append(rb[kb].reshape(-1))
    m = np.concatenate(means) if means else np.zeros(0)
    s = np.concatenate(sq) if sq else np.zeros(0)
    corr = pairs_ab / math.sqrt(max(pairs_aa * pairs_bb, 1e-300))
    if m.size < 4 or s.size == 0:
        return 0.0, float("inf"), corr
    b = block * block
    ms2, s2 = float(np.mean(m * m)), float(np.mean(s * s))
    a2 = max((ms2 - s2 / b) / (1 - 1 / b), 0.0)
    se = math.sqrt(2.0 / m.size) * s2 / b / (1 - 1 / b)  # of a^2 under white noise
    return math.sqrt(a2), math.sqrt(5 * se), corr


def goodness_of_fit(residuals, keep, targets, masks, *, noise: float | None = None,
                    rss_gap: float | None = None, other_loss: float | None = None, level: float = 1.5,
                    smooth: float = 0.3, floor: float = 1e-5, noise_source: str | None = None) -> Verdict:
    """The verdict of a fit: "converged", or "suspect" with the reasons.

    Suspect when (1) the residual RMS exceeds ``level`` times the noise (given, or :func:`estimate_noise` of
    the targets), (2) the residuals keep a smooth part (:func:`residual_structure`) above ``smooth`` times the
    noise, ``floor``, what white noise leaves (its ``white_limit``) and, for 8-bit targets, half a
    quantization level (rounding errors are smooth where the shading is flat): an unexplained shading or
    highlight pattern, or
    (3) another start, with parameters that differ beyond the tolerances, explains the images about as well
    (chi-square gap below 9), or (4) the noise level was estimated and the residual RMS is below half of
    it -- white noise of that level would leave about all of it, so the estimate holds image structure (a
    finely faceted mesh at a low resolution), not noise, and says nothing -- while the residuals, above
    ``floor`` and, for 8-bit targets, twice the rounding error :data:`QUANTIZATION_SIGMA`, are
    correlated between neighboring pixels (above 0.2 and 5 standard errors of white noise's): a pattern
    the fit leaves, as a light in a wrong place does on a faceted surface.

    Args:
      residuals, keep: float [M, N, 3] and bool [M, N] per view (fit - target; the pixels the fit used).
      targets, masks: float [M, N, 3] and bool [M, N] per view (the pixels the object covers).
      noise: the targets' noise standard deviation if known.
      rss_gap: residual sum of squares of the best other refined start whose parameters differ beyond the
        tolerances, minus the kept one's (None: no such start); other_loss: its image MSE.
      noise_source: with ``noise``, where an estimate of it came from (then it counts as estimated, as in
        rule (4)); None: ``noise`` is given.
    """
    if noise is not None and not (np.isfinite(noise) and noise >= 0):
        from jaxshade import OptionError

        raise OptionError(f"noise must be a standard deviation >= 0, got {noise!r}")
    source = "estimated from the target" if noise is None else (noise_source or "given")
    estimated = noise is None or noise_source is not None
    sigma0 = float(noise) if noise is not None else estimate_noise(targets, masks)
    res, ks = _grid_stack(residuals, keep)
    flat = np.concatenate([r[k].reshape(-1) for r, k in zip(res, ks)]) if res else np.zeros(0)
    rms = math.sqrt(float(np.mean(flat * flat))) if flat.size else 0.0
    smooth_rms, white, corr = residual_structure(res, ks)
    # 8-bit targets: the rounding error (at most half a level) is smooth where the shading is flat
    eight_bit = quantized(targets, masks)
    limit = max(smooth * sigma0, floor, white if np.isfinite(white) else 0.0, 0.5 / 255 if eight_bit else 0.0)
    reasons = []
    if rms > level * sigma0 + floor:
        reasons.append(f"the residual RMS {rms:.3g} is {rms / max(sigma0, 1e-300):.3g} times the noise level "
                       f"{sigma0:.3g} ({source})")
    if smooth_rms > limit:
        reasons.append(f"the residuals keep a smooth pattern of RMS {smooth_rms:.3g} (> {limit:.2g}; neighbor "
                       f"correlation {corr:.2f}): shading or highlights the fit does not explain")
    gap = None if rss_gap is None else float(rss_gap) / max(sigma0, 1e-6) ** 2
    if gap is not None and gap < 9.0:
        reasons.append(f"another start with different parameters fits about as well (chi-square gap {gap:.3g})")
    quant = 2 * QUANTIZATION_SIGMA if eight_bit else 0.0
    if (estimated and rms < 0.5 * sigma0 and rms > max(floor, quant) and np.isfinite(corr)
            and corr > max(0.2, 5 / math.sqrt(max(flat.size, 1)))):
        reasons.append(f"the residual RMS {rms:.3g} is far below the noise level estimated from the target "
                       f"({sigma0:.3g}: image structure, not noise) and the residuals are correlated between "
                       f"neighboring pixels ({corr:.2f}): a pattern the fit does not explain")
    return Verdict(status="suspect" if reasons else "converged", reasons=reasons, noise=sigma0, noise_source=source,
                   residual_rms=rms, smooth_rms=smooth_rms, smooth_limit=limit, correlation=corr, gap=gap,
                   other_loss=other_loss)


def _model_error_check(verdict: Verdict, labels, Js, r, blocks, noise_tol, z: float) -> Verdict:
    """``verdict``, made suspect when the block sandwich (:func:`block_sandwich` of the tolerance-scaled
    Jacobian ``Js``) leaves a parameter beyond its tolerance (:func:`_pattern_reason`)."""
    C, count = block_sandwich(Js, r, blocks)
    if count < max(PATTERN_MIN_BLOCKS, 2 * Js.shape[1]):
        return verdict
    robust_tol = z * np.sqrt(np.maximum(np.diag(C), 0.0))
    reason = _pattern_reason(labels, robust_tol, noise_tol, PATTERN_RATIO)
    if reason is None:
        return verdict
    return dataclasses.replace(verdict, status="suspect", reasons=list(verdict.reasons) + [reason])


@dataclasses.dataclass
class Report:
    """Per-parameter estimates with uncertainty and identifiability (and errors, after :meth:`compare`).

    Attributes:
      estimates: one :class:`Estimate` per free scalar.
      lights: one :class:`LightEstimate` per light (when light positions are free).
      sigma: residual noise estimate; sigma_used: max(sigma, noise_floor) for identifiability.
      rss: residual sum of squares; n_data: residual entries; dof: n_data - p.
      eigenvalues: float [p] of the tolerance-normalized J^T J; near_null: [(eigenvalue,
        [(label, weight), ...])] for the near-null directions.
      covariance: float [p, p] physical covariance; correlation: float [p, p].
      excluded: outlier pixels left out (see :func:`fitting.solve.outlier_mask`).
      has_truth: whether errors are filled in.
      verdict: :class:`Verdict` (goodness of fit; a suspect fit calls no parameter identifiable), or None.
      geometry: a geometry fit's parameters in scene units (:func:`fitting.geometry_verdict.scene_units`:
        each view's eye, target and up with standard errors, the object's pose), or None.
      directions: one :class:`DirectionEstimate` per directional light (when their directions are free);
        basis: float [3, 3], the view basis of the direction chart (:func:`fitting.params.view_basis`).
    """

    estimates: list
    lights: list
    sigma: float
    sigma_used: float
    rss: float
    n_data: int
    dof: int
    eigenvalues: np.ndarray
    near_null: list
    covariance: np.ndarray
    correlation: np.ndarray
    center: np.ndarray
    tolerances: dict
    intensities_free: bool = False
    fixed_intensities: np.ndarray | None = None
    excluded: int = 0
    has_truth: bool = False
    verdict: Verdict | None = None
    geometry: dict | None = None
    directions: list = dataclasses.field(default_factory=list)
    basis: np.ndarray | None = None

    # ------------------------------------------------------------------ queries
    def __getitem__(self, label: str) -> Estimate:
        for e in self.estimates:
            if e.label == label:
                return e
        raise KeyError(label)

    def identifiable(self, name: str) -> bool:
        """All scalars of parameter ``name`` identifiable (for light_positions: every light's position)."""
        if name == "light_positions" and self.lights:
            return all(light.identifiable for light in self.lights)
        if name == "light_directions" and self.directions:
            return all(d.identifiable for d in self.directions)
        es = [e for e in self.estimates if e.name == name]
        return bool(es) and all(e.identifiable for e in es)

    def failures(self, exempt=()) -> list[str]:
        """With truth: the parameters whose error exceeds its tolerance (the benchmark's strict criterion).

        Every parameter counts, whatever the fit says of its identifiability (a stuck fit that flags everything
        is a failure), except the labels in ``exempt``: parameters the images cannot determine *at the truth*
        (e.g. :func:`fitting.solve.truth_report`), with ``"light j"`` for the whole position of light j.
        """
        if not self.has_truth:
            raise ValueError("no truth: call compare(truth) first")
        exempt = set(exempt)
        out = []
        for e in self.estimates:
            if e.name in ("light_positions", "light_directions") or e.label in exempt or e.truth is None:
                continue
            if not e.rel_error <= self.tolerances[e.name]:
                out.append(f"{e.label}: error {e.rel_error:.2%} > {self.tolerances[e.name]:.0%}")
        tol_deg = math.degrees(self.tolerances["light_directions"])
        for d in self.directions:
            if f"direction {d.truth_index}" not in exempt and d.error_deg is not None and not d.error_deg <= tol_deg:
                out.append(f"directional light {d.index}: direction error {d.error_deg:.3g} deg > {tol_deg:.2g} deg")
        for light in self.lights:
            if f"light {light.truth_index}" in exempt:
                continue
            if not light.rel_error <= self.tolerances["light_positions"]:
                out.append(f"light {light.index} position: error {light.rel_error:.2%} of its distance > "
                           f"{self.tolerances['light_positions']:.0%}")
        return out

    def success(self, exempt=()) -> bool:
        """True if every parameter (but ``exempt``, see :meth:`failures`) is within its tolerance of the truth."""
        return not self.failures(exempt)

    def confident_misses(self, *, k: float = 4.0) -> list[str]:
        """With truth: the parameters reported identifiable whose error exceeds the tolerance and ``k`` standard
        errors (a confident wrong answer; a light position: any coordinate)."""
        if not self.has_truth:
            raise ValueError("no truth: call compare(truth) first")
        out = [e.label for e in self.estimates if e.name not in ("light_positions", "light_directions")
               and e.identifiable and e.truth is not None and e.rel_error > self.tolerances[e.name]
               and abs(e.error) > k * e.se]
        for d in self.directions:
            if d.identifiable and d.error_deg is not None and d.error_deg > math.degrees(
                    self.tolerances["light_directions"]) and d.error_deg > k * d.se_deg:
                out.append(f"direction {d.index}")
        for light in self.lights:
            es = [e for e in self.estimates if e.name == "light_positions" and e.light == light.index]
            if light.identifiable and light.rel_error > self.tolerances["light_positions"] and any(
                    abs(e.error) > k * e.se for e in es):
                out.append(f"light {light.index}")
        return out

    def unidentifiable(self) -> list[str]:
        """Labels of the parameters flagged not identifiable (``"light j"`` for a whole light position)."""
        out = [e.label for e in self.estimates if e.name not in ("light_positions", "light_directions")
               and not e.identifiable]
        out += [f"direction {d.index}" for d in self.directions if not d.identifiable]
        return out + [f"light {light.index}" for light in self.lights if not light.identifiable]

    # ------------------------------------------------------------------ truth
    def compare(self, truth) -> "Report":
        """A copy with the errors against ``truth`` (see :class:`Truth`); lights matched by assignment."""
        t = Truth.of(truth)
        rep = dataclasses.replace(self, estimates=[dataclasses.replace(e) for e in self.estimates],
                                  lights=[dataclasses.replace(light) for light in self.lights],
                                  directions=[dataclasses.replace(d) for d in self.directions], has_truth=True)
        dperm = self._match_directions(rep.directions, t)
        L = t.light_positions.shape[0]
        c = np.asarray(self.center, np.float64)
        if rep.lights:
            pos = np.stack([light.position for light in rep.lights])
            if pos.shape[0] != L:
                raise ValueError(f"the fit has {pos.shape[0]} lights, the truth {L}")
            fit_int = self._fit_intensities()
            perm = match_lights(pos, t.light_positions, c, intensities=fit_int, true_intensities=t.light_intensities,
                                intensities_free=self.intensities_free)
        else:
            perm = np.arange(L)
        d_true = np.linalg.norm(t.light_positions - c, axis=1)
        for e in rep.estimates:
            if getattr(t, e.name) is None:
                continue
            tv = np.asarray(getattr(t, e.name), np.float64)
            if e.name == "light_directions":
                tv = np.asarray(direction_to_chart(tv, self.basis), np.float64)
            if e.light is not None:
                order = {"light_directions": dperm, "directional_intensities": dperm}.get(
                    e.name, np.arange(len(tv)) if e.name == "environment" else perm)
                tv = tv[order[e.light]]
            if e.component is not None:
                tv = (tv if tv.ndim == 1 and tv.shape[0] > e.component else np.broadcast_to(tv, (3,)))[e.component]
            tv = float(tv)
            e.truth = tv
            e.error = e.value - tv
            if e.name == "light_positions":
                e.rel_error = abs(e.error) / max(d_true[perm[e.light]], 1e-300)
            else:
                e.rel_error = abs(e.error) / abs(tv) if tv != 0 else abs(e.error)
            e.covered = bool(e.lo <= tv <= e.hi)
        for light in rep.lights:
            j = int(perm[light.index])
            tp = t.light_positions[j]
            light.truth_index, light.truth = j, tp
            light.error = float(np.linalg.norm(light.position - tp))
            light.rel_error = light.error / max(float(d_true[j]), 1e-300)
            a, b = light.position - c, tp - c
            cosang = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))
            light.direction_error_deg = math.degrees(math.acos(max(-1.0, min(1.0, cosang))))
            es = [e for e in rep.estimates if e.name == "light_positions" and e.light == light.index]
            light.covered = all(e.covered for e in es)
        for d in rep.directions:
            j = int(dperm[d.index])
            d.truth_index, d.truth = j, t.light_directions[j]
            d.error_deg = _angle_deg(d.direction, d.truth)
        return rep

    @staticmethod
    def _match_directions(directions: list, t: Truth) -> np.ndarray:
        """Fitted directional light -> true one (by angle; identity without fitted directions)."""
        if t.light_directions is None:
            return np.arange(len(directions))
        D = t.light_directions.shape[0]
        if not directions:
            return np.arange(D)
        if len(directions) != D:
            raise ValueError(f"the fit has {len(directions)} directional lights, the truth {D}")
        cost = np.array([[_angle_deg(d.direction, tt) for tt in t.light_directions] for d in directions])
        return assign(cost)

    def _fit_intensities(self):
        es = [e for e in self.estimates if e.name == "light_intensities"]
        if not es or not self.lights:
            return self.fixed_intensities
        out = np.zeros((len(self.lights), 3))
        for e in es:
            out[e.light, e.component] = e.value
        return out

    # ------------------------------------------------------------------ output
    def to_dict(self) -> dict:
        """JSON-serializable summary."""
        def clean(x):
            if isinstance(x, np.ndarray):
                return [clean(v) for v in x.tolist()]
            if isinstance(x, (list, tuple)):
                return [clean(v) for v in x]
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, (np.floating, float)):
                return None if not np.isfinite(x) else float(x)
            if isinstance(x, (np.integer,)):
                return int(x)
            if isinstance(x, np.bool_):
                return bool(x)
            return x

        return {
            "sigma": clean(self.sigma), "sigma_used": clean(self.sigma_used), "rss": clean(self.rss),
            "n_data": self.n_data, "dof": self.dof, "excluded": self.excluded,
            "estimates": [{k: clean(v) for k, v in dataclasses.asdict(e).items()} for e in self.estimates],
            "lights": [{k: clean(v) for k, v in dataclasses.asdict(light).items()} for light in self.lights],
            "directions": [{k: clean(v) for k, v in dataclasses.asdict(d).items()} for d in self.directions],
            "near_null": [{"eigenvalue": clean(lam), "direction": [[lab, clean(w)] for lab, w in d]}
                          for lam, d in self.near_null],
            "tolerances": dict(self.tolerances),
            "verdict": None if self.verdict is None else {k: clean(v) for k, v in
                                                          dataclasses.asdict(self.verdict).items()},
            "success": (self.success() if self.has_truth else None),
            "geometry": clean(self.geometry),
        }

    def __str__(self) -> str:
        def fmt(x):
            return "-" if x is None else f"{x:.6g}"

        head = f"{'parameter':24s} {'value':>11s} {'std.err':>10s} {'95% interval':>25s}  {'identifiable':12s}"
        if self.has_truth:
            head += f" {'truth':>10s} {'error':>9s} {'in CI':>5s}"
        lines = [head, "-" * len(head)]
        for e in self.estimates:
            row = (f"{e.label:24s} {e.value:11.5g} {e.se:10.3g} {'[' + fmt(e.lo) + ', ' + fmt(e.hi) + ']':>25s}  "
                   f"{'yes' if e.identifiable else 'NO':12s}")
            if self.has_truth and e.truth is not None:
                row += f" {e.truth:10.5g} {e.rel_error:9.3%} {'yes' if e.covered else 'no':>5s}"
            lines.append(row)
        for d in self.directions:
            row = (f"directional light {d.index}: direction ({', '.join(f'{x:.4f}' for x in d.direction)}) +- "
                   f"{d.se_deg:.2g} deg ({'identifiable' if d.identifiable else 'NOT identifiable'})")
            if self.has_truth and d.error_deg is not None:
                row += f"; matched to true light {d.truth_index}: direction error {d.error_deg:.3g} deg"
            lines.append(row)
        for light in self.lights:
            row = (f"light {light.index}: distance {light.distance:.4g} +- {light.distance_se:.2g} "
                   f"({'identifiable' if light.distance_identifiable else 'NOT identifiable'}), direction +- "
                   f"{light.direction_se_deg:.2g} deg "
                   f"({'identifiable' if light.direction_identifiable else 'NOT identifiable'})")
            if self.has_truth:
                row += (f"; matched to true light {light.truth_index}: position error {light.rel_error:.3%} of its "
                        f"distance, direction error {light.direction_error_deg:.3g} deg")
            lines.append(row)
        lines.append(f"residual noise sigma = {self.sigma:.3g} (identifiability uses {self.sigma_used:.3g}); "
                     f"{self.n_data} residuals, {len(self.estimates)} parameters"
                     + (f", {self.excluded} outlier pixel(s) left out" if self.excluded else ""))
        for lam, d in self.near_null[:NEAR_NULL_SHOWN]:
            comb = " ".join(f"{w:+.2f}*{lab}" for lab, w in d[:8]) + (" ..." if len(d) > 8 else "")
            lines.append(f"near-null direction (image change {math.sqrt(max(lam, 0)):.2g} per tolerance): {comb}")
        if len(self.near_null) > NEAR_NULL_SHOWN:
            lines.append(f"and {len(self.near_null) - NEAR_NULL_SHOWN} more near-null directions (Report.near_null)")
        if self.geometry is not None:
            lines += format_scene_units(self.geometry)
        if self.verdict is not None:
            lines.append(str(self.verdict))
        if self.has_truth:
            fails = self.failures()
            lines.append("all parameters within tolerance" if not fails else "FAILED: " + "; ".join(fails))
        return "\n".join(lines)


def format_scene_units(units: dict) -> list[str]:
    """Report lines of a geometry fit's :func:`fitting.geometry_verdict.scene_units`."""
    def vec(x):
        return "(" + ", ".join(f"{float(a):.6g}" for a in x) + ")"

    lines = []
    for v, e in enumerate(units.get("cameras") or []):
        row = f"camera[{v}]: eye {vec(e['eye'])}"
        row += f" +- {vec(e['eye_se'])}" if "eye_se" in e else ""
        row += f", target {vec(e['target'])}" + (f" +- {vec(e['target_se'])}" if "target_se" in e else "")
        lines.append(row + f", up {vec(e['up'])} (scene units)")
    p = units.get("pose")
    if p:
        lines.append(f"pose: rotation {p['angle_deg']:.4g} +- {p['angle_se_deg']:.2g} deg about {vec(p['axis'])}, "
                     f"shift {vec(p['shift'])} +- {vec(p['shift_se'])} (scene units)")
    return lines


def _scales(spec, phi, center) -> np.ndarray:
    """Tolerance scale of every free scalar (physical units): tol * max(|value|, floor) or tol * light distance."""
    out = []
    vals = spec.unflatten(np.asarray(phi))
    for (name, j, _c), v in zip(spec.owners(), phi):
        tol = DEFAULT_TOLERANCES[name]
        if name == "light_positions":
            d = float(np.linalg.norm(np.asarray(vals[name])[j] - center))
            out.append(tol * max(d, 1e-6))
        elif name == "light_directions":  # chart units per radian: (1 + |s|^2) / 2
            q = float(np.sum(np.asarray(vals[name])[j] ** 2))
            out.append(tol * (1 + q) / 2)
        else:
            out.append(tol * max(abs(float(v)), SCALE_FLOORS[name]))
    return np.asarray(out, np.float64)


def _direction_estimates(spec, phi, cov, Cid, basis, tol: float, trusted: bool) -> list:
    """One :class:`DirectionEstimate` per directional light (``cov``: the physical covariance [p, p], ``Cid``:
    the identifiability covariance, both over the free scalars)."""
    out = []
    owners = spec.owners()
    for j in range(spec.shape("light_directions")[0]):
        idx = [i for i, (name, jj, _) in enumerate(owners) if name == "light_directions" and jj == j]
        Jd = chart_jacobian(phi[idx], basis)
        worst = lambda C: float(np.sqrt(max(np.linalg.eigvalsh(Jd @ C[np.ix_(idx, idx)] @ Jd.T).max(), 0.0)))  # noqa
        d = np.asarray(chart_to_direction(np.asarray(phi[idx], np.float64), basis), np.float64)
        out.append(DirectionEstimate(index=j, direction=d, se_deg=math.degrees(worst(cov)),
                                     identifiable=trusted and worst(Cid) <= tol))
    return out


#: the model-error check's pixel blocks (side, pixels) and the ratio of the block-sandwich 95% half-width to the
#: noise's above which a parameter beyond one tolerance makes the fit suspect (white noise: about 1; with tens
#: of blocks the estimate's own spread stays well below 2)
PATTERN_BLOCK, PATTERN_RATIO = 8, 2.0
#: fewest blocks for the check (fewer: the sandwich's estimate is too noisy to say anything)
PATTERN_MIN_BLOCKS = 16


def pixel_blocks(pixel, widths, *, block: int = PATTERN_BLOCK) -> np.ndarray:
    """int [V*P*3]: the ``block`` x ``block`` pixel block of every residual entry (-1 for padding).

    Args:
      pixel: int [V, P] flat pixel index of each sample (-1 for padding); widths: the image width N per view.
    """
    pixel = np.asarray(pixel, np.int64)
    out = np.full(pixel.shape, -1, np.int64)
    for v, N in enumerate(widths):
        q, cols = pixel[v], -(-int(N) // block)
        out[v] = np.where(q >= 0, (v << 32) + (q // N // block) * cols + (q % N) // block, -1)
    return np.repeat(out, 3, axis=1).reshape(-1)


def block_sandwich(Js, r, blocks) -> tuple[np.ndarray, int]:
    """The cluster-robust covariance of a least-squares estimate, per unit of the parameters' scale.

    Args:
      Js: float [R, p] the Jacobian (in the units the covariance is wanted in); r: float [R] the residuals;
      blocks: int [R] the cluster of each entry (-1: left out).
    Returns:
      (C float [p, p] = ``H^-1 (sum_b g_b g_b^T) H^-1``, ``H = Js^T Js`` (pseudo-inverse), ``g_b = Js_b^T r_b``;
      the number of clusters).
    """
    Js, r, blocks = np.asarray(Js, np.float64), np.asarray(r, np.float64), np.asarray(blocks)
    use = blocks >= 0
    ids, inv = np.unique(blocks[use], return_inverse=True)
    G = np.zeros((ids.size, Js.shape[1]))
    np.add.at(G, inv, Js[use] * r[use, None])
    Hi = np.linalg.pinv(Js.T @ Js)
    return Hi @ (G.T @ G) @ Hi, int(ids.size)


def _pattern_reason(labels, robust_tol, noise_tol, ratio: float) -> str | None:
    """The model-error reason (or None): the parameters whose block-sandwich 95% half-width ``robust_tol`` [p]
    exceeds one tolerance and ``ratio`` times the noise's ``noise_tol`` [p] (both in tolerances)."""
    bad = [i for i in range(len(labels)) if robust_tol[i] > 1.0 and robust_tol[i] > ratio * noise_tol[i]]
    if not bad:
        return None
    worst = sorted(bad, key=lambda i: -robust_tol[i])[:3]
    names = ", ".join(f"{labels[i]} +- {robust_tol[i]:.2g} tolerances (noise alone: {noise_tol[i]:.2g})"
                      for i in worst)
    return (f"the residuals' spatial pattern leaves {names} (95%, block sandwich): an effect of the images the "
            "model lacks moves the parameters beyond their tolerances")


def build_report(spec, phi, r, J, *, frame, fixed: Mapping[str, Any] | None = None, n_data: int | None = None,
                 noise_floor: float = 1 / 255, tolerances: Mapping[str, float] | None = None, z: float = Z95,
                 null_weight: float = 0.1, excluded: int = 0, verdict: Verdict | None = None,
                 systematic: np.ndarray | None = None, blocks: np.ndarray | None = None) -> Report:
    """The uncertainty / identifiability report at the optimum.

    Args:
      spec: :class:`fitting.params.ParamSpec`; phi: float [p] free physical values.
      r: float [R] residuals (padding entries are exact zeros); J: float [R, p] their Jacobian.
      frame: the object frame (center for light distances).
      fixed: all parameter values (for fixed light intensities, used in matching).
      n_data: number of real residual entries (default R).
      noise_floor: minimum noise level for identifiability (default 1/255, one 8-bit level).
      tolerances: {name: relative tolerance}, default :data:`DEFAULT_TOLERANCES`.
      z: interval quantile (1.96: 95%).
      null_weight: components of a near-null direction listed when |weight| exceeds this.
      excluded: number of outlier pixels left out of r and J (reported).
      verdict: the fit's :class:`Verdict` (:func:`goodness_of_fit`); when suspect, no parameter is
        identifiable (the curvature of a wrong optimum says nothing about the truth).
      systematic: float [R, B] error patterns that do not average out over pixels (each column an
        independent error of unit weight, e.g. :func:`quantization_patterns`); their effect on the
        least-squares estimate, ``(J^T J)^-1 J^T S``, is added to the covariance and to the
        identifiability half-widths. None: the residuals are independent noise.
      blocks: int [R] the pixel block of each residual (:func:`pixel_blocks`; -1: none): with a converged
        ``verdict``, the model-error check (:func:`block_sandwich`) runs, and a parameter it leaves beyond
        its tolerance makes the verdict suspect. None: no check.
    """
    tols = dict(DEFAULT_TOLERANCES)
    if tolerances:
        bad = [k for k in tolerances if k not in tols]
        if bad:
            from jaxshade import OptionError

            raise OptionError(f"unknown tolerance name(s) {bad}: choose from {tuple(tols)}")
        tols.update({k: float(v) for k, v in tolerances.items()})
    phi = np.asarray(phi, np.float64)
    r = np.asarray(r, np.float64)
    J = np.asarray(J, np.float64)
    p = phi.size
    n = int(r.size if n_data is None else n_data)
    dof = max(n - p, 1)
    rss = float(r @ r)
    sigma = math.sqrt(rss / dof)
    sigma_used = max(sigma, float(noise_floor))
    center = np.asarray(frame.center, np.float64)
    base = _scales(spec, phi, center)
    tol_scale = np.asarray([tols[name] / DEFAULT_TOLERANCES[name] for name, _, _ in spec.owners()]) * base
    H = J.T @ J
    Hs = tol_scale[:, None] * H * tol_scale[None, :]
    lam, V = np.linalg.eigh(Hs)
    lam_max = float(max(lam.max(initial=0.0), 1e-300))
    cut = lam_max * 1e-14
    inv = np.where(lam > cut, 1.0 / np.maximum(lam, cut), 1.0 / cut)
    Cs = (V * inv[None, :]) @ V.T  # covariance in tolerance units per unit noise
    Ss = np.zeros_like(Cs)  # covariance of the systematic errors' effect, tolerance units
    if systematic is not None and systematic.size:
        Gs = Cs @ ((J * tol_scale[None, :]).T @ np.asarray(systematic, np.float64))  # [p, B]
        Ss = Gs @ Gs.T
    sd_tol = z * np.sqrt(np.maximum(sigma_used ** 2 * np.diag(Cs) + np.diag(Ss), 0.0))
    cov = tol_scale[:, None] * (sigma ** 2 * Cs + Ss) * tol_scale[None, :]
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.maximum(np.outer(se, se), 1e-300)
    labels = spec.labels()
    near = []
    for k in np.argsort(lam):
        if z * sigma_used * math.sqrt(inv[k]) <= 1.0:
            continue
        comps = [(labels[i], float(V[i, k])) for i in np.argsort(-np.abs(V[:, k])) if abs(V[i, k]) > null_weight]
        near.append((float(lam[k]), comps))
    if blocks is not None and verdict is not None and verdict.converged:
        verdict = _model_error_check(verdict, labels, J * tol_scale[None, :], r, blocks, z * np.sqrt(np.maximum(
            sigma ** 2 * np.diag(Cs) + np.diag(Ss), 0.0)), z)
    trusted = verdict is None or verdict.converged
    estimates = []
    for i, (name, j, c) in enumerate(spec.owners()):
        estimates.append(Estimate(label=labels[i], name=name, light=j, component=c, value=float(phi[i]),
                                  se=float(se[i]), lo=float(phi[i] - z * se[i]), hi=float(phi[i] + z * se[i]),
                                  sd_tol=float(sd_tol[i]), identifiable=bool(sd_tol[i] <= 1.0) and trusted))
    lights = []
    if "light_positions" in spec.free:
        owners = spec.owners()
        for j in range(spec.num_lights):
            idx = [i for i, (name, jj, _) in enumerate(owners) if name == "light_positions" and jj == j]
            pos = phi[idx]
            off = pos - center
            dist = float(np.linalg.norm(off))
            u = off / max(dist, 1e-300)
            Cid = z ** 2 * (tol_scale[idx][:, None] * (sigma_used ** 2 * Cs[np.ix_(idx, idx)] + Ss[np.ix_(idx, idx)])
                            * tol_scale[idx][None, :])
            Cph = cov[np.ix_(idx, idx)]
            Pt = np.eye(3) - np.outer(u, u)
            tol_d = tols["light_positions"] * dist
            worst = float(np.sqrt(max(np.linalg.eigvalsh(Cid).max(), 0.0)))
            d_id = float(np.sqrt(max(u @ Cid @ u, 0.0)))
            a_id = float(np.sqrt(max(np.linalg.eigvalsh(Pt @ Cid @ Pt).max(), 0.0)))
            lights.append(LightEstimate(
                index=j, position=pos, se=np.sqrt(np.maximum(np.diag(Cph), 0.0)), distance=dist,
                distance_se=float(np.sqrt(max(u @ Cph @ u, 0.0))),
                direction_se_deg=math.degrees(float(np.sqrt(max(np.linalg.eigvalsh(Pt @ Cph @ Pt).max(), 0.0)))
                                              / max(dist, 1e-300)),
                identifiable=trusted and worst <= tol_d, distance_identifiable=trusted and d_id <= tol_d,
                direction_identifiable=trusted and a_id <= tol_d))
    fixed_int = None
    if fixed is not None and "light_intensities" not in spec.free:
        fixed_int = np.asarray(fixed["light_intensities"], np.float64)
    basis = None if getattr(frame, "basis", None) is None else np.asarray(frame.basis, np.float64)
    directions = []
    if "light_directions" in spec.free:
        Cid = z ** 2 * (tol_scale[:, None] * (sigma_used ** 2 * Cs + Ss) * tol_scale[None, :])
        directions = _direction_estimates(spec, phi, cov, Cid, basis, tols["light_directions"], trusted)
    return Report(estimates=estimates, lights=lights, sigma=sigma, sigma_used=sigma_used, rss=rss, n_data=n, dof=dof,
                  eigenvalues=lam, near_null=near, covariance=cov, correlation=corr, center=center, tolerances=tols,
                  intensities_free="light_intensities" in spec.free, fixed_intensities=fixed_int,
                  excluded=int(excluded), verdict=verdict, directions=directions, basis=basis)

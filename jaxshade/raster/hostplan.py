"""The counting pass of :func:`jaxshade.plan_raster` on the host: NumPy, float64, an upper bound.

A plan's capacities must be at least the windows of each size that the compiled rasterizer needs
(:mod:`jaxshade.raster.binning`). The compiled counting pass gives them exactly, but compiling it took
0.35 s for the cat scene (planning was 0.7 s of its 3.4 s first image on the idle 2-core machine); NumPy
counts the cat in 5-20 ms. NumPy's float64 pixel coordinates are not the device's float32 ones, though: a box
side within float32 rounding of a pixel-center threshold may fall either way. So this count is an upper
bound, and the compiled pass remains for what it cannot bound:

* each vertex gets a bound ``tau`` on the error of the device's pixel coordinates (look-at frame,
  world-to-camera transform, projection; see :func:`_pixel_error`), from the dtype's epsilon times the
  magnitudes involved and the conditioning of the look-at frame;
* each side of a triangle's pixel box then takes every value it can take within the bound, so its width
  and height each range over a few values; for every (width, height) case the triangle can have, the
  size the device would choose (the cost compared in float32, as the device compares it) and its windows;
  each size counts the most windows any case of the triangle puts in it;
* a triangle counts as drawn unless it certainly is not (behind the near plane, a repeated vertex index,
  certainly a back face when culling); zero-area and non-finite triangles count too (the device drops them).

:func:`host_counts` returns None, and the compiled pass counts exactly, when a face may cross the near
plane (clipping; the clipped vertices' rounding is not bounded here), when a box's width or height may
take more than :data:`MAX_CASES` values, for a camera with lens distortion (its rounding is not bounded here),
for dtypes other than float32 and float64, and off the CPU backend (a GPU may run float32 products in TF32).
The principal point is the projection's offset ``(W / 2 + px, H / 2 + py)``, as on the device.

``window_sizes="fewest"`` (:func:`choose_sizes`): the fewest window sizes whose candidate cost is within
:data:`SIZE_SLACK` of the best. Each size a plan uses is one bucket of the compiled rasterizer, whose
compile it lengthens (the cat at 512^2: its 3 sizes 1.63-1.76 s, the 1 size of ``"fewest"`` 1.29-1.33 s,
warm render 12.7 ms both; measured with the same one-size plan, (0, 12288, 0, 0), before this option
existed), while warm renders follow the candidate cost.
"""
from __future__ import annotations

import itertools

import numpy as np

from .binning import ALL_SIZES, WINDOW_OVERHEAD, WINDOW_SIZES

__all__ = ["host_counts", "choose_sizes", "SIZE_SLACK", "WINDOW_SIZE_MODES"]

#: ``plan_raster(window_sizes=...)``: every size, or the fewest within :data:`SIZE_SLACK` of the best cost
WINDOW_SIZE_MODES = ("all", "fewest")
#: a window size is left out when using it cuts the candidate cost by at most this fraction
SIZE_SLACK = 0.05
#: the multiple of the dtype's epsilon that bounds each rounding chain of the device's pixel coordinates, at the
#: magnitudes it carries (counting the look-at frame's and the transform's roundings gives ~19; see _pixel_error)
ULPS = 32
#: roundings allowed in the device's determinant of a face's camera points (culling): 3 products and sums
#: for the cross product, 3 and 2 for the dot product: about 6.5 at most (|a| |b| |c| units)
DET_ULPS = 8
#: the most values a box's width (or height) may take before the compiled pass counts instead
MAX_CASES = 3


def _all3(flags, f):
    """bool [F]: ``flags`` of all three vertices of each face (columns: NumPy reduces a short last axis slowly)."""
    return flags[f[:, 0]] & flags[f[:, 1]] & flags[f[:, 2]]


def _min3(x):
    return np.minimum(np.minimum(x[:, 0], x[:, 1]), x[:, 2])


def _max3(x):
    return np.maximum(np.maximum(x[:, 0], x[:, 1]), x[:, 2])


def _look_at(eye, target, up):
    """float64 (R [3, 3], t [3]) of :func:`jaxshade.conventions.look_at`, and the frame's condition number."""
    z = target - eye
    dist = np.linalg.norm(z)
    z = z / dist
    x = np.cross(z, up)
    sin_up = np.linalg.norm(x) / max(np.linalg.norm(up), 1e-300)
    x = x / np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    # rounding of target - eye relative to their distance, and of the cross product with a nearly parallel up
    kappa = 1.0 + (np.linalg.norm(eye) + np.linalg.norm(target)) / dist + 1.0 / sin_up
    return R, -R @ eye, kappa


def _pixel_error(cam, err_cam, eps, focal, scale, half, pix, margin):
    """Per-vertex bound on the device's error in its pixel coordinates ``scale (focal X / Z + half)``.

    Args: cam float64 [V, 3] camera coordinates (Z > 0); err_cam [V] the bound on their error; scale, half
    [2] (N / W, M / H) and the offset (W / 2 + px, H / 2 + py) (principal point); pix [V, 2] the pixel
    coordinates. X / Z scales the camera point's
    error by (1 + |X / Z|) / Z; the products and sums after it round at the magnitudes they carry.
    Returns: float64 [V, 2] in pixels.
    """
    ratio = np.abs(cam[:, :2]) / cam[:, 2:3]  # |X / Z|, |Y / Z|
    err_ratio = err_cam[:, None] * (1.0 + ratio) / np.maximum(cam[:, 2:3] - err_cam[:, None], 1e-300)
    return scale * focal * err_ratio + ULPS * eps * (np.abs(pix) + scale * (focal * ratio + np.abs(half)) + margin
                                                     + 1.0)


def _box_side_range(lo_vals, hi_vals, margin, lim):
    """The range [a, b] of each box side the device can compute, for extremes within [lo_vals, hi_vals].

    Mirrors :func:`jaxshade.raster.setup.pixel_bbox` (monotone in the coordinate, so the ends bound it).
    Returns (lo_min, lo_max, hi_min, hi_max) int64 [T].
    """
    def lo_side(s):
        return np.maximum(np.clip(np.ceil(s - margin - 0.5), -1, lim), 0).astype(np.int64)

    def hi_side(s):
        return np.minimum(np.clip(np.floor(s + margin - 0.5), -1, lim), lim - 1).astype(np.int64)

    return lo_side(lo_vals[0]), lo_side(lo_vals[1]), hi_side(hi_vals[0]), hi_side(hi_vals[1])


def _windows(w, h, sizes):
    """Per size index b in ``sizes``: windows nx * ny (int64) and the device's float32 cost, for boxes w x h."""
    out = []
    for b in sizes:
        S = WINDOW_SIZES[b]
        n = ((w + S - 1) // S) * ((h + S - 1) // S)
        out.append((b, n, n.astype(np.float32) * np.float32(S * S + WINDOW_OVERHEAD)))
    return out


def _chosen(w, h, sizes):
    """(size index [..], windows [..]) the device picks for boxes w x h: the cheapest, first minimum wins."""
    best = None
    for b, n, cost in _windows(w, h, sizes):
        if best is None:
            best = [np.full(w.shape, b), n, cost]
        else:
            take = cost < best[2]
            best = [np.where(take, b, best[0]), np.where(take, n, best[1]), np.where(take, cost, best[2])]
    return best[0], best[1]


def choose_sizes(w, h, slack: float = SIZE_SLACK) -> tuple:
    """The fewest window sizes whose total candidate cost for boxes w x h (int [T]) is within ``slack`` of
    the cheapest set's (ties: the cheaper); at least one size."""
    costs = np.stack([cost.astype(np.float64) for _, _, cost in _windows(w, h, ALL_SIZES)])  # [B, T]
    options = []
    for k in range(1, len(ALL_SIZES) + 1):
        for subset in itertools.combinations(ALL_SIZES, k):
            options.append((float(np.sum(np.min(costs[list(subset)], axis=0))), subset))
    best = min(total for total, _ in options)
    fits = [(len(subset), total, subset) for total, subset in options if total <= best * (1.0 + slack)]
    return min(fits)[2]


def host_counts(verts, faces, camera, margin: float, cull: bool, dtype, window_sizes: str = "all"):
    """Upper bounds of the compiled counting pass's results, or None where they are not bounded here.

    Args:
      verts: float [V, 3], faces: int [F, 3], camera: a :class:`jaxshade.Camera` with NumPy leaves.
      margin: pixels around every box; cull: back faces are skipped; dtype: the device's float dtype.
      window_sizes: "all" or "fewest" (:func:`choose_sizes`).
    Returns:
      (counts int [len(WINDOW_SIZES)] windows of each size, drawn int: raster triangles that may be drawn,
      sizes: the sizes used), or None.
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64) or camera.distortion is not None:
        return None
    eps = float(np.finfo(dtype).eps)
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    eye, target, up = (np.asarray(a, np.float64) for a in (camera.eye, camera.target, camera.up))
    R, t, kappa = _look_at(eye, target, up)
    if not (np.all(np.isfinite(R)) and np.isfinite(kappa)):
        return None
    cam = v @ R.T + t  # [V, 3]
    if not np.all(np.isfinite(cam)):
        return None
    # the camera point's error: the transform's roundings (at |v| + |eye|) and the frame's (kappa)
    err_cam = ULPS * eps * (np.linalg.norm(v, axis=1) + np.linalg.norm(eye)) * kappa
    near = float(camera.near)
    front = cam[:, 2] >= near + err_cam  # certainly in front of the near plane, in the device's arithmetic too
    behind = cam[:, 2] < near - err_cam
    face_front, face_behind = _all3(front, f), _all3(behind, f)
    maybe_front = np.ones(len(f), bool)
    if cull:  # front-facing: det(A, B, C) < 0, within the rounding of the determinant and of the points
        a, b, c = cam[f[:, 0]], cam[f[:, 1]], cam[f[:, 2]]
        bc, ca, ab = np.cross(b, c), np.cross(c, a), np.cross(a, b)
        det = a[:, 0] * bc[:, 0] + a[:, 1] * bc[:, 1] + a[:, 2] * bc[:, 2]
        norm = lambda x: np.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2 + x[:, 2] ** 2)  # noqa: E731
        # the determinant's own rounding, and its change when each point moves by its error (twice: 2nd order)
        bound = DET_ULPS * eps * norm(a) * norm(b) * norm(c) + 2 * (err_cam[f[:, 0]] * norm(bc) + err_cam[f[:, 1]]
                                                                   * norm(ca) + err_cam[f[:, 2]] * norm(ab))
        maybe_front = det < bound
    # the compiled pass asks for clipping when a (possibly front) face crosses the near plane; so does any doubt
    if np.any(maybe_front & ~face_front & ~face_behind):
        return None
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    drawn = keep & face_front & maybe_front
    M, N = camera.resolution
    H, W = (float(x) for x in np.asarray(camera.sensor, np.float64))
    focal = float(camera.focal)
    scale, half = np.array([N / W, M / H]), np.array([W / 2, H / 2]) + np.asarray(camera.principal, np.float64)
    cam = np.where(front[:, None], cam, 1.0)  # vertices behind the plane belong to no drawn face
    pix = scale * (focal * cam[:, :2] / cam[:, 2:3] + half)  # [V, 2]
    tau = _pixel_error(cam, err_cam, eps, focal, scale, half, pix, margin)
    idx = f[drawn]
    if len(idx) == 0:
        return np.zeros(len(WINDOW_SIZES), np.int64), 0, ALL_SIZES if window_sizes == "all" else (0,)
    pix, err = pix[idx], tau[idx]  # [T, 3, 2]
    sides = []
    for axis, lim in ((0, N), (1, M)):
        down, up_ = pix[..., axis] - err[..., axis], pix[..., axis] + err[..., axis]  # [T, 3]
        lo, hi = (_min3(down), _min3(up_)), (_max3(down), _max3(up_))
        lo_a, lo_b, hi_a, hi_b = _box_side_range(lo, hi, margin, lim)
        ext_min, ext_max = np.maximum(hi_a - lo_b + 1, 0), np.maximum(hi_b - lo_a + 1, 0)
        if np.any(ext_max - ext_min >= MAX_CASES):
            return None
        sides.append((ext_min, ext_max))
    (w_min, w_max), (h_min, h_max) = sides
    sizes = ALL_SIZES if window_sizes == "all" else choose_sizes(w_min, h_min)
    sure = (w_min == w_max) & (h_min == h_max)  # most triangles: one case
    b, n = _chosen(w_min[sure], h_min[sure], sizes)
    counts = np.bincount(b, weights=n, minlength=len(WINDOW_SIZES)).astype(np.int64)
    w_min, w_max, h_min, h_max = (a[~sure] for a in (w_min, w_max, h_min, h_max))
    most = np.zeros((len(WINDOW_SIZES), len(w_min)), np.int64)  # per size, the most windows of any case
    for dw, dh in itertools.product(range(MAX_CASES), repeat=2):
        w, h = w_min + dw, h_min + dh
        b, n = _chosen(w, h, sizes)
        case = (w <= w_max) & (h <= h_max)
        most = np.maximum(most, np.where(case[None] & (b[None] == np.arange(len(most))[:, None]), n[None], 0))
    counts += most.sum(axis=1)
    return counts, int(np.sum(drawn)), sizes

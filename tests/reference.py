"""A deliberately simple, slow NumPy reference renderer (float64), written
independently of the JAX implementation. It imports nothing from jaxshade: it
only reads a scene's arrays with ``np.asarray``.

Conventions (the documented ones, reimplemented from the text):

* look-at: z = normalize(target - eye), x = normalize(z x up), y = z x x;
  X_cam = R (X - eye) with R rows (x, y, z).
* image plane (f X/Z, f Y/Z); pixel coordinates px = (x + W/2) N / W,
  py = (y + H/2) M / H; pixel (i, j) has its center at (j + 0.5, i + 0.5).
* each face is clipped against Z >= near (Sutherland-Hodgman) and the clipped
  polygon is fan-triangulated; nothing behind the near plane is drawn.
* coverage: a pixel center is covered if it is strictly inside a raster
  triangle, or exactly on an edge the triangle owns (the edge, directed with the
  triangle on its left -- cross(d, interior) > 0 -- points down, dy > 0, or
  exactly right, dy == 0 and dx > 0). Edge functions close to zero are
  re-evaluated in exact rational arithmetic, so the rule is applied exactly to
  the (float64) projected vertices. Zero-area triangles cover nothing.
* depth: the smallest camera Z wins; exact ties go to the lowest face index.
* barycentrics: the 3D point where the pixel's viewing ray meets the face's
  plane, expressed in barycentrics of the (unclipped) face -- the perspective
  correct barycentrics, computed a different way than screen weights / Z.
* lights: point lights with optional falloff 1 / (c + l d + q d^2) and optional spot cones (the angle theta
  between the axis and the light-to-point ray by arccos, the smoothstep from the outer to the inner angle
  written out as 3 t^2 - 2 t^3), directional lights (direction towards
  the light), and an environment of spherical-harmonic radiance whose irradiance is integrated numerically
  over the sphere (not by the clamped cosine's closed form) and added to the diffuse term as E / pi.
* a coating (``Material.coating``): each light's diffuse cosine times f(N.L) and the diffuse sum times f(N.V),
  f(c) = T(c_e) / T(1) (1 - b sin^2), T = 1 - (Rs + Rp) / 2 by Fresnel's equations at the refracted cosine
  from Snell's law, c_e^2 = c^2 + s sin^2, (s, b) interpolated in the documented table of the roughness; the
  environment's irradiance the quadrature of L(w) f(n.w) max(n.w, 0).
* ``Material(specular="ggx")``: the highlight pi D F G1(l) G1(v) / (4 cos_v) of the coating's alpha and IOR
  (:func:`ggx_reference`: D and G1 in the tan^2 form, F by Snell's law at V.H); an environment is reflected
  through the same lobe, ``int L(w) g(w) / pi dw`` by quadrature over the sphere (:func:`reflection_by_integration`).
* shaders flat / gouraud / phong / texture, any subset of the light terms, the
  main color model (specular not tinted, gated by N.L > 0) or the classic one
  (``tint_specular=True, gate_specular=False``), clip to [0, 1], background.

Besides the image it returns, per pixel, the visible face (-1 for none) and
quantities that say how ambiguous the pixel is: the distance (pixels) from the
center to the boundary of the visible face's clipped polygon, a "clearance"
(the distance to the boundary of any face at or in front of the visible
surface there, i.e. any face whose coverage decision could change the result),
and the relative depth gap to the next covering face.

Everything loops over faces in Python and vectorizes over the pixels in each
face's bounding box; shading is plain vectorized NumPy over covered pixels.
"""
from __future__ import annotations

import dataclasses
from fractions import Fraction

import numpy as np

__all__ = ["RefRaster", "RefResult", "camera_frame", "to_camera", "intrinsics", "project_pixels", "clip_polygon",
           "rasterize_reference", "vertex_normals_reference", "shade_reference", "render_reference",
           "scene_arrays", "fill_rule_covers", "coating_reference", "fresnel_reference", "ggx_reference",
           "spot_reference", "bounce_reference"]

ALL_TERMS = ("ambient", "diffuse", "specular")


def _f64(x):
    return np.asarray(x, dtype=np.float64)


def _normalize(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1.0), 0.0)


# ----------------------------------------------------------------------------- camera


def camera_frame(eye, target, up):
    """R [3, 3] with rows (x right, y down, z forward)."""
    z = _normalize(_f64(target) - _f64(eye))
    x = _normalize(np.cross(z, _f64(up)))
    y = np.cross(z, x)
    return np.stack([x, y, z])


def to_camera(points, eye, target, up):
    R = camera_frame(eye, target, up)
    return (_f64(points) - _f64(eye)) @ R.T


def intrinsics(focal, sensor, resolution, principal=(0.0, 0.0)):
    """(fx, fy, cx, cy) in pixels: K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] of a jaxshade camera whose
    principal point is offset by ``principal`` (sensor units, x right, y down) from the sensor's center."""
    H, W = float(sensor[0]), float(sensor[1])
    M, N = resolution
    return focal * N / W, focal * M / H, (W / 2 + float(principal[0])) * N / W, (H / 2 + float(principal[1])) * M / H


def project_pixels(cam_pts, focal, sensor, resolution, principal=(0.0, 0.0)):
    """Camera points (Z > 0) -> pixel coordinates (x = column, y = row): ``K (X / Z, Y / Z, 1)``."""
    fx, fy, cx, cy = intrinsics(focal, sensor, resolution, principal)
    cam_pts = _f64(cam_pts)
    return np.stack([fx * cam_pts[..., 0] / cam_pts[..., 2] + cx, fy * cam_pts[..., 1] / cam_pts[..., 2] + cy],
                    axis=-1)


def pixel_rays(px, py, focal, sensor, resolution, principal=(0.0, 0.0)):
    """Camera-space ray directions (Z component 1) through pixel positions: ``K^-1 (px, py, 1)``."""
    fx, fy, cx, cy = intrinsics(focal, sensor, resolution, principal)
    return np.stack([(px - cx) / fx, (py - cy) / fy, np.ones_like(px)], axis=-1)


def clip_polygon(tri_cam, near):
    """Sutherland-Hodgman: the part of a camera-space triangle with Z >= near.

    Returns a list of vertices (float [3]) of the clipped polygon, in the
    triangle's order (empty if nothing is in front). Intersection points are
    computed from the vertex in front towards the one behind.
    """
    out = []
    n = len(tri_cam)
    for k in range(n):
        P, Q = tri_cam[k], tri_cam[(k + 1) % n]
        p_in, q_in = P[2] >= near, Q[2] >= near
        if p_in:
            out.append(P)
        if p_in != q_in:
            I, O = (P, Q) if p_in else (Q, P)
            t = (near - I[2]) / (O[2] - I[2])
            out.append(I + t * (O - I))
    return out


# ----------------------------------------------------------------------------- coverage


def _exact_edge(ax, ay, bx, by, px, py):
    """Exact sign of cross(b - a, p - a) on float inputs."""
    ax, ay, bx, by, px, py = (Fraction(float(v)) for v in (ax, ay, bx, by, px, py))
    v = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    return (v > 0) - (v < 0)


def _edge_values(a, b, px, py):
    """sign-exact cross(b - a, p - a) for arrays of pixel positions (returns float, exact where near 0)."""
    e = (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])
    scale = (abs(b[0] - a[0]) + abs(b[1] - a[1])) * (np.abs(px - a[0]) + np.abs(py - a[1]) + 1.0)
    near0 = np.abs(e) <= 1e-9 * scale
    if np.any(near0):
        e = e.copy()
        for idx in zip(*np.nonzero(near0)):
            e[idx] = _exact_edge(a[0], a[1], b[0], b[1], px[idx], py[idx])
    return e


def fill_rule_covers(tri_px, px, py):
    """bool array: which pixel positions the screen triangle covers under the fill rule."""
    v0, v1, v2 = (np.asarray(v, np.float64) for v in tri_px)
    area2 = _exact_area_sign(v0, v1, v2)
    if area2 == 0:
        return np.zeros(np.shape(px), bool)
    covered = np.ones(np.shape(px), bool)
    for a, b in ((v0, v1), (v1, v2), (v2, v0)):
        e = area2 * _edge_values(a, b, px, py)
        d = (b - a) * area2  # edge direction with the triangle on its left
        owned = d[1] > 0 or (d[1] == 0 and d[0] > 0)
        covered &= (e > 0) | ((e == 0) & owned)
    return covered


def _exact_area_sign(v0, v1, v2):
    a = (v1[0] - v0[0]) * (v2[1] - v0[1]) - (v1[1] - v0[1]) * (v2[0] - v0[0])
    if abs(a) > 1e-9 * (np.abs(v1 - v0).sum() + 1) * (np.abs(v2 - v0).sum() + 1):
        return 1 if a > 0 else -1
    return _exact_edge(v0[0], v0[1], v1[0], v1[1], v2[0], v2[1])


def _segment_distance(a, b, px, py):
    d = b - a
    L2 = float(d @ d)
    qx, qy = px - a[0], py - a[1]
    t = np.clip((qx * d[0] + qy * d[1]) / L2, 0.0, 1.0) if L2 > 0 else np.zeros_like(px)
    return np.hypot(qx - t * d[0], qy - t * d[1])


@dataclasses.dataclass
class RefRaster:
    """Reference rasterization.

    face_id int [M, N] (-1 none); bary float [M, N, 3] (perspective-correct, of
    the visible face); depth [M, N] camera Z (0 none); count [M, N] how many
    faces cover the pixel center; edge_dist [M, N] distance from the center to
    the visible face's clipped-polygon boundary (inf where none); clearance
    [M, N] distance to the boundary of any face at or in front of the visible
    surface (of any face where none is visible); depth_gap [M, N] relative Z
    gap to the next covering face (inf if there is none); raster_count [M, N]
    how many raster triangles (after clipping and fan triangulation) cover
    each pixel center, summed over faces.
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    count: np.ndarray
    raster_count: np.ndarray
    edge_dist: np.ndarray
    clearance: np.ndarray
    depth_gap: np.ndarray

    def reliable(self, px_tol=1e-4, depth_tol=1e-9):
        """bool [M, N]: pixels whose visible face is not ambiguous at these tolerances."""
        return (self.clearance > px_tol) & ((self.depth_gap > depth_tol) | (self.depth_gap == 0))


def rasterize_reference(verts, faces, eye, target, up, focal, sensor, resolution, near, principal=(0.0, 0.0)):
    verts, faces = _f64(verts), np.asarray(faces, np.int64)
    focal = float(focal)
    M, N = resolution
    cam = to_camera(verts, eye, target, up)
    F = len(faces)
    face_id = np.full((M, N), -1, np.int64)
    depth = np.full((M, N), np.inf)
    second = np.full((M, N), np.inf)
    count = np.zeros((M, N), np.int64)
    raster_count = np.zeros((M, N), np.int64)
    polys = [None] * F
    planes = [None] * F

    def plane_depth(f, px, py):
        n, c = planes[f]
        d = pixel_rays(px, py, focal, sensor, resolution, principal)
        den = d @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(den != 0, c / np.where(den != 0, den, 1.0), np.nan)

    def box(poly_px, pad):
        lo = np.min(poly_px, axis=0) - 0.5 - pad
        hi = np.max(poly_px, axis=0) - 0.5 + pad
        j0, i0 = max(int(np.ceil(lo[0])), 0), max(int(np.ceil(lo[1])), 0)
        j1, i1 = min(int(np.floor(hi[0])), N - 1), min(int(np.floor(hi[1])), M - 1)
        if j1 < j0 or i1 < i0:
            return None
        I, J = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
        return I, J, J + 0.5, I + 0.5

    # pass 1: coverage and z-buffer
    for f in range(F):
        tri = cam[faces[f]]
        n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        poly = clip_polygon(list(tri), near)
        if len(poly) < 3 or not np.any(n):
            continue
        planes[f] = (n, float(n @ tri[0]))
        poly_px = project_pixels(np.array(poly), focal, sensor, resolution, principal)
        polys[f] = poly_px
        b = box(poly_px, 0.0)
        if b is None:
            continue
        I, J, px, py = b
        cov = np.zeros(I.shape, bool)
        for k in range(1, len(poly_px) - 1):
            c = fill_rule_covers((poly_px[0], poly_px[k], poly_px[k + 1]), px, py)
            raster_count[I, J] += c
            cov |= c
        if not np.any(cov):
            continue
        I, J, px, py = I[cov], J[cov], px[cov], py[cov]
        count[I, J] += 1
        z = plane_depth(f, px, py)
        cur = depth[I, J]
        win = z < cur
        second[I, J] = np.where(win, cur, np.minimum(second[I, J], z))
        depth[I[win], J[win]] = z[win]
        face_id[I[win], J[win]] = f

    # pass 2: ambiguity (distances to the boundaries of faces at or in front of the visible surface)
    edge_dist = np.full((M, N), np.inf)
    clearance = np.full((M, N), np.inf)
    for f in range(F):
        if polys[f] is None:
            continue
        b = box(polys[f], 1.0)
        if b is None:
            continue
        I, J, px, py = b
        P = polys[f]
        dist = np.min([_segment_distance(P[k], P[(k + 1) % len(P)], px, py) for k in range(len(P))], axis=0)
        z = plane_depth(f, px, py)
        zv = depth[I, J]
        with np.errstate(invalid="ignore"):
            relevant = ~(z > 0) | (z <= zv * (1 + 1e-6)) | (face_id[I, J] == f)
        clearance[I, J] = np.where(relevant, np.minimum(clearance[I, J], dist), clearance[I, J])
        own = face_id[I, J] == f
        edge_dist[I[own], J[own]] = dist[own]

    covered = face_id >= 0
    with np.errstate(invalid="ignore"):
        gap = (second - depth) / np.where(covered, depth, 1.0)
    depth_gap = np.where(covered & np.isfinite(second), gap, np.inf)

    # perspective-correct barycentrics: the ray-plane point in the face's barycentrics
    bary = np.full((M, N, 3), 1.0 / 3.0)
    ii, jj = np.nonzero(covered)
    if len(ii):
        f = face_id[ii, jj]
        A, B, C = cam[faces[f, 0]], cam[faces[f, 1]], cam[faces[f, 2]]
        p = pixel_rays(jj + 0.5, ii + 0.5, focal, sensor, resolution, principal) * depth[ii, jj, None]
        n = np.cross(B - A, C - A)
        nn = np.sum(n * n, axis=-1)
        w0 = np.sum(np.cross(C - B, p - B) * n, axis=-1) / nn
        w1 = np.sum(np.cross(A - C, p - C) * n, axis=-1) / nn
        w2 = np.sum(np.cross(B - A, p - A) * n, axis=-1) / nn
        bary[ii, jj] = np.stack([w0, w1, w2], -1)
    depth = np.where(covered, depth, 0.0)
    return RefRaster(face_id=face_id, bary=bary, depth=depth, count=count, raster_count=raster_count,
                     edge_dist=edge_dist, clearance=clearance, depth_gap=depth_gap)


# ----------------------------------------------------------------------------- shading


def vertex_normals_reference(verts, faces):
    """Classic rule: sum over faces of normalize(B-A) x normalize(C-A), normalized."""
    verts, faces = _f64(verts), np.asarray(faces, np.int64)
    acc = np.zeros_like(verts)
    for a, b, c in faces:
        n = np.cross(_normalize(verts[b] - verts[a]), _normalize(verts[c] - verts[a]))
        acc[a] += n
        acc[b] += n
        acc[c] += n
    return _normalize(acc)


def _parse_terms(terms):
    if isinstance(terms, str):
        terms = ALL_TERMS if terms == "combined" else (terms,)
    terms = tuple(terms)
    assert terms and all(t in ALL_TERMS for t in terms), terms
    return terms


def sh_basis_reference(w):
    """The 9 real spherical harmonics of bands 0-2 (Ramamoorthi and Hanrahan's order) at unit w [K, 3] -> [K, 9]."""
    x, y, z = w[:, 0], w[:, 1], w[:, 2]
    return np.stack([np.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * x * y,
                     1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z, 0.546274 * (x * x - y * y)], -1)


def sphere_directions(count):
    """Near-uniform unit directions [count, 3] (a Fibonacci lattice; equal solid angles 4 pi / count)."""
    k = np.arange(count) + 0.5
    z = 1 - 2 * k / count
    phi = k * np.pi * (3 - np.sqrt(5))
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)


def irradiance_by_integration(sh, normals, samples=40000, lobe=None):
    """E(n) [K, 3] = integral of the band-limited radiance sum_k sh_k Y_k(w) times max(n . w, 0) (times
    ``lobe(n . w)`` if given), by quadrature (no use of the clamped cosine's closed form)."""
    w = sphere_directions(samples)
    radiance = sh_basis_reference(w) @ sh  # [S, 3]
    out = np.zeros((len(normals), 3))
    for i in range(0, len(normals), 256):
        cos = np.maximum(normals[i:i + 256] @ w.T, 0.0)  # [k, S]
        if lobe is not None:
            cos = cos * lobe(cos)
        out[i:i + 256] = cos @ radiance * (4 * np.pi / samples)
    return out


def reflection_by_integration(sh, normals, views, alpha, ior, samples=60000):
    """The environment's GGX reflection [K, 3] = integral of the band-limited radiance times
    ``ggx_reference(w, V, N) / pi`` over the sphere, by quadrature on ``samples`` equal-area directions."""
    w = sphere_directions(samples)
    radiance = sh_basis_reference(w) @ sh  # [S, 3]
    out = np.zeros((len(normals), 3))
    for i in range(0, len(normals), 16):
        n, v = normals[i:i + 16, None, :], views[i:i + 16, None, :]
        shape = (len(n), samples, 3)
        g = ggx_reference(np.broadcast_to(w, shape), np.broadcast_to(v, shape), np.broadcast_to(n, shape), alpha,
                          ior)  # [k, S]
        out[i:i + 16] = g @ radiance * (4 / samples)  # (4 pi / samples) / pi
    return out


#: the coating's (roughness alpha, spread s, loss b) table as docs/materials-and-lights.md gives it
COATING_TABLE = np.array([[0.0, 0.0, 0.0], [0.02, 0.0017, 0.0014], [0.05, 0.0075, 0.0054], [0.1, 0.0210, 0.0128],
                          [0.15, 0.0359, 0.0199], [0.2, 0.0483, 0.0264], [0.25, 0.0558, 0.0328],
                          [0.3, 0.0575, 0.0396], [0.35, 0.0547, 0.0476], [0.4, 0.0492, 0.0573],
                          [0.5, 0.0364, 0.0831]])


def fresnel_reference(cos, eta):
    """1 - (Rs + Rp) / 2 of a smooth interface, light from outside at cos in [0, 1] (Snell: sin_t = sin / eta)."""
    cos = np.clip(cos, 0.0, 1.0)
    cos_t = np.cos(np.arcsin(np.sqrt(1 - cos * cos) / eta))
    rs = (cos - eta * cos_t) / (cos + eta * cos_t)
    rp = (cos_t - eta * cos) / (cos_t + eta * cos)
    return 1 - (rs * rs + rp * rp) / 2


def coating_reference(cos, ior, roughness):
    """The coating's factor f(cos) (see the module docstring), 1 at cos = 1."""
    s = np.interp(roughness, COATING_TABLE[:, 0], COATING_TABLE[:, 1])
    b = np.interp(roughness, COATING_TABLE[:, 0], COATING_TABLE[:, 2])
    c = np.clip(cos, 0.0, 1.0)
    sin2 = 1 - c * c
    return fresnel_reference(np.sqrt(c * c + s * sin2), ior) / fresnel_reference(1.0, ior) * (1 - b * sin2)


def ggx_reference(L, V, Nrm, alpha, ior):
    """The GGX specular factor [K] (pi times Cook-Torrance's D F G / (4 cos_l cos_v) times cos_l), as Walter et
    al. write it: Smith's G1 through tan^2, the half vector's Fresnel by Snell's law; 0 below either horizon."""
    cl, cv = np.sum(Nrm * L, axis=-1), np.sum(Nrm * V, axis=-1)
    H = _normalize(L + V)
    ch = np.clip(np.sum(Nrm * H, axis=-1), 1e-30, 1.0)  # masked below the horizons
    tan2_h = (1 - ch * ch) / (ch * ch)
    D = 1 / (np.pi * alpha ** 2 * ch ** 4 * (1 + tan2_h / alpha ** 2) ** 2)

    def g1(c):
        c = np.clip(c, 1e-30, 1.0)
        return 2 / (1 + np.sqrt(1 + alpha ** 2 * (1 - c * c) / (c * c)))

    F = 1 - fresnel_reference(np.sum(V * H, axis=-1), ior)
    up = (cl > 0) & (cv > 0)
    return np.where(up, np.pi * D * F * g1(cl) * g1(cv) / (4 * np.where(up, cv, 1.0)), 0.0)


def _light(P, Nrm, color, a, terms, tint_specular, gate_specular):
    """Lit color at points P [K, 3] with normals Nrm [K, 3] and colors [K, 3] (unclipped)."""
    zero_normal = np.linalg.norm(Nrm, axis=-1) == 0
    Nrm = _normalize(Nrm)
    V = _normalize(a["eye"] - P)
    amb = np.broadcast_to(a["ka"] * a["ambient"], P.shape)
    dif = np.zeros_like(P)
    spe = np.zeros_like(P)
    lights = []
    for j, (lpos, lint) in enumerate(zip(a["light_pos"], a["light_int"])):
        d = np.linalg.norm(lpos - P, axis=-1)
        fall = 1.0 if a.get("light_att") is None else 1.0 / (a["light_att"][j] @ np.stack([d ** 0, d, d * d]))
        if a.get("spot_dirs") is not None:
            fall = fall * spot_reference(P, lpos, a["spot_dirs"][j], *a["spot_angles"][j])
        lights.append((_normalize(lpos - P), lint, fall))
    if a.get("dir_dirs") is not None:
        for ddir, dint in zip(a["dir_dirs"], a["dir_int"]):
            lights.append((np.broadcast_to(ddir / np.linalg.norm(ddir), P.shape), dint, 1.0))
    coat = None
    if a.get("coat_ior") is not None:
        coat = lambda c: coating_reference(c, a["coat_ior"], a["coat_rough"])  # noqa: E731
    for L, lint, fall in lights:
        ndl = np.sum(Nrm * L, axis=-1)
        dif = dif + lint * (fall * np.maximum(ndl, 0.0) * (1.0 if coat is None else coat(ndl)))[:, None]
        if a.get("specular") == "ggx":
            s = ggx_reference(L, V, Nrm, max(a["coat_rough"], 1e-3), a["coat_ior"])
        else:
            R = 2 * ndl[:, None] * Nrm - L
            rv = np.maximum(np.sum(R * V, axis=-1), 0.0)
            s = rv ** a["n"]
            if gate_specular:
                s = np.where(ndl > 0, s, 0.0)
        spe = spe + lint * (fall * s)[:, None]
    if a.get("env_sh") is not None and "diffuse" in terms:
        E = irradiance_by_integration(a["env_sh"], Nrm, lobe=coat)
        dif = dif + np.where(zero_normal[:, None], 0.0, np.maximum(E, 0.0)) / np.pi
    if a.get("env_sh") is not None and a.get("specular") == "ggx" and "specular" in terms:
        refl = reflection_by_integration(a["env_sh"], Nrm, V, max(a["coat_rough"], 1e-3), a["coat_ior"])
        spe = spe + np.where(zero_normal[:, None], 0.0, np.maximum(refl, 0.0))
    if coat is not None:
        dif = dif * coat(np.sum(Nrm * V, axis=-1))[:, None]
    dif = a["kd"] * dif
    spe = a["ks"] * spe
    tinted = np.zeros_like(P)
    if "ambient" in terms:
        tinted = tinted + amb
    if "diffuse" in terms:
        tinted = tinted + dif
    out = color * tinted
    if "specular" in terms:
        out = out + (color * spe if tint_specular else spe)
    return out


def spot_reference(P, lpos, axis, inner, outer):
    """A spot light's cone factor [K] at points P [K, 3] (see the module docstring)."""
    ray = _normalize(P - lpos)
    theta = np.arccos(np.clip(ray @ (axis / np.linalg.norm(axis)), -1.0, 1.0))
    if outer == inner:
        return (theta <= outer).astype(np.float64)
    t = np.clip((np.cos(theta) - np.cos(outer)) / (np.cos(inner) - np.cos(outer)), 0.0, 1.0)
    return 3 * t ** 2 - 2 * t ** 3


def _bilinear(texture, uv, wrap):
    h, w = texture.shape[:2]
    uv = np.where(np.isfinite(uv), uv, 0.0)
    uv = uv - np.floor(uv) if wrap == "repeat" else np.clip(uv, 0.0, 1.0)
    x = uv[:, 0] * (w - 1)
    y = uv[:, 1] * (h - 1)
    x0 = np.clip(np.floor(x), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(y), 0, max(h - 2, 0))
    dx, dy = (x - x0)[:, None], (y - y0)[:, None]
    xi, yi = x0.astype(int), y0.astype(int)
    x1, y1 = np.minimum(xi + 1, w - 1), np.minimum(yi + 1, h - 1)
    c00, c10, c01, c11 = texture[yi, xi], texture[yi, x1], texture[y1, xi], texture[y1, x1]
    return c00 * (1 - dx) * (1 - dy) + c10 * dx * (1 - dy) + c01 * (1 - dx) * dy + c11 * dx * dy


def shade_reference(a, raster: RefRaster, shader="phong", terms="combined", *, tint_specular=False,
                    gate_specular=True):
    """Image [M, N, 3] from scene arrays ``a`` (see :func:`scene_arrays`) and a reference raster."""
    terms = _parse_terms(terms)
    verts, faces = a["verts"], a["faces"]
    colors = a["colors"] if a["colors"] is not None else np.ones_like(verts)
    M, N = raster.face_id.shape
    img = np.broadcast_to(a["background"], (M, N, 3)).copy()
    ii, jj = np.nonzero(raster.face_id >= 0)
    if not len(ii):
        return img
    f = raster.face_id[ii, jj]
    w = raster.bary[ii, jj]  # [K, 3]
    fv = faces[f]  # [K, 3]

    def interp(attr, idx=fv):
        return np.einsum("kc,kcd->kd", w, attr[idx])

    kw = dict(terms=terms, tint_specular=tint_specular, gate_specular=gate_specular)
    if shader == "flat":
        tri = verts[fv]
        fn = _normalize(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        out = _light(tri.mean(axis=1), fn, colors[fv].mean(axis=1), a, **kw)
    else:
        vn = vertex_normals_reference(verts, faces)
        if shader == "gouraud":
            lit = _light(verts, vn, colors, a, **kw)
            out = interp(lit)
        elif shader in ("phong", "texture"):
            if shader == "texture":
                uv = interp(a["uvs"], a["face_uvs"][f])
                col = _bilinear(a["texture"], uv, a["texture_wrap"])
            else:
                col = interp(colors)
            out = _light(interp(verts), interp(vn), col, a, **kw)
        else:
            raise ValueError(shader)
    img[ii, jj] = np.clip(out, 0.0, 1.0)
    return img


# ----------------------------------------------------------------------------- scenes


def scene_arrays(scene):
    """Everything the reference needs from a jaxshade.Scene, as float64 NumPy arrays."""
    m, c, l, mat = scene.mesh, scene.camera, scene.lights, scene.material
    opt = lambda x: None if x is None else _f64(x)  # noqa: E731
    return dict(
        verts=_f64(m.verts), faces=np.asarray(m.faces, np.int64), colors=opt(m.colors), uvs=opt(m.uvs),
        face_uvs=None if m.face_uvs is None else np.asarray(m.face_uvs, np.int64), texture=opt(m.texture),
        texture_wrap=m.texture_wrap, eye=_f64(c.eye), target=_f64(c.target), up=_f64(c.up),
        focal=float(np.asarray(c.focal)), sensor=tuple(float(s) for s in np.asarray(c.sensor)),
        principal=tuple(float(p) for p in np.asarray(c.principal)),
        resolution=tuple(c.resolution), near=float(c.near), light_pos=_f64(l.positions),
        light_int=_f64(l.intensities), ka=_f64(mat.ka), kd=_f64(mat.kd), ks=_f64(mat.ks), n=float(np.asarray(mat.n)),
        ambient=_f64(scene.ambient), background=_f64(scene.background),
        light_att=opt(l.attenuation), env_sh=None if scene.environment is None else _f64(scene.environment.sh),
        dir_dirs=None if scene.directional is None else _f64(scene.directional.directions),
        dir_int=None if scene.directional is None else _f64(scene.directional.intensities),
        spot_dirs=opt(l.spot_directions), spot_angles=opt(l.spot_angles),
        coat_ior=None if mat.coating is None else float(np.asarray(mat.coating.ior)),
        coat_rough=None if mat.coating is None else float(np.asarray(mat.coating.roughness)),
        specular=mat.specular)


@dataclasses.dataclass
class RefResult:
    image: np.ndarray
    raster: RefRaster

    @property
    def face_id(self):
        return self.raster.face_id

    @property
    def edge_dist(self):
        return self.raster.edge_dist


def rasterize_scene(scene_or_arrays) -> RefRaster:
    a = scene_or_arrays if isinstance(scene_or_arrays, dict) else scene_arrays(scene_or_arrays)
    return rasterize_reference(a["verts"], a["faces"], a["eye"], a["target"], a["up"], a["focal"], a["sensor"],
                               a["resolution"], a["near"], a.get("principal", (0.0, 0.0)))


def render_reference(scene, shader="phong", terms="combined", *, tint_specular=False, gate_specular=True,
                     raster: RefRaster | None = None) -> RefResult:
    """Render a jaxshade.Scene with the reference (float64). Pass ``raster`` to reuse a rasterization."""
    a = scene_arrays(scene)
    raster = rasterize_scene(a) if raster is None else raster
    img = shade_reference(a, raster, shader, terms, tint_specular=tint_specular, gate_specular=gate_specular)
    return RefResult(image=img, raster=raster)


def visibility_reference(points, verts, faces, *, light=None, direction=None, t_min=1e-6):
    """Ray-cast visibility (1 lit, 0 shadowed) of points [Q, 3] from a point light [3] or a directional light
    (``direction`` [3], towards the light): the segment from each point to the light (to infinity for a
    directional light) against every triangle, Moller-Trumbore in float64. Hits with ``t <= t_min`` (the
    receiver's own surface; ``t`` is the segment fraction, or the distance for a directional light) and, for a
    point light, ``t >= 1 - t_min`` do not count. Degenerate triangles never occlude."""
    P = _f64(points).reshape(-1, 3)
    if light is not None:
        D = _f64(light)[None] - P  # t in (0, 1) along the segment
        t_max = 1 - t_min
    else:
        d = _f64(direction)
        D = np.broadcast_to(d / np.linalg.norm(d), P.shape)
        t_max = np.inf
    lit = np.ones(len(P), bool)
    V = _f64(verts)
    for f in np.asarray(faces):
        a, b, c = V[f[0]], V[f[1]], V[f[2]]
        e1, e2 = b - a, c - a
        h = np.cross(D, e2)
        det = h @ e1
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        s = P - a
        u = np.sum(s * h, -1) * inv
        q = np.cross(s, e1)
        v = np.sum(D * q, -1) * inv
        t = (q @ e2) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > t_min) & (t < t_max)
        lit &= ~hit
    return lit.astype(np.float64)


def environment_transfer_reference(points, normals, verts, faces, *, samples=8192, lobe=None):
    """The environment's visibility-weighted SH transfer float64 [Q, 9] of points [Q, 3] with unit normals
    [Q, 3] (``T_lm = int V(w) max(n . w, 0) Y_lm(w) dw``, so that the irradiance is ``sum_lm L_lm T_lm``): the
    integral by quadrature on ``samples`` Fibonacci-sphere directions, each ray cast against every triangle
    (:func:`visibility_reference`). ``lobe``: optional ``f(c)`` (NumPy) of another diffuse lobe
    ``f(n . w) max(n . w, 0)``, e.g. :func:`coating_reference`'s."""
    from jaxshade.environment import fibonacci_directions, sh_basis

    P, N = _f64(points).reshape(-1, 3), _f64(normals).reshape(-1, 3)
    W = fibonacci_directions(samples)
    Y = np.stack(sh_basis(W[:, 0], W[:, 1], W[:, 2], xp=np))  # [9, K]
    T = np.zeros((len(P), 9))
    for k, w in enumerate(W):
        c = np.maximum(N @ w, 0.0)
        up = c > 0
        if up.any():
            V = visibility_reference(P[up], verts, faces, direction=w)
            k_c = c[up] if lobe is None else lobe(c[up]) * c[up]
            T[up] += (4 * np.pi / samples) * (V * k_c)[:, None] * Y[:, k][None]
    return T


def bounce_reference(points, normals, eye, patches, *, kd, point_lights=(), directional=(), bounces=3,
                     coating=None, environment=None):
    """The bounce light at points [K, 3] (unit normals [K, 3]) seen from ``eye`` [3], float64, by loops over the
    patches: (gathered diffuse factor [K, 3], GGX lobe's view of the patches [K, 3] or None without a coating).

    ``patches``: (positions, unit normals [Q, 3], areas [Q], colors [Q, 3]); ``point_lights``: (position,
    intensity) pairs with inverse-square falloff, unshadowed; ``directional``: (direction to the light,
    intensity) pairs; ``coating``: None (Lambertian) or (ior, roughness); ``environment``: None or its SH
    coefficients [9, 3], unoccluded. Each patch q's direct light ``e_q`` is ``sum I a max(n_q.l, 0) f(n_q.l)``
    plus the environment's irradiance through f over pi (:func:`irradiance_by_integration`); the pair (x, q)
    exchanges ``cx cq A_q / (pi r^2 + A_q) f(cx) f(cq)``
    (``cx = max(n_x.w, 0)``, ``cq = max(-n_q.w, 0)``, w = (q - x) / r; f = 1 without a coating,
    :func:`coating_reference` with one); the radiosity ``L = rho (e + G L)`` (rho = kd c) by ``bounces - 1``
    sweeps from ``rho e``; the GGX view ``sum_q ggx(w, V) cq A_q / (pi r^2 + A_q) f(cq) L_q``
    (:func:`ggx_reference`, alpha floored at 1e-3)."""
    pos, nrm, area, col = (_f64(a) for a in patches)
    f = (lambda c: np.ones_like(c)) if coating is None else (lambda c: coating_reference(c, *coating))  # noqa: E731
    Q = len(pos)
    e = np.zeros((Q, 3))
    for lp, li in point_lights:
        d = _f64(lp)[None] - pos
        r2 = np.sum(d * d, -1)
        c = np.maximum(np.sum(d * nrm, -1) / np.sqrt(r2), 0.0)
        e += (c * f(c) / r2)[:, None] * _f64(li)[None]
    for w, li in directional:
        w = _f64(w) / np.linalg.norm(w)
        c = np.maximum(nrm @ w, 0.0)
        e += (c * f(c))[:, None] * _f64(li)[None]
    if environment is not None:
        e += irradiance_by_integration(_f64(environment), nrm, lobe=None if coating is None else f) / np.pi

    def pair(x, nx):  # [Q]: the diffuse form factors of a point x (normal nx), (w [Q, 3], cq, disk)
        d = pos - x[None]
        r2 = np.sum(d * d, -1)
        w = np.where(r2[:, None] > 0, d / np.sqrt(np.where(r2 > 0, r2, 1.0))[:, None], 0.0)
        cx, cq = np.maximum(w @ nx, 0.0), np.maximum(-np.sum(w * nrm, -1), 0.0)
        disk = area / (np.pi * r2 + area)
        return cx * cq * disk * f(cx) * f(cq), w, cq * disk * f(cq)

    G = np.stack([pair(pos[q], nrm[q])[0] for q in range(Q)])
    rho = _f64(kd) * col
    L = rho * e
    for _ in range(bounces - 1):
        L = rho * (e + G @ L)
    X, NX = _f64(points).reshape(-1, 3), _f64(normals).reshape(-1, 3)
    diffuse, spec = np.zeros((len(X), 3)), np.zeros((len(X), 3))
    for k, (x, nx) in enumerate(zip(X, NX)):
        g, w, out = pair(x, nx)
        diffuse[k] = g @ L
        if coating is not None:
            V = np.broadcast_to(_normalize(_f64(eye) - x), w.shape)
            spec[k] = (ggx_reference(w, V, np.broadcast_to(nx, w.shape), max(coating[1], 1e-3), coating[0])
                       * out) @ L
    return diffuse, None if coating is None else spec

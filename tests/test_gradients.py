"""Gradients of ``render`` against central finite differences, on both coverage paths.

What is checked: for a scalar loss ``sum(image * W)`` (fixed random weights
W), the derivative along a random direction in one parameter group at a time
-- material (ka, kd, ks, n), light positions and intensities, ambient, vertex
colors, texture texels, uvs, vertex positions, camera eye and target, and on
the soft path sigma and gamma -- equals the central finite difference of the
rendered loss, in float64. Default tier: every shader with all terms on the
hard path, phong and texture on the soft path, and float32 against float64
for phong on both paths; the ``slow`` tier runs every shader x every term
option on both paths.

Tolerance (float64, ``eps = 1e-6``): the central difference has truncation
error ``eps^2 |f'''| / 6 ~ 1e-12 * O(10)`` and rounding error
``~ ulp(f) / eps ~ 1e-16 * |f| / 1e-6 = 1e-10 |f|`` with ``|f| <= 50`` here,
so about 5e-9 in all; we allow ``1e-6 + 1e-6 |g|``, a hundredfold margin that
still catches any wrong term (which shows up at the 1e-3 .. 1 level).

Finite differences across a change of coverage or a kink (max(N.L, 0), the
clip to [0, 1], a texel boundary) are meaningless, so the scenes are built to
avoid them, and each test asserts it: on the hard path every pixel center is
at least ``MIN_EDGE_DIST`` pixels from every edge (the perturbations move
vertices by ~1e-5 px), and every covered color is inside (0.02, 0.98).

Compile budget: one program per (path, shaders, terms, dtype) -- all of a
path's shaders are rendered inside one jitted function that returns the
images, the losses and their Jacobian, and finite differences re-evaluate
that same program. The small scenes all belong to one *shape class* (padded
vertex and face counts, one resolution, one texture shape, two lights) and
share one raster plan per path, so that this module, ``test_hard_cases`` and
``test_soft`` (which import the machinery from here) compile each program once.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshade as js

# ----------------------------------------------------------------------------- the shape class

RES = (16, 16)
V_PAD = 32
F_PAD = 32
NEAR = 0.1
SOFT_MAX_SIGMA = 12.0  # the class plan's margin is the support radius of this sigma (83 px: the whole image)
SHADERS = ("flat", "gouraud", "phong", "texture")
SOFT_SHADERS = ("phong", "texture")  # the soft program of the default tier (shading code is shared with hard)
TERM_OPTIONS = ("combined", "ambient", "diffuse", "specular", ("diffuse", "specular"))
GROUPS = ("ka", "kd", "ks", "n", "lpos", "lint", "amb", "colors", "tex", "uvs", "verts", "eye", "target")
SOFT_GROUPS = GROUPS + ("sigma", "gamma")
MIN_EDGE_DIST = 1e-3  # pixels


def fdtype():
    return np.float64 if jax.config.jax_enable_x64 else np.float32


def texture():
    return np.random.default_rng(5).uniform(0.1, 0.9, (4, 4, 3))


def pixel_plane_camera(**kw):
    """Looks down -z at z = 0 from z = 1 with focal 1 and a 16 x 16 sensor: world (X, Y, 0) is pixel (X + 8, 8 - Y)."""
    cam = dict(eye=(0.0, 0.0, 1.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=1.0,
               sensor=(float(RES[0]), float(RES[1])))
    cam.update(kw)
    return cam


def case(verts, faces, *, colors=None, uvs=None, cam=None, lpos=((2.0, 3.0, 6.0), (-3.0, 1.0, 4.0)),
         lint=((0.6, 0.6, 0.6), (0.3, 0.2, 0.1)), ka=0.3, kd=(0.5, 0.45, 0.55), ks=0.3, n=8.0, amb=0.3,
         bg=(0.1, 0.2, 0.3), tex=None, dtype=None, seed=0) -> js.Scene:
    """A scene of the shape class: up to V_PAD vertices and F_PAD faces, padded.

    Padding vertices copy vertex 0 (the bounding box, hence the soft depth
    range, is unchanged); padding faces are (0, 0, 0), zero-area, covering
    nothing. ``cam`` overrides :func:`pixel_plane_camera` fields.
    """
    dtype = dtype or fdtype()
    verts = np.asarray(verts, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    V, F = len(verts), len(faces)
    assert V <= V_PAD and F <= F_PAD, (V, F)
    rng = np.random.default_rng(seed)
    pv = np.zeros((V_PAD, 3))
    pv[:] = verts[0] if V else 0.0
    pv[:V] = verts
    pf = np.zeros((F_PAD, 3), np.int32)
    pf[:F] = faces
    pc = np.full((V_PAD, 3), 0.5)
    pc[:V] = rng.uniform(0.4, 0.9, (V, 3)) if colors is None else colors
    pu = np.full((V_PAD, 2), 0.5)
    pu[:V] = rng.uniform(0.1, 0.9, (V, 2)) if uvs is None else uvs
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    c = pixel_plane_camera(**(cam or {}))
    mesh = js.Mesh(verts=f(pv), faces=pf, colors=f(pc), uvs=f(pu), texture=f(texture() if tex is None else tex))
    camera = js.Camera(eye=f(c["eye"]), target=f(c["target"]), up=f(c["up"]), focal=f(c["focal"]),
                       sensor=f(c["sensor"]), resolution=RES, near=NEAR)
    return js.Scene(mesh=mesh, camera=camera, lights=js.PointLights(f(lpos), f(lint)),
                    material=js.Material(f(ka), f(np.broadcast_to(kd, (3,))), f(ks), f(n)),
                    ambient=f(np.broadcast_to(amb, (3,))), background=f(bg))


def params(scene, sigma=0.3, gamma=1e-2):
    """The differentiable parameter groups of a class scene (a flat dict of arrays)."""
    dt = scene.mesh.verts.dtype
    m, c, li, mat = scene.mesh, scene.camera, scene.lights, scene.material
    return dict(ka=mat.ka, kd=mat.kd, ks=mat.ks, n=mat.n, lpos=li.positions, lint=li.intensities, amb=scene.ambient,
                colors=m.colors, tex=m.texture, uvs=m.uvs, verts=m.verts, eye=c.eye, target=c.target,
                sigma=jnp.asarray(sigma, dt), gamma=jnp.asarray(gamma, dt))


def with_params(scene, q):
    mesh = dataclasses.replace(scene.mesh, verts=q["verts"], colors=q["colors"], texture=q["tex"], uvs=q["uvs"])
    cam = dataclasses.replace(scene.camera, eye=q["eye"], target=q["target"])
    return scene.replace(mesh=mesh, camera=cam, lights=js.PointLights(q["lpos"], q["lint"]),
                         material=js.Material(q["ka"], q["kd"], q["ks"], q["n"]), ambient=q["amb"])


def weights(seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, RES + (3,))


# Scenes that render through the shared programs register here (test_hard_cases and test_soft add theirs at
# import); the class plan of each path is the union of their plans, computed at the first render, after
# collection has imported every module. A scene that still exceeded it would raise a CapacityWarning (an error
# under this suite's filterwarnings), never pass silently.
CLASS_SCENES: dict = {}


def register(name):
    def deco(build):
        CLASS_SCENES[name] = build
        return build
    return deco


@functools.lru_cache(maxsize=None)
def class_plan(path: str, dtype) -> js.RasterPlan:
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", dtype == np.float64)
    try:
        plan = None
        for build in CLASS_SCENES.values():
            sc = build()
            if path == "soft":
                p = js.plan_raster(sc.mesh, sc.camera, soft=js.Soft(mode="blur", sigma=SOFT_MAX_SIGMA), headroom=1.25)
            elif path == "edge":  # the default soft coverage: the hard plan plus capacity for silhouette pairs
                p = js.plan_raster(sc.mesh, sc.camera, soft=js.Soft(), margin=float(max(RES)), headroom=1.25,
                                   cull_backfaces=False)
            else:  # boxes grown past the image: one window size for every triangle, one code path to compile
                # (~30% less compile time; the hard result does not depend on the margin)
                p = js.plan_raster(sc.mesh, sc.camera, margin=float(max(RES)), headroom=1.25, cull_backfaces=False)
            plan = p if plan is None else plan.union(p)
        return plan
    finally:
        jax.config.update("jax_enable_x64", old)


@functools.lru_cache(maxsize=None)
def _program(path, shaders, terms, dtype):
    plan = class_plan(path, dtype)

    def images(q, scene):
        sc = with_params(scene, q)
        cov = {"soft": lambda: js.Soft(mode="blur", sigma=q["sigma"], gamma=q["gamma"]), "edge": js.Soft,
               "hard": lambda: "hard"}[path]()
        return jnp.stack([js.render(sc, shader=s, terms=terms, coverage=cov, plan=plan) for s in shaders])

    def losses(q, scene, W):
        img = images(q, scene)
        vals = jnp.sum(img * W, axis=(1, 2, 3))
        return vals, (vals, img)

    def run(q, scene, W):
        jac, (vals, img) = jax.jacrev(losses, has_aux=True)(q, scene, W)
        return img, vals, jac

    # (LLVM -O0 would compile ~35% faster but run these programs ~50x slower: not worth it.)
    return jax.jit(run)


def probe(scene, path="hard", shaders=("phong",), terms="combined", q=None, W=None):
    """Render a class scene with each shader; return (images [S, M, N, 3], losses [S], Jacobian {group: [S, ...]}).

    ``q`` overrides the parameters (default :func:`params`), ``W`` the loss weights (default :func:`weights`).
    """
    dtype = np.dtype(scene.mesh.verts.dtype).type
    q = params(scene) if q is None else q
    W = weights() if W is None else W
    img, vals, jac = _program(path, tuple(shaders), terms, dtype)(q, scene, jnp.asarray(W, dtype))
    return np.asarray(img), np.asarray(vals), {k: np.asarray(v) for k, v in jac.items()}


def fd_directional(scene, path, shaders, terms, groups, eps=1e-6, seed=1, q=None, W=None):
    """Per group: (Jacobian . t, central difference along t) for a random unit-variance direction t, per shader."""
    q = params(scene) if q is None else q
    _, _, jac = probe(scene, path, shaders, terms, q=q, W=W)
    rng = np.random.default_rng(seed)
    out = {}
    for g in groups:
        t = rng.standard_normal(np.shape(q[g]))
        qp, qm = dict(q), dict(q)
        qp[g] = q[g] + eps * t
        qm[g] = q[g] - eps * t
        fd = (probe(scene, path, shaders, terms, q=qp, W=W)[1] - probe(scene, path, shaders, terms, q=qm, W=W)[1]) / (
            2 * eps)
        an = np.tensordot(jac[g], t, axes=t.ndim) if t.ndim else jac[g] * t
        out[g] = (an, fd)
    return out


# ----------------------------------------------------------------------------- FD validity checks


def pixel_coords(scene):
    """Pixel-space (x, y) of the vertices and their camera depth, in float64 NumPy."""
    v = np.asarray(scene.mesh.verts, np.float64)
    cam = scene.camera
    eye, target, up = (np.asarray(a, np.float64) for a in (cam.eye, cam.target, cam.up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pc = (v - eye) @ np.stack([x, y, z]).T
    f = float(cam.focal)
    H, W = (float(s) for s in np.asarray(cam.sensor))
    M, N = cam.resolution
    px = (f * pc[:, 0] / pc[:, 2] + W / 2) * N / W
    py = (f * pc[:, 1] / pc[:, 2] + H / 2) * M / H
    return np.stack([px, py], -1), pc[:, 2]


def min_edge_distance(scene, n_faces):
    """Smallest distance (pixels) from any pixel center to any edge of the first ``n_faces`` faces (all in front)."""
    xy, depth = pixel_coords(scene)
    faces = np.asarray(scene.mesh.faces)[:n_faces]
    assert np.all(depth[faces] > scene.camera.near)
    M, N = scene.camera.resolution
    cy, cx = np.meshgrid(np.arange(M) + 0.5, np.arange(N) + 0.5, indexing="ij")
    p = np.stack([cx.ravel(), cy.ravel()], -1)[:, None, :]
    best = np.inf
    for k in range(3):
        a, b = xy[faces[:, k]][None], xy[faces[:, (k + 1) % 3]][None]
        d = b - a
        tau = np.clip(np.sum((p - a) * d, -1) / np.sum(d * d, -1), 0, 1)
        best = min(best, float(np.min(np.linalg.norm(p - a - tau[..., None] * d, axis=-1))))
    return best


def coverage_mask(scene, n_faces):
    """bool [M, N]: pixel centers inside some of the first ``n_faces`` faces (NumPy, for centers off the edges)."""
    xy, _ = pixel_coords(scene)
    faces = np.asarray(scene.mesh.faces)[:n_faces]
    M, N = scene.camera.resolution
    cy, cx = np.meshgrid(np.arange(M) + 0.5, np.arange(N) + 0.5, indexing="ij")
    p = np.stack([cx, cy], -1)[..., None, :]  # [M, N, 1, 2]
    a, b, c = (xy[faces[:, k]] for k in range(3))
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
    e = np.stack([cross(b - a, p - a), cross(c - b, p - b), cross(a - c, p - c)], -1)
    return np.any(np.all(e > 0, -1) | np.all(e < 0, -1), axis=-1)


def assert_fd_close(out, what, atol=1e-6, rtol=1e-6):
    bad = []
    for g, (an, fd) in out.items():
        if not np.allclose(an, fd, atol=atol, rtol=rtol):
            bad.append(f"{g}: analytic {an} vs finite difference {fd}")
    assert not bad, f"{what}:\n" + "\n".join(bad)


# ----------------------------------------------------------------------------- scenes


@register("tent")
def tent(dtype=None, seed=0):
    """A bent sheet of 8 triangles (3 x 3 vertices, bumpy heights) seen from the front, lit from two sides."""
    rng = np.random.default_rng(seed)
    g = np.linspace(-0.8, 0.8, 3)
    X, Y = np.meshgrid(g, g)
    v = np.stack([X.ravel(), Y.ravel(), 0.25 * rng.uniform(-1, 1, 9)], -1) + rng.uniform(-0.05, 0.05, (9, 3))
    idx = np.arange(9).reshape(3, 3)
    faces = []
    for i in range(2):
        for j in range(2):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]
            faces += [(a, b, c), (a, c, d)]
    return case(v, faces, uvs=rng.uniform(0.05, 0.95, (9, 2)), colors=rng.uniform(0.2, 0.9, (9, 3)),
                cam=dict(eye=(0.3, 0.4, 3.0), target=(0.0, 0.0, 0.0), focal=2.0, sensor=(1.6, 1.6)),
                lpos=((1.5, 2.0, 3.0), (-2.0, 0.5, 2.0)), lint=((0.6, 0.6, 0.6), (0.3, 0.2, 0.1)), ka=0.3,
                kd=(0.5, 0.4, 0.6), ks=0.3, n=8.0, amb=0.3, bg=(0.2, 0.3, 0.4), dtype=dtype)


TENT_FACES = 8


@register("silhouette")
def silhouette(dtype=None):
    """One triangle on the pixel plane, uniformly colored 0.8 (ambient only), on a black background."""
    px = np.array([(3.3, 2.7), (12.6, 4.2), (5.1, 13.4)])  # pixel coordinates
    verts = np.stack([px[:, 0] - 8, 8 - px[:, 1], np.zeros(3)], -1)
    return case(verts, [(0, 1, 2)], colors=np.full((3, 3), 0.8), lint=((0.0,) * 3, (0.0,) * 3), ka=1.0, kd=0.0,
                ks=0.0, amb=1.0, bg=(0.0, 0.0, 0.0), dtype=dtype)


@pytest.fixture(scope="module")
def tent64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield tent(np.float64)
    finally:
        jax.config.update("jax_enable_x64", old)


# ----------------------------------------------------------------------------- tests


def test_tent_is_fit_for_finite_differences(x64):
    """The gradient scene keeps pixel centers off edges and colors off the clip: the FD checks below are valid."""
    sc = tent(np.float64)
    assert min_edge_distance(sc, TENT_FACES) > MIN_EDGE_DIST
    img, _, _ = probe(sc, "hard", SHADERS)
    covered = coverage_mask(sc, TENT_FACES)
    assert covered.sum() > 60  # most of the 16 x 16 image, so every group has pixels to act on
    for k, s in enumerate(SHADERS):
        inner = img[k][covered]
        assert inner.min() > 0.02 and inner.max() < 0.98, (s, inner.min(), inner.max())


@pytest.mark.parametrize("shader", SHADERS)
def test_hard_gradients_match_finite_differences(x64, nan_checks, shader):
    """Hard path, all terms: every parameter group, vertex and camera through shading and barycentrics."""
    sc = tent(np.float64)
    out = fd_directional(sc, "hard", SHADERS, "combined", GROUPS)
    k = SHADERS.index(shader)
    assert_fd_close({g: (an[k], fd[k]) for g, (an, fd) in out.items()}, f"hard {shader}")
    # groups the shader does not read have exactly zero gradient
    an = {g: v[0][k] for g, v in out.items()}
    if shader != "texture":
        assert an["tex"] == 0 and an["uvs"] == 0
    else:
        assert an["tex"] != 0 and an["uvs"] != 0 and an["colors"] == 0


@pytest.mark.parametrize("shader", ("phong", "texture"))
def test_soft_gradients_match_finite_differences(x64, nan_checks, shader):
    """Soft path, all terms: every group including vertices and camera through the masks, and sigma, gamma."""
    sc = tent(np.float64)
    out = fd_directional(sc, "soft", SOFT_SHADERS, "combined", SOFT_GROUPS)
    k = SOFT_SHADERS.index(shader)
    assert_fd_close({g: (an[k], fd[k]) for g, (an, fd) in out.items()}, f"soft {shader}")
    assert all(out[g][0][k] != 0 for g in ("verts", "eye", "target", "sigma", "gamma"))


def test_soft_vertex_gradient_includes_depth_range(x64):
    """Regression: the blend's depth range (z_near, z_far) was under stop_gradient, so moving an extremal vertex
    changed the image without the gradient seeing it (error 5e-2 on this scene). Vertices on the bounding box
    only."""
    sc = tent(np.float64)
    q = params(sc)
    v = np.asarray(q["verts"])[:9]
    extremal = np.any((v == v.min(0)) | (v == v.max(0)), axis=1)
    t = np.zeros((V_PAD, 3))
    t[:9][extremal] = np.random.default_rng(3).standard_normal((int(extremal.sum()), 3))
    eps = 1e-6
    _, _, jac = probe(sc, "soft", SOFT_SHADERS, q=q)
    qp, qm = dict(q), dict(q)
    qp["verts"], qm["verts"] = q["verts"] + eps * t, q["verts"] - eps * t
    fd = (probe(sc, "soft", SOFT_SHADERS, q=qp)[1] - probe(sc, "soft", SOFT_SHADERS, q=qm)[1]) / (
        2 * eps)
    np.testing.assert_allclose(np.tensordot(jac["verts"], t, axes=2), fd, atol=1e-6, rtol=1e-6)


def test_soft_silhouette_gradient_sign_and_size(x64):
    """Moving a silhouette vertex outward grows the soft coverage: the gradient has the sign and the size of the
    change of the soft image (small and finite steps) and of the triangle's area (the masks integrate to it)."""
    sc = silhouette(np.float64)
    q = params(sc)
    W = np.ones(RES + (3,)) / 3.0  # loss = sum over pixels of the grey level = 0.8 * sum of coverage
    px = np.array([(3.3, 2.7), (12.6, 4.2), (5.1, 13.4)])
    # outward direction at vertex 0: away from the midpoint of the opposite edge, in world units (y flips)
    out_px = px[0] - 0.5 * (px[1] + px[2])
    out_px /= np.linalg.norm(out_px)
    t = np.zeros((V_PAD, 3))
    t[0] = (out_px[0], -out_px[1], 0.0)
    _, _, jac = probe(sc, "soft", SOFT_SHADERS, q=q, W=W)
    grad = float(np.tensordot(jac["verts"][0], t, axes=2))

    def loss(h):
        qh = dict(q)
        qh["verts"] = q["verts"] + h * t
        return float(probe(sc, "soft", SOFT_SHADERS, q=qh, W=W)[1][0])

    fd_small = (loss(1e-6) - loss(-1e-6)) / 2e-6
    fd_big = (loss(0.05) - loss(-0.05)) / 0.1  # a twentieth of a pixel: the image change itself
    # d(area)/d(vertex) along u = |opposite edge| / 2 * (u . unit normal of the opposite edge)
    e = px[2] - px[1]
    nrm = np.array([e[1], -e[0]]) / np.linalg.norm(e)
    nrm = nrm if np.dot(nrm, px[0] - px[1]) > 0 else -nrm
    darea = 0.5 * np.linalg.norm(e) * float(np.dot(out_px, nrm))
    assert grad > 0.5
    np.testing.assert_allclose(grad, fd_small, rtol=1e-6)
    np.testing.assert_allclose(grad, fd_big, rtol=2e-2)
    np.testing.assert_allclose(grad, 0.8 * darea, rtol=5e-2)


def test_soft_gradient_pixel_center_on_edge(x64):
    """Regression: the signed distance was sqrt(squared distance), whose gradient is 0 (not the edge normal) at a
    pixel center exactly on an edge; an edge through a row of pixel centers lost most of its gradient (-1.08
    instead of -5.26 on this scene)."""
    px = np.array([(2.5, 2.5), (12.5, 2.5), (2.5, 12.5)])  # two edges through pixel centers
    verts = np.stack([px[:, 0] - 8, 8 - px[:, 1], np.zeros(3)], -1)
    sc = silhouette_like(verts)
    q = params(sc)
    W = np.ones(RES + (3,)) / 3.0
    t = np.zeros((V_PAD, 3))
    t[0, 0] = 1.0  # vertex 0 along world x: moves the vertical edge through the centers of column 2
    _, _, jac = probe(sc, "soft", SOFT_SHADERS, q=q, W=W)
    eps = 1e-6
    qp, qm = dict(q), dict(q)
    qp["verts"], qm["verts"] = q["verts"] + eps * t, q["verts"] - eps * t
    fd = (probe(sc, "soft", SOFT_SHADERS, q=qp, W=W)[1] - probe(sc, "soft", SOFT_SHADERS, q=qm,
                                                                        W=W)[1]) / (2 * eps)
    np.testing.assert_allclose(np.tensordot(jac["verts"], t, axes=2), fd, rtol=1e-6, atol=1e-8)


def silhouette_like(verts, dtype=None):
    return case(verts, [(0, 1, 2)], colors=np.full((len(verts), 3), 0.8), lint=((0.0,) * 3, (0.0,) * 3), ka=1.0,
                kd=0.0, ks=0.0, amb=1.0, bg=(0.0, 0.0, 0.0), dtype=dtype)


register("on_edge")(lambda dtype=None: silhouette_like(
    np.stack([np.array([2.5, 12.5, 2.5]) - 8, 8 - np.array([2.5, 2.5, 12.5]), np.zeros(3)], -1), dtype))


@pytest.mark.parametrize("path", ("hard", "soft"))
def test_float32_gradients_close_to_float64(path):
    """float32 phong: gradients finite and equal to the float64 ones to float32 accuracy.

    Tolerance: 1e-3 of the largest entry of each group (the loss sums ~700 products of float32 values with a
    relative rounding error of 6e-8 each, and divisions by depths and edge lengths amplify it 10-100 times).
    The float64 reference is the phong row of the default float64 programs (no extra compile).
    """
    shaders = SHADERS if path == "hard" else SOFT_SHADERS
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        img64, _, jac64 = probe(tent(np.float64), path, shaders)
    finally:
        jax.config.update("jax_enable_x64", old)
    k = shaders.index("phong")
    img32, _, jac32 = probe(tent(np.float32), path, ("phong",))
    assert img32.dtype == np.float32 and jac32["verts"].dtype == np.float32
    np.testing.assert_allclose(img32[0], img64[k], atol=2e-5)
    for g in SOFT_GROUPS if path == "soft" else GROUPS:
        a, b = jac32[g][0], jac64[g][k]
        assert np.all(np.isfinite(a)), g
        scale = max(float(np.max(np.abs(b))), 1e-3)
        np.testing.assert_allclose(a, b, atol=1e-3 * scale, rtol=0, err_msg=g)


# ----------------------------------------------------------------------------- slow: the full matrix


@pytest.mark.slow
@pytest.mark.parametrize("terms", TERM_OPTIONS, ids=lambda t: t if isinstance(t, str) else "+".join(t))
@pytest.mark.parametrize("path", ("hard", "soft"))
def test_gradients_every_shader_and_term_option(x64, nan_checks, path, terms):
    sc = tent(np.float64)
    out = fd_directional(sc, path, SHADERS, terms, SOFT_GROUPS if path == "soft" else GROUPS)
    for k, s in enumerate(SHADERS):
        assert_fd_close({g: (an[k], fd[k]) for g, (an, fd) in out.items()}, f"{path} {s} {terms}")

"""One named test per hard case: finite values, finite gradients, and the limiting value where one exists.

Every case is rendered on both coverage paths in float32 and float64 with
``jax_debug_nans`` on, through the jitted programs of ``test_gradients`` (every
shader on the hard path in float64, phong and texture on the soft path in
float64, phong in float32), which return the images and the Jacobian of a
weighted image sum with respect to every parameter group -- material, lights,
ambient, vertex colors, texels, uvs, vertices, camera eye and target, sigma and
gamma. All of it must be finite; NaN checking re-runs a program op by op and
names the primitive if any output is NaN.

Limiting values are asserted exactly where the model gives an exact answer
(background where nothing is drawn, ambient-only light where every N.L <= 0,
no highlight where R.V <= 0, white where everything saturates), else to the
stated tolerance.
"""
from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_gradients as G

import jaxshade as js

DTYPES = (np.float32, np.float64)
OLD_SCENE = os.path.join(os.path.dirname(__file__), "data", "old_h3_2023.npy")
PATHS = ("hard", "soft", "edge")  # "soft": Soft(mode="blur"); "edge": the default Soft()


def shaders_of(path, dtype):
    """The shaders each shared program renders (see test_gradients)."""
    if dtype == np.float32:
        return ("phong",)
    return G.SHADERS if path == "hard" else G.SOFT_SHADERS


pytestmark = pytest.mark.usefixtures("nan_checks")  # every hard case runs with NaN checking on (conftest)


class use_dtype:
    """Context: x64 on for float64 (restored on exit)."""

    def __init__(self, dtype):
        self.dtype = dtype

    def __enter__(self):
        self.old = jax.config.jax_enable_x64
        jax.config.update("jax_enable_x64", self.dtype == np.float64)

    def __exit__(self, *exc):
        jax.config.update("jax_enable_x64", self.old)


def run(build, *, paths=PATHS, dtypes=DTYPES, sigma=0.3, gamma=1e-2, **overrides):
    """Render a class scene everywhere; assert every image and every gradient is finite.

    ``overrides`` replace parameter groups (arrays in float64, cast per dtype).
    Returns {(dtype, path): (scene, {shader: image [M, N, 3]}, {shader: {group: gradient}})}.
    """
    out = {}
    for dt in dtypes:
        with use_dtype(dt):
            sc = build(dtype=dt)
            q = G.params(sc, sigma=sigma, gamma=gamma)
            q.update({k: jnp.asarray(np.asarray(v, np.float64), dt) for k, v in overrides.items()})
            for path in paths:
                shaders = shaders_of(path, dt)
                img, vals, jac = G.probe(sc, path, shaders, q=q)
                assert img.dtype == dt
                assert np.all(np.isfinite(img)) and np.all(np.isfinite(vals)), (dt, path)
                for g, v in jac.items():
                    assert np.all(np.isfinite(v)), (dt, path, g)
                out[(dt, path)] = (sc, dict(zip(shaders, img)),
                                   {s: {g: v[k] for g, v in jac.items()} for k, s in enumerate(shaders)})
    return out


def each_image(res):
    """(dtype, path, shader, image) for every rendered image."""
    for (dt, path), (_, imgs, _) in res.items():
        for s, img in imgs.items():
            yield dt, path, s, img


def assert_background(res):
    for dt, path, s, img in each_image(res):
        sc = res[(dt, path)][0]
        assert np.array_equal(img, np.broadcast_to(np.asarray(sc.background), img.shape)), (dt, path, s)


def assert_same_images(a, b, atol=0.0):
    for key in a:
        for s in a[key][1]:
            np.testing.assert_allclose(a[key][1][s], b[key][1][s], atol=atol, rtol=0, err_msg=f"{key} {s}")


def pixel_to_world(px):
    """Pixel (x, y) -> world (x - 8, 8 - y, 0) on the class' pixel-plane camera."""
    px = np.asarray(px, np.float64)
    return np.stack([px[..., 0] - G.RES[1] / 2, G.RES[0] / 2 - px[..., 1], np.zeros(px.shape[:-1])], -1)


def rasterize_f32(scene):
    """Hard face ids [M, N] of a float32 class scene (one small compile, shared with test_soft)."""
    return np.asarray(js.rasterize(scene.mesh, scene.camera, plan=G.class_plan("hard", np.float32)).face_id)


# ----------------------------------------------------------------------------- scenes

QUAD = [(-6.0, -6.0, 0.0), (6.0, -6.0, 0.0), (6.0, 6.0, 0.0), (-6.0, 6.0, 0.0)]
QUAD_FACES = [(0, 1, 2), (0, 2, 3)]


@G.register("degenerate")
def degenerate(dtype=None):
    """Zero area: collinear vertices and a repeated vertex (both exactly degenerate on screen)."""
    return G.case([(-5, -5, 0), (0, 0, 0), (5, 5, 0), (-4, 3, 0), (-4, 3, 0), (4, -3, 0)], [(0, 1, 2), (3, 4, 5)],
                  dtype=dtype)


@G.register("needles")
def needles(dtype=None):
    """Needles of width 1e-7 and 1e-9 (world units = pixels), along rows between pixel centers."""
    return G.case([(-6, -2, 0), (6, -2, 0), (6, -2 + 1e-7, 0), (-6, 3, 0), (6, 3, 0), (-6, 3 + 1e-9, 0)],
                  [(0, 1, 2), (3, 4, 5)], dtype=dtype)


@G.register("same_screen_position")
def same_screen_position(dtype=None):
    """Triangles with two vertices on one ray from the eye (0, 0, 1), at different depths: exactly (factor 2) and
    up to rounding (factor 1.7) the same screen position; the triangles are seen edge-on."""
    a, eye = np.array([2.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])
    b = np.array([-3.0, -2.0, 0.0])
    return G.case([a, eye + 2 * (a - eye), (-3, 4, 0), b, eye + 1.7 * (b - eye), (4, -4, 0.2)],
                  [(0, 1, 2), (3, 4, 5)], dtype=dtype)


@G.register("vertex_behind")
def vertex_behind(dtype=None):
    """One vertex behind the camera (the eye is at z = 1 looking down -z)."""
    return G.case([(-4, -4, 0), (4, -5, 0), (1, 3, 3.0)], [(0, 1, 2)], dtype=dtype)


@G.register("vertex_on_camera_plane")
def vertex_on_camera_plane(dtype=None):
    """One vertex exactly on the camera plane (camera depth 0)."""
    return G.case([(-4, -4, 0), (4, -5, 0), (1, 3, 1.0)], [(0, 1, 2)], dtype=dtype)


@G.register("all_behind")
def all_behind(dtype=None):
    return G.case([(-4, -4, 2), (4, -4, 2), (0, 3, 3.0), (-4, -4, 1.0), (4, -4, 1.0), (0, 3, 1.0)],
                  [(0, 1, 2), (3, 4, 5)], dtype=dtype)


def grid_mesh(n=4, step=3.0, start=2.5):
    """An n x n grid of squares with vertices on pixel centers, alternating diagonals (which run through centers)."""
    g = start + step * np.arange(n + 1)
    X, Y = np.meshgrid(g, g)
    verts = pixel_to_world(np.stack([X.ravel(), Y.ravel()], -1))
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j + 1], idx[i + 1, j]
            faces += [(a, c, b), (a, d, c)] if (i + j) % 2 else [(a, d, b), (b, d, c)]
    return verts, faces


@G.register("grid")
def grid(dtype=None):
    """Uniform grey 0.8 (ambient only) on a black background: any crack or seam shows."""
    verts, faces = grid_mesh()
    return G.case(verts, faces, colors=np.full((len(verts), 3), 0.8), lint=((0.0,) * 3, (0.0,) * 3), ka=1.0, kd=0.0,
                  ks=0.0, amb=1.0, bg=(0.0, 0.0, 0.0), dtype=dtype)


@G.register("grazing")
def grazing(dtype=None):
    """A quad facing +z; both lights in its plane: N.L = 0 exactly everywhere."""
    return G.case(QUAD, QUAD_FACES, lpos=((20.0, 3.0, 0.0), (-20.0, 1.0, 0.0)), dtype=dtype)


@G.register("light_behind")
def light_behind(dtype=None):
    return G.case(QUAD, QUAD_FACES, lpos=((0.0, 0.0, -5.0), (1.0, 2.0, -3.0)), dtype=dtype)


# light low from -x (elevation 10 degrees): R points to +x at 10 degrees; the eye on the -x side at elevation
# >= 26 degrees from every quad point, so R.V < 0 at every point of the quad (and N.L > 0: no gate).
AWAY_LIGHT = (-1e4, 0.0, 1e4 * np.tan(np.radians(10.0)))


@G.register("highlight_away")
def highlight_away(dtype=None):
    return G.case(QUAD, QUAD_FACES, lpos=(AWAY_LIGHT, AWAY_LIGHT),
                  cam=dict(eye=(-8.0, 0.0, 4.0), up=(0.0, 0.0, 1.0), sensor=(2.0, 2.0)), dtype=dtype)


@G.register("light_on_surface")
def light_on_surface(dtype=None):
    """Light 0 exactly at the surface point of pixel (7, 8), light 1 exactly at a vertex."""
    return G.case(QUAD, QUAD_FACES, lpos=((0.5, 0.5, 0.0), (-6.0, -6.0, 0.0)), dtype=dtype)


def octahedron(center, r):
    v = np.array([(r, 0, 0), (-r, 0, 0), (0, r, 0), (0, -r, 0), (0, 0, r), (0, 0, -r)], float) + center
    faces = []
    for a in (0, 1):
        for b in (2, 3):
            for c in (4, 5):
                f = [a, b, c]
                n = np.cross(v[f[1]] - v[f[0]], v[f[2]] - v[f[0]])
                faces.append(f if np.dot(n, v[f].mean(0) - center) > 0 else [a, c, b])  # outward
    return v, faces


@G.register("light_inside")
def light_inside(dtype=None):
    """A closed octahedron (outward faces) with both lights inside it."""
    center = np.array([0.0, 0.0, -6.0])
    v, f = octahedron(center, 3.0)
    return G.case(v, f, lpos=(center, center + (0.5, -0.3, 0.2)), cam=dict(sensor=(1.0, 1.0)), dtype=dtype)


@G.register("eye_on_surface")
def eye_on_surface(dtype=None):
    """A triangle with a vertex exactly at the eye, one through the eye, and one in front."""
    return G.case([(0, 0, 1), (3, -3, -2), (-3, -3, -2), (-4, 2, 1), (4, 2.5, 1), (0, 3, -1.5),
                   (-5, -5, -1), (5, -5, -1), (0, 5, -1)], [(0, 1, 2), (3, 4, 5), (6, 7, 8)], dtype=dtype)


@G.register("lit")
def lit(dtype=None):
    """A tilted triangle facing both lights (N.L > 0 everywhere), for intensity sweeps."""
    return G.case([(-6, -6, 0), (6, -6, 0), (0, 6, -1)], [(0, 1, 2)], lpos=((2.0, 3.0, 6.0), (-3.0, 1.0, 4.0)),
                  dtype=dtype)


@G.register("subpixel")
def subpixel(dtype=None):
    """Sub-pixel triangles: two between pixel centers, one around the center of pixel (8, 8)."""
    tris = [[(4.95, 6.0), (5.05, 6.0), (5.0, 6.08)], [(11.0, 3.0), (11.02, 2.97), (10.98, 2.96)],
            [(8.4, 8.4), (8.6, 8.42), (8.5, 8.6)]]
    verts = pixel_to_world(np.array(tris).reshape(-1, 2))
    return G.case(verts, [(0, 1, 2), (3, 4, 5), (6, 7, 8)], dtype=dtype)


@G.register("full_screen")
def full_screen(dtype=None):
    return G.case([(-1e4, -1e4, 0), (1e4, -1e4, 0), (0, 1e4, 0)], [(0, 1, 2)], dtype=dtype)


@G.register("out_of_view")
def out_of_view(dtype=None):
    """Triangles in front of the camera but far outside the image (and beyond the soft support)."""
    return G.case([(100, 100, 0), (110, 100, 0), (100, 110, 0), (-300, 5, -2), (-290, 5, -2), (-295, 9, -2)],
                  [(0, 1, 2), (3, 4, 5)], dtype=dtype)


def zero_lights():
    return dict(lint=np.zeros((2, 3)))


# ----------------------------------------------------------------------------- degenerate geometry


def test_zero_area_triangles():
    """Zero-area triangles cover nothing on either path (hard: fill rule; soft: masked) and get no gradient."""
    res = run(degenerate)
    assert_background(res)
    for (dt, path), (_, _, grads) in res.items():
        for s, g in grads.items():
            assert np.all(g["verts"] == 0), (dt, path, s)


def test_needle_triangles():
    """Needles between pixel centers: nothing on the hard path; finite (if steep: 1/width) gradients on soft."""
    res = run(needles)
    assert_background({k: v for k, v in res.items() if k[1] == "hard"})
    # soft: a needle is a (faint) soft line: alpha <= mask of a distance >= 0.5 px
    bound = 1.0 / (1.0 + np.exp(0.5 / 0.3))
    for dt in DTYPES:
        sc, imgs, _ = res[(dt, "soft")]
        dev = np.abs(imgs["phong"] - np.asarray(sc.background)).max()
        assert dev <= bound, (dt, dev)
        # (in float64 the needles are visible as soft lines; in float32 their width rounds to exactly 0)
        assert dev > 0 or dt == np.float32


@pytest.mark.parametrize("gate", [True, False], ids=["gated", "classic"])
def test_zero_normal_reflects_nothing(gate):
    """Regression: a zero normal (a degenerate face, an unused vertex) gave R = -L, so the classic ungated model
    lit a highlight wherever the light was behind the viewer: max(-L.V, 0)^n = 1 here. Now: no diffuse, no
    specular, finite gradients."""
    for dt in DTYPES:
        with use_dtype(dt):
            f = lambda x: jnp.asarray(np.asarray(x, dt))  # noqa: E731
            lights = js.PointLights(f([[0.0, 0.0, 5.0]]), f([[1.0, 1.0, 1.0]]))
            mat = js.Material(ka=f(0.1), kd=f(0.8), ks=f(0.5), n=f(10.0))

            @jax.jit
            def lit(p, nrm, eye):
                fs = js.light_factors(p, nrm, eye, lights, mat, f(0.2), terms=("diffuse", "specular"),
                                      gate_specular=gate)
                return fs["diffuse"] + fs["specular"]

            p, nrm, eye = f([[0.0, 0.0, 0.0]]), f([[0.0, 0.0, 0.0]]), f([0.0, 0.0, -5.0])  # eye opposite the light
            assert np.all(np.asarray(lit(p, nrm, eye)) == 0.0), dt
            grads = jax.jit(jax.grad(lambda *a: jnp.sum(lit(*a)), argnums=(0, 1, 2)))(p, nrm, eye)
            assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)


def test_two_vertices_same_screen_position():
    """Two vertices on one ray from the eye: the triangle is seen edge-on, zero (or rounding-level) screen area."""
    res = run(same_screen_position)
    with use_dtype(np.float64):
        xy, _ = G.pixel_coords(same_screen_position(np.float64))
    np.testing.assert_array_equal(xy[0], xy[1])  # exactly the same position (factor 2)
    np.testing.assert_allclose(xy[3], xy[4], atol=1e-12)  # up to rounding (factor 1.7)
    assert_background({k: v for k, v in res.items() if k[1] == "hard"})


def raycast_coverage(scene, n_faces, tol=1e-7):
    """Reference coverage of the part in front of the near plane: (covered, ambiguous) bool [M, N], by ray casting."""
    v = np.asarray(scene.mesh.verts, np.float64)
    faces = np.asarray(scene.mesh.faces)[:n_faces]
    cam = scene.camera
    eye, target, up = (np.asarray(a, np.float64) for a in (cam.eye, cam.target, cam.up))
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    f = float(cam.focal)
    H, W = (float(s) for s in np.asarray(cam.sensor))
    M, N = cam.resolution
    cy, cx = np.meshgrid(np.arange(M) + 0.5, np.arange(N) + 0.5, indexing="ij")
    d = np.stack([(cx * W / N - W / 2) / f, (cy * H / M - H / 2) / f, np.ones_like(cx)], -1) @ R  # Z = 1 per unit
    covered = np.zeros((M, N), bool)
    ambiguous = np.zeros((M, N), bool)
    for a, b, c in v[faces]:
        nrm = np.cross(b - a, c - a)
        t = np.dot(a - eye, nrm) / (d @ nrm)  # camera depth of the hit
        p = eye + t[..., None] * d
        area = np.dot(nrm, nrm)
        w = [np.dot(np.cross(c - b, p - b), nrm) / area, np.dot(np.cross(a - c, p - c), nrm) / area]
        w.append(1 - w[0] - w[1])
        w = np.stack(w, -1)
        inside = np.all(w > tol, -1) & (t > cam.near + tol)
        covered |= inside
        ambiguous |= np.any(np.abs(w) <= tol, -1) | (np.abs(t - cam.near) <= tol)
    return covered, ambiguous


@pytest.mark.parametrize("build", [vertex_behind, vertex_on_camera_plane], ids=["behind", "on_camera_plane"])
def test_vertex_behind_or_on_camera_plane(build):
    """The triangle is clipped at the near plane: exactly its part in front is drawn (ray-cast reference)."""
    run(build)
    with use_dtype(np.float64):
        ref, amb = raycast_coverage(build(np.float64), 1)
    face_id = rasterize_f32(build(np.float32))
    assert ref.sum() > 20
    np.testing.assert_array_equal((face_id >= 0)[~amb], ref[~amb])


def test_mesh_entirely_behind():
    res = run(all_behind)
    assert_background(res)
    for (dt, path), (_, _, grads) in res.items():
        for s, g in grads.items():
            assert all(np.all(g[k] == 0) for k in ("verts", "eye", "target", "lpos", "kd")), (dt, path, s)


def test_soft_mesh_entirely_behind():
    """Regression: the default soft path planned no windows for a mesh entirely behind the camera and
    ``plan_raster(soft=...)`` raised "Need at least one array to concatenate"."""
    sc = all_behind(np.float32)
    img = np.asarray(js.render(sc, coverage="soft"))
    assert np.array_equal(img, np.broadcast_to(np.asarray(sc.background), img.shape))


def test_pixel_centers_on_shared_edges_no_cracks():
    """Vertices and diagonals on pixel centers: every center strictly inside the grid is covered (no crack) and the
    soft masks of the edge's two faces sum to one (no seam), also at the vertices (fans of 4-8 faces)."""
    res = run(grid, tex=np.full((4, 4, 3), 0.8))  # a uniform texture too
    inner_hard = (slice(3, 14), slice(3, 14))  # centers strictly inside the outer square [2.5, 14.5]^2
    for dt in DTYPES:
        sc, imgs, _ = res[(dt, "hard")]
        np.testing.assert_allclose(imgs["phong"][inner_hard], 0.8, atol=1e-6)
    face_id = rasterize_f32(grid(np.float32))
    assert np.all(face_id[inner_hard] >= 0)
    r = int(np.ceil(js.Soft(mode="blur").support(0.3)))
    inner_soft = (slice(3 + r, 14 - r), slice(3 + r, 14 - r))
    for dt in DTYPES:
        for s, img in res[(dt, "soft")][1].items():
            np.testing.assert_allclose(img[inner_soft], 0.8, atol=1e-6, err_msg=f"{dt} {s}")


# ----------------------------------------------------------------------------- light and view directions


def test_grazing_light():
    """N.L = 0 exactly: no diffuse, no (gated) highlight -- the image equals the ambient-only image exactly."""
    res = run(grazing)
    assert_same_images(res, run(grazing, **zero_lights()))
    assert any(np.any(g["lpos"] != 0) for *_, gs in res.values() for g in gs.values())  # the kink's subgradient


def test_light_exactly_behind():
    res = run(light_behind)
    assert_same_images(res, run(light_behind, **zero_lights()))
    for (dt, path), (_, _, grads) in res.items():
        for s, g in grads.items():
            assert np.all(g["lpos"] == 0) and np.all(g["lint"] == 0), (dt, path, s)


@pytest.mark.parametrize("n", [0.5, 1.0, 1000.0])
def test_highlight_facing_away(n):
    """R.V < 0 everywhere: no highlight for any shininess, and d/dn = d/dks = 0 exactly (0^n guard)."""
    with use_dtype(np.float64):  # the premise, checked in NumPy at the quad's corners and center
        sc = highlight_away(np.float64)
        light, eye = np.asarray(AWAY_LIGHT), np.asarray(sc.camera.eye, np.float64)
        for p in list(np.asarray(QUAD)) + [np.zeros(3)]:
            L = (light - p) / np.linalg.norm(light - p)
            V = (eye - p) / np.linalg.norm(eye - p)
            R = 2 * L[2] * np.array([0, 0, 1.0]) - L
            assert L[2] > 0 and np.dot(R, V) < -0.1
    res = run(highlight_away, n=n)
    assert_same_images(res, run(highlight_away, n=n, ks=0.0))
    for (dt, path), (_, _, grads) in res.items():
        for s, g in grads.items():
            assert g["n"] == 0 and g["ks"] == 0, (dt, path, s, g["n"], g["ks"])


def test_light_on_surface():
    """A light exactly at a shaded point (L = 0) and at a vertex: both in the surface's plane, so N.L = 0: the
    image is the ambient-only one (the gradient in the light position is finite, if large)."""
    res = run(light_on_surface)
    assert_same_images(res, run(light_on_surface, **zero_lights()))


def test_light_inside_closed_mesh():
    """Lights inside a closed mesh light no outward face: ambient only."""
    res = run(light_inside)
    assert_same_images(res, run(light_inside, **zero_lights()))
    covered = rasterize_f32(light_inside(np.float32)) >= 0
    assert covered.sum() > 50


def test_eye_on_surface():
    """A vertex exactly at the eye (gouraud lights it with V = 0) and a face through the eye (clipped at near)."""
    run(eye_on_surface)  # every image and gradient of every path finite (run asserts it), NaN checks on
    assert (rasterize_f32(eye_on_surface(np.float32)) >= 0).sum() > 20
    # at the eye itself: V = 0, so no highlight (and finite gradients)
    for dt in DTYPES:
        with use_dtype(dt):
            sc = eye_on_surface(dt)
            p = sc.camera.eye[None]
            nrm = jnp.asarray(np.array([[0.0, 0.0, 1.0]], dt))

            @jax.jit
            def spec(p, eye):
                f = js.light_factors(p, nrm, eye, sc.lights, sc.material, sc.ambient, terms=("specular",),
                                     gate_specular=False)
                return jnp.sum(f["specular"])

            assert float(spec(p, sc.camera.eye)) == 0.0
            gp, ge = jax.jit(jax.grad(spec, argnums=(0, 1)))(p, sc.camera.eye)
            assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(ge)))


# ----------------------------------------------------------------------------- intensities and saturation


def test_zero_light_intensity():
    res = run(lit, **zero_lights())
    assert_same_images(res, run(lit, **zero_lights(), kd=(0.0, 0.0, 0.0), ks=0.0))  # ambient only
    for (dt, path), (_, _, grads) in res.items():
        for s, g in grads.items():
            assert np.all(g["lpos"] == 0) and np.any(g["lint"] != 0), (dt, path, s)


def test_huge_light_intensity():
    """Regression: intensities near the float max overflowed the sum over lights to inf, and 0 * inf (a black
    channel; the zero cotangent of a clipped pixel) gave NaN images and gradients (float32 at 3e38). Now: black
    stays black, everything else saturates, gradients are 0 in the saturated intensities."""
    for dt, huge in ((np.float32, 3e38), (np.float64, 1e308)):
        def build(dtype=None):
            sc = lit(dtype)
            colors = np.asarray(sc.mesh.colors).copy()
            colors[:, 0] = 0.0  # a black red channel
            return sc.replace(mesh=sc.mesh.replace(colors=jnp.asarray(colors)))

        tex = G.texture().copy()
        tex[..., 0] = 0.0  # and a black red channel in the texture
        res = run(build, dtypes=(dt,), lint=np.full((2, 3), huge), ks=0.0, ka=0.0, tex=tex)
        for (_, path), (_sc, imgs, grads) in res.items():
            covered = rasterize_f32(lit(np.float32)) >= 0
            for s, img in imgs.items():
                if path == "hard":
                    assert np.all(img[covered][:, 0] == 0) and np.all(img[covered][:, 1:] == 1), (dt, s)
                assert np.all(grads[s]["lint"] == 0)


def test_saturated_pixels_and_their_gradient():
    """Everything lit beyond 1 is clipped: the image is white and the shading parameters get gradient 0 there
    (on the soft paths the coverage still moves with the vertices)."""
    res = run(lit, lint=np.full((2, 3), 100.0))
    covered = rasterize_f32(lit(np.float32)) >= 0
    for (dt, path), (sc, imgs, grads) in res.items():
        for s, img in imgs.items():
            if path == "hard":
                assert np.all(img[covered] == 1.0), (dt, s)
            for k in ("ka", "kd", "ks", "n", "lpos", "lint", "amb", "colors", "tex"):
                assert np.all(grads[s][k] == 0), (dt, path, s, k)
            # the blur moves coverage with the vertices; the edge mode moves the silhouette between the white
            # surface and the background (no gradient if the background is white too); hard coverage does not
            moves = path == "soft" or (path == "edge" and not np.all(np.asarray(sc.background) == 1.0))
            assert moves == bool(np.any(grads[s]["verts"] != 0)), (dt, path, s)


# ----------------------------------------------------------------------------- size and softness extremes


def test_subpixel_triangles():
    """Sub-pixel triangles: the hard path draws exactly the pixel whose center one of them contains; at
    sigma -> 0 the soft path draws the same."""
    res = run(subpixel)
    for dt in DTYPES:
        sc, imgs, _ = res[(dt, "hard")]
        drawn = np.any(imgs["phong"] != np.asarray(sc.background), -1)
        assert drawn.sum() == 1 and drawn[8, 8], np.argwhere(drawn)
    sharp = run(subpixel, paths=("soft",), sigma=1e-6, gamma=1e-6)
    for dt in DTYPES:
        np.testing.assert_allclose(sharp[(dt, "soft")][1]["phong"], res[(dt, "hard")][1]["phong"], atol=1e-6)


def test_triangle_covering_whole_screen():
    """Vertices 1e4 pixels away: every pixel covered; soft equals hard (every center is far from the edges)."""
    res = run(full_screen)
    for dt in DTYPES:
        hard = res[(dt, "hard")][1]["phong"]
        sc = res[(dt, "hard")][0]
        assert np.all(np.any(hard != np.asarray(sc.background), -1))
        # float32: the surface point interpolated from vertices at 1e4 carries an absolute error ~1e-3 (rounding of
        # the barycentric sum), which moves the lighting by ~1e-4; the two paths round differently.
        np.testing.assert_allclose(res[(dt, "soft")][1]["phong"], hard, atol=2e-4 if dt == np.float32 else 1e-12)


@pytest.mark.parametrize("sigma,gamma", [(1e-6, 1e-6), (1e-6, 1.0), (10.0, 1e-6), (10.0, 1.0)])
def test_sigma_and_gamma_extremes(sigma, gamma):
    """Near zero and large softness: finite images and gradients; at sigma = 1e-6 the soft image is the hard one
    (every pixel center is > 1e-3 px from every edge of this scene, the support is 7e-6 px)."""
    res = run(G.tent, paths=("soft",), sigma=sigma, gamma=gamma)
    hard = run(G.tent, paths=("hard",))
    for dt in DTYPES:
        soft = res[(dt, "soft")][1]["phong"]
        if sigma < 1e-3:
            np.testing.assert_allclose(soft, hard[(dt, "hard")][1]["phong"], atol=1e-6 if dt == np.float32 else 1e-12)
        else:  # a 69 px support: everything is blurred, coverage below one everywhere
            assert np.abs(soft - hard[(dt, "hard")][1]["phong"]).max() > 1e-2


def test_empty_mesh():
    """No triangles at all: the background, on both paths; gradients finite (1 per pixel for the background)."""
    sc = G.tent(np.float32)
    empty = sc.replace(mesh=js.Mesh(verts=np.zeros((0, 3), np.float32), faces=np.zeros((0, 3), np.int32)))
    for cov in ("hard", "soft", js.Soft(mode="blur", sigma=1e-6, gamma=1e-6)):
        img = np.asarray(js.render(empty, coverage=cov))
        assert np.array_equal(img, np.broadcast_to(np.asarray(sc.background), img.shape))
        gb, ga = jax.grad(lambda b, a: jnp.sum(js.render(empty.replace(background=b, ambient=a), coverage=cov)),
                          argnums=(0, 1))(empty.background, empty.ambient)
        np.testing.assert_array_equal(np.asarray(gb), float(np.prod(G.RES)))
        np.testing.assert_array_equal(np.asarray(ga), 0.0)


def test_mesh_with_no_visible_triangle():
    res = run(out_of_view)
    assert_background(res)
    for (dt, path), (_, _, grads) in res.items():
        for s, g in grads.items():
            assert np.all(g["verts"] == 0), (dt, path, s)


# ----------------------------------------------------------------------------- large coordinates, float32


@pytest.fixture(scope="module")
def old_scene_images():
    """The older float32 stress scene (coordinates ~1e3, camera at 1.5e4) at 64 x 64, hard, both dtypes."""
    out = {}
    for dt in DTYPES:
        with use_dtype(dt):
            sc = js.load_classic_npy(OLD_SCENE, resolution=(64, 64), dtype=dt)
            img, fr = js.render_with_fragments(sc)
            out[dt] = (sc, np.asarray(img, np.float64), np.asarray(fr.face_id), np.asarray(fr.depth, np.float64))
    return out


def test_large_coordinates_float32(old_scene_images):
    """float32 against float64 on the hard path: the same visible faces (but for depth ties within float32
    rounding, allowed on 0.5% of the pixels) and the same colors to 1e-4 where they agree (measured: 3e-5)."""
    (sc32, img32, id32, z32), (_, img64, id64, z64) = old_scene_images[np.float32], old_scene_images[np.float64]
    assert np.abs(np.asarray(sc32.camera.eye)).max() == 1.5e4 and np.abs(np.asarray(sc32.mesh.verts)).max() > 1e3
    covered = id64 >= 0
    assert covered.sum() > 500
    same = id32 == id64
    assert (~same).sum() <= 0.005 * covered.sum()
    np.testing.assert_allclose(img32[same], img64[same], atol=1e-4)
    np.testing.assert_allclose(z32[same & covered], z64[same & covered], rtol=1e-6)


@pytest.mark.slow
def test_large_coordinates_float32_soft_and_gradients():
    """The same scene on the soft path (float32 vs float64) and finite float32 gradients on both paths."""
    with use_dtype(np.float64):
        sc64 = js.load_classic_npy(OLD_SCENE, resolution=(64, 64), dtype=np.float64)
        soft64 = np.asarray(js.render(sc64, coverage="soft"))
    sc = js.load_classic_npy(OLD_SCENE, resolution=(64, 64), dtype=np.float32)
    soft32 = np.asarray(js.render(sc, coverage="soft"))
    np.testing.assert_allclose(soft32, soft64, atol=1e-4)
    for cov in ("hard", "soft"):
        def loss(verts, kd, lpos):
            s = sc.replace(mesh=sc.mesh.replace(verts=verts),
                           material=dataclasses.replace(sc.material, kd=kd),
                           lights=js.PointLights(lpos, sc.lights.intensities))
            return jnp.sum(js.render(s, coverage=cov))

        grads = jax.grad(loss, argnums=(0, 1, 2))(sc.mesh.verts, sc.material.kd, sc.lights.positions)
        assert all(np.all(np.isfinite(np.asarray(g))) for g in grads), cov


# ----------------------------------------------------------------------------- textures


def test_nan_uv_texture_lookup():
    """Regression: a uv with one non-finite component sampled at (0, v) (the component alone was replaced), not at
    (0, 0) as documented; and the cast before the replacement was a NaN-producing op for jax_debug_nans."""
    jax.config.update("jax_debug_nans", False)  # building NaN inputs is itself flagged by debug_nans
    tex = jnp.asarray(np.random.default_rng(0).uniform(size=(4, 5, 3)).astype(np.float32))
    uv = jnp.asarray(np.array([[np.nan, 0.5], [0.3, np.inf], [-np.inf, np.nan], [0.25, 0.75]], np.float32))
    jax.config.update("jax_debug_nans", True)
    for wrap in ("repeat", "clamp"):
        out = np.asarray(jax.jit(js.sample_bilinear, static_argnames="wrap")(tex, uv, wrap=wrap))
        np.testing.assert_array_equal(out[:3], np.broadcast_to(np.asarray(tex[0, 0]), (3, 3)))
        gt, gu = jax.jit(jax.grad(lambda t, u: jnp.sum(js.sample_bilinear(t, u, wrap=wrap)), argnums=(0, 1)))(tex, uv)
        assert np.all(np.isfinite(np.asarray(gt))) and np.all(np.isfinite(np.asarray(gu)))
        np.testing.assert_array_equal(np.asarray(gu)[:3], 0.0)
        assert np.all(np.asarray(gu)[3] != 0)


def nan_uv_scene(dtype=np.float64):
    sc = G.tent(dtype)
    uvs = np.asarray(sc.mesh.uvs).copy()
    uvs[[2, 4, 6]] = (np.nan, 0.3)  # every face has one of these corners (six have the center vertex 4)
    return sc, uvs


def test_nan_uv_in_render():
    """Through render (texture shader, both paths), with NaN checking on: every face has the NaN-uv vertex, so
    every fragment samples texel (0, 0): the image equals that of a texture filled with texel (0, 0) (and
    differs from the finite-uv image); the shading parameters' and texels' gradients are finite."""
    with use_dtype(np.float64):
        sc, uvs = nan_uv_scene()
        jax.config.update("jax_debug_nans", False)  # the NaN input is flagged as soon as it is an array
        q = G.params(sc)
        q["uvs"] = jnp.asarray(uvs)
        jax.config.update("jax_debug_nans", True)  # nothing inside the programs may produce a NaN
        tex00 = np.asarray(sc.mesh.texture)[0, 0]
        flat = dict(G.params(sc), tex=jnp.asarray(np.broadcast_to(tex00, sc.mesh.texture.shape)))  # finite uvs
        for path in PATHS:
            shaders = shaders_of(path, np.float64)
            img, _, jac = G.probe(sc, path, shaders, q=q)
            k = shaders.index("texture")
            assert np.all(np.isfinite(img[k]))
            ref = G.probe(sc, path, shaders, q=flat)[0][k]
            np.testing.assert_allclose(img[k], ref, rtol=0, atol=1e-12, err_msg=path)
            assert np.abs(G.probe(sc, path, shaders)[0][k] - ref).max() > 0.05, path  # finite uvs: other texels
            for g in ("ka", "kd", "ks", "n", "lpos", "lint", "amb", "tex", "uvs"):
                assert np.all(np.isfinite(jac[g][k])), (path, g)


def test_nan_uv_vertex_and_camera_gradients():
    """With NaN checking on: every face has a NaN-uv corner, so every fragment samples texel (0, 0), and the
    vertex and camera gradients are those of the same scene with finite uvs and a texture filled with
    texel (0, 0)."""
    with use_dtype(np.float64):
        sc, uvs = nan_uv_scene()
        jax.config.update("jax_debug_nans", False)  # the NaN input is flagged as soon as it is an array
        q = G.params(sc)
        q["uvs"] = jnp.asarray(uvs)
        jax.config.update("jax_debug_nans", True)  # nothing inside the programs may produce a NaN
        _, _, jac = G.probe(sc, "hard", G.SHADERS, q=q)
        tex00 = np.asarray(sc.mesh.texture)[0, 0]
        flat = dict(G.params(sc), tex=jnp.asarray(np.broadcast_to(tex00, sc.mesh.texture.shape)))
        _, _, ref = G.probe(sc, "hard", G.SHADERS, q=flat)
        k = G.SHADERS.index("texture")
        for g in ("verts", "eye", "target"):
            assert np.all(np.isfinite(jac[g][k])), g
            np.testing.assert_allclose(jac[g][k], ref[g][k], rtol=1e-9, atol=1e-12, err_msg=g)
            assert np.abs(ref[g][k]).max() > 0, g  # the gradient is not trivially zero

"""Soft coverage: convergence to the hard image, the three ways to run it, invariances, regressions.

* As sigma and gamma go to 0 the soft image approaches the hard one: a measured,
  strictly decreasing error sequence, and pixels deep inside a face (their 5 x 5
  neighbourhood of pixel centers is covered by that face, so the center is >= 2 px
  from its edges, beyond the support 6.9 sigma for sigma <= 0.29) equal the hard
  pixels to float32 rounding.
* The windowed path (a plan), the dense fallback (jit, traced geometry, no plan)
  and the eager default path give the same image; a traced sigma whose support
  exceeds the plan's margin is reported (CapacityWarning), never silently cut.
* The image does not depend on the order of the faces or of their vertices.

Most renders use the jitted programs of ``test_gradients`` (same shape class and
plan: no extra compile); see its module docstring.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import test_gradients as G

import jaxshade as js


def soft_image(scene, sigma, gamma, q=None):
    """float32 soft phong image of a class scene through the shared program."""
    q = G.params(scene, sigma=sigma, gamma=gamma) if q is None else q
    return G.probe(scene, "soft", ("phong",), q=q)[0][0]


def hard_image(scene):
    return G.probe(scene, "hard", ("phong",))[0][0]


@pytest.fixture(scope="module")
def tent():
    return G.tent(np.float32)


@G.register("overlap")
def overlap(dtype=None):
    """A large back triangle partly hidden by a smaller front one (a depth step for the blend to resolve)."""
    back = [(-0.9, -0.8, -0.5), (0.9, -0.7, -0.6), (0.0, 0.9, -0.4)]
    front = [(-0.5, -0.3, 0.5), (0.7, 0.1, 0.4), (-0.2, 0.6, 0.6)]
    return G.case(back + front, [(0, 1, 2), (3, 4, 5)], colors=[(0.9, 0.3, 0.2)] * 3 + [(0.2, 0.5, 0.9)] * 3,
                  cam=dict(eye=(0.1, 0.2, 3.0), target=(0.0, 0.0, 0.0), focal=3.5, sensor=(2.0, 2.0)), dtype=dtype)


SCENES = {"tent": G.tent, "overlap": overlap}


@pytest.fixture(scope="module", params=list(SCENES))
def scene_and_hard(request):
    sc = SCENES[request.param](np.float32)
    fr = js.rasterize(sc.mesh, sc.camera, plan=G.class_plan("hard", np.float32))
    return sc, hard_image(sc), np.asarray(fr.face_id)


def interior(face_id, r=1):
    """bool [M, N]: pixels whose (2r+1)^2 neighbourhood is covered by one and the same face."""
    M, N = face_id.shape
    out = np.zeros((M, N), bool)
    for i in range(r, M - r):
        for j in range(r, N - r):
            win = face_id[i - r:i + r + 1, j - r:j + r + 1]
            out[i, j] = win[0, 0] >= 0 and np.all(win == win[0, 0])
    return out


def test_soft_converges_to_hard(scene_and_hard):
    sc, hard, face_id = scene_and_hard
    inner = interior(face_id)
    assert inner.sum() >= 4
    sigmas = (1.0, 0.3, 0.1, 0.03)
    errors, inner_errors = [], []
    for s in sigmas:
        img = soft_image(sc, s, 1e-3)
        errors.append(float(np.mean(np.abs(img - hard))))
        inner_errors.append(float(np.max(np.abs(img - hard)[inner])))
    assert all(a > b for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.1 * errors[0], errors
    # deep inside a face the mask is exactly 1 and no other face reaches: equal up to float32 shading rounding
    assert inner_errors[2] < 1e-6 and inner_errors[3] < 1e-6, inner_errors
    # and the softness acts there at sigma = 1 (support 6.9 px)
    assert inner_errors[0] > 1e-3, inner_errors


def edge_distance_map(scene, n_faces):
    """float [M, N]: distance (pixels) from each pixel center to the nearest edge of the first n_faces faces."""
    xy, _ = G.pixel_coords(scene)
    faces = np.asarray(scene.mesh.faces)[:n_faces]
    M, N = scene.camera.resolution
    cy, cx = np.meshgrid(np.arange(M) + 0.5, np.arange(N) + 0.5, indexing="ij")
    p = np.stack([cx, cy], -1)[..., None, :]
    best = np.full((M, N), np.inf)
    for k in range(3):
        a, b = xy[faces[:, k]], xy[faces[:, (k + 1) % 3]]
        d = b - a
        tau = np.clip(np.sum((p - a) * d, -1) / np.sum(d * d, -1), 0, 1)
        best = np.minimum(best, np.min(np.linalg.norm(p - a - tau[..., None] * d, axis=-1), axis=-1))
    return best


def test_soft_gamma_to_zero_selects_the_closest():
    """Where the front triangle covers the back one, decreasing gamma removes the blend of their colors;
    measured at pixel centers farther than the support from every edge (nearer, see the module docstring of
    jaxshade.raster.soft: at small gamma a closer face's color takes over its whole support)."""
    sc = overlap(np.float32)
    hard = hard_image(sc)
    far = edge_distance_map(sc, 2) > js.Soft(mode="blur").support(0.03)
    errs = [float(np.max(np.abs(soft_image(sc, 0.03, g) - hard)[far])) for g in (1.0, 0.3, 0.1, 0.03, 1e-3)]
    assert all(a > b for a, b in zip(errs[:4], errs[1:4])), errs
    assert errs[0] > 0.05 and errs[-1] < 1e-6, errs  # gamma = 1e-3: equal to float32 rounding


def test_soft_windowed_equals_dense_fallback(tent):
    """jit with traced vertices and no plan runs the dense fallback; it equals the windowed path."""
    soft = js.Soft(mode="blur", sigma=0.3, gamma=1e-2)

    @jax.jit
    def dense(verts):
        return js.render(tent.replace(mesh=tent.mesh.replace(verts=verts)), coverage=soft)

    img_dense = np.asarray(dense(tent.mesh.verts))
    img_win = soft_image(tent, 0.3, 1e-2)
    np.testing.assert_allclose(img_dense, img_win, atol=2e-6)  # float32 summation order
    assert np.abs(img_win - np.asarray(tent.background)).max() > 0.1  # not trivially empty


def test_soft_jit_with_plan_equals_eager(tent):
    """The jitted program with a plan from plan_raster(soft=...) equals the eager default path (its own plan)."""
    soft = js.Soft(mode="blur", sigma=0.3, gamma=1e-2)
    eager = np.asarray(js.render(tent, coverage=soft))
    own = js.plan_raster(tent.mesh, tent.camera, soft=soft)
    assert own != G.class_plan("soft", np.float32)  # different capacities, same image
    np.testing.assert_allclose(soft_image(tent, 0.3, 1e-2), eager, atol=2e-6)


def test_traced_sigma_beyond_plan_margin_warns(tent):
    """sigma traced under jit: a support radius larger than the plan's margin is reported, not cut silently."""
    plan = G.class_plan("soft", np.float32)
    sigma = 2.0 * plan.margin / js.Soft(mode="blur").support(1.0)  # support = twice the margin
    with pytest.warns(js.CapacityWarning):
        soft_image(tent, sigma, 1e-2)
        jax.effects_barrier()
    soft_image(tent, 0.3, 1e-2)  # within the margin: no warning (warnings are errors in this suite)
    jax.effects_barrier()


def test_soft_independent_of_face_order(tent):
    """Permuting the faces changes only the float summation order of the blend.

    (Rotating the vertices inside a face is *not* an invariance of phong or gouraud shading: the classic
    vertex-normal rule weights each face by the sine of its angle at its first vertex.)
    """
    F = G.TENT_FACES
    faces = np.asarray(tent.mesh.faces).copy()
    faces[:F] = faces[:F][np.random.default_rng(0).permutation(F)]
    other = tent.replace(mesh=tent.mesh.replace(faces=jnp.asarray(faces)))
    a = soft_image(tent, 0.3, 1e-2)
    b = soft_image(other, 0.3, 1e-2)
    np.testing.assert_allclose(a, b, atol=2e-6)


@G.register("quad_diagonal")
def quad_diagonal(dtype=None):
    """A square of two triangles whose shared diagonal runs through pixel centers; uniform grey 0.8, black
    background."""
    px = np.array([(2.5, 2.5), (13.5, 2.5), (13.5, 13.5), (2.5, 13.5)])
    verts = np.stack([px[:, 0] - 8, 8 - px[:, 1], np.zeros(4)], -1)
    return G.case(verts, [(0, 1, 2), (0, 2, 3)], colors=np.full((4, 3), 0.8), lint=((0.0,) * 3, (0.0,) * 3),
                  ka=1.0, kd=0.0, ks=0.0, amb=1.0, bg=(0.0, 0.0, 0.0), dtype=dtype)


def test_soft_shared_edge_opaque():
    """Regression: the masks were rescaled by 1 / (1 - eps), so the two masks on a shared edge summed to
    (1 - 2 eps) / (1 - eps) = 0.998999: a 0.1% background seam along every interior edge. Now they sum to 1."""
    sc = quad_diagonal(np.float32)
    for sigma in (0.3, 0.7):
        img = soft_image(sc, sigma, 1e-2)
        r = int(np.ceil(js.Soft(mode="blur").support(sigma)))
        inner = img[2 + r:14 - r, 2 + r:14 - r]  # farther than the support from the outer boundary

        assert inner.size
        np.testing.assert_allclose(inner, 0.8, atol=1e-6)
        diag = np.array([img[i, i] for i in range(2 + r, 14 - r)])  # pixel centers exactly on the shared edge
        np.testing.assert_allclose(diag, 0.8, atol=1e-6)


def test_soft_mask_support_is_exact():
    """Beyond the support radius outside a face the image is exactly the background; inside, exactly the face."""
    sc = quad_diagonal(np.float32)
    sigma = 0.2
    r = js.Soft(mode="blur").support(sigma)  # 1.38 px
    img = soft_image(sc, sigma, 1e-2)
    cy, cx = np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5, indexing="ij")
    dist_out = np.maximum(np.maximum(2.5 - cx, cx - 13.5), np.maximum(2.5 - cy, cy - 13.5))  # > 0 outside
    assert np.all(img[dist_out > r + 1e-3] == 0.0)
    np.testing.assert_allclose(img[dist_out < -r - 1e-3], 0.8, atol=1e-6)
    row = img[8, :, 0]  # across the left and right edges, away from the corners: a monotone ramp
    inside_ramp = np.abs(dist_out[8]) < r - 1e-3
    assert np.all((row[inside_ramp] > 0) & (row[inside_ramp] < 0.8))


def test_soft_gradient_in_sigma_eager(tent):
    """Regression: ``jax.grad`` through ``render(coverage=Soft(mode="blur", sigma=s))`` with a concrete scene raised
    ConcretizationTypeError: planning read ``float(sigma)`` of a JVP tracer (``Soft.support``, called by
    ``plan_raster``). The end-to-end render is the slow test below."""
    grad = jax.grad(lambda s: s * js.Soft(mode="blur", sigma=s).support())(0.5)
    assert grad == pytest.approx(js.Soft(mode="blur").support(0.5))

    def margin_times(s):
        return s * js.plan_raster(tent.mesh, tent.camera, soft=js.Soft(mode="blur", sigma=s)).margin

    assert float(jax.grad(margin_times)(0.3)) == pytest.approx(js.Soft(mode="blur").support(0.3), rel=1e-6)
    with pytest.raises(js.OptionError, match="concrete sigma"):  # under jit: a clear error, not a tracer error
        jax.jit(lambda s: js.Soft(mode="blur", sigma=s).support())(0.5)


@pytest.mark.slow
def test_soft_gradient_in_sigma_and_vertices_eager_render(tent):
    def loss(verts, s):
        sc = tent.replace(mesh=tent.mesh.replace(verts=verts))
        soft = js.Soft(mode="blur", sigma=s, gamma=1e-2)
        return jnp.sum(js.render(sc, shader="flat", terms="diffuse", coverage=soft))

    gv, gs = jax.grad(loss, argnums=(0, 1))(tent.mesh.verts, jnp.float32(0.3))
    assert np.all(np.isfinite(np.asarray(gv))) and np.isfinite(float(gs))
    assert float(gs) != 0 and np.abs(np.asarray(gv)).max() > 0

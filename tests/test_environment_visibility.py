"""The environment's visibility (``Shadows(environment=K)``, :func:`jaxshade.shadows.environment_transfer`):
against ray casting, the unoccluded and the fully hidden limits, gradients against finite differences, the
fit's precomputed transfer, named errors, effects on demand."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import coating_reference, environment_transfer_reference
from test_effects import _jaxpr, primitive_counts
from test_shadows import _box, _ground, _merge, _scene

import jaxshade as js
from jaxshade.environment import fibonacci_directions, project_function, sh_basis, sh_irradiance
from jaxshade.render import _render_hard
from jaxshade.shadows import environment_transfer

BOX_ON_GROUND = _merge(_ground(2.0), _box((-0.5, 0.0, -0.5), (0.5, 1.0, 0.5)))
#: a non-constant environment (brighter above, a band-2 part), projected on bands 0-2: float64 [9, 3]
SKY = project_function(lambda w: 1.0 + 0.8 * w[:, 1] + 0.3 * w[:, 0] ** 2, 4000)


def _env_scene(verts, faces, K, *, resolution=128, environment=None, dtype=np.float64, **kw):
    sc = _scene(verts, faces, shadows=js.Shadows(resolution=resolution, environment=K), dtype=dtype, **kw)
    return sc.replace(environment=js.Environment(sh=SKY.astype(dtype)) if environment is None else environment)


def _samples(seed=1):
    """Points on the ground around the box (0.15-1.4 from it) and on its four sides (heights 0.3-0.9), with
    their normals: float64 [32, 3] each."""
    rng = np.random.default_rng(seed)
    g = rng.uniform(-1.9, 1.9, size=(400, 2))
    d = np.maximum(np.abs(g).max(1) - 0.5, 0)
    g = g[(d > 0.15) & (d < 1.4)][:16]
    pts, nrm = [np.c_[g[:, 0], np.zeros(len(g)), g[:, 1]]], [np.tile([0, 1.0, 0], (len(g), 1))]
    for axis, sign in ((0, 1), (0, -1), (2, 1), (2, -1)):
        p, n = np.zeros((4, 3)), np.zeros((4, 3))
        p[:, axis], n[:, axis] = 0.5 * sign, sign
        p[:, 2 - axis], p[:, 1] = rng.uniform(-0.4, 0.4, size=4), rng.uniform(0.3, 0.9, size=4)
        pts.append(p)
        nrm.append(n)
    pts, nrm = np.concatenate(pts), np.concatenate(nrm)
    return pts + 1e-6 * nrm, nrm


def _transfer(scene, points, normals, lobe=None):
    return np.asarray(environment_transfer(js.shadow_maps(scene), jnp.asarray(points), jnp.asarray(normals),
                                           lobe=lobe))


def test_transfer_matches_ray_casting(x64):
    """A box on a ground plane under a sky: the irradiance of 32 samples (ground around the box, its sides)
    from 128 maps of 128 texels against ray casting on 4096 directions. Measured: within 2.6% (mean 0.8%),
    where 2-31% of each sample's unshadowed irradiance is hidden."""
    verts, faces = BOX_ON_GROUND
    pts, nrm = _samples()
    T = _transfer(_env_scene(verts, faces, 128), pts, nrm)
    ref = environment_transfer_reference(pts, nrm, verts, faces, samples=4096)
    E, E_ref, free = T @ SKY, ref @ SKY, np.asarray(js.Environment(sh=SKY).irradiance(nrm))
    assert (1 - E_ref / free).max() > 0.25 and (1 - E_ref / free).min() > 0.01  # every sample loses some sky
    rel = np.abs(E / E_ref - 1)
    assert rel.max() < 0.04 and rel.mean() < 0.012, (rel.max(), rel.mean())
    # a constant environment: E / pi is the cosine-weighted visible fraction of the hemisphere
    c = math.sqrt(4 * math.pi)  # L_00 of radiance 1
    np.testing.assert_allclose(T[:, 0] * c / math.pi, ref[:, 0] * c / math.pi, atol=0.03)


def test_coated_lobe_transfer_matches_ray_casting(x64):
    """With a coated material (``Material(coating=)``) the transfer is the coated lobe's ``f(c) max(c, 0)``:
    against the ray-cast reference with the reference coating's factor (the same tolerance as the clamped
    cosine's, above), and for a sample that sees its whole hemisphere exactly the coated irradiance
    (``sh_irradiance`` with the coated band weights)."""
    from jaxshade.lighting import coated_band_weights, coated_lobe

    coat = js.Coating(ior=1.5, roughness=0.25)
    lobe = coated_lobe(coat, jnp.float64)
    verts, faces = BOX_ON_GROUND
    pts, nrm = _samples()
    T = _transfer(_env_scene(verts, faces, 128), pts, nrm, lobe=lobe)
    ref = environment_transfer_reference(pts, nrm, verts, faces, samples=4096,
                                         lobe=lambda c: coating_reference(c, 1.5, 0.25))
    rel = np.abs((T @ SKY) / (ref @ SKY) - 1)
    assert rel.max() < 0.04 and rel.mean() < 0.012, (rel.max(), rel.mean())
    sv, sf, _ = js.uv_sphere(24, 48, dtype=np.float64)
    n = np.random.default_rng(0).normal(size=(16, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    T = _transfer(_env_scene(sv, sf, 64), n * 1.0001, n, lobe=lobe)
    bands = coated_band_weights(coat, jnp.float64)
    np.testing.assert_allclose(T, np.asarray(sh_irradiance(jnp.eye(9), *jnp.asarray(n).T, bands)), atol=1e-6)


def test_unoccluded_and_fully_hidden_limits(x64):
    """Every sample of a convex sphere sees its whole hemisphere (V = 1 wherever n . w > 0): the transfer is
    the unshadowed one, ``A_l Y_lm(n)`` (sh_irradiance), within the maps' acne (measured 0); and the plain
    quadrature of V = 1, ``(4 pi / K) sum_k max(n . w_k, 0) Y(w_k)``, is that too within its quadrature error
    (1.3% of E at K = 64): the normalisation of the hidden part's sum. A sample inside a closed box sees
    nothing: the transfer is 0 within that quadrature error."""
    K = 64
    verts, faces, _ = js.uv_sphere(24, 48, dtype=np.float64)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(64, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    pts = n * 1.0001  # on the circumscribed sphere: every ray with n . w > 0 leaves the faceted sphere
    T = _transfer(_env_scene(verts, faces, K), pts, n)
    free = np.asarray(sh_irradiance(jnp.eye(9), *jnp.asarray(n).T))  # [Q, 9]: A_l Y_lm(n)
    np.testing.assert_allclose(T, free, atol=1e-6)
    W = fibonacci_directions(K)
    plain = (4 * math.pi / K) * np.maximum(n @ W.T, 0) @ np.stack(sh_basis(*W.T, xp=np)).T
    E, E_plain = T @ SKY[:, 0], plain @ SKY[:, 0]
    assert np.abs(E_plain / E - 1).max() < 0.015
    bv, bf = _box((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
    inside = _transfer(_env_scene(bv, bf[:, ::-1], K), np.zeros((5, 3)) + 0.1, np.eye(3)[[0, 1, 2, 0, 1]])
    assert np.abs(inside @ SKY[:, 0]).max() < 0.015 * np.abs(E).max()


def test_gradients_match_finite_differences(x64):
    """With the maps fixed, the irradiance is linear in the SH coefficients and differentiable in the samples'
    positions (the filter weights) and normals (the cosines): jax.grad against central differences."""
    verts, faces = BOX_ON_GROUND
    scene = _env_scene(verts, faces, 64, resolution=64)
    maps = js.shadow_maps(scene)
    pts, nrm = _samples(seed=2)
    rng = np.random.default_rng(3)
    dp, dn, dsh = rng.normal(size=pts.shape) * 0.02, rng.normal(size=nrm.shape) * 0.1, rng.normal(size=(9, 3))

    def loss(t):
        T = environment_transfer(maps, jnp.asarray(pts) + t * dp, jnp.asarray(nrm) + t * dn)
        return jnp.sum(jnp.sin(jnp.arange(len(pts)))[:, None] * (T @ (jnp.asarray(SKY) + t * dsh)))

    h = 1e-6
    g, value = float(jax.jit(jax.grad(loss))(0.0)), jax.jit(loss)
    fd = (float(value(h)) - float(value(-h))) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-5)
    # the position alone moves the filter weights: a nonzero derivative, checked on its own
    pos = jax.jit(lambda t: jnp.sum(environment_transfer(maps, jnp.asarray(pts) + t * dp, jnp.asarray(nrm))[:, 0]))
    gp, fdp = float(jax.jit(jax.grad(pos))(0.0)), (float(pos(h)) - float(pos(-h))) / (2 * h)
    assert abs(gp) > 1e-3
    np.testing.assert_allclose(gp, fdp, rtol=1e-5)


@pytest.mark.slow
def test_render_gradient_in_the_environment_matches_finite_differences(x64):
    """The shaded image with the environment's visibility, differentiated in the SH coefficients (linear)."""
    verts, faces = BOX_ON_GROUND
    sc = _env_scene(verts, faces, 16, resolution=32).replace(material=js.Material(ka=0.0, kd=0.3, ks=0.0))
    dsh, h = np.random.default_rng(3).normal(size=(9, 3)), 1e-6
    img = lambda s: jnp.sum(js.render(sc.replace(environment=js.Environment(sh=s)), terms="diffuse") ** 2)  # noqa: E731
    sky = jnp.asarray(SKY)
    gs = np.asarray(jax.grad(img)(sky))
    fds = (float(img(sky + h * dsh)) - float(img(sky - h * dsh))) / (2 * h)
    assert abs(fds) > 1e-3
    np.testing.assert_allclose(np.sum(gs * dsh), fds, rtol=1e-5)


def test_render_darkens_what_the_box_hides():
    """The hard render of a white ground with the box under a constant environment: the unshadowed model gives
    kd c everywhere; with the environment's visibility no pixel is brighter and those by the box much darker."""
    verts, faces = BOX_ON_GROUND
    env = js.Environment.constant(1.0)
    sc = _env_scene(verts, faces, 64, environment=env, dtype=np.float32, resolution=64).replace(
        material=js.Material(ka=0.0, kd=0.5, ks=0.0))
    img = np.asarray(js.render(sc, terms="diffuse"))
    plain = np.asarray(js.render(sc.replace(shadows=None), terms="diffuse"))
    img_frag = js.render_with_fragments(sc, terms="diffuse")[1]
    mask = np.asarray(img_frag.face_id) >= 0
    assert np.all(img[mask] <= plain[mask] + 1e-5)
    assert (plain[mask] - img[mask]).max() > 0.1  # by the box, the ground loses a good part of the sky
    assert np.allclose(plain[mask], 0.5, atol=1e-5)  # unshadowed: kd c everywhere


@pytest.mark.parametrize("value, match", [(-1, "environment must be a number of directions"),
                                          (2.5, "environment must be a number of directions"),
                                          (True, "environment must be a number of directions"),
                                          ("64", "environment must be a number of directions")])
def test_invalid_options_are_named(value, match):
    with pytest.raises(js.OptionError, match=match):
        js.Shadows(environment=value)
    assert js.Shadows(environment=None) == js.Shadows(environment=0)


def test_errors_are_named():
    """The transfer of maps without the environment's; a traced mesh whose environment maps have no plan (the
    scene has no other light: its maps are planned all the same)."""
    verts, faces = BOX_ON_GROUND
    sc = _env_scene(verts, faces, 0, dtype=np.float32, resolution=16).replace(
        lights=js.PointLights(positions=np.float32([[0, 3, 0]]), intensities=1.0))
    with pytest.raises(js.OptionError, match="needs the maps of an environment"):
        environment_transfer(js.shadow_maps(sc), jnp.zeros((2, 3)), jnp.ones((2, 3)))
    env_only = _env_scene(verts, faces, 8, dtype=np.float32, resolution=16)
    view = js.plan_raster(env_only.mesh, env_only.camera, cull_backfaces=False)
    moved = lambda v: js.render(env_only.replace(mesh=js.Mesh(verts=v, faces=faces)), plan=view)  # noqa: E731
    with pytest.raises(js.OptionError, match="plan_shadows"):
        jax.jit(moved)(env_only.mesh.verts)
    assert js.plan_shadows(env_only).shadows.plan is not None


def test_effects_on_demand():
    """The environment's maps are traced only with both an environment and Shadows(environment=K): without
    one of them the render's program is the one without (counted primitives); with both, it rasterizes more."""
    verts, faces = BOX_ON_GROUND
    base = _scene(verts, faces, light=(0.7, 3.0, 0.4), dtype=np.float32)
    plan = js.plan_raster(base.mesh, base.camera, cull_backfaces=False)

    def counts(sc):
        sc = js.plan_shadows(sc) if sc.shadows is not None else sc
        return primitive_counts(_jaxpr(lambda s: _render_hard(s, "phong", ("diffuse",), plan, False)[0], sc)[0])

    lights_only = counts(base.replace(shadows=js.Shadows(resolution=16)))
    assert counts(base.replace(shadows=js.Shadows(resolution=16, environment=8))) == lights_only  # no environment
    env = js.Environment.constant(0.3)
    env_lights = counts(base.replace(shadows=js.Shadows(resolution=16), environment=env))
    with_vis = counts(base.replace(shadows=js.Shadows(resolution=16, environment=8), environment=env))
    assert with_vis["scatter-max"] > env_lights["scatter-max"] and with_vis != env_lights


def test_fit_uses_the_transfer_computed_once():
    """An appearance fit of a scene with the environment's visibility: the transfer is data (RenderData.transfer),
    the step's program draws no environment map (its shadows have environment 0 and the same primitives as a fit
    of the lights' shadows alone, but a gather), its prediction is the render's, and kd comes back from a target
    rendered with it (without it the same fit puts kd low); the environment's coefficients, free, come back
    through the transfer to an image equal to the target. Other shaders are a named error."""
    import fitting
    from fitting.objective import predict

    verts, faces = BOX_ON_GROUND
    env = js.Environment.constant(1.0)
    truth = _env_scene(verts, faces, 64, environment=env, dtype=np.float32, resolution=64).replace(
        material=js.Material(ka=0.0, kd=0.6, ks=0.0), camera=_scene(verts, faces, resolution=(48, 48)).camera)
    target = np.asarray(js.render(truth))
    start = truth.replace(material=js.Material(ka=0.0, kd=0.3, ks=0.0))
    kw = dict(free=("kd",), steps=30, starts=2, restarts=0)
    res = fitting.fit(start, target, **kw)
    data, config = res.renderer.data, res.renderer.config
    assert data.transfer is not None and data.transfer.shape == (data.mesh.verts.shape[0], 9)
    assert config.shadows.environment == 0
    np.testing.assert_allclose(res.renderer.render(truth.material, truth.lights, truth.ambient)[0], target, atol=2e-5)
    assert abs(float(np.mean(res.material.kd)) - 0.6) < 2e-3, res.material.kd
    plain = fitting.fit(start.replace(shadows=None), target, **kw)
    assert float(np.mean(plain.material.kd)) < 0.57, plain.material.kd  # the unshadowed sky: kd low
    no_transfer = dataclasses.replace(data, transfer=None)
    step = lambda d: predict(config, d, truth.material, truth.lights, truth.ambient)  # noqa: E731
    with_t, without_t = (primitive_counts(_jaxpr(step, d)[0]) for d in (data, no_transfer))
    assert with_t["scatter-max"] == without_t["scatter-max"] and with_t["gather"] > without_t["gather"]
    # the coefficients free (linear in the image), from another constant environment: the image comes back
    sky = fitting.fit(truth.replace(environment=js.Environment.constant(0.4)), target,
                      **{**kw, "free": ("environment",)})
    assert np.abs(sky.renderer.render(truth.material, truth.lights, truth.ambient, sky.extra)[0] - target).max() < 2e-3
    with pytest.raises(js.OptionError, match="G-buffer shaders"):
        fitting.fit(start, target, shader="gouraud", **kw)

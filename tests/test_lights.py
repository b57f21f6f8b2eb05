"""Light transport beyond the classic point light: falloff, directional lights, the spherical-harmonic
environment, and color encodings.

* Images: the small scenes rendered with point lights under falloff, a directional light and an environment
  (every kind at once, and each kind alone by shading the same fragments) against the NumPy reference, whose
  environment irradiance is a numerical integral over the sphere, not the closed form.
* The environment on its own: projection of known band-limited radiance, the irradiance against
  quadrature (exact for bands 0-2; within the documented few percent for an environment with higher bands),
  and the constant environment's ``kd c`` scale.
* Gradients of every new parameter (falloff coefficients, light positions under falloff, directions and
  intensities of directional lights, SH coefficients) against central differences, in float64, through the
  deferred shading of surface points (no coverage, so no kinks but the documented ones, which the points
  avoid).
* The sRGB transfer pair: the standard's values, the inverse, continuity at the segment boundary, finite
  gradients at 0, and ``render(..., encoding="srgb")``.
* Named errors for bad input.
"""
from __future__ import annotations

import conftest as C
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import jaxshade as js
from jaxshade import color

ALL = ("ambient", "diffuse", "specular")
# an environment whose irradiance is positive everywhere: bright from +y, bluish from -z, some band-2 structure
SH = np.array([[1.2, 1.1, 1.4], [0.5, 0.45, 0.4], [-0.2, -0.1, 0.3], [0.1, 0.15, 0.0], [0.05, 0.0, -0.05],
               [0.1, 0.05, 0.0], [-0.1, -0.05, 0.05], [0.0, 0.05, 0.1], [0.08, 0.02, -0.02]])


def lit(scene, *, falloff=((0.3, 0.1, 0.05), (0.0, 0.0, 1.0)), directional=True, environment=True):
    """The small-class scene with falloff on its two point lights, a directional light and an environment."""
    dt = scene.mesh.verts.dtype
    lights = js.PointLights(scene.lights.positions, scene.lights.intensities * 4,
                            attenuation=None if falloff is None else np.asarray(falloff, dt))
    d = js.DirectionalLights(np.asarray([[0.3, 0.8, 0.5]], dt), np.asarray([[0.5, 0.4, 0.3]], dt)) \
        if directional else None
    env = js.Environment(np.asarray(SH * 0.2, dt)) if environment else None
    return scene.replace(lights=lights, directional=d, environment=env)


# ----------------------------------------------------------------------------- images against the reference
def assert_matches_reference(sc, tol: float):
    """Render ``sc`` (the small class's plan) and the NumPy reference: within ``tol`` on the pixels both draw
    from the same face (more than 20). Returns (image, those pixels)."""
    img, fid, _, _ = C.render_small(sc)
    R = ref.rasterize_scene(sc)
    ref_img = ref.render_reference(sc, "phong", "combined", raster=R).image
    same = (fid == R.face_id) & (fid >= 0)
    assert same.sum() > 20
    err = np.abs(img - ref_img).max(axis=-1)[same]
    assert err.max() < tol, err.max()
    return img, same


@pytest.mark.parametrize("name", ["closed_outside", "sphere", "mesh0", "near_plane"])
def test_every_light_kind_matches_the_reference(name, x64):
    # the reference's irradiance is a 40k-sample quadrature: its error (~1e-5 of E) sets the tolerance
    img, same = assert_matches_reference(lit(C.SMALL_SCENES[name](np.float64)), 1e-4)
    plain = C.render_small(C.SMALL_SCENES[name](np.float64))[0]
    assert np.abs(plain - img)[same].max() > 0.02  # the new light kinds change the image


@pytest.mark.parametrize("kind", ["falloff", "directional", "environment"])
@pytest.mark.parametrize("shader", ["flat", "gouraud", "phong"])
def test_each_light_kind_alone_matches_the_reference(kind, shader, x64):
    """Each kind on its own (the others absent), shading the fragments of one rasterization."""
    base = C.SMALL_SCENES["closed_outside"](np.float64)
    sc = lit(base, falloff=None if kind != "falloff" else ((0.5, 0.0, 0.2), (0.0, 0.3, 0.0)),
             directional=kind == "directional", environment=kind == "environment")
    if kind != "falloff":
        sc = sc.replace(lights=js.PointLights.empty(np.float64))
    _, fid, bary, _ = C.render_small(base)
    img = np.asarray(js.composite(js.shade(sc, jnp.asarray(fid), jnp.asarray(bary), shader=shader),
                                  jnp.asarray(fid >= 0), sc.background))
    R = ref.rasterize_scene(sc)
    ref_img = ref.render_reference(sc, shader, "combined", raster=R).image
    same = (fid == R.face_id) & (fid >= 0)
    assert np.abs(img - ref_img).max(axis=-1)[same].max() < 1e-4


def test_inverse_square_falloff_on_a_plane():
    """A light at height h over a plane facing it: diffuse kd I cos / d^2 = kd I h / d^3 at every point."""
    h, kd, I = 2.0, 0.7, 3.0
    xs = np.linspace(-3, 3, 7)
    P = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], -1)
    N = np.tile([0.0, 0.0, 1.0], (7, 1))
    lights = js.PointLights([[0.0, 0.0, h]], [[I, I, I]], attenuation="inverse_square")
    f = js.light_factors(jnp.asarray(P), jnp.asarray(N), jnp.asarray([0.0, 0.0, 5.0]), lights,
                         js.Material(kd=kd, ks=0.0), 0.0, terms=("diffuse",))
    d = np.sqrt(xs ** 2 + h * h)
    np.testing.assert_allclose(np.asarray(f["diffuse"])[:, 0], kd * I * h / d ** 3, rtol=1e-6)


def test_directional_light_is_the_limit_of_a_far_point_light():
    P = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (50, 3)))
    N = jnp.asarray(np.random.default_rng(1).normal(size=(50, 3)))
    mat, eye = js.Material(ka=0.0, kd=0.6, ks=0.4, n=12.0), jnp.asarray([0.0, 1.0, 4.0])
    d = np.array([0.2, 0.9, -0.4]) / np.linalg.norm([0.2, 0.9, -0.4])
    far = js.PointLights([d * 1e6], [[0.8, 0.5, 0.3]])
    sun = js.DirectionalLights([d * 3.0], [[0.8, 0.5, 0.3]])  # any length
    a = js.light_factors(P, N, eye, far, mat, 0.0)
    b = js.light_factors(P, N, eye, js.PointLights.empty(), mat, 0.0, directional=sun)
    for t in ("diffuse", "specular"):
        np.testing.assert_allclose(np.asarray(a[t]), np.asarray(b[t]), atol=1e-5)


def test_light_on_the_surface_stays_finite(nan_checks):
    """Inverse-square falloff of a light exactly on the shaded point: capped, finite, gradients finite."""
    P = jnp.zeros((4, 3))
    N = jnp.tile(jnp.asarray([0.0, 0.0, 1.0]), (4, 1))

    def loss(pos, att):
        lights = js.PointLights(pos, jnp.ones((1, 3)), attenuation=att)
        f = js.light_factors(P, N, jnp.asarray([0.0, 0.0, 3.0]), lights, js.Material(), 0.1)
        return sum(jnp.sum(jnp.minimum(v, 1.0)) for v in f.values())

    g = jax.grad(loss, argnums=(0, 1))(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, 1.0]]))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
    assert np.isfinite(float(loss(jnp.zeros((1, 3)), jnp.asarray([[0.0, 0.0, 1.0]]))))


# ----------------------------------------------------------------------------- the environment
def test_projection_recovers_band_limited_coefficients():
    radiance = lambda w: ref.sh_basis_reference(w) @ SH  # noqa: E731
    got = np.asarray(js.Environment.from_function(radiance, samples=40000).sh, np.float64)
    np.testing.assert_allclose(got, SH, atol=2e-3)


def test_irradiance_of_bands_0_to_2_is_exact(x64):
    normals = ref.sphere_directions(200)
    E = np.asarray(js.Environment(SH).irradiance(normals))
    np.testing.assert_allclose(E, ref.irradiance_by_integration(SH, normals, samples=80000), rtol=0, atol=2e-4)


def test_irradiance_of_a_general_environment_is_within_a_few_percent(x64):
    """Radiance with all bands (a soft sun and a sky gradient): order 2 keeps the irradiance within 3% of its
    range (Ramamoorthi and Hanrahan report 1% on average, a few percent at most)."""
    sun = np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5])
    radiance = lambda w: (0.4 + 0.3 * w[:, 1] + 2.0 * np.exp(4 * (w @ sun - 1)))[:, None] * [1, 0.9, 0.8]  # noqa: E731
    normals = ref.sphere_directions(300)
    w = ref.sphere_directions(60000)
    L = radiance(w)
    exact = np.maximum(normals @ w.T, 0) @ L * (4 * np.pi / len(w))
    E = np.asarray(js.Environment.from_function(radiance, samples=60000).irradiance(normals))
    err = np.abs(E - exact).max() / (exact.max() - exact.min())
    assert err < 0.03, err


def test_constant_environment_reflects_kd_times_its_radiance():
    env = js.Environment.constant([0.5, 0.25, 1.0])
    N = jnp.asarray(np.random.default_rng(2).normal(size=(20, 3)))
    f = js.light_factors(jnp.zeros((20, 3)), N, jnp.asarray([0.0, 0.0, 1.0]), js.PointLights.empty(),
                         js.Material(kd=0.6), 0.0, terms=("diffuse",), environment=env)
    np.testing.assert_allclose(np.asarray(f["diffuse"]), np.tile(0.6 * np.array([0.5, 0.25, 1.0]), (20, 1)),
                               rtol=1e-5)
    zero = js.light_factors(jnp.zeros((1, 3)), jnp.zeros((1, 3)), jnp.ones(3), js.PointLights.empty(),
                            js.Material(kd=0.6), 0.0, terms=("diffuse",), environment=env)["diffuse"]
    assert np.all(np.asarray(zero) == 0)  # a zero normal gets no light, as from the other kinds


# ----------------------------------------------------------------------------- gradients
def _shade_loss(params, P, N, W):
    lights = js.PointLights(params["lpos"], params["lint"], attenuation=params["att"])
    sun = js.DirectionalLights(params["ddir"], params["dint"])
    env = js.Environment(params["sh"])
    f = js.light_factors(P, N, jnp.asarray([0.3, 0.4, 4.0]), lights, js.Material(ka=0.1, kd=0.6, ks=0.4, n=9.0),
                         0.2, directional=sun, environment=env)
    return sum(jnp.sum(f[t] * W) for t in ALL)


def assert_gradient_matches(loss, params, group, seed):
    """``loss(params, P, N, W)`` at 40 points near the plane z = 0 with normals about +z (every point sees the
    test's lights from the front: N.L > 0 and R.V > 0 kept away from 0, no kinks): its directional derivative
    in ``params[group]`` against the central difference (float64, eps 1e-6; tolerance as in test_gradients:
    truncation ~1e-12, rounding ~1e-10 |f|), and the parameter matters."""
    rng = np.random.default_rng(seed)
    P = jnp.asarray(rng.uniform(-1, 1, (40, 3)) * [1, 1, 0.2])
    N = jnp.asarray(np.tile([0.0, 0.0, 1.0], (40, 1)) + rng.normal(scale=0.3, size=(40, 3)))
    W = jnp.asarray(rng.uniform(0, 1, (40, 3)))
    f = jax.jit(loss)
    g = jax.grad(loss)(params, P, N, W)[group]
    v = jnp.asarray(rng.normal(size=params[group].shape))
    eps = 1e-6
    up = dict(params, **{group: params[group] + eps * v})
    dn = dict(params, **{group: params[group] - eps * v})
    fd = (float(f(up, P, N, W)) - float(f(dn, P, N, W))) / (2 * eps)
    an = float(jnp.sum(g * v))
    assert abs(an - fd) <= 1e-6 + 1e-6 * abs(an), (an, fd)
    assert abs(an) > 1e-3  # the parameter matters


@pytest.mark.parametrize("group", ["att", "lpos", "lint", "ddir", "dint", "sh"])
def test_new_parameters_match_finite_differences(group, x64):
    params = {"lpos": jnp.asarray([[1.0, 2.0, 3.0], [-2.0, 0.5, 2.5]]), "lint": jnp.asarray([[2.0, 2, 2], [1, 1.5, 2]]),
              "att": jnp.asarray([[0.2, 0.3, 0.4], [0.0, 0.1, 1.0]]), "ddir": jnp.asarray([[0.3, 0.5, 0.8]]),
              "dint": jnp.asarray([[0.6, 0.5, 0.4]]), "sh": jnp.asarray(SH * 0.3)}
    assert_gradient_matches(_shade_loss, params, group, seed=3)


# ----------------------------------------------------------------------------- encodings
def test_srgb_transfer_values_and_inverse():
    x = np.linspace(0, 1, 1001)
    enc = np.asarray(js.linear_to_srgb(jnp.asarray(x)))
    np.testing.assert_allclose(enc, color.linear_to_srgb_numpy(x), atol=2e-6)
    np.testing.assert_allclose(np.asarray(js.srgb_to_linear(jnp.asarray(enc))), x, atol=2e-6)
    np.testing.assert_allclose(color.srgb_to_linear_numpy(color.linear_to_srgb_numpy(x)), x, atol=1e-12)
    # the standard's anchor values: linear 0.5 is 188/255 (0.7354), 0.18 (mid grey) is 118/255 (0.4614)
    np.testing.assert_allclose(color.linear_to_srgb_numpy([0.0, 0.18, 0.5, 1.0]), [0.0, 0.46135, 0.73536, 1.0],
                               atol=1e-4)
    a, b = color.linear_to_srgb_numpy([0.0031308 - 1e-9, 0.0031308 + 1e-9])
    assert abs(a - b) < 1e-6  # continuous at the segment boundary


def test_srgb_gradients_are_finite_at_zero_and_one(nan_checks):
    for fn in (js.linear_to_srgb, js.srgb_to_linear):
        g = jax.vmap(jax.grad(fn))(jnp.asarray([0.0, 1e-12, 0.0031308, 0.04045, 0.5, 1.0]))
        assert np.all(np.isfinite(np.asarray(g))) and np.all(np.asarray(g) >= 0)


def test_render_encoding_srgb_encodes_the_linear_image():
    sc = js.default_scene((16, 16))
    lin = np.asarray(js.render(sc))
    srgb = np.asarray(js.render(sc, encoding="srgb"))
    np.testing.assert_allclose(srgb, color.linear_to_srgb_numpy(lin), atol=2e-6)
    with pytest.raises(js.OptionError, match="unknown encoding 'gamma'"):
        js.render(sc, encoding="gamma")


# ----------------------------------------------------------------------------- effects on demand
def test_absent_light_kinds_are_not_traced():
    """No falloff: no distance and no division; no environment: no spherical harmonics; no point lights:
    the light positions are not read. Each kind, when present, adds its operations."""
    from test_effects import _hard, _leaf_used, primitive_counts

    sc = js.default_scene((16, 16))
    plain = _hard(("diffuse",), scene=sc)[0]
    att = _hard(("diffuse",), scene=sc.replace(lights=sc.lights.replace(attenuation="inverse_square")))[0]
    env = _hard(("diffuse",), scene=sc.replace(environment=js.Environment.constant(0.2)))[0]
    assert primitive_counts(att)["div"] > primitive_counts(plain)["div"]
    assert primitive_counts(env)["dot_general"] > primitive_counts(plain)["dot_general"]  # the SH contraction
    sun = sc.replace(lights=js.PointLights.empty(), directional=js.DirectionalLights([[0.0, 1.0, 0.0]], 1.0))
    _, used = _hard(("diffuse",), scene=sun)
    assert not _leaf_used(used, sun, lambda s: s.lights.positions)
    assert _leaf_used(used, sun, lambda s: s.directional.directions)


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("make, match", [
    (lambda: js.DirectionalLights([[0.0, 0.0, 0.0]], [[1.0, 1.0, 1.0]]), r"directions\[0\] is the zero vector"),
    (lambda: js.PointLights([[0.0, 0.0, 1.0]], 1.0, attenuation=(0.0, -1.0, 1.0)), "non-negative"),
    (lambda: js.PointLights([[0.0, 0.0, 1.0]], 1.0, attenuation=(0.0, 0.0, 0.0)), "all three coefficients zero"),
    (lambda: js.PointLights([[0.0, 0.0, 1.0]], 1.0, attenuation="quadratic"), "unknown falloff 'quadratic'"),
    (lambda: js.PointLights([[0.0, 0.0, 1.0]], 1.0, attenuation=[[1.0, 0.0]]), r"attenuation must be"),
    (lambda: js.Environment(np.zeros((4, 3))), r"Environment.sh must have shape \[9, 3\]"),
    (lambda: js.Scene(mesh=js.default_scene((4, 4)).mesh, camera=js.default_scene((4, 4)).camera,
                      environment=np.zeros((9, 3))), "Scene.environment must be a jaxshade.Environment"),
])
def test_bad_light_input_is_named(make, match):
    with pytest.raises(js.SceneError, match=match):
        make()


def test_negative_directional_intensity_is_rejected_before_rendering():
    sc = js.default_scene((8, 8)).replace(directional=js.DirectionalLights([[0.0, 1.0, 0.0]], [[-1.0, 0.0, 0.0]]))
    with pytest.raises(js.SceneError, match="DirectionalLights.intensities must be non-negative"):
        js.render(sc)

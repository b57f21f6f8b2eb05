"""The coated diffuse lobe (``Material(coating=jaxshade.Coating(ior, roughness))``, a plastic).

* The factor ``f(cos)`` against the NumPy reference (Fresnel's equations through Snell's law), its anchors
  (1 at normal incidence, 0 at grazing for a smooth coating), and against Mitsuba's ``roughplastic`` lobe as
  ``benchmarks/photo/coating_fit.py`` measured it (stored here), at the table's alphas and between them.
* Images of the small scenes with point lights under falloff, a directional light and an environment, coated,
  against the reference (whose environment term is a quadrature of the coated lobe), and the coated
  irradiance of an environment alone.
* Gradients (float64, central differences) of the IOR, the roughness, kd and light positions through the
  coating; finite gradients at grazing angles.
* Effects on demand: an uncoated scene traces no coating; two coatings share one compiled program.
* Named errors; the fit's model keeps the scene's coating.
"""
from __future__ import annotations

import conftest as C
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from test_lights import SH, assert_gradient_matches, assert_matches_reference, lit

import jaxshade as js
from jaxshade.lighting import coated_band_weights, fresnel_transmittance

ANGLES = np.array([0, 15, 30, 45, 50, 55, 60, 65, 70, 75, 80, 85])
#: Mitsuba 3.9.1 roughplastic (GGX, IOR 1.5, nonlinear=False): the diffuse lobe over a Lambertian one, lit along
#: the normal, seen at ANGLES, normalized to 1 at 0 degrees (benchmarks/photo/coating_fit.py, 2026-12-24); 0.175
#: and 0.275 lie between the rows of jaxshade.lighting.COATING_FIT
MITSUBA = {
    0.15: [1.0000, 0.9994, 0.9960, 0.9835, 0.9746, 0.9614, 0.9421, 0.9141, 0.8746, 0.8216, 0.7572, 0.6961],
    0.25: [1.0000, 0.9988, 0.9933, 0.9772, 0.9673, 0.9536, 0.9352, 0.9106, 0.8790, 0.8401, 0.7951, 0.7450],
    0.35: [1.0000, 0.9982, 0.9900, 0.9692, 0.9576, 0.9426, 0.9233, 0.8990, 0.8686, 0.8311, 0.7847, 0.7253],
    0.175: [1.0000, 0.9992, 0.9954, 0.9821, 0.9729, 0.9597, 0.9406, 0.9137, 0.8768, 0.8287, 0.7722, 0.7181],
    0.275: [1.0000, 0.9987, 0.9925, 0.9754, 0.9651, 0.9512, 0.9328, 0.9086, 0.8779, 0.8404, 0.7962, 0.7445],
}


def coated(scene, ior=1.5, roughness=0.2):
    return scene.replace(material=scene.material.replace(coating=js.Coating(ior=ior, roughness=roughness)))


# ----------------------------------------------------------------------------- the factor
@pytest.mark.parametrize("ior, roughness", [(1.5, 0.0), (1.33, 0.1), (1.5, 0.25), (2.4, 0.42), (1.7, 0.8)])
def test_factor_matches_the_reference(ior, roughness, x64):
    c = np.linspace(0.0, 1.0, 201)
    got = np.asarray(js.coating_factor(jnp.asarray(c), js.Coating(ior=ior, roughness=roughness)))
    np.testing.assert_allclose(got, ref.coating_reference(c, ior, roughness), rtol=1e-12, atol=1e-12)
    assert abs(got[-1] - 1) < 1e-14  # kd keeps meaning the reflectance at normal incidence
    if roughness == 0:
        assert got[0] < 1e-12  # a smooth interface transmits nothing at grazing incidence
    # cosines out of [0, 1] (a light behind the surface, a rounding error above 1) are clipped
    out = np.asarray(js.coating_factor(jnp.asarray([-0.3, 1.0 + 1e-9]), js.Coating(ior=ior, roughness=roughness)))
    np.testing.assert_allclose(out, [got[0], 1.0], atol=1e-12)


def test_fresnel_transmittance_values(x64):
    """Normal incidence 4 eta / (1 + eta)^2 (0.96 for glass), Brewster's angle (Rp = 0: T = 1 - Rs / 2)."""
    eta = 1.5
    T = lambda c: float(fresnel_transmittance(jnp.asarray(c), eta))  # noqa: E731
    assert abs(T(1.0) - 0.96) < 1e-14
    cb = np.cos(np.arctan(eta))
    ct = np.cos(np.arcsin(np.sin(np.arctan(eta)) / eta))
    rs = (cb - eta * ct) / (cb + eta * ct)
    assert abs(T(cb) - (1 - rs * rs / 2)) < 1e-14


@pytest.mark.parametrize("alpha", sorted(MITSUBA))
def test_factor_matches_mitsuba(alpha):
    """Within 1% of Mitsuba's lobe at 0-85 degrees, at the table's alphas and between them (the exact
    smooth-interface factor is 30-34% off at 85 degrees)."""
    c = jnp.asarray(np.cos(np.radians(ANGLES)), jnp.float32)
    want = np.asarray(MITSUBA[alpha])
    got = np.asarray(js.coating_factor(c, js.Coating(ior=1.5, roughness=alpha)))
    assert np.abs(got - want).max() < 0.01, np.round(got - want, 4)
    smooth = np.asarray(js.coating_factor(c, js.Coating(ior=1.5, roughness=0.0)))
    assert np.abs(smooth - want).max() > 0.25  # the roughness matters: the check can fail


# ----------------------------------------------------------------------------- images against the reference
@pytest.mark.parametrize("name", ["closed_outside", "sphere"])
def test_coated_images_match_the_reference(name, x64):
    sc = coated(lit(C.SMALL_SCENES[name](np.float64)), ior=1.6, roughness=0.27)
    img, same = assert_matches_reference(sc, 1e-4)  # the reference's quadrature sets it
    plain = C.render_small(sc.replace(material=sc.material.replace(coating=None)))[0]
    assert np.abs(plain - img)[same].max() > 0.02


@pytest.mark.parametrize("roughness", [0.0, 0.3])
def test_coated_environment_irradiance(roughness, x64):
    """The band weights of the coated lobe give the quadrature's irradiance of a band-limited environment."""
    coat = js.Coating(ior=1.5, roughness=roughness)
    normals = ref.sphere_directions(100)
    E = np.asarray(js.environment.sh_irradiance(jnp.asarray(SH), *jnp.asarray(normals).T,
                                                coated_band_weights(coat, jnp.float64)))
    want = ref.irradiance_by_integration(SH, normals, samples=80000,
                                         lobe=lambda c: ref.coating_reference(c, 1.5, roughness))
    np.testing.assert_allclose(E, want, atol=3e-4)


# ----------------------------------------------------------------------------- gradients
def _coated_loss(params, P, N, W):
    lights = js.PointLights(params["lpos"], jnp.asarray([[2.0, 2, 2], [1, 1.5, 2]]),
                            attenuation=jnp.asarray([[0.2, 0.3, 0.4], [0.0, 0.1, 1.0]]))
    sun = js.DirectionalLights(jnp.asarray([[0.3, 0.5, 0.8]]), jnp.asarray([[0.6, 0.5, 0.4]]))
    mat = js.Material(ka=0.1, kd=params["kd"], ks=0.4, n=9.0,
                      coating=js.Coating(ior=params["ior"], roughness=params["rough"]))
    f = js.light_factors(P, N, jnp.asarray([0.3, 0.4, 4.0]), lights, mat, 0.2, directional=sun,
                         environment=js.Environment(jnp.asarray(SH * 0.3)))
    return sum(jnp.sum(f[t] * W) for t in ("ambient", "diffuse", "specular"))


@pytest.mark.parametrize("group", ["ior", "rough", "kd", "lpos"])
def test_coating_gradients_match_finite_differences(group, x64):
    """As test_lights.test_new_parameters_match_finite_differences, through the coating (roughness 0.23: between
    the table's rows, where the factor is smooth in it)."""
    params = {"ior": jnp.asarray(1.5), "rough": jnp.asarray(0.23), "kd": jnp.asarray([0.6, 0.5, 0.4]),
              "lpos": jnp.asarray([[1.0, 2.0, 3.0], [-2.0, 0.5, 2.5]])}
    assert_gradient_matches(_coated_loss, params, group, seed=5)


def test_grazing_angles_have_finite_gradients(nan_checks):
    """A smooth coating lit and seen exactly at grazing incidence (cos = 0, where sqrt' would be infinite),
    and at cos 1e-12: values and gradients of the IOR, the light position and the normals are finite."""
    P = jnp.zeros((3, 3))
    N = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 1e-12, 1.0], [0.0, 0.0, 0.0]])

    def loss(ior, pos, N):
        mat = js.Material(coating=js.Coating(ior=ior, roughness=0.0))
        f = js.light_factors(P, N, jnp.asarray([3.0, 0.0, 0.0]), js.PointLights(pos, jnp.ones((1, 3))), mat, 0.1,
                             environment=js.Environment.constant(0.3))
        return sum(jnp.sum(v) for v in f.values())

    args = (jnp.asarray(1.5), jnp.asarray([[0.0, 3.0, 0.0]]), N)
    assert np.isfinite(float(loss(*args)))
    g = jax.grad(loss, argnums=(0, 1, 2))(*args)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# ----------------------------------------------------------------------------- effects on demand
def test_uncoated_scene_traces_no_coating():
    """A coating adds its factor's square roots (one for the way in, one for the way out) and its table's
    lookups (a search: the only scans of the diffuse program) and reads its leaves; without one, none of it
    is traced."""
    from test_effects import _hard, _leaf_used, primitive_counts

    sc = js.default_scene((16, 16))
    plain = primitive_counts(_hard(("diffuse",), scene=sc)[0])
    coat = coated(sc)
    jaxpr, used = _hard(("diffuse",), scene=coat)
    with_coat = primitive_counts(jaxpr)
    assert with_coat["sqrt"] >= plain["sqrt"] + 2, (plain["sqrt"], with_coat["sqrt"])
    assert plain["scan"] == 0 < with_coat["scan"]
    assert _leaf_used(used, coat, lambda s: s.material.coating.ior)
    assert _leaf_used(used, coat, lambda s: s.material.coating.roughness)
    # no diffuse term asked for: the coating is not traced either
    assert not _leaf_used(_hard(("specular",), scene=coat)[1], coat, lambda s: s.material.coating.ior)


def assert_one_program(first, second):
    """Two scenes that differ in leaves only render through one compiled program, to different images."""
    shade = jax.jit(lambda s: js.render(s))
    a = shade(first)
    size = shade._cache_size()
    b = shade(second)
    assert shade._cache_size() == size == 1
    assert np.abs(np.asarray(a) - np.asarray(b)).max() > 1e-3


def test_two_coatings_share_one_program():
    sc = js.default_scene((16, 16))
    assert_one_program(coated(sc, 1.5, 0.2), coated(sc, 1.7, 0.3))


# ----------------------------------------------------------------------------- errors, fitting
@pytest.mark.parametrize("kw, match", [
    (dict(ior=1.0), r"Coating.ior must be finite and > 1"), (dict(ior=0.7), r"Coating.ior must be finite and > 1"),
    (dict(ior=float("nan")), r"Coating.ior must be finite"), (dict(ior=float("inf")), r"Coating.ior must be finite"),
    (dict(roughness=-0.1), r"Coating.roughness must be a GGX alpha in \[0, 1\]"),
    (dict(roughness=1.5), r"Coating.roughness must be a GGX alpha"),
    (dict(roughness=float("nan")), r"Coating.roughness must be a GGX alpha"),
    (dict(ior=[1.5, 1.5]), r"Coating.ior must be a scalar"),
])
def test_bad_coating_is_named(kw, match):
    with pytest.raises(js.SceneError, match=match):
        js.Coating(**kw)


def test_material_coating_must_be_a_coating():
    with pytest.raises(js.SceneError, match="Material.coating must be a jaxshade.Coating or None, got float"):
        js.Material(coating=1.5)


def test_fit_model_keeps_the_coating():
    """A fit holds the scene's coating: its model (fitting.params.assemble) renders the coated scene."""
    from fitting import params as FP

    sc = coated(js.default_scene((16, 16)), 1.6, 0.3)
    spec, values = FP.make_spec(sc, ["kd", "light_positions"])
    mat, lights, amb = FP.assemble({}, values)
    assert float(mat.coating.ior) == pytest.approx(1.6) and float(mat.coating.roughness) == pytest.approx(0.3)
    again = np.asarray(js.render(sc.replace(material=mat, lights=lights, ambient=amb)))
    np.testing.assert_array_equal(again, np.asarray(js.render(sc)))
    assert "coating_ior" not in FP.make_spec(js.default_scene((16, 16)), ["kd"])[1]


def test_a_batch_is_all_coated_or_none():
    sc = js.default_scene((8, 8))
    both = js.pad_scenes([coated(sc, 1.5, 0.1), coated(sc, 1.6, 0.3)])
    assert float(both[1].material.coating.ior) == pytest.approx(1.6)  # kept through the padding
    imgs = np.asarray(js.render_scenes([coated(sc, 1.5, 0.1), coated(sc, 1.6, 0.3)]))
    np.testing.assert_allclose(imgs[1], np.asarray(js.render(coated(sc, 1.6, 0.3))), atol=1e-6)
    with pytest.raises(js.SceneError, match="must all have a Material.coating or none"):
        js.pad_scenes([sc, coated(sc)])

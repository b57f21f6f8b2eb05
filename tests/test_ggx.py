"""The coating's GGX highlight (``Material(specular="ggx", coating=jaxshade.Coating(ior, roughness))``).

* The lobe against the NumPy reference (``reference.ggx_reference``: D and Smith's G1 in the tan^2 form, the
  Fresnel reflectance by Snell's law) at random directions, grazing and below-horizon ones included, and against
  Mitsuba's ``roughplastic`` specular part as ``benchmarks/photo/specular_fit.py`` measured it (stored here).
* The environment's reflection transfer (:func:`jaxshade.lighting.ggx_reflection_transfer`, a 64-sample
  quadrature) against a dense quadrature of the reference lobe, over roughness and view angles, grazing ones
  included.
* Images of the small scenes (point lights under falloff, a directional light, an environment, reflected by the
  lobe) against the reference.
* Gradients (float64, central differences) of the roughness, the IOR, the light positions, kd and ks; finite
  values and gradients at n.l = 0, n.v = 0, opposite light and eye, a zero normal and roughness 0.
* Effects on demand: a Phong material traces no GGX lobe and a GGX one no Phong power; only a GGX material's
  highlight reads the environment; two roughness values share one compiled program.
* Named errors; the fit's model keeps the lobe.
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

#: (eye angle, light angle, azimuth from the eye's plane) in degrees: the mirror side, across, back to the light
PAIRS = ((30, 20, 180), (30, 45, 180), (60, 60, 180), (60, 60, 90), (75, 45, 0), (85, 75, 180), (0, 45, 90),
         (60, 85, 135))
#: Mitsuba 3.9.1 roughplastic (GGX, IOR 1.5, nonlinear=False, diffuse 0, specular 1): pi bsdf.eval at PAIRS
#: (benchmarks/photo/specular_fit.py, 2026-12-24)
MITSUBA = {
    0.15: [0.29394, 0.18572, 1.9162, 0.0013003, 0.001412, 17.445, 0.0082323, 0.0020118],
    0.25: [0.15016, 0.12677, 0.65303, 0.0032464, 0.0034295, 6.0141, 0.015568, 0.0038279],
    0.35: [0.08492, 0.079471, 0.30916, 0.0054755, 0.0057072, 2.4097, 0.019063, 0.0052723],
}


def _direction(theta, phi):
    t, p = np.radians(theta), np.radians(phi)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def _cosines(L, V, N):
    H = ref._normalize(L + V)
    return [jnp.asarray(np.sum(a * b, axis=-1)) for a, b in ((N, L), (N, V), (N, H), (V, H))]


def ggx(scene, ior=1.5, roughness=0.25, ks=1.0):
    return scene.replace(material=scene.material.replace(coating=js.Coating(ior=ior, roughness=roughness),
                                                         specular="ggx", ks=ks))


# ----------------------------------------------------------------------------- the lobe
@pytest.mark.parametrize("ior, roughness", [(1.5, 0.15), (1.33, 0.05), (1.5, 0.35), (2.4, 0.6), (1.7, 1.0)])
def test_lobe_matches_the_reference(ior, roughness, x64):
    rng = np.random.default_rng(3)
    L, V = (ref._normalize(rng.normal(size=(2000, 3)) + [0, 0, 0.8]) for _ in range(2))
    N = np.tile([0.0, 0.0, 1.0], (2000, 1))
    L[:20, 2], V[20:40, 2] = 0.0, 0.0  # exactly at the horizon
    L, V = ref._normalize(L), ref._normalize(V)
    got = np.asarray(js.ggx_specular(*_cosines(L, V, N), js.Coating(ior=ior, roughness=roughness)))
    want = ref.ggx_reference(L, V, N, roughness, ior)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-14)
    assert np.all(got[:40] == 0) and np.all(got[(L[:, 2] <= 0) | (V[:, 2] <= 0)] == 0)  # nothing below either
    assert got.max() > 0.05  # the lobe is there: the check can fail


@pytest.mark.parametrize("alpha", sorted(MITSUBA))
def test_lobe_matches_mitsuba(alpha):
    """Within 1% of Mitsuba's roughplastic specular part (measured: 0.13%, Mitsuba's outside medium being air of
    index 1.000277) at the peak, at grazing angles and in the tail away from the mirror direction."""
    V = np.array([_direction(t, 0) for t, _, _ in PAIRS])
    L = np.array([_direction(t, p) for _, t, p in PAIRS])
    N = np.tile([0.0, 0.0, 1.0], (len(PAIRS), 1))
    cos = [c.astype(jnp.float32) for c in _cosines(L, V, N)]
    got = np.asarray(js.ggx_specular(*cos, js.Coating(ior=1.5, roughness=alpha)), np.float64)
    want = np.asarray(MITSUBA[alpha])
    assert np.abs(got / want - 1).max() < 0.01, np.round(got / want - 1, 4)
    other = np.asarray(js.ggx_specular(*cos, js.Coating(ior=1.5, roughness=alpha + 0.05)), np.float64)
    assert np.abs(other / want - 1).max() > 0.1  # the roughness matters: the check can fail


# ----------------------------------------------------------------------------- the environment's reflection
def _transfer_by_quadrature(n, v, alpha, ior, samples=400000):
    """float [9]: int Y_k(w) g(w) / pi dw of the reference lobe, on equal-area directions."""
    w = ref.sphere_directions(samples)
    g = ref.ggx_reference(w, np.broadcast_to(v, w.shape), np.broadcast_to(n, w.shape), alpha, ior)
    return ref.sh_basis_reference(w).T @ g * (4 / samples)


@pytest.mark.parametrize("alpha", [0.05, 0.15, 0.25, 0.35, 0.5])
def test_reflection_transfer_matches_quadrature(alpha, x64):
    """The 64-sample transfer against a dense quadrature at view angles 0-85 degrees (a tilted normal): band 0
    within 1.5%, every coefficient within 3.5% of band 0's (measured: 1.2% and 3.2% at worst); with 512 samples
    within 0.5% and 1%, so the error is the quadrature's, not the formula's."""
    n = ref._normalize(np.array([0.2, -0.3, 0.9]))
    tangent = ref._normalize(np.cross(n, [1.0, 0.0, 0.0]))
    coat = js.Coating(ior=1.45, roughness=alpha)
    for theta in (0, 30, 60, 75, 85):
        t = np.radians(theta)
        v = np.cos(t) * n + np.sin(t) * tangent
        want = _transfer_by_quadrature(n, v, alpha, 1.45)
        for samples, band0, worst in ((64, 0.015, 0.035), (512, 0.005, 0.01)):
            got = np.asarray(js.ggx_reflection_transfer(jnp.asarray(n)[None], jnp.asarray(v)[None], coat,
                                                        samples=samples))[0]
            assert abs(got[0] / want[0] - 1) < band0, (theta, samples, got[0] / want[0] - 1)
            assert np.abs(got - want).max() < worst * want[0], (theta, samples, np.abs(got - want).max() / want[0])
    assert want[0] > 0.02  # the lobe reflects something: the check can fail


def test_reflection_transfer_is_finite_at_the_limits(nan_checks):
    """The view along the normal (no azimuth), at the horizon and below it, and a zero normal: finite values and
    gradients of the roughness, the IOR and the normals; nothing reflected from below the horizon or with a zero
    normal."""
    N = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 0.0]])
    V = jnp.asarray([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.6, 0.0, -0.8], [0.0, 0.6, -0.8], [0.0, 0.0, 1.0]])

    def total(rough, ior, N):
        return jnp.sum(js.ggx_reflection_transfer(N, V, js.Coating(ior=ior, roughness=rough)) ** 2)

    for rough in (0.0, 0.3):
        S = np.asarray(js.ggx_reflection_transfer(N, V, js.Coating(ior=1.5, roughness=rough)))
        assert np.all(np.isfinite(S)) and S[0, 0] > 0 and S[3, 0] > 0
        assert np.all(S[[1, 2, 4]] == 0)
        g = jax.grad(total, argnums=(0, 1, 2))(jnp.asarray(rough), jnp.asarray(1.5), N)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# ----------------------------------------------------------------------------- images against the reference
@pytest.mark.parametrize("name", ["closed_outside", "sphere"])
def test_ggx_images_match_the_reference(name, x64):
    """Within 3e-4: the environment's reflection (its 64-sample quadrature, up to 1.2% of a reflection of 0.01
    to 0.03 here) sets it; the reflection itself is over 10x that."""
    sc = ggx(lit(C.SMALL_SCENES[name](np.float64)), ior=1.6, roughness=0.27, ks=0.8)
    img, same = assert_matches_reference(sc, 3e-4)
    phong = C.render_small(sc.replace(material=sc.material.replace(specular="phong")))[0]
    assert np.abs(phong - img)[same].max() > 5e-3  # the lobes differ (bright pixels clip)
    only = lambda s: C.render_small(s, terms=("specular",))[0]  # noqa: E731
    assert np.abs(only(sc) - only(sc.replace(environment=None)))[same].max() > 3e-3  # the reflection is there


# ----------------------------------------------------------------------------- gradients
def _ggx_loss(params, P, N, W):
    lights = js.PointLights(params["lpos"], jnp.asarray([[2.0, 2, 2], [1, 1.5, 2]]),
                            attenuation=jnp.asarray([[0.2, 0.3, 0.4], [0.0, 0.1, 1.0]]))
    sun = js.DirectionalLights(jnp.asarray([[0.3, 0.5, 0.8]]), jnp.asarray([[0.6, 0.5, 0.4]]))
    mat = js.Material(ka=0.1, kd=params["kd"], ks=params["ks"], n=9.0, specular="ggx",
                      coating=js.Coating(ior=params["ior"], roughness=params["rough"]))
    f = js.light_factors(P, N, jnp.asarray([0.3, 0.4, 4.0]), lights, mat, 0.2, directional=sun,
                         environment=js.Environment(jnp.asarray(SH * 0.3)))
    return sum(jnp.sum(f[t] * W) for t in ("ambient", "diffuse", "specular"))


@pytest.mark.parametrize("group", ["rough", "ior", "lpos", "kd", "ks"])
def test_ggx_gradients_match_finite_differences(group, x64):
    params = {"ior": jnp.asarray(1.5), "rough": jnp.asarray(0.23), "kd": jnp.asarray([0.6, 0.5, 0.4]),
              "ks": jnp.asarray([0.9, 1.0, 0.8]), "lpos": jnp.asarray([[1.0, 2.0, 3.0], [-2.0, 0.5, 2.5]])}
    assert_gradient_matches(_ggx_loss, params, group, seed=7)


def test_degenerate_angles_have_finite_gradients(nan_checks):
    """Light at the horizon (n.l = 0), eye at the horizon (n.v = 0), light straight opposite the eye (L + V = 0),
    a grazing 1e-12 cosine and a zero normal, at roughness 0 (floored) and 0.3: values and gradients of the
    roughness, the IOR, the light position and the normals are finite."""
    P = jnp.zeros((5, 3))
    N = jnp.asarray([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1e-12, 1.0], [0.0, 0.0, 0.0]])

    def loss(rough, ior, pos, N):
        mat = js.Material(coating=js.Coating(ior=ior, roughness=rough), specular="ggx")
        f = js.light_factors(P, N, jnp.asarray([0.0, -3.0, 0.0]), js.PointLights(pos, jnp.ones((1, 3))), mat, 0.1,
                             environment=js.Environment.constant(0.3))
        return sum(jnp.sum(v) for v in f.values())

    for rough in (0.0, 0.3):
        args = (jnp.asarray(rough), jnp.asarray(1.5), jnp.asarray([[0.0, 3.0, 0.0]]), N)
        assert np.isfinite(float(loss(*args)))
        g = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# ----------------------------------------------------------------------------- effects on demand
def test_each_material_traces_only_its_lobe():
    """The highlight of a coated Phong material reads neither coating leaf (no GGX); a GGX one reads both and not
    the Phong exponent, and has no log or exp (no power: the Phong lobe's exp(n log x))."""
    from test_effects import _hard, _leaf_used, primitive_counts

    sc = js.default_scene((16, 16))
    phong = sc.replace(material=sc.material.replace(coating=js.Coating(ior=1.5, roughness=0.2)))
    jaxpr, used = _hard(("specular",), scene=phong)
    assert not _leaf_used(used, phong, lambda s: s.material.coating.roughness)
    assert not _leaf_used(used, phong, lambda s: s.material.coating.ior)
    assert _leaf_used(used, phong, lambda s: s.material.n) and primitive_counts(jaxpr)["log"] > 0
    micro = ggx(sc)
    jaxpr, used = _hard(("specular",), scene=micro)
    assert _leaf_used(used, micro, lambda s: s.material.coating.roughness)
    assert _leaf_used(used, micro, lambda s: s.material.coating.ior)
    assert not _leaf_used(used, micro, lambda s: s.material.n)
    counts = primitive_counts(jaxpr)
    assert counts["log"] == counts["exp"] == 0, counts


def test_only_a_ggx_highlight_reflects_the_environment():
    from test_effects import _hard, _leaf_used

    sc = lit(js.default_scene((16, 16)), falloff=None)
    for scene, reads in ((sc, False), (ggx(sc), True)):
        _, used = _hard(("specular",), scene=scene)
        assert _leaf_used(used, scene, lambda s: s.environment.sh) == reads


def test_two_roughness_values_share_one_program():
    from test_coating import assert_one_program

    sc = js.default_scene((16, 16))
    assert_one_program(ggx(sc, 1.5, 0.2), ggx(sc, 1.5, 0.3))


# ----------------------------------------------------------------------------- errors, fitting, batches
def test_bad_specular_is_named():
    with pytest.raises(js.OptionError, match=r"Material.specular must be one of \('phong', 'ggx'\), got 'blinn'"):
        js.Material(specular="blinn")
    with pytest.raises(js.SceneError, match=r"Material\(specular='ggx'\) needs a coating"):
        js.Material(specular="ggx")


def test_fit_model_keeps_the_lobe():
    """A fit's model (fitting.params.assemble) renders the GGX scene with its lobe, and a Phong one with Phong."""
    from fitting import params as FP

    sc = ggx(js.default_scene((16, 16)), 1.6, 0.3)
    spec, values = FP.make_spec(sc, ["kd", "ks", "light_positions"])
    mat, lights, amb = FP.assemble({}, values)
    assert mat.specular == "ggx" and float(mat.coating.roughness) == pytest.approx(0.3)
    again = np.asarray(js.render(sc.replace(material=mat, lights=lights, ambient=amb)))
    np.testing.assert_array_equal(again, np.asarray(js.render(sc)))
    assert FP.assemble({}, FP.make_spec(js.default_scene((16, 16)), ["kd"])[1])[0].specular == "phong"


def test_deferred_renderer_reflects_the_environment():
    """A fit's renderer (G-buffer, the reflection transfer computed once per sample with its own view's eye)
    draws the render's image in both views and after subsetting; without the environment it draws another."""
    from fitting.objective import make_renderer

    sc = ggx(lit(js.default_scene((24, 24)), falloff=None, directional=False), roughness=0.2)
    cams = [sc.camera, js.Camera.from_fov(eye=np.array([2.5, 1.0, 2.0], np.float32), target=np.zeros(3, np.float32),
                                          up=np.array([0, 1, 0], np.float32), fov_y_degrees=45.0, resolution=(24, 24))]
    r = make_renderer(sc, cams)
    assert r.data.reflection.shape == (r.data.mesh.verts.shape[0], 9)
    for v, cam in enumerate(cams):
        want = np.asarray(js.render(sc.replace(camera=cam)))
        np.testing.assert_allclose(r.render(sc.material, sc.lights, sc.ambient)[v], want, atol=2e-6)
    sub = r.subset(200)
    assert sub.data.reflection.shape[0] == sub.data.mesh.verts.shape[0]
    dark = np.asarray(r.render(sc.material, sc.lights, sc.ambient, {"environment": js.Environment.constant(0.0)})[0])
    assert np.abs(dark - np.asarray(js.render(sc))).max() > 1e-2
    assert make_renderer(sc.replace(material=sc.material.replace(specular="phong"))).data.reflection is None


def test_a_batch_shares_its_lobe():
    sc = js.default_scene((8, 8))
    imgs = np.asarray(js.render_scenes([ggx(sc, 1.5, 0.1), ggx(sc, 1.5, 0.3)]))
    np.testing.assert_allclose(imgs[1], np.asarray(js.render(ggx(sc, 1.5, 0.3))), atol=1e-6)
    coated = sc.replace(material=sc.material.replace(coating=js.Coating(ior=1.5, roughness=0.1)))
    with pytest.raises(js.SceneError, match="must share Material.specular"):
        js.pad_scenes([coated, ggx(sc)])

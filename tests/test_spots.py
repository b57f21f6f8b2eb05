"""Spot lights (``PointLights(..., spot_directions=..., spot_angles=(inner, outer))``).

* The cone factor against the NumPy reference (the angle by arccos), its anchors and hard edge, and against
  Mitsuba's ``spot`` falloff (linear in the angle between ``beam_width`` and ``cutoff_angle``: the same cone,
  another ramp).
* Images of the small scenes lit by spot lights under falloff against the reference; with shadows, a spot
  light's diffuse light is its point light's, shadowed by the same maps, times the cone.
* Gradients (float64, central differences) of the positions, directions and both angles.
* Effects on demand (no spot: no cone traced), named errors, and the fit's model keeps the cones.
"""
from __future__ import annotations

import conftest as C
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from test_lights import assert_gradient_matches, assert_matches_reference

import jaxshade as js

DEG = np.pi / 180


def spots(scene, inner=0.3, outer=0.8, falloff=(0.5, 0.0, 0.02)):
    """The scene's point lights as spots aimed near the mesh's center, their cones' (inner, outer) angles these
    fractions of the angle the mesh's bounding sphere subtends from each light (one row per light), with
    ``falloff`` coefficients (c, l, q) or None."""
    dt = scene.mesh.verts.dtype
    pos = np.asarray(scene.lights.positions, np.float64)
    verts = np.asarray(scene.mesh.verts, np.float64)
    center = verts.mean(0)
    dist = np.linalg.norm(center - pos, axis=1)
    rho = np.arcsin(np.minimum(np.linalg.norm(verts - center, axis=1).max() / dist, 1.0))
    return scene.replace(lights=js.PointLights(
        pos.astype(dt), scene.lights.intensities, attenuation=None if falloff is None else np.asarray(falloff, dt),
        spot_directions=(center - pos + 0.05 * dist[:, None] * [0.3, -0.2, 0.1]).astype(dt),
        spot_angles=np.stack([inner * rho, outer * rho], -1).astype(dt)))


# ----------------------------------------------------------------------------- the cone factor
def test_spot_factor_matches_the_reference(x64):
    inner, outer = 12 * DEG, 40 * DEG
    theta = np.linspace(0, np.pi, 721)
    axis = np.array([0.0, 0.0, -1.0])
    P = np.stack([np.sin(theta), np.zeros_like(theta), -np.cos(theta)], -1)  # from a light at the origin
    got = np.asarray(js.spot_factor(jnp.asarray(np.cos(theta)), inner, outer))
    np.testing.assert_allclose(got, ref.spot_reference(P, np.zeros(3), axis, inner, outer), atol=1e-12)
    assert np.all(got[theta <= inner] == 1) and np.all(got[theta >= outer] == 0)
    assert np.all(np.diff(got) <= 0)  # falls monotonically from the axis
    hard = np.asarray(js.spot_factor(jnp.asarray(np.cos(theta)), outer, outer))
    np.testing.assert_array_equal(hard, ref.spot_reference(P, np.zeros(3), axis, outer, outer))


def test_spot_factor_against_mitsubas_falloff():
    """Mitsuba's ``spot`` ramps linearly in the angle, ``(cutoff - theta) / (cutoff - beam_width)`` (its 3.9.1
    emitter, sampled at 0-31 degrees of a 10-30 degree cone, gives exactly these values): the same
    1 inside and 0 outside; between, the smoothstep of the cosine lies up to 0.16-0.35 above it near the inner
    edge (the more, the narrower the inner cone: the cosine is flat near the axis) and up to 0.02-0.06 below it
    near the outer edge (measured here)."""
    for inner, outer, above, below in ((10, 30, 0.206, 0.045), (0, 20, 0.344, 0.024), (30, 60, 0.152, 0.064)):
        theta = np.linspace(0, 90, 9001) * DEG
        ours = np.asarray(js.spot_factor(jnp.asarray(np.cos(theta)), inner * DEG, outer * DEG), np.float64)
        diff = ours - np.clip((outer * DEG - theta) / ((outer - inner) * DEG), 0, 1)
        assert abs(diff.max() - above) < 0.002 and abs(-diff.min() - below) < 0.002, (inner, outer)
        assert np.all(np.abs(diff[(theta <= inner * DEG) | (theta >= outer * DEG)]) < 1e-6)


# ----------------------------------------------------------------------------- images
@pytest.mark.parametrize("name", ["closed_outside", "sphere"])
def test_spot_images_match_the_reference(name, x64):
    img, same = assert_matches_reference(spots(C.SMALL_SCENES[name](np.float64)), 1e-9)
    wide = C.render_small(spots(C.SMALL_SCENES[name](np.float64), 3.0, 3.0))[0]
    assert np.abs(wide - img)[same].max() > 0.02  # the cone darkens part of the image


def test_spot_shadows_are_the_point_lights(x64):
    """With shadows a spot light's diffuse light is its point light's (the same maps) times the cone."""
    base = C.SMALL_SCENES["sphere"](np.float64)
    base = base.replace(lights=js.PointLights(base.lights.positions[:1], 1.0), shadows=js.Shadows(resolution=32))
    spot = spots(base, falloff=None).replace(lights=spots(base, falloff=None).lights.replace(intensities=1.0))
    rng = np.random.default_rng(0)
    P = jnp.asarray(rng.normal(size=(200, 3)) * 0.6)
    N = jnp.asarray(rng.normal(size=(200, 3)))
    ones = jnp.ones((200, 3))
    shade = lambda s: np.asarray(js.shade_points(s, P, N, ones, terms=("diffuse",)))  # noqa: E731
    l = spot.lights
    cone = ref.spot_reference(np.asarray(P), np.asarray(l.positions[0]), np.asarray(l.spot_directions[0]),
                              *np.asarray(l.spot_angles[0]))
    point = shade(base)
    assert 0.1 < np.mean(point[:, 0] > 0) < 0.9  # some points lit, some shadowed or facing away
    np.testing.assert_allclose(shade(spot), point * cone[:, None], atol=1e-12)
    assert 0 < np.mean((cone > 0) & (cone < 1)) < 1


# ----------------------------------------------------------------------------- gradients
def _spot_loss(params, P, N, W):
    lights = js.PointLights(params["lpos"], jnp.asarray([[2.0, 2, 2], [1, 1.5, 2]]), attenuation="inverse_square",
                            spot_directions=params["dirs"], spot_angles=params["angles"])
    f = js.light_factors(P, N, jnp.asarray([0.3, 0.4, 4.0]), lights, js.Material(ka=0.1, kd=0.6, ks=0.4, n=9.0),
                         0.2)
    return sum(jnp.sum(f[t] * W) for t in ("ambient", "diffuse", "specular"))


@pytest.mark.parametrize("group", ["lpos", "dirs", "angles"])
def test_spot_gradients_match_finite_differences(group, x64):
    """The cones (10-25 and 5-30 degrees) cut through the points, so every parameter moves some of them."""
    lpos = jnp.asarray([[1.0, 2.0, 3.0], [-2.0, 0.5, 2.5]])
    params = {"lpos": lpos, "dirs": -lpos + jnp.asarray([[0.2, -0.1, 0.0], [0.0, 0.3, 0.1]]),
              "angles": jnp.asarray([[10.0, 25.0], [5.0, 30.0]]) * DEG}
    assert_gradient_matches(_spot_loss, params, group, seed=7)


# ----------------------------------------------------------------------------- effects, errors, fitting
def test_no_spot_traces_no_cone():
    from test_effects import _hard, _leaf_used, primitive_counts

    sc = js.default_scene((16, 16))
    spot = spots(sc, falloff=None)
    plain = primitive_counts(_hard(("diffuse",), scene=sc)[0])
    jaxpr, used = _hard(("diffuse",), scene=spot)
    assert plain["cos"] == 0 < primitive_counts(jaxpr)["cos"]
    assert _leaf_used(used, spot, lambda s: s.lights.spot_directions)
    assert _leaf_used(used, spot, lambda s: s.lights.spot_angles)


@pytest.mark.parametrize("kw, match", [
    (dict(spot_directions=[[0.0, 0.0, 0.0]], spot_angles=(0.1, 0.2)), r"spot_directions\[0\] is the zero vector"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]], spot_angles=(0.3, 0.2)),
     r"spot_angles\[0\]: the inner angle 0.3 is larger than the outer angle 0.2"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]], spot_angles=(-0.1, 0.2)), r"cone half-angles in radians"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]], spot_angles=(0.0, 0.0)), r"0 < outer"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]], spot_angles=(0.1, 4.0)), r"<= pi"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]], spot_angles=(0.1, float("nan"))), r"cone half-angles"),
    (dict(spot_directions=[[0.0, float("inf"), 1.0]], spot_angles=(0.1, 0.2)), r"spot_directions contains NaN"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]]), r"spot_directions given without PointLights.spot_angles"),
    (dict(spot_angles=(0.1, 0.2)), r"spot_angles given without PointLights.spot_directions"),
    (dict(spot_directions=[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], spot_angles=(0.1, 0.2)), r"spot_directions must have"),
    (dict(spot_directions=[[0.0, 0.0, 1.0]], spot_angles=[0.1, 0.2, 0.3]), r"spot_angles must be \(inner, outer\)"),
])
def test_bad_spot_is_named(kw, match):
    with pytest.raises(js.SceneError, match=match):
        js.PointLights([[0.0, 0.0, 1.0]], 1.0, **kw)


def test_fit_model_keeps_the_spots():
    from fitting import params as FP

    sc = spots(js.default_scene((16, 16)))
    spec, values = FP.make_spec(sc, ["kd", "light_positions"])
    _, lights, _ = FP.assemble({}, values)
    np.testing.assert_allclose(np.asarray(lights.spot_angles), np.asarray(sc.lights.spot_angles), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lights.spot_directions), np.asarray(sc.lights.spot_directions), rtol=1e-6)


def test_a_batch_refuses_spot_lights():
    sc = js.default_scene((8, 8))
    with pytest.raises(js.SceneError, match=r"scenes\[1\] has spot lights: a batch pads point lights only"):
        js.pad_scenes([sc, spots(sc)])

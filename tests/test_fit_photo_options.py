"""The fit's inputs and free names for images it did not render: masks and alpha, a gain, directional light
directions, the environment's SH coefficients and the point lights' falloff (issue: inverse lighting on
images it did not render).

Small problems (48 x 48, an icosphere of tests/test_fitting.py's families); each fit is checked against the
truth, and each option against what happens without it.
"""
from __future__ import annotations

import numpy as np
import pytest

import fitting
import jaxshade as js
from fitting import params as P
from fitting import problems


def test_direction_chart_round_trip_and_derivatives(x64):
    import jax
    from jax.test_util import check_grads

    from fitting.report import chart_jacobian

    basis = P.view_basis(problems.make_problem(3, family="icosphere", resolution=(8, 8)).truth_scene)
    for s in (np.array([0.3, -0.7]), np.array([0.0, 0.0]), np.array([2.5, 1.0])):
        check_grads(lambda x: P.chart_to_direction(x, jax.numpy.asarray(basis)), (s,), order=2, modes=["rev"],
                    eps=1e-5, atol=1e-6, rtol=1e-6)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d = d[d @ basis[2] > -0.95]
    back = P.chart_to_direction(P.direction_to_chart(d, basis), basis)
    assert isinstance(back, np.ndarray) and back.dtype == np.float64  # NumPy stays NumPy (float64)
    np.testing.assert_allclose(back, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(P.chart_to_direction(np.zeros(2), basis), basis[2], atol=1e-15)
    # 90 degrees off the axis is |s| = 1
    s = P.direction_to_chart(basis[0], basis)
    np.testing.assert_allclose(np.linalg.norm(s), 1.0, atol=1e-12)
    # the report's analytic Jacobian against central differences
    for s in (np.array([0.2, 0.4]), np.array([-1.5, 0.3])):
        num = np.stack([(P.chart_to_direction(s + h, basis) - P.chart_to_direction(s - h, basis)) / 2e-6
                        for h in (np.array([1e-6, 0.0]), np.array([0.0, 1e-6]))], axis=1)
        np.testing.assert_allclose(chart_jacobian(s, basis), num, atol=1e-8)


@pytest.fixture(scope="module")
def sunlit():
    """(truth, target): an icosphere lit by one directional light and a dim non-constant environment."""
    pb = problems.make_problem(3, family="icosphere", resolution=(48, 48), views=1, num_lights=1)
    sc = pb.truth_scene
    env = js.Environment.from_function(lambda w: 0.08 + 0.04 * w[:, 1:2] * np.array([[1.0, 0.9, 0.7]]), samples=4000)
    truth = sc.replace(lights=js.PointLights.empty(np.float32), ambient=0.0, environment=env,
                       directional=js.DirectionalLights(directions=[[0.3, 1.0, 0.6]], intensities=[[0.9, 0.9, 0.9]]))
    return truth, np.asarray(js.render(truth))


def test_directional_light_direction_and_environment_are_recovered(sunlit):
    truth, target = sunlit
    start = truth.replace(directional=js.DirectionalLights(directions=[[0.0, 0.0, 1.0]], intensities=[[0.9] * 3]),
                          environment=js.Environment.constant(0.3), material=js.Material(ka=0.0))
    res = fitting.fit(start, target, free=("kd", "ks", "n", "light_directions", "environment"), steps=60, starts=8,
                      truth=truth)
    rep = res.report
    assert rep.verdict.converged, rep.verdict
    (d,) = rep.directions
    assert d.error_deg < 0.05 and d.identifiable, d
    assert abs(float(res.material.kd) - float(truth.material.kd)) < 1e-3
    # the image determines the environment's irradiance, not all of its 9 coefficients from one view: the
    # report says which combinations it cannot see (near-null directions), and the fitted image is the target
    assert rep.near_null and not rep.identifiable("environment")
    np.testing.assert_allclose(np.asarray(js.render(res.scene)), target, atol=2e-3)
    assert res.scene.directional is not None and res.extra["environment"] is not None


def test_a_masked_background_is_left_out(sunlit):
    """A photograph's background is not the model's: with a mask it is left out of the fit, through masks= or
    the target's alpha channel, and only the mask's pixels count."""
    truth, target = sunlit
    cover = np.asarray(js.render_with_fragments(truth)[1].mask)
    rng = np.random.default_rng(1)
    photo = np.where(cover[..., None], target, rng.uniform(0.2, 0.9, target.shape).astype(np.float32))
    photo[cover & (np.arange(48)[None, :] > 40)] = 0.95  # and a bright wall behind the right edge of the object
    keep = cover & ~(np.arange(48)[None, :] > 40)
    free = ("kd", "light_directions")
    res = fitting.fit(truth, photo, free=free, steps=40, starts=4, masks=keep, truth=truth)
    assert res.report.verdict.converged, res.report.verdict
    assert res.report.directions[0].error_deg < 0.05
    rgba = np.concatenate([photo, keep[..., None].astype(np.float32)], axis=-1)
    res_a = fitting.fit(truth, rgba, free=free, steps=40, starts=4, truth=truth)
    np.testing.assert_allclose(res_a.physical["kd"], res.physical["kd"], rtol=1e-5)
    assert res.report.n_data == 3 * int(keep.sum()) and res.report.excluded == 0  # the mask's pixels, all kept
    # without the mask the wall's pixels are compared: the fit survives only by calling them outliers
    bad = fitting.fit(truth, photo, free=free, steps=40, starts=4, truth=truth, restarts=0)
    assert bad.report.excluded >= int((cover & ~keep).sum()) // 2


def test_gain_recovers_exposure_and_white_balance(sunlit):
    truth, target = sunlit
    wb = np.array([0.8, 0.9, 1.1], np.float32)
    dim = np.clip(target * wb, 0, 1)
    cover = np.asarray(js.render_with_fragments(truth)[1].mask)
    res = fitting.fit(truth, dim, free=("gain",), steps=30, starts=2, masks=cover, truth=truth)
    assert res.report.verdict.converged, res.report.verdict
    np.testing.assert_allclose(np.asarray(res.extra["gain"]), wb, rtol=2e-3)
    # the gain is degenerate with kd when both are free: the report names it
    both = fitting.fit(truth, dim, free=("kd", "gain"), steps=30, starts=2, masks=cover)
    assert any({"kd"} <= {lab for lab, _ in d} for _, d in both.report.near_null) or not both.report.identifiable("kd")


def test_falloff_coefficients_are_free_names():
    pb = problems.make_problem(4, family="icosphere", resolution=(48, 48), views=1, num_lights=1)
    sc = pb.truth_scene
    lights = js.PointLights(positions=sc.lights.positions, intensities=np.asarray(sc.lights.intensities) * 10.0,
                            attenuation=[[1.0, 0.5, 0.8]])
    truth = sc.replace(lights=lights)
    target = np.asarray(js.render(truth))
    start = truth.replace(lights=js.PointLights(positions=sc.lights.positions, intensities=lights.intensities,
                                                attenuation=[[1.0, 0.5, 0.4]]))
    res = fitting.fit(start, target, free=("light_attenuation",), fixed={}, steps=60, starts=2, truth=truth,
                      init="scene")
    assert res.loss < 1e-8
    # one object at one distance sees a small range of distances: (c, l, q) are nearly degenerate, and the
    # report says so rather than claiming them
    assert res.report.near_null


def test_names_the_scene_has_nothing_for_are_named_errors(sunlit):
    truth, target = sunlit
    with pytest.raises(js.OptionError, match="directional lights"):
        fitting.fit(truth.replace(directional=None), target, free=("light_directions",))
    with pytest.raises(js.OptionError, match="environment"):
        fitting.fit(truth.replace(environment=None), target, free=("environment",))
    with pytest.raises(js.OptionError, match="falloff"):
        fitting.fit(truth, target, free=("light_attenuation",))
    with pytest.raises(js.OptionError, match="together with geometry"):
        fitting.fit(truth, target, free=("camera", "light_directions"))
    with pytest.raises(js.SceneError, match="mask 0 has shape"):
        fitting.fit(truth, target, free=("kd",), masks=np.ones((47, 48), bool))
    with pytest.raises(js.SceneError, match="selects no pixel"):
        fitting.fit(truth, target, free=("kd",), masks=np.zeros((48, 48), bool))
    with pytest.raises(js.SceneError, match="2 mask"):
        fitting.fit(truth, target, free=("kd",), masks=np.ones((2, 48, 48), bool))
    with pytest.raises(js.OptionError, match="non-zero direction"):
        fitting.fit(truth, target, free=("kd",), fixed={"light_directions": [[0.0, 0.0, 0.0]]})

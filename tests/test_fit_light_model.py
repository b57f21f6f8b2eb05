"""Fits keep the scene's light transport: point-light falloff, directional lights and the environment.

A scene with inverse-square point lights, a directional light or an SH environment is fitted with that model
(held fixed: the free names are the classic ones); the classic model on the same targets is wrong, and its
verdict says so. Small problems (48 x 48, one light) on the shapes of tests/test_fitting.py.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import fitting
import jaxshade as js
from fitting import problems

FREE = ("kd", "ks", "n", "light_positions")


@pytest.fixture(scope="module")
def physical():
    """(truth scene, its target): an icosphere problem's light with inverse-square falloff (20x brighter, so
    that it lights the object as before), a dim directional light and a dim constant environment."""
    pb = problems.make_problem(3, family="icosphere", resolution=(48, 48), views=1, num_lights=1)
    sc = pb.truth_scene
    lights = js.PointLights(positions=sc.lights.positions, intensities=np.asarray(sc.lights.intensities) * 20.0,
                            attenuation="inverse_square")
    truth = sc.replace(lights=lights,
                       directional=js.DirectionalLights(directions=[[0.3, 1.0, 0.2]], intensities=[[0.2, 0.2, 0.2]]),
                       environment=js.Environment.constant([0.05, 0.05, 0.05]))
    return truth, np.asarray(js.render(truth))


def _light_error(res, truth) -> float:
    center = np.asarray(fitting.params.object_frame(truth).center, np.float64)
    true = np.asarray(truth.lights.positions, np.float64)
    return float(np.linalg.norm(np.asarray(res.lights.positions, np.float64) - true) / np.linalg.norm(true - center))


def test_the_matching_model_recovers_material_and_light_through_falloff(physical):
    truth, target = physical
    start = truth.replace(material=js.Material(ka=truth.material.ka, kd=0.5, ks=0.5, n=10.0))
    res = fitting.fit(start, target, free=FREE, steps=60, starts=8)
    assert res.report.verdict.converged, res.report.verdict
    assert abs(float(res.material.kd) - float(truth.material.kd)) < 1e-3 * float(truth.material.kd)
    assert _light_error(res, truth) < 1e-3
    # the result keeps the scene's light model: its images are the target's
    assert res.lights.attenuation is not None and res.scene.directional is not None
    np.testing.assert_allclose(np.asarray(js.render(res.scene)), target, atol=2e-3)


def test_the_classic_model_on_a_falloff_target_is_wrong_and_says_so(physical):
    truth, target = physical
    classic = js.PointLights(positions=truth.lights.positions, intensities=truth.lights.intensities)
    res = fitting.fit(truth.replace(lights=classic), target, free=FREE, steps=60, starts=8)
    assert res.lights.attenuation is None
    assert not res.report.verdict.converged and not any(e.identifiable for e in res.report.estimates)


@pytest.mark.slow
def test_a_camera_fit_renders_with_the_scenes_light_model(physical):
    truth, target = physical
    cam = truth.camera
    moved = dataclasses.replace(cam, eye=(np.asarray(cam.eye, np.float64) * 1.02).astype(np.float32))
    res = fitting.fit(truth.replace(camera=moved), target, free=("camera",), steps=40, refine=6, restarts=0)
    assert res.camera_errors(cam)[0] < 2e-3, res.camera_errors(cam)

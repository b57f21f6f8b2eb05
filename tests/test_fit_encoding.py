"""Fitting targets in the encoding real images come in: 8-bit sRGB values.

The model shades in linear radiance and is sRGB-encoded before it meets the target (``encoding="srgb"``),
so the 8-bit rounding stays uniform noise of the targets' own values and the verdict's noise model holds.
Taking sRGB values as linear radiance (the default, ``encoding="linear"``) is a model mismatch, and the fit
says so.
"""
from __future__ import annotations

import numpy as np
import pytest

import fitting
import jaxshade as js
from fitting import problems
from jaxshade import color

FAST = dict(steps=60, starts=8, keep=8, progress=False)


@pytest.fixture(scope="module")
def srgb_problem():
    pb = problems.make_problem(1, family="icosphere", resolution=(32, 32), views=2, num_lights=1)
    eight_bit = [np.round(color.linear_to_srgb_numpy(t) * 255) / 255 for t in pb.targets]
    return pb, eight_bit


def test_srgb_targets_are_recovered_with_the_srgb_encoding(srgb_problem):
    pb, targets = srgb_problem
    res = fitting.fit(pb.scene, targets, cameras=pb.cameras, truth=pb, encoding="srgb", **FAST)
    rep = res.report
    assert rep.verdict.converged, rep.verdict
    # measured 2e-4 - 5e-4 (8-bit rounding is the only noise): a tenfold margin
    assert max(e.rel_error for e in rep.estimates) < 5e-3, [(e.label, e.rel_error) for e in rep.estimates]
    assert rep.lights[0].rel_error < 5e-3
    # the residual is the 8-bit rounding: uniform on [-1/510, 1/510], RMS 1/(255 sqrt 12)
    assert np.sqrt(res.loss) < 2.0 / (255 * np.sqrt(12))
    # the fitted model, rendered and encoded, reproduces the targets
    img = np.asarray(js.render(res.scene.replace(camera=pb.cameras[0]), encoding="srgb"))
    assert np.abs(img - targets[0]).max() < 1.5 / 255


def test_srgb_targets_taken_as_linear_are_not_called_converged(srgb_problem):
    pb, targets = srgb_problem
    res = fitting.fit(pb.scene, targets, cameras=pb.cameras, truth=pb, **FAST, restarts=0)
    good = fitting.fit(pb.scene, targets, cameras=pb.cameras, truth=pb, encoding="srgb", **FAST, restarts=0)
    assert res.loss > 10 * good.loss
    assert not res.report.verdict.converged
    # and the answer is wrong (measured: ka 4x, kd 56% and the light 53% of its distance off)
    assert max(e.rel_error for e in res.report.estimates) > 0.1


def test_bad_encoding_is_named():
    pb = problems.make_problem(1, family="icosphere", resolution=(16, 16), views=1, num_lights=1)
    with pytest.raises(js.OptionError, match="unknown encoding 'sRGB'"):
        fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, encoding="sRGB", **FAST)
    with pytest.raises(js.OptionError, match="unknown encoding 'sRGB'"):
        fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, free=("camera",), encoding="sRGB")
    with pytest.raises(js.OptionError, match="geometry fits .* take linear targets"):
        fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, free=("camera",), encoding="srgb")

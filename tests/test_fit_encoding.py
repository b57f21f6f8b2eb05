"""Fitting targets in the encoding real images come in: 8-bit sRGB values.

The model shades in linear radiance and is sRGB-encoded before it meets the target (``encoding="srgb"``),
so the 8-bit rounding stays uniform noise of the targets' own values and the verdict's noise model holds; each
pixel is weighted by the inverse of its noise (rounding plus a radiance noise the encoding stretches in the dark,
``weighting="noise"``, the default).
Taking sRGB values as linear radiance (``encoding="linear"``; the default for float arrays) is a model mismatch,
and the fit says so. uint8 and uint16 arrays are sRGB by default (``encoding="auto"``).
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import fitting
import jaxshade as js
from fitting import objective, problems, report, solve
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


def test_integer_targets_default_to_srgb(srgb_problem):
    """encoding="auto" (the default): uint8 and uint16 arrays are sRGB, as 8-bit PNG/JPEG and 16-bit PNG files
    load; the default fit of a uint8 target is the sRGB fit, float arrays stay linear."""
    pb, targets = srgb_problem
    u8 = [np.round(t * 255).astype(np.uint8) for t in targets]
    u16 = [np.round(color.linear_to_srgb_numpy(t) * 65535).astype(np.uint16) for t in pb.targets]
    assert objective.target_encoding(u8) == "srgb" and objective.target_encoding(u16[0]) == "srgb"
    assert objective.target_encoding(targets) == "linear" and objective.target_encoding(np.stack(targets)) == "linear"
    assert objective.target_encoding(u8, "linear") == "linear"  # told otherwise
    for tg, enc in ((u8, "srgb"), (u16, "srgb"), (targets, "linear")):
        static = solve.prepare(pb.scene, tg, cameras=pb.cameras)[0]
        assert static.config.encoding == enc
    # uint16 values come in at 1/65535 steps, not as the 8-bit rounding
    imgs = objective.check_targets(u16, pb.cameras)
    np.testing.assert_allclose(imgs[0], color.linear_to_srgb_numpy(pb.targets[0]), atol=0.6 / 65535)
    res = fitting.fit(pb.scene, u8, cameras=pb.cameras, truth=pb, restarts=0, **FAST)
    good = fitting.fit(pb.scene, targets, cameras=pb.cameras, truth=pb, encoding="srgb", restarts=0, **FAST)
    assert res.renderer.config.encoding == "srgb" and res.report.verdict.converged
    assert res.loss == pytest.approx(good.loss, rel=1e-6)
    assert max(e.rel_error for e in res.report.estimates) < 5e-3


def test_auto_encoding_refuses_mixed_targets():
    pb = problems.make_problem(1, family="icosphere", resolution=(16, 16), views=2, num_lights=1)
    mixed = [np.round(pb.targets[0] * 255).astype(np.uint8), pb.targets[1]]
    with pytest.raises(js.OptionError, match="mix integer images .* and float images"):
        fitting.fit(pb.scene, mixed, cameras=pb.cameras, **FAST)
    with pytest.raises(js.OptionError, match="unknown encoding 'sRGB'"):
        objective.target_encoding(pb.targets, "sRGB")
    with pytest.raises(js.SceneError, match="integer dtype int16"):
        objective.check_targets([t.astype(np.int16) for t in pb.targets], pb.cameras)


def test_truth_report_takes_the_targets_encoding(srgb_problem):
    """solve.truth_report reads its targets as fit does: 8-bit linear values (an OpenGL framebuffer without sRGB)
    are linear when told so, and their residuals at the truth are the rounding; read as sRGB (the uint8 default)
    they are not."""
    pb, _ = srgb_problem
    u8 = [np.round(np.clip(t, 0, 1) * 255).astype(np.uint8) for t in pb.targets]
    linear = solve.truth_report(pb.scene, u8, pb, cameras=pb.cameras, encoding="linear")
    auto = solve.truth_report(pb.scene, u8, pb, cameras=pb.cameras)
    assert linear.sigma < 1.5 / (255 * np.sqrt(12)) < 10 * linear.sigma < auto.sigma


def _ramp(sigma_r: float, seed: int = 0, size: int = 96):
    """An 8-bit sRGB image of a smooth linear ramp (0.02 to 0.72, three tints) with Gaussian radiance noise
    ``sigma_r`` added before the encoding, as a camera's shot noise or a path tracer's sampling noise is."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / (size - 1)
    lin = (0.02 + 0.7 * (0.5 * x + 0.5 * y ** 2))[..., None] * np.array([1.0, 0.8, 0.6])
    code = np.round(color.linear_to_srgb_numpy(lin + sigma_r * rng.normal(size=lin.shape)) * 255) / 255
    return code, np.ones((size, size), bool)


@pytest.mark.parametrize("sigma_r", [0.002, 0.005, 0.02])
def test_radiance_noise_is_read_through_the_encoding(sigma_r):
    """The noise model of an sRGB pixel (rounding plus a radiance noise through the encoding's slope) gives back
    the radiance noise put in before the encoding; rounding alone reads as none."""
    code, mask = _ramp(sigma_r)
    est = report.radiance_noise([code], [mask])
    assert est == pytest.approx(sigma_r, rel=0.1)  # measured within 3% (9216 pixels: the median's spread ~2%)
    # rounding alone: the ramp's own curvature in the encoding reads as a little radiance noise (measured 6.5e-4)
    clean, _ = _ramp(0.0)
    assert report.radiance_noise([clean], [mask]) < 1e-3


def test_noise_weights_make_the_residuals_at_the_truth_one_level():
    """With ``weighting="noise"`` the residuals of sRGB targets at the true parameters, radiance noise plus
    rounding, have one spread in the dark and the bright pixels; compared alike in the encoding the dark ones
    spread several times more (the encoding's slope), and linear targets are left unweighted."""
    pb = problems.make_problem(3, family="icosphere", resolution=(48, 48), views=2, num_lights=1)
    rng = np.random.default_rng(1)
    noisy = [np.round(color.linear_to_srgb_numpy(t + 0.01 * rng.normal(size=t.shape)) * 255) / 255
             for t in pb.clean]
    spread = {}
    for weighting in ("noise", "uniform"):
        static, data, renderer, values, imgs, cams = solve.prepare(pb.truth_scene, noisy, cameras=pb.cameras,
                                                                   free=("kd",), encoding="srgb", weighting=weighting)
        assert (data.weight is None) == (weighting == "uniform")
        r = np.asarray(solve._residuals_phys(static, {"kd": jnp.asarray(values["kd"])}, data))
        lin = renderer.samples_of(list(pb.clean))  # binned by the true value (the noisy one would select noise)
        real = np.asarray(data.render.real)[..., None] & np.ones(3, bool)
        dark, bright = real & (lin < 0.04), real & (lin > 0.3)
        assert dark.sum() > 100 and bright.sum() > 100
        spread[weighting] = np.std(r[dark]) / np.std(r[bright])
    assert spread["uniform"] > 2.5  # measured 4.7
    assert 0.85 < spread["noise"] < 1.18  # measured 1.03
    lin_data = solve.prepare(pb.scene, pb.targets, cameras=pb.cameras, free=("kd",))[1]
    assert lin_data.weight is None
    with pytest.raises(js.OptionError, match="unknown weighting 'robust'"):
        solve.prepare(pb.scene, noisy, cameras=pb.cameras, encoding="srgb", weighting="robust")

"""The verdict of geometry fits (camera, pose, vertices): never confidently wrong.

The end-to-end cases run ``jaxshade fit`` in this process on the bundled cat scene at 64 x 64, its eye moved
by 5% of its distance, against an 8-bit PNG rendered with the Phong shader: the command line picks the
texture shader for the textured scene (a model mismatch users make), which must end suspect, call nothing
identifiable, say which shader to try and exit 3; with ``--shader phong`` the same command recovers the
camera, ends converged and exits 0. The unit cases judge hand-made renders: the edge band, a clean target,
a camera a few pixels off, silhouettes alone, and the report in scene units against finite differences.
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
from PIL import Image

import fitting
import jaxshade as js
from fitting import geometry as G
from fitting import geometry_verdict as GV
from jaxshade import cli
from jaxshade.scenes import data_path

RES = (64, 64)


def _moved_eye(cam: js.Camera, fraction: float, seed: int) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=3)
    d *= fraction * float(np.linalg.norm(np.asarray(cam.eye) - np.asarray(cam.target))) / np.linalg.norm(d)
    return np.asarray(cam.eye, np.float64) + d


@pytest.fixture(scope="module")
def cat_target(tmp_path_factory):
    """(truth scene, the target PNG: the Phong render of the cat, 8-bit, its --eye moved by 5%)."""
    d = tmp_path_factory.mktemp("geoverdict")
    truth = js.cat_scene(resolution=RES)
    png = d / "cat_moved_target.png"
    # an 8-bit PNG of the linear values (geometry fits take linear targets: the fits below say --encoding linear)
    Image.fromarray((np.clip(np.asarray(js.render(truth)), 0, 1) * 255 + 0.5).astype(np.uint8)).save(png)
    return truth, png


def _fit_cat(cat_target, *extra):
    """``jaxshade fit cat_h3.npy target.png --eye=... --free camera`` in this process: (exit status,
    params.json, printed text)."""
    import contextlib
    import io

    truth, png = cat_target
    eye = ",".join(f"{x:.9g}" for x in _moved_eye(truth.camera, 0.05, 0))
    out = png.parent / ("out" + "_".join(extra))
    text = io.StringIO()
    with contextlib.redirect_stdout(text), contextlib.redirect_stderr(text):
        status = cli.main(["fit", data_path("cat_h3.npy"), str(png), f"--eye={eye}", "--free", "camera", "--out",
                           str(out), "--no-progress", "--encoding", "linear", *extra])
    return status, json.loads((out / "params.json").read_text()), text.getvalue()


def test_texture_model_against_a_phong_target_is_suspect_and_exits_3(cat_target):
    status, res, text = _fit_cat(cat_target)  # the command line picks the texture shader: the scene has one
    assert status == 3
    verdict = res["report"]["verdict"]
    assert verdict["status"] == "suspect" and "verdict: SUSPECT" in text
    assert not any(e["identifiable"] for e in res["report"]["estimates"])
    assert len(res["report"]["estimates"]) == 6
    hint = [r for r in verdict["reasons"] if "untextured" in r]
    assert hint and "--shader phong" in hint[0], verdict["reasons"]
    assert "--accept-suspect" in text


@pytest.mark.slow
def test_the_matching_model_converges_recovers_the_camera_and_exits_0(cat_target):
    truth, _ = cat_target
    status, res, text = _fit_cat(cat_target, "--shader", "phong")
    assert status == 0 and res["report"]["verdict"]["status"] == "converged", res["report"]["verdict"]
    assert "verdict: CONVERGED" in text
    assert all(e["identifiable"] for e in res["report"]["estimates"])
    cam = res["report"]["geometry"]["cameras"][0]
    true_eye = np.asarray(truth.camera.eye, np.float64)
    dist = np.linalg.norm(true_eye - np.asarray(truth.camera.target, np.float64))
    eye = np.asarray(cam["eye"])
    assert np.linalg.norm(eye - true_eye) < 1e-3 * dist
    assert np.allclose(eye, res["cameras"][0]["eye"], rtol=0, atol=1e-5 * dist)  # one fitted camera, two places
    # the eye's uncertainty in scene units, with 8-bit rounding in it: the truth within 4 standard errors
    se = np.asarray(cam["eye_se"])
    assert np.all(se > 0) and np.all(np.abs(eye - true_eye) <= 4 * se + 1e-6 * dist), (eye - true_eye, se)
    assert "eye (" in text and "(scene units)" in text


# ----------------------------------------------------------------------------- unit cases
def _blob_scene():
    from test_geometry_fit import scene

    return scene()


def test_edge_band_marks_silhouette_and_occlusion_neighbors_only():
    covered = np.zeros((8, 8), bool)
    covered[2:6, 2:6] = True
    depth = np.where(covered, 5.0, 0.0)
    depth[2:6, 4:6] = 2.0  # a nearer surface over the right half: an occlusion edge between columns 3 and 4
    band = GV.edge_band(covered, depth)
    assert band[1, 1] and band[2, 2] and band[5, 5] and band[6, 6]  # both sides of the silhouette
    assert band[3, 3] and band[3, 4]  # both sides of the depth jump
    assert not band[0, 7] and not band[7, 0]  # far background
    smooth = np.where(covered, 5.0 + 0.01 * np.arange(8)[None, :], 0.0)  # one slanted surface: no jump
    assert not GV.edge_band(covered, smooth)[3:5, 3:5].any()


def test_fitted_images_of_many_views_share_one_plan_and_match_the_render(monkeypatch):
    """Without a fit's plans, every view renders with one united plan (one hard render program for all, not one
    per view's counted plan), and the images and coverage are those of ``jaxshade.render``, bit for bit; a
    view the united plan cannot hold falls back to its own plan."""
    sc = _blob_scene()
    cams = [dataclasses.replace(sc.camera, eye=np.asarray(e, np.float32))
            for e in ((0.0, 1.0, 5.0), (5.0, 1.0, 0.0), (0.0, 3.0, 3.0))]
    used = []
    real = js.render_with_fragments
    monkeypatch.setattr(js, "render_with_fragments", lambda *a, **k: used.append(k.get("plan")) or real(*a, **k))
    out = GV.fitted_images(sc, cams, shader="phong", terms="combined")
    assert len(used) == 3 and used[0] is not None and all(p is used[0] for p in used)
    for (img, covered, _), c in zip(out, cams):
        ref, frags = real(sc.replace(camera=c))
        np.testing.assert_array_equal(img, np.asarray(ref, np.float64))
        np.testing.assert_array_equal(covered, np.asarray(frags.mask))
    used.clear()
    monkeypatch.setattr(GV, "united_plan", lambda *a: False)  # views that cannot share: each its own plan
    again = GV.fitted_images(sc, cams, shader="phong", terms="combined")
    assert used == [None, None, None]
    for (a, _, _), (b, _, _) in zip(out, again):
        np.testing.assert_array_equal(a, b)


def test_exact_cameras_are_converged_and_a_camera_pixels_off_is_suspect():
    sc = _blob_scene()
    target = np.asarray(js.render(sc), np.float64)
    ok, _ = GV.geometry_verdict(sc, [sc.camera], [target], shader="phong", terms="combined")
    assert ok.converged, ok
    off = dataclasses.replace(sc.camera, eye=np.asarray(sc.camera.eye) + np.float32([0.08, 0.0, 0.0]))
    bad, _ = GV.geometry_verdict(sc, [off], [target], shader="phong", terms="combined")
    assert not bad.converged and bad.reasons
    # given noise: the same rule as the appearance fit's
    noisy = target + np.random.default_rng(0).normal(size=target.shape) * 0.01
    ok2, _ = GV.geometry_verdict(sc, [sc.camera], [noisy], shader="phong", terms="combined", noise=0.01)
    assert ok2.converged and ok2.noise_source == "given", ok2


def test_silhouettes_alone_are_judged_by_their_masks():
    sc = _blob_scene()
    white = sc.replace(mesh=js.Mesh(verts=sc.mesh.verts, faces=sc.mesh.faces), background=(0.0, 0.0, 0.0),
                       ambient=1.0, material=js.Material(ka=1.0, kd=0.0, ks=0.0, n=1.0))
    mask = np.asarray(js.render(white, shader="flat", terms="ambient"))[..., 0]
    ok, _ = GV.geometry_verdict(sc, [sc.camera], None, masks=[mask], shader="phong", terms="combined")
    assert ok.converged, ok
    for shift, why in ((0.1, "residual RMS"), (0.03, "across the edge")):  # 1.7 and 0.5 pixels sideways
        cam = sc.camera
        off = dataclasses.replace(cam, eye=np.asarray(cam.eye) + np.float32([shift, 0, 0]),
                                  target=np.asarray(cam.target) + np.float32([shift, 0, 0]))
        bad, _ = GV.geometry_verdict(sc, [off], None, masks=[mask], shader="phong", terms="combined")
        assert not bad.converged and any(why in r for r in bad.reasons), (shift, bad)


def test_scene_units_propagate_the_covariance_through_the_correction():
    """The eye's and target's standard errors are the report's covariance pushed through the camera correction
    (checked against central differences in float64), the pose's shift is in scene units."""
    sc = _blob_scene()
    spec = G.GeometrySpec(appearance=dataclasses.replace(fitting.params.make_spec(sc, ("ka",))[0], free=()),
                          geometry=("camera", "pose"), views=1, num_verts=sc.mesh.num_verts)
    rng = np.random.default_rng(3)
    phi = rng.normal(size=12) * 0.01
    A = rng.normal(size=(12, 12)) * 1e-3
    C = A @ A.T
    frame = fitting.params.object_frame(sc)
    cam = sc.camera
    d = float(np.linalg.norm(np.asarray(cam.eye, np.float64) - np.asarray(cam.target, np.float64)))
    units = GV.scene_units(spec, phi, C, [cam], [d], frame)
    view = units["cameras"][0]

    def eye_of(c):
        om, tau = c[:3], c[3:]
        th = np.linalg.norm(om)
        K = np.array([[0, -om[2], om[1]], [om[2], 0, -om[0]], [-om[1], om[0], 0]])
        R = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th ** 2 * K @ K
        e, t = np.asarray(cam.eye, np.float64), np.asarray(cam.target, np.float64)
        return t + R @ (e - t) + d * tau

    h = 1e-6
    Jfd = np.stack([(eye_of(phi[:6] + h * np.eye(6)[i]) - eye_of(phi[:6] - h * np.eye(6)[i])) / (2 * h)
                    for i in range(6)], 1)
    se_fd = np.sqrt(np.diag(Jfd @ C[:6, :6] @ Jfd.T))
    np.testing.assert_allclose(view["eye"], eye_of(phi[:6]), rtol=1e-5)
    np.testing.assert_allclose(view["eye_se"], se_fd, rtol=1e-3)
    np.testing.assert_allclose(view["target_se"], d * np.sqrt(np.diag(C[3:6, 3:6])), rtol=1e-4)
    pose = units["pose"]
    np.testing.assert_allclose(pose["shift"], frame.radius * phi[9:12], rtol=1e-6)
    np.testing.assert_allclose(pose["angle_deg"], np.degrees(np.linalg.norm(phi[6:9])), rtol=1e-6)
    assert any("scene units" in line for line in GV.format_scene_units(units))


def test_geometry_fits_take_and_check_the_noise_option():
    sc = _blob_scene()
    with pytest.raises(js.OptionError, match="noise"):
        fitting.fit(sc, np.asarray(js.render(sc)), free=("camera",), noise=-1.0)


def test_flipped_counts_hard_flips_not_antialiased_edges():
    """A vertical edge at x = 4.5 px in the fit: a hard target whose edge lies a pixel further shows the other
    surface in one column; an antialiased target of the fitted edge mixes the sides and flips nothing."""
    M, N = 6, 10
    x = np.arange(N) + 0.5
    covered = np.broadcast_to(x < 4.5, (M, N)).copy()
    depth = np.where(covered, 3.0, 0.0)
    img = np.where(covered[..., None], 0.9, 0.1) * np.ones(3)
    hard_off = np.where((x < 5.5)[None, :, None], 0.9, 0.1) * np.ones((M, N, 3))
    cov_frac = np.clip(4.5 - (x - 0.5), 0, 1)  # each pixel's coverage by the fitted edge's half-plane
    aa = (0.1 + 0.8 * cov_frac)[None, :, None] * np.ones((M, N, 3))
    assert GV.flipped(img, covered, depth, hard_off, contrast=0.05).sum() == M  # column 4 (center 4.5)
    assert GV.flipped(img, covered, depth, aa, contrast=0.05).sum() == 0
    assert GV.flipped(img, covered, depth, img, contrast=0.05).sum() == 0


def test_camera_correction_takes_the_start_camera_to_the_truth():
    """What a camera fit should recover: correct_camera(start, camera_correction(start, truth)) has the truth's
    eye and look-at frame (its target on the truth's optical axis)."""
    from jaxshade.conventions import look_at

    truth = _blob_scene().camera
    rng = np.random.default_rng(5)
    for _ in range(3):
        start = dataclasses.replace(truth, eye=np.asarray(_moved_eye(truth, 0.1, int(rng.integers(1 << 30))),
                                                          np.float32))
        corr = G.camera_correction(start, truth)
        d = float(np.linalg.norm(np.asarray(start.eye, np.float64) - np.asarray(start.target, np.float64)))
        got = G.correct_camera(start, np.asarray(corr, np.float32), np.float32(d))
        np.testing.assert_allclose(np.asarray(got.eye), np.asarray(truth.eye), atol=2e-5 * d)
        np.testing.assert_allclose(np.asarray(look_at(got.eye, got.target, got.up)[0]),
                                   np.asarray(look_at(truth.eye, truth.target, truth.up)[0]), atol=2e-6)
    np.testing.assert_allclose(G.camera_correction(truth, truth), np.zeros(6), atol=1e-7)


@pytest.mark.slow
def test_pose_intervals_are_calibrated_on_noisy_fits():
    """Noisy camera and pose fits (noise 0.01, not given; 64 x 64): the converged fits' 95% intervals contain
    the truth about 95% of the time, and no converged fit is wrong. 16 fits on two meshes (the generated blob
    and the older assignment mesh), 96 intervals: a coverage below 86% (3.5 binomial standard errors under
    95%), or a mean z^2 outside [0.55, 1.6] (chi-square(96)/96's 99.9% range, widened for the correlation of a
    fit's six parameters), says the widths are off; intervals half as wide as they should be cover 67%.
    ``make bench-geometry`` (its calibration part) measures the same on three meshes at 128 x 128."""
    from fitting import problems
    from jaxshade.demo import frame_camera

    old = js.load_classic_npy(os.path.join(os.path.dirname(__file__), "data", "old_h3_2023.npy"), resolution=RES)
    old = old.replace(camera=frame_camera(np.asarray(old.mesh.verts), RES))  # its own camera is near orthographic
    z, converged = [], 0
    for sc, fits in ((_blob_scene(), 12), (old, 4)):
        rng = np.random.default_rng(11)
        for k in range(fits):
            pb = problems.geometry_problem(sc, ("camera", "pose")[k % 2], rng, noise=0.01)
            res = fitting.fit(pb.start, pb.target, free=(pb.kind,), shader=pb.shader)
            zk = problems.interval_z(res.report, pb.truth)
            if res.report.verdict.converged:
                converged += 1
                assert np.max(np.abs(zk)) < 5, (pb.kind, k, zk)  # never confidently wrong
                z.append(zk)
    z = np.concatenate(z)
    assert converged >= 12, converged
    coverage, mean_z2 = float(np.mean(np.abs(z) <= 1.96)), float(np.mean(z * z))
    assert coverage >= 0.86 and 0.55 <= mean_z2 <= 1.6, (coverage, mean_z2, converged)


def test_residuals_that_grow_with_the_gradient_say_misaligned():
    """A pattern shifted by 0.05 pixels under noise of 0.01 (the misfit's RMS, 0.0092, about the noise's):
    the residuals of the steepest quarter exceed those of the flattest half; noise alone does not."""
    M = N = 48
    y, x = np.mgrid[0:M, 0:N] + 0.5
    pattern = lambda dx: 0.5 + 0.4 * np.sin(0.9 * (x + dx)) * np.cos(0.15 * y)  # noqa: E731
    img = np.repeat(pattern(0.0)[..., None], 3, -1)
    renders = [(img, np.ones((M, N), bool), np.ones((M, N)))]
    keep = [np.ones((M, N), bool)]
    noise = np.random.default_rng(2).normal(size=(M, N, 3)) * 0.01
    shifted = np.repeat(pattern(0.05)[..., None], 3, -1)
    v_hi, v_lo, se = GV.gradient_excess(renders, [img - shifted + noise], keep)
    assert v_hi > GV.GRADIENT_RATIO * v_lo + 5 * se, (v_hi, v_lo, se)
    v_hi, v_lo, se = GV.gradient_excess(renders, [noise], keep)
    assert not v_hi > GV.GRADIENT_RATIO * v_lo + 5 * se, (v_hi, v_lo, se)

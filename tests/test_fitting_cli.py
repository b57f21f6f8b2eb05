"""``jaxshade fit``: through ``jaxshade.cli.main`` (the extension point), on a tiny classic .npy scene.

The scene is the shape class of tests/test_fitting.py (icosphere, two 32 x 32
views, one light), so the fit reuses its compiled functions.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from fitting import problems, solve
from jaxshade import cli


def _write_png(path, linear) -> str:
    """An 8-bit sRGB PNG of a linear image, as a camera and ``jaxshade render`` write them (encoded from the
    float image, then rounded once to 8 bits)."""
    from jaxshade.color import linear_to_srgb_numpy

    Image.fromarray((linear_to_srgb_numpy(np.clip(linear, 0, 1)) * 255 + 0.5).astype(np.uint8)).save(path)
    return str(path)


@pytest.fixture(scope="module")
def classic(tmp_path_factory):
    """A classic .npy scene dict (3 x N layouts) of a tiny problem, and its two target PNGs."""
    d = tmp_path_factory.mktemp("fitcli")
    pb = problems.make_problem(1, family="icosphere", resolution=(32, 32), views=2, num_lights=1)
    t, sc = pb.truth_scene, pb.truth_scene
    cam = pb.cameras[0]
    scene = {
        "verts": np.asarray(sc.mesh.verts).T, "vertex_colors": np.asarray(sc.mesh.colors).T,
        "face_indices": np.asarray(sc.mesh.faces).T.astype(np.int64),
        "cam_eye": np.asarray(cam.eye), "cam_up": np.asarray(cam.up), "cam_lookat": np.asarray(cam.target),
        "ka": float(t.material.ka), "kd": float(t.material.kd), "ks": float(t.material.ks), "n": float(t.material.n),
        "light_positions": [np.asarray(p, np.float64) for p in np.asarray(t.lights.positions)],
        "light_intensities": [np.asarray(i, np.float64) for i in np.asarray(t.lights.intensities)],
        "Ia": np.full(1, float(t.ambient)), "M": 32, "N": 32, "W": float(cam.sensor[1]), "H": float(cam.sensor[0]),
        "bg_color": np.asarray(t.background, np.float64), "focal": float(cam.focal),
    }
    npy = d / "tiny.npy"
    np.save(npy, scene, allow_pickle=True)
    # the command line shares focal length, sensor, target and up between views: use view 0's
    import dataclasses

    cams = [dataclasses.replace(c, focal=cam.focal, up=cam.up) for c in pb.cameras]
    clean = problems.render_views(sc, cams)
    pngs = [_write_png(d / f"view{v}.png", clean[v]) for v in range(2)]
    eyes = [",".join(f"{x:.9g}" for x in np.asarray(c.eye)) for c in pb.cameras]
    return d, str(npy), pngs, eyes, pb


def _args(classic, out, *extra):
    d, npy, pngs, eyes, _ = classic
    return ["fit", npy, *pngs, f"--eye={eyes[0]}", f"--eye={eyes[1]}", "--out", str(out), "--steps", "60", "--starts",
            "8", "--keep", "8", "--no-progress", *extra]


def test_fit_writes_json_images_and_plot(classic, capsys):
    d, npy, pngs, eyes, pb = classic
    out = d / "out"
    assert cli.main(_args(classic, out, "--truth")) == 0
    text = capsys.readouterr().out
    assert "identifiable" in text and "wrote" in text
    res = json.loads((out / "params.json").read_text())
    assert res["free"] == ["ka", "kd", "ks", "n", "light_positions"] and not res["interrupted"]
    assert res["material"]["kd"] == pytest.approx(float(pb.truth.kd), rel=0.02)  # 8-bit targets
    assert np.linalg.norm(np.asarray(res["lights"]["positions"]) - pb.truth.light_positions) < 0.05
    rep = res["report"]
    assert rep["success"] is True
    assert {e["label"] for e in rep["estimates"]} >= {"ka", "kd", "ks", "n", "light_positions[0].x"}
    assert all("truth" in e and "se" in e and "identifiable" in e for e in rep["estimates"])
    for name in ("comparison.png", "progress.png"):
        img = np.asarray(Image.open(out / name))
        assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 300


def test_fit_fixed_parameters(classic):
    d, npy, pngs, eyes, pb = classic
    out = d / "out_fixed"
    pos = ",".join(f"{x:.9g}" for x in pb.truth.light_positions[0])
    assert cli.main(_args(classic, out, "--free", "ka,kd,ks,n", f"--fix=light_positions={pos}")) == 0
    res = json.loads((out / "params.json").read_text())
    assert res["free"] == ["ka", "kd", "ks", "n"]
    np.testing.assert_allclose(res["lights"]["positions"], pb.truth.light_positions, rtol=1e-6)
    assert res["material"]["kd"] == pytest.approx(float(pb.truth.kd), rel=0.01)


def test_fit_interrupt_saves_best_so_far(classic, monkeypatch, capsys):
    d, npy, pngs, eyes, pb = classic
    calls = {"n": 0}
    real = solve.adam_step

    def step(*a, **k):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(solve, "adam_step", step)
    out = d / "out_int"
    assert cli.main(_args(classic, out)) == 130
    assert "interrupted" in capsys.readouterr().err
    res = json.loads((out / "params.json").read_text())
    assert res["interrupted"] is True and res["steps"] == 5 and res["report"] is None
    assert (out / "comparison.png").exists()


@pytest.mark.parametrize("extra, needle", [
    (["--free", "ka,shine"], "choose a comma list"),
    (["--fix", "ks"], "is not NAME=VALUE"),
    (["--free", "ka,n", "--fix", "n=3"], "both free and fixed"),
    (["--lights", "3"], "--lights applies to mesh files"),
    (["--normal-weight", "0.1"], "need --free vertices"),
])
def test_fit_usage_errors_exit_2(classic, tmp_path, capsys, extra, needle):
    assert cli.main(_args(classic, tmp_path / "o", *extra)) == 2
    assert needle in capsys.readouterr().err


def test_fit_file_errors_exit_2(classic, tmp_path, capsys):
    d, npy, pngs, eyes, pb = classic
    assert cli.main(["fit", npy, str(tmp_path / "missing.png"), "--out", str(tmp_path)]) == 2
    assert "target image not found" in capsys.readouterr().err
    assert cli.main(["fit", npy, *pngs, f"--eye={eyes[0]}", "--out", str(tmp_path)]) == 2
    assert "one --eye per target" in capsys.readouterr().err


def test_fit_suspect_verdict_exits_3_unless_accepted(classic, capsys):
    """No optimization (--steps 0 --refine 0): the verdict is suspect, printed, and the exit status says so."""
    d, npy, pngs, eyes, pb = classic
    stuck = ["--steps", "0", "--refine", "0", "--starts", "1", "--keep", "1"]
    assert cli.main(_args(classic, d / "out_stuck", *stuck)) == 3
    captured = capsys.readouterr()
    assert "verdict: SUSPECT" in captured.out and "--accept-suspect" in captured.err
    res = json.loads((d / "out_stuck" / "params.json").read_text())
    assert res["report"]["verdict"]["status"] == "suspect"
    assert not any(e["identifiable"] for e in res["report"]["estimates"])
    assert cli.main(_args(classic, d / "out_accept", *stuck, "--accept-suspect")) == 0
    assert "accepted" in capsys.readouterr().err


def test_fit_prints_converged_verdict_with_given_noise(classic, capsys):
    d, npy, pngs, eyes, pb = classic
    assert cli.main(_args(classic, d / "out_noise", "--noise", "0.002")) == 0
    assert "verdict: CONVERGED" in capsys.readouterr().out and "given" in \
        json.loads((d / "out_noise" / "params.json").read_text())["report"]["verdict"]["noise_source"]


@pytest.mark.parametrize("command", ["fit", "fit-batch"])
def test_help_states_each_default_once_and_never_for_flags(command, capsys):
    """`--no-compile-cache` once read "(default: True)", the opposite of what it does."""
    from jaxshade.cli import main

    try:
        assert main([command, "--help"]) in (0, None)
    except SystemExit as e:  # argparse's own exit, where the command line does not catch it
        assert e.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: True)" not in text and "(default: False)" not in text
    if command == "fit":
        assert "--no-compile-cache do not use the persistent compilation cache (default: compiled programs" in text
    assert "(default: estimated from the targets) (default: None)" not in text


def test_fit_reads_8bit_targets_as_srgb_and_linear_on_request(classic, capsys):
    """8-bit PNGs (a camera's, jaxshade render's) are sRGB: the default --encoding auto reads them so and records
    it; the same files taken as linear radiance (--encoding linear) are a model mismatch, called suspect (exit 3).
    A float .npy target is linear."""
    d, npy, pngs, eyes, pb = classic
    base = ["fit", npy, *pngs, f"--eye={eyes[0]}", f"--eye={eyes[1]}", "--steps", "60", "--starts", "8",
            "--keep", "8", "--no-progress"]
    assert cli.main(base + ["--out", str(d / "out_auto")]) == 0
    out = json.loads((d / "out_auto" / "params.json").read_text())
    assert out["encoding"] == "srgb" and out["report"]["verdict"]["status"] == "converged"
    assert cli.main(base + ["--out", str(d / "out_as_linear"), "--encoding", "linear"]) == 3
    from fitting.cli import _read_image
    from fitting.objective import target_encoding

    np.save(d / "float.npy", np.zeros((4, 4, 3), np.float32))
    (img, dtype), (_, png_dtype) = _read_image(str(d / "float.npy")), _read_image(pngs[0])
    assert target_encoding([img], dtypes=[dtype]) == "linear" and target_encoding([img], dtypes=[png_dtype]) == "srgb"
    capsys.readouterr()  # the API's rule on the command line too: a float file beside a PNG is refused, named
    np.save(d / "view.npy", np.asarray(Image.open(pngs[1]), np.float64)[..., :3] / 255)
    assert cli.main(base[:3] + [str(d / "view.npy")] + base[4:] + ["--out", str(d / "out_mixed")]) == 2
    assert "mix integer images (sRGB) and float images (linear)" in capsys.readouterr().err
    capsys.readouterr()


def test_fit_with_inverse_square_falloff(classic):
    """Targets lit by a light with inverse-square falloff (the intensity at unit distance scaled by the squared
    distance, so that the object is lit about as before): ``--falloff inverse_square`` holds the scene's
    falloff in the model and converges, and records it."""
    import dataclasses

    import fitting
    import jaxshade as js

    d, npy, pngs, eyes, pb = classic
    t = pb.truth_scene
    center = np.asarray(fitting.params.object_frame(t).center, np.float64)
    dist2 = float(np.sum((np.asarray(t.lights.positions, np.float64)[0] - center) ** 2))
    inten = float(np.asarray(t.lights.intensities)[0, 0]) * dist2
    truth = t.replace(lights=js.PointLights(positions=t.lights.positions, intensities=[[inten] * 3],
                                            attenuation="inverse_square"))
    cam0 = pb.cameras[0]
    clean = problems.render_views(truth, [dataclasses.replace(c, focal=cam0.focal, up=cam0.up) for c in pb.cameras])
    lit = [_write_png(d / f"falloff{v}.png", clean[v]) for v in range(2)]
    argv = ["fit", npy, *lit, f"--eye={eyes[0]}", f"--eye={eyes[1]}", "--steps", "60", "--starts", "8", "--keep",
            "8", "--no-progress", "--falloff", "inverse_square", f"--intensity={inten:.9g}", "--out",
            str(d / "out_falloff")]
    assert cli.main(argv) == 0
    out = json.loads((d / "out_falloff" / "params.json").read_text())
    assert out["falloff"] == "inverse_square" and out["report"]["verdict"]["status"] == "converged"
    assert out["material"]["kd"] == pytest.approx(float(pb.truth.kd), rel=0.02)


@pytest.mark.slow
def test_fit_free_vertices_writes_the_fitted_mesh(classic):
    """``--free vertices`` writes mesh.obj and mesh.ply beside params.json: the fitted vertices (a few Adam
    steps here, with the normal-consistency term and a Chamfer term to points; the verdict is suspect,
    accepted), which load back as the fitted surface, the same from either file."""
    import jaxshade as js

    d, npy, pngs, eyes, pb = classic
    out = d / "out_vertices"
    start = pb.truth_scene.mesh
    np.save(d / "points.npy", np.asarray(start.verts, np.float64))
    argv = ["fit", npy, *pngs, f"--eye={eyes[0]}", f"--eye={eyes[1]}", "--free", "vertices", "--steps", "4",
            "--refine", "0", "--no-progress", "--accept-suspect", "--encoding", "linear", "--out", str(out),
            "--normal-weight", "0.01", "--points", str(d / "points.npy")]
    assert cli.main(argv) == 0
    res = json.loads((out / "params.json").read_text())
    assert res["mesh"].endswith("mesh.ply") and res["mesh_obj"].endswith("mesh.obj")
    assert res["report"]["verdict"]["status"] == "suspect"
    mesh = js.load_mesh(out / "mesh.ply")
    obj = js.load_mesh(out / "mesh.obj")
    assert mesh.num_verts == start.num_verts and mesh.num_faces == start.num_faces
    assert obj.num_verts == start.num_verts and np.array_equal(np.asarray(obj.faces), np.asarray(mesh.faces))
    np.testing.assert_allclose(np.asarray(obj.verts), np.asarray(mesh.verts), atol=1e-6)
    moved = np.abs(np.asarray(mesh.verts) - np.asarray(start.verts)).max()
    assert 0 < moved < 0.5 * float(np.ptp(np.asarray(start.verts)))

"""The command line: ``jaxshade render``, ``jaxshade demo``, errors and the extension point.

Everything runs in-process through ``cli.main([...])`` at tiny resolutions
(one subprocess for ``--help``). Compiles: the demo grid of the default scene
(one rasterizer, nine shading functions; ``render`` of the default scene reuses
them), one rasterizer for the two OBJ files and one for the cat with their
shaders, and a one-triangle 8 x 8 cross-check against ``jaxshade.render``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import types

import numpy as np
import pytest
from PIL import Image

import jaxshade
from jaxshade import cli, demo
from jaxshade.scenes import data_path

RES = 24


def _background_u8() -> np.ndarray:
    """The mesh files' background as the PNGs hold it (sRGB, 8 bits)."""
    return demo.to_uint8(np.asarray(demo.MESH_BACKGROUND, np.float64)[None, None], "srgb")[0, 0].astype(int)


def _read(path) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"))


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert cli.main(["demo", "--out", str(out), "--resolution", str(RES)]) == 0
    return out


def _write_obj(tmp_path, *, textured: bool):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=1, radius=2.0)
    mesh.apply_translation([10.0, -3.0, 1.0])  # off the origin: the default camera must find it
    if textured:
        v = mesh.vertices - mesh.vertices.mean(0)
        uv = np.stack([(v[:, 0] / 4.0 + 0.5), (v[:, 1] / 4.0 + 0.5)], -1)
        tex = np.zeros((8, 8, 3), np.uint8)
        tex[:, :4] = (255, 0, 0)  # u < 0.5 red
        tex[:, 4:] = (0, 0, 255)  # u > 0.5 blue
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    path = tmp_path / ("textured.obj" if textured else "plain.obj")
    mesh.export(path)
    return path


# ----------------------------------------------------------------------------- demo
def test_demo_writes_grid_sheet_and_report(demo_run, capsys):
    names = sorted(p.name for p in (demo_run / "default").glob("*.png"))
    lights = ["all", "light1", "light2", "light3"]  # the default scene has 3 lights
    expected = sorted([f"{s}_{t}_{k}.png" for s in ("gouraud", "phong")
                       for t in ("combined", "ambient", "diffuse", "specular") for k in lights]
                      + ["texture_combined_all.png"])
    assert names == expected and len(names) == 33
    assert _read(demo_run / "default" / "phong_specular_light2.png").shape == (RES, RES, 3)

    sheet = Image.open(demo_run / "default_contact_sheet.png")
    assert demo.thumbnail_size((RES, RES)) == (RES, RES) and demo.thumbnail_size((512, 1024)) == (128, 256)
    geo = demo.sheet_geometry(9, 4, (RES, RES))  # rows: 2 shaders x 4 terms + texture; cols: all + 3 lights
    assert sheet.size == geo["size"]
    pad = geo["pad"]
    assert sheet.size[0] == pad + 4 * (RES + pad)
    assert sheet.size[1] == geo["title_h"] + pad + 9 * (geo["label_h"] + RES + pad)
    # the tile at row 7 (phong specular), column 2 (light 2) is that image
    x, y = pad + 2 * (RES + pad), geo["title_h"] + pad + 7 * (geo["label_h"] + RES + pad) + geo["label_h"]
    tile = np.asarray(sheet.convert("RGB"))[y:y + RES, x:x + RES]
    np.testing.assert_array_equal(tile, _read(demo_run / "default" / "phong_specular_light2.png"))

    rep = json.loads((demo_run / "report.json").read_text())
    (s,) = rep["scenes"]
    assert s["name"] == "default" and s["image_size"] == [RES, RES] and s["lights"] == 3
    assert s["triangles"] > 1000 and len(s["images"]) == 33
    assert s["raster"]["first_call_s"] > 0 and s["raster"]["warm_s"] > 0
    assert {(c["shader"], c["terms"]) for c in s["shading"]} >= {("phong", "specular"), ("texture", "combined")}
    assert all(c["warm_median_s"] is not None for c in s["shading"])
    md = (demo_run / "report.md").read_text()
    assert "default/phong_specular_light2.png" in md and "warm" in md


def test_light_alone_images_differ_and_ambient_does_not(demo_run):
    img = {k: _read(demo_run / "default" / f"phong_diffuse_{k}.png").astype(int) for k in ("light1", "light2")}
    assert np.abs(img["light1"] - img["light2"]).max() > 20
    amb = [_read(demo_run / "default" / f"phong_ambient_{k}.png") for k in ("all", "light1", "light3")]
    np.testing.assert_array_equal(amb[0], amb[1])
    np.testing.assert_array_equal(amb[0], amb[2])


# ----------------------------------------------------------------------------- render
def test_render_default_scene_matches_demo(demo_run, tmp_path, capsys):
    out = tmp_path / "sub" / "default.png"
    assert cli.main(["render", "--resolution", str(RES), "--shader", "phong", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "render time" in printed and "shader phong" in printed
    # the same image as the demo's (and the compiled stages are shared with it)
    np.testing.assert_array_equal(_read(out), _read(demo_run / "default" / "phong_combined_all.png"))


def test_render_plain_obj_default_camera_and_lights(tmp_path, capsys):
    path = _write_obj(tmp_path, textured=False)
    out = tmp_path / "plain.png"
    assert cli.main(["render", str(path), "--resolution", f"{RES}x{RES + 8}", "--out", str(out)]) == 0
    assert "3 lights" in capsys.readouterr().out
    img = _read(out).astype(int)
    assert img.shape == (RES, RES + 8, 3)
    bg = _background_u8()
    for corner in (img[0, 0], img[0, -1], img[-1, 0], img[-1, -1]):  # framed: the sphere is inside
        np.testing.assert_array_equal(corner, bg)
    assert np.abs(img[RES // 2, (RES + 8) // 2] - bg).max() > 10  # and it covers the middle
    covered = np.any(img != bg, -1)
    assert 0.2 < covered.mean() < 0.8


def _render_args(path, out, *extra):
    return ["render", str(path), "--resolution", f"{RES}x{RES + 8}", "--out", str(out), *extra]


def test_render_cull_backfaces_auto_culls_a_closed_mesh_only(tmp_path, capsys):
    """"auto" culls the closed sphere seen from outside (exact: the image of "on" and of "off"), and does not
    cull an open bowl seen from its open side, whose visible faces are all back faces ("on" would erase it)."""
    path = _write_obj(tmp_path, textured=False)
    a, b, c = tmp_path / "auto.png", tmp_path / "culled.png", tmp_path / "drawn.png"
    assert cli.main(_render_args(path, a)) == 0
    assert "back faces culled (auto: exact for this view)" in capsys.readouterr().out
    assert cli.main(_render_args(path, b, "--cull-backfaces")) == 0
    assert cli.main(_render_args(path, c, "--cull-backfaces", "off")) == 0
    capsys.readouterr()
    np.testing.assert_array_equal(_read(a), _read(b))
    np.testing.assert_array_equal(_read(a), _read(c))  # exact: culling the sphere changes no pixel

    import trimesh

    sphere = trimesh.load(path, force="mesh")
    center = sphere.vertices.mean(0)
    far_half = sphere.triangles_center[:, 2] < center[2]  # seen from +z: we look into the bowl
    bowl = trimesh.Trimesh(sphere.vertices, sphere.faces[far_half], process=False)
    bowl_path = tmp_path / "bowl.obj"
    bowl.export(bowl_path)
    view = ["--eye", ",".join(map(str, center + (0.0, 0.0, 9.0))), "--target", ",".join(map(str, center))]
    imgs = {}
    for mode in ("auto", "off", "on"):
        out = tmp_path / f"bowl_{mode}.png"
        assert cli.main(_render_args(bowl_path, out, *view, "--cull-backfaces", mode)) == 0
        assert "back faces culled" not in capsys.readouterr().out or mode == "on"
        imgs[mode] = _read(out)
    np.testing.assert_array_equal(imgs["auto"], imgs["off"])
    bg = _background_u8()
    inside = np.any(imgs["off"].astype(int) != bg, -1)
    assert inside.mean() > 0.1  # the bowl's inside is drawn
    assert not np.any(np.any(imgs["on"].astype(int) != bg, -1)[inside])  # and it is all back faces


def test_render_textured_obj_uses_texture(tmp_path, capsys):
    path = _write_obj(tmp_path, textured=True)
    out = tmp_path / "textured.png"
    # same mesh shapes, camera and resolution as the plain OBJ: the rasterizer compiled there is reused
    assert cli.main(["render", str(path), "--resolution", f"{RES}x{RES + 8}", "--ks", "0", "--out", str(out)]) == 0
    assert "shader texture" in capsys.readouterr().out  # the default shader of a textured mesh
    img = _read(out).astype(int)
    covered = np.any(img != _background_u8(), -1)
    red = covered & (img[..., 0] > img[..., 2] + 20)
    blue = covered & (img[..., 2] > img[..., 0] + 20)
    assert red.sum() > 10 and blue.sum() > 10
    # the texture's left half (u < 0.5) is on the object's -x side: the left of the image
    assert np.nonzero(red)[1].mean() < np.nonzero(blue)[1].mean()
    # the values: the independent NumPy reference renderer (tests/reference.py) of the scene the command built,
    # to the PNG's 8-bit rounding, wherever the visible face is unambiguous
    import reference

    scene, _ = demo.build_scene(str(path), resolution=(RES, RES + 8), ks=(0.0,))
    want = reference.render_reference(scene, "texture")
    ok = want.raster.reliable(px_tol=1e-3)
    assert ok.mean() > 0.9
    diff = np.abs(img - demo.to_uint8(want.image, "srgb"))[ok]  # the PNG is sRGB (jaxshade render's default)
    assert diff.max() <= 1, diff.max()


def test_render_image_is_jaxshade_render():
    """The command line's path (rasterize, then shade, timed apart) computes what jaxshade.render does."""
    mesh = jaxshade.Mesh(verts=np.array([[-1, -1, 0], [1, -1, 0.5], [0, 1, 0]], np.float32),
                         faces=np.array([[0, 1, 2]], np.int32), colors=np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1.0]]))
    cam = jaxshade.Camera(eye=np.array([0.3, 0.2, 5.0]), target=np.zeros(3), up=np.array([0, 1.0, 0]), focal=50.0,
                          sensor=(24.0, 24.0), resolution=(8, 8))
    scene = jaxshade.Scene(mesh=mesh, camera=cam, material=jaxshade.Material(ka=0.2, kd=0.7, ks=0.5, n=8.0),
                           lights=jaxshade.PointLights(positions=np.array([[1.0, 1, 3], [-2, 0, 2]]),
                                                       intensities=np.array([[1.0, 0.9, 0.8], [0.3, 0.3, 0.6]])))
    img, info = demo.render_image(scene, shader="phong", terms="combined")
    assert img.shape == (8, 8, 3) and info["raster_s"] > 0 and info["shade_s"] > 0
    np.testing.assert_array_equal(img, np.asarray(jaxshade.render(scene, shader="phong")))


def test_render_cat_npy(tmp_path, capsys):
    out = tmp_path / "cat.png"
    assert cli.main(["render", data_path("cat_h3.npy"), "--resolution", "32", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "3954 triangles" in printed and "shader texture" in printed
    img = _read(out)
    assert img.shape == (32, 32, 3)
    covered = np.any(img < 250, -1)  # white background
    assert covered.any() and np.nonzero(covered)[1].mean() > 12  # head on the right of center


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("argv, needle", [
    (["render", "no/such/file.obj"], "input file not found: no/such/file.obj"),
    (["render", "--shader", "toon"], "invalid choice: 'toon'"),
    (["render", "--light", "1,2"], "argument --light: '1,2' is not X,Y,Z[:R,G,B]"),
    (["render", "--light", "1,2,3:1,1"], "argument --light"),
    (["render", "--terms", "diffuse,shiny"], "argument --terms"),
    (["render", "--resolution", "0x10"], "argument --resolution"),
    (["render", "--out", "image.gif"], "--out 'image.gif'"),
    (["demo", "--out", "x", "--npy", "no/such/scene.npy"], "--npy file not found"),
    (["demo"], "--out"),
    (["nonsense"], "invalid choice: 'nonsense'"),
])
def test_errors_exit_2_with_one_line(argv, needle, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_scene_errors_exit_2(tmp_path, capsys):
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    assert cli.main(["render", str(bad), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxshade render: error:") and "broken.obj" in err and err.count("\n") == 1
    plain = _write_obj(tmp_path, textured=False)
    assert cli.main(["render", str(plain), "--shader", "texture", "--out", str(tmp_path / "x.png")]) == 2
    assert "needs uvs and a texture" in capsys.readouterr().err


# ----------------------------------------------------------------------------- parsing, help, extensions
def test_option_parsers():
    assert cli.parse_light("1,2,3") == ((1.0, 2.0, 3.0), (1.0, 1.0, 1.0))
    assert cli.parse_light("1,2,3:0.5") == ((1.0, 2.0, 3.0), (0.5, 0.5, 0.5))
    assert cli.parse_light("-1,0,2e1:1,0,0") == ((-1.0, 0.0, 20.0), (1.0, 0.0, 0.0))
    assert cli.parse_terms_option("combined") == "combined"
    assert cli.parse_terms_option("Specular,Diffusion") == ("diffuse", "specular")
    assert cli.parse_resolution("48x64") == (48, 64) and cli.parse_resolution("32") == (32, 32)
    for bad in ("1,2,3:-1", "1,2,3,4", "a,b,c", "1,2,nan"):
        with pytest.raises(argparse.ArgumentTypeError, match=r"is not X,Y,Z\[:R,G,B\]"):
            cli.parse_light(bad)


def test_help_is_followable(capsys):
    res = subprocess.run([sys.executable, "-m", "jaxshade.cli", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "render" in res.stdout and "demo" in res.stdout and res.stderr == ""
    assert cli.main(["render", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # help lines are wrapped
    for needle in ("examples:", "jaxshade render bunny.obj", "--light X,Y,Z[:R,G,B]", "--resolution MxN",
                   "--terms", "--shader"):
        assert needle in text
    # the defaults the help quotes for mesh files are the ones used
    assert f"(mesh files: {demo.MESH_AMBIENT})" in text and f"(mesh files: {demo.MESH_MATERIAL['kd']})" in text
    assert f"(mesh files: {int(demo.MESH_MATERIAL['n'])})" in text and f"(mesh files: {int(demo.MESH_FOCAL)})" in text
    assert "(mesh files: " + ",".join(str(c) for c in demo.MESH_BACKGROUND) + ")" in text
    assert cli.main(["demo", "--help"]) == 0
    assert "contact_sheet.png" in capsys.readouterr().out


def test_extension_point(monkeypatch, capsys):
    seen = {}

    def fit(args):
        seen["steps"] = args.steps
        return 0

    def fit_batch(args):
        raise cli.UsageError("no problems given")

    def add_parser(subparsers):  # the contract documented in jaxshade/cli.py
        p = subparsers.add_parser("fit", help="fit things")
        p.add_argument("--steps", type=int, required=True)
        p.set_defaults(func=fit)
        subparsers.add_parser("fit-batch", help="fit many things").set_defaults(func=fit_batch)

    ext = types.ModuleType("_jaxshade_test_ext")
    ext.add_parser = add_parser
    monkeypatch.setitem(sys.modules, "_jaxshade_test_ext", ext)
    monkeypatch.setattr(cli, "EXTENSION_MODULES", ("_jaxshade_test_ext", "_jaxshade_absent_ext"))
    assert cli.main(["fit", "--steps", "7"]) == 0 and seen["steps"] == 7
    assert cli.main(["fit", "--steps", "x"]) == 2  # its usage errors are one line too
    assert cli.main(["fit-batch"]) == 2
    err = capsys.readouterr().err
    assert "jaxshade fit-batch: error: no problems given" in err and "warning" not in err  # absent: silent
    assert cli.main(["--help"]) == 0
    assert "fit-batch" in capsys.readouterr().out

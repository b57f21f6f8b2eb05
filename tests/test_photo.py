"""The photograph benchmark's data side (benchmarks/photo): problems, Mitsuba specs and their units, the sample.

* The problem set: deterministic, at least 30 problems, the quick set covering every feature; ground planes
  under the objects, lights and cameras above them.
* The Mitsuba spec against an independent NumPy reading of the truth scene: point intensities and directional
  irradiances pi times jaxshade's, directions reversed, the environment's radiance (SH evaluated by the test's
  own basis on Mitsuba's lat-long grid), reflectance kd c, the reference vertex normals, the field of view.
* Named errors for scenes without a physical counterpart.
* The committed sample (notebooks/data/photo): its truth rebuilt and rendered by jaxshade equals the Mitsuba
  target where the surface is lit and unshadowed, the PNG and the .npy agree, and there are shadows.
* With the Mitsuba venv installed (else skipped): Mitsuba's direct lighting of a sphere against
  ``jaxshade.render`` under a point light and a non-constant environment (the envmap orientation), the rough
  plastic's diffuse-scale table, and the cache (a second run renders nothing).
"""
from __future__ import annotations

import json
import os
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import reference as ref

import jaxshade as js

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "benchmarks", "photo"))
import problems as P  # noqa: E402
import targets as T  # noqa: E402

SAMPLE = os.path.join(REPO, "notebooks", "data", "photo")


@pytest.fixture(scope="module")
def quick():
    return P.photo_problems(quick=True)


def test_problem_sets_are_deterministic_and_cover_every_feature(quick):
    full = P.photo_problems()
    assert len(full) >= 30 and len({p.name for p in full}) == len(full)
    again = P.photo_problems(quick=True)
    assert [T.spec_key(p.spec) for p in quick] == [T.spec_key(p.spec) for p in again]
    assert [T.spec_key(p.spec) for p in quick] == [T.spec_key(p.spec) for p in full[:len(quick)]]
    for ps in (quick, full):
        assert {"cat", "old_h3"} <= {p.mesh_name for p in ps} and {"blob", "torus"} & {p.mesh_name for p in ps}
        parts = {part for p in ps for part in p.lighting.split("+")}
        assert {"point1", "point2", "point3", "directional", "env", "dimenv"} <= parts
        assert {p.surface for p in ps} == set(P.SURFACES)
        assert {p.ground for p in ps} == {True, False} and {len(p.cameras) for p in ps} == {1, 2}
        assert any(p.shadows and not p.ground for p in ps)  # self-shadowing without a plane
    assert all(c.resolution == (128, 128) for p in full for c in p.cameras)
    assert {p.mesh_name for p in full} == set(P.MESHES)


def test_ground_planes_lie_under_the_objects_with_lights_and_cameras_above(quick):
    for p in (p for p in quick if p.ground):
        verts, faces = np.asarray(p.scene.mesh.verts, np.float64), np.asarray(p.scene.mesh.faces)
        plane = faces[-p.ground_faces:]
        normals = ref.vertex_normals_reference(verts, faces)[np.unique(plane)]
        np.testing.assert_allclose(normals, np.tile([0.0, 1.0, 0.0], (len(normals), 1)), atol=1e-6)
        y0 = verts[np.unique(plane), 1]
        assert np.ptp(y0) == 0
        gap = verts[np.unique(faces[:-p.ground_faces]), 1].min() - y0[0]
        assert 0 <= gap <= 0.1 + 1e-6
        assert all(float(c.eye[1]) > y0[0] + 0.3 for c in p.cameras)
        assert all(float(pos[1]) > y0[0] + 0.3 for pos in np.asarray(p.scene.lights.positions))
        if p.scene.directional is not None:
            assert np.all(np.asarray(p.scene.directional.directions)[:, 1] > 0.3)


def test_spec_units_match_jaxshade_model(quick):
    for p in quick:
        s, spec = p.scene, p.spec
        emitters = spec["meta"]["emitters"]
        kinds = [e["type"] for e in emitters]
        pts = [e for e in emitters if e["type"] == "point"]
        np.testing.assert_allclose(np.reshape([e["position"] for e in pts], (-1, 3)), np.asarray(s.lights.positions),
                                   rtol=1e-6)
        np.testing.assert_allclose(np.reshape([e["intensity"] for e in pts], (-1, 3)),
                                   np.pi * np.asarray(s.lights.intensities), rtol=1e-6)
        dirs = [e for e in emitters if e["type"] == "directional"]
        if s.directional is not None:
            d = np.asarray(s.directional.directions, np.float64)
            np.testing.assert_allclose([e["direction"] for e in dirs], -d / np.linalg.norm(d, axis=1)[:, None],
                                       atol=1e-6)
            np.testing.assert_allclose([e["irradiance"] for e in dirs],
                                       np.pi * np.asarray(s.directional.intensities), rtol=1e-6)
        else:
            assert not dirs
        if s.environment is None:
            assert not {"constant", "envmap"} & set(kinds)
        else:
            sh = np.asarray(s.environment.sh, np.float64)
            if "constant" in kinds:
                w = ref.sphere_directions(50)
                np.testing.assert_allclose(ref.sh_basis_reference(w) @ sh,
                                           np.tile(emitters[kinds.index("constant")]["radiance"], (50, 1)),
                                           rtol=1e-5)
            else:
                H, W = spec["envmap"].shape[:2]
                i, j = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
                t, ph = np.pi * (i + 0.5) / H, 2 * np.pi * (j + 0.5) / W
                w = np.stack([np.sin(t) * np.sin(ph), np.cos(t), -np.sin(t) * np.cos(ph)], -1).reshape(-1, 3)
                np.testing.assert_allclose(spec["envmap"].reshape(-1, 3), ref.sh_basis_reference(w) @ sh,
                                           rtol=1e-4, atol=1e-6)
                assert spec["envmap"].min() > 0
        verts = np.asarray(s.mesh.verts, np.float64)
        np.testing.assert_allclose(spec["reflectance"], float(s.material.kd) * np.asarray(s.mesh.colors), rtol=1e-6)
        np.testing.assert_allclose(spec["normals"], ref.vertex_normals_reference(verts, np.asarray(s.mesh.faces)),
                                   atol=1e-5)
        assert np.array_equal(spec["faces"], np.asarray(s.mesh.faces))
        for c, m in zip(p.cameras, spec["meta"]["cameras"]):
            assert m["fov_y"] == pytest.approx(np.degrees(2 * np.arctan(0.5 * float(c.sensor[0]) / float(c.focal))))
            np.testing.assert_allclose(m["eye"], np.asarray(c.eye), rtol=1e-6)
        assert float(s.ambient) == 0 and np.all(np.asarray(s.background) == 0)
        assert spec["meta"]["bsdf"]["type"] == ("diffuse" if p.surface == "lambertian" else "roughplastic")
        assert spec["meta"]["integrator"] == {"type": "path", "max_depth": 8} and spec["meta"]["spp"] == 256


def test_scenes_without_a_physical_counterpart_raise_named_errors(quick):
    s = next(p for p in quick if p.scene.lights.num_lights).scene
    with pytest.raises(js.SceneError, match="ambient"):
        P.mitsuba_spec(s.replace(ambient=np.float32(0.2), material=s.material.replace(ka=np.float32(0.1))),
                       [s.camera])
    plain = js.PointLights(positions=s.lights.positions, intensities=s.lights.intensities)
    with pytest.raises(js.SceneError, match="inverse_square"):
        P.mitsuba_spec(s.replace(lights=plain), [s.camera])
    neg = js.Environment(sh=np.asarray(js.Environment.from_function(lambda w: w[:, 1]).sh, np.float32))
    with pytest.raises(js.SceneError, match="negative"):
        P.mitsuba_spec(s.replace(environment=neg), [s.camera])
    with pytest.raises(js.OptionError, match="surface"):
        P.mitsuba_spec(s, [s.camera], surface="glass")
    with pytest.raises(js.OptionError, match="alpha"):
        P.mitsuba_spec(s, [s.camera], surface="roughplastic")
    wide = js.Camera(eye=s.camera.eye, target=s.camera.target, up=s.camera.up, focal=s.camera.focal,
                     sensor=np.array([1.0, 2.0], np.float32), resolution=(128, 128))
    with pytest.raises(js.SceneError, match="square pixels"):
        P.mitsuba_spec(s, [wide])


def test_sample_target_matches_the_unshadowed_model_where_lit():
    with open(os.path.join(SAMPLE, "truth.json")) as f:
        truth = json.load(f)
    target = np.load(os.path.join(SAMPLE, "target_linear.npy"))
    png = iio.imread(os.path.join(SAMPLE, "target.png"))
    assert target.dtype == np.float32 and target.shape == (96, 96, 3) and png.shape == (96, 96, 4)
    assert sum(os.path.getsize(os.path.join(SAMPLE, f)) for f in os.listdir(SAMPLE)) < 300_000
    scene = T.sample_scene(truth)
    image, frags = js.render_with_fragments(scene, shader="phong")
    model, mask = np.asarray(image, np.float64).mean(-1), np.asarray(frags.mask)
    alpha = png[..., 3] / 255.0
    # the same pixels: coverage centroids within a tenth of a pixel (a flip or shift would be pixels off)
    np.testing.assert_allclose(T._centroid(alpha), T._centroid(mask.astype(float)), atol=0.1)
    # the PNG is the sRGB of the un-premultiplied linear target
    straight = np.where(alpha[..., None] > 0, target / np.maximum(alpha[..., None], 1e-6), 0)
    covered = alpha > 0.99
    np.testing.assert_allclose(js.color.linear_to_srgb_numpy(straight)[covered] * 255, png[..., :3][covered],
                               atol=0.51)
    sel = T._erode(mask, 1) & (model > 0.05)
    ratio = target.astype(np.float64).mean(-1)[sel] / model[sel]
    lit = (ratio > 0.9) & (ratio < 1.2)
    assert lit.mean() > 0.4  # most of the directly lit surface is unshadowed ...
    assert 0.99 < np.median(ratio[lit]) < 1.05  # ... where Mitsuba adds only interreflections to the model
    assert (ratio < 0.5).mean() > 0.05  # and there are shadows


needs_mitsuba = pytest.mark.skipif(T.mitsuba_python() is None, reason="the Mitsuba venv is not installed "
                                   "(bash benchmarks/peers/setup.sh mitsuba)")


@needs_mitsuba
def test_mitsuba_direct_lighting_matches_jaxshade_and_the_cache_holds(tmp_path):
    kinds = ("point", "sky environment")
    scenes = [T._sphere_scene(k, (48, 48)) for k in kinds]
    specs = [P.mitsuba_spec(s, [s.camera], spp=256, integrator=T.DIRECT) for s in scenes]
    paths = [T.write_spec(spec, f"check-{i}", str(tmp_path)) for i, spec in enumerate(specs)]
    assert T.run_renderer(paths, quiet=True) > 0
    assert T.run_renderer(paths, quiet=True) == 0.0  # cached: nothing rendered again
    for k, s, path in zip(kinds, scenes, paths):
        t = T.load_target(k, path)
        image, frags = js.render_with_fragments(s, shader="phong")
        ours, mask = np.asarray(image, np.float64), np.asarray(frags.mask)
        sel = T._erode(mask, 2) & (ours.mean(-1) > 0.1 * ours.mean(-1).max())
        ratio = t.linear[0] / np.maximum(ours, 1e-6)
        rows = np.indices(mask.shape)[0]
        upper = rows < T._centroid(mask.astype(float))[0]
        for half in (upper, ~upper):  # each half on its own: a flipped environment brightens one, darkens the other
            assert abs(np.median(ratio[sel & half]) - 1) < 0.015, k
        assert np.abs(T._centroid(t.alpha[0]) - T._centroid(mask.astype(float))).max() < 0.1, k
    # make_targets: the arrays a fit takes, the PNG's alpha the coverage
    (t,) = T.make_targets([P.photo_problems(quick=True)[3]], out_dir=str(tmp_path), spp=8, quiet=True)
    assert t.linear.dtype == np.float32 and t.linear.shape == (1, 128, 128, 3)
    assert t.srgb.dtype == np.uint8 and t.srgb.shape == (1, 128, 128, 4) and t.alpha.shape == (1, 128, 128)
    assert 0.1 < t.alpha.mean() < 0.9 and np.array_equal(t.srgb[..., 3], np.round(t.alpha * 255).astype(np.uint8))
    assert np.all(t.linear[t.alpha == 0] == 0)
    table = T.plastic_diffuse_scale()
    np.testing.assert_allclose([table[str(a)][0] for a, _ in P.PLASTIC_DIFFUSE_SCALE],
                               [v for _, v in P.PLASTIC_DIFFUSE_SCALE], atol=1e-3)

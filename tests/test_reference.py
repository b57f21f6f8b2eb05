"""The jitted hard path against the independent NumPy reference (tests/reference.py).

What is compared, per pixel:

* the visible face id, wherever the pixel center is farther than ``EDGE_TOL``
  (1e-4 px) from the boundary of every face at or in front of the visible
  surface and the depth order is not within rounding of a tie;
* colors (within 1e-5 in float64, 1e-4 in float32) wherever the face ids agree;
* in float64 also the perspective-correct barycentrics and the depth.

Compile budget (see conftest): the full path ``render_with_fragments`` is
compiled once per dtype for the small scene class (phong, all terms); the other
shaders, term options and the classic color model are checked by shading the
very fragments that full path produced with ``jaxshade.shade`` + ``composite``
(the two stages ``render_with_fragments`` applies after rasterizing), all
variants of one shader in one jitted call. The opt-in ``slow`` tests run the
whole shader x terms matrix through ``render_with_fragments`` itself, and the
cat at 512 x 512 (and 128 x 128 in float64) with every shader.
"""
from __future__ import annotations

import functools

import conftest as C
import jax
import numpy as np
import pytest
import reference as ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxshade as js
from jaxshade.raster.hard import _rasterize_jit

SHADERS = ("flat", "gouraud", "phong", "texture")
TERM_OPTIONS = ("combined", "ambient", "diffuse", "specular", ("diffuse", "specular"))
ALL = ("ambient", "diffuse", "specular")
SCENES = tuple(C.SMALL_SCENES)


def _terms_tuple(terms):
    if terms == "combined":
        return ALL
    return (terms,) if isinstance(terms, str) else tuple(terms)


def _tid(terms):
    return terms if isinstance(terms, str) else "+".join(terms)


# ----------------------------------------------------------------------------- cached work


@functools.lru_cache(maxsize=None)
def scene_of(name, dtype):
    return C.SMALL_SCENES[name](dtype)


@functools.lru_cache(maxsize=None)
def ref_raster(name, dtype):
    return ref.rasterize_scene(scene_of(name, dtype))


@functools.lru_cache(maxsize=None)
def hard_path(name, dtype):
    """render_with_fragments(phong, combined) with the shared plan: (image, face_id, bary, depth) as NumPy."""
    return C.render_small(scene_of(name, dtype))


# (terms, tint_specular, gate_specular): the five term options in the main color model, then the classic
# model (tinted, ungated highlight) with all terms, the highlight alone, and ambient + highlight
VARIANTS = tuple((t, False, True) for t in TERM_OPTIONS) + tuple(
    (t, True, False) for t in ("combined", "specular", ("ambient", "specular")))


def _vid(v):
    terms, tint, _ = v
    return ("classic " if tint else "") + _tid(terms)


@functools.partial(jax.jit, static_argnames=("shader", "variants"))
def _shade_variants(scene, face_id, bary, *, shader, variants):
    """shade + composite (the stages render_with_fragments applies after rasterizing) for several
    terms / color models at once: one compile per shader instead of one per combination."""
    return [js.composite(js.shade(scene, face_id, bary, shader=shader, terms=_terms_tuple(t), tint_specular=tint,
                                  gate_specular=gate), face_id >= 0, scene.background)
            for t, tint, gate in variants]


def shade_variants(scene, face_id, bary, shader, variants=VARIANTS):
    """dict variant -> image [M, N, 3] (NumPy)."""
    imgs = _shade_variants(scene, face_id, bary, shader=shader, variants=variants)
    return {v: np.asarray(x) for v, x in zip(variants, imgs)}


def reference_image(scene, R, shader, variant):
    terms, tint, gate = variant
    return ref.render_reference(scene, shader, terms, tint_specular=tint, gate_specular=gate, raster=R).image


# ----------------------------------------------------------------------------- comparison


def assert_raster_matches(R: ref.RefRaster, fid, bary, depth, dtype, what=""):
    rel = R.reliable(C.EDGE_TOL, C.DEPTH_TIE_TOL[dtype])
    bad = (fid != R.face_id) & rel
    assert not bad.any(), (
        f"{what}: face id differs from the reference at {int(bad.sum())} unambiguous pixels, "
        f"first (row, col) {tuple(np.argwhere(bad)[0])}: jaxshade {fid[bad][0]}, reference {R.face_id[bad][0]}")
    same = (fid == R.face_id) & (fid >= 0)
    tol = C.TOL[dtype]
    db = np.abs(bary - R.bary)[same]
    assert db.size == 0 or db.max() <= tol["bary"], f"{what}: barycentrics off by {db.max():.3g}"
    dz = (np.abs(depth - R.depth) / np.maximum(R.depth, 1e-300))[same]
    assert dz.size == 0 or dz.max() <= tol["depth"], f"{what}: depth off by {dz.max():.3g} (relative)"
    assert np.all(depth[fid < 0] == 0) and np.all(np.isfinite(depth)) and np.all(np.isfinite(bary))
    return same


def assert_image_matches(R: ref.RefRaster, fid, img, ref_img, dtype, what=""):
    assert np.all(np.isfinite(img)) and img.min() >= 0 and img.max() <= 1, f"{what}: image not finite in [0, 1]"
    same = fid == R.face_id
    err = np.abs(img - ref_img).max(axis=-1)
    err = np.where(same, err, 0)
    tol = C.TOL[dtype]["color"]
    assert err.max() <= tol, (f"{what}: color differs from the reference by {err.max():.3g} > {tol} at (row, col) "
                              f"{tuple(np.unravel_index(np.argmax(err), err.shape))}")


# ----------------------------------------------------------------------------- the hard path itself


@pytest.mark.parametrize("name", SCENES)
def test_hard_path_matches_reference(name, fdtype):
    """render_with_fragments (phong, all terms): face ids, barycentrics, depth and colors."""
    img, fid, bary, depth = hard_path(name, fdtype)
    R = ref_raster(name, fdtype)
    assert_raster_matches(R, fid, bary, depth, fdtype, name)
    ref_img = ref.render_reference(scene_of(name, fdtype), "phong", "combined", raster=R).image
    assert_image_matches(R, fid, img, ref_img, fdtype, name)
    assert (R.face_id >= 0).sum() > 0


@pytest.mark.parametrize("name", ["soup0", "mesh1", "near_plane", "intersecting"])
def test_off_center_camera_matches_reference(name, x64):
    """A principal point off the image center (sensor units (0.21, -0.13): ~(+4.5, -2.6) pixels), against the
    reference's own K projection and K^-1 rays: face ids, barycentrics, depth and colors (the same program as
    the centered scenes: the principal point is data)."""
    scene = scene_of(name, np.float64)
    scene = scene.replace(camera=scene.camera.replace(principal=np.array([0.21, -0.13])))
    img, fid, bary, depth = C.render_small(scene)
    R = ref.rasterize_scene(scene)
    assert_raster_matches(R, fid, bary, depth, np.float64, name)
    assert_image_matches(R, fid, img, ref.render_reference(scene, "phong", "combined", raster=R).image, np.float64,
                         name)
    assert not np.array_equal(fid, ref_raster(name, np.float64).face_id)  # the shift shows


def test_reference_scenes_exercise_what_they_claim(x64):
    """Guard the test scenes: overlaps, intersections, clipping, inside views really happen."""
    counts = {n: ref_raster(n, np.float64).count.max() for n in SCENES}
    assert counts["intersecting"] >= 3 and counts["soup0"] >= 3 and counts["closed_outside"] == 2
    R = ref_raster("closed_inside", np.float64)
    assert np.all(R.face_id >= 0) and np.all(R.count == 1)  # surrounded: every pixel sees exactly one wall
    R = ref_raster("near_plane", np.float64)
    a = ref.scene_arrays(scene_of("near_plane", np.float64))
    visible = set(np.unique(R.face_id[R.face_id >= 0]))
    assert {0, 1, 3, 4, 5} <= visible and 2 not in visible  # face 2 is entirely behind the camera
    assert a["verts"][:21, 2].min() < 0 < a["verts"][:21, 2].max()
    # the piercing pair of "intersecting" is seen in front at both ends
    R = ref_raster("intersecting", np.float64)
    assert {0, 1, 2, 3, 4} <= set(np.unique(R.face_id[R.face_id >= 0]))


# all shaders in float64 with every variant; in float32 the shaders other than phong (whose float32
# combined image is checked by the hard-path test above) with a subset of the variants
SHADING_CASES = tuple((s, np.float64) for s in SHADERS) + tuple((s, np.float32) for s in ("flat", "gouraud", "texture"))
F32_VARIANTS = (VARIANTS[0], VARIANTS[3], VARIANTS[5])  # main combined, main specular only, classic combined


@pytest.mark.parametrize("shader, dtype", SHADING_CASES, ids=[f"{np.dtype(d).name}-{s}" for s, d in SHADING_CASES])
def test_shaders_and_terms_match_reference(shader, dtype):
    """Every shader x term option, main and classic color model (float64; a subset in float32), on every
    small scene, shading the hard path's own fragments."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", dtype == np.float64)
    try:
        _check_shading(shader, dtype, VARIANTS if dtype == np.float64 else F32_VARIANTS)
    finally:
        jax.config.update("jax_enable_x64", old)


def _check_shading(shader, dtype, variants):
    for name in SCENES:
        sc = scene_of(name, dtype)
        img0, fid, bary, _ = hard_path(name, dtype)
        R = ref_raster(name, dtype)
        imgs = shade_variants(sc, fid, bary, shader, variants)
        if shader == "phong":  # the composed stages reproduce render_with_fragments bit for bit
            assert np.array_equal(imgs[VARIANTS[0]], img0), name
        for v, img in imgs.items():
            assert_image_matches(R, fid, img, reference_image(sc, R, shader, v), dtype, f"{name} {shader} {_vid(v)}")


def test_color_models_differ_where_expected(x64):
    """Guard the test scenes: the classic model (tinted, ungated highlight) really changes pixels."""
    for name in ("soup0", "closed_inside"):
        sc, R = scene_of(name, np.float64), ref_raster(name, np.float64)
        main = reference_image(sc, R, "phong", ("combined", False, True))
        classic = reference_image(sc, R, "phong", ("combined", True, False))
        assert np.abs(main - classic).max() > 1e-2, name


def test_texture_clamp_matches_reference(x64):
    v = ("combined", False, True)
    for name in ("soup0", "mesh0", "closed_outside"):
        sc = scene_of(name, np.float64)
        sc = sc.replace(mesh=sc.mesh.replace(texture_wrap="clamp"))
        _, fid, bary, _ = hard_path(name, np.float64)
        img = shade_variants(sc, fid, bary, "texture", (v,))[v]
        R = ref_raster(name, np.float64)
        ref_img = reference_image(sc, R, "texture", v)
        assert_image_matches(R, fid, img, ref_img, np.float64, f"{name} clamp")
        repeat = ref.render_reference(scene_of(name, np.float64), "texture", "combined", raster=R).image
        assert np.abs(repeat - ref_img).max() > 1e-2  # uvs outside [0, 1] occur: the modes differ


def test_exact_depth_ties_go_to_the_lowest_face_index():
    """Faces 2 and 3 duplicate faces 0 and 1 exactly (own vertices, other colors): they must never show."""
    img, fid, _, _ = hard_path("duplicate_tie", np.float32)
    R = ref_raster("duplicate_tie", np.float32)
    assert np.array_equal(fid, R.face_id)
    assert set(np.unique(fid)) == {-1, 0, 1}
    assert np.sum(R.count >= 3) > 0  # the duplicates do overlap (and tie) somewhere


# ----------------------------------------------------------------------------- the cat scene


@functools.lru_cache(maxsize=None)
def cat(resolution, dtype):
    sc = js.cat_scene(resolution, dtype=dtype)
    return sc, ref.rasterize_scene(sc)


def _check_cat(resolution, dtype, shaders):
    sc, R = cat(resolution, dtype)
    n_covered = 0
    for shader in shaders:
        img, fr = js.render_with_fragments(sc, shader=shader)
        img, fid, bary, depth = (np.asarray(x) for x in (img, fr.face_id, fr.bary, fr.depth))
        assert_raster_matches(R, fid, bary, depth, dtype, f"cat {resolution} {shader}")
        ref_img = ref.render_reference(sc, shader, "combined", raster=R).image
        assert_image_matches(R, fid, img, ref_img, dtype, f"cat {resolution} {shader}")
        n_covered = int((fid >= 0).sum())
    return sc, R, n_covered


def test_cat_128():
    """The cat in the default float32 through the full path with the texture shader (phong lighting,
    vertex normals, bilinear texture). Float64, all shaders, and 512 x 512: the slow tests."""
    _, _, n = _check_cat((128, 128), np.float32, ("texture",))
    assert n > 500


@pytest.mark.slow
def test_cat_128_float64(x64):
    _check_cat((128, 128), np.float64, SHADERS)


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ("float32", "float64"))
def test_cat_512(dtype):
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", dtype == "float64")
    try:
        _, R, n = _check_cat((512, 512), np.dtype(dtype).type, SHADERS)
        assert n > 10000
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.mark.slow
@pytest.mark.parametrize("shader", SHADERS)
@pytest.mark.parametrize("terms", TERM_OPTIONS, ids=_tid)
def test_full_matrix_through_render_with_fragments(shader, terms, x64):
    """The whole shader x terms matrix through render_with_fragments itself (one full compile each)."""
    for name in SCENES:
        sc = scene_of(name, np.float64)
        img, fid, bary, depth = C.render_small(sc, shader=shader, terms=terms)
        R = ref_raster(name, np.float64)
        assert_raster_matches(R, fid, bary, depth, np.float64, name)
        ref_img = ref.render_reference(sc, shader, terms, raster=R).image
        assert_image_matches(R, fid, img, ref_img, np.float64, f"{name} {shader} {_tid(terms)}")


# ----------------------------------------------------------------------------- paths and order


@pytest.mark.parametrize("name", ("soup0", "soup2", "mesh1", "intersecting", "near_plane", "closed_outside",
                                  "closed_inside", "grid_jitter"))
def test_windowed_and_dense_paths_agree(name):
    """_rasterize_jit with a plan (windowed, what render uses) and without (dense fallback): identical."""
    sc = scene_of(name, np.float32)
    _, fid, bary, depth = hard_path(name, np.float32)
    dense = _rasterize_jit(sc.mesh.verts, sc.mesh.faces, sc.camera, None)
    assert np.array_equal(np.asarray(dense.face_id), fid)
    assert np.array_equal(np.asarray(dense.bary), bary)
    assert np.array_equal(np.asarray(dense.depth), depth)
    assert int(dense.dropped) == 0


def _permuted(sc, seed):
    F = C.real_faces(sc)
    perm = np.concatenate([np.random.default_rng(seed).permutation(F), np.arange(F, C.F_PAD)])
    faces = np.asarray(sc.mesh.faces)[perm]
    face_uvs = np.asarray(sc.mesh.face_uvs)[perm]
    return sc.replace(mesh=sc.mesh.replace(faces=faces, face_uvs=face_uvs)), perm


ORDER_SCENES = ("soup0", "mesh0", "mesh1", "intersecting", "near_plane", "closed_outside", "closed_inside",
                "grid_jitter", "sphere")


@pytest.mark.parametrize("name", ORDER_SCENES)
def test_fragments_do_not_depend_on_face_order(name):
    sc = scene_of(name, np.float32)
    img, fid, bary, depth = hard_path(name, np.float32)
    sc2, perm = _permuted(sc, 1)
    img2, fid2, bary2, depth2 = C.render_small(sc2)
    assert np.array_equal(np.where(fid2 >= 0, perm[np.maximum(fid2, 0)], -1), fid)
    assert np.array_equal(bary2, bary) and np.array_equal(depth2, depth)
    # flat shading uses no per-vertex sums: bit-identical
    f1 = shade_variants(sc, fid, bary, "flat")
    f2 = shade_variants(sc2, fid2, bary2, "flat")
    assert all(np.array_equal(f1[v], f2[v]) for v in VARIANTS)
    # phong: equal up to float rounding
    assert np.abs(img2 - img).max() <= 1e-5


@pytest.mark.xfail(strict=True, reason="known, documented limitation (docs/concepts.md, 'Two coverage modes'): vertex "
                   "normals are float sums in face-list order, so permuting faces changes phong/gouraud colors "
                   "by <= 2e-6 in float32; coverage, depth and barycentrics are bit-identical under permutation "
                   "(asserted by the tests above). Strict, so an order-independent sum will flag this test.")
def test_phong_image_bit_identical_under_face_permutation():
    diffs = []
    for name in ORDER_SCENES:
        img, *_ = hard_path(name, np.float32)
        img2, *_ = C.render_small(_permuted(scene_of(name, np.float32), 1)[0])
        diffs.append(np.abs(img2 - img).max())
    assert max(diffs) == 0, diffs


# ----------------------------------------------------------------------------- exact fill rule, property based


coord = st.integers(min_value=-16, max_value=144).map(lambda k: k / 4.0)  # quarter pixels in [-4, 36]


@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(*(coord,) * 6), min_size=1, max_size=10))
def test_exact_fill_rule_and_ties_on_quantized_coplanar_triangles(tris):
    """Coplanar triangles with quarter-pixel vertices: every edge test and every depth is exact, so the hard
    path (dense fallback) must match the reference at *every* pixel, ambiguous ones included: the fill rule
    decides pixel centers on edges and vertices, and the lowest face index wins every (exact) depth tie."""
    pts = np.array(tris, float).reshape(-1, 3, 2)
    verts = np.concatenate([pts[..., 0:1] - C.RES[1] / 2, C.RES[0] / 2 - pts[..., 1:2],
                            np.zeros(pts.shape[:2] + (1,))], -1).reshape(-1, 3)
    faces = np.arange(len(verts)).reshape(-1, 3)
    sc = C.make_scene(verts, faces, dtype=np.float32, **C.pixel_plane_camera())
    fr = _rasterize_jit(sc.mesh.verts, sc.mesh.faces, sc.camera, None)
    R = ref.rasterize_scene(sc)
    assert np.array_equal(np.asarray(fr.face_id), R.face_id)

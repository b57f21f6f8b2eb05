"""Analytic checks of the hard path: values and coverage known in closed form.

The scenes come from the small scene class in conftest (shared compiles).
"""
from __future__ import annotations

import conftest as C
import numpy as np
import pytest
import reference as ref

import jaxshade as js

INV_SQRT2 = 1.0 / np.sqrt(2.0)


def test_lambert_at_45_degrees_gives_inv_sqrt2(fdtype):
    """A large white quad facing the camera, one far light at 45 degrees, kd = 1, ka = ks = 0."""
    sc = C.lambert_quad(fdtype)
    img, fid, _, _ = C.render_small(sc)
    assert np.all(fid >= 0)  # the quad fills the image
    tol = 1e-6 if fdtype == np.float64 else 2e-6  # the light is 1e7 away: direction varies by < 2e-6 rad
    np.testing.assert_allclose(img, INV_SQRT2, atol=tol, rtol=0)


def test_sphere_lit_head_on_peaks_at_its_center(fdtype):
    """Light at the eye, sphere centered on the optical axis: brightest at the image center, dimming outwards."""
    sc = C.lit_sphere(fdtype)
    img, fid, _, _ = C.render_small(sc)
    M, N = C.RES
    lum = img.mean(axis=-1)
    lum = np.where(fid >= 0, lum, -1)
    i, j = np.unravel_index(np.argmax(lum), lum.shape)
    # the image center (16, 16) is a pixel corner: the peak is one of the four pixels around it
    assert abs(i + 0.5 - M / 2) <= 0.5 and abs(j + 0.5 - N / 2) <= 0.5, (i, j)
    assert 0.88 <= lum.max() <= 0.9 + 1e-6  # kd = 0.9, cos = 1 at the center (up to the facet interpolation)
    # mean brightness over rings around the center decreases with the radius
    yy, xx = np.mgrid[0:M, 0:N] + 0.5
    r = np.hypot(yy - M / 2, xx - N / 2)
    inside = fid >= 0
    rings = [lum[inside & (r >= a) & (r < a + 2)].mean() for a in range(0, 10, 2)]
    assert np.all(np.diff(rings) < 0), rings
    # the image is symmetric up to the icosphere's facets
    assert np.abs(lum[inside].mean() - 0.9 * 2 / 3) < 0.05  # mean of cos over a disk seen head-on is 2/3


def _grid_checks(sc, pxy, min_on_vertex, min_on_edge):
    img, fid, _, _ = C.render_small(sc)
    R = ref.rasterize_scene(sc)
    F = C.real_faces(sc)
    # the construction really puts pixel centers on vertices and on edges
    on_vertex = np.isin(pxy[:, 0] - 0.5, np.arange(C.RES[1])) & np.isin(pxy[:, 1] - 0.5, np.arange(C.RES[0]))
    assert on_vertex.sum() >= min_on_vertex
    assert np.sum(R.clearance == 0) >= min_on_edge
    # reference fill rule: every pixel center exactly once, counted per raster triangle
    assert np.all(R.count == 1) and np.all(R.raster_count == 1)
    # jaxshade: every pixel covered, by the same triangle as the reference (exact arithmetic: no exclusions)
    assert np.all(fid >= 0)
    assert np.array_equal(fid, R.face_id)
    # no double coverage in jaxshade itself: two complementary halves of the faces cover disjoint pixel sets
    faces = np.asarray(sc.mesh.faces)
    masks = []
    for keep in (np.arange(C.F_PAD) % 2 == 0, np.arange(C.F_PAD) % 2 == 1):
        half = np.where((keep & (np.arange(C.F_PAD) < F))[:, None], faces, 0)
        sch = sc.replace(mesh=sc.mesh.replace(faces=half, face_uvs=half))
        _, fh, _, _ = C.render_small(sch)
        masks.append(fh >= 0)
        assert np.array_equal(fh[fh >= 0], fid[fh >= 0])
    assert not np.any(masks[0] & masks[1]) and np.all(masks[0] | masks[1])
    assert masks[0].sum() > 300 and masks[1].sum() > 300


def test_watertight_grid_covers_every_pixel_exactly_once(fdtype):
    """Vertices on pixel centers, horizontal, vertical and diagonal edges through pixel centers."""
    _grid_checks(*C.grid(dtype=fdtype), min_on_vertex=64, min_on_edge=500)


def test_jittered_watertight_grid_covers_every_pixel_exactly_once():
    """Irregular interior vertices on quarter pixels (exact), so many centers lie on slanted edges."""
    sc, pxy = C.grid(jitter=1.6, seed=4, dtype=np.float32)
    _grid_checks(sc, pxy, min_on_vertex=0, min_on_edge=20)


def test_cat_head_right_tail_top_left():
    sc = js.cat_scene((128, 128))
    _, fr = js.render_with_fragments(sc, shader="texture")
    covered = np.asarray(fr.face_id) >= 0
    M, N = covered.shape
    ii, jj = np.nonzero(covered)
    assert len(ii) > 500
    top, bottom, left, right = ii.min(), ii.max(), jj.min(), jj.max()
    # the tail: the topmost covered pixels are left of the image center and of the cat's mass
    tail = covered & (np.arange(M)[:, None] <= top + 0.15 * (bottom - top))
    tail_cols = np.nonzero(tail)[1]
    assert tail_cols.mean() < N / 2 and tail_cols.mean() < jj.mean(), (tail_cols.mean(), jj.mean())
    # the head: the rightmost covered region is in the upper half, above the lowest part (the paws)
    head = covered & (np.arange(N)[None, :] >= right - 0.15 * (right - left))
    head_rows = np.nonzero(head)[0]
    assert head_rows.mean() < M / 2 and head_rows.max() < bottom - 0.2 * (bottom - top), (head_rows, bottom)


def test_hard_images_are_bit_stable():
    """Two renders of freshly built, equal scenes give identical bits (no nondeterministic reductions)."""
    for name in ("soup0", "closed_inside", "near_plane"):
        a = C.render_small(C.SMALL_SCENES[name](np.float32))
        b = C.render_small(C.SMALL_SCENES[name](np.float32))
        for x, y in zip(a, b):
            assert np.array_equal(x, y), name
    sc = js.cat_scene((128, 128))
    i1, f1 = js.render_with_fragments(sc, shader="texture")
    i2, f2 = js.render_with_fragments(js.cat_scene((128, 128)), shader="texture")
    assert np.array_equal(np.asarray(i1), np.asarray(i2))
    assert np.array_equal(np.asarray(f1.face_id), np.asarray(f2.face_id))
    assert np.array_equal(np.asarray(f1.bary), np.asarray(f2.bary))


@pytest.mark.parametrize("winding", ("ccw", "cw"))
def test_fill_rule_on_an_axis_aligned_square(winding):
    """A square with corners on pixel centers (4.5, 4.5) .. (8.5, 8.5), either winding.

    The fill rule owns an edge that, directed with the triangle on its left in the arithmetic sense
    (cross(edge, interior) > 0 in pixel coordinates, y down), points down or exactly right. On screen
    that means the *top* and the *right* edges of a shape are drawn, its bottom and left edges are not:
    rows 4..7 and columns 5..8.
    """
    pxy = np.array([[4.5, 4.5], [8.5, 4.5], [8.5, 8.5], [4.5, 8.5]])
    faces = [[0, 1, 2], [0, 2, 3]] if winding == "ccw" else [[0, 2, 1], [0, 3, 2]]
    verts = np.stack([pxy[:, 0] - C.RES[1] / 2, C.RES[0] / 2 - pxy[:, 1], np.zeros(4)], -1)
    sc = C.make_scene(verts, faces, dtype=np.float32, **C.pixel_plane_camera())
    _, fid, _, _ = C.render_small(sc)
    expected = np.zeros(C.RES, bool)
    expected[4:8, 5:9] = True
    assert np.array_equal(fid >= 0, expected)
    assert np.array_equal(ref.rasterize_scene(sc).face_id >= 0, expected)

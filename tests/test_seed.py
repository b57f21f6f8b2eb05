"""The classic compatibility layer (jaxshade.seed) against hand computations and the core pipeline."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import jaxshade
from jaxshade import seed
from jaxshade.scenes import data_path

OPTIONS = ("Combined", "Ambient", "Diffusion", "Specular")
TERMS = {"Combined": ("ambient", "diffuse", "specular"), "Ambient": ("ambient",), "Diffusion": ("diffuse",),
         "Specular": ("specular",)}
RES = 64


# ----------------------------------------------------------------------------- a NumPy reference

def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 0, v / np.where(n > 0, n, 1), 0)


def np_light(P, Nrm, C, eye, lpos, lint, ka, kd, ks, n, Ia, option="Combined", clip=True):
    """The assignment's formula, written out: c * (ka Ia + sum_j I_j (kd max(N.L,0) + ks max(R.V,0)^n))."""
    P, Nrm, C = (np.asarray(x, np.float64) for x in (P, Nrm, C))
    N = _unit(Nrm)
    V = _unit(np.asarray(eye, np.float64) - P)
    total = np.zeros(np.broadcast_shapes(P.shape, N.shape, C.shape))
    if option in ("Combined", "Ambient"):
        total = total + ka * np.asarray(Ia, np.float64)
    for lp, li in zip(np.asarray(lpos, np.float64).reshape(-1, 3), np.asarray(lint, np.float64).reshape(-1, 3)):
        L = _unit(lp - P)
        nl = np.sum(N * L, -1, keepdims=True)
        if option in ("Combined", "Diffusion"):
            total = total + li * kd * np.maximum(nl, 0)
        if option in ("Combined", "Specular"):
            R = 2 * nl * N - L
            total = total + li * ks * np.maximum(np.sum(R * V, -1, keepdims=True), 0) ** n
    out = C * total
    return np.clip(out, 0, 1) if clip else out


def np_vertex_normals(V, F):
    acc = np.zeros_like(V)
    for a, b, c in F:
        nf = np.cross(_unit(V[b] - V[a]), _unit(V[c] - V[a]))
        acc[[a, b, c]] += nf
    return _unit(acc)


# ----------------------------------------------------------------------------- light

PT = np.array([0.1, -0.2, 0.0])
NRM = np.array([0.0, 0.0, 1.0])
COL = np.array([0.9, 0.5, 0.25])
EYE = np.array([1.0, 2.0, 6.0])
MAT = dict(ka=0.1, kd=0.8, ks=0.6, n=5.0)
IA = np.array([0.2, 0.3, 0.4])


def _seed_light(P, N, C, lpos, lint, option="Combined", eye=EYE, mat=MAT, Ia=IA):
    return np.asarray(seed.light(P, N, C, eye, mat["ka"], mat["kd"], mat["ks"], mat["n"], lpos, lint, Ia, option))


def test_light_each_term_by_hand():
    lp, li = np.array([2.0, 1.0, 4.0]), np.array([0.7, 0.6, 0.5])
    L = (lp - PT) / np.linalg.norm(lp - PT)
    V = (EYE - PT) / np.linalg.norm(EYE - PT)
    R = 2 * L[2] * NRM - L
    amb = COL * 0.1 * IA
    dif = COL * li * 0.8 * L[2]
    spe = COL * li * 0.6 * max(R @ V, 0) ** 5.0
    assert L[2] > 0 and R @ V > 0
    want = {"Ambient": amb, "Diffusion": dif, "Specular": spe, "Combined": np.clip(amb + dif + spe, 0, 1)}
    for option in OPTIONS:
        got = _seed_light(PT, NRM, COL, lp, li, option)
        assert got.shape == (1, 3)
        np.testing.assert_allclose(got[0], want[option], rtol=1e-5, atol=1e-6, err_msg=option)


def test_light_multiple_lights_in_every_layout():
    lpos = [np.array([2.0, 1.0, 4.0]), np.array([-3.0, 0.5, 1.0]), np.array([0.0, 5.0, 0.5])]
    lint = [np.array([1.0, 1.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.94, 0.75, 0.44])]
    want = np_light(PT, NRM, COL, EYE, lpos, lint, **MAT, Ia=IA)
    np.testing.assert_allclose(_seed_light(PT, NRM, COL, lpos, lint)[0], want, rtol=1e-5)
    # the sum over lights is the sum of the single-light unclipped terms
    single = sum(np_light(PT, NRM, COL, EYE, p, i, **MAT, Ia=0 * IA, clip=False) for p, i in zip(lpos, lint))
    np.testing.assert_allclose(want, np.clip(single + COL * 0.1 * IA, 0, 1), rtol=1e-12)
    same = [_seed_light(PT, NRM, COL, np.stack(lpos), np.stack(lint)),  # L x 3 (square: rows)
            _seed_light(PT, NRM, COL, [p.reshape(3, 1) for p in lpos], [i.reshape(3, 1) for i in lint])]
    for got in same:
        np.testing.assert_allclose(got[0], want, rtol=1e-5)
    # two lights as 3 x L columns
    two = np_light(PT, NRM, COL, EYE, lpos[:2], lint[:2], **MAT, Ia=IA)
    got = _seed_light(PT.reshape(3, 1), NRM, COL, np.stack(lpos[:2]).T, np.stack(lint[:2]).T)
    np.testing.assert_allclose(got[0], two, rtol=1e-5)


def test_light_clips_only_the_final_sum():
    lp = np.array([0.0, 0.0, 3.0])
    bright = _seed_light(PT, NRM, [1.0, 1.0, 1.0], lp, [5.0, 5.0, 5.0], eye=np.array([0.0, 0.0, 5.0]))
    np.testing.assert_array_equal(bright, np.ones((1, 3), np.float32))
    # a dark color keeps the unclipped product below 1
    dim = _seed_light(PT, NRM, [0.05, 0.0, 0.1], lp, [5.0, 5.0, 5.0], eye=np.array([0.0, 0.0, 5.0]))
    want = np_light(PT, NRM, [0.05, 0.0, 0.1], [0, 0, 5.0], lp, [5.0] * 3, **MAT, Ia=IA, clip=False)
    assert 0 < want.max() < 1
    np.testing.assert_allclose(dim[0], want, rtol=1e-5)


def test_light_negative_cosines_give_nothing():
    behind = np.array([0.3, 0.2, -4.0])  # N.L < 0, and R.V < 0 for an eye above
    for option in ("Diffusion", "Specular"):
        got = _seed_light(PT, NRM, COL, behind, [1.0, 1.0, 1.0], option, eye=np.array([0.0, 0.0, 5.0]))
        np.testing.assert_array_equal(got, np.zeros((1, 3), np.float32))
    # classic model: no N.L gate -- a grazing light behind the surface still gives a highlight
    P0 = np.zeros(3)
    lp, eye = np.array([1.0, 0.0, -0.1]), np.array([-5.0, 0.0, 1.0])
    L = _unit(lp - P0)
    R = 2 * (L @ NRM) * NRM - L
    assert L @ NRM < 0 and R @ _unit(eye) > 0
    got = _seed_light(P0, NRM, COL, lp, [1.0, 1.0, 1.0], "Specular", eye=eye)
    np.testing.assert_allclose(got[0], COL * 0.6 * (R @ _unit(eye)) ** 5.0, rtol=1e-5)
    assert np.all(got > 0)


def test_light_many_points_in_rows_and_columns():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(5, 3))
    N = rng.normal(size=(5, 3))
    C = rng.uniform(size=(5, 3))
    lpos, lint = np.array([[2.0, 1.0, 4.0], [-3.0, 0.5, 1.0]]), np.array([[1.0, 1.0, 1.0], [1.0, 0.2, 0.0]])
    want = np_light(P, N, C, EYE, lpos, lint, **MAT, Ia=IA)
    rows = _seed_light(P, N, C, lpos, lint)
    cols = _seed_light(P.T, N.T, C.T, lpos, lint)
    assert rows.shape == (5, 3) and cols.shape == (3, 5)
    np.testing.assert_allclose(rows, want, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(cols.T, want, rtol=1e-4, atol=1e-6)
    # one color for all points; a square array is read as rows
    np.testing.assert_allclose(_seed_light(P[:3], N[:3], COL, lpos, lint),
                               np_light(P[:3], N[:3], COL, EYE, lpos, lint, **MAT, Ia=IA), rtol=1e-4, atol=1e-6)


@pytest.fixture
def x64():
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)


def test_light_float64(x64):
    lpos = np.array([[2.0, 1.0, 4.0], [-3.0, 0.5, 1.0]])
    got = seed.light(PT, NRM, COL, EYE, 0.1, 0.8, 0.6, 5.0, lpos, np.ones((2, 3)) * 0.4, IA, "Combined")
    assert got.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(got)[0], np_light(PT, NRM, COL, EYE, lpos, np.ones((2, 3)) * 0.4, **MAT,
                                                            Ia=IA), rtol=1e-12)


@pytest.mark.parametrize("bad", ["combined", "Diffuse", "All", None, ""])
def test_invalid_light_option_raises(bad):
    with pytest.raises(jaxshade.OptionError, match="'Combined', 'Ambient', 'Diffusion', 'Specular'"):
        seed.light(PT, NRM, COL, EYE, 0.1, 0.8, 0.6, 5.0, [1.0, 2, 3], [1.0, 1, 1], IA, bad)


def test_light_layout_errors():
    with pytest.raises(jaxshade.SceneError, match="point"):
        seed.light(np.zeros((4, 2)), NRM, COL, EYE, 0.1, 0.8, 0.6, 5.0, [1.0, 2, 3], [1.0, 1, 1], IA)
    with pytest.raises(jaxshade.SceneError, match="same number of lights"):
        seed.light(PT, NRM, COL, EYE, 0.1, 0.8, 0.6, 5.0, np.ones((2, 3)), np.ones((3, 3)), IA)


# ----------------------------------------------------------------------------- normals

def test_calculate_normals_tetrahedron_by_hand():
    # vertex 4 is unused (like the cat's dummy vertex 0)
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]], np.float64).T  # 3 x 5
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]).T  # 3 x 4, outward
    # face normals n(AB) x n(AC): -z, -y, -x (right angles at A) and (1,1,1)/2 (sin 60 = sqrt(3)/2)
    s = 1 / np.sqrt(3)
    want = np.array([[-s, -s, -s], [s, -s, -s], [-s, s, -s], [-s, -s, s], [0, 0, 0]]).T
    got = np.asarray(seed.calculate_normals(V, F))
    assert got.shape == (3, 5)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(seed.calculate_normals(V.T, F.T)), want, atol=1e-6)  # row layouts


def test_calculate_normals_cube_by_hand():
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float64)
    quads = {  # CCW seen from outside, with the outward axis normal
        (0, 1, 3, 2): (-1, 0, 0), (4, 6, 7, 5): (1, 0, 0), (0, 4, 5, 1): (0, -1, 0),
        (2, 3, 7, 6): (0, 1, 0), (0, 2, 6, 4): (0, 0, -1), (1, 5, 7, 3): (0, 0, 1)}
    faces, want = [], np.zeros((8, 3))
    for (a, b, c, d), nrm in quads.items():
        # each triangle starts at its right-angle corner, so n(AB) x n(AC) is the unit axis normal
        for tri in ((b, c, a), (d, a, c)):
            faces.append(tri)
            want[list(tri)] += nrm
    want = want / np.linalg.norm(want, axis=1, keepdims=True)
    F = np.array(faces).T  # 3 x 12
    got = np.asarray(seed.calculate_normals(corners.T, F))
    np.testing.assert_allclose(got.T, want, atol=1e-6)
    np.testing.assert_allclose(got.T, np_vertex_normals(corners, np.array(faces)), atol=1e-6)
    # every corner normal points away from the center
    assert np.all(np.sign(got.T) == np.sign(corners - 0.5))


def test_calculate_normals_rejects_bad_indices():
    V = np.eye(3)
    with pytest.raises(jaxshade.SceneError, match="0-based"):
        seed.calculate_normals(V, np.array([[1], [2], [3]]))


# ----------------------------------------------------------------------------- texture helpers

TEX = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3) / 20.0  # h = 2, w = 3


def test_bilerp_corners_and_centers():
    cases = {(0.0, 0.0): TEX[0, 0], (1.0, 0.0): TEX[0, 2], (0.0, 1.0): TEX[1, 0], (1.0, 1.0): TEX[1, 2],
             (0.5, 0.0): TEX[0, 1], (0.5, 0.5): (TEX[0, 1] + TEX[1, 1]) / 2,
             (0.25, 0.5): TEX[:, :2].mean(axis=(0, 1)), (0.75, 0.25): 0.75 * (TEX[0, 1] + TEX[0, 2]) / 2
             + 0.25 * (TEX[1, 1] + TEX[1, 2]) / 2}
    for uv, want in cases.items():
        got = np.asarray(seed.bilerp(np.array(uv), TEX))
        assert got.shape == (3,)
        np.testing.assert_allclose(got, want, atol=1e-6, err_msg=str(uv))
    uvs = np.array(list(cases))  # K x 2 rows and 2 x K columns
    want = np.stack(list(cases.values()))
    np.testing.assert_allclose(np.asarray(seed.bilerp(uvs, TEX)), want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(seed.bilerp(uvs.T, TEX)).T, want, atol=1e-6)
    u8 = (TEX * 255 / TEX.max()).round().astype(np.uint8)
    np.testing.assert_allclose(np.asarray(seed.bilerp([1.0, 1.0], u8)), u8[1, 2] / 255.0, atol=1e-6)


def test_bilerp_nan_and_out_of_range():
    got = np.asarray(seed.bilerp(np.array([[np.nan, 0.5], [0.2, np.inf], [np.nan, np.nan], [-np.inf, 0.7]]), TEX))
    # any non-finite component: the whole uv samples at (0, 0), texel [0, 0] (jaxshade.texture)
    np.testing.assert_allclose(got, np.broadcast_to(TEX[0, 0], got.shape), atol=1e-6)
    # clamp by default (the assignment's [0, 1] range); repeat on request
    np.testing.assert_allclose(np.asarray(seed.bilerp([1.5, -0.5], TEX)), TEX[0, 2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(seed.bilerp([1.5, 0.0], TEX, wrap="repeat")), TEX[0, 1], atol=1e-6)


def test_barycentric_coordinates():
    rng = np.random.default_rng(1)
    for dim in (2, 3):
        p1, p2, p3 = rng.normal(size=(3, dim))
        w = rng.dirichlet([1, 1, 1], size=20)
        pts = w @ np.stack([p1, p2, p3])
        l1, l2, l3 = (np.asarray(x) for x in seed.barycentric_coordinates(pts, p1, p2, p3))
        np.testing.assert_allclose(l1 + l2 + l3, 1, atol=1e-6)
        np.testing.assert_allclose(np.stack([l1, l2, l3], -1), w, atol=1e-4)
        np.testing.assert_allclose(l1[:, None] * p1 + l2[:, None] * p2 + l3[:, None] * p3, pts, atol=1e-5)
        # inside: the assignment's unsigned area ratios
        cr = lambda a, b: np.linalg.norm(np.cross(np.pad(a, (0, 3 - dim)), np.pad(b, (0, 3 - dim))))  # noqa: E731
        q = pts[0]
        np.testing.assert_allclose(l1[0], cr(p2 - q, p3 - q) / cr(p2 - p1, p3 - p1), rtol=1e-4)
        np.testing.assert_allclose(l2[0], cr(q - p1, p3 - p1) / cr(p2 - p1, p3 - p1), rtol=1e-4)
    # outside the triangle the signed coordinates still reproduce p; a vertex gives (1, 0, 0)
    p1, p2, p3 = np.array([0.0, 0]), np.array([4.0, 0]), np.array([0.0, 2])
    l = np.array([float(x) for x in seed.barycentric_coordinates(np.array([5.0, 3.0]), p1, p2, p3)])
    np.testing.assert_allclose(l, [-1.75, 1.25, 1.5], atol=1e-6)
    np.testing.assert_allclose([float(x) for x in seed.barycentric_coordinates(p2.reshape(2, 1), p1, p2, p3)],
                               [0, 1, 0], atol=1e-7)
    deg = [float(x) for x in seed.barycentric_coordinates(p1, p1, p1, p2)]
    np.testing.assert_allclose(deg, [1 / 3] * 3, atol=1e-7)


def test_interpolate_uv():
    uv1, uv2, uv3 = np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0])
    np.testing.assert_allclose(np.asarray(seed.interpolate_uv(uv1, uv2, uv3, 0.2, 0.3, 0.5)), [0.3, 0.5], atol=1e-7)
    w = np.array([[1.0, 0, 0], [0, 1, 0], [1 / 3, 1 / 3, 1 / 3]])
    got = np.asarray(seed.interpolate_uv(uv1, uv2.reshape(2, 1), uv3, *w.T))
    np.testing.assert_allclose(got, [[0, 0], [1, 0], [1 / 3, 1 / 3]], atol=1e-7)
    # with the barycentrics of a point, interpolating the vertices gives the point back
    l = seed.barycentric_coordinates(np.array([0.25, 0.5]), uv1, uv2, uv3)
    np.testing.assert_allclose(np.asarray(seed.interpolate_uv(uv1, uv2, uv3, *l)), [0.25, 0.5], atol=1e-6)


# ----------------------------------------------------------------------------- one triangle

M1 = N1 = 32
SENTINEL = 0.25
VP = np.array([[3.3, 28.6, 10.2], [2.7, 12.1, 29.4]])  # 2 x 3: x (column) row, y (row) row
VN = np.array([[0.0, 0.3, 1.0], [0.4, 0.0, 1.0], [-0.3, 0.2, 1.0]]).T  # columns
VC = np.array([[1.0, 0.2, 0.1], [0.1, 0.9, 0.2], [0.3, 0.2, 1.0]]).T
VPOS = np.array([[0.0, 0.0, 0.0], [1.0, 0.2, 0.0], [0.3, 1.0, 0.1]]).T
LPOS, LINT = [np.array([0.5, 0.5, 2.0]), np.array([-2.0, 1.0, 1.0])], [np.ones(3), np.array([0.5, 0.2, 0.1])]
CAM = np.array([0.4, 0.4, 3.0])


def _pixel_bary(vp):
    """Screen barycentrics of every pixel center w.r.t. the triangle vp [3, 2] and the strict inside mask."""
    i, j = np.mgrid[0:M1, 0:N1]
    p = np.stack([j + 0.5, i + 0.5], -1).astype(np.float64)
    a, b, c = vp
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
    area = cross(b - a, c - a)
    w0, w1, w2 = cross(b - p, c - p) / area, cross(c - p, a - p) / area, cross(a - p, b - p) / area
    bary = np.stack([w0, w1, w2], -1)
    return bary, np.all(bary > 0, -1)


def _shade(fn, bcoords, X, option="Combined"):
    return fn(VP, VN, VC, bcoords, CAM, 0.1, 0.8, 0.6, 3.0, LPOS, LINT, IA, X, option)


def test_shade_gouraud_fills_one_triangle():
    X = np.full((M1, N1, 3), SENTINEL, np.float32)
    before = X.copy()
    out = np.asarray(_shade(seed.shade_gouraud, VPOS, X))
    bary, inside = _pixel_bary(VP.T)
    assert inside.sum() > 100
    drawn = np.any(out != SENTINEL, -1)
    np.testing.assert_array_equal(drawn, inside)
    np.testing.assert_array_equal(out[~inside], before[~inside])  # untouched outside
    lit = np_light(VPOS.T, VN.T, VC.T, CAM, LPOS, LINT, 0.1, 0.8, 0.6, 3.0, IA)  # per vertex, clipped
    np.testing.assert_allclose(out[inside], bary[inside] @ lit, atol=1e-4)
    np.testing.assert_array_equal(X, out)  # a NumPy image is drawn into in place, as in the original


def test_shade_phong_fills_one_triangle():
    X = np.full((M1, N1, 3), SENTINEL)  # float64: outside pixels keep their exact values in place
    X[0, 0] = 0.1234567891
    before = X.copy()
    out = np.asarray(_shade(seed.shade_phong, VPOS, X))
    bary, inside = _pixel_bary(VP.T)
    np.testing.assert_array_equal(np.any(out != before.astype(np.float32), -1), inside)
    np.testing.assert_array_equal(X[~inside], before[~inside])
    b = bary[inside]
    want = np_light(b @ VPOS.T, b @ VN.T, b @ VC.T, CAM, LPOS, LINT, 0.1, 0.8, 0.6, 3.0, IA)
    np.testing.assert_allclose(out[inside], want, atol=1e-4)
    # the original's lighting point: one point (the centroid) for every pixel
    cen = VPOS.mean(axis=1)
    out_c = np.asarray(_shade(seed.shade_phong, cen, np.full((M1, N1, 3), SENTINEL, np.float32)))
    want_c = np_light(cen, b @ VN.T, b @ VC.T, CAM, LPOS, LINT, 0.1, 0.8, 0.6, 3.0, IA)
    np.testing.assert_allclose(out_c[inside], want_c, atol=1e-4)
    with pytest.raises(jaxshade.OptionError, match="'Combined', 'Ambient', 'Diffusion', 'Specular'"):
        _shade(seed.shade_phong, cen, X, "Phong")


def test_shaders_share_edges_exactly_once():
    """Two triangles splitting the image along a diagonal through pixel centers cover each pixel once."""
    s = float(M1)
    quad = [np.array([[0, 0], [s, 0], [s, s]]).T, np.array([[0, 0], [s, s], [0, s]]).T]
    ones = np.ones((3, 3))
    masks = []
    for vp in quad:
        X = np.zeros((M1, N1, 3), np.float32)
        out = seed.shade_gouraud(vp, ones, ones, np.zeros(3), CAM, 1.0, 0.0, 0.0, 1.0, LPOS, LINT, 1.0, X, "Ambient")
        masks.append(np.asarray(out)[..., 0] == 1.0)
    assert np.all(masks[0] ^ masks[1])  # every pixel exactly once, the diagonal's centers included
    assert {int(masks[0].sum()), int(masks[1].sum())} == {M1 * (M1 - 1) // 2, M1 * (M1 + 1) // 2}


# ----------------------------------------------------------------------------- whole objects (the cat)

@pytest.fixture(scope="module")
def cat():
    return np.load(data_path("cat_h3.npy"), allow_pickle=True).item()


@pytest.fixture(scope="module")
def cat_frags():
    scene = seed.scene_from_npy(data_path("cat_h3.npy"), resolution=(RES, RES))
    return scene, jaxshade.rasterize(scene.mesh, scene.camera)


def render_cat(d, shader="phong", option="Combined", **kw):
    return seed.render_object(shader, d["focal"], d["cam_eye"], d["cam_lookat"], d["cam_up"], d["bg_color"], RES, RES,
                              d["H"], d["W"], d["verts"], d["vertex_colors"], d["face_indices"], d["ka"], d["kd"],
                              d["ks"], d["n"], d["light_positions"], d["light_intensities"], d["Ia"], option, **kw)


def _cat_reference(d, frags, shader, option, lighting_point="pixel"):
    """Per-pixel NumPy shading of the core's fragments with the classic model."""
    V = np.asarray(d["verts"], np.float64).T
    F = np.asarray(d["face_indices"]).T
    C = np.asarray(d["vertex_colors"], np.float64).T
    vn = np_vertex_normals(V, F)
    fid = np.asarray(frags.face_id)
    mask = fid >= 0
    f = F[fid[mask]]  # [P, 3]
    b = np.asarray(frags.bary, np.float64)[mask][..., None]  # [P, 3, 1]
    args = (d["cam_eye"], d["light_positions"], d["light_intensities"], d["ka"], d["kd"], d["ks"], d["n"], d["Ia"],
            option)
    cen = V[f].mean(axis=1)
    if shader == "flat":
        fn = np.cross(V[f[:, 1]] - V[f[:, 0]], V[f[:, 2]] - V[f[:, 0]])
        col = np_light(cen, fn, C[f].mean(axis=1), *args)
    elif shader == "gouraud":
        pts = cen[:, None] if lighting_point == "centroid" else V[f]
        lit = np_light(pts, vn[f], C[f], *args, clip=lighting_point == "centroid")
        col = np.clip(np.sum(b * lit, 1), 0, 1)
    else:
        pts = cen if lighting_point == "centroid" else np.sum(b * V[f], 1)
        if shader == "texture":  # texels sampled bilinearly (clamped) at the interpolated uv
            uv = np.sum(b * np.asarray(d["uvs"], np.float64).T[np.asarray(d["face_uv_indices"]).T[fid[mask]]], 1)
            surface = ref._bilinear(np.asarray(d["texture_map"], np.float64), uv, "clamp")
        else:
            surface = np.sum(b * C[f], 1)
        col = np_light(pts, np.sum(b * vn[f], 1), surface, *args)
    img = np.broadcast_to(np.asarray(d["bg_color"], np.float64), (RES, RES, 3)).copy()
    img[mask] = col
    return img, mask


@pytest.mark.parametrize("option", OPTIONS)
def test_render_object_phong_matches_reference(cat, cat_frags, option):
    _, frags = cat_frags
    img = np.asarray(render_cat(cat, "phong", option))
    want, mask = _cat_reference(cat, frags, "phong", option)
    assert img.shape == (RES, RES, 3) and 0.03 < mask.mean() < 0.5
    np.testing.assert_allclose(img, want, atol=2e-4)


@pytest.mark.parametrize("shader,option,point", [("gouraud", "Combined", "pixel"), ("flat", "Combined", "pixel"),
                                                 ("gouraud", "Combined", "centroid"),
                                                 ("phong", "Combined", "centroid")])
def test_render_object_shaders_match_reference(cat, cat_frags, shader, option, point):
    _, frags = cat_frags
    img = np.asarray(render_cat(cat, shader, option, lighting_point=point))
    want, _ = _cat_reference(cat, frags, shader, option, point)
    np.testing.assert_allclose(img, want, atol=2e-4)


# compiled with jaxshade's own per-program XLA options (jaxshade.compiler_options), as seed's programs are, so
# that the comparison below can be exact
_core_jit = functools.partial(jax.jit, compiler_options=jaxshade.compiler_options())


@_core_jit
def _core_classic(scene, face_id, bary):
    colors = jaxshade.shade(scene, face_id, bary, shader="phong", terms=TERMS["Combined"], tint_specular=True,
                            gate_specular=False)
    return jaxshade.composite(colors, face_id >= 0, scene.background)


@_core_jit
def _core_main_ambient_diffuse(scene, face_id, bary):
    return [jaxshade.composite(jaxshade.shade(scene, face_id, bary, shader="phong", terms=(t,)), face_id >= 0,
                               scene.background) for t in ("ambient", "diffuse")]


def test_render_object_is_the_core_pipeline(cat, cat_frags):
    scene, frags = cat_frags
    np.testing.assert_array_equal(np.asarray(render_cat(cat, "phong")),
                                  np.asarray(_core_classic(scene, frags.face_id, frags.bary)))
    # without the highlight the classic and the main color models agree
    amb, dif = _core_main_ambient_diffuse(scene, frags.face_id, frags.bary)
    np.testing.assert_allclose(np.asarray(render_cat(cat, "phong", "Ambient")), np.asarray(amb), atol=1e-6)
    np.testing.assert_allclose(np.asarray(render_cat(cat, "phong", "Diffusion")), np.asarray(dif), atol=1e-6)


def test_render_object_from_load_scene(cat):
    d = seed.load_scene(data_path("cat_h3.npy"))
    assert d["verts"].shape == (3, 2248) and d["face_indices"].dtype == np.int32
    assert d["light_positions"].shape == (3, 3) and d["Ia"].shape == (3,) and d["M"] == 512
    assert d["texture_map"].shape == (1024, 512, 3) and d["texture_map"].max() <= 1
    np.testing.assert_array_equal(np.asarray(render_cat(d, "phong")), np.asarray(render_cat(cat, "phong")))


def test_render_object_errors(cat):
    with pytest.raises(jaxshade.OptionError, match="'Combined', 'Ambient', 'Diffusion', 'Specular'"):
        render_cat(cat, "phong", "Diffuse")
    with pytest.raises(jaxshade.OptionError, match="gouraud"):
        render_cat(cat, "Phong")
    with pytest.raises(jaxshade.OptionError, match="lighting_point"):
        render_cat(cat, "phong", lighting_point="vertex")
    bad = dict(cat, face_indices=cat["face_indices"] + 1)  # 1-based by mistake
    with pytest.raises(jaxshade.SceneError, match="0-based"):
        render_cat(bad, "phong")
    nan = dict(cat, verts=np.where(np.arange(cat["verts"].shape[1]) == 7, np.nan, cat["verts"]))
    with pytest.raises(jaxshade.SceneError, match="NaN"):
        render_cat(nan, "phong")


def test_render_object_texture(cat, cat_frags):
    _, frags = cat_frags
    d = seed.load_scene(data_path("cat_h3.npy"))
    img = np.asarray(seed.render_object_texture(
        "texture", d["focal"], d["cam_eye"], d["cam_lookat"], d["cam_up"], d["bg_color"], RES, RES, d["H"], d["W"],
        d["verts"], d["vertex_colors"], d["face_indices"], d["ka"], d["kd"], d["ks"], d["n"], d["light_positions"],
        d["light_intensities"], d["Ia"], d["uvs"], d["face_uv_indices"], d["texture_map"], "Combined"))
    mask = np.asarray(frags.mask)
    assert img.shape == (RES, RES, 3) and np.all(np.isfinite(img)) and img.min() >= 0 and img.max() <= 1
    np.testing.assert_array_equal(img[~mask], 1.0)  # white background
    assert img[mask].std() > 0.05 and not np.allclose(img[mask], np.asarray(render_cat(cat, "phong"))[mask])
    want, _ = _cat_reference(d, frags, "texture", "Combined")  # measured agreement: 7e-6
    np.testing.assert_allclose(img, want, atol=2e-4)
    with pytest.raises(jaxshade.OptionError, match="texture"):
        seed.render_object_texture("phong", *([None] * 22))

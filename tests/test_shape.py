"""fitting.shape: differentiable Chamfer distance and mesh normal consistency, and their use in a shape fit.

The losses are compared with slow, independent NumPy references written here from PyTorch3D's definitions
(normal consistency from the two vertices opposite each edge, not from face normals; Chamfer by brute
force), their gradients with central finite differences in float64, and degenerate input (zero-area faces,
coincident points) must give finite values and gradients.
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import icosphere

from fitting import shape as S
from jaxshade import OptionError


# ----------------------------------------------------------------------------- NumPy references
def ref_normal_consistency(v, f) -> float:
    """PyTorch3D's mesh_normal_consistency, as its documentation states it: for each edge (a, b) shared by
    faces, with the vertices c and d opposite it in two of them, n0 = (b - a) x (c - a), n1 = -(b - a) x
    (d - a); the loss is the mean of 1 - cos(n0, n1) over every such pair of faces."""
    v = np.asarray(v, np.float64)
    owners = {}
    for fi, tri in enumerate(np.asarray(f)):
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            if a != b:
                owners.setdefault((min(a, b), max(a, b)), []).append((fi, int(tri[(k + 2) % 3])))
    terms = []
    for (a, b), fs in owners.items():
        for (_, c), (_, d) in itertools.combinations(fs, 2):
            e = v[b] - v[a]
            n0, n1 = np.cross(e, v[c] - v[a]), -np.cross(e, v[d] - v[a])
            den = np.linalg.norm(n0) * np.linalg.norm(n1)
            terms.append(1.0 - (n0 @ n1 / den if den > 0 else 0.0))
    return float(np.mean(terms)) if terms else 0.0


def ref_chamfer(a, b, wa=None) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.array([[np.sum((p - q) ** 2) for q in b] for p in a])
    da, db = d.min(axis=1), d.min(axis=0)
    return float((np.mean(da) if wa is None else np.sum(wa * da)) + np.mean(db))


def bumpy(subdivisions=1, seed=0):
    v, f = icosphere(subdivisions, 1.0)
    rng = np.random.default_rng(seed)
    return v * (1 + 0.2 * rng.uniform(-1, 1, size=(len(v), 1))), f


def fd_grad(fn, x, eps=1e-6):
    g = np.zeros_like(x)
    for i in np.ndindex(x.shape):
        xp, xm = x.copy(), x.copy()
        xp[i] += eps
        xm[i] -= eps
        g[i] = (fn(xp) - fn(xm)) / (2 * eps)
    return g


# ----------------------------------------------------------------------------- connectivity
def test_face_pairs_of_a_closed_mesh_are_its_edges():
    v, f = icosphere(1)
    pairs = S.face_pairs(f)
    assert pairs.shape == (3 * len(f) // 2, 2) and pairs.dtype == np.int32  # closed: E = 3F / 2
    for i, j in pairs:  # each pair shares exactly two vertices
        assert len(set(f[i]) & set(f[j])) == 2


def test_face_pairs_boundary_nonmanifold_and_degenerate_edges():
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 2, 5]])  # edge (0, 1) has three faces; face 3 degenerate
    pairs = {tuple(p) for p in S.face_pairs(f)}
    assert pairs == {(0, 1), (0, 2), (1, 2)}  # every pair of the non-manifold edge; boundary edges none
    assert S.face_pairs(np.array([[0, 1, 2]])).shape == (0, 2)
    with pytest.raises(ValueError, match=r"\[F, 3\]"):
        S.face_pairs(np.array([0, 1, 2]))


# ----------------------------------------------------------------------------- values against the references
def test_normal_consistency_matches_the_reference(x64):
    v, f = bumpy(1)
    got = float(S.normal_consistency(jnp.asarray(v), jnp.asarray(f), jnp.asarray(S.face_pairs(f))))
    assert got == pytest.approx(ref_normal_consistency(v, f), rel=1e-12)
    # a plane is perfectly consistent; a fold by angle t costs 1 - cos t
    plane = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    quad = np.array([[0, 1, 2], [2, 1, 3]])
    assert float(S.normal_consistency(jnp.asarray(plane), quad, jnp.asarray(S.face_pairs(quad)))) == 0.0
    folded = plane.copy()
    folded[3, 2] = 0.3  # fold the second face about the shared edge (1, 2)
    expect = ref_normal_consistency(folded, quad)
    got = float(S.normal_consistency(jnp.asarray(folded), quad, jnp.asarray(S.face_pairs(quad))))
    assert got == pytest.approx(expect, rel=1e-12) and 0.0 < got < 0.2


def test_chamfer_matches_the_reference(x64):
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(37, 3)), rng.normal(size=(23, 3))
    w = rng.uniform(size=37)
    w /= w.sum()
    assert float(S.chamfer_distance(jnp.asarray(a), jnp.asarray(b))) == pytest.approx(ref_chamfer(a, b), rel=1e-12)
    got = float(S.chamfer_distance(jnp.asarray(a), jnp.asarray(b), weights_a=jnp.asarray(w)))
    assert got == pytest.approx(ref_chamfer(a, b, w), rel=1e-12)
    assert float(S.chamfer_distance(jnp.asarray(a), jnp.asarray(a))) == 0.0


def test_chamfer_chunks_rows(x64, monkeypatch):
    """More rows than a chunk: the same value as one chunk."""
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(40, 3))
    whole = float(S.chamfer_distance(jnp.asarray(a), jnp.asarray(b)))
    monkeypatch.setattr(S, "CHUNK", 7)
    assert float(S.chamfer_distance(jnp.asarray(a), jnp.asarray(b))) == pytest.approx(whole, rel=1e-14)


def test_surface_points_cover_each_face_with_area_weights(x64):
    v, f = bumpy(1)
    bary = S.surface_samples(len(f), 4)
    assert bary.shape == (4 * len(f), 3) and np.allclose(bary.sum(1), 1.0)
    pts, w = S.surface_points(jnp.asarray(v), jnp.asarray(f), jnp.asarray(bary))
    pts, w = np.asarray(pts), np.asarray(w)
    tri = v[f]
    assert np.allclose(pts[0::4], tri.mean(1))  # the first point of each face is its centroid
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert np.allclose(w.reshape(-1, 4).sum(1), area / area.sum()) and w.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="per_face"):
        S.surface_samples(3, 2)


# ----------------------------------------------------------------------------- gradients
def test_normal_consistency_gradient_matches_finite_differences(x64):
    v, f = bumpy(0, seed=3)
    pairs = jnp.asarray(S.face_pairs(f))
    fn = jax.jit(lambda x: S.normal_consistency(x, jnp.asarray(f), pairs))
    g = np.asarray(jax.grad(fn)(jnp.asarray(v)))
    fd = fd_grad(lambda x: float(fn(jnp.asarray(x))), v)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
    assert np.abs(g).max() > 1e-3  # not a vanishing gradient


def test_chamfer_of_surface_points_gradient_matches_finite_differences(x64):
    v, f = bumpy(0, seed=4)
    target = np.random.default_rng(5).normal(size=(30, 3))
    bary = jnp.asarray(S.surface_samples(len(f), 4))

    def loss(x):
        pts, w = S.surface_points(x, jnp.asarray(f), bary)
        return S.chamfer_distance(pts, jnp.asarray(target), weights_a=w)

    fn = jax.jit(loss)
    g = np.asarray(jax.grad(fn)(jnp.asarray(v)))
    fd = fd_grad(lambda x: float(fn(jnp.asarray(x))), v)
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
    assert np.abs(g).max() > 1e-3


def test_degenerate_faces_and_coincident_points_stay_finite(x64):
    """A zero-area face (all corners equal, or collinear) has the zero normal and zero area: values and
    gradients stay finite; coincident points have distance 0 with gradient 0."""
    v, f = icosphere(0)
    v = v.copy()
    v[f[0, 1]] = v[f[0, 0]]  # face 0 collapses to a segment
    v[f[0, 2]] = v[f[0, 0]]  # ... to a point
    pairs = jnp.asarray(S.face_pairs(f))
    bary = jnp.asarray(S.surface_samples(len(f), 4))

    def total(x):
        pts, w = S.surface_points(x, jnp.asarray(f), bary)
        return S.normal_consistency(x, jnp.asarray(f), pairs) + S.chamfer_distance(pts, x, weights_a=w)

    val, g = jax.value_and_grad(total)(jnp.asarray(v))
    assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(g)))
    zero = jnp.zeros((4, 3))
    assert float(S.chamfer_distance(zero, zero)) == 0.0
    assert np.all(np.asarray(jax.grad(lambda p: S.chamfer_distance(p, zero))(zero)) == 0.0)
    collapsed = jnp.zeros_like(jnp.asarray(v))  # every face degenerate: normals zero, pairs count 1 each
    nc, gn = jax.value_and_grad(lambda x: S.normal_consistency(x, jnp.asarray(f), pairs))(collapsed)
    assert float(nc) == 1.0 and np.all(np.asarray(gn) == 0.0)


# ----------------------------------------------------------------------------- options
@pytest.mark.parametrize("kw, match", [
    (dict(normal_weight=-1.0), "normal_weight"), (dict(normal_weight=float("nan")), "normal_weight"),
    (dict(chamfer_weight="a"), "chamfer_weight"), (dict(points=np.zeros((4, 2))), r"\[P, 3\]"),
    (dict(points=np.full((2, 3), np.inf)), "finite"), (dict(points=np.zeros((0, 3))), r"\[P, 3\]"),
])
def test_bad_shape_options_are_named(kw, match):
    args = dict(normal_weight=0.0, points=None, chamfer_weight=1.0, vertices=True)
    args.update(kw)
    with pytest.raises(OptionError, match=match):
        S.check_shape_options(**args)


def test_shape_terms_need_free_vertices():
    with pytest.raises(OptionError, match="needs 'vertices' in free"):
        S.check_shape_options(normal_weight=0.1, points=None, chamfer_weight=1.0, vertices=False)
    with pytest.raises(OptionError, match="points is a shape term"):
        S.check_shape_options(normal_weight=0.0, points=np.zeros((3, 3)), chamfer_weight=1.0, vertices=False)


# ----------------------------------------------------------------------------- fits
def blob_points(count=3000, seed=0):
    """Points on the benchmark's generated mesh (benchmarks/geometry.py blob_mesh: a squashed icosphere with
    low-frequency bumps), sampled by area, and its NumPy mesh (verts, faces)."""
    import trimesh

    v, f = icosphere(3, 1.0)
    v = v * (1 + 0.25 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1]))[:, None] * np.array([1.3, 1.0, 0.8])
    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), count, seed=seed)
    return np.asarray(pts), v, f


def test_a_sphere_fitted_to_points_by_chamfer_and_normal_consistency(x64):
    """The losses as an objective: an icosphere of 162 vertices deformed by Adam (optax, 150 steps) on the
    Chamfer distance to 1500 points of the generated blob plus 0.01 x its normal consistency. The benchmark's
    metrics (fitting.geometry.chamfer_and_normals, 5000 samples) must pass the issue's shape target
    (Chamfer <= 0.003, normal consistency >= 0.97) from the sphere's 0.055 and 0.917: measured 0.0019 and
    0.987 (the metric's floor, the true mesh against itself: 0.0017 and 0.997). About 10 s."""
    import optax

    from fitting import geometry as G

    pts, tv, tf = blob_points(1500)
    v0, f = icosphere(2, 1.0)
    pairs, bary = jnp.asarray(S.face_pairs(f)), jnp.asarray(S.surface_samples(len(f), 4))
    target, faces = jnp.asarray(pts), jnp.asarray(f)

    def loss(x):
        p, w = S.surface_points(x, faces, bary)
        return S.chamfer_distance(p, target, weights_a=w) + 0.01 * S.normal_consistency(x, faces, pairs)

    opt = optax.adam(0.02)

    @jax.jit
    def step(x, state):
        g = jax.grad(loss)(x)
        up, state = opt.update(g, state)
        return x + up, state

    x, state = jnp.asarray(v0), opt.init(jnp.asarray(v0))
    for _ in range(150):
        x, state = step(x, state)
    before = G.chamfer_and_normals(v0, f, tv, tf)
    after = G.chamfer_and_normals(np.asarray(x), f, tv, tf)
    assert before[0] > 0.05 and before[1] < 0.93
    assert after[0] < 0.003 and after[1] > 0.97, (before, after)


def test_unused_shape_terms_are_not_traced(x64):
    """Effects on demand: with neither term the shape loss is a constant (no operation on the vertices); each
    term adds its own operations only."""
    v, f = icosphere(1)
    data = S.shape_loss_data(f, points=np.zeros((5, 3)), normal_weight=0.1, chamfer_weight=1.0, normals=True,
                             dtype=jnp.float64)

    def eqns(**kw):
        jaxpr = jax.make_jaxpr(lambda x: S.shape_loss(x, jnp.asarray(f), data, 1.0, **kw))(jnp.asarray(v))
        return [e.primitive.name for e in jaxpr.eqns]

    assert not any(p in ("gather", "mul", "sub", "argmin") for p in eqns(normals=False, chamfer=False))
    normals, chamfer = eqns(normals=True, chamfer=False), eqns(normals=False, chamfer=True)
    assert "gather" in normals and "argmin" not in normals
    assert "argmin" in chamfer


def test_smooth_parametrization_is_an_inverse_pair_that_keeps_translations():
    """A = I + lambda L of the mesh's edges (a degenerate face's repeated vertex adds none): symmetric, A^-1 its
    inverse, eigenvalues from 1 (a translation, L 1 = 0, passes unchanged) up; A^-1 damps a vertex-by-vertex
    (high-frequency) offset far more than a smooth one; bad lambdas and too large meshes are named."""
    v, f = icosphere(2, 1.0)
    f = np.concatenate([f, [[0, 0, 1]]])  # a degenerate face: its edges are edges already, (0, 0) none
    a, inv = S.smooth_parametrization(f, len(v), 10.0)
    np.testing.assert_allclose(a, a.T)
    np.testing.assert_allclose(a @ inv, np.eye(len(v)), atol=1e-10)
    assert np.all(np.diag(a) >= 1 + 10.0 * 5) and np.linalg.eigvalsh(a).min() > 1 - 1e-9
    np.testing.assert_allclose(inv @ np.ones(len(v)), np.ones(len(v)), atol=1e-12)
    smooth, rough = v[:, 0], np.random.default_rng(0).standard_normal(len(v))
    gain = lambda x: np.linalg.norm(inv @ x) / np.linalg.norm(x)  # noqa: E731
    assert gain(smooth) > 3 * gain(rough)  # measured 0.26 against 0.059
    for lam in (0.0, -1.0, float("nan")):
        with pytest.raises(OptionError, match="lambda"):
            S.smooth_parametrization(f, len(v), lam)
    with pytest.raises(OptionError, match="at most"):
        S.smooth_parametrization(f, S.SMOOTH_MAX_VERTICES + 1, 1.0)


def test_large_steps_vertices_round_trip_through_adams_units():
    """The geometry fit's map between physical vertex offsets and Adam's units with ``large_steps``: u = A x
    (pixel-scaled), and back."""
    from fitting import geometry as G

    v, f = icosphere(1, 1.0)
    a, inv = S.smooth_parametrization(f, len(v), 5.0)
    x = np.random.default_rng(1).standard_normal(v.shape) * 0.01
    data = type("D", (), {"smooth": (jnp.asarray(a), jnp.asarray(inv)), "pixels": {"vertices": 40.0},
                          "frame": None})()
    u = G._unconstrained({"vertices": jnp.asarray(x)}, data)
    np.testing.assert_allclose(np.asarray(u["vertices"]), 40.0 * a @ x, rtol=1e-5, atol=1e-6)
    back = G._physical(None, u, data)
    np.testing.assert_allclose(np.asarray(back["vertices"]), x, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("kw, match", [
    (dict(free=("vertices",), normal_weight=-0.1), "normal_weight"),
    (dict(free=("vertices",), large_steps=-1.0), "large_steps"),
    (dict(free=("camera",), large_steps=10.0), "needs 'vertices' in free"),
    (dict(free=("camera",), normal_weight=0.1), "needs 'vertices' in free"),
    (dict(free=("vertices",), points=np.zeros((3, 4))), r"\[P, 3\]"),
    (dict(free=("vertices",), points=np.zeros((3, 3)), chamfer_weight=-1.0), "chamfer_weight"),
])
def test_fit_names_bad_shape_options(kw, match):
    import fitting
    import jaxshade as js

    v, f = icosphere(1)
    sc = js.Scene(mesh=js.Mesh(verts=v.astype(np.float32), faces=f),
                  camera=js.Camera(eye=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=2.0,
                                   sensor=(1.5, 1.5), resolution=(32, 32)),
                  lights=js.PointLights(positions=[[2.0, 3.0, 4.0]], intensities=[[1.0, 1.0, 1.0]]),
                  material=js.Material(ka=0.2, kd=0.7, ks=0.3, n=20.0))
    with pytest.raises(OptionError, match=match):
        fitting.fit(sc, np.zeros((32, 32, 3)), **kw)


@pytest.mark.slow
def test_points_and_normal_consistency_as_terms_of_a_silhouette_fit():
    """fitting.fit(free=("vertices",), masks=..., points=..., normal_weight=...): the Chamfer term beside four
    48^2 silhouettes pulls an icosphere of 162 vertices onto the blob's points much closer than the
    silhouettes alone, and the normal term keeps it smooth, with per-vertex steps (``large_steps=0``).
    Measured (40 Adam steps): Chamfer 0.055 -> silhouettes alone 0.0093, with the terms 0.0021; normal
    consistency 0.917 -> 0.962 and 0.986. The default smooth parametrization (``large_steps``) takes the
    silhouettes alone to 0.0044 and 0.986 in the same steps. About 60 s."""
    import dataclasses

    import fitting
    import jaxshade as js
    from fitting import geometry as G

    pts, tv, tf = blob_points()
    cam = js.Camera(eye=(0.0, 1.0, 5.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5),
                    resolution=(48, 48))
    cams = [dataclasses.replace(cam, eye=np.asarray(e, np.float32))
            for e in ((0, 1, 5), (5, 1, 0), (0, 1, -5), (-5, 1, 0))]
    white = js.Scene(mesh=js.Mesh(verts=tv.astype(np.float32), faces=tf), camera=cam, background=(0.0, 0.0, 0.0),
                     ambient=1.0, material=js.Material(ka=1.0, kd=0.0, ks=0.0, n=1.0),
                     lights=js.PointLights(positions=[[2.0, 3.0, 4.0]], intensities=[[1.0, 1.0, 1.0]]))
    masks = [np.asarray(js.render(white.replace(camera=c), shader="flat", terms="ambient"))[..., 0] for c in cams]
    v0, f = icosphere(2, 1.0)
    start = white.replace(mesh=js.Mesh(verts=v0.astype(np.float32), faces=f))
    common = dict(masks=masks, cameras=cams, free=("vertices",), schedule=[G.Stage(steps=40)], report=False)
    alone = fitting.fit(start, None, large_steps=0.0, **common)
    both = fitting.fit(start, None, points=pts, chamfer_weight=1.0, normal_weight=0.01, large_steps=0.0, **common)
    smooth = fitting.fit(start, None, **common)
    before = G.chamfer_and_normals(v0, f, tv, tf)
    a = G.chamfer_and_normals(alone.scene.mesh.verts, f, tv, tf)
    b = G.chamfer_and_normals(both.scene.mesh.verts, f, tv, tf)
    c = G.chamfer_and_normals(smooth.scene.mesh.verts, f, tv, tf)
    assert b[0] < 0.5 * a[0] and b[0] < 0.2 * before[0], (before, a, b)
    assert b[1] > a[1] + 0.01 and b[1] > before[1], (before, a, b)
    assert c[0] < 0.6 * a[0] and c[1] > a[1] + 0.01, (a, c)

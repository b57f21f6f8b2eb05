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

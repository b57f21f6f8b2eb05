"""The photograph benchmark's bounce-light prototype (benchmarks/photo/bounce.py) against independent references.

* Form factors summed over a disk's patches against the analytic view factor of a coaxial disk, R^2 / (R^2 + h^2).
* The shadow rays' segment test against a per-ray, per-triangle linear solve.
* The patches' direct light and the gathered radiosity against loops over lights, patches and samples.
* The corrected targets: nothing taken out gives the targets back (linear and the PNG's sRGB round trip).
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np
import pytest

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "benchmarks", "photo"))
import bounce as B  # noqa: E402

import jaxshade as js  # noqa: E402


def _disk(radius: float, rings: int = 96, sectors: int = 192):
    """Equal-area polar cells of a disk of ``radius`` in the plane z = 0: centers [Q, 3], areas [Q]."""
    edges = radius * np.sqrt(np.arange(rings + 1) / rings)
    mid = np.sqrt(0.5 * (edges[1:] ** 2 + edges[:-1] ** 2))
    phi = 2 * np.pi * (np.arange(sectors) + 0.5) / sectors
    r, p = np.meshgrid(mid, phi, indexing="ij")
    pos = np.stack([r * np.cos(p), r * np.sin(p), np.zeros_like(r)], -1).reshape(-1, 3)
    return pos, np.full(len(pos), np.pi * radius ** 2 / len(pos))


@pytest.mark.parametrize("radius, height", [(1.0, 1.0), (0.5, 2.0), (3.0, 0.7)])
def test_form_factors_sum_to_a_disks_view_factor(radius, height):
    pos, area = _disk(radius)
    nq = np.tile([0.0, 0.0, 1.0], (len(pos), 1))
    x, nx = np.array([[0.0, 0.0, height]]), np.array([[0.0, 0.0, -1.0]])
    got = B.form_factors(x, nx, pos, nq, area).sum()
    assert got == pytest.approx(radius ** 2 / (radius ** 2 + height ** 2), rel=5e-3)
    # the backs see nothing: a receiver facing away, a disk seen from below
    assert B.form_factors(x, -nx, pos, nq, area).sum() == 0.0
    assert B.form_factors(-x, -nx, pos, nq, area).sum() == 0.0


def test_form_factors_are_chunked_consistently():
    rng = np.random.default_rng(0)
    x, q = rng.normal(size=(50, 3)), rng.normal(size=(30, 3))
    nx, nq = B._unit(rng.normal(size=(50, 3))), B._unit(rng.normal(size=(30, 3)))
    area = rng.uniform(0.01, 0.1, 30)
    np.testing.assert_allclose(B.form_factors(x, nx, q, nq, area, chunk=7), B.form_factors(x, nx, q, nq, area),
                               rtol=1e-12)


def _hits_reference(o, t, tris):
    out = np.zeros(len(o), bool)
    for i in range(len(o)):
        for a, b, c in tris:
            m = np.stack([t[i] - o[i], a - b, a - c], axis=1)  # o + s (t - o) = a + u (b - a) + v (c - a)
            if abs(np.linalg.det(m)) < 1e-12:
                continue
            s, u, v = np.linalg.solve(m, a - o[i])
            out[i] |= bool(1e-4 < s < 1 - 1e-4 and u >= 0 and v >= 0 and u + v <= 1)
    return out


def test_occluded_matches_a_linear_solve_per_ray_and_triangle():
    rng = np.random.default_rng(1)
    tris = rng.uniform(-1, 1, (25, 3, 3))
    o, t = rng.uniform(-2, 2, (300, 3)), rng.uniform(-2, 2, (300, 3))
    got = B.occluded(o, t, tris, chunk=17)
    want = _hits_reference(o, t, tris)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(got, want)


def _scene_bounce(rng):
    """A hand-made Bounce: 40 patches on a floor and on a wall, 30 samples of one 6 x 5 view, an occluding
    triangle in front of the wall."""
    floor = np.c_[rng.uniform(-1, 1, 20), np.zeros(20), rng.uniform(-1, 1, 20)]
    wall = np.c_[rng.uniform(-1, 1, 20), rng.uniform(0.1, 1, 20), np.full(20, -1.0)]
    pos = np.r_[floor, wall]
    nrm = np.r_[np.tile([0.0, 1, 0], (20, 1)), np.tile([0.0, 0, 1], (20, 1))]
    area, color = rng.uniform(0.02, 0.1, 40), rng.uniform(0.3, 1, (40, 3))
    x = np.r_[floor[:15] + [0.05, 0, 0.05], wall[:15] + [0.05, 0.05, 0]]
    nx = nrm[np.r_[0:15, 20:35]]
    pixels = rng.choice(30, 30, replace=False)
    tris = np.array([[[-0.5, 0.2, -0.5], [0.5, 0.2, -0.5], [0.0, 0.9, -0.5]]])
    return B.Bounce(pos=pos, nrm=nrm, area=area, color=color, g_pp=B.form_factors(pos, nrm, pos, nrm, area),
                    pixels=[pixels], colors=[rng.uniform(0.3, 1, (30, 3))], g=[B.form_factors(x, nx, pos, nrm, area)],
                    shapes=[(6, 5)], tris=tris), x, nx


def _ff(x, nx, q, nq, a):
    d = q - x
    r2 = float(d @ d)
    if r2 == 0.0:  # a patch and itself: flat, it does not see itself
        return 0.0
    w = d / np.sqrt(r2)
    return max(float(nx @ w), 0.0) * max(float(-nq @ w), 0.0) * a / (np.pi * r2 + a)


def test_direct_light_and_radiosity_match_loops():
    rng = np.random.default_rng(2)
    b, x, nx = _scene_bounce(rng)
    lights = js.PointLights(positions=np.float32([[0.2, 1.5, 0.5], [-0.3, 0.6, 0.2]]),
                            intensities=np.float32([[2.0, 1.5, 1.0], [0.5, 0.7, 0.9]]), attenuation="inverse_square")
    directional = js.DirectionalLights(directions=np.float32([[0.3, 1.0, 0.6]]), intensities=np.float32([[0.4, 0.5,
                                                                                                         0.6]]))
    e, blocked = np.zeros((40, 3)), 0
    for q in range(40):
        start = b.pos[q] + 1e-4 * b.nrm[q]
        for p, inten in zip(np.asarray(lights.positions, np.float64), np.asarray(lights.intensities, np.float64)):
            d = p - b.pos[q]
            cos = float(b.nrm[q] @ d) / np.linalg.norm(d)
            hit = _hits_reference(start[None], p[None], b.tris)[0]
            blocked += bool(cos > 0 and hit)
            if cos > 0 and not hit:
                e[q] += inten * cos / float(d @ d)
        w = np.asarray(directional.directions[0], np.float64)
        w = w / np.linalg.norm(w)
        cos = float(b.nrm[q] @ w)
        if cos > 0 and not _hits_reference(start[None], (start + 100 * w)[None], b.tris)[0]:
            e[q] += np.asarray(directional.intensities[0], np.float64) * cos
    assert blocked  # the triangle shades part of the wall
    np.testing.assert_allclose(b.direct(lights, directional), e, rtol=1e-10, atol=1e-12)
    kd = np.array([0.7, 0.6, 0.8])
    rho = kd * b.color
    L = rho * e
    for _ in range(2):  # bounces=3: two sweeps L = rho (e + G L)
        L = np.array([rho[q] * (e[q] + sum(_ff(b.pos[q], b.nrm[q], b.pos[p], b.nrm[p], b.area[p]) * L[p]
                                           for p in range(40))) for q in range(40)])
    want = np.zeros((30, 3))
    for s in range(30):
        want[b.pixels[0][s]] = kd * b.colors[0][s] * sum(_ff(x[s], nx[s], b.pos[p], b.nrm[p], b.area[p]) * L[p]
                                                          for p in range(40))
    (got,) = b.indirect(kd, lights, directional, bounces=3)
    assert got.shape == (6, 5, 3) and want.max() > 0
    np.testing.assert_allclose(got.reshape(-1, 3), want, rtol=1e-10, atol=1e-14)


def test_corrected_targets_round_trip_and_subtract():
    rng = np.random.default_rng(3)
    srgb = rng.integers(0, 256, (2, 4, 5, 4), dtype=np.uint8)
    lin = js.color.srgb_to_linear_numpy(srgb[..., :3] / 255.0).astype(np.float32)
    tgt = B.T.Target(name="t", spec="", linear=lin, srgb=srgb, alpha=np.ones((2, 4, 5), np.float32), seconds=[])
    same = B.corrected(tgt, [np.zeros((4, 5, 3))] * 2)
    np.testing.assert_allclose(same.linear, lin, atol=1e-7)
    np.testing.assert_allclose(same.srgb, srgb[..., :3] / 255.0, atol=1e-5)
    ind = [np.full((4, 5, 3), 0.01)] * 2
    less = B.corrected(tgt, ind)
    np.testing.assert_allclose(less.linear, lin - 0.01, atol=1e-6)
    np.testing.assert_allclose(js.color.srgb_to_linear_numpy(np.float64(less.srgb)), np.maximum(lin - 0.01, 0),
                               atol=1e-5)
    assert dataclasses.replace(less, name="u").alpha is tgt.alpha

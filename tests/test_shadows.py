"""Cast shadows (shadow maps, :mod:`jaxshade.shadows`): against a ray-cast reference, bias (acne and
peter-panning), gradients against finite differences, hard cases, errors, effects on demand, jit and vmap."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from reference import visibility_reference

import jaxshade as js

RES = 128  # shadow-map texels across a cube face / the scene's diameter


def _box(lo, hi):
    """An axis-aligned closed box (8 shared vertices, outward faces)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = np.array([[(lo, hi)[i >> 2 & 1][0], (lo, hi)[i >> 1 & 1][1], (lo, hi)[i & 1][2]] for i in range(8)])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                  [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def _torus(R=0.6, r=0.25, n=24, m=12, center=(0.0, 0.0, 0.0), tilt=0.5):
    u, w = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    v = np.stack([(R + r * np.cos(w)) * np.cos(u), r * np.sin(w), (R + r * np.cos(w)) * np.sin(u)], -1).reshape(-1, 3)
    c, s = np.cos(tilt), np.sin(tilt)
    v = v @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T + np.asarray(center)
    idx = np.arange(n * m).reshape(n, m)
    a, b, cc, d = idx, np.roll(idx, -1, 0), np.roll(np.roll(idx, -1, 0), -1, 1), np.roll(idx, -1, 1)
    f = np.concatenate([np.stack([a, d, cc], -1).reshape(-1, 3), np.stack([a, cc, b], -1).reshape(-1, 3)])
    return v, f


def _merge(*parts):
    verts, faces, n = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces)


def _ground(half=2.0, y=0.0):
    v = np.array([[-half, y, -half], [half, y, -half], [half, y, half], [-half, y, half]])
    return v, np.array([[0, 2, 1], [0, 3, 2]])


def _scene(verts, faces, *, light=None, direction=None, shadows=None, dtype=np.float32, resolution=(32, 32)):
    cam = js.Camera(eye=np.array([0.0, 5.0, 6.0], dtype), target=np.zeros(3, dtype), up=np.array([0, 1.0, 0], dtype),
                    focal=dtype(2.0), sensor=(dtype(1.5), dtype(1.5)), resolution=resolution)
    lights = js.PointLights(positions=np.asarray(light, dtype).reshape(-1, 3), intensities=dtype(1.0)) \
        if light is not None else None
    directional = js.DirectionalLights(directions=np.asarray(direction, dtype).reshape(-1, 3), intensities=dtype(1.0)) \
        if direction is not None else None
    return js.Scene(mesh=js.Mesh(verts=verts.astype(dtype), faces=faces), camera=cam, lights=lights,
                    material=js.Material(ka=0.0, kd=1.0, ks=0.0), directional=directional, shadows=shadows)


def _surface_points(verts, faces, per_face, seed=0):
    """Random points on every face [F * per_face, 3] and their face normals."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(size=(len(faces), per_face, 2))
    a = np.where(a.sum(-1, keepdims=True) > 1, 1 - a, a)
    tri = verts[faces]
    o, e1, e2 = tri[:, None, 0], tri[:, None, 1] - tri[:, None, 0], tri[:, None, 2] - tri[:, None, 0]
    p = o + a[..., :1] * e1 + a[..., 1:] * e2
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    return p.reshape(-1, 3), np.repeat(n, per_face, axis=0)


def _visibility(scene, points, normals):
    """jaxshade's visibility [Q] of the scene's single light at world points (N . L from the given normals)."""
    maps = js.shadow_maps(scene)
    p = jnp.asarray(points, scene.mesh.verts.dtype)
    if scene.lights.num_lights:
        L = np.asarray(scene.lights.positions[0], float) - points
        kw = dict(lights=scene.lights)
    else:
        L = np.broadcast_to(np.asarray(scene.directional.directions[0], float), points.shape)
        kw = dict(directional=scene.directional)
    cos = np.sum(normals * L, -1) / np.linalg.norm(L, axis=-1)
    return np.asarray(js.shadow_visibility(maps, p, [jnp.asarray(cos, p.dtype)[None]], **kw)[0][0])


def _edge_band(points, normals, verts, faces, *, light=None, direction=None, width):
    """(ray-cast visibility [Q], bool [Q] band): the band holds the points whose ray-cast visibility changes
    when they move by ``width / cos(theta)`` (per point; ``width`` measured across the light's rays) along
    their surface, in 8 directions, just above it: the shadow-edge band."""
    ray = (np.asarray(light, float) - points) if light is not None else np.broadcast_to(direction, points.shape)
    cos = np.sum(normals * ray, -1) / np.linalg.norm(ray, axis=-1)
    a = np.cross(normals, [0.3, 0.5, 0.8])
    a /= np.linalg.norm(a, axis=-1, keepdims=True)
    b = np.cross(normals, a)
    ref = visibility_reference(points, verts, faces, light=light, direction=direction)
    band = np.zeros(len(points), bool)
    for k in range(8):
        t = 2 * np.pi * k / 8
        q = points + 1e-4 * normals + (width / cos)[:, None] * (np.cos(t) * a + np.sin(t) * b)
        band |= visibility_reference(q, verts, faces, light=light, direction=direction) != ref
    return ref, band


SHADOWS = js.Shadows(resolution=RES)
OCCLUDED = _merge(_ground(), _box((-0.4, 0.8, -0.4), (0.4, 1.0, 0.4)), _torus(center=(0.9, 0.45, 0.6)))


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_visibility_matches_ray_casting(kind):
    """An occluder over a ground plane and a self-shadowing torus: the maps' visibility equals the ray-cast
    one at every receiver point outside a band of 3 texels (the map's texel footprint at the point) around
    the shadow edges. Within the band the filter (2 texels wide, reaching 2 texels) and the bias (1 texel
    plus 2 per unit slope) legitimately differ from the exact edge."""
    verts, faces = OCCLUDED
    light, direction = ((1.0, 4.0, 0.5), None) if kind == "point" else (None, (0.4, 1.0, 0.3))
    scene = _scene(verts, faces, light=light, direction=direction, shadows=SHADOWS)
    pts, nrm = _surface_points(verts, faces, 6)
    gx, gz = np.meshgrid(np.linspace(-1.9, 1.9, 40), np.linspace(-1.9, 1.9, 40))
    pts = np.concatenate([pts, np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], -1)])
    nrm = np.concatenate([nrm, np.tile([0.0, 1.0, 0.0], (gx.size, 1))])
    L = (np.asarray(light) - pts) if light is not None else np.broadcast_to(direction, pts.shape)
    facing = np.sum(nrm * L, -1) / np.linalg.norm(L, axis=-1) > 0.1  # lit side (else the diffuse term is 0)
    pts, nrm = pts[facing], nrm[facing]
    radius = np.max(np.linalg.norm(verts - (verts.min(0) + verts.max(0)) / 2, axis=-1))
    texel = 2 * (np.linalg.norm(np.asarray(light) - pts, axis=-1) if light is not None else radius) / RES
    ref, band = _edge_band(pts, nrm, verts, faces, light=light, direction=direction, width=3 * texel)
    vis = _visibility(scene, pts, nrm)
    assert np.all(np.isfinite(vis)) and vis.min() >= 0 and vis.max() <= 1 + 1e-6
    assert (ref[~band] == 0).sum() > 100 and (ref[~band] == 1).sum() > 100  # both sides are tested
    bad = np.abs(vis - ref)[~band] > 1e-3
    assert bad.sum() == 0, f"{bad.sum()} of {(~band).sum()} points outside the edge band disagree"
    assert band.mean() < 0.6  # the small torus is mostly band (3 texels over its curved, tilted surface)


def _sphere_scene(shadows, dtype=np.float32):
    v, f, _ = js.uv_sphere(24, 48, 1.0, dtype)
    cam = js.Camera(eye=np.array([0.0, 0.0, 4.0], dtype), target=np.zeros(3, dtype), up=np.array([0, 1.0, 0], dtype),
                    focal=dtype(2.0), sensor=(dtype(1.5), dtype(1.5)), resolution=(48, 48))
    lights = js.PointLights(positions=np.array([[2.0, 2.5, 3.0]], dtype), intensities=dtype(0.9))
    return js.Scene(mesh=js.Mesh(verts=v, faces=f), camera=cam, lights=lights, material=js.Material(ks=0.4),
                    directional=js.DirectionalLights(directions=np.array([[-1.0, 0.5, 1.0]], dtype),
                                                     intensities=dtype(0.5)), shadows=shadows)


def test_no_acne_on_a_lit_convex_sphere():
    """A convex sphere cannot shadow itself: with the default bias (1 texel + 2 per unit slope) its image
    with shadows equals the image without, to 2e-3 on every pixel (both light kinds, 128 texels)."""
    plain = np.asarray(js.render(_sphere_scene(None)))
    shadowed = np.asarray(js.render(_sphere_scene(SHADOWS)))
    assert np.abs(shadowed - plain).max() < 2e-3
    # without bias the same sphere is covered in acne: the bias is what removes it
    acne = np.asarray(js.render(_sphere_scene(js.Shadows(resolution=RES, bias=0.0, slope_bias=0.0))))
    assert np.abs(acne - plain).max() > 0.05


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_small_occluder_just_above_a_plane_casts_a_shadow(kind):
    """Peter-panning is bounded by the bias: a thin 0.3-wide slab over a 4-wide plane, lit from straight above
    (tan(theta) = 0: the bias is its constant 1 texel), shadows the plane right under it fully once its top is
    1.5 texels above the plane (0.058 scene units for the point light 2.5 above, 0.066 for the directional
    light: the scene's radius is 2.83), and not at all at 0.5 texel: an occluder closer to its receiver than
    the bias casts no shadow (the filter reaches 2 texels, less than the 3.4 from the points to the slab's
    edge, so the points see the slab only)."""
    light, direction = ((0.0, 2.5, 0.0), None) if kind == "point" else (None, (0.0, 1.0, 0.0))
    under = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, -0.03]])
    for texels, expected in ((1.5, 0.0), (3.0, 0.0), (0.5, 1.0)):
        radius = np.hypot(2, 2)
        top = texels * 2 * (2.5 if kind == "point" else radius) / RES
        verts, faces = _merge(_ground(), _box((-0.15, top / 2, -0.15), (0.15, top, 0.15)))
        vis = _visibility(_scene(verts, faces, light=light, direction=direction, shadows=SHADOWS), under,
                          np.tile([0.0, 1.0, 0.0], (2, 1)))
        np.testing.assert_allclose(vis, expected, atol=1e-6, err_msg=f"top {texels} texels above the plane")

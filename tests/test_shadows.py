"""Cast shadows (shadow maps, :mod:`jaxshade.shadows`): against a ray-cast reference, bias (acne and
peter-panning), gradients against finite differences, hard cases, errors, effects on demand, jit and vmap."""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import visibility_reference
from test_effects import _jaxpr, primitive_counts

import jaxshade as js
from jaxshade.raster.hard import _rasterize
from jaxshade.render import _render_hard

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


@pytest.mark.slow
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


# ----------------------------------------------------------------------------------------------- gradients
def _turned_box(lo, hi, angle):
    v, f = _box(lo, hi)
    c, s = np.cos(angle), np.sin(angle)
    return v @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T, f


SLAB = _merge(_ground(), _turned_box((-0.4, 0.8, -0.4), (0.4, 1.0, 0.4), 0.5))  # edges oblique to the map axes
SMALL = js.Shadows(resolution=64)


def _patch(n):
    """An n x n grid of ground points under the slab and around its shadow, their normals and weights (a ramp:
    a shadow moving sideways changes the weighted mean, not only one that changes size)."""
    gx, gz = np.meshgrid(np.linspace(-1.2, 1.2, n), np.linspace(-1.2, 1.2, n))
    p = np.stack([gx.ravel(), np.zeros(gx.size), gz.ravel()], -1)
    return p, np.tile([0.0, 1.0, 0.0], (n * n, 1)), 1 + p[:, 0] + 0.5 * p[:, 2]


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_light_gradient_at_shadow_edges_matches_supersampled_reference(kind, x64):
    """d/d(light) of a weighted mean visibility over a ground patch (40 x 40 receivers, 64-texel maps: a texel
    is ~0.09 on the ground) against central differences of the ray-cast mean over 300 x 300 receivers, with
    steps moving the shadow by several texels (point light 0.4 of 3.1 units away; directional light 0.2 on a
    direction of length 1.1). The map's content carries no gradient: only the lookup coordinate's correction
    (receiver minus occluder-edge motion) gives this one. Tolerance 15% of the largest component (measured:
    6-14%; the filter and the bias move the effective edge, and the footprint's farthest shadowing texel
    only approximates the edge's depth)."""
    verts, faces = SLAB
    if kind == "point":
        x0, h = np.array([0.7, 3.0, 0.4]), 0.4
        scene0 = _scene(verts, faces, light=x0, shadows=SMALL, dtype=np.float64)
        rebuild = lambda x: scene0.replace(lights=js.PointLights(positions=x[None], intensities=1.0))  # noqa: E731
        ref = lambda x, p: visibility_reference(p, verts, faces, light=x)  # noqa: E731
    else:
        x0, h = np.array([0.4, 1.0, 0.3]), 0.2
        scene0 = _scene(verts, faces, direction=x0, shadows=SMALL, dtype=np.float64)
        rebuild = lambda x: scene0.replace(  # noqa: E731
            directional=js.DirectionalLights(directions=x[None], intensities=1.0))
        ref = lambda x, p: visibility_reference(p, verts, faces, direction=x)  # noqa: E731
    scene0 = js.plan_shadows(scene0, headroom=1.5)
    pts, nrm, weight = _patch(40)

    def mean_visibility(x):
        sc = rebuild(x)
        maps = js.shadow_maps(sc)
        L = (x[None] - pts) if kind == "point" else jnp.broadcast_to(x, pts.shape)
        cos = jnp.sum(nrm * L, -1) / jnp.linalg.norm(L, axis=-1)
        kw = dict(lights=sc.lights) if kind == "point" else dict(directional=sc.directional)
        return jnp.mean(weight * js.shadow_visibility(maps, jnp.asarray(pts), [cos[None]], **kw)[0])

    g = np.asarray(jax.jit(jax.grad(mean_visibility))(jnp.asarray(x0)))
    fine, _, w = _patch(300)
    fd = np.array([(np.mean(w * ref(x0 + h * e, fine)) - np.mean(w * ref(x0 - h * e, fine))) / (2 * h)
                   for e in np.eye(3)])
    assert np.abs(fd).max() > 0.05  # the shadow does move
    np.testing.assert_allclose(g, fd, atol=0.15 * np.abs(fd).max())


@pytest.mark.slow
def test_image_gradient_in_light_position_matches_finite_differences(x64):
    """The shaded image (phong, one point light and one directional light, both casting shadows on the
    ground) differentiated in the point light's position: against central differences (step 1e-6) on every
    pixel off the point light's shadow edges (its visibility 0 or 1 there, and at the 8 neighbours), to 1e-6.
    (On the edges the gradient is, by design, not the derivative of the map-based image at a fixed map: it
    includes the occluder's motion, which moves the map's texels only in steps; the test above measures it.)"""
    verts, faces = SLAB
    sc = _scene(verts, faces, light=(0.7, 3.0, 0.4), direction=(0.4, 1.0, 0.3), shadows=SMALL, dtype=np.float64)
    sc = js.plan_shadows(sc.replace(material=js.Material(ka=0.1, kd=0.6, ks=0.3, n=8.0)), headroom=1.5)
    view = js.plan_raster(sc.mesh, sc.camera)  # under jit the view needs a plan too (traced lights, same mesh)

    def image(x, scene=sc):
        return js.render(scene.replace(lights=js.PointLights(positions=x[None], intensities=0.8)), plan=view)

    x0 = jnp.asarray([0.7, 3.0, 0.4])
    J = np.moveaxis(np.asarray(jax.jit(jax.jacfwd(image))(x0)), -1, 0)  # [3, M, N, 3]
    f = jax.jit(image)
    fd = np.stack([(np.asarray(f(x0 + 1e-6 * e)) - np.asarray(f(x0 - 1e-6 * e))) / 2e-6 for e in np.eye(3)])
    # the point light's visibility per pixel: its diffuse light alone, with and without shadows
    alone = sc.replace(material=js.Material(ka=0.0, kd=1.0, ks=0.0), directional=None)
    lit, unshadowed = (np.asarray(image(x0, s))[..., 0] for s in (alone, alone.replace(shadows=None)))
    vis = np.where(unshadowed > 0.02, lit / np.maximum(unshadowed, 0.02), 1.0)
    edge = (vis > 1e-6) & (vis < 1 - 1e-6)
    edge = np.pad(edge, 1)
    edge = np.any([edge[1 + i:edge.shape[0] - 1 + i, 1 + j:edge.shape[1] - 1 + j]
                   for i in (-1, 0, 1) for j in (-1, 0, 1)], axis=0)
    assert (np.abs(vis) < 1e-6).sum() > 8 and edge.mean() < 0.2  # a shadow, with a thin edge
    np.testing.assert_allclose(J[:, ~edge], fd[:, ~edge], atol=1e-6 * np.abs(fd).max())
    assert np.abs(fd[:, ~edge]).max() > 0.05


# ----------------------------------------------------------------------------------------------- hard cases
def _loss_and_grads(scene):
    view = js.plan_raster(scene.mesh, scene.camera)

    def loss(verts, pos, d):
        lit = scene.replace(mesh=scene.mesh.replace(verts=verts),
                            lights=js.PointLights(positions=pos, intensities=0.8),
                            directional=js.DirectionalLights(directions=d, intensities=0.5))
        return jnp.sum(js.render(lit, plan=view))

    args = (scene.mesh.verts, scene.lights.positions, scene.directional.directions)
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))(*args)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["on_surface", "inside", "grazing", "behind_faces"])
def test_hard_cases_are_finite(case, nan_checks):
    """Finite images and gradients (vertices, light position and direction; jax_debug_nans on) for a light
    on the surface, inside the closed box, grazing the ground, and one just above the ground (every ground
    triangle crosses cube faces' near planes, with vertices behind the cameras); the mesh has a degenerate
    triangle (repeated vertex) and a zero-area one (collinear vertices)."""
    verts, faces = SLAB
    verts = np.concatenate([verts, [[0.1, 0.5, 0.1], [0.2, 0.5, 0.2], [0.3, 0.5, 0.3]]])
    faces = np.concatenate([faces, [[0, 0, 1], [len(verts) - 3, len(verts) - 2, len(verts) - 1]]])
    light, direction = {"on_surface": ((0.0, 1.0, 0.0), (0.4, 1.0, 0.3)),  # on the box's top face
                        "inside": ((0.0, 0.9, 0.0), (0.4, 1.0, 0.3)),
                        "grazing": ((3.0, 1e-3, 0.0), (1.0, 1e-4, 0.0)),
                        "behind_faces": ((0.3, 0.05, -0.2), (0.0, 1.0, 0.0))}[case]
    sc = js.plan_shadows(_scene(verts, faces, light=light, direction=direction, shadows=SMALL), headroom=1.0)
    value, grads = _loss_and_grads(sc)
    assert np.isfinite(float(value))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    if case == "inside":  # the closed box hides the light from everything outside it: only the sun is left
        no_point = sc.replace(lights=js.PointLights(positions=np.zeros((1, 3), np.float32), intensities=0.0),
                              shadows=SMALL)
        np.testing.assert_allclose(np.asarray(js.render(sc)), np.asarray(js.render(no_point)), atol=2e-3)


# ----------------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("kw, match", [
    (dict(resolution=0), "resolution must be a positive integer"),
    (dict(resolution=2.5), "resolution must be a positive integer"),
    (dict(bias=-1.0), "bias must be finite and >= 0"),
    (dict(slope_bias=float("nan")), "slope_bias must be finite and >= 0"),
    (dict(filter=-0.5), "filter must be finite and >= 0"),
    (dict(near=0.0), "near must be in"),
    (dict(plan="auto"), "plan must be a jaxshade.RasterPlan"),
    (dict(softness=1.0), "unknown Shadows options \\['softness'\\]"),
])
def test_invalid_options_are_named(kw, match):
    with pytest.raises(js.OptionError, match=match):
        js.Shadows(**kw)


def test_scene_and_planning_errors():
    verts, faces = SLAB
    with pytest.raises(js.SceneError, match="Scene.shadows must be a jaxshade.Shadows"):
        _scene(verts, faces, light=(0.7, 3.0, 0.4), shadows="on")
    sc = _scene(verts, faces, light=(0.7, 3.0, 0.4), shadows=SMALL)
    with pytest.raises(js.OptionError, match="has no shadows"):
        js.plan_shadows(sc.replace(shadows=None))

    @jax.jit
    def traced(pos):
        return js.render(sc.replace(lights=js.PointLights(positions=pos, intensities=1.0)))

    with pytest.raises(js.OptionError, match="plan_shadows"):
        traced(sc.lights.positions)
    with pytest.raises(js.OptionError, match="concrete scene"):
        jax.jit(lambda pos: js.plan_shadows(sc.replace(lights=js.PointLights(positions=pos, intensities=1.0)))
                .shadows.plan.windows)(sc.lights.positions)


def test_moved_light_beyond_the_plan_is_reported():
    """A plan counted for a far light overflows when the light comes close (the occluder covers far more
    texels): the dropped work is counted in the fragments and warned about under jit."""
    verts, faces = SLAB
    sc = js.plan_shadows(_scene(verts, faces, light=(0.7, 30.0, 0.4), shadows=SMALL), headroom=1.0)
    view = js.plan_raster(sc.mesh, sc.camera)

    @jax.jit
    def frags(pos):
        return js.render_with_fragments(sc.replace(lights=js.PointLights(positions=pos, intensities=1.0)),
                                        plan=view)[1]

    assert int(frags(sc.lights.positions).dropped) == 0
    with pytest.warns(js.CapacityWarning, match="dropped"):
        dropped = int(frags(jnp.asarray([[0.0, 1.3, 0.0]], sc.lights.positions.dtype)).dropped)
    assert dropped > 0


# ----------------------------------------------------------------------------------------------- effects, jit, vmap
def test_no_shadows_no_shadow_pass():
    """Without Scene.shadows the render's jaxpr has exactly one rasterization (the view's z-buffer scatters)
    and no map lookup; with shadows the maps add their own (one vmapped rasterization per light kind) and
    the lookup; a scene with shadows but only an environment light traces the very same program as without."""
    verts, faces = SLAB
    sc = _scene(verts, faces, light=(0.7, 3.0, 0.4), direction=(0.4, 1.0, 0.3))
    plan = js.plan_raster(sc.mesh, sc.camera, cull_backfaces=False)
    view = primitive_counts(_jaxpr(lambda s: _rasterize(s.mesh.verts, s.mesh.faces, s.camera, plan), sc)[0])
    plain = primitive_counts(_jaxpr(lambda s: _render_hard(s, "phong", ("diffuse",), plan, False)[0], sc)[0])
    shadowed = js.plan_shadows(sc.replace(shadows=SMALL))
    with_maps = primitive_counts(_jaxpr(lambda s: _render_hard(s, "phong", ("diffuse",), plan, False)[0],
                                        shadowed)[0])
    assert view["scatter-max"] > 0 and plain["scatter-max"] == view["scatter-max"]
    assert with_maps["scatter-max"] > plain["scatter-max"]
    assert with_maps["argmax"] > plain["argmax"]  # the maps' rasterizations and the cube-face choice
    # a scene without point or directional lights draws no map either
    env_only = js.plan_shadows(shadowed.replace(lights=None, directional=None,
                                                environment=js.Environment.constant(0.5)))
    env_plain = env_only.replace(shadows=None)
    assert primitive_counts(_jaxpr(lambda s: _render_hard(s, "phong", ("diffuse",), plan, False)[0], env_only)[0]) \
        == primitive_counts(_jaxpr(lambda s: _render_hard(s, "phong", ("diffuse",), plan, False)[0], env_plain)[0])


@pytest.mark.slow
def test_render_under_jit_and_vmap_over_light_positions():
    """With planned shadows, render under jax.jit and jax.vmap over light positions equals the eager renders
    (the second light is 0.5 lower and 1.3 aside; the plan has a headroom of 2)."""
    verts, faces = SLAB
    sc = js.plan_shadows(_scene(verts, faces, light=(0.7, 3.0, 0.4), shadows=SMALL), headroom=2.0)
    positions = jnp.asarray([[[0.7, 3.0, 0.4]], [[-0.5, 2.5, 0.8]]], sc.lights.positions.dtype)
    view = js.plan_raster(sc.mesh, sc.camera)

    def image(pos):
        return js.render(sc.replace(lights=js.PointLights(positions=pos, intensities=1.0)), plan=view)

    eager = [np.asarray(image(p)) for p in positions]
    with warnings.catch_warnings():
        warnings.simplefilter("error", js.CapacityWarning)
        jitted = np.asarray(jax.jit(image)(positions[1]))
        batched = np.asarray(jax.jit(jax.vmap(image))(positions))
    np.testing.assert_allclose(jitted, eager[1], atol=1e-5)
    np.testing.assert_allclose(batched, np.stack(eager), atol=1e-5)
    assert np.abs(eager[0] - eager[1]).max() > 0.1  # the shadows differ


def test_fits_draw_the_scenes_shadows():
    """An appearance fit of a scene with shadows draws them in its refinement (from the scene's mesh, at the
    step's lights; the search runs without them): the light over the slab comes back from a default start, and
    the same fit without shadows is suspect. Geometry fits refuse shadows by name."""
    import fitting

    verts, faces = SLAB
    sc = _scene(verts, faces, light=(0.7, 3.0, 0.4), shadows=js.Shadows(), resolution=(48, 48))
    sc = sc.replace(lights=js.PointLights(positions=sc.lights.positions, intensities=9.0, attenuation="inverse_square"),
                    material=js.Material(ka=0.0, kd=0.8, ks=0.0))
    target = np.asarray(js.render(sc))
    start = sc.replace(material=js.Material(ka=0.0, kd=0.5, ks=0.0))
    kw = dict(free=("kd", "light_positions"), steps=60, starts=8, restarts=0)
    res = fitting.fit(start, target, truth=sc, **kw)
    assert res.report.verdict.converged, res.report.verdict
    (light,) = res.report.lights
    # the occluder's silhouette in a map moves by whole texels: the light comes back to a fraction of a texel
    # (measured at 256 texels: 0.12% of its distance, kd 0.16%; at 64 texels 0.66%, and the verdict suspect)
    assert light.rel_error < 3e-3 and abs(float(res.material.kd) - 0.8) < 3e-3, (light, res.material.kd)
    assert res.renderer.config.shadows.plan is not None  # planned at the refined lights
    flat = fitting.fit(start.replace(shadows=None), target, truth=sc, **kw)
    assert not flat.report.verdict.converged
    with pytest.raises(js.OptionError, match="cast shadows"):
        fitting.fit_geometry(sc, target, free=("pose",))


@pytest.mark.slow
def test_render_cameras_plans_the_shadows_of_a_concrete_scene():
    """render_cameras of a concrete scene with unplanned shadows: one plan for every view, images equal to
    the views' own renders."""
    verts, faces = SLAB
    sc = _scene(verts, faces, light=(0.7, 3.0, 0.4), shadows=SMALL)
    cams = [sc.camera, sc.camera.replace(eye=np.array([3.0, 4.0, -4.0], np.float32))]
    images = np.asarray(js.render_cameras(sc, cams))
    for img, cam in zip(images, cams):
        np.testing.assert_allclose(img, np.asarray(js.render(sc.replace(camera=cam))), atol=1e-5)


def test_soft_coverage_is_shadowed_too():
    """Edge-mode soft coverage antialiases the hard image: with shadows it is the shadowed hard image but at
    silhouette pixels, and its dropped count includes the maps'."""
    verts, faces = SLAB
    sc = _scene(verts, faces, light=(0.7, 3.0, 0.4), shadows=SMALL)
    hard = np.asarray(js.render(sc))
    soft, frags = js.render_with_fragments(sc, coverage="soft")
    plain = np.asarray(js.render(sc.replace(shadows=None)))
    assert (np.abs(hard - plain).max(-1) > 0.1).sum() > 8  # the shadow
    assert (np.abs(np.asarray(soft) - hard).max(-1) > 1e-4).mean() < 0.1
    assert int(frags.dropped) == 0

"""The bounce light (jaxshade.Interreflection, Scene(interreflection=...)).

* The form factors against the NumPy prototype's (benchmarks/photo/bounce.py), and through it the analytic
  view factor of a disk (tests/test_photo_bounce.py).
* A render with it against a NumPy reference: the patches' direct light by loops over lights and patches, the
  Jacobi sweeps, the gather at the rasterized surface points (float64).
* A rough plastic's (``Coating``, ``Material(specular="ggx")``): the coated form factors and the patches seen in
  the GGX lobe at points on the ball and the plane against tests/reference.py's ``bounce_reference`` (loops,
  Fresnel by Snell's law, the GGX lobe in its tan^2 form); the patches' coating checked against the material's.
* Gradients of kd and a light position, Lambertian and coated (float64, central differences); effects on
  demand (a scene without it traces none of it); the fit's deferred renderer equals the render (and coated);
  a fit of kd with it; named errors.
"""
from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as R
from reference import vertex_normals_reference

import jaxshade as js
from jaxshade import interreflection as IR

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "benchmarks", "photo"))
import bounce as B  # noqa: E402


def ball_on_plane(dtype=np.float32, resolution=(40, 48)):
    """A unit sphere just above a 6 x 6 plane at y = -1.05 (vertex colors per part), two dim point lights
    with inverse-square falloff and a directional light (diffuse radiance stays below 1: no clipping)."""
    v, f, _ = js.uv_sphere(12, 24, dtype=np.float64)
    plane = np.array([[-3, -1.05, -3], [3, -1.05, -3], [3, -1.05, 3], [-3, -1.05, 3]], np.float64)
    verts = np.concatenate([v, plane])
    n = len(v)
    faces = np.concatenate([f, [[n, n + 2, n + 1], [n, n + 3, n + 2]]]).astype(np.int32)
    colors = np.concatenate([np.tile([0.9, 0.7, 0.5], (len(v), 1)), np.tile([0.5, 0.8, 0.6], (4, 1))])
    mesh = js.Mesh(verts=verts.astype(dtype), faces=faces, colors=colors.astype(dtype))
    cam = js.Camera.from_fov(np.array([0.5, 1.5, 5.0], dtype), np.zeros(3, dtype), np.array([0, 1, 0], dtype), 50.0,
                             resolution)
    lights = js.PointLights(positions=np.array([[2.0, 3.0, 1.0], [-2.5, 2.0, 2.0]], dtype),
                            intensities=np.array([[3.0, 3.0, 3.0], [1.5, 2.0, 2.5]], dtype),
                            attenuation="inverse_square")
    sun = js.DirectionalLights(directions=np.array([[0.3, 1.0, 0.5]], dtype),
                               intensities=np.array([[0.2, 0.2, 0.25]], dtype))
    return js.Scene(mesh=mesh, camera=cam, lights=lights, directional=sun,
                    material=js.Material(ka=0.0, kd=0.6, ks=0.0), ambient=0.0, background=0.0)


def patches(scene, count=160, **kw):
    return js.Interreflection.from_mesh(scene.mesh, patches=count, **kw)


#: the coated scenes' coating (ior, GGX roughness)
COAT = (1.5, 0.25)


def coated(scene, kd=0.6):
    """``scene`` as a rough plastic: the coating's diffuse lobe and its GGX highlight (ks 1)."""
    coat = js.Coating(ior=np.asarray(COAT[0], scene.mesh.verts.dtype),
                      roughness=np.asarray(COAT[1], scene.mesh.verts.dtype))
    return scene.replace(material=js.Material(ka=0.0, kd=kd, ks=1.0, coating=coat, specular="ggx"))


def surface_points(rng, count=20):
    """float64 (points [2 count, 3], normals, colors): ``count`` on the plane (its color), ``count`` on the ball."""
    on_ball = B._unit(rng.normal(size=(count, 3)))
    P = np.concatenate([rng.uniform(-2, 2, (count, 3)) * [1, 0, 1] + [0, -1.05, 0], on_ball])
    N = np.concatenate([np.tile([0.0, 1.0, 0.0], (count, 1)), on_ball])
    C = np.concatenate([np.tile([0.5, 0.8, 0.6], (count, 1)), np.tile([0.9, 0.7, 0.5], (count, 1))])
    return P, N, C


# ----------------------------------------------------------------------------- against NumPy
def test_form_factors_match_the_prototype(x64):
    rng = np.random.default_rng(1)
    x, q = rng.normal(size=(40, 3)), rng.normal(size=(25, 3))
    q[3] = x[5]  # a patch at a point: r = 0, nothing
    nx, nq = B._unit(rng.normal(size=(40, 3))), B._unit(rng.normal(size=(25, 3)))
    area = rng.uniform(0.01, 0.2, 25)
    got = np.asarray(IR.form_factors(*(jnp.asarray(a) for a in (x, nx, q, nq, area))))
    np.testing.assert_allclose(got, B.form_factors(x, nx, q, nq, area), rtol=1e-12, atol=1e-15)
    assert got[5, 3] == 0.0 and (got > 0).mean() > 0.1


def bounce_reference(scene, inter, face_id, bary):
    """float64 [M, N, 3]: the bounce light's share of the diffuse image, ``kd c_x sum_q G(x, q) L_q``, by loops
    (the patches' direct light per light and patch; unshadowed)."""
    pos, nrm = np.asarray(inter.positions, np.float64), np.asarray(inter.normals, np.float64)
    area, col = np.asarray(inter.areas, np.float64), np.asarray(inter.colors, np.float64)
    kd = np.asarray(scene.material.kd, np.float64)
    e = np.zeros((len(pos), 3))
    for q in range(len(pos)):
        for lp, li in zip(np.asarray(scene.lights.positions, np.float64),
                          np.asarray(scene.lights.intensities, np.float64)):
            d = lp - pos[q]
            e[q] += li * max(d @ nrm[q] / np.linalg.norm(d), 0.0) / (d @ d)
        for w, li in zip(np.asarray(scene.directional.directions, np.float64),
                         np.asarray(scene.directional.intensities, np.float64)):
            e[q] += li * max(w @ nrm[q] / np.linalg.norm(w), 0.0)
    rho = kd * col
    g = B.form_factors(pos, nrm, pos, nrm, area)
    L = rho * e
    for _ in range(inter.bounces - 1):
        L = rho * (e + g @ L)
    verts, faces = np.asarray(scene.mesh.verts, np.float64), np.asarray(scene.mesh.faces)
    vn, vc = vertex_normals_reference(verts, faces), np.asarray(scene.mesh.colors, np.float64)
    fid, b = np.asarray(face_id).ravel(), np.asarray(bary, np.float64).reshape(-1, 3)
    out = np.zeros((len(fid), 3))
    for k in np.flatnonzero(fid >= 0):
        c = faces[fid[k]]
        x, nx, cx = b[k] @ verts[c], B._unit(b[k] @ vn[c]), b[k] @ vc[c]
        out[k] = kd * cx * (B.form_factors(x[None], nx[None], pos, nrm, area)[0] @ L)
    return out.reshape(np.shape(face_id) + (3,))


@pytest.mark.parametrize("bounces", [1, 3])
def test_render_adds_the_reference_bounce(bounces, x64):
    sc = ball_on_plane(np.float64)
    inter = patches(sc, bounces=bounces)
    plain, frags = js.render_with_fragments(sc, terms="diffuse")
    lit = js.render(sc.replace(interreflection=inter), terms="diffuse")
    want = bounce_reference(sc, inter, frags.face_id, frags.bary)
    assert float(np.max(np.asarray(lit))) < 0.95  # unclipped
    np.testing.assert_allclose(np.asarray(lit) - np.asarray(plain), want, rtol=1e-9, atol=1e-12)
    assert want.max() > 0.01  # the bounce light matters here


def test_top_k_keeps_the_largest_form_factors(x64):
    sc = ball_on_plane(np.float64, resolution=(20, 24))
    plain = np.asarray(js.render(sc, terms="diffuse"))
    full = np.asarray(js.render(sc.replace(interreflection=patches(sc)), terms="diffuse")) - plain
    same = np.asarray(js.render(sc.replace(interreflection=patches(sc, top_k=160)), terms="diffuse")) - plain
    few = np.asarray(js.render(sc.replace(interreflection=patches(sc, top_k=8)), terms="diffuse")) - plain
    np.testing.assert_allclose(same, full, rtol=1e-12, atol=1e-15)
    assert np.all(few <= full + 1e-15) and few.sum() < full.sum() and few.sum() > 0.2 * full.sum()


@pytest.mark.parametrize("bounces", [1, 3])
def test_coated_bounce_matches_the_reference(bounces, x64):
    """A rough plastic ball on a plastic plane: the bounce light's share of the diffuse term (kd c_x f(n.V) times
    the gathered light of the coated form factors) and of the specular one (the patches in the GGX lobe), at
    points on both, against tests/reference.py's loops; and the coating changes it (against the Lambertian
    bounce's reference)."""
    sc = coated(ball_on_plane(np.float64))
    inter = patches(sc, bounces=bounces, coating=sc.material.coating)
    P, N, C = (jnp.asarray(a) for a in surface_points(np.random.default_rng(7)))
    got = {t: np.asarray(js.shade_points(sc.replace(interreflection=inter), P, N, C, terms=(t,))
                         - js.shade_points(sc, P, N, C, terms=(t,))) for t in ("diffuse", "specular")}
    kw = dict(kd=0.6, point_lights=list(zip(np.asarray(sc.lights.positions), np.asarray(sc.lights.intensities))),
              directional=list(zip(np.asarray(sc.directional.directions), np.asarray(sc.directional.intensities))),
              bounces=bounces)
    eye = np.asarray(sc.camera.eye, np.float64)
    arrays = tuple(np.asarray(a) for a in (inter.positions, inter.normals, inter.areas, inter.colors))
    diffuse, spec = R.bounce_reference(P, N, eye, arrays, coating=COAT, **kw)
    out = R.coating_reference(np.sum(N * B._unit(eye - np.asarray(P)), -1), *COAT)  # the way out of x
    np.testing.assert_allclose(got["diffuse"], 0.6 * np.asarray(C) * out[:, None] * diffuse, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(got["specular"], spec, rtol=1e-9, atol=1e-13)
    assert diffuse.max() > 0.01 and spec.max() > 1e-3  # both matter here
    lambertian, none = R.bounce_reference(P, N, eye, arrays, **kw)
    assert none is None and np.max(np.abs(diffuse / np.maximum(lambertian, 1e-12) - 1)) > 0.05


@pytest.mark.parametrize("coat", [False, True], ids=["lambertian", "coated"])
def test_the_environment_bounces_too(coat, x64):
    """A sky environment (no other light) lights the patches: the bounce light it sends to points on the ball and
    the plane against tests/reference.py's loops (its irradiance by quadrature), Lambertian and coated."""
    sc = ball_on_plane(np.float64)
    sc = coated(sc) if coat else sc
    sh = np.zeros((9, 3))
    sh[0], sh[2] = [1.2, 1.3, 1.5], [0.5, 0.45, 0.4]  # brighter above
    sc = sc.replace(lights=sc.lights.replace(intensities=jnp.zeros_like(sc.lights.intensities)),
                    directional=None, environment=js.Environment(sh=jnp.asarray(sh)))
    inter = patches(sc, bounces=3, coating=sc.material.coating)
    P, N, C = (jnp.asarray(a) for a in surface_points(np.random.default_rng(8)))
    got = np.asarray(js.shade_points(sc.replace(interreflection=inter), P, N, C, terms=("diffuse",))
                     - js.shade_points(sc, P, N, C, terms=("diffuse",)))
    eye = np.asarray(sc.camera.eye, np.float64)
    arrays = tuple(np.asarray(a) for a in (inter.positions, inter.normals, inter.areas, inter.colors))
    diffuse, _ = R.bounce_reference(P, N, eye, arrays, kd=0.6, environment=sh, coating=COAT if coat else None)
    out = R.coating_reference(np.sum(N * B._unit(eye - np.asarray(P)), -1), *COAT) if coat else np.ones(len(P))
    want = 0.6 * np.asarray(C) * out[:, None] * diffuse
    assert want.max() > 0.01
    # the reference's quadrature (40000 directions) is good to about 1e-4 of the irradiance
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=1e-4 * want.max())


def test_coated_patches_must_match_the_material():
    sc = coated(ball_on_plane())
    with pytest.raises(js.SceneError, match="must be coated like Scene.material, which has a coating"):
        sc.replace(interreflection=patches(sc, count=16))
    with pytest.raises(js.SceneError, match="which has no coating"):
        ball_on_plane().replace(interreflection=patches(sc, count=16, coating=sc.material.coating))
    with pytest.raises(js.SceneError, match="coating roughness 0.5 differs"):
        sc.replace(interreflection=patches(sc, count=16, coating=js.Coating(ior=1.5, roughness=0.5)))
    with pytest.raises(js.SceneError, match="Interreflection.coating must be a jaxshade.Coating"):
        patches(sc, count=16, coating=0.25)


# ----------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("group", ["kd", "lpos"])
@pytest.mark.parametrize("coat", [False, True], ids=["lambertian", "coated"])
def test_gradients_match_finite_differences(group, coat, x64):
    """The shaded points of a small G-buffer (on the plane and the ball): the bounce light's gradient in kd
    (quadratic and more in it) and a light position against central differences; coated: a rough plastic's
    (the coated form factors and the patches in the GGX lobe, diffuse and specular terms)."""
    sc = ball_on_plane(np.float64)
    sc = coated(sc) if coat else sc
    inter = patches(sc, count=64, coating=sc.material.coating)
    terms = ("diffuse", "specular") if coat else ("diffuse",)
    rng = np.random.default_rng(4)
    P = jnp.asarray(np.concatenate([rng.uniform(-2, 2, (20, 3)) * [1, 0, 1] + [0, -1.05, 0],
                                    B._unit(rng.normal(size=(20, 3)))]))
    N = jnp.asarray(np.concatenate([np.tile([0.0, 1.0, 0.0], (20, 1)), np.asarray(P[20:])]))
    W = jnp.asarray(rng.uniform(0, 1, (40, 3)))

    def loss(p, with_it=inter):
        s = sc.replace(interreflection=with_it, material=sc.material.replace(kd=p["kd"]),
                       lights=sc.lights.replace(positions=p["lpos"]))
        return jnp.sum(js.shade_points(s, P, N, jnp.ones_like(P), terms=terms) * W)

    def bounce_only(p):  # the share of the bounce light, so that the test checks its gradient
        return loss(p) - loss(p, None)

    params = {"kd": jnp.asarray([0.6, 0.5, 0.7]), "lpos": jnp.asarray(sc.lights.positions)}
    for f in (loss, bounce_only):
        g = jax.grad(f)(params)[group]
        v = jnp.asarray(rng.normal(size=params[group].shape))
        eps = 1e-6
        fd = (float(f(dict(params, **{group: params[group] + eps * v})))
              - float(f(dict(params, **{group: params[group] - eps * v})))) / (2 * eps)
        an = float(jnp.sum(g * v))
        assert abs(an - fd) <= 1e-6 + 1e-6 * abs(an), (f.__name__, an, fd)
        assert abs(an) > 1e-4


# ----------------------------------------------------------------------------- effects on demand
def test_scene_without_it_traces_none_of_it():
    """The gather runs as a map over chunks of points (a scan: none in a plain diffuse program) and reads the
    patches' form factors; without ``interreflection`` neither is traced, nor with no diffuse term asked for."""
    from test_effects import _hard, _leaf_used, primitive_counts

    sc = js.default_scene((16, 16))
    inter = sc.replace(interreflection=js.Interreflection.from_mesh(sc.mesh, patches=32))
    assert primitive_counts(_hard(("diffuse",), scene=sc)[0])["scan"] == 0
    jaxpr, used = _hard(("diffuse",), scene=inter)
    assert primitive_counts(jaxpr)["scan"] >= 1
    assert _leaf_used(used, inter, lambda s: s.interreflection.g_pp)
    assert not _leaf_used(_hard(("specular",), scene=inter)[1], inter, lambda s: s.interreflection.g_pp)


def test_two_patch_sets_share_one_program():
    sc = js.default_scene((16, 16))
    render = jax.jit(lambda s: js.render(s))
    a = render(sc.replace(interreflection=js.Interreflection.from_mesh(sc.mesh, patches=32, seed=0)))
    size = render._cache_size()
    b = render(sc.replace(interreflection=js.Interreflection.from_mesh(sc.mesh, patches=32, seed=1)))
    assert render._cache_size() == size == 1
    assert np.abs(np.asarray(a) - np.asarray(b)).max() > 1e-4


# ----------------------------------------------------------------------------- fits
@pytest.mark.slow
@pytest.mark.parametrize("coat, env", [(False, False), (True, False), (False, True)],
                         ids=["lambertian", "coated", "environment"])
def test_deferred_renderer_equals_the_render(coat, env):
    """The fit's G-buffer renderer (form factors and, coated, the GGX lobe's weights per view computed once; with
    an environment and its visibility the patches' transfer too) against the render."""
    from fitting.objective import make_renderer

    sc = coated(ball_on_plane()) if coat else ball_on_plane()
    inter = patches(sc, coating=sc.material.coating)
    shadows = js.Shadows(resolution=32, environment=16 if env else 0)
    if env:
        sc = sc.replace(environment=js.Environment.constant(np.float32([0.3, 0.35, 0.4])))
    sc = js.plan_shadows(sc.replace(interreflection=inter, shadows=shadows))
    r = make_renderer(sc)
    np.testing.assert_allclose(r.render(sc.material, sc.lights, sc.ambient, {"directional": sc.directional})[0],
                               np.asarray(js.render(sc)), atol=2e-5)
    sub = r.subset(300)
    assert sub.data.bounce.weights.shape[0] == sub.data.mesh.verts.shape[0]
    assert (sub.data.bounce.specular is not None) == coat
    assert (sub.data.bounce.transfer is not None) == env


@pytest.mark.slow
def test_fit_recovers_kd_with_it_and_misses_without():
    """Targets rendered with the bounce light: kd and the lights fitted with it come back and explain the image;
    without it the lights move and kd rises to make up for the bounce light, and the image is not explained."""
    import fitting

    sc = ball_on_plane()
    truth = sc.replace(interreflection=patches(sc), material=js.Material(ka=0.0, kd=0.7, ks=0.0))
    target = np.asarray(js.render(truth))
    start = truth.replace(material=js.Material(ka=0.0, kd=0.4, ks=0.0),
                          lights=truth.lights.replace(positions=np.float32([[1.5, 2.5, 1.5], [-2.5, 2.0, 2.0]])))
    kw = dict(free=("kd", "light_positions"), fixed={"ks": 0.0}, progress=False, steps=60, starts=2, keep=1,
              refine=15, restarts=0, init="scene")
    res = fitting.fit(start, [target], **kw)
    np.testing.assert_allclose(np.asarray(res.material.kd), 0.7, rtol=2e-3)
    np.testing.assert_allclose(np.asarray(res.lights.positions), np.asarray(truth.lights.positions), atol=2e-2)
    off = fitting.fit(start.replace(interreflection=None), [target], **kw)
    assert float(off.material.kd) > 0.7 * 1.005 and float(off.loss) > 30 * float(res.loss), (off.loss, res.loss)


# ----------------------------------------------------------------------------- errors
@pytest.mark.parametrize("change, match", [
    (dict(normals=np.zeros((4, 3))), r"Interreflection.normals must have shape \[5, 3\]"),
    (dict(areas=np.zeros(5)), r"Interreflection.areas must be > 0"),
    (dict(g_pp=np.zeros((5, 4))), r"Interreflection.g_pp must have shape \[5, 5\]"),
    (dict(bounces=0), r"Interreflection.bounces must be an int >= 1"),
    (dict(top_k=0), r"Interreflection.top_k must be None or an int >= 1"),
    (dict(positions=np.zeros((5, 2))), r"Interreflection.positions must be float \[Q, 3\]"),
])
def test_bad_patches_are_named(change, match):
    good = dict(positions=np.zeros((5, 3)), normals=np.tile([0.0, 1, 0], (5, 1)), areas=np.ones(5),
                colors=np.ones((5, 3)), g_pp=np.zeros((5, 5)))
    with pytest.raises(js.SceneError, match=match):
        js.Interreflection(**dict(good, **change))


def test_bad_uses_are_named():
    sc = js.default_scene((16, 16))
    with pytest.raises(js.SceneError, match="Scene.interreflection must be a jaxshade.Interreflection or None"):
        sc.replace(interreflection=3)
    with pytest.raises(js.SceneError, match="faces must be indices into the mesh's"):
        js.Interreflection.from_mesh(sc.mesh, faces=[sc.mesh.num_faces])
    with pytest.raises(js.SceneError, match="patches must be an int >= 1"):
        js.Interreflection.from_mesh(sc.mesh, patches=0)
    import fitting
    from fitting.objective import check_no_shadows, make_renderer

    inter = sc.replace(interreflection=js.Interreflection.from_mesh(sc.mesh, patches=16))
    with pytest.raises(js.SceneError, match=r"scenes\[1\] has an interreflection: a batch does not pad"):
        js.pad_scenes([sc, inter])
    with pytest.raises(js.OptionError, match="gathers the bounce light .* at its G-buffer's samples"):
        make_renderer(inter, shader="gouraud")
    with pytest.raises(js.OptionError, match="geometry fits .* do not model the bounce light"):
        check_no_shadows(inter)
    assert fitting is not None

"""Back-face culling (``cull_backfaces``): which faces go, what stays exact, when "auto" culls, and its errors.

The independent check: a face is a back face when its right-hand-rule normal
points away from the eye, ``dot(cross(B - A, C - A), A - eye) >= 0``, computed
here in float64 NumPy in world space. Rendering with culling must equal
rendering the mesh with those faces removed on the host.
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from conftest import (
    closed_inside,
    closed_outside,
    duplicate_tie,
    intersecting,
    near_plane,
    random_mesh,
    real_faces,
    small_plan,
)

import jaxshade as js
from jaxshade.raster.binning import round_capacity


def host_front_faces(scene) -> np.ndarray:
    v = np.asarray(scene.mesh.verts, np.float64)
    f = np.asarray(scene.mesh.faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    return np.einsum("fk,fk->f", n, a - np.asarray(scene.camera.eye, np.float64)) < 0


def without_back_faces(scene):
    """The same scene with back faces replaced by degenerate faces (same shapes, same face ids)."""
    faces = np.asarray(scene.mesh.faces).copy()
    faces[~host_front_faces(scene)] = 0
    return scene.replace(mesh=scene.mesh.replace(faces=faces))


def culled_plan(dtype):
    return dataclasses.replace(small_plan(dtype), cull=True)


@pytest.mark.parametrize("build", [random_mesh, intersecting, near_plane], ids=["random", "intersecting", "near_plane"])
def test_culling_equals_removing_back_faces(build):
    scene = build(0) if build is random_mesh else build()
    dt = np.dtype(scene.mesh.verts.dtype).type
    front = host_front_faces(scene)[: real_faces(scene)]
    assert front.any() and not front.all()  # the scene has both kinds
    # flat shading: removing faces on the host would change the vertex normals, not the face normals
    img, fid, depth = _render(scene, culled_plan(dt), True)
    img_r, fid_r, depth_r = _render(without_back_faces(scene), small_plan(dt), False)
    np.testing.assert_array_equal(fid, fid_r)
    np.testing.assert_array_equal(img, img_r)
    np.testing.assert_array_equal(depth, depth_r)


def _render(scene, plan, cull):
    img, fr = js.render_with_fragments(scene, shader="flat", plan=plan, cull_backfaces=cull)
    return np.asarray(img), np.asarray(fr.face_id), np.asarray(fr.depth)


def test_closed_mesh_from_outside_is_unchanged():
    scene = closed_outside()
    dt = np.dtype(scene.mesh.verts.dtype).type
    for shader in ("flat", "phong"):
        a = np.asarray(js.render(scene, shader=shader, plan=small_plan(dt)))
        b = np.asarray(js.render(scene, shader=shader, plan=culled_plan(dt), cull_backfaces=True))
        np.testing.assert_array_equal(a, b)


def test_closed_mesh_from_inside_shows_background():
    scene = closed_inside()
    img = np.asarray(js.render(scene, cull_backfaces=True))
    np.testing.assert_array_equal(img, np.broadcast_to(np.asarray(scene.background), img.shape))


def test_automatic_plan_counts_front_faces_only():
    scene = closed_outside()
    full = js.plan_raster(scene.mesh, scene.camera, cull_backfaces=False)
    culled = js.plan_raster(scene.mesh, scene.camera, cull_backfaces=True)
    assert culled.cull and not full.cull
    assert culled.candidates < full.candidates


def test_traced_dense_path_culls_too():
    scene = closed_inside()
    img = np.asarray(jax.jit(lambda s: js.render(s, cull_backfaces=True))(scene))
    np.testing.assert_array_equal(img, np.broadcast_to(np.asarray(scene.background), img.shape))
    soft = np.asarray(jax.jit(lambda s: js.render(s, coverage="soft", cull_backfaces=True))(scene))
    np.testing.assert_allclose(soft, np.broadcast_to(np.asarray(scene.background), soft.shape), atol=1e-6)


def test_soft_gradients_finite_with_culling():
    scene = closed_outside()

    def loss(v):
        return js.render(scene.replace(mesh=scene.mesh.replace(verts=v)), coverage="soft",
                         cull_backfaces=True).sum()

    g = jax.grad(loss)(scene.mesh.verts)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).max() > 0


def test_plan_made_for_other_setting_is_refused():
    scene = closed_outside()
    plan = js.plan_raster(scene.mesh, scene.camera, cull_backfaces=False)
    with pytest.raises(js.OptionError, match="cull_backfaces"):
        js.render(scene, plan=plan, cull_backfaces=True)
    with pytest.raises(js.OptionError, match="cull_backfaces"):
        js.rasterize(scene.mesh, scene.camera, plan=dataclasses.replace(plan, cull=True), cull_backfaces=False)
    with pytest.raises(ValueError, match="cull"):
        plan.union(dataclasses.replace(plan, cull=True))
    with pytest.raises(js.OptionError, match="cull_backfaces"):
        js.render(scene, cull_backfaces="yes")


# ----------------------------------------------------------------------------- "auto"
def _sphere(sub=2):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=sub)
    return np.asarray(m.vertices), np.asarray(m.faces, np.int32)


def _camera(eye=(0.3, 0.4, 3.0), target=(0.0, 0.0, 0.0), near=1e-2):
    f = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return js.Camera(eye=f(eye), target=f(target), up=f((0, 1, 0)), focal=f(1.0), sensor=(f(1.0), f(1.0)),
                     resolution=(24, 24), near=near)


def _exact(verts, faces, camera=None):
    from jaxshade.raster.cull import culling_is_exact

    return culling_is_exact(np.asarray(verts, np.float32), js.Mesh(verts=np.asarray(verts, np.float32),
                                                                     faces=faces).faces, camera or _camera())


def test_auto_culls_a_closed_outward_mesh_seen_from_outside():
    v, f = _sphere()
    assert _exact(v, f)
    # split vertices (a seam: every face gets its own corners) are welded by position
    assert _exact(v[f].reshape(-1, 3), np.arange(3 * len(f), dtype=np.int32).reshape(-1, 3))
    # two disjoint spheres, and padding faces that repeat an index (never drawn)
    two = np.concatenate([v, v + (3.0, 0.0, 0.0)])
    assert _exact(two, np.concatenate([f, f + len(v), np.zeros((5, 3), np.int32)]), _camera(eye=(1.5, 1.0, 5.0)))


@pytest.mark.parametrize("case", ["inside_out", "eye_inside", "open", "inconsistent", "one_component_inverted",
                                  "near_plane_cuts", "duplicate_face"])
def test_auto_does_not_cull_when_it_could_change_the_image(case):
    v, f = _sphere()
    cam = _camera()
    if case == "inside_out":
        f = f[:, ::-1]
    elif case == "eye_inside":
        cam = _camera(eye=(0.1, 0.0, 0.2), target=(0.0, 0.0, -1.0))
    elif case == "open":
        f = f[1:]
    elif case == "inconsistent":
        f = f.copy()
        f[7] = f[7, ::-1]
    elif case == "one_component_inverted":
        v = np.concatenate([v, v + (3.0, 0.0, 0.0)])
        f = np.concatenate([f, f[:, ::-1] + len(v) // 2])
        cam = _camera(eye=(1.5, 1.0, 5.0))
    elif case == "near_plane_cuts":
        cam = _camera(eye=(0.0, 0.0, 1.05), near=0.1)
    elif case == "duplicate_face":
        f = np.concatenate([f, f[:1]])
    assert not _exact(v, np.ascontiguousarray(f, np.int32), cam)


def test_auto_is_the_default_and_changes_nothing_but_the_work():
    scene = closed_outside()
    auto = js.plan_raster(scene.mesh, scene.camera)
    assert auto.cull and auto.candidates < js.plan_raster(scene.mesh, scene.camera, cull_backfaces=False).candidates
    img, fr = js.render_with_fragments(scene)
    img0, fr0 = js.render_with_fragments(scene, cull_backfaces=False)
    np.testing.assert_array_equal(np.asarray(fr.face_id), np.asarray(fr0.face_id))
    np.testing.assert_array_equal(np.asarray(img), np.asarray(img0))
    # "auto" accepts a plan made either way and follows it
    js.render(scene, plan=js.plan_raster(scene.mesh, scene.camera, cull_backfaces=False))
    # soft coverage: back faces near a silhouette take part in the blend, so "auto" does not cull
    assert not js.plan_raster(scene.mesh, scene.camera, soft=js.Soft(mode="blur")).cull
    # seen from inside: no culling
    inside = closed_inside()
    assert not js.plan_raster(inside.mesh, inside.camera).cull


def test_auto_batch_plan_culls_only_if_every_view_allows_it():
    from jaxshade.batch import batch_plan

    scene = closed_outside()
    outside = scene.camera
    inside = dataclasses.replace(outside, eye=np.zeros(3, np.float32) + 0.05)
    assert batch_plan([scene.mesh], [outside]).cull
    assert not batch_plan([scene.mesh] * 2, [outside, inside]).cull


# ----------------------------------------------------------------------------- compaction of the drawn triangles


def _drawn(scene, plan) -> int:
    from jaxshade.raster.hard import _count

    return int(_count(scene.mesh.verts, scene.mesh.faces, scene.camera, 0.0, plan.cull)[2])


@pytest.mark.parametrize("cull", [True, False])
@pytest.mark.parametrize("build", [closed_outside, near_plane, intersecting, duplicate_tie],
                         ids=["closed_outside", "near_plane", "intersecting", "duplicate_tie"])
def test_compacted_triangles_change_nothing(build, cull):
    """Setting up only the drawn raster triangles (culled, clipped away and degenerate ones removed, order
    kept) gives the same fragments, bit for bit (ties included)."""
    scene = build()
    compact, full = _compact_and_full(scene, cull)
    a, b = (js.rasterize(scene.mesh, scene.camera, plan=p, cull_backfaces=cull) for p in (compact, full))
    for x, y in zip((a.face_id, a.bary, a.depth), (b.face_id, b.bary, b.depth)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _compact_and_full(scene, cull):
    plan = js.plan_raster(scene.mesh, scene.camera, cull_backfaces=cull)
    return (dataclasses.replace(plan, triangles=max(round_capacity(_drawn(scene, plan)), 8)),
            dataclasses.replace(plan, triangles=0))


@pytest.mark.parametrize("build, cull", [(closed_outside, True), (near_plane, False)], ids=["culled", "clipped"])
def test_compacted_triangles_same_vertex_gradients(build, cull):
    scene = build()
    compact, full = _compact_and_full(scene, cull)

    def loss(v, p):
        return js.render(scene.replace(mesh=scene.mesh.replace(verts=v)), plan=p,
                         cull_backfaces=cull).sum()

    ga, gb = (np.asarray(jax.grad(loss)(scene.mesh.verts, p)) for p in (compact, full))
    np.testing.assert_allclose(ga, gb, rtol=1e-5, atol=1e-6)


def test_automatic_plan_compacts_a_culled_closed_mesh_and_overflow_warns():
    scene = closed_outside()
    plan = js.plan_raster(scene.mesh, scene.camera)
    drawn = _drawn(scene, plan)
    assert plan.cull and drawn <= plan.triangles < scene.mesh.num_faces  # about a third is drawn
    assert js.plan_raster(scene.mesh, scene.camera, soft=js.Soft(mode="blur")).triangles == 0  # blur: every triangle
    assert dataclasses.replace(plan, triangles=0).union(plan).triangles == 0  # "all" covers any capacity
    tiny = dataclasses.replace(plan, triangles=8)
    with pytest.warns(js.CapacityWarning, match="dropped"):
        js.render(scene, plan=tiny)
    with pytest.raises(ValueError, match="triangles"):
        dataclasses.replace(plan, triangles=-1)

"""Back-face culling (``cull_backfaces=True``): which faces go, what stays exact, and its errors.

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

import jaxshade as js
from conftest import closed_inside, closed_outside, intersecting, near_plane, random_mesh, real_faces, small_plan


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
    return scene.replace(mesh=dataclasses.replace(scene.mesh, faces=faces))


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
    full = js.plan_raster(scene.mesh, scene.camera)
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
        return js.render(scene.replace(mesh=dataclasses.replace(scene.mesh, verts=v)), coverage="soft",
                         cull_backfaces=True).sum()

    g = jax.grad(loss)(scene.mesh.verts)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).max() > 0


def test_plan_made_for_other_setting_is_refused():
    scene = closed_outside()
    plan = js.plan_raster(scene.mesh, scene.camera)
    with pytest.raises(js.OptionError, match="cull_backfaces"):
        js.render(scene, plan=plan, cull_backfaces=True)
    with pytest.raises(js.OptionError, match="cull_backfaces"):
        js.rasterize(scene.mesh, scene.camera, plan=dataclasses.replace(plan, cull=True))
    with pytest.raises(ValueError, match="cull"):
        plan.union(dataclasses.replace(plan, cull=True))

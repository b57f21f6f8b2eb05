"""jaxshade.batch: batched rendering equals the loop; padding is invisible; chunks stay in the memory budget.

Compile budget: a 16 x 16 icosphere scene; one plan for all views, so the loop
reference compiles once; the batch compiles once unchunked and once chunked.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import jaxshade as js
from jaxshade import batch as B

RES = (16, 16)


def sphere(subdivisions, *, colors=True, lights=2, kd=0.7, res=RES):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices, np.float32)
    mesh = js.Mesh(verts=v, faces=np.asarray(m.faces, np.int32),
                   colors=(0.5 + 0.5 * v).clip(0, 1) if colors else None)
    cam = js.Camera(eye=np.array([0, 0, 3], np.float32), target=np.zeros(3, np.float32),
                    up=np.array([0, 1, 0], np.float32), focal=np.float32(1.0), sensor=(0.9, 0.9), resolution=res)
    pos = np.array([[2, 2, 3], [-3, 1, 2], [0, -3, 2]], np.float32)[:lights]
    return js.Scene(mesh=mesh, camera=cam, lights=js.PointLights(positions=pos, intensities=0.7),
                    material=js.Material(ka=0.2, kd=kd, ks=0.5, n=20.0), ambient=0.5)


SCENE = sphere(2)  # 320 faces, two lights, scalar kd
SMALL = sphere(1, colors=False, lights=3, kd=np.array([0.7, 0.6, 0.5], np.float32))  # 80 faces, white, RGB kd
EYES = np.array([[0, 0, 3], [0.6, 0.2, 2.9], [1.2, -0.3, 2.6], [-1.0, 0.8, 2.7], [0.1, 1.4, 2.5], [-1.5, 0, 2.5],
                 [0.3, -1.2, 2.7]], np.float32)
CAMS = [SCENE.camera.replace(eye=e) for e in EYES]
SMALL = SMALL.replace(camera=CAMS[1])


@pytest.fixture(scope="module")
def loop():
    """One plan for every view and both scenes (one compile per mesh shape), and the loop of renders."""
    plan = B.batch_plan([SCENE.mesh] * len(CAMS) + [SMALL.mesh], CAMS + [SMALL.camera])
    return plan, np.stack([np.asarray(js.render(SCENE.replace(camera=c), plan=plan)) for c in CAMS])


def test_render_cameras_equals_loop_and_chunks_in_budget(loop):
    plan, ref = loop
    imgs, whole = js.render_cameras(SCENE, CAMS, plan=plan, return_plan=True)
    np.testing.assert_array_equal(imgs, ref)  # hard path: bit for bit
    assert not whole.chunked and whole.chunk == len(CAMS) and whole.program_bytes == whole.unchunked_bytes
    # a budget the whole batch does not fit in (XLA memory analysis of the unchunked program)
    budget = int(0.5 * whole.unchunked_bytes)
    chunked, cp = js.render_cameras(SCENE, CAMS, plan=plan, memory_budget=budget, return_plan=True)
    assert cp.chunked and 1 <= cp.chunk < len(CAMS)
    assert cp.unchunked_bytes > budget >= cp.program_bytes, cp  # measured: the compiled chunk's memory analysis
    np.testing.assert_array_equal(chunked, ref)
    # the same chunk again: no recompile, same images (the last chunk is padded by repeating an item)
    n = len(B._COMPILED)
    again = js.render_cameras(SCENE, CAMS[:-1], plan=plan, chunk=cp.chunk)
    np.testing.assert_array_equal(again, ref[:-1])
    assert len(B._COMPILED) == n


def test_numpy_variants_return_host_arrays(loop):
    plan, ref = loop
    imgs = js.render_cameras_numpy(SCENE, CAMS, plan=plan)  # the compiled program of the test above
    assert type(imgs) is np.ndarray
    np.testing.assert_array_equal(imgs, ref)
    with pytest.raises(TypeError, match="unexpected keyword"):
        js.render_cameras_numpy(SCENE, CAMS, plan=plan, shading="phong")


def test_memory_budget_from_the_environment(loop, monkeypatch):
    """``JAXSHADE_MEMORY_BUDGET`` is the budget when none is given: half the unchunked program's bytes chunks."""
    plan, ref = loop
    _, whole = js.render_cameras_numpy(SCENE, CAMS, plan=plan, return_plan=True)
    monkeypatch.setenv("JAXSHADE_MEMORY_BUDGET", "3M")
    assert B.parse_budget() == 3 << 20 and B.parse_budget("1k") == 1024  # an argument wins over the variable
    monkeypatch.setenv("JAXSHADE_MEMORY_BUDGET", str(int(0.5 * whole.unchunked_bytes)))
    imgs, cp = js.render_cameras_numpy(SCENE, CAMS, plan=plan, return_plan=True)
    assert cp.budget == int(0.5 * whole.unchunked_bytes) and cp.chunked and cp.chunk < len(CAMS), cp
    np.testing.assert_array_equal(imgs, ref)
    monkeypatch.setenv("JAXSHADE_MEMORY_BUDGET", "lots")
    with pytest.raises(js.OptionError, match="byte count"):
        B.parse_budget()


def test_render_cameras_is_differentiable(loop):
    """jax.grad through the batch (scene leaves and camera eyes traced) equals the sum of the unbatched
    renders' gradients. Gouraud diffuse (a small program: the compiles dominate this test)."""
    plan, _ = loop
    cams = CAMS[:3]
    w = np.random.default_rng(0).uniform(size=(len(cams),) + RES + (3,)).astype(np.float32)
    opts = dict(plan=plan, shader="gouraud", terms="diffuse")

    def batched(lights, eyes):
        imgs = js.render_cameras(SCENE.replace(lights=lights), [c.replace(eye=e) for c, e in zip(cams, eyes)],
                                 chunk=len(cams), **opts)
        return jnp.sum(w * imgs)

    def loop_loss(lights, eyes):
        return sum(jnp.sum(w[i] * js.render(SCENE.replace(lights=lights, camera=c.replace(eye=eyes[i])), **opts))
                   for i, c in enumerate(cams))

    args = (SCENE.lights, jnp.asarray(EYES[:3]))
    gb = jax.grad(batched, argnums=(0, 1))(*args)
    gl = jax.grad(loop_loss, argnums=(0, 1))(*args)
    for a, b in zip(jax.tree_util.tree_leaves(gb), jax.tree_util.tree_leaves(gl)):
        assert np.any(np.asarray(b) != 0)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    with pytest.raises(js.OptionError, match="cannot run on traced"):
        jax.grad(lambda li: jnp.sum(js.render_cameras_numpy(SCENE.replace(lights=li), CAMS, plan=plan)))(SCENE.lights)


def test_padded_scenes_equal_unpadded_exactly(loop):
    plan, ref = loop
    padded = js.pad_scenes([SMALL, SCENE])
    m = padded[0].mesh
    assert m.num_verts == SCENE.mesh.num_verts + 1 and m.num_faces == SCENE.mesh.num_faces
    d = SMALL.mesh.num_verts  # the first dummy vertex, a copy of vertex 0
    np.testing.assert_array_equal(np.asarray(m.faces[SMALL.mesh.num_faces:]), d)  # (d, d, d): zero area
    np.testing.assert_array_equal(np.asarray(m.verts[d]), np.asarray(SMALL.mesh.verts[0]))
    np.testing.assert_array_equal(np.asarray(padded[1].lights.intensities[2]), 0.0)  # a zero light
    assert np.shape(padded[1].material.kd) == (3,)
    small = np.asarray(js.render(SMALL, plan=plan))
    np.testing.assert_array_equal(np.asarray(js.render(padded[0], plan=plan)), small)  # padding: bit for bit
    # the batch (vmapped over geometry): within a few float32 ulps of the loop (XLA:CPU vectorizes the
    # batched shading differently; face ids agree exactly); over cameras it is exact (test above)
    imgs = js.render_scenes([SMALL, SCENE], plan=plan)
    np.testing.assert_allclose(imgs[0], small, atol=5e-7, rtol=0)
    np.testing.assert_allclose(imgs[1], ref[0], atol=5e-7, rtol=0)
    # padding faces add no raster window: the padded mesh's plan is the unpadded one's
    assert js.plan_raster(m, SMALL.camera) == js.plan_raster(SMALL.mesh, SMALL.camera)


@pytest.mark.slow
def test_padded_scenes_soft_equal_unpadded(loop):
    soft = js.Soft()
    imgs = js.render_scenes([SMALL, SCENE], coverage=soft)  # dummy vertices at vertex 0: depth range kept
    plan = B.batch_plan([p.mesh for p in js.pad_scenes([SMALL, SCENE])], [SMALL.camera, SCENE.camera], soft=soft)
    for img, s in zip(imgs, (SMALL, SCENE)):
        np.testing.assert_allclose(img, np.asarray(js.render(s, coverage=soft, plan=plan)), atol=1e-6, rtol=0)


def test_batch_errors_and_budget_parsing():
    assert B.parse_budget("512M") == 512 << 20 and B.parse_budget("2g") == 2 << 30 and B.parse_budget(1000) == 1000
    with pytest.raises(js.OptionError, match="byte count"):
        B.parse_budget("lots")
    other = SCENE.replace(camera=SCENE.camera.replace(resolution=(8, 8)))
    with pytest.raises(js.SceneError, match="Camera.resolution"):
        js.pad_scenes([SCENE, other])
    with pytest.raises(js.SceneError, match="pad them"):
        B.stack([SCENE, SMALL])
    assert [list(B.process_share(5, i, 2)) for i in range(2)] == [[0, 2, 4], [1, 3]]

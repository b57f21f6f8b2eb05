"""render is jit-able and vmap-able: batched cameras and jitted calls equal the eager loop."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxshade as js

SCENE = js.cat_scene((32, 32))
EYES = jnp.array([[-4, 4, 9], [4, 4, 9], [0, 5, 9]], jnp.float32)


def _view(eye):
    return SCENE.replace(camera=SCENE.camera.replace(eye=eye))


@pytest.mark.parametrize("coverage", ["hard", js.Soft()], ids=["hard", "soft"])
def test_vmap_over_cameras_equals_loop(coverage):
    soft = None if coverage == "hard" else coverage
    plans = [js.plan_raster(SCENE.mesh, _view(e).camera, soft=soft) for e in EYES]
    plan = plans[0].union(plans[1]).union(plans[2])
    batched = jax.vmap(lambda e: js.render(_view(e), coverage=coverage, plan=plan))(EYES)
    loop = jnp.stack([js.render(_view(e), coverage=coverage) for e in EYES])
    tol = 0.0 if soft is None else 1e-6  # soft: summation order of the blend may differ
    np.testing.assert_allclose(np.asarray(batched), np.asarray(loop), atol=tol, rtol=0)


def test_jit_with_plan_equals_eager():
    plan = js.plan_raster(SCENE.mesh, SCENE.camera, headroom=1.5)
    # the user's jit with the options jaxshade's own programs get: the same XLA program, bit for bit
    jitted = jax.jit(lambda s: js.render(s, plan=plan), compiler_options=js.compiler_options())(SCENE)
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(js.render(SCENE)))


def test_plan_overflow_under_jit_warns():
    tiny = js.RasterPlan(capacities=(8,) * len(js.raster.WINDOW_SIZES), clip=False)
    with pytest.warns(js.CapacityWarning, match="dropped"):
        img = jax.jit(lambda s: js.render(s, plan=tiny))(SCENE)
        jax.block_until_ready(img)


@pytest.mark.parametrize("coverage", ["hard", js.Soft()], ids=["hard", "soft"])
def test_a_reused_plan_without_capacity_for_a_window_size_counts_what_it_drops(coverage):
    """A plan made for a small triangle has capacity for small windows only; the grown triangle's windows are
    of a size the plan has none of (and a plan made while nothing was in view has no window at all). Its
    pixels cannot be drawn, but they are counted as dropped and warned about: never a silently empty image."""
    V = np.array([[-0.05, -0.05, 0], [0.05, -0.05, 0], [0, 0.05, 0]], np.float32)
    F = np.array([[0, 1, 2]], np.int32)
    cam = js.Camera(eye=(0, 0, 5.0), target=(0, 0, 0), up=(0, 1.0, 0), focal=50.0, sensor=(24.0, 24.0),
                    resolution=(64, 64))
    soft = None if coverage == "hard" else coverage
    small = js.plan_raster(js.Mesh(verts=V, faces=F), cam, soft=soft)
    behind = js.plan_raster(js.Mesh(verts=V + np.float32([0, 0, 9]), faces=F), cam, soft=soft)
    assert small.windows > 0 and behind.windows == 0
    scene = js.Scene(mesh=js.Mesh(verts=V * 20, faces=F), camera=cam,
                     lights=js.PointLights(positions=[[0.0, 0.0, 5.0]], intensities=[[1.0, 1.0, 1.0]]))
    assert int(np.asarray(js.render_with_fragments(scene, coverage=coverage)[1].face_id >= 0).sum()) > 1000
    for plan in (small, behind):
        with pytest.warns(js.CapacityWarning, match="dropped"):
            _, frags = js.render_with_fragments(scene, coverage=coverage, plan=plan)
        assert int(frags.dropped) > 0


def test_capacity_check_inside_the_program_can_be_left_out():
    """check_capacity=False: no host callback in the program (JAX's fast dispatch path stays on), no
    warning; the count stays available on the fragments. Concrete results are checked regardless."""
    import warnings

    tiny = js.RasterPlan(capacities=(8,) * len(js.raster.WINDOW_SIZES), clip=False)
    full = js.plan_raster(SCENE.mesh, SCENE.camera)

    def program(check, plan):
        return jax.jit(lambda s: js.render_with_fragments(s, plan=plan, check_capacity=check))

    assert "callback" in program(True, full).lower(SCENE).as_text()
    assert "callback" not in program(False, full).lower(SCENE).as_text()
    with warnings.catch_warnings():
        warnings.simplefilter("error", js.CapacityWarning)
        img, frags = program(False, tiny)(SCENE)
        jax.block_until_ready(img)
    assert int(frags.dropped) > 0
    with pytest.warns(js.CapacityWarning, match="dropped"):  # not traced: checked on the host
        js.render(SCENE, plan=tiny, check_capacity=False)


def test_eager_renders_plan_once_per_geometry(monkeypatch):
    """A scene rebuilt with a new material (an eager fitting loop) is validated again but not re-planned;
    new vertex positions or a new camera are re-planned; an invalid material is still refused."""
    import importlib

    render_mod = importlib.import_module("jaxshade.render")
    calls = []
    real = render_mod.plan_raster
    monkeypatch.setattr(render_mod, "plan_raster", lambda *a, **k: calls.append(1) or real(*a, **k))
    scene = SCENE.replace(mesh=SCENE.mesh.replace(verts=SCENE.mesh.verts + 0.0))  # fresh leaves
    first = js.render(scene)
    for kd in (0.3, 0.5):
        js.render(scene.replace(material=js.Material(ka=0.1, kd=kd, ks=0.2, n=5.0)))
    assert len(calls) == 1
    np.testing.assert_array_equal(np.asarray(js.render(scene)), np.asarray(first))
    js.render(scene.replace(mesh=scene.mesh.replace(verts=scene.mesh.verts * 1.01)))
    assert len(calls) == 2
    js.render(scene.replace(camera=scene.camera.replace(eye=scene.camera.eye + 0.1)))
    assert len(calls) == 3
    with pytest.raises(js.SceneError, match="kd"):
        js.render(scene.replace(material=js.Material(ka=0.1, kd=float("nan"), ks=0.2, n=5.0)))

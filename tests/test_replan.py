"""jaxshade.Replanner: a user's jitted loss over a moving camera re-plans when capacities overflow,
compiles once per plan, never falls back to the dense path, and never lets a CapacityWarning through."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import icosphere

import jaxshade as js
from jaxshade.replan import plan_views


def _scene(res=(40, 40)):
    v, f = icosphere(1, 1.0)
    v = v * np.array([1.3, 1.0, 0.8])
    colors = 0.5 + 0.5 * np.sin(3 * v)
    mesh = js.Mesh(verts=v.astype(np.float32), faces=f, colors=colors.astype(np.float32))
    cam = js.Camera(eye=(0.0, 0.5, 6.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5),
                    resolution=res)
    return js.Scene(mesh=mesh, camera=cam, lights=js.PointLights(positions=[[2.0, 3.0, 4.0]], intensities=[1.0]),
                    material=js.Material(ka=0.2, kd=0.7, ks=0.3, n=20.0))


SCENE = _scene()
TARGET = jnp.asarray(js.render(SCENE))


def _at(eye):
    return SCENE.replace(camera=dataclasses.replace(SCENE.camera, eye=eye))


def _loss_and_grad(plan, eye):
    def loss(eye):
        img, frags = js.render_with_fragments(_at(eye), coverage="soft", plan=plan, check_capacity=False)
        return jnp.mean((img - TARGET) ** 2), frags.dropped

    (value, dropped), grad = jax.value_and_grad(loss, has_aux=True)(eye)
    return (value, grad), dropped


@pytest.fixture
def no_dense(monkeypatch):
    """Fail if any render takes the plan-free dense path."""
    import sys

    hard = sys.modules["jaxshade.raster.hard"]
    render = sys.modules["jaxshade.render"]  # (the package attribute jaxshade.render is the function)

    def refuse(*a, **k):
        raise AssertionError("the dense fallback was used")

    monkeypatch.setattr(hard, "_zbuffer_dense", refuse)
    monkeypatch.setattr(render, "soft_fragments_dense", refuse)


def test_replanner_replans_a_moving_camera_once_per_plan(no_dense):
    """The camera approaches the object (which grows on screen) until the first plan overflows: the helper re-plans,
    the returned values are those of a render with enough capacity, and the function compiles once per plan."""
    step = js.Replanner(_loss_and_grad, lambda eye: (SCENE.mesh, _at(eye).camera), coverage="soft", headroom=1.2)
    eye0 = np.asarray(SCENE.camera.eye)
    eyes = [jnp.asarray(eye0 * (1.0 - 0.09 * k), jnp.float32) for k in range(6)]  # 6 -> 3.3: the object doubles
    # reference: one generous plan for every eye (the union of the plans of all of them)
    big = None
    for eye in eyes:
        (big,) = plan_views([(SCENE.mesh, _at(eye).camera)], soft=js.Soft(), headroom=1.5,
                            previous=None if big is None else (big,))
    reference = jax.jit(_loss_and_grad, static_argnums=0)
    values = []
    for eye in eyes:
        value, grad = step(eye)
        assert np.all(np.isfinite(np.asarray(grad)))
        (ref, ref_grad), dropped = reference(big, eye)
        assert int(dropped) == 0
        np.testing.assert_allclose(float(value), float(ref), rtol=1e-5, atol=1e-8)  # nothing was dropped
        np.testing.assert_allclose(np.asarray(grad), np.asarray(ref_grad), rtol=1e-4, atol=1e-7)
        values.append(float(value))
    assert len(step.plans) >= 2, "the approach should overflow the first plan"
    assert step.traces == len(step.plans)
    first, last = step.plans[0], step.plans[-1]
    assert last.windows > first.windows  # capacities only grow (the union with the old plan)
    assert values[0] < values[-1]


def test_replanner_shares_compiled_code_between_instances(no_dense):
    """A second Replanner of the same function and the same plans compiles nothing (define fn once)."""
    geometry = lambda eye: (SCENE.mesh, _at(eye).camera)  # noqa: E731
    eye = jnp.asarray(SCENE.camera.eye)
    a = js.Replanner(_loss_and_grad, geometry, coverage="soft")
    a(eye)
    b = js.Replanner(_loss_and_grad, geometry, coverage="soft")
    b(eye)
    assert a.plans == b.plans and a.traces <= 1 and b.traces == 0


def test_plan_views_unites_with_previous_plans():
    views = [(SCENE.mesh, SCENE.camera), (SCENE.mesh, _at(jnp.asarray([0.0, 0.5, 3.0])).camera)]
    small, big = plan_views(views, soft=js.Soft())
    assert big.windows > small.windows
    again = plan_views(views[::-1], soft=js.Soft(), previous=(small, big))
    assert again[0] == small.union(big) and again[1] == big.union(small)


def test_replanner_errors():
    with pytest.raises(js.OptionError, match="headroom"):
        js.Replanner(_loss_and_grad, lambda eye: (SCENE.mesh, SCENE.camera), headroom=0.5)
    with pytest.raises(js.OptionError, match="coverage"):
        js.Replanner(_loss_and_grad, lambda eye: (SCENE.mesh, SCENE.camera), coverage="fuzzy")
    bad = js.Replanner(_loss_and_grad, lambda eye: SCENE)
    with pytest.raises(js.OptionError, match="geometry function must return"):
        bad(jnp.asarray(SCENE.camera.eye))

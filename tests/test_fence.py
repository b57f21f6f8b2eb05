"""The materialization fences: values and derivatives unchanged, the fence where it is meant to be."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxshade._fence import fenced, fenced_derivatives
from jaxshade.interpolate import interpolate_corners


def _case(seed=0, F=7, P=11):
    rng = np.random.default_rng(seed)
    table = jnp.asarray(rng.normal(size=(F, 3, 3)), jnp.float32)
    face_id = jnp.asarray(rng.integers(-1, F, size=(P,)), jnp.int32)
    bary = jnp.asarray(rng.dirichlet(np.ones(3), size=P), jnp.float32)
    return table, face_id, bary


def _loss(interp):
    return lambda table, face_id, bary: jnp.sum(jnp.clip(interp(table, face_id, bary), -0.5, 0.5) ** 2)


def _hlo(fn, *args):
    return jax.jit(fn).lower(*args).compile().as_text()


def test_fenced_values_and_gradients_unchanged():
    table, face_id, bary = _case()
    ref = jax.grad(_loss(interpolate_corners), argnums=(0, 2))(table, face_id, bary)
    got = jax.jit(jax.grad(_loss(fenced(interpolate_corners)), argnums=(0, 2)))(table, face_id, bary)
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g, r, rtol=1e-6, atol=1e-7)


def test_fenced_derivatives_match_plain_function():
    table, face_id, bary = _case(1)
    f = fenced_derivatives(interpolate_corners)
    # the forward value is the plain function's, compiled the same way
    np.testing.assert_array_equal(jax.jit(f)(table, face_id, bary), jax.jit(interpolate_corners)(table, face_id, bary))
    ref = jax.grad(_loss(interpolate_corners), argnums=(0, 2))(table, face_id, bary)
    got = jax.jit(jax.grad(_loss(f), argnums=(0, 2)))(table, face_id, bary)
    for r, g in zip(ref, got):
        np.testing.assert_allclose(g, r, rtol=1e-6, atol=1e-7)
    # forward mode (the fitting's Gauss-Newton steps use jacfwd)
    dt, db = jnp.ones_like(table), jnp.full_like(bary, 0.25)
    _, t_ref = jax.jvp(lambda t, b: interpolate_corners(t, face_id, b), (table, bary), (dt, db))
    _, t_got = jax.jit(lambda t, b: jax.jvp(lambda t, b: f(t, face_id, b), (t, b), (dt, db)))(table, bary)
    np.testing.assert_allclose(t_got, t_ref, rtol=1e-6, atol=1e-7)


def test_fenced_derivatives_under_vmap_and_pytrees():
    tables = jnp.stack([_case(s)[0] for s in range(3)])
    _, face_id, bary = _case(5)

    def g(params, face_id, bary):  # a pytree argument
        return interpolate_corners(params["t"] * params["s"], face_id, bary)

    def loss(fn):
        return lambda t: jnp.sum(fn({"t": t, "s": jnp.float32(2.0)}, face_id, bary) ** 2)

    ref = jax.vmap(jax.grad(loss(g)))(tables)
    got = jax.jit(jax.vmap(jax.grad(loss(fenced_derivatives(g)))))(tables)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)


def test_fenced_derivatives_fence_only_the_derivative():
    """The forward program has no conditional (the value fuses into its consumers); the gradient
    program has one (the incoming cotangent is materialized before the transpose)."""
    table, face_id, bary = _case(2)
    f = fenced_derivatives(interpolate_corners)
    assert "conditional(" not in _hlo(lambda t, i, b: jnp.clip(f(t, i, b), 0, 1), table, face_id, bary)
    assert "conditional(" in _hlo(jax.grad(_loss(f)), table, face_id, bary)
    assert "conditional(" not in _hlo(jax.grad(_loss(interpolate_corners)), table, face_id, bary)

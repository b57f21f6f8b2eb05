"""jaxshade.numerics: values and boundary gradients of every safe_* primitive.

Each primitive is checked in float32 and float64 (x64 switched on for the
latter and restored afterwards) with NaN checking on, at ordinary inputs
(value and gradient against the closed form) and at the boundary (zero
vector, zero or negative base, vanishing denominator), where the gradient
must be finite and equal to the documented value -- exactly, not nearly:
the double-``where`` pattern makes it an exact 0.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxshade import numerics as nm


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    """float32 / float64 with NaN checking on; both config flags restored afterwards."""
    old_x64, old_nans = jax.config.jax_enable_x64, jax.config.jax_debug_nans
    jax.config.update("jax_enable_x64", request.param == "float64")
    jax.config.update("jax_debug_nans", True)
    try:
        yield np.dtype(request.param).type
    finally:
        jax.config.update("jax_debug_nans", old_nans)
        jax.config.update("jax_enable_x64", old_x64)


def rtol(dtype):
    # closed-form comparisons: a few ulps of the dtype
    return 1e-6 if dtype == np.float32 else 1e-14


def arr(x, dtype):
    return jnp.asarray(np.asarray(x, dtype))


def test_tiny(dtype):
    t = nm.tiny(dtype)
    assert t == (1e-18 if dtype == np.float32 else 1e-150)
    # its reciprocal square (the size of a derivative of 1/x at the threshold) is finite in the dtype
    assert np.isfinite(np.asarray(1.0 / np.asarray(t, dtype) ** 2, dtype))


# ----------------------------------------------------------------------------- safe_norm


def test_safe_norm_values(dtype):
    x = arr([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]], dtype)
    n = nm.safe_norm(x)
    assert n.dtype == dtype and n.shape == (3,)
    np.testing.assert_allclose(np.asarray(n), [5.0, 0.0, 1e-3], rtol=rtol(dtype))
    assert nm.safe_norm(x, keepdims=True).shape == (3, 1)
    np.testing.assert_allclose(np.asarray(nm.safe_norm(x, axis=0)), [np.sqrt(9 + 1e-6), 4.0, 0.0], rtol=rtol(dtype))


def test_safe_norm_gradient_at_zero_is_exactly_zero(dtype):
    g = jax.grad(lambda v: nm.safe_norm(v))(arr([0.0, 0.0, 0.0], dtype))
    assert g.dtype == dtype
    np.testing.assert_array_equal(np.asarray(g), 0.0)
    # below the threshold: also zero (not 1e9-sized noise)
    s = 1e-20 if dtype == np.float32 else 1e-80  # squared: below tiny(dtype)
    g = jax.grad(lambda v: nm.safe_norm(v))(arr([s, 0.0, -s], dtype))
    np.testing.assert_array_equal(np.asarray(g), 0.0)


def test_safe_norm_gradient_elsewhere(dtype):
    x = np.asarray([1.0, -2.0, 2.0], dtype)
    g = jax.grad(lambda v: nm.safe_norm(v))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(g), x / 3.0, rtol=rtol(dtype))
    # just above the threshold the gradient is the unit vector, finite
    x = np.asarray([2e-9 if dtype == np.float32 else 2e-75, 0.0, 0.0], dtype)
    g = jax.grad(lambda v: nm.safe_norm(v))(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(g), [1.0, 0.0, 0.0], rtol=rtol(dtype))


# ----------------------------------------------------------------------------- safe_normalize / safe_rsqrt


def test_safe_normalize_values(dtype):
    x = arr([[0.0, 3.0, 4.0], [0.0, 0.0, 0.0], [-1e-6, 0.0, 0.0]], dtype)
    u = np.asarray(nm.safe_normalize(x))
    assert u.dtype == dtype
    np.testing.assert_allclose(u, [[0, 0.6, 0.8], [0, 0, 0], [-1, 0, 0]], rtol=rtol(dtype), atol=0)


def test_safe_normalize_jacobian_at_zero_is_exactly_zero(dtype):
    J = jax.jacrev(nm.safe_normalize)(arr([0.0, 0.0, 0.0], dtype))
    assert J.shape == (3, 3)
    np.testing.assert_array_equal(np.asarray(J), 0.0)
    J = jax.jacfwd(nm.safe_normalize)(arr([0.0, 0.0, 0.0], dtype))
    np.testing.assert_array_equal(np.asarray(J), 0.0)


def test_safe_normalize_jacobian_elsewhere(dtype):
    x = np.asarray([1.0, 2.0, -2.0], dtype)
    J = np.asarray(jax.jacrev(nm.safe_normalize)(jnp.asarray(x)))
    u = x / 3.0
    np.testing.assert_allclose(J, (np.eye(3) - np.outer(u, u)) / 3.0, rtol=1e-5 if dtype == np.float32 else 1e-13,
                               atol=1e-7 if dtype == np.float32 else 1e-16)
    # tiny but above the threshold: large (1/|x|) but finite
    s = 1e-8 if dtype == np.float32 else 1e-70
    J = np.asarray(jax.jacrev(nm.safe_normalize)(arr([s, 0.0, 0.0], dtype)))
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J[1, 1], 1.0 / s, rtol=1e-5)


def test_safe_rsqrt(dtype):
    sq = arr([4.0, 0.0, 1e-30 if dtype == np.float32 else 1e-200], dtype)
    np.testing.assert_allclose(np.asarray(nm.safe_rsqrt(sq)), [0.5, 0.0, 0.0], rtol=rtol(dtype))
    g = jax.grad(lambda s: jnp.sum(nm.safe_rsqrt(s)))(sq)
    np.testing.assert_allclose(np.asarray(g), [-0.5 * 4.0 ** -1.5, 0.0, 0.0], rtol=rtol(dtype))


# ----------------------------------------------------------------------------- safe_pow


N_VALUES = (0.3, 1.0, 2.0, 1000.0)


@pytest.mark.parametrize("n", N_VALUES)
def test_safe_pow_values(dtype, n):
    x = np.asarray([0.5, 0.9999, 1.0, 0.0, -0.5, -1.0], dtype)
    y = np.asarray(nm.safe_pow(jnp.asarray(x), arr(n, dtype)))
    assert y.dtype == dtype
    want = np.where(x > 0, np.maximum(x, 0) ** n, 0.0)
    np.testing.assert_allclose(y, want, rtol=1e-5 if dtype == np.float32 else 1e-12)


@pytest.mark.parametrize("n", N_VALUES)
def test_safe_pow_gradients_at_zero_and_below(dtype, n):
    """0^n and max(x, 0)^n for x < 0: value 0, d/dx = 0 and d/dn = 0 exactly (documented)."""
    grad = jax.grad(lambda x, e: nm.safe_pow(x, e), argnums=(0, 1))
    for x in (0.0, -0.0, -0.25, -1.0, 1e-30 if dtype == np.float32 else 1e-200):
        gx, gn = grad(arr(x, dtype), arr(n, dtype))
        assert gx.dtype == dtype and gn.dtype == dtype
        assert float(gx) == 0.0 and float(gn) == 0.0, (x, n, gx, gn)


@pytest.mark.parametrize("n", N_VALUES)
def test_safe_pow_gradients_inside(dtype, n):
    """d/dx = n x^(n-1) and d/dn = x^n log x for a positive base."""
    grad = jax.grad(lambda x, e: nm.safe_pow(x, e), argnums=(0, 1))
    tol = 1e-5 if dtype == np.float32 else 1e-12
    for x in (0.25, 0.7, 0.999, 1.0):
        gx, gn = grad(arr(x, dtype), arr(n, dtype))
        x = float(np.asarray(x, dtype))  # the base actually used
        np.testing.assert_allclose(float(gx), n * x ** (n - 1), rtol=tol, atol=1e-30)
        np.testing.assert_allclose(float(gn), x ** n * np.log(x), rtol=tol, atol=1e-30)


def test_safe_pow_small_base_small_exponent_finite(dtype):
    """n < 1 near the threshold: x^(n-1) is large but finite (the base is bounded away from 0)."""
    grad = jax.grad(lambda x, e: nm.safe_pow(x, e), argnums=(0, 1))
    for x in (1e-11, 1e-9, 1e-6) if dtype == np.float32 else (1e-99, 1e-50, 1e-6):
        for n in (0.01, 0.5):
            gx, gn = grad(arr(x, dtype), arr(n, dtype))
            assert np.isfinite(float(gx)) and np.isfinite(float(gn))
            np.testing.assert_allclose(float(gx), n * x ** (n - 1), rtol=1e-4)


def test_safe_pow_broadcast_exponent_gradient(dtype):
    """A scalar exponent against an array base: d/dn sums only the positive bases."""
    x = np.asarray([0.5, 0.0, -0.3, 0.25], dtype)
    gn = jax.grad(lambda e: jnp.sum(nm.safe_pow(jnp.asarray(x), e)))(arr(2.0, dtype))
    want = 0.25 * np.log(0.5) + 0.0625 * np.log(0.25)
    np.testing.assert_allclose(float(gn), want, rtol=1e-6 if dtype == np.float32 else 1e-13)


# ----------------------------------------------------------------------------- safe_div / safe_reciprocal


def test_safe_div_values(dtype):
    a = arr([1.0, 2.0, 3.0, 4.0, 5.0], dtype)
    b = arr([2.0, -4.0, 0.0, -0.0, 1e-30 if dtype == np.float32 else 1e-200], dtype)
    q = np.asarray(nm.safe_div(a, b))
    assert q.dtype == dtype
    np.testing.assert_allclose(q, [0.5, -0.5, 0.0, 0.0, 0.0], rtol=rtol(dtype))
    np.testing.assert_allclose(np.asarray(nm.safe_div(a, b, fallback=7.0)), [0.5, -0.5, 7.0, 7.0, 7.0],
                               rtol=rtol(dtype))


def test_safe_div_gradient_with_vanishing_denominator(dtype):
    grad = jax.grad(lambda a, b: nm.safe_div(a, b, 0.5), argnums=(0, 1))
    for b in (0.0, -0.0, 1e-30 if dtype == np.float32 else 1e-200):
        ga, gb = grad(arr(3.0, dtype), arr(b, dtype))
        assert float(ga) == 0.0 and float(gb) == 0.0, (b, ga, gb)
    ga, gb = grad(arr(3.0, dtype), arr(-2.0, dtype))
    np.testing.assert_allclose([float(ga), float(gb)], [-0.5, -0.75], rtol=rtol(dtype))


def test_safe_div_gradient_just_above_threshold_finite(dtype):
    """Right above the threshold 1/b^2 is huge but finite in the dtype (the threshold is chosen so)."""
    b = 2.0 * nm.tiny(dtype)
    ga, gb = jax.grad(lambda a, b: nm.safe_div(a, b), argnums=(0, 1))(arr(1.0, dtype), arr(b, dtype))
    assert np.isfinite(float(ga)) and np.isfinite(float(gb))
    np.testing.assert_allclose(float(ga), 1.0 / b, rtol=1e-5)


def test_safe_reciprocal(dtype):
    b = arr([4.0, 0.0, -0.5], dtype)
    np.testing.assert_allclose(np.asarray(nm.safe_reciprocal(b)), [0.25, 0.0, -2.0], rtol=rtol(dtype))
    g = jax.grad(lambda b: jnp.sum(nm.safe_reciprocal(b)))(b)
    np.testing.assert_allclose(np.asarray(g), [-1 / 16, 0.0, -4.0], rtol=rtol(dtype))


def test_safe_ops_under_jit_and_vmap(dtype):
    """The same values compiled and batched (the renderer uses them inside jit)."""
    x = arr([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]], dtype)
    f = jax.jit(jax.vmap(jax.grad(lambda v: nm.safe_norm(v) + jnp.sum(nm.safe_normalize(v)))))
    g = np.asarray(f(x))
    assert np.all(np.isfinite(g))
    np.testing.assert_array_equal(g[0], 0.0)

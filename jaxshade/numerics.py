"""Safe numerical primitives: the one place where NaN-prone operations live.

Every function here has a finite value *and* a finite gradient for every finite
input, including the boundary cases (zero vectors, ``0 ** n``, vanishing
denominators). They use the "double ``where``" pattern: the unsafe operation is
evaluated on a substituted harmless input wherever the result would be masked
out, so that no NaN or Inf is ever produced -- not even in the branch that
``where`` discards, whose cotangent would otherwise be ``0 * inf = NaN``.

All functions are elementwise or reduce over one explicit axis, and keep the
dtype of their inputs.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["safe_norm", "safe_normalize", "safe_pow", "safe_rsqrt", "safe_div", "safe_reciprocal", "tiny"]


def tiny(dtype) -> float:
    """A threshold below which a squared length or denominator counts as zero.

    ``sqrt(finfo.tiny)``-ish: large enough that its reciprocal square is finite
    in the given floating dtype (float32: 1e-18, float64: 1e-150).
    """
    return 1e-18 if jnp.finfo(dtype).bits <= 32 else 1e-150


def safe_norm(x: jnp.ndarray, axis: int = -1, keepdims: bool = False) -> jnp.ndarray:
    """Euclidean norm along ``axis`` with gradient 0 (not NaN) at the zero vector.

    Args:
      x: float [..., D].
    Returns:
      float [...] (or [..., 1] with ``keepdims``).
    """
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    nonzero = sq > tiny(x.dtype)
    # NaN shim: sqrt'(0) = inf; evaluate sqrt on 1 where the result is masked.
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_normalize(x: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """``x / |x|`` along ``axis``; the zero vector maps to the zero vector (gradient 0).

    Args:
      x: float [..., D].
    Returns:
      float [..., D], unit length or zero.
    """
    return x * safe_rsqrt(jnp.sum(x * x, axis=axis, keepdims=True))


def safe_pow(x: jnp.ndarray, n: jnp.ndarray) -> jnp.ndarray:
    """``max(x, 0) ** n`` for a positive exponent, finite with finite gradients.

    This is the specular lobe ``max(R.V, 0) ** n``. Non-positive bases give 0
    (the highlight faces away), and so do bases below a tiny threshold, where
    the true value ``x ** n`` is below ``tiny ** n`` anyway. Both gradients
    (in ``x`` and in ``n``) are then exactly 0; elsewhere the value is
    ``exp(n * log(x))`` with the exact derivatives ``n x^(n-1)`` and
    ``x^n log x``. ``n`` is expected positive (the material type enforces
    it); ``n < 1`` is allowed and stays finite because the base is bounded
    away from zero where it is evaluated.

    Args:
      x: float [...], typically a cosine in [-1, 1].
      n: float, broadcastable to ``x``.
    Returns:
      float [...] in [0, inf).
    """
    eps = 1e-12 if jnp.finfo(x.dtype).bits <= 32 else 1e-100
    pos = x > eps
    # NaN shim: log(0) = -inf; d/dn of 0**n would be 0 * -inf = NaN.
    logx = jnp.log(jnp.where(pos, x, 1.0))
    return jnp.where(pos, jnp.exp(n * logx), 0.0)


def safe_rsqrt(sq: jnp.ndarray) -> jnp.ndarray:
    """``1 / sqrt(sq)`` for a squared length ``sq >= 0``; 0 (gradient 0) where it vanishes."""
    nonzero = sq > tiny(sq.dtype)
    # NaN shim: rsqrt(0) = inf.
    return jnp.where(nonzero, jax.lax.rsqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def safe_div(a: jnp.ndarray, b: jnp.ndarray, fallback: float = 0.0) -> jnp.ndarray:
    """``a / b`` where ``|b|`` is not vanishing, ``fallback`` elsewhere (gradient 0 there)."""
    ok = jnp.abs(b) > tiny(jnp.result_type(a, b))
    # NaN shim: a / 0 and its cotangent a / 0**2.
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), fallback)


def safe_reciprocal(b: jnp.ndarray, fallback: float = 0.0) -> jnp.ndarray:
    """``1 / b`` where ``|b|`` is not vanishing, ``fallback`` elsewhere."""
    return safe_div(jnp.ones_like(b), b, fallback)

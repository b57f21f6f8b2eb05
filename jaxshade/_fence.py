"""A materialization fence for XLA's CPU backend.

XLA:CPU fuses gather-heavy producers (the G-buffer interpolation, the
per-pixel barycentrics) into every consumer loop, and the per-light loops then
recompute them per light and per channel (measured 2-3x slower for the cat
scene at 512 x 512). ``optimization_barrier`` does not help: the CPU pipeline
strips it before fusion. A conditional's branch is a separate computation, so
``fenced(f)(*args)`` evaluates ``f`` inside both branches of a ``lax.cond``
whose predicate XLA cannot fold: ``x == x or x != x`` on one element of the
first argument (true for every value, NaN included). Its outputs are then
materialized. (A cond whose branches are the identity, or whose predicate
comes from an RNG op, was measured to be simplified away.) Values and
gradients are unchanged.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["fenced"]


def fenced(f):
    """``f`` with its outputs materialized (a fusion boundary on CPU)."""

    @functools.wraps(f)
    def wrapper(*args):
        leaves = [x for x in jax.tree_util.tree_leaves(args) if getattr(x, "size", 0) > 0]
        if not leaves:
            return f(*args)
        x0 = jax.lax.stop_gradient(leaves[0]).reshape(-1)[0]
        return jax.lax.cond((x0 == x0) | (x0 != x0), f, f, *args)

    return wrapper

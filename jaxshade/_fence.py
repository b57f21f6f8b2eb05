"""A materialization fence for XLA's CPU backend.

XLA:CPU fuses gather-heavy producers (the G-buffer interpolation, the
per-pixel barycentrics) into every consumer loop, and the per-light loops then
recompute them per light and per channel (measured 2-3x slower for the cat
scene at 512 x 512). ``optimization_barrier`` does not help: the CPU pipeline
strips it before fusion. A conditional's branch is a separate computation, so
``fenced(f)(*args)`` evaluates ``f`` inside a branch of a conditional
(``lax.switch``) whose index XLA cannot fold: 0 where ``r == r or r != r``
(true for every value, NaN included) on a scalar drawn by XLA's stateful RNG
op, which constant folding never evaluates. Its outputs are then materialized;
the other branch (never taken) returns zeros. (With ``f`` in both branches
every fenced function, and every fence nested in it, was traced and compiled
twice: the cat at 512^2, Phong, traced to 7731 jaxpr equations and 23.7k
optimized HLO instructions, then 2420 and 7.8k; compile time -27%, warm time
unchanged.) ``f`` is traced once, as the taken branch (it was traced to a
jaxpr first and then replayed into the branch), and the fences of one trace
share one index (each RNG op expands into ~150 HLO instructions on the CPU):
the cat at 512^2 with the fewest window sizes, 4626 -> 3712 optimized HLO
instructions, trace 0.49-0.66 -> 0.43 s; the edge-mode soft cat at 256^2,
13324 -> 11493 and 0.88-0.96 -> 0.43-0.56 s; compile -3 to -15%, warm time
unchanged (interleaved, a loaded machine). (A predicate
computed from the arguments is folded when they are constants -- a scene
closed over by a jitted function -- and the fence vanishes: measured 2-3x
slower renders; a cond whose branches are the identity is simplified away.)
When no argument is traced, ``f`` runs directly: under ``jit`` its result
is then a constant, computed once while tracing. Values and gradients are
unchanged.

Only on the CPU backend. On a GPU or TPU a conditional's predicate is read on
the host (a synchronization per fence) and the fusion problem it solves is
XLA:CPU's, so there ``fenced(f)`` and ``fenced_derivatives(f)`` call ``f``
itself. The backend is decided when the fenced function is traced:
:func:`jaxshade._jit.platform` (JAX's default device). :func:`set_fences`
(or the environment variable ``JAXSHADE_FENCES`` = ``auto`` | ``on`` | ``off``)
forces them on or off, for comparisons; jaxshade's own programs are compiled
once per setting (:mod:`jaxshade._jit`), so a change applies at their next
call, while a user's own ``jax.jit`` keeps what it traced.
"""
from __future__ import annotations

import functools
import os
import weakref

import jax
import jax.numpy as jnp
import numpy as np
from jax._src import core as _core

from . import _jit

__all__ = ["fenced", "fenced_derivatives", "fences_on", "set_fences"]

FENCE_MODES = ("auto", "on", "off")
_mode: str | None = None  # set_fences; None: the environment variable decides


def set_fences(mode: str | None) -> None:
    """"auto" (fences on the CPU backend only), "on", "off"; None: ``JAXSHADE_FENCES`` decides (default auto)."""
    global _mode
    if mode is not None and mode not in FENCE_MODES:
        from .errors import OptionError

        raise OptionError(f"fences mode must be one of {FENCE_MODES} or None, got {mode!r}")
    _mode = mode


def fences_on() -> bool:
    """Whether fences are traced in now (see the module)."""
    mode = _mode or os.environ.get("JAXSHADE_FENCES", "auto")
    if mode not in FENCE_MODES:
        from .errors import OptionError

        raise OptionError(f"JAXSHADE_FENCES must be one of {FENCE_MODES}, got {mode!r}")
    return mode == "on" or (mode == "auto" and _jit.platform() == "cpu")


_jit.TRACE_SETTINGS.append(fences_on)  # the fences are traced in: a program per setting


def _taken_index():
    """int32 [] 0, from a value XLA cannot know in advance: ``r == r or r != r`` (true for every value,
    NaN included) on a scalar of XLA's stateful RNG op, which constant folding never evaluates.

    One per trace (the fences of one function share it): each RNG op expands into ~150 HLO instructions
    of random-bit arithmetic on the CPU. A nested trace (a fence inside a fenced function) makes its own.
    """
    trace = getattr(_core.trace_ctx, "trace", None)  # JAX's current trace (internal: None disables sharing)
    hit = _indices.get(trace) if trace is not None else None
    if hit is None:
        r = jax.lax.rng_uniform(jnp.float32(0), jnp.float32(1), ())
        hit = jnp.where((r == r) | (r != r), 0, 1).astype(jnp.int32)
        if trace is not None:
            _indices[trace] = hit
    return hit


_indices = weakref.WeakKeyDictionary()  # trace -> its index (a tracer of that trace)


def fenced(f):
    """``f`` with its outputs materialized (a fusion boundary on CPU; ``f`` itself elsewhere)."""

    @functools.wraps(f)
    def wrapper(*args):
        leaves, tree = jax.tree_util.tree_flatten(args)
        if not fences_on() or not any(isinstance(x, jax.core.Tracer) for x in leaves):
            return f(*args)  # constants (e.g. closed over by jit): evaluated once, while tracing
        # f is traced once, as the taken branch; the other (never taken) returns zeros of f's output shapes,
        # recorded when the taken branch was traced (switch traces its branches in order) -- two copies of
        # f would double the program (and every fence nested in f again)
        shapes = []

        def taken(*leaves):
            out = f(*jax.tree_util.tree_unflatten(tree, leaves))
            shapes.append(jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), out))
            return out

        def never(*leaves):
            if not shapes:  # the branches were traced in another order: f's shapes by a trace of their own
                shapes.append(jax.eval_shape(f, *jax.tree_util.tree_unflatten(tree, leaves)))
            return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[0])

        return jax.lax.switch(_taken_index(), (taken, never), *leaves)

    return wrapper


def fenced_derivatives(f):
    """``f`` as is, with its derivatives (tangents, hence cotangents) computed behind a fence.

    For a gather-heavy ``f`` whose output feeds cheap elementwise code (the
    interpolation before compositing): the forward value stays fusable into its
    consumers, while the backward pass gets the incoming cotangent materialized
    before ``f``'s transpose -- fused into the transpose, XLA:CPU recomputes the
    whole forward expression (gathers included) once per cotangent component
    (measured 2.3 ms of 5 ms for a Gouraud gradient, 5k triangles at 256^2).
    Arguments are pytrees of arrays (everything ``f`` depends on must be passed:
    closed-over values would not be differentiated); integer leaves are not
    differentiated. Works under ``jvp``, ``grad`` and ``vmap``.
    """

    @functools.wraps(f)
    def wrapper(*args):
        if not fences_on():
            return f(*args)
        leaves, tree = jax.tree_util.tree_flatten(args)
        is_float = [jnp.issubdtype(jnp.result_type(x), jnp.inexact) for x in leaves]

        def call(*leaves):
            return f(*jax.tree_util.tree_unflatten(tree, leaves))

        g = jax.custom_jvp(call)

        @g.defjvp
        def g_jvp(primals, tangents):
            def tangent(primals, float_tangents):
                it = iter(float_tangents)
                full = [next(it) if fl else np.zeros(np.shape(p), jax.dtypes.float0)
                        for p, fl in zip(primals, is_float)]
                return jax.jvp(call, tuple(primals), tuple(full))[1]

            return call(*primals), fenced(tangent)(list(primals), [t for t, fl in zip(tangents, is_float) if fl])

        return g(*leaves)

    return wrapper

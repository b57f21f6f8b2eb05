"""Helpers shared by the hard and soft rasterizers and by validation (no imports among those modules).

* :func:`concrete`: numpy leaves of a tree when nothing in it is traced; :func:`is_concrete`: the test alone,
  without copying anything;
* :func:`raster_triangles`, :func:`front_facing`: faces in camera space, near-clipped, optionally culled;
* :func:`gather_columns`: per-column gathers with a fast backward on CPU;
* :func:`compact`: the indices of a mask's true entries, in order, padded to a static capacity;
* :data:`DENSE_CHUNK`: triangles per step of the dense (plan-free) scans;
* :func:`parse_check_capacity`, :func:`report_dropped`: the capacity check of a plan.
"""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .. import _jit
from ..camera import world_to_camera
from ..errors import CapacityWarning, OptionError
from ..types import Camera
from .clip import RasterTriangles, clip_near, no_clip

__all__ = ["DENSE_CHUNK", "compact", "concrete", "is_concrete", "front_facing", "raster_triangles",
           "gather_columns", "parse_check_capacity", "report_dropped"]

#: triangles per step of the dense scans (hard and soft)
DENSE_CHUNK = 16


def concrete(tree):
    """The tree with numpy leaves if every array leaf is concrete (also under ``grad``), else None."""
    try:
        return jax.tree_util.tree_map(lambda x: np.asarray(jax.lax.stop_gradient(x)), tree)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
            jax.errors.TracerIntegerConversionError):
        return None


def is_concrete(tree) -> bool:
    """Whether every leaf has a value now (not traced by ``jit``/``vmap``; ``grad``'s tracers of concrete
    values count as concrete). Copies nothing: on an accelerator :func:`concrete` is a device-to-host copy."""
    return all(not isinstance(x, jax.core.Tracer) or x.to_concrete_value() is not None
               for x in jax.tree_util.tree_leaves(tree))


def compact(mask, capacity: int, fill: int = 0):
    """The indices of ``mask``'s true entries in increasing order, padded with ``fill`` to ``capacity``.

    Args: mask: bool [n]; capacity: static int; fill: the index of the padding entries.
    Returns: (idx int32 [capacity], count int32 []: true entries, which may exceed the capacity --
    those beyond it are left out).

    A scatter of every entry to its rank in the prefix sum; on the CPU backend, when the capacity is small
    against n (``capacity * log2(n) <= n``), a binary search for each rank in the prefix sum instead:
    XLA:CPU runs a scatter as a serial loop over its n updates. Measured, jitted alone, the 2-core machine
    under load: 2 x 512^2 pixel pairs into 2560 (the edge pass), scatter 6.3-6.7 ms, search 1.9-2.5 ms
    (``jnp.nonzero(size=...)``: 5.4-5.8 ms), and the edge pass's blends of the 20k sphere at 512^2 9.4 ->
    4.9 ms (interleaved in one process); 20480 triangles into 12000, scatter 0.28-0.30 ms, search
    0.45-0.67 ms. The search is a loop of log2(n) steps (``searchsorted(method="scan")``): unrolled it
    ran 0.3-0.5 ms faster, but its 1.5k HLO instructions per use took the cat's soft forward at 256^2
    from 16.6k to 23.4k instructions and its compile from 5.4 to 7.7 s.
    """
    n = mask.shape[0]
    c = jnp.cumsum(mask, dtype=jnp.int32)
    count = c[-1] if n else jnp.zeros((), jnp.int32)
    if _jit.platform() == "cpu" and 0 < capacity * int(np.ceil(np.log2(max(n, 2)))) <= n:
        k = jnp.arange(1, capacity + 1, dtype=jnp.int32)
        idx = jnp.searchsorted(c, k, side="left", method="scan").astype(jnp.int32)  # first i: c[i] >= k
        return jnp.where(k <= count, idx, jnp.int32(fill)), count
    idx = jnp.full((capacity,), fill, jnp.int32).at[jnp.where(mask, c - 1, capacity)].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop")
    return idx, count


def front_facing(cam):
    """bool [F]: faces whose right-hand-rule normal ``cross(B - A, C - A)`` points toward the eye.

    Args: cam: float [F, 3, 3] camera-space vertices (the eye at the origin).
    With the eye at the origin, the face is front-facing when
    ``dot(normal, A) = det(A, B, C) < 0`` (the same sign as its projected area).
    """
    a, b, c = cam[:, 0], cam[:, 1], cam[:, 2]
    return jnp.sum(a * jnp.cross(b, c), axis=-1) < 0


def raster_triangles(verts, faces, camera: Camera, clip: bool = True,
                     cull: bool = False) -> tuple[RasterTriangles, jnp.ndarray]:
    """Faces in camera space, near-clipped.

    Args:
      verts: float [V, 3]; faces: int32 [F, 3].
      clip: clip against the near plane (else faces crossing it are dropped and counted).
      cull: drop back faces (see :func:`front_facing`).
    Returns:
      (:class:`RasterTriangles` with T = 2F if ``clip`` else F,
       int32 [] number of faces that crossed the near plane but were not clipped).
    """
    cam = world_to_camera(verts, camera)[faces]
    tris = clip_near(cam, camera.near) if clip else no_clip(cam, camera.near)
    crossing = jnp.zeros((), jnp.int32)
    front = front_facing(cam) if cull else True
    # a face that repeats a vertex index is degenerate whatever the arithmetic says (padding faces are such)
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2]) & front
    tris = RasterTriangles(cam=tris.cam, basis=tris.basis, valid=tris.valid & keep[tris.parent], parent=tris.parent)
    if not clip:  # faces cut by the near plane would be lost: count them (culled ones are not drawn anyway)
        n_in = jnp.sum(cam[..., 2] >= camera.near, axis=-1)
        crossing = jnp.sum((n_in > 0) & (n_in < 3) & front).astype(jnp.int32)
    return tris, crossing


def gather_columns(table, idx):
    """Gather rows of ``table`` [T, ...] at ``idx`` [...] as one array per trailing component.

    Returns a nested list mirroring the trailing shape (e.g. [3][2] for [T, 3, 2]).
    In differentiable code this beats one row gather: the backward pass of a row
    gather assembles its [Q, K] cotangent by concatenating computed columns,
    which XLA:CPU fuses into one loop that recomputes every column's whole
    expression per element (measured 5-10x slower for vertex gradients).
    """
    if table.ndim == 1:
        return table[idx]
    return [gather_columns(table[:, k], idx) for k in range(table.shape[1])]


def _warn_dropped(n):
    # summed over a batch when called from vmapped code, on the host (np.sum(n) would compile n.sum())
    n = int(n) if np.ndim(n) == 0 else int(np.asarray(n).sum())
    if n > 0:
        warnings.warn(
            f"raster capacity exceeded: {n} windows/faces were dropped from this image; "
            "make a new plan (jaxshade.plan_raster) with more headroom, or render without a plan",
            CapacityWarning, stacklevel=2)


def parse_check_capacity(value) -> bool:
    """Validate a ``check_capacity`` value (True or False)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise OptionError(f"check_capacity must be True or False, got {value!r}")


def report_dropped(dropped, in_program: bool = True):
    """Warn (:class:`CapacityWarning`) if a plan's capacities were exceeded.

    Concrete counts are checked at once. Traced ones (under ``jit``/``vmap``) are
    checked when the program runs, by a host callback that runs only if something
    was dropped (an unconditional one cost 1-3 ms per render: it synchronizes with
    the host); ``in_program=False`` leaves traced counts unchecked. Even unused,
    the callback costs every call of the program: JAX's C++ dispatch fast path
    does not run programs with host callbacks (0.4-0.9 ms per call measured, 5k
    triangles at 256^2 and 512^2).
    """
    if not isinstance(dropped, jax.core.Tracer):
        _warn_dropped(dropped)
        return
    if in_program:
        jax.lax.cond(jnp.any(dropped > 0), lambda d: jax.debug.callback(_warn_dropped, d), lambda d: None, dropped)

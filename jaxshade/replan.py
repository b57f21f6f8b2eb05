"""Static capacities for a jitted loop whose geometry moves: plan, check ``dropped``, re-plan between steps.

A jitted function of a camera or of vertex positions must be given a
:class:`~jaxshade.RasterPlan` (``render(..., plan=plan)``): without one, traced
geometry takes the slow dense path. But the plan's capacities were counted for
one geometry; once the optimizer has moved the camera or the vertices enough,
a window or fragment capacity can be exceeded and work is dropped (counted in
``render_with_fragments(...)[1].dropped``). :class:`Replanner` owns that
bookkeeping::

    def loss_and_grad(plan, eye):                      # plan: static, first argument
        def loss(eye):
            img, frags = js.render_with_fragments(scene_at(eye), coverage="soft", plan=plan,
                                                  check_capacity=False)
            return jnp.mean((img - target) ** 2), frags.dropped
        (value, dropped), grad = jax.value_and_grad(loss, has_aux=True)(eye)
        return (value, grad), dropped                  # (output, dropped)

    step = js.Replanner(loss_and_grad, lambda eye: (scene.mesh, scene_at(eye).camera), coverage="soft")
    for i in range(100):
        value, grad = step(eye)                        # re-plans and re-runs when something was dropped
        eye = eye - lr * grad

Each call runs the jitted function with the current plan and reads its
``dropped`` count (one host synchronization, which a loop that reads its loss
makes anyway). When something was dropped, the output is discarded, a new plan
is counted from the *current concrete* geometry with ``headroom`` (united with
the old one, so capacities only grow and a geometry that moves back and forth
does not alternate between plans), and the function runs again. The jitted
function therefore compiles once per plan (:attr:`Replanner.traces`), never per
step, and never silently falls back to the dense path: it always receives a
plan. Compiled code is shared by every Replanner of the same function (define
``fn`` once, at module level, not as a fresh closure per loop).
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import numpy as np

from ._jit import _RELEASE_HOOKS
from .errors import OptionError
from .raster.binning import RasterPlan
from .raster.hard import plan_raster
from .types import Camera, Mesh

__all__ = ["Replanner", "plan_views"]


def _views(geometry) -> tuple[list, bool]:
    """((mesh, camera) pairs, whether a single pair was given) from what ``geometry`` returned."""
    if isinstance(geometry, tuple) and len(geometry) == 2 and isinstance(geometry[0], Mesh):
        return [geometry], True
    try:
        views = list(geometry)
    except TypeError:
        views = None
    if not views or not all(isinstance(v, tuple) and len(v) == 2 and isinstance(v[0], Mesh)
                            and isinstance(v[1], Camera) for v in views):
        raise OptionError("the geometry function must return a (jaxshade.Mesh, jaxshade.Camera) pair or a "
                          f"non-empty list of them, got {type(geometry).__name__}")
    return views, False


def plan_views(views: Sequence[tuple[Mesh, Camera]], *, soft=None, headroom: float = 1.5,
               previous: Sequence[RasterPlan] | None = None) -> tuple[RasterPlan, ...]:
    """One plan per (mesh, camera) view, counted from concrete geometry with ``headroom``.

    Args:
      views: (mesh, camera) pairs (concrete arrays).
      soft: None for hard coverage, else the :class:`jaxshade.Soft` the plans must serve.
      headroom: capacity factor over the counted work (>= 1).
      previous: plans to unite with, view by view (capacities never shrink).
    Returns:
      tuple of :class:`RasterPlan`, one per view.
    """
    cull = False if soft is not None else "auto"
    plans = []
    for k, (mesh, cam) in enumerate(views):
        p = plan_raster(mesh, cam, soft=soft, headroom=headroom, cull_backfaces=cull)
        if previous is not None:
            old = previous[k]
            p = old.union(p) if old.cull == p.cull else p
        plans.append(p)
    return tuple(plans)


#: fn, static argument positions -> (jitted fn, [trace count]): Replanners of one function share compiled code
_JITS: dict = {}


def _release():
    for jitted, _ in _JITS.values():
        jitted.clear_cache()


_RELEASE_HOOKS.append(_release)  # jaxshade.release_programs clears these too


def _jitted(fn, static_argnums: tuple):
    key = (fn, static_argnums)
    if key not in _JITS:
        counter = [0]

        def traced(plan, *args):
            counter[0] += 1  # runs at trace time only: one per compile
            return fn(plan, *args)

        _JITS[key] = (jax.jit(traced, static_argnums=(0,) + tuple(i + 1 for i in static_argnums)), counter)
    return _JITS[key]


class Replanner:
    """A jitted function of moving geometry with capacities managed between calls (see the module docstring).

    Args:
      fn: ``fn(plan, *args) -> (output, dropped)``. ``plan`` is static: a
        :class:`RasterPlan`, or a tuple of them (one per view) when ``geometry``
        returns a list of views. ``dropped``: an int array (any shape) of work
        dropped for lack of capacity, e.g. ``frags.dropped`` of every render
        (render with ``check_capacity=False``: this object does the checking).
      geometry: ``geometry(*args) -> (mesh, camera)`` or a list of such pairs:
        the geometry ``fn`` renders for these arguments (called on concrete
        arguments, outside ``jit``, only when a plan is made).
      coverage: "hard", "soft" or a :class:`jaxshade.Soft`: what the plans are counted for.
      headroom: capacity factor over the counted work when planning (default 1.5).
      static_argnums: positions in ``args`` of further static (hashable) arguments.
      plan: a first plan to try (e.g. the last plan of a similar loop: a plan that is large enough
        is used as is, with no counting pass and no new compile); None: counted at the first call.
      max_replans: re-plans allowed within one call before giving up (RuntimeError).
    Attributes:
      plan: the current plan (None before the first call); plans: every plan used, in order;
      traces: how many times ``fn`` was traced (compiled) during this object's calls: at most
        ``len(plans)`` (fewer when another Replanner of the same ``fn`` compiled a plan already:
        the compiled code is shared by every Replanner of one function).
    """

    def __init__(self, fn: Callable[..., Any], geometry: Callable[..., Any], *, coverage="soft",
                 headroom: float = 1.5, static_argnums: Sequence[int] = (), plan=None, max_replans: int = 3):
        from .render import parse_coverage

        if not callable(fn) or not callable(geometry):
            raise OptionError("Replanner needs a function fn(plan, *args) and a function geometry(*args)")
        if not (float(headroom) >= 1.0 and np.isfinite(float(headroom))):
            raise OptionError(f"headroom must be a finite number >= 1, got {headroom!r}")
        self.soft = parse_coverage(coverage)
        self.headroom = float(headroom)
        self.max_replans = int(max_replans)
        if plan is not None and not (isinstance(plan, RasterPlan) or (
                isinstance(plan, tuple) and plan and all(isinstance(p, RasterPlan) for p in plan))):
            raise OptionError(f"plan must be a jaxshade.RasterPlan or a tuple of them, got {type(plan).__name__}")
        self.plan = plan
        self.plans: list = [] if plan is None else [plan]
        self.traces = 0
        self._geometry = geometry
        self._single = None if plan is None else isinstance(plan, RasterPlan)
        self._jit, self._counter = _jitted(fn, tuple(int(i) for i in static_argnums))

    def replan(self, *args):
        """Count a new plan from the geometry of ``args`` (united with the current one) and make it current."""
        views, single = _views(self._geometry(*args))
        previous = None
        if self.plan is not None:
            previous = (self.plan,) if self._single else self.plan
            if len(previous) != len(views):
                previous = None
        plans = plan_views(views, soft=self.soft, headroom=self.headroom, previous=previous)
        self._single = single
        self.plan = plans[0] if single else plans
        self.plans.append(self.plan)
        return self.plan

    def __call__(self, *args):
        """``fn``'s output for ``args``, computed with a plan that dropped nothing."""
        if self.plan is None:
            self.replan(*args)
        for attempt in range(self.max_replans + 1):
            before = self._counter[0]
            out, dropped = self._jit(self.plan, *args)
            self.traces += self._counter[0] - before
            n = int(np.sum(np.asarray(dropped)))
            if n == 0:
                return out
            if attempt == self.max_replans:
                break
            old = self.plan
            if self.replan(*args) == old:
                raise RuntimeError(f"{n} windows/fragments were dropped with a plan counted for this very geometry: "
                                   "the geometry function does not return what fn renders")
        raise RuntimeError(f"still {n} windows/fragments dropped after {self.max_replans} re-plans")

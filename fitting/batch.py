"""``fit_batch``: many independent fits, each device step one vmapped program over the problem axis.

    results = fitting.batch.fit_batch(problems, steps=100, starts=8)   # one FitResult per problem

How: every problem runs :func:`fitting.solve.fit_steps`, the fit written as a
generator that yields each device computation (a :class:`fitting.solve.Step`:
an Adam step of all starts, or the residuals and Jacobian of one point) and
receives its result; everything else (set-up, successive halving, the
Levenberg-Marquardt decisions, the report) is the same host code as
:func:`fitting.fit`. The driver here advances all problems together: at each
round it groups the pending steps by kind, static configuration and shapes,
stacks each group along a new leading axis, pads it to the batch size (one
compiled program per kind and shape, whatever the number of problems still
running) and runs ``jit(vmap(STEP_FUNCTIONS[kind]))`` on it, with the batch
axis sharded over the local devices (:func:`jaxshade.batch.batch_mesh`).

Problems batch together when their step shapes agree: same free set and
light count, views, and samples per view. ``pad_to="pixels"`` (default) pads
every view to the pixel count of the largest camera so that problems of one
resolution always agree (``pad_to=None``: each problem's own bucket, fewer
wasted samples but possibly several groups). Soft coverage buckets its
fragments per problem, so soft problems may split into several groups.

Results equal those of :func:`fitting.fit` on each problem up to floating
point summation order (padding adds exact zeros; tested to ``rtol=1e-4`` on the
fitted parameters); sharded runs equal unsharded ones to the same tolerance
(measured 4e-7), and runs with the same batch size are bit-identical whatever
the batch's composition (resumed or multi-process runs, tested).
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np

from jaxshade._jit import program_jit
from jaxshade.batch import batch_mesh, shard

from . import solve
from ._progress import progress_bar
from .objective import as_camera_list

__all__ = ["fit_batch", "problem_kwargs", "drive", "BATCH_TRACE_COUNTS"]

#: Traces of the batched step functions, per kind (tests count compiles with it).
BATCH_TRACE_COUNTS = {kind: 0 for kind in solve.STEP_FUNCTIONS}
_KEYS = ("scene", "targets", "cameras", "truth")


def problem_kwargs(problem) -> dict:
    """A problem -> keyword arguments of :func:`fitting.solve.fit_steps`.

    Accepts a :class:`fitting.problems.Problem` (its truth is passed for the report's
    errors), a mapping with ``scene``, ``targets`` and optionally ``cameras``,
    ``truth`` and per-problem fit options (``free``, ``fixed``, ``seed``, ...), or a
    tuple ``(scene, targets[, cameras])``.
    """
    from .problems import Problem

    if isinstance(problem, Problem):
        return dict(scene=problem.scene, targets=problem.targets, cameras=problem.cameras, truth=problem.truth)
    if isinstance(problem, Mapping):
        if "scene" not in problem or "targets" not in problem:
            raise ValueError("a problem mapping needs 'scene' and 'targets'")
        return dict(problem)
    if isinstance(problem, (tuple, list)) and len(problem) in (2, 3):
        return dict(zip(_KEYS, problem))
    raise TypeError(f"a problem is a fitting.problems.Problem, a mapping or (scene, targets[, cameras]); got "
                    f"{type(problem).__name__}")


def _batched(kind: str):
    def run(static, *args):
        BATCH_TRACE_COUNTS[kind] += 1  # trace time only
        return jax.vmap(lambda *a: solve.STEP_FUNCTIONS[kind](static, *a))(*args)

    return program_jit(run, static_argnums=0)


_BATCHED = {kind: _batched(kind) for kind in solve.STEP_FUNCTIONS}


def _signature(args):
    leaves, tree = jax.tree_util.tree_flatten(args)
    return tree, tuple((np.shape(x), np.dtype(x.dtype if hasattr(x, "dtype") else type(x)).str) for x in leaves)


class _Stacker:
    """Stacks argument pytrees of a group onto the mesh; remembers stacks of unchanged objects (the fit data)."""

    def __init__(self, mesh, size: int = 8):
        self.mesh, self.size, self.items = mesh, size, {}

    def __call__(self, pos: int, objs: list):
        key = (pos, tuple(id(o) for o in objs))
        hit = self.items.pop(key, None)
        if hit is None:
            stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *objs)
            hit = (objs, shard(stacked, self.mesh))
        self.items[key] = hit  # keeps objs alive: their ids stay unique while cached
        while len(self.items) > self.size:
            self.items.pop(next(iter(self.items)))
        return hit[1]


def drive(gens: Sequence, *, size: int, mesh=None, on_done: Callable | None = None,
          should_stop: Callable[[], bool] | None = None, errors: str = "raise") -> list:
    """Advance :func:`fitting.solve.fit_steps` generators together, batching their steps.

    Args:
      gens: the generators (not started).
      size: problems per batched program (groups are padded to it; a multiple of the device count).
      mesh: :class:`jax.sharding.Mesh` with axis "batch" (default: all local devices).
      on_done: called ``on_done(i, result)`` as soon as problem ``i`` finishes (result: a FitResult,
        or the exception with ``errors="return"``).
      should_stop: polled between rounds; True stops: unfinished problems are closed and stay None.
      errors: "raise" (a problem's exception propagates) or "return" (it becomes that problem's result).
    Returns:
      list of results (None for problems stopped before the end).
    """
    mesh = batch_mesh() if mesh is None else mesh
    ndev = mesh.devices.size
    if size % ndev:
        raise ValueError(f"batch size {size} is not a multiple of the {ndev} devices")
    results: list = [None] * len(gens)
    pending: dict = {}
    stack = _Stacker(mesh)

    def advance(i, action):
        try:
            pending[i] = action()
        except StopIteration as stop:
            pending.pop(i, None)
            results[i] = stop.value
            if on_done is not None:
                on_done(i, stop.value)
        except Exception as e:  # noqa: BLE001 - per problem, by request
            pending.pop(i, None)
            if errors != "return":
                raise
            results[i] = e
            if on_done is not None:
                on_done(i, e)

    try:
        for i, g in enumerate(gens):
            advance(i, g.__next__)
        while pending:
            if should_stop is not None and should_stop():
                break
            groups: dict = {}
            for i, step in pending.items():
                groups.setdefault((step.kind, step.static, _signature(step.args)), []).append(i)
            for (kind, static, _), idx in groups.items():
                for lo in range(0, len(idx), size):
                    part = idx[lo:lo + size]
                    chosen = part + [part[0]] * (size - len(part))  # pad with copies of the first problem
                    args = [stack(k, [pending[i].args[k] for i in chosen]) for k in range(len(pending[part[0]].args))]
                    try:
                        out = jax.device_get(_BATCHED[kind](static, *args))
                    except KeyboardInterrupt:
                        for i in part:
                            advance(i, lambda g=gens[i]: g.throw(KeyboardInterrupt()))
                        continue
                    for j, i in enumerate(part):
                        res = jax.tree_util.tree_map(lambda x, j=j: x[j], out)
                        advance(i, lambda g=gens[i], r=res: g.send(r))
    finally:
        for i in list(pending):
            gens[i].close()
    return results


def _pixels(kw) -> int:
    return max(c.resolution[0] * c.resolution[1] for c in as_camera_list(kw.get("cameras"), kw["scene"]))


def fit_batch(problems: Sequence[Any], *, devices=None, pad_to: int | str | None = "pixels",
              batch_size: int | None = None, progress: bool | None = None, on_result: Callable | None = None,
              should_stop: Callable[[], bool] | None = None, errors: str = "raise", **options) -> list:
    """Fit many independent problems; each device step of all of them is one vmapped, sharded program.

    Args:
      problems: see :func:`problem_kwargs` (a Problem, a mapping or a tuple each).
      devices: devices the problem axis is sharded over (default: all local devices).
      pad_to: samples per view: "pixels" (the largest camera's pixel count), an int, or None (per problem).
      batch_size: problems per program (default: all; rounded up to a multiple of the device count).
        Problems are still advanced together; a group larger than this runs as several programs.
      progress: a tqdm bar of finished problems: None (default) when stderr is a terminal or a notebook,
        True always, False never (see :mod:`fitting._progress`).
      on_result: ``on_result(i, result)`` when problem ``i`` finishes (before the others).
      should_stop: polled between steps; returning True stops (unfinished problems get None).
      errors: "raise" or "return" (a problem's exception becomes its result).
      **options: options of :func:`fitting.fit` shared by every problem (a problem mapping may override them).
    Returns:
      list of :class:`fitting.FitResult` in the order of ``problems`` (a KeyboardInterrupt gives each
      problem its best parameters so far, ``interrupted=True``, as :func:`fitting.fit` does).
    """
    kws = [problem_kwargs(p) for p in problems]
    if not kws:
        return []
    if pad_to == "pixels":
        pad_to = max(_pixels(kw) for kw in kws)
    elif pad_to is not None and not (isinstance(pad_to, int) and pad_to > 0):
        raise ValueError(f"pad_to must be 'pixels', a positive int or None, got {pad_to!r}")
    mesh = batch_mesh(devices)
    ndev = mesh.devices.size
    size = int(batch_size) if batch_size else len(kws)
    size = ndev * math.ceil(max(size, 1) / ndev)
    gens = [solve.fit_steps(**{**options, **kw, "progress": False, "pad_to": kw.get("pad_to", pad_to)}) for kw in kws]
    bar = progress_bar(len(gens), desc="fit-batch", unit="problem", progress=progress)

    def done(i, res):
        if bar is not None:
            bar.update(1)
        if on_result is not None:
            on_result(i, res)

    try:
        return drive(gens, size=size, mesh=mesh, on_done=done, should_stop=should_stop, errors=errors)
    finally:
        if bar is not None:
            bar.close()

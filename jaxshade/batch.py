"""Batches: many cameras of one scene, many scenes of one static shape, on all local devices, in bounded memory.

    images = jaxshade.render_cameras(scene, cameras)        # [B, M, N, 3] JAX array, differentiable
    images = jaxshade.render_scenes(scenes)                 # meshes of different sizes are padded
    images = jaxshade.batch.render_cameras_numpy(scene, cameras)   # NumPy, chunks copied to the host

Both ``vmap`` :func:`jaxshade.render` over the batch with one raster plan (the
union of the items' plans), shard the batch axis over the local devices
(:func:`batch_mesh`: a 1-D :class:`jax.sharding.Mesh` named ``"batch"``) and run
it in chunks sized from a memory budget (:func:`map_batched`).
``render_cameras`` and ``render_scenes`` return JAX arrays and can be
differentiated (``jax.grad`` through them gives the unbatched renders'
gradients; the plan is then computed from the concrete values, or pass one
under ``jit``). ``render_cameras_numpy`` and ``render_scenes_numpy`` copy
each chunk's images to host memory as it finishes, so a batch larger than the
device memory fits; they cannot be differentiated.

Padding rule (:func:`pad_scenes`, :func:`pad_meshes`): scenes that differ in
sizes are brought to common shapes, invisibly:

* vertices: every mesh gets ``max V + 1`` vertices; the appended *dummy*
  vertices (color 0) are copies of the mesh's vertex 0: inside the mesh's
  bounding box, so nothing that depends on it (the soft depth range) changes;
* faces: every mesh gets ``max F`` faces; a padding face is ``(d, d, d)`` on the
  first dummy vertex ``d``: zero area, so it covers no pixel center under the
  fill rule (hard) and has zero mask (soft), takes no part in the depth test,
  and its normal (classic rule) is the zero vector, added to the dummy vertex
  only. Real faces keep their indices, so images and face ids are those of the
  unpadded scene (hard path: bit for bit, tested on the unbatched path; soft: to
  float rounding, 1e-7 measured). Under ``jit`` the rounding of the (equal) corners can leave a
  padding face a sub-ulp area, so a plan may count a few windows for it: make
  plans on the padded meshes (as :func:`render_scenes` does). ``dummy="behind"``
  (:func:`pad_scenes`) puts the dummy vertex behind the camera instead, where the
  rasterizer drops padding faces before any window is counted (hard coverage
  only: it changes the soft depth range);
* uvs: rows ``(0, 0)`` appended, padding faces' ``face_uvs`` point at row 0;
  a mesh without colors gets white ones (the renderer's default) when others have colors;
* lights: ``max L`` lights; padding lights sit at light 0 with intensity 0 (they add exactly 0);
* ``ka``, ``kd``, ``ks``, ``ambient``: scalars are broadcast to RGB when any scene has RGB values.
Textures must have one size, and resolution, near plane and texture wrap
(static fields) must agree.

Chunking rule (:func:`map_batched`): the budget is bytes per device (argument
``memory_budget``, else the environment variable ``JAXSHADE_MEMORY_BUDGET``
such as ``"512M"``, else :data:`DEFAULT_MEMORY_BUDGET`). The program for the whole
batch is compiled (not run) and XLA's memory analysis (arguments + outputs +
temporaries, per device) read; if it exceeds the budget, the bytes per item
are estimated as (program bytes - shared argument bytes) / items per device,
the chunk is the number of items that fits, and the chunk's program is
compiled and checked (shrunk while it is over). Chunks are padded to one size
(one compile) by repeating the last item.

Processes: :func:`init_distributed` starts ``jax.distributed`` (from arguments,
the ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``
environment variables, or a cluster's own detection such as Slurm or Open MPI),
:func:`process_share` says which items a process handles, and
:func:`launch_local` starts N processes on 127.0.0.1 (tests, one machine).
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import os
import signal
import socket
import subprocess
import sys
from typing import Any, Callable, Hashable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._jit import program_jit
from .errors import OptionError, SceneError
from .raster.binning import RasterPlan
from .raster.hard import plan_raster, resolve_cull
from .types import Camera, Mesh, PointLights, Scene

__all__ = ["DEFAULT_MEMORY_BUDGET", "parse_budget", "pad_meshes", "pad_scenes", "stack", "unstack", "batch_mesh",
           "shard", "ChunkPlan", "map_batched", "batch_plan", "render_cameras", "render_scenes", "render_cameras_numpy",
           "render_scenes_numpy", "process_share",
           "init_distributed", "launch_local", "program_bytes"]

#: Default device memory budget per device for one chunk (bytes).
DEFAULT_MEMORY_BUDGET = 1 << 30
_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def parse_budget(value: int | str | None = None) -> int:
    """Bytes per device: ``value`` (an int, or a string such as ``"512M"``, ``"2G"``), else
    ``$JAXSHADE_MEMORY_BUDGET``, else :data:`DEFAULT_MEMORY_BUDGET`."""
    if value is None:
        value = os.environ.get("JAXSHADE_MEMORY_BUDGET") or DEFAULT_MEMORY_BUDGET
    if isinstance(value, str):
        text = value.strip().lower().removesuffix("b").removesuffix("i")
        unit = text[-1:] if text[-1:] in _UNITS and text[-1:] else ""
        try:
            value = float(text[:-1] if unit else text) * _UNITS[unit]
        except ValueError:
            raise OptionError(f"memory budget {value!r} is not a byte count such as 800000000, '512M' "
                              "or '2G'") from None
    if not value > 0:
        raise OptionError(f"memory budget must be positive, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------- padding
def _padded_rows(a, rows: int, fill):
    a = jnp.asarray(a)
    if a.shape[0] == rows:
        return a
    pad = jnp.broadcast_to(jnp.asarray(fill, a.dtype), (rows - a.shape[0],) + a.shape[1:])
    return jnp.concatenate([a, pad])


def pad_meshes(meshes: Sequence[Mesh], *, dummy: Sequence | None = None) -> list[Mesh]:
    """Meshes padded to one vertex, face and uv count (see the module docstring for the rule).

    Args:
      meshes: the meshes.
      dummy: per mesh, the position [3] of its dummy vertices (default: its vertex 0); a point
        behind the camera (as :func:`pad_scenes` chooses) keeps padding out of the rasterizer.
    Returns the meshes unchanged when their sizes already agree. Padding faces
    are degenerate (zero area) on an appended dummy vertex: they cover nothing.
    """
    meshes = list(meshes)
    if not meshes:
        return meshes
    if len({m.texture_wrap for m in meshes}) > 1:
        raise SceneError("meshes of one batch must share texture_wrap")
    tex = {None if m.texture is None else tuple(m.texture.shape) for m in meshes}
    if len(tex) > 1:
        raise SceneError(f"meshes of one batch need textures of one size (or none), got {sorted(map(str, tex))}")
    colored = any(m.colors is not None for m in meshes)
    uv = {m.uvs is not None for m in meshes}
    if len(uv) > 1:
        raise SceneError("either every mesh of a batch has uvs or none has")
    sizes = {(m.num_verts, m.num_faces, None if m.uvs is None else m.uvs.shape[0]) for m in meshes}
    if len(sizes) == 1 and all((m.colors is not None) == colored for m in meshes):
        return meshes
    V = max(m.num_verts for m in meshes) + 1
    F = max(m.num_faces for m in meshes)
    out = []
    for k, m in enumerate(meshes):
        d = m.num_verts
        verts = _padded_rows(m.verts, V, m.verts[0] if dummy is None else jnp.asarray(dummy[k], m.verts.dtype))
        faces = _padded_rows(m.faces, F, d)
        colors = None
        if colored:
            c = m.colors if m.colors is not None else jnp.ones_like(m.verts)
            colors = _padded_rows(c.astype(m.verts.dtype), V, 0.0)
        uvs = face_uvs = None
        if m.uvs is not None:
            T = max(x.uvs.shape[0] for x in meshes)
            uvs = _padded_rows(m.uvs, T, 0.0)
            face_uvs = _padded_rows(m.face_uvs, F, 0)
        out.append(Mesh(verts=verts, faces=faces, colors=colors, uvs=uvs, face_uvs=face_uvs, texture=m.texture,
                        texture_wrap=m.texture_wrap))
    return out


def _rgb_if_any(values):
    if any(np.ndim(v) >= 1 and np.shape(v)[-1] == 3 for v in values):
        return [jnp.broadcast_to(jnp.asarray(v), (3,)) for v in values]
    return values


def pad_scenes(scenes: Sequence[Scene], *, dummy: str = "vertex0") -> list[Scene]:
    """Scenes brought to one static shape: meshes by :func:`pad_meshes`, lights padded with
    zero-intensity lights, scalar coefficients broadcast to RGB where others are RGB.

    ``dummy``: where the dummy vertices sit: at ``"vertex0"`` (default) or ``"behind"`` the camera
    (``2 eye - target``: padding faces never reach the rasterizer; hard coverage only).
    """
    if dummy not in ("behind", "vertex0"):
        raise OptionError(f"dummy must be 'behind' or 'vertex0', got {dummy!r}")
    scenes = list(scenes)
    if not scenes:
        return scenes
    for name in ("resolution", "near"):
        vals = {getattr(s.camera, name) for s in scenes}
        if len(vals) > 1:
            raise SceneError(f"scenes of one batch must share Camera.{name}, got {sorted(vals)}")
    spot = [k for k, s in enumerate(scenes) if s.lights.spot_directions is not None]
    if spot:
        raise SceneError(f"scenes[{spot[0]}] has spot lights: a batch pads point lights only (render spot-lit "
                         "scenes one at a time)")
    if len({s.material.coating is None for s in scenes}) > 1:
        raise SceneError("scenes of one batch must all have a Material.coating or none (one program for all)")
    lobes = sorted({s.material.specular for s in scenes})
    if len(lobes) > 1:
        raise SceneError(f"scenes of one batch must share Material.specular (one program for all), got {lobes}")
    bounce = [k for k, s in enumerate(scenes) if s.interreflection is not None]
    if bounce:
        raise SceneError(f"scenes[{bounce[0]}] has an interreflection: a batch does not pad its patches (render "
                         "such scenes one at a time)")
    behind = None
    if dummy == "behind":
        behind = [2 * np.asarray(s.camera.eye, np.float64) - np.asarray(s.camera.target, np.float64) for s in scenes]
    meshes = pad_meshes([s.mesh for s in scenes], dummy=behind)
    L = max(s.lights.num_lights for s in scenes)
    coeffs = {k: _rgb_if_any([getattr(s.material, k) for s in scenes]) for k in ("ka", "kd", "ks")}
    ambient = _rgb_if_any([s.ambient for s in scenes])
    out = []
    for i, (s, m) in enumerate(zip(scenes, meshes)):
        lp, li = s.lights.positions, s.lights.intensities
        lights = PointLights(positions=_padded_rows(lp, L, lp[0]), intensities=_padded_rows(li, L, 0.0))
        mat = s.material.replace(ka=coeffs["ka"][i], kd=coeffs["kd"][i], ks=coeffs["ks"][i])  # keeps a coating
        out.append(s.replace(mesh=m, lights=lights, material=mat, ambient=ambient[i]))
    return out


def _traced(tree) -> bool:
    """Whether any leaf is a tracer (under jit, vmap or grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def stack(trees: Sequence[Any]):
    """Pytrees of one structure (static fields included) -> one pytree with a leading batch axis
    (NumPy leaves; JAX ones when any leaf is traced, so that the stack is differentiable)."""
    trees = list(trees)
    if not trees:
        raise OptionError("cannot stack an empty batch")
    structs = {jax.tree_util.tree_structure(t) for t in trees}
    if len(structs) > 1:
        raise SceneError("the items of a batch differ in structure or static fields (resolution, near, texture "
                         "wrap, optional fields): pad them (jaxshade.pad_scenes) or batch them separately")
    shapes = {tuple(np.shape(x) for x in jax.tree_util.tree_leaves(t)) for t in trees}
    if len(shapes) > 1:
        raise SceneError("the items of a batch differ in array shapes: pad them (jaxshade.pad_scenes)")
    if _traced(trees):
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def unstack(tree, n: int | None = None) -> list:
    """The inverse of :func:`stack`: a list of ``n`` pytrees (``n`` defaults to the leading size)."""
    leaves = jax.tree_util.tree_leaves(tree)
    n = leaves[0].shape[0] if n is None else n
    return [jax.tree_util.tree_map(lambda x, i=i: x[i], tree) for i in range(n)]


# ----------------------------------------------------------------------------- devices
def batch_mesh(devices: Sequence | None = None) -> jax.sharding.Mesh:
    """A 1-D device mesh with axis ``"batch"`` over ``devices`` (default: this process's local devices)."""
    devs = list(jax.local_devices() if devices is None else devices)
    if not devs:
        raise OptionError("no devices given")
    return jax.sharding.Mesh(np.asarray(devs, dtype=object), ("batch",))


def shard(tree, mesh: jax.sharding.Mesh, *, batched: bool = True):
    """Put a pytree on ``mesh``: leading axis split over ``"batch"`` (``batched``) or replicated."""
    spec = jax.sharding.PartitionSpec("batch") if batched else jax.sharding.PartitionSpec()
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, spec))


def program_bytes(compiled) -> int:
    """Bytes one device needs for a compiled program: arguments + outputs + temporaries (XLA memory analysis)."""
    m = compiled.memory_analysis()
    if m is None:  # a backend without memory analysis
        return 0
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def _tree_bytes(tree) -> int:
    return int(sum(math.prod(np.shape(x)) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree)))


@dataclasses.dataclass(frozen=True)
class ChunkPlan:
    """How :func:`map_batched` runs a batch.

    Attributes:
      chunk: items per program run (all devices); per_device: items per device per run.
      devices: number of devices the batch axis is split over.
      budget: the memory budget (bytes per device).
      program_bytes: XLA's memory analysis of the chunk's compiled program (bytes per device; -1 when
        ``chunk`` was given and the inputs are traced: nothing was compiled to size it).
      item_bytes: estimated bytes per item per device (0 when the batch fits without chunking).
      unchunked_bytes: the memory analysis of the whole batch as one program (per device; -1 when
        ``chunk`` was given).
    """

    chunk: int
    per_device: int
    devices: int
    budget: int
    program_bytes: int
    item_bytes: int
    unchunked_bytes: int

    @property
    def chunked(self) -> bool:
        return self.item_bytes > 0


_JITTED: dict = {}
_COMPILED: dict = {}


def _vmapped(key, fn):
    if key not in _JITTED:
        _JITTED[key] = program_jit(jax.vmap(fn, in_axes=(None, 0)))
    return _JITTED[key]


def _signature(tree):
    return (jax.tree_util.tree_structure(tree),
            tuple((np.shape(x), np.dtype(x.dtype if hasattr(x, "dtype") else type(x)).str)
                  for x in jax.tree_util.tree_leaves(tree)))


def _take(batch, idx):
    """Items ``idx`` of a batch: a host copy of concrete leaves, a (differentiable) gather of traced ones."""
    return jax.tree_util.tree_map(lambda x: x[idx] if isinstance(x, jax.core.Tracer) else np.asarray(x)[idx], batch)


def _abstract(tree, sharding, rows: int | None = None):
    """ShapeDtypeStructs of a tree's leaves (leading axis ``rows`` if given) placed with ``sharding``.

    Weak types are kept (a Python-scalar leaf such as ``Material(ka=0.2)`` is weakly typed): the program
    compiled from these must be the one the arrays themselves would compile to.
    """
    def leaf(x):
        aval = jax.api_util.shaped_abstractify(x)
        shape = aval.shape if rows is None else (rows,) + aval.shape[1:]
        return jax.ShapeDtypeStruct(shape, aval.dtype, sharding=sharding, weak_type=aval.weak_type)
    return jax.tree_util.tree_map(leaf, tree)


def map_batched(fn: Callable, shared, batch, *, key: Hashable = None, chunk: int | None = None,
                memory_budget: int | str | None = None, devices: Sequence | None = None, numpy: bool = False):
    """``vmap(fn, in_axes=(None, 0))(shared, batch)`` in chunks, sharded over devices; returns (outputs, ChunkPlan).

    Args:
      fn: ``fn(shared, item) -> pytree of arrays`` for one item (traceable).
      shared: pytree given to every item (replicated on every device).
      batch: pytree of arrays with a leading batch axis B (NumPy or JAX).
      key: hashable identity of ``fn`` (its options) for the compile cache (default: ``fn`` itself).
      chunk: items per run (all devices together; rounded up to a multiple of the device count).
        Default: chosen from ``memory_budget`` (see the module docstring).
      memory_budget: bytes per device (int or "512M"); see :func:`parse_budget`. It sizes the forward
        program; a gradient through it needs more (the backward pass keeps every chunk's residuals).
      devices: devices to split the batch over (default: all local devices).
      numpy: copy each chunk's outputs to host memory as it finishes (NumPy outputs: device memory stays
        bounded by one chunk, but nothing can be differentiated). Default: JAX outputs, differentiable
        (``shared`` and ``batch`` may be traced by ``grad`` or ``jit``).
    Returns:
      (outputs: pytree with leading axis B, :class:`ChunkPlan`).
    """
    mesh = batch_mesh(devices)
    n = int(jax.tree_util.tree_leaves(batch)[0].shape[0])
    if n == 0:
        raise OptionError("empty batch")
    traced = _traced((shared, batch))
    if numpy and traced:
        raise OptionError("numpy=True copies outputs to the host: it cannot run on traced inputs (under jit or "
                          "grad); use the JAX outputs (numpy=False)")
    budget = parse_budget(memory_budget)
    jitted = _vmapped(fn if key is None else key, fn)
    cplan, comp = _plan_chunks(jitted, shared, batch, n, mesh, key if key is not None else fn, chunk, budget,
                               traced=traced)
    run = jitted if traced else comp  # a compiled executable takes concrete arrays only
    shared_dev = shard(shared, mesh, batched=False)
    outs = []
    for start in range(0, n, cplan.chunk):
        idx = np.minimum(np.arange(start, start + cplan.chunk), n - 1)  # pad with the last item
        res = run(shared_dev, shard(_take(batch, idx), mesh))
        real = min(cplan.chunk, n - start)
        outs.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:real] if numpy else x[:real], res))
    cat = np.concatenate if numpy else jnp.concatenate
    out = jax.tree_util.tree_map(lambda *xs: cat(xs), *outs) if len(outs) > 1 else outs[0]
    return out, cplan


def _plan_chunks(jitted, shared, batch, n: int, mesh, key, chunk, budget, *,
                 traced: bool = False) -> tuple[ChunkPlan, Any]:
    """The chunk size (the given one, else the largest whose compiled program fits ``budget``) and its
    compiled program, cached by signature. Concrete inputs compile from example chunks of the arrays
    (the program that then runs); traced ones from their shapes alone, only to size the chunk (they run
    ``jitted``), and with a given ``chunk`` nothing is compiled (``program_bytes`` is then -1)."""
    ndev = mesh.devices.size
    spec = jax.sharding.PartitionSpec
    shared_abs = _abstract(shared, jax.sharding.NamedSharding(mesh, spec()))
    shared_sig, item_sig = _signature(shared), _signature(_abstract(batch, None, rows=1))
    dev_ids = tuple(d.id for d in mesh.devices.flat)

    def compiled_for(per_dev):
        ck = (key, per_dev, dev_ids, shared_sig, item_sig, traced)
        if ck not in _COMPILED:
            if traced:
                example = _abstract(batch, jax.sharding.NamedSharding(mesh, spec("batch")), rows=per_dev * ndev)
                _COMPILED[ck] = jitted.lower(shared_abs, example).compile()
            else:
                example = shard(_take(batch, np.zeros(per_dev * ndev, int)), mesh)
                _COMPILED[ck] = jitted.lower(shard(shared, mesh, batched=False), example).compile()
        return _COMPILED[ck]

    full = -(-n // ndev)
    if chunk is not None:
        per_dev = max(1, -(-int(chunk) // ndev))
        if traced:
            return ChunkPlan(per_dev * ndev, per_dev, ndev, budget, -1, 0, -1), None
        comp = compiled_for(per_dev)
        return ChunkPlan(per_dev * ndev, per_dev, ndev, budget, program_bytes(comp), 0, -1), comp
    comp = compiled_for(full)
    whole = program_bytes(comp)
    per_dev, item = full, 0
    if whole > budget and full > 1:
        base = _tree_bytes(shared)
        item = max(1, -(-(whole - base) // full))
        per_dev = int(max(1, min(full - 1, (budget - base) // item)))
        comp = compiled_for(per_dev)
        while program_bytes(comp) > budget and per_dev > 1:
            per_dev = max(1, min(per_dev - 1, int(per_dev * budget / program_bytes(comp))))
            comp = compiled_for(per_dev)
    return ChunkPlan(per_dev * ndev, per_dev, ndev, budget, program_bytes(comp), item, whole), comp


# ----------------------------------------------------------------------------- rendering
def batch_plan(meshes: Sequence[Mesh], cameras: Sequence[Camera], *, cull_backfaces="auto", soft=None,
               **kw) -> RasterPlan:
    """The union of :func:`jaxshade.plan_raster` over (mesh, camera) pairs: one plan for the batch.

    ``cull_backfaces="auto"`` culls only if culling is exact for every pair.
    """
    pairs = list(zip(meshes, cameras))
    cull = all(resolve_cull(cull_backfaces, m, c, soft=soft is not None) for m, c in pairs)
    plan = None
    for m, c in pairs:
        p = plan_raster(m, c, cull_backfaces=cull, soft=soft, **kw)
        plan = p if plan is None else plan.union(p)
    return plan


@dataclasses.dataclass(frozen=True)
class _RenderOptions:
    shader: str
    terms: Any
    coverage: Any
    plan: RasterPlan
    tint_specular: bool
    gate_specular: bool
    cameras: bool  # items are cameras of the shared scene (else: scenes)


def _render_item(opts: _RenderOptions, shared, item):
    from .render import render_with_fragments

    scene = shared.replace(camera=item) if opts.cameras else item
    return render_with_fragments(scene, shader=opts.shader, terms=opts.terms, coverage=opts.coverage, plan=opts.plan,
                                 tint_specular=opts.tint_specular, gate_specular=opts.gate_specular)[0]


def _as_cameras(cameras) -> list[Camera]:
    if isinstance(cameras, Camera):
        if np.ndim(cameras.eye) == 1:
            return [cameras]
        return unstack(cameras)
    cams = list(cameras)
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise OptionError("cameras must be a jaxshade.Camera (with a leading batch axis) or a list of them")
    return cams


def _render_batch(shared, items, key_items, *, cameras: bool, shader, terms, coverage, plan, tint_specular,
                  gate_specular, chunk, memory_budget, devices, return_plan, numpy: bool = False):
    from .lighting import parse_terms
    from .render import parse_coverage
    from .shading import check_shader
    from .validate import validate_scene

    soft = parse_coverage(coverage)
    terms = parse_terms(terms)
    scenes = [shared.replace(camera=c) for c in items] if cameras else items
    for s in scenes:
        check_shader(shader, s)
        validate_scene(s)
    if plan is None:
        plan = batch_plan([s.mesh for s in scenes], [s.camera for s in scenes], soft=soft)
    opts = _RenderOptions(shader, terms, coverage if soft is None else soft, plan, bool(tint_specular),
                          bool(gate_specular), cameras)
    from .render import cast_scene

    dt = scenes[0].mesh.verts.dtype
    batch = stack([cast_scene(x, dt) for x in key_items])
    images, cplan = map_batched(lambda sh, it: _render_item(opts, sh, it), None if shared is None else cast_scene(
        shared, dt), batch, key=opts, chunk=chunk, memory_budget=memory_budget, devices=devices, numpy=numpy)
    return (images, cplan) if return_plan else images


def _numpy_variant(public, impl):
    """The variant of ``render_cameras`` / ``render_scenes`` whose images are NumPy, copied to the host chunk by
    chunk."""
    sig = inspect.signature(public)
    first = next(iter(sig.parameters))

    def variant(items, *args, **options):
        bound = sig.bind(items, *args, **options)
        bound.apply_defaults()
        return impl(**bound.arguments, numpy=True)

    variant.__name__ = variant.__qualname__ = public.__name__ + "_numpy"
    variant.__signature__ = sig
    variant.__doc__ = (f"As :func:`{public.__name__}`, with NumPy images: each chunk is copied to host memory "
                       f"as it finishes, so device memory holds one chunk (for batches larger than it); not "
                       f"differentiable. ``{first}`` and the options are those of :func:`{public.__name__}`.")
    return variant


def render_cameras(scene: Scene, cameras, *, shader: str = "phong", terms="combined", coverage="hard",
                   plan: RasterPlan | None = None, tint_specular: bool = False, gate_specular: bool = True,
                   chunk: int | None = None, memory_budget: int | str | None = None, devices=None,
                   return_plan: bool = False):
    """Images of one scene from many cameras: float JAX array [B, M, N, 3], differentiable.

    Args:
      scene: the scene (its own camera is not used).
      cameras: a list of :class:`Camera` of one resolution and near plane, or a Camera with a leading batch axis.
      shader, terms, coverage, tint_specular, gate_specular: as :func:`jaxshade.render_with_fragments`.
      plan: one :class:`RasterPlan` for every view (default: the union of the views' plans).
      chunk, memory_budget, devices: see :func:`map_batched`.
      return_plan: also return the :class:`ChunkPlan`.
    Returns:
      images equal to ``[render(scene.replace(camera=c), ...) for c in cameras]`` (hard path: exactly),
      and ``jax.grad`` through them equals the loop's (the scene and the cameras may be traced; under
      ``jit`` pass ``plan``). :func:`render_cameras_numpy` returns NumPy images instead.
    """
    return _cameras_batch(**locals())


def _cameras_batch(scene, cameras, *, numpy=False, **options):
    from .shadows import with_plan

    cams = _as_cameras(cameras)  # the shadow maps do not depend on the camera: one plan serves every view
    return _render_batch(with_plan(scene), cams, cams, cameras=True, numpy=numpy, **options)


def render_scenes(scenes: Sequence[Scene], *, pad: bool = True, shader: str = "phong", terms="combined",
                  coverage="hard", plan: RasterPlan | None = None, tint_specular: bool = False,
                  gate_specular: bool = True, chunk: int | None = None, memory_budget: int | str | None = None,
                  devices=None, return_plan: bool = False):
    """Images of many scenes of one static shape: float JAX array [B, M, N, 3], differentiable.

    Args:
      scenes: list of :class:`Scene` (one resolution and near plane).
      pad: bring meshes of different sizes (and light counts, scalar vs RGB coefficients) to one
        shape with :func:`pad_scenes` (invisible padding); False: they must already agree.
      other arguments: as :func:`render_cameras`.
    Returns:
      images equal to ``[render(s, ...) for s in scenes]``: the same coverage; colors to a few
      float32 ulps (XLA:CPU vectorizes shading batched over geometry differently; the padding
      itself changes nothing, bit for bit). Differentiable as :func:`render_cameras`;
      :func:`render_scenes_numpy` returns NumPy images instead.
    """
    return _scenes_batch(**locals())


def _scenes_batch(scenes, *, pad=True, numpy=False, **options):
    scenes = list(scenes)
    if pad:
        scenes = pad_scenes(scenes)
    return _render_batch(None, scenes, scenes, cameras=False, numpy=numpy, **options)


render_cameras_numpy = _numpy_variant(render_cameras, _cameras_batch)
render_scenes_numpy = _numpy_variant(render_scenes, _scenes_batch)


# ----------------------------------------------------------------------------- processes
def process_share(n: int, index: int | None = None, count: int | None = None) -> np.ndarray:
    """Indices of the items of a batch of ``n`` that process ``index`` of ``count`` handles (round robin).

    Defaults: ``jax.process_index()`` and ``jax.process_count()``.
    """
    index = jax.process_index() if index is None else int(index)
    count = jax.process_count() if count is None else int(count)
    return np.arange(index, n, count)


def init_distributed(coordinator: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None, *, timeout: int = 120) -> tuple[int, int]:
    """Start ``jax.distributed`` (CPU collectives: gloo); returns (process index, process count).

    Arguments default to ``$JAX_COORDINATOR_ADDRESS``, ``$JAX_NUM_PROCESSES`` and
    ``$JAX_PROCESS_ID``; when they are absent JAX's cluster detection (Slurm, Open
    MPI, TPU, ...) fills them in. ``$JAX_COORDINATOR_BIND_ADDRESS`` (set by
    :func:`launch_local` to loopback) restricts the coordinator's socket.
    Must run before any other JAX computation of the process.
    """
    env = os.environ
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id,
                               initialization_timeout=timeout)
    return jax.process_index(), jax.process_count()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch_local(n: int, argv: Sequence[str], *, env: dict | None = None, timeout: float | None = None) -> int:
    """Run ``argv`` as ``n`` processes of one ``jax.distributed`` job on 127.0.0.1; returns the worst exit status.

    Each process gets ``JAX_COORDINATOR_ADDRESS`` (a free loopback port),
    ``JAX_COORDINATOR_BIND_ADDRESS`` (the same: nothing listens beyond
    loopback), ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``; the program calls
    :func:`init_distributed`. SIGINT / SIGTERM received here are forwarded to every process.
    """
    if int(n) < 1:
        raise OptionError(f"need at least one process, got {n}")
    port = _free_port()
    base = dict(os.environ if env is None else env)
    base.update(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_COORDINATOR_BIND_ADDRESS=f"127.0.0.1:{port}",
                JAX_NUM_PROCESSES=str(int(n)))
    procs = [subprocess.Popen(list(argv), env={**base, "JAX_PROCESS_ID": str(i)}) for i in range(int(n))]

    def forward(signum, _frame):
        for p in procs:
            if p.poll() is None:
                p.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        codes = [p.wait(timeout=timeout) for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        raise
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    bad = [c for c in codes if c != 0]
    return bad[0] if bad else 0


def _main(argv: Iterable[str] | None = None) -> int:
    """``python -m jaxshade.batch --processes N -- COMMAND ...``: the local launcher."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m jaxshade.batch",
                                description="run COMMAND as N jax.distributed processes on 127.0.0.1")
    p.add_argument("--processes", "-n", type=int, required=True)
    p.add_argument("command", nargs=argparse.REMAINDER)
    a = p.parse_args(list(sys.argv[1:] if argv is None else argv))
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        p.error("give the COMMAND to run")
    return launch_local(a.processes, cmd)


if __name__ == "__main__":
    sys.exit(_main())

"""``render``: the composition of the pipeline stages.

    fragments = rasterize(mesh, camera)          # coverage (hard or soft)
    colors    = shade(scene, fragments, shader)  # interpolate + light
    image     = composite(colors, fragments, background)
"""
from __future__ import annotations

import dataclasses
from typing import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from . import _jit
from ._cache import IdentityCache
from ._fence import fenced
from ._jit import program_jit
from .color import check_encoding, encode
from .errors import OptionError
from .lighting import parse_terms
from .raster.binning import RasterPlan
from .raster.common import is_concrete, parse_check_capacity, report_dropped
from .raster.cull import parse_cull
from .raster.edges import antialias, plan_topology
from .raster.hard import Fragments, _rasterize, check_cull, plan_raster
from .raster.soft import DEFAULT_SOFT, Soft, composite_soft, soft_fragments, soft_fragments_dense
from .shading import check_shader, shade
from .shadows import draw_for, with_plan
from .types import Scene
from .validate import validate_scene

__all__ = ["render", "render_with_fragments", "composite", "cast_scene", "parse_coverage"]

def cast_scene(scene: Scene, dtype) -> Scene:
    """The scene with every floating leaf cast to ``dtype`` (integer leaves untouched)."""
    def cast(x):
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != dtype else x
    return jax.tree_util.tree_map(cast, scene)


def composite(colors, mask, background):
    """Clip shaded colors to [0, 1] and put the background where nothing is covered.

    Args:
      colors: float [M, N, 3]; mask: bool [M, N]; background: float [3].
    Returns:
      float [M, N, 3] in [0, 1].
    """
    return jnp.where(mask[..., None], jnp.clip(colors, 0.0, 1.0), background.astype(colors.dtype))


def _render_hard(scene: Scene, shader, terms, plan, tint_specular, gate_specular=True, cull=False,
                 encoding="linear"):
    """(image float [M, N, 3], :class:`Fragments`) of the hard path (un-jitted)."""
    mesh, cam = scene.mesh, scene.camera
    frags = fenced(lambda v, f, c: _rasterize(v, f, c, plan, cull))(mesh.verts, mesh.faces, cam)  # see jaxshade._fence
    maps = draw_for(scene)  # None without shadows; their dropped work joins the image's count
    colors = shade(scene, frags.face_id, frags.bary, shader=shader, terms=terms, tint_specular=tint_specular,
                   gate_specular=gate_specular, shadow_maps=maps)
    if maps is not None:
        frags = dataclasses.replace(frags, dropped=frags.dropped + maps.dropped)
    return encode(composite(colors, frags.mask, scene.background), encoding), frags


_STATIC = ("shader", "terms", "plan", "tint_specular", "gate_specular", "cull", "encoding")
_render_hard_jit = program_jit(_render_hard, static_argnames=_STATIC)


def _render_soft(scene: Scene, soft: Soft, topology, shader, terms, plan, tint_specular, gate_specular=True,
                 cull=False, encoding="linear"):
    mesh, cam = scene.mesh, scene.camera
    kw = dict(shader=shader, terms=terms, tint_specular=tint_specular, gate_specular=gate_specular)
    if soft.mode == "edge":  # the exact hard image, antialiased at silhouette edges (jaxshade.raster.edges)
        img, frags = _render_hard(scene, plan=plan, cull=cull, **kw)
        img, over = antialias(img, frags.face_id, frags.depth, mesh.verts, mesh.faces, cam, topology,
                              width=soft.width, capacity=None if plan is None else plan.edges,
                              straight_through=soft.straight_through)
        return encode(img, encoding), dataclasses.replace(frags, dropped=frags.dropped + over)
    if plan is None:  # traced geometry without a plan: the dense, chunked fallback (no fragments to count in)
        maps = draw_for(scene, report=True)
        img = soft_fragments_dense(mesh.verts, mesh.faces, cam, soft,
                                   lambda fid, bary: shade(scene, fid, bary, shadow_maps=maps, **kw),
                                   scene.background, cull)
        return encode(img, encoding), None
    frags = fenced(lambda v, f, c, s: soft_fragments(v, f, c, s, plan))(mesh.verts, mesh.faces, cam, soft)
    maps = draw_for(scene)
    colors = shade(scene, frags.face_id, frags.bary, shadow_maps=maps, **kw)
    if maps is not None:
        frags = dataclasses.replace(frags, dropped=frags.dropped + maps.dropped)
    return encode(composite_soft(colors, frags, scene.background, soft, cam.resolution), encoding), frags


_render_soft_jit = program_jit(_render_soft, static_argnames=_STATIC)


def parse_coverage(coverage):
    """``"hard"`` -> None; ``"soft"`` -> the default :class:`Soft`; a :class:`Soft` -> itself."""
    if isinstance(coverage, Soft):
        return coverage
    if coverage == "hard":
        return None
    if coverage == "soft":
        return DEFAULT_SOFT
    raise OptionError(f"unknown coverage {coverage!r}: choose 'hard', 'soft' or a jaxshade.Soft(...) "
                      "(Soft(mode='edge', width=) or Soft(mode='blur', sigma=, gamma=))")


#: scenes already validated, and automatic plans by geometry (vertex positions, faces, camera): a scene
#: rebuilt with new material, lights or colors (an eager fitting loop) is validated again but not re-planned
_validated = IdentityCache()
_plans = IdentityCache()


def _prepare(scene: Scene, shader, terms, coverage, plan, cull="auto"):
    if not isinstance(scene, Scene):
        raise OptionError(f"render expects a jaxshade.Scene, got {type(scene).__name__}")
    check_shader(shader, scene)
    terms = parse_terms(terms)
    soft = parse_coverage(coverage)
    if plan is not None and not isinstance(plan, RasterPlan):
        raise OptionError(f"plan must be a jaxshade.RasterPlan, got {type(plan).__name__}")
    check_cull(plan, cull)
    # the caches below key on the given leaves: the cast is a function of them
    given, scene = scene, cast_scene(scene, scene.mesh.verts.dtype)
    if plan is not None and soft is not None and soft.mode == "edge" and plan.edges == 0:
        raise OptionError("the plan has no capacity for edge-mode soft coverage (plan.edges == 0): make it with "
                          "jaxshade.plan_raster(mesh, camera, soft=jaxshade.Soft())")
    if soft is not None and soft.mode == "blur" and not is_concrete(soft.sigma):
        # traced softness: only a user plan (with margin) serves
        return with_plan(scene), terms, soft, plan, is_concrete(scene.mesh.verts)
    if not is_concrete((scene.mesh.verts, scene.camera)):  # traced: nothing can be checked or planned here
        return with_plan(scene), terms, soft, plan, False  # (raises for shadows without a plan)

    # the concreteness tests copy nothing; values are read (device to host) only on a cache miss
    _validated.get(given, (), lambda: validate_scene(scene))  # raises (and caches nothing) if invalid
    if scene.shadows is not None:  # the shadow maps' plan, cached by the given leaves as the view's below
        scene = scene.replace(shadows=with_plan(given).shadows)
    if plan is None and scene.mesh.num_faces > 0:
        geometry, softness = (given.mesh.verts, given.mesh.faces, given.camera), _softness_key(soft)
        plan = _plans.get((geometry, softness[0]), (softness[1], cull),
                          lambda: plan_raster(scene.mesh, scene.camera, soft=soft, cull_backfaces=cull,
                                              window_sizes="fewest"))
    return scene, terms, soft, plan, True


def _softness_key(soft):
    """(leaf keyed by identity, hashable part) of a plan's softness: a Python or NumPy sigma by value, an
    array sigma by identity (reading it would copy it to the host)."""
    if soft is None:
        return None, None
    if soft.mode == "edge":  # the plan does not depend on the width
        return None, ("edge",)
    if isinstance(soft.sigma, (int, float, np.number, np.ndarray)):
        return None, ("blur", float(soft.sigma), soft.eps)
    return soft.sigma, ("blur", soft.eps)


def render_with_fragments(scene: Scene, *, shader: str = "phong", terms: str | Iterable[str] = "combined",
                          coverage: str = "hard", plan: RasterPlan | None = None, tint_specular: bool = False,
                          gate_specular: bool = True, cull_backfaces="auto", check_capacity: bool = True,
                          encoding: str = "linear"):
    """Like :func:`render`, also returning the fragments.

    ``tint_specular`` and ``gate_specular`` select the color model (see
    :mod:`jaxshade.shading`); the classic assignment's is ``True, False``.
    The fragments' ``dropped`` count is what ``check_capacity`` checks.

    Returns:
      (image float [M, N, 3], :class:`Fragments` for hard coverage or
      :class:`SoftFragments` for soft coverage -- None on the plan-free dense
      soft fallback).
    """
    cull = parse_cull(cull_backfaces)
    check_capacity = parse_check_capacity(check_capacity)
    check_encoding(encoding)
    user_plan = plan is not None
    scene, terms, soft, plan, _ = _prepare(scene, shader, terms, coverage, plan, cull)
    cull = cull is True  # without a plan (traced geometry) "auto" draws every face; a plan carries its own
    M, N = scene.camera.resolution
    if scene.mesh.num_faces == 0:
        dt = scene.mesh.verts.dtype
        img = jnp.broadcast_to(encode(scene.background.astype(dt), encoding), (M, N, 3))
        return img, Fragments(face_id=jnp.full((M, N), -1, jnp.int32), bary=jnp.full((M, N, 3), 1 / 3, dt),
                              depth=jnp.zeros((M, N), dt), dropped=jnp.zeros((), jnp.int32))
    if soft is None:
        img, frags = _render_hard_jit(scene, shader, terms, plan, tint_specular, gate_specular, cull, encoding)
    else:
        topology = plan_topology(plan, scene.mesh.faces) if soft.mode == "edge" else None
        img, frags = _render_soft_jit(scene, soft, topology, shader, terms, plan, tint_specular, gate_specular,
                                      cull, encoding)
    # an automatic plan fits by construction: its count is not read back (a host synchronization) on accelerators
    if plan is not None and (user_plan or _jit.platform() == "cpu" or scene.shadows is not None):
        report_dropped(frags.dropped, check_capacity)
    return img, frags


def render(scene: Scene, *, shader: str = "phong", terms: str | Iterable[str] = "combined",
           coverage: str = "hard", plan: RasterPlan | None = None, cull_backfaces="auto",
           check_capacity: bool = True, encoding: str = "linear") -> jnp.ndarray:
    """Render a scene.

    Args:
      scene: :class:`Scene`.
      shader: "flat", "gouraud", "phong" or "texture".
      terms: "combined", "ambient", "diffuse", "specular", or a tuple of the last three.
      coverage: "hard" (exact z-buffer), "soft" (soft masks with the default
        :class:`Soft` settings) or a :class:`Soft` instance.
      plan: optional :class:`RasterPlan` (static capacities). Computed
        automatically for concrete scenes; pass one under ``jit``/``vmap`` to
        avoid the slower dense fallback.
      cull_backfaces: "auto" (default): skip back faces exactly when that
        cannot change the image -- hard coverage of a closed, outward-oriented
        mesh seen from outside and not cut by the near plane (see
        :mod:`jaxshade.raster.cull`), at about half the rasterization cost.
        True: always skip faces whose normal (right-hand rule) points away from
        the eye (wrong for open or inconsistently wound meshes); False: never.
      check_capacity: with a ``plan`` under ``jit``/``vmap``, warn
        (:class:`CapacityWarning`) from inside the compiled program when the
        plan's capacities were exceeded (default). The check is a host callback
        that runs only then, but a program with one loses JAX's C++ dispatch
        fast path: 0.4-0.9 ms per call (measured, 5k triangles at 256^2 and
        512^2). Pass False in a hot loop whose plan is known to fit and check
        ``render_with_fragments(...)[1].dropped`` yourself. Concrete results
        (no outer ``jit``) are always checked, at no cost.
      encoding: "linear" (default: the shaded radiance, clipped to [0, 1]) or "srgb" (that image sRGB-encoded,
        as an 8-bit file or a display expects it; see :mod:`jaxshade.color`). Static.
    Returns:
      float [M, N, 3] in [0, 1], the dtype of ``scene.mesh.verts``.
    """
    return render_with_fragments(scene, shader=shader, terms=terms, coverage=coverage, plan=plan,
                                 cull_backfaces=cull_backfaces, check_capacity=check_capacity, encoding=encoding)[0]

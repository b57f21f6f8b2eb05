"""The fitting objective: deferred shading of fixed fragments, and the loss.

Geometry and cameras are fixed in a fit of material and lights, so coverage
(which face is seen at which pixel, and with which barycentrics) does not
change from step to step. :func:`make_renderer` therefore rasterizes every
view **once**, keeps only the pixels that a face covers (the *samples*), and
returns a :class:`Renderer` whose :func:`predict` re-runs only
:func:`jaxshade.shade` and :func:`jaxshade.composite` on them. Nothing of the
rasterizer is inside the step (a test checks the jaxpr).

Coverage is chosen in one place, :data:`COVERAGES` (``coverage=`` of
:func:`make_renderer` and :func:`fitting.fit`): a function
``(mesh, camera, *, raster) -> ViewSamples`` that says, for each pixel that
depends on the parameters, which fragments (face id and perspective-correct
barycentrics) it blends with which weights, and how much background it shows.
Hard coverage (:func:`hard_samples`) is the case of one fragment of weight 1
per covered pixel. Soft coverage (``coverage="soft"`` or a :class:`jaxshade.Soft`) returns, for each
pixel it changes, the fragments it blends with their weights: :func:`edge_samples`
for the default edge mode (a silhouette pixel blends its own and a neighbor's
fragment), :func:`soft_samples` for the blur mode (every fragment in the support);
with fixed geometry either soft image is a fixed linear combination of the clipped fragment colors and the
background, so :func:`predict` computes ``sum_c w_c clip(color_c) + w_bg background`` for both.

Loss. The loss is the mean squared error over all pixels and channels of all
views, ``sum_v sum_pixels sum_rgb (image - target)^2 / (V M N 3)``. Pixels that
no face covers show the (fixed) background whatever the parameters; their
squared error is a constant, computed once and added so that the reported loss
is the true image MSE.

Shading mode. For the ``phong`` and ``texture`` shaders, everything about a
sample that depends on geometry only -- its surface point, its interpolated
normal, its color (vertex color or texel) -- is also computed once: the
samples become the vertices of a point "G-buffer mesh" and each step calls
:func:`jaxshade.shade` with ``shader="phong"`` on it (interpolation with
barycentrics (1, 0, 0) returns the stored values exactly), so the step costs
only the lighting. ``gouraud`` and ``flat`` light vertices or faces, so they
shade the real mesh (vertex normals precomputed).
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import jaxshade as js
from jaxshade import Camera, Material, Mesh, OptionError, PointLights, Scene, SceneError
from jaxshade._jit import program_jit
from jaxshade.color import check_encoding, encode, linear_to_srgb_numpy
from jaxshade.interreflection import (
    PatchFormFactors,
    gather,
    gather_specular,
    radiosity,
    reflects_patches,
    sample_form_factors,
)
from jaxshade.lighting import coated_lobe
from jaxshade.raster.edges import edge_blends, plan_topology
from jaxshade.shading import shade_points
from jaxshade.shadows import draw_for, draws_environment, environment_transfer

__all__ = ["ViewSamples", "Renderer", "RenderConfig", "RenderData", "COVERAGES", "make_renderer", "predict",
           "draw_maps", "environment_transfer_once", "target_masks", "hard_samples", "soft_samples", "edge_samples",
           "coverage_function", "check_targets", "target_encoding", "bucket", "stack_cameras", "as_camera_list"]


@dataclasses.dataclass(frozen=True)
class ViewSamples:
    """What a coverage function returns for one view (NumPy; P samples = pixels, K fragments).

    Attributes:
      pixel: int32 [P] flat pixel index ``i * N + j`` of each sample (pixel that depends on the parameters).
      bg_weight: float [P] weight of the background color in the sample.
      face_id: int32 [K] fragment faces.
      bary: float [K, 3] perspective-correct barycentrics of the fragments.
      weight: float [K] blending weight of each fragment's clipped color.
      slot: int32 [K] the sample each fragment belongs to (index into ``pixel``).
      one_per_sample: fragment k is sample k with weight 1 (hard coverage; no blending needed).
    Pixels not listed show the background only.
    """

    pixel: np.ndarray
    bg_weight: np.ndarray
    face_id: np.ndarray
    bary: np.ndarray
    weight: np.ndarray
    slot: np.ndarray
    one_per_sample: bool = False


# ----------------------------------------------------------------------------- coverage functions
_DENSE_LIMIT = 3e7  # pixels x faces below which the dense rasterizer (one compile per shape) is used


@program_jit
def _rasterize_dense(verts, faces, camera):
    # traced geometry without a plan: jaxshade's documented dense path (pixels x faces,
    # compiled once per mesh shape and resolution, shared by every camera)
    return js.rasterize(Mesh(verts=verts, faces=faces), camera)


def rasterize_once(mesh: Mesh, camera: Camera, *, raster: str = "auto") -> js.Fragments:
    """Hard fragments of one view (concrete inputs), with the rasterizer choice of ``raster``.

    ``"windows"``: :func:`jaxshade.rasterize` with its automatic plan (fast, one
    compile per plan); ``"dense"``: the dense path (one compile per mesh shape
    and resolution, cost pixels x faces); ``"auto"``: dense when pixels x faces
    is below 3e7, else windows. Both give identical fragments.
    """
    M, N = camera.resolution
    if raster == "auto":
        raster = "dense" if M * N * max(mesh.num_faces, 1) <= _DENSE_LIMIT else "windows"
    if raster == "dense":
        return _rasterize_dense(mesh.verts, mesh.faces, camera)
    if raster == "windows":
        return js.rasterize(mesh, camera)
    raise OptionError(f"unknown raster {raster!r}: choose 'auto', 'dense' or 'windows'")


def hard_samples(mesh: Mesh, camera: Camera, *, raster: str = "auto") -> ViewSamples:
    """Hard coverage: one fragment of weight 1 per covered pixel center (the z-buffer winner)."""
    frags = rasterize_once(mesh, camera, raster=raster)
    fid = np.asarray(frags.face_id).reshape(-1)
    pix = np.nonzero(fid >= 0)[0].astype(np.int32)
    bary = np.asarray(frags.bary).reshape(-1, 3)[pix]
    return ViewSamples(pixel=pix, bg_weight=np.zeros((len(pix),), bary.dtype), face_id=fid[pix].astype(np.int32),
                       bary=bary, weight=np.ones((len(pix),), bary.dtype), slot=np.arange(len(pix), dtype=np.int32),
                       one_per_sample=True)


def _soft_fragments(verts, faces, camera, soft, plan):
    from jaxshade.raster.soft import soft_fragments

    return soft_fragments(verts, faces, camera, soft, plan)


_soft_fragments_jit = program_jit(_soft_fragments, static_argnames="plan")


def _pow2_plan(plan: js.RasterPlan) -> js.RasterPlan:
    """The plan with every capacity rounded up to a power of two: the soft fragment program is compiled per plan,
    and a fit of many problems would otherwise compile it once per problem (tens of seconds each)."""
    up = lambda c: 0 if c == 0 else 1 << (int(c) - 1).bit_length()  # noqa: E731
    return dataclasses.replace(plan, capacities=tuple(up(c) for c in plan.capacities), fragments=up(plan.fragments))


def soft_samples(mesh: Mesh, camera: Camera, *, raster: str = "auto", soft=None) -> ViewSamples:
    """Blur-mode soft coverage (``Soft(mode="blur")``, default settings if None): every pixel in some triangle's
    support.

    jaxshade's soft blend of a pixel is ``A * sum_t w_t clip(c_t) / sum_t w_t + (1 - A) * background`` with
    ``w_t = m_t exp((zeta_t - max zeta) / gamma)`` and ``A = min(1, sum_t m_t)``
    (:func:`jaxshade.raster.soft.composite_soft`). Masks and closeness depend on
    geometry only, so with fixed geometry each fragment's weight ``A w_t / sum w``
    and the background weight ``1 - A`` are constants: computed here once.
    """
    soft = js.Soft(mode="blur") if soft is None else soft
    plan = _pow2_plan(js.plan_raster(mesh, camera, soft=soft))
    fr = _soft_fragments_jit(mesh.verts, mesh.faces, camera, soft, plan)
    if int(fr.dropped) > 0:
        raise SceneError(f"soft rasterization dropped {int(fr.dropped)} windows/fragments (capacity)")
    m = np.asarray(fr.mask, np.float64)
    live = m > 0
    pix = np.asarray(fr.pixel)[live]
    fid = np.asarray(fr.face_id)[live]
    bary = np.asarray(fr.bary, np.float64)[live]
    zeta = np.asarray(fr.zeta, np.float64)[live]
    m = m[live]
    order = np.argsort(pix, kind="stable")
    pix, fid, bary, zeta, m = pix[order], fid[order], bary[order], zeta[order], m[order]
    uniq, start, count = np.unique(pix, return_index=True, return_counts=True)
    zmax = np.maximum.reduceat(zeta, start) if len(pix) else np.zeros(0)
    grp = np.repeat(np.arange(len(uniq)), count)
    w = m * np.exp((zeta - zmax[grp]) / float(soft.gamma))
    den = np.add.reduceat(w, start) if len(pix) else np.zeros(0)
    alpha = np.minimum(np.add.reduceat(m, start), 1.0) if len(pix) else np.zeros(0)
    frac = np.where(den[grp] > 0, w / np.where(den[grp] > 0, den[grp], 1.0), 0.0) * alpha[grp]
    return ViewSamples(pixel=uniq.astype(np.int32), bg_weight=1.0 - alpha, face_id=fid.astype(np.int32), bary=bary,
                       weight=frac, slot=grp.astype(np.int32))


_edge_blends_jit = program_jit(edge_blends, static_argnames="capacity")


def edge_samples(mesh: Mesh, camera: Camera, *, raster: str = "auto", soft=None) -> ViewSamples:
    """Edge-mode soft coverage (``Soft(mode="edge")``, the default ``"soft"``): the hard samples, and the pixels
    next to a silhouette edge as fixed blends of their own and a neighbor's fragment (or the background).

    jaxshade's edge antialiasing changes pixel ``d`` by ``f (image[s] - image[d])`` for each blend ``(d, s, f)``
    (:func:`jaxshade.raster.edges.edge_blends`): with fixed geometry each pixel is then
    ``(1 - sum f) clip(c_d) + sum f clip(c_s)``, a fixed linear combination (the final clip to [0, 1] is left out:
    it acts only where a pixel receives several blends of one sign).
    """
    soft = js.Soft() if soft is None else soft
    frags = rasterize_once(mesh, camera, raster=raster)
    dst, src, f, _ = _edge_blends_jit(frags.face_id, frags.depth, mesh.verts, mesh.faces, camera,
                                      plan_topology(js.plan_raster(mesh, camera, soft=soft), mesh.faces),
                                      width=soft.width, capacity=None)
    fid = np.asarray(frags.face_id).reshape(-1)
    bary = np.asarray(frags.bary).reshape(-1, 3)
    P = fid.shape[0]
    dst, src, f = np.asarray(dst), np.asarray(src), np.asarray(f, np.float64)
    keep = (dst < P) & (f > 0)
    dst, src, f = dst[keep], src[keep], f[keep]
    pixel = np.union1d(np.nonzero(fid >= 0)[0], dst).astype(np.int32)
    slot_of = np.full(P, -1, np.int64)
    slot_of[pixel] = np.arange(len(pixel))
    moved = np.zeros(P)
    np.add.at(moved, dst, f)
    # fragments: each sample's own (weight 1 - moved), then one per blend toward a covered pixel
    own = fid[pixel] >= 0
    src_cov = fid[src] >= 0
    frag_pix = np.concatenate([pixel[own], src[src_cov]])
    weight = np.concatenate([1.0 - moved[pixel[own]], f[src_cov]])
    slot = np.concatenate([slot_of[pixel[own]], slot_of[dst[src_cov]]]).astype(np.int32)
    bg = np.where(own, 0.0, 1.0 - moved[pixel])
    np.add.at(bg, slot_of[dst[~src_cov]], f[~src_cov])
    dt = bary.dtype
    return ViewSamples(pixel=pixel, bg_weight=bg.astype(dt), face_id=fid[frag_pix].astype(np.int32),
                       bary=bary[frag_pix], weight=weight.astype(dt), slot=slot)


#: coverage name -> function (mesh, camera, *, raster) -> ViewSamples. The one place coverage is chosen
#: (a jaxshade.Soft instance selects soft_samples with its settings, see coverage_function).
COVERAGES: dict[str, Callable[..., ViewSamples]] = {"hard": hard_samples, "soft": edge_samples}


def coverage_function(coverage) -> Callable[..., ViewSamples]:
    """``"hard"``, ``"soft"`` or a :class:`jaxshade.Soft` -> the coverage function (see :data:`COVERAGES`)."""
    if isinstance(coverage, js.Soft):
        if coverage.straight_through:
            raise OptionError("Soft(straight_through=True) is for fits that move geometry (its value is the hard "
                              "image): with fixed geometry use coverage='hard'")
        samples = edge_samples if coverage.mode == "edge" else soft_samples
        return lambda mesh, cam, raster="auto": samples(mesh, cam, raster=raster, soft=coverage)
    if isinstance(coverage, str) and coverage in COVERAGES:
        return COVERAGES[coverage]
    raise OptionError(f"unknown coverage {coverage!r}: choose one of {tuple(COVERAGES)} or a jaxshade.Soft(...)")


# ----------------------------------------------------------------------------- renderer
@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static configuration of a deferred renderer (hashable: part of the jit key).

    Attributes:
      shader: the shader :func:`jaxshade.shade` runs per step ("phong" for the
        G-buffer mode of phong and texture).
      terms: light terms tuple.
      gbuffer: whether the mesh is the G-buffer point mesh.
      one_per_sample: fragment k is sample k (hard coverage): no blending step.
      tint_specular, gate_specular: the color model (see :func:`jaxshade.shade`; the
        classic assignment's is True, False).
      encoding: the targets' encoding (:data:`jaxshade.color.ENCODINGS`): predictions are shaded in linear
        radiance, then encoded, so that residuals are in the targets' own values (8-bit rounding stays
        uniform noise).
      shadows: the scene's :class:`jaxshade.Shadows` (with the plan of its maps for a compiled step,
        :func:`jaxshade.plan_shadows`), or None: no shadow pass. The maps are drawn once per step from
        ``RenderData.occluders`` and the step's lights, for every view. Its ``environment`` is 0: the
        environment's visibility is data (``RenderData.transfer``), drawn once by :func:`make_renderer`.
    """

    shader: str
    terms: tuple
    gbuffer: bool
    tint_specular: bool = False
    gate_specular: bool = True
    one_per_sample: bool = True
    encoding: str = "linear"
    shadows: Any = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RenderData:
    """Array data of a deferred renderer (pytree; V views, P samples and K fragments per view).

    Attributes:
      mesh: :class:`jaxshade.Mesh` shaded per step (G-buffer mesh or the scene's mesh).
      normals: float [V_m, 3] vertex normals of ``mesh``.
      cameras: :class:`jaxshade.Camera` with leaves stacked over views [V, ...].
      face_id: int32 [V, K]; bary: float [V, K, 3]; weight: float [V, K]; slot: int32 [V, K]
        (padding fragments have weight 0).
      bg_weight: float [V, P]; real: bool [V, P] (False for padding samples); background: float [3].
      directional, environment: the scene's :class:`jaxshade.DirectionalLights` and
        :class:`jaxshade.Environment`, held fixed by the fit (None: absent, and absent from the program).
      occluders: the scene's mesh (vertices and faces) that casts the shadows, when the scene has shadows.
      transfer: float [V_m, 9], the environment's visibility transfer at each G-buffer sample
        (:func:`jaxshade.shadows.environment_transfer`), when the scene's shadows have ``environment``
        directions and it has an environment: computed once, used in every phase of the fit (the search's
        model too, which casts no shadow of its lights), whatever the environment's coefficients.
      reflection: float [V_m, 9], the environment's reflection transfer of the GGX lobe at each G-buffer sample
        (:func:`jaxshade.ggx_reflection_transfer`, its eye the sample's view's), when the material has
        ``specular="ggx"``, the scene an environment and the fit the specular term: computed once (the coating
        is held fixed in fits), whatever the environment's coefficients.
      bounce: the form factors of the G-buffer's samples to the scene's interreflection patches
        (:class:`jaxshade.interreflection.PatchFormFactors`, one row per vertex of ``mesh``), computed once, when
        the scene has ``interreflection``; each step shades the patches and gathers their radiosity.
    """

    mesh: Mesh
    normals: jnp.ndarray
    cameras: Camera
    face_id: jnp.ndarray
    bary: jnp.ndarray
    weight: jnp.ndarray
    slot: jnp.ndarray
    bg_weight: jnp.ndarray
    real: jnp.ndarray
    background: jnp.ndarray
    directional: js.DirectionalLights | None = None
    environment: js.Environment | None = None
    occluders: Mesh | None = None
    transfer: jnp.ndarray | None = None
    reflection: jnp.ndarray | None = None
    bounce: PatchFormFactors | None = None


@dataclasses.dataclass(frozen=True)
class Renderer:
    """A fixed-geometry renderer: fragments computed once; :func:`predict` shades them.

    Attributes:
      config: :class:`RenderConfig` (static).
      data: :class:`RenderData` (arrays).
      pixel: int32 [V, P] flat pixel index of each sample (-1 for padding).
      counts: samples per view (before padding).
      resolutions: (M, N) per view.
      seconds: time spent rasterizing and preparing.
    """

    config: RenderConfig
    data: RenderData
    pixel: np.ndarray
    counts: tuple
    resolutions: tuple
    seconds: float

    @property
    def num_views(self) -> int:
        return len(self.resolutions)

    def predict(self, material: Material, lights: PointLights, ambient, extra=None) -> jnp.ndarray:
        """Predicted sample colors float [V, P, 3] (see :func:`predict`)."""
        return predict(self.config, self.data, material, lights, ambient, extra)

    def samples_of(self, images) -> np.ndarray:
        """Gather full images float [V, M, N, 3] at the samples -> [V, P, 3] (padding: 0)."""
        out = np.zeros(self.pixel.shape + (3,), np.asarray(images[0]).dtype)
        for v, img in enumerate(images):
            flat = np.asarray(img).reshape(-1, 3)
            k = self.counts[v]
            out[v, :k] = flat[self.pixel[v, :k]]
        return out

    def images(self, values, background=None) -> np.ndarray:
        """Full images [V, M, N, 3] (NumPy) from sample values [V, P, 3]; other pixels show the background
        (by default the scene's, in the renderer's encoding)."""
        bg = self.background() if background is None else np.asarray(background)
        vals = np.asarray(values)
        out = []
        for v, (M, N) in enumerate(self.resolutions):
            img = np.broadcast_to(bg.astype(vals.dtype), (M * N, 3)).copy()
            k = self.counts[v]
            img[self.pixel[v, :k]] = vals[v, :k]
            out.append(img.reshape(M, N, 3))
        return np.stack(out) if len({r for r in self.resolutions}) == 1 else out

    def background(self) -> np.ndarray:
        """The background color float64 [3] in the renderer's encoding (what uncovered target pixels hold)."""
        bg = np.asarray(self.data.background, np.float64)
        return linear_to_srgb_numpy(bg) if self.config.encoding == "srgb" else bg

    def subset(self, max_per_view: int, pad_to: int | None = None) -> "Renderer":
        """A renderer of at most ``max_per_view`` samples per view: every k-th sample in raster order.

        (A regular subsampling of the covered pixels, like a coarser image.)
        The G-buffer mesh is compacted too, so the shapes of the subset depend
        only on ``max_per_view`` (and the fragments per sample) and the number of views.
        ``pad_to``: samples per view after padding (>= ``max_per_view``; default a bucket of the count).
        """
        sel = [np.arange(0, k, max(1, -(-k // max_per_view))) for k in self.counts]
        return self.select(sel, pad_to=pad_to, minimum=min(256, max_per_view))

    def masked(self, masks, pad_to: int | None = None) -> "Renderer":
        """The renderer of the samples whose pixel is inside ``masks`` (bool [M, N] per view)."""
        sel = [np.nonzero(np.asarray(m).reshape(-1)[self.pixel[v, :k]])[0]
               for v, (m, k) in enumerate(zip(masks, self.counts))]
        return self.select(sel, pad_to=pad_to)

    def select(self, sel, pad_to: int | None = None, minimum: int = 256) -> "Renderer":
        """A renderer of the samples ``sel[v]`` (int [k_v] indices among view v's samples, increasing) of every
        view, padded to ``pad_to`` (default: a bucket of the largest count, at least ``minimum``); the
        G-buffer mesh is compacted to the kept fragments."""
        d = self.data
        V = len(self.counts)
        fid, bary, w, slot = (np.asarray(x) for x in (d.face_id, d.bary, d.weight, d.slot))
        bgw = np.asarray(d.bg_weight)
        frag = []
        for v in range(V):
            new_slot = np.full(bgw.shape[1], -1)
            new_slot[sel[v]] = np.arange(len(sel[v]))
            keep = np.nonzero((w[v] > 0) & (new_slot[slot[v]] >= 0))[0]
            frag.append((keep, new_slot[slot[v][keep]]))
        Ps = pad_to or bucket(max(max(len(s_) for s_ in sel), 1), minimum=minimum)
        Ks = Ps if self.config.one_per_sample else bucket(max(len(f[0]) for f in frag), minimum=Ps)
        dt = w.dtype
        o_fid, o_bary = np.zeros((V, Ks), np.int32), np.full((V, Ks, 3), 1.0 / 3.0, bary.dtype)
        o_w, o_slot = np.zeros((V, Ks), dt), np.zeros((V, Ks), np.int32)
        o_bgw, o_real = np.zeros((V, Ps), dt), np.zeros((V, Ps), bool)
        pixel = np.full((V, Ps), -1, np.int32)
        for v, (s_v, (keep, ns)) in enumerate(zip(sel, frag)):
            n = len(keep)
            o_fid[v, :n], o_bary[v, :n], o_w[v, :n], o_slot[v, :n] = fid[v, keep], bary[v, keep], w[v, keep], ns
            if self.config.one_per_sample:  # keep fragment k == sample k
                o_slot[v] = np.arange(Ks)
            o_bgw[v, :len(s_v)] = bgw[v, s_v]
            o_real[v, :len(s_v)] = True
            pixel[v, :len(s_v)] = self.pixel[v, s_v]
        mesh, normals, transfer, reflection, bounce = d.mesh, d.normals, d.transfer, d.reflection, d.bounce
        if self.config.gbuffer:
            q = o_fid.reshape(-1)
            new = np.arange(q.shape[0], dtype=np.int32)
            mesh = Mesh(verts=d.mesh.verts[q], faces=np.stack([new, new, new], -1), colors=d.mesh.colors[q])
            normals = d.normals[q]
            transfer = None if transfer is None else transfer[q]
            reflection = None if reflection is None else reflection[q]
            bounce = None if bounce is None else bounce.take(q)
            o_fid = new.reshape(V, Ks)
        data = dataclasses.replace(d, mesh=mesh, normals=normals, transfer=transfer, reflection=reflection,
                                   bounce=bounce,
                                   face_id=jnp.asarray(o_fid),
                                   bary=jnp.asarray(o_bary), weight=jnp.asarray(o_w), slot=jnp.asarray(o_slot),
                                   bg_weight=jnp.asarray(o_bgw), real=jnp.asarray(o_real))
        return dataclasses.replace(self, data=data, pixel=pixel, counts=tuple(len(s_) for s_ in sel))

    def render(self, material: Material, lights: PointLights, ambient, extra=None) -> np.ndarray:
        """Full images [V, M, N, 3] of the given parameters (equal to :func:`jaxshade.render`)."""
        return self.images(_predict_jit(self.config, self.data, material, lights, ambient, extra))


def draw_maps(config: RenderConfig, data: RenderData, lights: PointLights, directional=None):
    """The shadow maps (:class:`jaxshade.ShadowMaps`) of ``lights`` and ``directional`` cast by the data's
    occluders, with the config's planned :class:`jaxshade.Shadows`: drawn once for all views (they depend on
    the lights, not on the camera). They carry no gradient (:mod:`jaxshade.shadows`: the visibility's comes
    from the lookup), so a Jacobian draws them once, outside its derivative. A light beyond the plan drops
    work in them, not reported here: the fit checks its kept point on the host (:mod:`fitting.solve`)."""
    first = jax.tree_util.tree_map(lambda x: x[0], data.cameras)
    return draw_for(Scene(mesh=data.occluders, camera=first, lights=lights, directional=directional,
                          shadows=config.shadows))


def predict(config: RenderConfig, data: RenderData, material: Material, lights: PointLights, ambient, extra=None):
    """Colors of the samples of every view, in ``config.encoding``: float [V, P, 3].

    Per view: ``jaxshade.shade`` of the stored fragments, times the gain, then
    ``jaxshade.composite`` (clip to [0, 1]) per fragment, then the coverage
    blend ``sum_fragments weight * color + bg_weight * background`` per sample
    (hard coverage: the color of the one fragment, no sum). Differentiable in material, lights and
    ambient; no rasterization.

    ``extra``: optional {"directional": DirectionalLights, "environment": Environment, "gain": float [] or
    [3], "shadow_maps": ShadowMaps} (:func:`fitting.params.assemble_extra`): the first two replace the data's;
    the gain multiplies the surface radiance (exposure and white balance; not the background) and is absent
    from the program without one; given shadow maps are used instead of drawing them (:func:`draw_maps`).
    """
    normals = None if config.shader == "flat" else data.normals
    extra = extra or {}
    directional = extra.get("directional", data.directional)
    environment = extra.get("environment", data.environment)
    gain = extra.get("gain")
    maps = extra.get("shadow_maps")
    if maps is None and config.shadows is not None:
        maps = draw_maps(config, data, lights, directional)
    indirect = indirect_specular = None
    spec_bounce = data.bounce is not None and data.bounce.specular is not None and "specular" in config.terms
    if data.bounce is not None and ("diffuse" in config.terms or spec_bounce):  # the patches' radiosity, once
        L = radiosity(data.bounce.interreflection, lights, material.kd, directional=directional, shadow_maps=maps,
                      environment=environment, transfer=data.bounce.transfer)
        if "diffuse" in config.terms:
            indirect = gather(data.bounce, L)  # [V_m, 3]: one row per G-buffer sample
        if spec_bounce:  # the patches seen in the GGX lobe (the samples' views are fixed: weights computed once)
            indirect_specular = gather_specular(data.bounce, L)

    def one_view(cam, fid, bary, w, slot, bgw):
        sc = Scene(mesh=data.mesh, camera=cam, lights=lights, material=material, ambient=ambient,
                   background=data.background, directional=directional, environment=environment)
        kw = dict(terms=config.terms, tint_specular=config.tint_specular, gate_specular=config.gate_specular,
                  shadow_maps=maps)
        if config.gbuffer:  # sample k of the G-buffer is vertex fid[k] of data.mesh: light it directly
            transfer = None if data.transfer is None else data.transfer[fid]
            col = shade_points(sc, data.mesh.verts[fid], normals[fid], data.mesh.colors[fid], transfer=transfer,
                               indirect=None if indirect is None else indirect[fid],
                               indirect_specular=None if indirect_specular is None else indirect_specular[fid],
                               reflection=None if data.reflection is None else data.reflection[fid], **kw)  # [K, 3]
        else:
            col = js.shade(sc, fid, bary, shader=config.shader, normals=normals, **kw)  # [K, 3]
        if gain is not None:
            col = col * gain
        col = w[:, None] * js.composite(col, w > 0, data.background)
        if not config.one_per_sample:  # soft coverage: sum the fragments of each sample
            col = jax.ops.segment_sum(col, slot, num_segments=bgw.shape[0])
        return encode(col + bgw[:, None] * data.background, config.encoding)

    return jax.vmap(one_view)(data.cameras, data.face_id, data.bary, data.weight, data.slot, data.bg_weight)


_predict_jit = program_jit(predict, static_argnames="config")


def bucket(count: int, minimum: int = 256) -> int:
    """Round a sample count up to 2^k * {1, 1.25, 1.5, 1.75} (at least ``minimum``): few distinct shapes."""
    c = max(int(count), minimum)
    base = 1 << (c.bit_length() - 1)
    for f in (1.0, 1.25, 1.5, 1.75, 2.0):
        if base * f >= c:
            return int(base * f)
    return 2 * base


def as_camera_list(cameras, scene: Scene | None = None) -> list[Camera]:
    """None (the scene's camera), a Camera (with or without a leading batch axis) or a list -> list of Cameras."""
    if cameras is None:
        if scene is None:
            raise OptionError("no camera given")
        return [scene.camera]
    if isinstance(cameras, Camera):
        if np.ndim(cameras.eye) == 1:
            return [cameras]
        V = np.shape(cameras.eye)[0]
        return [jax.tree_util.tree_map(lambda x, v=v: x[v], cameras) for v in range(V)]
    try:
        cams = list(cameras)
    except TypeError:
        raise OptionError(f"cameras must be a jaxshade.Camera or a list of them, "
                          f"got {type(cameras).__name__}") from None
    if not cams or not all(isinstance(c, Camera) for c in cams):
        raise OptionError("cameras must be a non-empty list of jaxshade.Camera")
    out = []
    for c in cams:
        out += as_camera_list(c)
    return out


def stack_cameras(cameras: Sequence[Camera]) -> Camera:
    """Cameras with one resolution and near plane -> one Camera with leaves stacked [V, ...]."""
    dt = cameras[0].eye.dtype
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x, dt) for x in xs]), *cameras)


#: what ``encoding="auto"`` makes of a target's dtype kind: integer images (8-bit PNG and JPEG, 16-bit PNG) are
#: sRGB-encoded unless told otherwise, float arrays (renders, EXR, HDR) linear radiance
AUTO_ENCODINGS = {"u": "srgb", "f": "linear"}


def target_encoding(targets, encoding: str = "auto", *, dtypes=None) -> str:
    """The targets' color encoding: ``encoding`` ("linear" or "srgb", checked), or for "auto" the one the
    targets' dtype implies (:data:`AUTO_ENCODINGS`: uint8/uint16 arrays "srgb", float arrays "linear"). The one
    rule of the Python API and of ``jaxshade fit --encoding auto``, which passes its files' ``dtypes`` (a
    sequence of numpy dtypes, one per target, used instead of the targets' own).

    Raises:
      OptionError: an unknown encoding, or "auto" with targets that mix integer and float images.
    """
    if encoding != "auto":
        return check_encoding(encoding)
    if dtypes is None:
        views = targets if isinstance(targets, (list, tuple)) else [targets]
        dtypes = [np.asarray(t).dtype for t in views]
    implied = {AUTO_ENCODINGS.get(np.dtype(d).kind, "linear") for d in dtypes}
    if len(implied) > 1:
        raise OptionError("encoding='auto' got targets that mix integer images (sRGB) and float images (linear): "
                          "give encoding='srgb' or 'linear' (--encoding on the command line)")
    return implied.pop() if implied else "linear"


def check_targets(targets, cameras: Sequence[Camera]) -> list[np.ndarray]:
    """Validate target images against the cameras; returns float64 [M, N, 3] per view.

    Accepts [M, N, 3] for one view, [V, M, N, 3], or a list of [M_v, N_v, 3];
    uint8 images are scaled by 1/255, uint16 by 1/65535, and RGBA drops alpha.

    Raises:
      SceneError: wrong number of images, a size that does not match the
        camera resolution, a non-RGB image, a signed integer image, or NaN / Inf pixels.
    """
    if isinstance(targets, (list, tuple)):
        imgs = [np.asarray(t) for t in targets]
    else:
        arr = np.asarray(targets)
        if arr.ndim == 3:
            imgs = [arr]
        elif arr.ndim == 4:
            imgs = list(arr)
        else:
            raise SceneError(f"targets must be [M, N, 3] (one view) or [V, M, N, 3], got shape {arr.shape}")
    if len(imgs) != len(cameras):
        raise SceneError(f"got {len(imgs)} target image(s) for {len(cameras)} camera(s): give one target per view")
    out = []
    for v, (img, cam) in enumerate(zip(imgs, cameras)):
        if img.ndim != 3 or img.shape[-1] not in (3, 4):
            raise SceneError(f"target {v} must be an RGB image [M, N, 3], got shape {img.shape}")
        if img.dtype in (np.uint8, np.uint16):
            img = img.astype(np.float64) / np.iinfo(img.dtype).max
        elif img.dtype.kind in "ui":
            raise SceneError(f"target {v} has integer dtype {img.dtype}; give floats in [0, 1], uint8 or uint16")
        img = np.asarray(img[..., :3], np.float64)
        if img.shape[:2] != tuple(cam.resolution):
            raise SceneError(f"target {v} is {img.shape[0]}x{img.shape[1]} pixels but camera {v} renders "
                             f"{cam.resolution[0]}x{cam.resolution[1]} (resolution is (M, N) = (rows, columns)); "
                             "resize the image or set Camera.resolution to match")
        bad = ~np.isfinite(img)
        if bad.any():
            i, j, c = (int(x) for x in np.argwhere(bad)[0])
            raise SceneError(f"target {v} has {int(bad.any(-1).sum())} pixel(s) with NaN or Inf (first at row {i}, "
                             f"column {j}); mask or repair them before fitting")
        out.append(img)
    return out


def target_masks(targets, cameras: Sequence[Camera], masks=None) -> list[np.ndarray] | None:
    """The pixels a fit compares: bool [M, N] per view, or None for every pixel.

    ``masks``: None, one bool [M, N] (one view), [V, M, N] or a list (True: compare the pixel). Without
    ``masks``, a target with an alpha channel ([M, N, 4]) gives the mask ``alpha > 0.5`` (an alpha channel
    that covers every pixel gives no mask). A photograph's background is not the model's: a mask leaves it
    out of the loss, the refinement and the verdict.

    Raises:
      SceneError: a mask whose shape is not its view's (M, N), a number of masks that is not the number of
        views, a mask that selects no pixel.
    """
    if masks is None:
        imgs = list(targets) if isinstance(targets, (list, tuple)) or np.ndim(targets) == 4 else [targets]
        alphas = [np.asarray(t)[..., 3] for t in imgs if np.ndim(t) == 3 and np.shape(t)[-1] == 4]
        if len(alphas) != len(imgs):
            return None
        full = np.iinfo(alphas[0].dtype).max if alphas[0].dtype.kind in "ui" else 1.0
        masks = [np.asarray(a, np.float64) / full > 0.5 for a in alphas]
        if all(m.all() for m in masks):
            return None
    elif not isinstance(masks, (list, tuple)):
        arr = np.asarray(masks)
        masks = [arr] if arr.ndim == 2 else list(arr)
    if len(masks) != len(cameras):
        raise SceneError(f"got {len(masks)} mask(s) for {len(cameras)} view(s): give one mask [M, N] per view")
    out = []
    for v, (m, cam) in enumerate(zip(masks, cameras)):
        m = np.asarray(m)
        if m.shape != tuple(cam.resolution):
            raise SceneError(f"mask {v} has shape {m.shape}, but view {v} is {cam.resolution[0]}x{cam.resolution[1]} "
                             "pixels: a mask is bool [M, N], one per view")
        if m.dtype != bool:
            m = np.asarray(m, np.float64) > 0.5
        if not m.any():
            raise SceneError(f"mask {v} selects no pixel")
        out.append(m)
    return out


def make_renderer(scene: Scene, cameras=None, *, coverage: str = "hard", shader: str = "phong",
                  terms="combined", raster: str = "auto", pad_to: int | None = None,
                  tint_specular: bool = False, gate_specular: bool = True, encoding: str = "linear") -> Renderer:
    """Rasterize every view once and prepare deferred shading.

    Args:
      scene: geometry, colors / texture and background (its material, lights and
        ambient are not used here).
      cameras: None (``scene.camera``), a :class:`jaxshade.Camera` (optionally
        with a leading batch axis) or a list of them.
      coverage: "hard", "soft" or a :class:`jaxshade.Soft` (see :data:`COVERAGES`).
      shader: "phong", "texture", "gouraud" or "flat".
      terms: light terms ("combined", a name or a tuple).
      raster: rasterizer choice for hard coverage (see :func:`rasterize_once`).
      pad_to: samples per view after padding (default: :func:`bucket` of the
        largest view's count, so that similar problems share compiled code).
      encoding: the targets' encoding, "linear" or "srgb" (see :class:`RenderConfig`).
    Returns:
      :class:`Renderer`.
    """
    t0 = time.perf_counter()
    check_encoding(encoding)
    cover, terms, cams = _checked_inputs(scene, cameras, coverage, shader, terms)
    views = [cover(scene.mesh, cam, raster=raster) for cam in cams]
    packed = _pack_views(views, pad_to)
    data_mesh, normals, face_id, bary, run_shader = _shading_inputs(scene.mesh, shader, packed)
    dt = scene.mesh.verts.dtype
    shadows, transfer, env_maps = scene.shadows, None, None
    if draws_environment(scene):  # the environment's visibility: data, drawn once (no fitted parameter moves it)
        if shader not in GBUFFER_SHADERS:
            raise OptionError(f"the environment's visibility (Shadows(environment={scene.shadows.environment})) is "
                              f"fitted with the G-buffer shaders {GBUFFER_SHADERS} only, not shader={shader!r}: "
                              "use shader='phong', or Shadows(environment=0)")
        env_maps = environment_maps(scene)  # drawn once: the samples' and the bounce patches' transfer share them
        transfer = environment_transfer_once(scene, data_mesh.verts, normals, maps=env_maps)
        shadows = dataclasses.replace(shadows, environment=0)  # the steps draw the lights' maps only
    data = RenderData(mesh=data_mesh, normals=jnp.asarray(normals, dt), cameras=stack_cameras(cams),
                      face_id=jnp.asarray(face_id), bary=jnp.asarray(bary, dt), weight=jnp.asarray(packed.weight, dt),
                      slot=jnp.asarray(packed.slot), bg_weight=jnp.asarray(packed.bg_weight, dt),
                      real=jnp.asarray(packed.real), background=jnp.asarray(scene.background, dt),
                      directional=scene.directional, environment=scene.environment,
                      occluders=None if scene.shadows is None else Mesh(verts=scene.mesh.verts,
                                                                        faces=scene.mesh.faces),
                      transfer=transfer, reflection=_reflection_once(scene, cams, data_mesh, normals, shader, terms),
                      bounce=_bounce_once(scene, cams, data_mesh, normals, dt, terms, env_maps))
    jax.block_until_ready(data)
    config = RenderConfig(shader=run_shader, terms=terms, gbuffer=shader in GBUFFER_SHADERS,
                          tint_specular=tint_specular, gate_specular=gate_specular, one_per_sample=packed.one,
                          encoding=encoding, shadows=shadows)
    return Renderer(config=config, data=data, pixel=packed.pixel, counts=tuple(len(v.pixel) for v in views),
                    resolutions=tuple(tuple(c.resolution) for c in cams), seconds=time.perf_counter() - t0)


#: shaders whose per-sample inputs (point, normal, color) are precomputed: the step runs "phong" on a G-buffer
GBUFFER_SHADERS = ("phong", "texture")

@program_jit
def _transfer_jit(maps, points, normals, coating):
    return environment_transfer(maps, points, normals, lobe=coated_lobe(coating, points.dtype))


def environment_maps(scene: Scene):
    """The environment's visibility maps of a scene whose shadows draw it (:func:`jaxshade.shadows.draws_environment`),
    drawn from the scene's mesh with its ``Shadows`` (a plan counted for them): what
    :func:`environment_transfer_once` integrates."""
    s = dataclasses.replace(scene.shadows, plan=None)
    return draw_for(Scene(mesh=scene.mesh, camera=scene.camera, environment=scene.environment, shadows=s),
                    report=True)


def environment_transfer_once(scene: Scene, points, normals, *, maps=None) -> jnp.ndarray:
    """float [Q, 9]: the environment's visibility transfer at fixed samples (points, normals float [Q, 3]),
    through its maps (``maps``, or :func:`environment_maps` of the scene drawn now), of the material's diffuse lobe
    (its coating's, if it has one: a coating is held fixed in fits)."""
    maps = environment_maps(scene) if maps is None else maps
    return _transfer_jit(maps, jnp.asarray(points), jnp.asarray(normals), scene.material.coating)


@program_jit
def _reflection_jit(points, normals, eyes, coating):
    return js.ggx_reflection_transfer(normals, eyes - points, coating)


def _sample_eyes(cams, points) -> jnp.ndarray:
    """float [V_m, 3]: the eye of each G-buffer sample (points [V_m, 3]; row r is view ``r // K``'s)."""
    points = np.asarray(points)
    return jnp.asarray(np.repeat(np.stack([np.asarray(c.eye, points.dtype) for c in cams]),
                                 points.shape[0] // len(cams), 0))


def _bounce_once(scene: Scene, cams, data_mesh: Mesh, normals, dt, terms, env_maps=None) -> PatchFormFactors | None:
    """The form factors of the G-buffer's samples to the scene's interreflection patches (None without them);
    with their specular weights where the patches are seen in the material's GGX lobe (row r is view
    ``r // K``'s, as :func:`_reflection_once`); the patches' environment transfer through ``env_maps``
    (:func:`environment_maps`) where the scene draws the environment's visibility."""
    if scene.interreflection is None:
        return None
    inter, eyes = js.cast_scene(scene, dt).interreflection, None
    if reflects_patches(inter, scene.material) and "specular" in terms:
        eyes = _sample_eyes(cams, data_mesh.verts)
    ff = sample_form_factors(inter, data_mesh.verts, normals, eyes=eyes)
    if draws_environment(scene):  # the patches see the environment through its visibility: fixed, drawn once
        ff = dataclasses.replace(ff, transfer=environment_transfer_once(scene, inter.positions, inter.normals,
                                                                        maps=env_maps))
    return ff


def _reflection_once(scene: Scene, cams, data_mesh: Mesh, normals, shader: str, terms) -> jnp.ndarray | None:
    """float [V_m, 9]: the GGX lobe's environment reflection transfer at the G-buffer's samples (row r is view
    ``r // K``'s), or None where the steps reflect no environment (no GGX lobe, no environment, no specular term)
    or shade the scene's mesh (flat, gouraud: computed in the step)."""
    mat = scene.material
    if (shader not in GBUFFER_SHADERS or mat.specular != "ggx" or scene.environment is None
            or "specular" not in terms):
        return None
    return _reflection_jit(jnp.asarray(data_mesh.verts), jnp.asarray(normals), _sample_eyes(cams, data_mesh.verts),
                           mat.coating)


def check_no_shadows(scene: Scene) -> None:
    """Geometry fits render every stage with a scene they rebuild, and do not draw ``Scene.shadows`` yet: they
    refuse it rather than fit a scene they would render unshadowed (appearance fits draw them); nor the bounce
    light (``Scene.interreflection``: its patches are fixed geometry)."""
    if scene.interreflection is not None:
        raise OptionError("geometry fits (camera, pose, vertices) do not model the bounce light "
                          "(Scene.interreflection: its patches do not follow the geometry): fit the geometry with "
                          "scene.replace(interreflection=None), then the appearance with it")
    if scene.shadows is not None:
        raise OptionError("geometry fits (camera, pose, vertices) do not model cast shadows (Scene.shadows) yet: "
                          "fit the geometry with scene.replace(shadows=None), then the appearance with shadows")


def _checked_inputs(scene: Scene, cameras, coverage, shader: str, terms):
    """Step 1 of :func:`make_renderer`: validate the scene, views and options; (coverage function, terms, cameras)."""
    from jaxshade.lighting import parse_terms
    from jaxshade.shading import check_shader

    if not isinstance(scene, Scene):
        raise OptionError(f"fit expects a jaxshade.Scene, got {type(scene).__name__}")
    cover = coverage_function(coverage)
    check_shader(shader, scene)
    if scene.interreflection is not None and shader not in GBUFFER_SHADERS:
        raise OptionError(f"a fit gathers the bounce light (Scene.interreflection) at its G-buffer's samples: "
                          f"shader {shader!r} has none, choose one of {GBUFFER_SHADERS}")
    terms = parse_terms(terms)
    cams = as_camera_list(cameras, scene)
    js.validate_scene(scene)
    for cam in cams:
        js.validate_scene(scene.replace(camera=cam))
    if len({c.near for c in cams}) > 1:
        raise OptionError("all cameras of a fit must share one near plane")
    return cover, terms, cams


@dataclasses.dataclass(frozen=True)
class _PackedViews:
    """The views' samples padded to one size (NumPy): V views, P samples and K fragments per view.

    face_id int32 [V, K], bary float64 [V, K, 3], weight float64 [V, K], slot int32 [V, K]; bg_weight
    float64 [V, P], real bool [V, P], pixel int32 [V, P] (-1 for padding); one: hard coverage (K == P).
    """

    face_id: np.ndarray
    bary: np.ndarray
    weight: np.ndarray
    slot: np.ndarray
    bg_weight: np.ndarray
    real: np.ndarray
    pixel: np.ndarray
    one: bool


def _pack_views(views: Sequence[ViewSamples], pad_to: int | None) -> _PackedViews:
    """Step 2 of :func:`make_renderer`: pad every view's samples to P (``pad_to`` or a bucket) and fragments to K."""
    one = all(v.one_per_sample for v in views)
    most = max(len(v.pixel) for v in views)
    P = pad_to or bucket(most)
    if P < most:
        raise OptionError(f"pad_to={P} is smaller than the largest view's {most} samples")
    K = P if one else bucket(max(len(v.face_id) for v in views), minimum=P)
    V = len(views)
    fid = np.zeros((V, K), np.int32)
    bary = np.full((V, K, 3), 1.0 / 3.0, np.float64)
    w = np.zeros((V, K), np.float64)
    slot = np.zeros((V, K), np.int32) if not one else np.tile(np.arange(K, dtype=np.int32), (V, 1))
    bgw = np.zeros((V, P), np.float64)
    real = np.zeros((V, P), bool)
    pixel = np.full((V, P), -1, np.int32)
    for v, s_ in enumerate(views):
        k, n = len(s_.face_id), len(s_.pixel)
        fid[v, :k], bary[v, :k], w[v, :k] = s_.face_id, s_.bary, s_.weight
        if not one:
            slot[v, :k] = s_.slot
        bgw[v, :n], real[v, :n], pixel[v, :n] = s_.bg_weight, True, s_.pixel
    return _PackedViews(face_id=fid, bary=bary, weight=w, slot=slot, bg_weight=bgw, real=real, pixel=pixel, one=one)


def _shading_inputs(mesh: Mesh, shader: str, packed: _PackedViews):
    """Step 3 of :func:`make_renderer`: what each step shades, (mesh, vertex normals, face_id, bary, shader).

    ``phong`` / ``texture``: a G-buffer point mesh, one vertex per fragment holding its surface point, normal
    and color (texel), shaded with "phong" at barycentrics (1, 0, 0); ``gouraud`` / ``flat``: the scene's mesh.
    """
    if shader not in GBUFFER_SHADERS:
        return (Mesh(verts=mesh.verts, faces=mesh.faces, colors=mesh.colors), js.vertex_normals(mesh.verts, mesh.faces),
                packed.face_id, packed.bary, shader)
    dt = mesh.verts.dtype
    V, K = packed.face_id.shape
    vn = js.vertex_normals(mesh.verts, mesh.faces)
    f = jnp.asarray(packed.face_id.reshape(-1))
    b = jnp.asarray(packed.bary.reshape(-1, 3), dt)
    points = js.interpolate(mesh.verts, mesh.faces, f, b)
    nrm = js.interpolate(vn, mesh.faces, f, b)
    if shader == "texture":
        from jaxshade.interpolate import interpolate_corners

        uv = interpolate_corners(mesh.uvs[mesh.face_uvs], f, b)
        colors = js.sample_bilinear(mesh.texture.astype(dt), uv, wrap=mesh.texture_wrap)
    elif mesh.colors is not None:
        colors = js.interpolate(mesh.colors.astype(dt), mesh.faces, f, b)
    else:
        colors = jnp.ones_like(points)
    live = jnp.asarray(packed.weight.reshape(-1) > 0)[:, None]
    points, nrm, colors = (jnp.where(live, x, 0.0) for x in (points, nrm, colors))
    q = np.arange(points.shape[0], dtype=np.int32)
    gmesh = Mesh(verts=points, faces=np.stack([q, q, q], -1), colors=colors)
    bary = np.zeros((V, K, 3))
    bary[..., 0] = 1.0
    return gmesh, nrm, q.reshape(V, K), bary, "phong"

"""Shaders: turn fragments (face id + barycentrics) into unclipped RGB.

* ``flat``: one color per face, lit at its centroid with its face normal.
* ``gouraud``: light the vertices (vertex normals), interpolate the lit colors.
* ``phong``: interpolate position, normal and color; light every fragment.
* ``texture``: as ``phong``, with the surface color sampled bilinearly from
  the mesh texture at the interpolated uv.

Color model (main API): ``c * (ambient + diffuse) + specular`` -- the surface
color ``c`` tints ambient and diffuse light, the highlight keeps the light's
color. ``tint_specular=True`` gives the classic assignment's
``c * (ambient + diffuse + specular)`` (used by :mod:`jaxshade.seed` only).

Fragments may have any batch shape (an image [M, N] for hard coverage, a flat
list for soft coverage). Only what the shader and terms need is computed.
"""
from __future__ import annotations

import jax.numpy as jnp

from ._fence import fenced, fenced_derivatives
from .errors import OptionError, SceneError
from .interpolate import fragment_vertices, interpolate_corners, interpolate_vertices
from .interreflection import gather_at, gather_specular_at, radiosity, reflects_patches
from .lighting import light_factors, parse_terms
from .mesh import face_normals, vertex_normals
from .shadows import draw_for
from .texture import sample_bilinear
from .types import Scene

__all__ = ["SHADERS", "check_shader", "shade", "shade_points"]

SHADERS = ("flat", "gouraud", "phong", "texture")


def check_shader(shader: str, scene: Scene) -> None:
    if shader not in SHADERS:
        raise OptionError(f"unknown shader {shader!r}: choose one of {SHADERS}")
    if shader == "texture" and not scene.mesh.textured:
        raise SceneError("shader='texture' needs a mesh with uvs and a texture")


def _combine(factors: dict, color, tint_specular: bool):
    lit = None
    for term in ("ambient", "diffuse"):
        if term in factors:
            lit = factors[term] if lit is None else lit + factors[term]
    if "specular" in factors and tint_specular:
        lit = factors["specular"] if lit is None else lit + factors["specular"]
    out = None if lit is None else color * lit
    if "specular" in factors and not tint_specular:
        out = factors["specular"] if out is None else out + factors["specular"]
    return out


def shade_points(scene: Scene, points, normals, colors, *, terms=("ambient", "diffuse", "specular"),
                 tint_specular: bool = False, gate_specular: bool = True, shadow_maps=None, transfer=None,
                 indirect=None, reflection=None, indirect_specular=None):
    """RGB of surface points lit with the scene's lights and material (deferred shading of a G-buffer).

    Args:
      points, normals, colors: float [..., 3] (normals need not be unit length).
      terms, tint_specular, gate_specular: as :func:`shade`.
      shadow_maps: optional :class:`jaxshade.ShadowMaps` of the scene's lights; by default, with
        ``scene.shadows``, they are drawn here from ``scene.mesh`` (and their capacity checked).
      transfer: optional float [..., 9], the environment's precomputed visibility transfer at the points
        (:func:`jaxshade.shadows.environment_transfer`; see :func:`jaxshade.light_factors`).
      indirect: optional float [..., 3]: the bounce light gathered at the points (:func:`jaxshade.light_factors`);
        by default, with ``scene.interreflection``, the patches' radiosity is computed here and gathered at
        the points (:mod:`jaxshade.interreflection`).
      reflection: optional float [..., 9], the GGX lobe's precomputed environment reflection transfer at the
        points (:func:`jaxshade.lighting.ggx_reflection_transfer`; see :func:`jaxshade.light_factors`).
      indirect_specular: optional float [..., 3]: the bounce light's patches seen in the GGX lobe at the points;
        by default computed here when the patches are coated and the material's lobe is GGX
        (:func:`jaxshade.interreflection.reflects_patches`).
    Returns:
      float [..., 3], unclipped.
    """
    terms = parse_terms(terms)
    if shadow_maps is None and ("diffuse" in terms or "specular" in terms):
        shadow_maps = draw_for(scene, report=True)
    inter = scene.interreflection
    want_d = indirect is None and inter is not None and "diffuse" in terms
    want_s = indirect_specular is None and reflects_patches(inter, scene.material) and "specular" in terms
    if want_d or want_s:
        L = radiosity(inter, scene.lights, scene.material.kd, directional=scene.directional, shadow_maps=shadow_maps,
                      environment=scene.environment)
        if want_d:
            indirect = gather_at(inter, L, points, normals)
        if want_s:
            indirect_specular = gather_specular_at(inter, L, points, normals, scene.camera.eye)
    f = light_factors(points, normals, scene.camera.eye, scene.lights, scene.material, scene.ambient,
                      terms=terms, gate_specular=gate_specular, directional=scene.directional,
                      environment=scene.environment, shadow_maps=shadow_maps, transfer=transfer,
                      indirect=indirect, reflection=reflection, indirect_specular=indirect_specular)
    return _combine(f, colors, tint_specular)


def face_corner_uvs(mesh):
    """float [F, 3, 2] uv at each face corner; a face with any non-finite corner uv gets (0, 0)
    at all three corners, so it samples texel (0, 0) as documented in :mod:`jaxshade.texture`.

    NaN shim: interpolating a NaN corner would make the interpolation's backward 0 * NaN for the
    barycentrics, hence NaN vertex and camera gradients.
    """
    corners = mesh.uvs[mesh.face_uvs]
    ok = jnp.all(jnp.isfinite(corners), axis=(1, 2), keepdims=True)
    return jnp.where(ok, corners, 0.0)


def _vertex_colors(scene: Scene):
    mesh = scene.mesh
    dt = mesh.verts.dtype
    if mesh.colors is None:
        return jnp.ones_like(mesh.verts)
    return mesh.colors.astype(dt)


def shade(scene: Scene, face_id, bary, *, shader: str = "phong", terms=("ambient", "diffuse", "specular"),
          tint_specular: bool = False, gate_specular: bool = True, normals=None, shadow_maps=None):
    """RGB of fragments before clipping and compositing.

    Args:
      scene: :class:`Scene`.
      face_id: int32 [...] (-1 for none; such fragments get arbitrary finite values).
      bary: float [..., 3] perspective-correct barycentrics.
      shader: static, one of :data:`SHADERS`.
      terms: static: "combined", a term name, or a tuple of names (see :func:`jaxshade.lighting.parse_terms`).
      tint_specular: static; classic color model (see module docstring).
      gate_specular: static; no highlight from lights behind the surface (the
        classic model sets it False).
      normals: optional float [V, 3] precomputed vertex normals.
      shadow_maps: optional :class:`jaxshade.ShadowMaps` (see :func:`shade_points`).
    Returns:
      float [..., 3].
    """
    check_shader(shader, scene)
    terms = parse_terms(terms)
    if shadow_maps is None and ("diffuse" in terms or "specular" in terms):  # drawn once, outside the fences
        shadow_maps = draw_for(scene, report=True)
    mesh = scene.mesh
    verts, faces = mesh.verts, mesh.faces

    def lit(points, nrm, color):
        return shade_points(scene, points, nrm, color, terms=terms, tint_specular=tint_specular,
                            gate_specular=gate_specular, shadow_maps=shadow_maps)

    if shader == "flat":
        tri = verts[faces]  # [F, 3, 3]
        fn = face_normals(verts, faces)
        fc = jnp.mean(_vertex_colors(scene)[faces], axis=1)
        per_face = fenced(lit)(jnp.mean(tri, axis=1), fn, fc)  # [F, 3], materialized: not relit per pixel
        return per_face[jnp.maximum(face_id, 0)]
    vn = vertex_normals(verts, faces) if normals is None else normals
    if shader == "gouraud":
        # lit once per vertex, materialized: fused into the per-pixel interpolation, the lighting
        # would be recomputed per pixel, corner and channel
        lit_v = fenced(lit)(verts, vn, _vertex_colors(scene))
        if 3 * faces.shape[0] <= 2 * face_id.size:
            # fewer faces than fragments: lay the lit colors out per face corner [F, 3, 3] first, so
            # that a fragment reads one 9-value row and the backward pass scatters one row per
            # fragment (then 3 per face) instead of 3 per fragment (measured: interpolation
            # gradients 1.5x faster for 20k triangles at 512^2, 1.3x slower for 327k; the same
            # layout for the Phong G-buffer made its forward 2x slower at 512^2)
            return fenced_derivatives(interpolate_corners)(fenced(lambda c, f: c[f])(lit_v, faces), face_id, bary)
        return interpolate_vertices(lit_v, fenced(fragment_vertices)(faces, face_id), bary)
    # each fragment's three vertex indices, gathered once for every attribute (fused into each
    # interpolation, the face lookup would be repeated per attribute, corner and channel)
    corners = fenced(fragment_vertices)(faces, face_id)

    @fenced  # materialize the G-buffer (see jaxshade._fence)
    def gbuffer(verts, vn, colors, corners, face_id, bary):
        points = interpolate_vertices(verts, corners, bary)
        nrm = interpolate_vertices(vn, corners, bary)  # normalized in light_factors
        if shader == "texture":
            uv = interpolate_corners(face_corner_uvs(mesh), face_id, bary)
            color = sample_bilinear(mesh.texture.astype(verts.dtype), uv, wrap=mesh.texture_wrap)
        else:
            color = interpolate_vertices(colors, corners, bary)
        return points, nrm, color

    return lit(*gbuffer(verts, vn, _vertex_colors(scene), corners, face_id, bary))

"""Mesh geometry: normals, and loading meshes from files with trimesh."""
from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from .errors import SceneError
from .numerics import safe_normalize
from .types import Mesh

__all__ = ["vertex_normals", "face_normals", "load_mesh", "save_mesh"]


def face_normals(verts: jnp.ndarray, faces: jnp.ndarray) -> jnp.ndarray:
    """Unit normals of the triangles (right-hand rule; zero for degenerate faces).

    Args:
      verts: float [V, 3]; faces: int32 [F, 3].
    Returns:
      float [F, 3].
    """
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return safe_normalize(jnp.cross(b - a, c - a))


def vertex_normals(verts: jnp.ndarray, faces: jnp.ndarray) -> jnp.ndarray:
    """Vertex normals by the classic rule.

    For each triangle (A, B, C) the face normal is ``normalize(AB) x normalize(AC)``
    (so each face is weighted by the sine of its angle at A); each vertex sums
    the normals of its faces, and the sums are normalized. Vertices used by no
    face (or whose faces are all degenerate) get the zero vector.

    Args:
      verts: float [V, 3]; faces: int32 [F, 3].
    Returns:
      float [V, 3].
    """
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = jnp.cross(safe_normalize(b - a), safe_normalize(c - a))
    acc = jnp.zeros_like(verts)
    for k in range(3):
        acc = acc.at[faces[:, k]].add(n)
    return safe_normalize(acc)


def _placeholder_image(img) -> bool:
    """trimesh's stand-in for "uvs but no image" (a PLY without a TextureFile, an OBJ without its texture):
    a 2 x 2 image of (100, 100, 100, 255). Taken as no texture, not as a grey one."""
    if img.size != (2, 2):
        return False
    return bool(np.all(np.asarray(img.convert("RGBA")) == (100, 100, 100, 255)))


def load_mesh(path: str | os.PathLike, *, dtype=None) -> Mesh:
    """Load a triangle mesh file (OBJ, PLY, GLB/glTF, OFF, STL, ...) with trimesh.

    Scenes with several geometries are concatenated. Vertex colors, uvs and a
    texture image are kept when the file has them (a PLY names its texture
    with a ``comment TextureFile NAME`` header line; uvs without an image give
    a mesh with uvs and no texture). The files' v axis points up (OpenGL); it
    is flipped to jaxshade's rows-down texture convention. Polygonal faces are
    triangulated by trimesh. OFF files carry geometry only.

    Raises:
      SceneError: the file is missing, unreadable, or holds no triangles.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise SceneError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False)
    except ImportError:  # trimesh falls back to optional text decoders on undecodable bytes
        raise SceneError(f"could not read mesh file {path}: its content is not a mesh format trimesh can "
                         "decode") from None
    except Exception as e:  # trimesh raises many types for broken files
        raise SceneError(f"could not read mesh file {path}: {type(e).__name__}: {e}") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if hasattr(loaded, "dump") else []
        if not geoms:
            raise SceneError(f"mesh file {path} holds no triangle geometry")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise SceneError(f"mesh file {path} holds no triangles (got {type(loaded).__name__})")
    dtype = dtype or jnp.result_type(float)
    verts = np.asarray(loaded.vertices, dtype=dtype)
    faces = np.asarray(loaded.faces, dtype=np.int32)
    colors = uvs = texture = None
    visual = loaded.visual
    if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
        uvs = np.asarray(visual.uv, dtype=dtype).copy()
        uvs[:, 1] = 1.0 - uvs[:, 1]  # files store v up (OpenGL); jaxshade samples rows top-down
        mat = getattr(visual, "material", None)
        img = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if img is not None and not _placeholder_image(img):
            texture = np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    elif getattr(visual, "kind", None) == "vertex":
        colors = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
    return Mesh(verts=verts, faces=faces, colors=colors, uvs=uvs, texture=texture)


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> str:
    """Write a mesh's vertices, faces and vertex colors with trimesh; the format from the file's extension
    (``.ply``, ``.obj``, ``.off``, ``.stl``, ``.glb``). Uvs and texture are not written. Returns the path.

    Raises:
      SceneError: an extension trimesh cannot write.
    """
    import trimesh

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower().lstrip(".")
    if ext not in ("ply", "obj", "off", "stl", "glb"):
        raise SceneError(f"cannot write a mesh as {path!r}: choose a .ply, .obj, .off, .stl or .glb file")
    colors = None
    if mesh.colors is not None:
        colors = (np.clip(np.asarray(mesh.colors, np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)
    tm = trimesh.Trimesh(vertices=np.asarray(mesh.verts, np.float64), faces=np.asarray(mesh.faces),
                         vertex_colors=colors, process=False)
    tm.export(path)
    return path

"""Back-face culling: the ``cull_backfaces`` option and when culling is exact.

``cull_backfaces`` takes ``True`` (skip back faces), ``False`` (draw every
face) or ``"auto"`` (the default): cull exactly when it cannot change the hard
image, decided on the host from the concrete geometry by
:func:`culling_is_exact`:

* the mesh is **closed and consistently oriented**: after welding vertices
  at equal positions, every edge is used by exactly two faces, once in each
  direction (faces that repeat a vertex index, such as batch padding, are
  never drawn and are ignored);
* its faces point **outward** (positive signed volume of every connected
  component, with the right-hand-rule normal ``cross(B - A, C - A)``);
* the **eye is outside** every component (winding number of the eye below
  1/2 in magnitude; a mesh that intersects itself is taken at its winding
  number);
* **nothing is cut by the near plane** (every vertex beyond ``camera.near``).

Then the first surface on any ray from the eye is one the ray enters, whose
normal faces the eye: back faces are always hidden and skipping them halves the
rasterization work without changing coverage, depth or colors. The one
exception has measure zero: a pixel center exactly on a silhouette edge that
the fill rule gives to the back face shows the surface behind instead.

``"auto"`` never culls for soft coverage (back faces near a silhouette take
part in the soft blend), and resolves to no culling when the geometry is
traced (under ``jit``/``vmap`` without a plan): pass a plan made outside, which
records the decision (:attr:`RasterPlan.cull`).
"""
from __future__ import annotations

import hashlib

import numpy as np

from .._cache import IdentityCache
from ..errors import OptionError

__all__ = ["parse_cull", "culling_is_exact", "closed_components"]


def parse_cull(value):
    """Validate a ``cull_backfaces`` value: True, False or "auto" (returned as given)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and value == "auto":
        return "auto"
    raise OptionError(f"unknown cull_backfaces {value!r}: choose True, False or 'auto'")


def _edge_partners(f: np.ndarray):
    """For a closed, consistently oriented face list int [F, 3]: the face across each edge, int [F, 3].

    None when some edge is not used exactly once in each direction (an open or
    non-manifold mesh, or inconsistent winding).
    """
    n = int(f.max()) + 1
    a, b = f.reshape(-1), np.roll(f, -1, axis=1).reshape(-1)
    fwd, rev = np.argsort(a * n + b), np.argsort(b * n + a)
    if not np.array_equal((a * n + b)[fwd], (b * n + a)[rev]):
        return None  # the multiset of edges is not the multiset of reversed edges
    if np.any(np.diff((a * n + b)[fwd]) == 0):
        return None  # an edge traversed twice in one direction
    other = np.empty(len(a), np.int64)
    other[rev] = fwd // 3  # edge rev[k] runs opposite to edge fwd[k]
    return other.reshape(-1, 3)


def _components(other: np.ndarray) -> np.ndarray:
    """Connected component label (its smallest face index) of every face, from the face adjacency [F, 3].

    Hook every label to the smallest label among its face's neighbors, then
    compress the label chains completely; repeat until nothing changes.
    """
    parent = np.arange(len(other))
    while True:
        hooked = parent.copy()
        np.minimum.at(hooked, parent, np.minimum(parent, parent[other].min(axis=1)))
        while True:
            jumped = hooked[hooked]
            if np.array_equal(jumped, hooked):
                break
            hooked = jumped
        if np.array_equal(hooked, parent):
            return parent
        parent = hooked


def closed_components(verts: np.ndarray, faces: np.ndarray):
    """The faces of a closed, consistently oriented mesh, grouped into connected components.

    Args:
      verts: float [V, 3]; faces: int [F, 3]. Faces repeating an index are
        ignored; vertices at equal positions are welded when the faces alone do
        not close up (split vertices along texture seams), and faces with two
        corners at one position (zero area in every view, never drawn) are
        ignored too.
    Returns:
      (corners float [F', 3, 3] vertex positions of the kept faces, label int
      [F'] component of each), or None when the mesh is not closed and
      consistently oriented.
    """
    verts = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    if len(f) == 0:
        return None
    other = _edge_partners(f)
    if other is None:
        uniq, inverse = np.unique(verts, axis=0, return_inverse=True)
        fw = inverse.reshape(-1)[f]
        # a face with two corners at one position has zero area in every view and is never drawn
        keep = (fw[:, 0] != fw[:, 1]) & (fw[:, 1] != fw[:, 2]) & (fw[:, 0] != fw[:, 2])
        f, fw = f[keep], fw[keep]
        if len(f) == 0:
            return None
        other = _edge_partners(fw)
        if other is None:
            return None
    return verts[f], _components(other)


def _solid_angles(tri: np.ndarray) -> np.ndarray:
    """Signed solid angle of each triangle float [F, 3, 3] seen from the origin (Van Oosterom and Strackee)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
    dot = lambda u, v: np.einsum("ij,ij->i", u, v)  # noqa: E731
    det = dot(a, np.cross(b, c))
    return 2.0 * np.arctan2(det, la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la)


def _outward_components(verts, faces):
    """(corners [F', 3, 3], component index [F'], number of components) of a closed mesh whose every
    component has positive volume (faces pointing outward), else None."""
    comp = closed_components(verts, faces)
    if comp is None:
        return None
    corners, label = comp
    _, k = np.unique(label, return_inverse=True)
    k = k.reshape(-1)
    c0 = corners - corners.reshape(-1, 3).mean(axis=0)  # volume is origin-independent; centered for accuracy
    volume = np.bincount(k, np.einsum("ij,ij->i", c0[:, 0], np.cross(c0[:, 1], c0[:, 2])))
    return (corners, k, int(k.max()) + 1) if np.all(volume > 0) else None


_topology = IdentityCache(8)


def _depths(points, camera) -> np.ndarray:
    """float64 [P] depth (camera Z: along the unit view direction) of points float [P, 3], on the host
    (this check runs outside any program; JAX's eager operations would each compile on first use)."""
    eye = np.asarray(camera.eye, np.float64)
    z = np.asarray(camera.target, np.float64) - eye
    return (points - eye) @ (z / np.linalg.norm(z))


def culling_is_exact(verts, faces, camera) -> bool:
    """True when skipping back faces cannot change the hard image (see the module docstring).

    Args:
      verts: float [V, 3], faces: int32 [F, 3] (a JAX array), camera: :class:`jaxshade.Camera`; all concrete.
    The topology is examined once per face array and vertex values (cached);
    each camera then costs one pass over the faces.
    """
    verts = np.asarray(verts, np.float64)
    if len(faces) == 0:
        return False
    used = np.unique(np.asarray(faces))
    depth = _depths(verts[used], camera)
    if not np.all(depth > float(camera.near)):
        return False  # the near plane cuts the mesh: its inside may show
    digest = hashlib.blake2b(verts.tobytes(), digest_size=16).digest()
    topo = _topology.get(faces, (verts.shape, digest), lambda: _outward_components(verts, faces))
    if topo is None:
        return False
    corners, k, n = topo
    winding = np.bincount(k, _solid_angles(corners - np.asarray(camera.eye, np.float64)), minlength=n) / (4 * np.pi)
    return bool(np.all(np.abs(winding) < 0.5))

"""Differentiable shape losses: Chamfer distance to a point set and mesh normal consistency (pure JAX).

Loss terms of a shape fit (``fitting.fit(..., free=("vertices",), ...)``, :func:`fitting.geometry.fit_geometry`)
beside the silhouettes, the shading and the regularizers, or on their own with ``jax.grad``:

* :func:`chamfer_distance`: the symmetric squared Chamfer distance between two point sets (PyTorch3D's
  ``chamfer_distance``: the mean squared distance of each point of one set to its nearest point of the
  other, summed over both directions), points in scene units;
* :func:`surface_points`: points of a mesh's surface at fixed barycentric coordinates of its faces
  (:func:`surface_samples`), differentiable in the vertices: what a fitted mesh contributes to a Chamfer
  distance (its vertices alone leave the faces' interiors free);
* :func:`normal_consistency`: PyTorch3D's ``mesh_normal_consistency``: ``1 - cos`` of the angle between
  the normals of the two faces on each interior edge (:func:`face_pairs`), averaged over those edges;
  0 for a plane, about ``angle^2 / 2`` for faces bent by ``angle``.

Both have finite values and gradients for every finite mesh: a degenerate face (zero area) has the zero
normal (:func:`jaxshade.numerics.safe_normalize`), its pairs count ``1 - 0 = 1`` with gradient 0, and
coincident points have distance 0 with gradient 0. The connectivity (:func:`face_pairs`) and the sample
coordinates are NumPy, computed once per mesh; everything differentiable is JAX.

:func:`fitting.geometry.chamfer_and_normals` is the NumPy metric of the benchmark (random surface samples,
nearest-neighbor normals), not a loss.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxshade import OptionError
from jaxshade.numerics import safe_norm, safe_normalize

__all__ = ["chamfer_distance", "normal_consistency", "face_pairs", "surface_samples", "surface_points",
           "face_normals", "shape_loss", "shape_loss_data", "check_shape_options", "SAMPLES_PER_FACE",
           "roomy_plans", "mesh_edges", "smooth_parametrization", "SMOOTH_MAX_VERTICES"]

#: surface points a face of the fitted mesh contributes to the Chamfer term of a fit (:func:`surface_samples`)
SAMPLES_PER_FACE = 4

#: rows of the pairwise distance matrix computed at once by :func:`chamfer_distance` (bounds its memory:
#: CHUNK x len(b) floats)
CHUNK = 1024


def face_pairs(faces: np.ndarray) -> np.ndarray:
    """The pairs of faces that share an edge: int32 [E, 2] (NumPy, from ``faces`` int [F, 3]).

    One row per interior edge of a manifold mesh; a non-manifold edge (k > 2 faces) gives every pair of its
    faces, as PyTorch3D does; boundary edges (one face) and the repeated vertices of degenerate faces give
    none. Rows are sorted (first by edge, then by face).
    """
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {f.shape}")
    F = len(f)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, axis=1)
    owner = np.tile(np.arange(F), 3)
    keep = e[:, 0] != e[:, 1]
    e, owner = e[keep], owner[keep]
    order = np.lexsort((owner, e[:, 1], e[:, 0]))
    e, owner = e[order], owner[order]
    pairs = []
    start = 0
    for i in range(1, len(e) + 1):
        if i == len(e) or (e[i] != e[start]).any():
            group = np.unique(owner[start:i])
            pairs += [(group[a], group[b]) for a in range(len(group)) for b in range(a + 1, len(group))]
            start = i
    return np.asarray(pairs, np.int32).reshape(-1, 2)


#: the most vertices :func:`smooth_parametrization` takes (two dense [Vn, Vn] matrices: 128 MiB in float32 at 4096)
SMOOTH_MAX_VERTICES = 4096


def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges int [E, 2] of the faces (degenerate faces' repeated vertices skipped)."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e[e[:, 0] != e[:, 1]], axis=0)


def smooth_parametrization(faces: np.ndarray, num_verts: int, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, A^-1), float64 [Vn, Vn], of ``A = I + lam L``, L the uniform graph Laplacian (degree minus adjacency)
    of the mesh's edges: the parametrization of Nicolet, Jacobson and Jakob, "Large Steps in Inverse Rendering
    of Geometry" (SIGGRAPH Asia 2021), which Mitsuba 3 ships as ``mi.ad.LargeSteps``.

    A fit moves ``u = A x`` (``x``: the vertex offsets) and renders ``x = A^-1 u``: a gradient step on ``u``
    is a step on ``x`` preconditioned by ``A^-1 A^-T``, a low-pass filter over the mesh, so that the
    smooth parts of a shape move at once where per-vertex steps would crumple the surface first (what a
    Laplacian penalty then has to undo). A is symmetric positive definite for ``lam >= 0`` (L is positive
    semi-definite), so the inverse exists; it is dense, hence :data:`SMOOTH_MAX_VERTICES`.
    """
    lam = float(lam)
    if not (math.isfinite(lam) and lam > 0):
        raise OptionError(f"the smoothing lambda must be a positive number, got {lam!r}")
    n = int(num_verts)
    if n > SMOOTH_MAX_VERTICES:
        raise OptionError(f"large_steps needs a dense [{n}, {n}] inverse; meshes of at most "
                          f"{SMOOTH_MAX_VERTICES} vertices are supported (this one has {n}): fit a coarser mesh "
                          "or pass large_steps=0")
    e = mesh_edges(faces)
    adj = np.zeros((n, n))
    adj[e[:, 0], e[:, 1]] = adj[e[:, 1], e[:, 0]] = 1.0
    a = np.eye(n) + lam * (np.diag(adj.sum(axis=1)) - adj)
    return a, np.linalg.inv(a)


def face_normals(verts, faces):
    """Unit face normals float [F, 3] of ``verts`` float [V, 3], ``faces`` int [F, 3] (counter-clockwise
    faces, right-handed: ``normalize((b - a) x (c - a))``); the zero vector for a degenerate face."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return safe_normalize(jnp.cross(b - a, c - a))


def normal_consistency(verts, faces, pairs):
    """PyTorch3D's mesh normal consistency: float scalar, ``mean over pairs of (1 - n_i . n_j)``.

    Args:
      verts: float [V, 3]; faces: int [F, 3]; pairs: int [E, 2] from :func:`face_pairs` (faces sharing an
        edge).
    Returns:
      float [] in [0, 2] (0 where every pair of neighbors is coplanar, consistently oriented); 0 for a mesh
      without interior edges. A degenerate face's normal is zero: its pairs count 1, with gradient 0.
    """
    n = face_normals(verts, faces)
    cos = jnp.sum(n[pairs[:, 0]] * n[pairs[:, 1]], axis=1)
    return jnp.sum(1.0 - cos) / max(int(pairs.shape[0]), 1)


def surface_samples(num_faces: int, per_face: int = 4) -> np.ndarray:
    """Barycentric coordinates float64 [S, 3] of ``per_face`` fixed points on each face (:func:`surface_points`).

    ``per_face`` 1: the centroid; 4: the centroid and the midpoints between it and each corner (the four
    cover the face evenly); any other count is a ValueError. Rows are face-major: face ``k`` owns rows
    ``k * per_face`` to ``(k + 1) * per_face - 1``.
    """
    patterns = {1: [[1 / 3, 1 / 3, 1 / 3]],
                4: [[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]]}
    if per_face not in patterns:
        raise ValueError(f"per_face must be one of {sorted(patterns)}, got {per_face!r}")
    return np.tile(np.asarray(patterns[per_face], np.float64), (int(num_faces), 1))


def surface_points(verts, faces, bary):
    """Points float [F * k, 3] of the faces at barycentric coordinates ``bary`` float [F * k, 3]
    (:func:`surface_samples`: ``k`` per face, face-major), and their weights float [F * k] (each face's area
    shared among its points, normalized to sum 1): the surface measure a Chamfer distance integrates.

    Args:
      verts: float [V, 3]; faces: int [F, 3]; bary: float [F * k, 3].
    """
    k = bary.shape[0] // faces.shape[0]
    fi = jnp.repeat(faces, k, axis=0)  # [F * k, 3]
    tri = verts[fi]  # [F * k, 3, 3]
    pts = jnp.einsum("sc,scd->sd", bary.astype(verts.dtype), tri)
    area = 0.5 * safe_norm(jnp.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    # a mesh of degenerate faces only has no area to share: weights 0 (no division by 0)
    return pts, area / jnp.maximum(jnp.sum(area), jnp.finfo(verts.dtype).tiny)


def _nearest_sq(p, q):
    """float [len(p)]: the squared distance of each point of ``p`` [A, 3] to its nearest point of ``q`` [B, 3].

    The nearest point is chosen from ``|p|^2 - 2 p.q + |q|^2`` (a matrix product, rows in chunks of
    :data:`CHUNK`; no gradient: an index), and the distance to it is then computed as a difference,
    ``|p - q[nearest]|^2``, which does not cancel in float32 and carries the gradient to both points: the
    gradient of a min, at a fraction of the cost of differentiating the [A, B] distance matrix."""
    ps, qs = jax.lax.stop_gradient(p), jax.lax.stop_gradient(q)
    q2 = jnp.sum(qs * qs, axis=1)
    idx = []
    for i in range(0, p.shape[0], CHUNK):
        c = ps[i:i + CHUNK]
        idx.append(jnp.argmin(jnp.sum(c * c, axis=1)[:, None] - 2.0 * c @ qs.T + q2[None, :], axis=1))
    d = p - q[jnp.concatenate(idx)]
    return jnp.sum(d * d, axis=1)


def chamfer_distance(a, b, *, weights_a=None, weights_b=None):
    """Symmetric squared Chamfer distance between point sets ``a`` float [A, 3] and ``b`` float [B, 3].

    ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2`` (PyTorch3D's ``chamfer_distance`` with its
    defaults), in squared units of the points; ``weights_a`` float [A] / ``weights_b`` float [B] (summing to
    1) replace a uniform mean (the area weights of :func:`surface_points`). Differentiable in both sets;
    the gradient of each term flows to the pair that attains the minimum (ties: one of them).
    """
    da = _nearest_sq(a, b)
    db = _nearest_sq(b, a)
    ta = jnp.mean(da) if weights_a is None else jnp.sum(weights_a * da)
    tb = jnp.mean(db) if weights_b is None else jnp.sum(weights_b * db)
    return ta + tb


# ----------------------------------------------------------------------------- as terms of a geometry fit
def _weight(name: str, value) -> float:
    if isinstance(value, bool) or not (isinstance(value, (int, float, np.floating)) and value >= 0
                                       and math.isfinite(value)):
        raise OptionError(f"{name} must be a non-negative number, got {value!r}")
    return float(value)


def check_shape_options(*, normal_weight, points, chamfer_weight, vertices: bool):
    """The target points float64 [P, 3] (None without ``points``) of a geometry fit's shape options, checked:
    OptionError for a negative or non-finite weight, malformed points, or a shape term without free
    ``vertices``."""
    nw = _weight("normal_weight", normal_weight)
    _weight("chamfer_weight", chamfer_weight)
    if not vertices and (nw > 0 or points is not None):
        which = "normal_weight" if nw > 0 else "points"
        raise OptionError(f"{which} is a shape term: it needs 'vertices' in free")
    if points is None:
        return None
    try:
        p = np.asarray(points, np.float64)
    except (TypeError, ValueError):
        raise OptionError(f"points must be an array float [P, 3] of target points, got {type(points).__name__}") \
            from None
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise OptionError(f"points must have shape [P, 3] with P >= 1, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise OptionError("points must be finite (NaN or Inf found)")
    return p


def shape_loss_data(faces, *, points, normal_weight, chamfer_weight, normals: bool, dtype) -> dict:
    """The arrays of :func:`shape_loss` (a pytree: data, not static configuration): ``pairs`` int32 [E, 2]
    (:func:`face_pairs`; [0, 2] without the normal term), ``bary`` [F * k, 3] (:func:`surface_samples`) and
    ``points`` [P, 3] (empty [0, 3] without points), the weights (float scalars) ``normal_weight`` and
    ``chamfer_weight``. Computed once per fit from the mesh's ``faces`` int [F, 3]."""
    f = np.asarray(faces)
    chamfer = points is not None
    return {"pairs": jnp.asarray(face_pairs(f) if normals else np.zeros((0, 2), np.int32)),
            "bary": jnp.asarray(surface_samples(len(f), SAMPLES_PER_FACE) if chamfer else np.zeros((0, 3)), dtype),
            "points": jnp.asarray(points if chamfer else np.zeros((0, 3)), dtype),
            "normal_weight": jnp.asarray(float(normal_weight), dtype),
            "chamfer_weight": jnp.asarray(float(chamfer_weight), dtype)}


def shape_loss(verts, faces, data: dict, radius, *, normals: bool, chamfer: bool):
    """The shape terms of a geometry fit: float scalar ``normal_weight * normal_consistency`` (with
    ``normals``) ``+ chamfer_weight * chamfer_distance / radius^2`` (with ``chamfer``: the fitted surface's
    points against the target points, in squared bounding radii); 0 with neither (nothing traced).

    Args:
      verts: float [V, 3] (fitted positions); faces: int [F, 3]; data: :func:`shape_loss_data`;
      radius: float, the object's bounding radius.
    """
    loss = jnp.zeros((), verts.dtype)
    if normals:
        loss = loss + data["normal_weight"] * normal_consistency(verts, faces, data["pairs"])
    if chamfer:
        pts, w = surface_points(verts, faces, data["bary"])
        loss = loss + data["chamfer_weight"] * chamfer_distance(pts / radius, data["points"] / radius, weights_a=w)
    return loss


# ----------------------------------------------------------------------------- plans of a free-vertex fit
#: the pixels a floor capacity of each window size may cost, as a fraction of the view's pixels (:func:`roomy_plans`)
FLOOR_PIXELS = 0.5
#: the floor of an edge-mode plan's silhouette pixel pairs, as a fraction of the view's pixels (:func:`roomy_plans`)
FLOOR_EDGES = 0.5
#: a free-vertex fit's extra capacity factor over the counted (and headroom) capacities (:func:`roomy_plans`)
ROOM = 2.0


def roomy_plans(plans, cameras, *, room: float = ROOM, edge_floor: float = FLOOR_EDGES) -> tuple:
    """The first plans of a free-vertex fit's steps: ``plans`` (tuple of :class:`jaxshade.RasterPlan`, one
    per view of ``cameras``, counted on the start mesh) with ``room`` (:data:`ROOM`) times their window and
    silhouette edge capacities, every window size ``S`` up to half the image's side given at least
    ``FLOOR_PIXELS * pixels / S^2`` windows (at least 2, at most the largest capacity counted) and the
    silhouette pixel pairs at least ``edge_floor * pixels`` (:data:`FLOOR_EDGES`). The Gauss-Newton programs
    of camera and pose fits take less room (``fitting.geometry.GN_ROOM``).

    A plan counts the windows of the geometry it was made from; its empty sizes (a sphere's similar
    triangles all pick one or two sizes) have capacity 0, and the first triangle that a deforming mesh
    stretches or shrinks into one of them is a re-plan and a compile of the step; so is a crumpled
    intermediate surface, whose folds are silhouette edges too (measured: 10 re-plans in 300 steps of the
    benchmark's shape fit at 128^2, about a minute of compilation each on 2 shared cores; 4 with window
    floors alone, where the silhouette pairs grew from 850 to 5000). The room costs candidate pixels of
    every step, cheap beside the compiles it saves.
    """
    from jaxshade.raster.binning import WINDOW_SIZES, round_capacity

    out = []
    for p, cam in zip(plans, cameras):
        M, N = cam.resolution
        caps = list(p.capacities)
        top = max(caps)
        for i in p.sizes:
            S = WINDOW_SIZES[i]
            caps[i] = round_capacity(caps[i], room)
            if 2 * S <= max(M, N):  # a larger box takes a few windows of the next size down as cheaply
                caps[i] = max(caps[i], round_capacity(max(2, min(top, int(FLOOR_PIXELS * M * N / (S * S))))))
        edges = max(round_capacity(p.edges, room), round_capacity(int(edge_floor * M * N))) if p.edges else 0
        out.append(dataclasses.replace(p, capacities=tuple(caps), edges=edges))
    return tuple(out)

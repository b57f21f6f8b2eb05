"""Built-in scenes and the loader for the classic assignment's ``.npy`` scene dict."""
from __future__ import annotations

import os
from importlib import resources

import numpy as np

from .errors import SceneError
from .types import Camera, Material, Mesh, PointLights, Scene

__all__ = ["load_classic_npy", "cat_scene", "default_scene", "uv_sphere", "data_path"]


def data_path(name: str) -> str:
    """Path of a file bundled in ``jaxshade/data``."""
    return str(resources.files("jaxshade") / "data" / name)


_CLASSIC_KEYS = ("verts", "face_indices", "cam_eye", "cam_up", "cam_lookat", "ka", "kd", "ks", "n",
                 "light_positions", "light_intensities", "Ia", "M", "N", "W", "H", "bg_color", "focal")


def load_classic_npy(path: str | os.PathLike, *, texture: str | os.PathLike | None = None,
                     resolution: tuple[int, int] | None = None, dtype=np.float32) -> Scene:
    """Load the assignment's pickled scene dict (3 x N column layouts) into a :class:`Scene`.

    Keys: ``verts`` 3 x V, ``vertex_colors`` 3 x V, ``face_indices`` 3 x F
    (0-based), optional ``uvs`` 2 x T and ``face_uv_indices`` 3 x F, camera
    ``cam_eye``/``cam_lookat``/``cam_up``, ``focal``, sensor ``H``/``W``,
    resolution ``M``/``N``, material ``ka kd ks n``, ``light_positions``,
    ``light_intensities``, ``Ia``, ``bg_color``.

    Args:
      texture: image file for the uvs (if omitted, ``cat_diff.png`` next to the
        ``.npy`` is used when present).
      resolution: override (M, N), keeping the sensor size.
      dtype: float dtype of the arrays.
    """
    path = os.fspath(path)
    try:
        d = np.load(path, allow_pickle=True).item()
    except Exception as e:
        raise SceneError(f"could not read classic scene {path}: {type(e).__name__}: {e}") from None
    if not isinstance(d, dict):
        raise SceneError(f"classic scene {path} is not a pickled dict")
    missing = [k for k in _CLASSIC_KEYS if k not in d]
    if missing:
        raise SceneError(f"classic scene {path} lacks keys {missing}")
    verts = np.asarray(d["verts"], dtype).T
    faces = np.asarray(d["face_indices"]).T.astype(np.int32)
    colors = np.asarray(d["vertex_colors"], dtype).T if "vertex_colors" in d else None
    uvs = face_uvs = tex = None
    if "uvs" in d and "face_uv_indices" in d:
        tex_path = texture or os.path.join(os.path.dirname(path), "cat_diff.png")
        if texture is not None and not os.path.exists(tex_path):
            raise SceneError(f"texture file not found: {tex_path}")
        if os.path.exists(tex_path):
            import imageio.v3 as iio

            tex = np.asarray(iio.imread(tex_path))[..., :3].astype(dtype) / 255.0
            uvs = np.asarray(d["uvs"], dtype).T
            face_uvs = np.asarray(d["face_uv_indices"]).T.astype(np.int32)
    # clamp: the assignment's uvs reach slightly below 0 (u = -3e-5), where repeat would wrap to the far edge
    mesh = Mesh(verts=verts, faces=faces, colors=colors, uvs=uvs, face_uvs=face_uvs, texture=tex, texture_wrap="clamp")
    M, N = (int(d["M"]), int(d["N"])) if resolution is None else resolution
    cam = Camera(eye=np.asarray(d["cam_eye"], dtype).reshape(3), target=np.asarray(d["cam_lookat"], dtype).reshape(3),
                 up=np.asarray(d["cam_up"], dtype).reshape(3), focal=dtype(d["focal"]),
                 sensor=(dtype(d["H"]), dtype(d["W"])), resolution=(M, N))
    lights = PointLights(positions=np.asarray(d["light_positions"], dtype).reshape(-1, 3),
                         intensities=np.asarray(d["light_intensities"], dtype).reshape(-1, 3))
    mat = Material(ka=dtype(d["ka"]), kd=dtype(d["kd"]), ks=dtype(d["ks"]), n=dtype(d["n"]))
    return Scene(mesh=mesh, camera=cam, lights=lights, material=mat,
                 ambient=np.asarray(d["Ia"], dtype).reshape(-1), background=np.asarray(d["bg_color"], dtype).reshape(3))


def cat_scene(resolution: tuple[int, int] | None = None, *, dtype=np.float32) -> Scene:
    """The assignment's cat scene (bundled), with its texture. 3954 triangles, 512 x 512 by default."""
    return load_classic_npy(data_path("cat_h3.npy"), texture=data_path("cat_diff.png"), resolution=resolution,
                            dtype=dtype)


def uv_sphere(rows: int = 32, cols: int = 64, radius: float = 1.0, dtype=np.float32):
    """A latitude-longitude sphere with a uv seam column.

    Returns:
      verts float [V, 3], faces int32 [F, 3] (outward, counter-clockwise), uvs float [V, 2].
    """
    th = np.linspace(0, np.pi, rows + 1)
    ph = np.linspace(0, 2 * np.pi, cols + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    verts = np.stack([np.sin(T) * np.cos(P), np.cos(T), -np.sin(T) * np.sin(P)], -1)
    # the seam column and the pole rows repeat their positions exactly (sin(2 pi) and sin(pi) are not 0 in
    # floating point), so that the surface is closed once equal positions are welded
    verts[:, -1] = verts[:, 0]
    verts[0], verts[-1] = (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)
    verts = verts.reshape(-1, 3) * radius
    uvs = np.stack([P / (2 * np.pi), 1 - T / np.pi], -1).reshape(-1, 2)
    idx = np.arange((rows + 1) * (cols + 1)).reshape(rows + 1, cols + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    # drop the zero-area triangles at the poles
    keep = np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]]),
                          axis=1) > 1e-9
    return verts.astype(dtype), faces[keep].astype(np.int32), uvs.astype(dtype)


def _box(lo, hi, dtype):
    """An axis-aligned box with separate vertices per side (outward faces) and planar uvs."""
    verts, faces, uvs = [], [], []
    for axis in range(3):
        for side in (0, 1):
            u_ax, v_ax = [a for a in range(3) if a != axis]
            quad = []
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = np.empty(3)
                p[axis] = (lo, hi)[side][axis]
                p[u_ax] = (lo, hi)[du][u_ax]
                p[v_ax] = (lo, hi)[dv][v_ax]
                quad.append(p)
            base = len(verts)
            verts += quad
            uvs += [((q[0] - lo[0]) / (hi[0] - lo[0]), (q[2] - lo[2]) / (hi[2] - lo[2])) for q in quad]
            a, b, c, d = base, base + 1, base + 2, base + 3
            tri = [[a, b, c], [a, c, d]]
            n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
            outward = (1 if side else -1)
            if np.sign(n[axis]) != outward:
                tri = [[a, c, b], [a, d, c]]
            faces += tri
    return np.asarray(verts, dtype), np.asarray(faces, np.int32), np.asarray(uvs, dtype)


def _checker(h=256, w=512, squares=(8, 16)):
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    c = ((i * squares[0] // h + j * squares[1] // w) % 2).astype(np.float32)
    warm = np.array([0.95, 0.55, 0.2], np.float32)
    cool = np.array([0.2, 0.45, 0.85], np.float32)
    return c[..., None] * warm + (1 - c[..., None]) * cool


def default_scene(resolution: tuple[int, int] = (512, 512), *, dtype=np.float32) -> Scene:
    """The built-in default scene: a vertex-colored, checker-textured sphere on a tilted slab.

    Needs nothing outside the package. Three point lights (white, red, warm
    orange, as in the classic cat scene), Phong material with a visible highlight.
    """
    sv, sf, suv = uv_sphere(40, 80, 1.0, dtype)
    sv = sv + np.array([0.0, 1.0, 0.0], dtype)
    # slab: a thin box under the sphere, 4 vertices per side so that its edges stay sharp
    bx, bf, buv = _box(np.array([-2.5, -0.15, -2.5]), np.array([2.5, 0.0, 2.5]), dtype)
    verts = np.concatenate([sv, bx])
    faces = np.concatenate([sf, bf + len(sv)])
    uvs = np.concatenate([suv, buv])
    h = (sv[:, 1] - 0.0) / 2.0
    scol = np.stack([0.55 + 0.4 * h, 0.35 + 0.3 * (1 - h), 0.75 - 0.3 * h], -1)
    colors = np.concatenate([scol, np.full((len(bx), 3), 0.8)]).astype(dtype)
    mesh = Mesh(verts=verts, faces=faces, colors=colors, uvs=uvs, texture=_checker())
    cam = Camera(eye=np.array([-5.0, 4.5, 8.5], dtype), target=np.array([0, 0.4, 0], dtype),
                 up=np.array([0, 1, 0], dtype), focal=dtype(50.0), sensor=(dtype(24.0), dtype(24.0)),
                 resolution=resolution)
    lights = PointLights(positions=np.array([[2.0, 4.0, 4.0], [-5.0, 1.5, 0.5], [0.5, 5.0, -2.0]], dtype),
                         intensities=np.array([[1, 1, 1], [1, 0, 0], [0.9372549, 0.7529412, 0.4392157]], dtype) * 0.8)
    mat = Material(ka=0.3, kd=0.7, ks=0.6, n=25.0)
    return Scene(mesh=mesh, camera=cam, lights=lights, material=mat, ambient=0.5, background=(1.0, 1.0, 1.0))

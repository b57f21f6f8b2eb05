"""Synthetic recovery problems with known ground truth (tests, notebooks, the recovery benchmark).

:func:`make_problem` draws, from one seed:

* a mesh from one of :data:`FAMILIES` (icosphere, ellipsoid, torus, bumpy
  sphere, subdivided box, capsule), randomly rotated, scaled and moved, with a
  smooth random vertex-color field; each family has a fixed triangle count, so
  problems of one family share compiled code;
* a random Phong material (scalar coefficients, or RGB with ``rgb=True``):
  ka in [0.05, 0.3], kd in [0.3, 0.9], ks in [0.2, 0.8], n log-uniform in [3, 60];
* 1-3 point lights of equal white intensity ``0.9 / sqrt(L)`` on a shell
  between 2 and 4 bounding radii from the object center, each on the visible
  side of at least one camera and at least 30 degrees apart;
* 1-4 cameras looking at the center from 3.2-4 bounding radii, the object
  filling about 80% of the view;
* targets rendered by the hard path, plus optional i.i.d. Gaussian noise of
  standard deviation ``noise`` (not clipped unless ``clip_noise``, so the
  noise model of the uncertainty report holds exactly).

The targets are rendered stage by stage -- :func:`jaxshade.rasterize`, then
:func:`jaxshade.shade` and :func:`jaxshade.composite`, the composition
:func:`jaxshade.render` performs (a test checks they are equal) -- so that the
rasterizer compiles once per mesh family and resolution instead of once per
raster plan.
"""
from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import numpy as np

import jaxshade as js
from jaxshade import Camera, Material, Mesh, PointLights, Scene

from .objective import rasterize_once
from .params import object_frame
from .poses import camera_correction, pose_vertices
from .report import Truth

__all__ = ["FAMILIES", "Problem", "make_problem", "make_mesh", "render_views", "problem_set", "make_scene_problem",
           "scene_mesh", "SCENE_MESHES", "LIGHT_COLORS", "GeometryProblem", "geometry_problem", "interval_z"]

FAMILIES = ("icosphere", "ellipsoid", "torus", "bumpy", "box", "capsule")


@dataclasses.dataclass
class Problem:
    """A synthetic recovery problem.

    Attributes:
      scene: what a fit is given: geometry, colors, the first camera, the
        background, the ambient intensity and the light intensities (known);
        its material and light positions are placeholders (jaxshade defaults
        and lights at the first camera), never the truth.
      cameras: list of :class:`jaxshade.Camera` (V views).
      targets: float32 [V, M, N, 3] (with noise if any).
      clean: float32 [V, M, N, 3] noise-free targets.
      truth: :class:`fitting.report.Truth`; truth_scene: the scene that rendered the targets.
      family, seed, noise: how it was drawn.
    """

    scene: Scene
    cameras: list
    targets: np.ndarray
    clean: np.ndarray
    truth: Truth
    truth_scene: Scene
    family: str
    seed: int
    noise: float

    @property
    def num_lights(self) -> int:
        return self.truth.light_positions.shape[0]

    def describe(self) -> str:
        t = self.truth
        return (f"{self.family} (seed {self.seed}): {self.scene.mesh.num_faces} triangles, {len(self.cameras)} "
                f"view(s) {self.cameras[0].resolution[0]}x{self.cameras[0].resolution[1]}, {self.num_lights} light(s), "
                f"ka={np.round(t.ka, 3)}, kd={np.round(t.kd, 3)}, ks={np.round(t.ks, 3)}, n={float(t.n):.3g}, "
                f"noise {self.noise}")


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None]
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def make_mesh(family: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Vertices float64 [V, 3] (bounding radius 1 around the origin) and faces int32 [F, 3] (outward)."""
    import trimesh

    if family in ("icosphere", "ellipsoid", "bumpy"):
        m = trimesh.creation.icosphere(subdivisions=3)
        v = np.asarray(m.vertices, np.float64)
        if family == "ellipsoid":
            v = v * rng.uniform(0.5, 1.0, 3)
        elif family == "bumpy":
            k = rng.normal(size=(4, 3))
            ph = rng.uniform(0, 2 * np.pi, 4)
            bump = sum(np.sin(2.5 * v @ k[i] + ph[i]) for i in range(4)) / 4
            v = v * (1 + 0.18 * bump)[:, None]
    elif family == "torus":
        m = trimesh.creation.torus(major_radius=1.0, minor_radius=rng.uniform(0.3, 0.5), major_sections=40,
                                   minor_sections=20)
        v = np.asarray(m.vertices, np.float64)
    elif family == "box":
        m = trimesh.creation.box(extents=rng.uniform(0.6, 1.4, 3)).subdivide().subdivide().subdivide()
        v = np.asarray(m.vertices, np.float64)
    elif family == "capsule":
        m = trimesh.creation.capsule(height=rng.uniform(0.6, 1.4), radius=0.5, count=[24, 24])
        v = np.asarray(m.vertices, np.float64)
    else:
        raise ValueError(f"unknown mesh family {family!r}: choose from {FAMILIES}")
    faces = np.asarray(m.faces, np.int32)
    v = v @ _rotation(rng).T
    lo, hi = v.min(0), v.max(0)
    v = v - (lo + hi) / 2
    v = v / np.max(np.linalg.norm(v, axis=1))
    return v, faces


def _colors(verts, rng) -> np.ndarray:
    k = rng.normal(size=(3, 3)) * 1.5
    ph = rng.uniform(0, 2 * np.pi, 3)
    base = rng.uniform(0.45, 0.85, 3)
    return np.clip(base + 0.25 * np.sin(verts @ k.T + ph), 0.1, 1.0)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _camera(center, radius, direction, resolution, dtype, rng) -> Camera:
    dist = radius * rng.uniform(3.2, 4.0)
    eye = center + dist * direction
    half = np.arcsin(min(radius / dist / 0.8, 0.99))
    focal = 0.5 / np.tan(half)
    up = np.array([0.0, 1.0, 0.0]) if abs(direction[1]) < 0.95 else np.array([1.0, 0.0, 0.0])
    return Camera(eye=eye.astype(dtype), target=center.astype(dtype), up=up.astype(dtype), focal=dtype(focal),
                  sensor=np.array([1.0, 1.0], dtype), resolution=tuple(resolution), near=0.01)


def _jit_shade(shader, terms):
    return jax.jit(lambda sc, fid, bary, mask: js.composite(js.shade(sc, fid, bary, shader=shader, terms=terms),
                                                            mask, sc.background))


_SHADE_CACHE: dict = {}


def render_views(scene: Scene, cameras: Sequence[Camera], *, shader: str = "phong", terms="combined",
                 raster: str = "auto") -> np.ndarray:
    """Hard-path images of ``scene`` from every camera: float [V, M, N, 3] (NumPy).

    rasterize -> shade -> composite, the stages :func:`jaxshade.render` composes.
    """
    from jaxshade.lighting import parse_terms

    terms = parse_terms(terms)
    key = (shader, terms)
    if key not in _SHADE_CACHE:
        _SHADE_CACHE[key] = _jit_shade(shader, terms)
    f = _SHADE_CACHE[key]
    out = []
    for cam in cameras:
        frags = rasterize_once(scene.mesh, cam, raster=raster)
        out.append(np.asarray(f(scene.replace(camera=cam), frags.face_id, frags.bary, frags.mask)))
    return np.stack(out)


def make_problem(seed: int, *, family: str | None = None, resolution: tuple[int, int] = (64, 64),
                 num_lights: int | None = None, views: int | None = None, noise: float = 0.0,
                 rgb: bool = False, clip_noise: bool = False, ambient: float = 0.3, shader: str = "phong",
                 material: dict | None = None, light_distance: tuple[float, float] = (2.0, 4.0),
                 dtype=np.float32) -> Problem:
    """A random problem (see the module docstring); everything not given is drawn from ``seed``.

    Args:
      family: one of :data:`FAMILIES` (default: drawn).
      resolution: (M, N) of every view.
      num_lights: 1-3 (default: drawn); views: 1-4 (default: drawn).
      noise: standard deviation of Gaussian noise added to the targets.
      rgb: RGB material coefficients.
      material: {name: value} overriding drawn material values (e.g. ``{"ks": 0.0}``).
      light_distance: (min, max) light distance from the center, in bounding radii.
    """
    rng = np.random.default_rng(seed)
    family = family or FAMILIES[rng.integers(len(FAMILIES))]
    L = int(num_lights or rng.integers(1, 4))
    V = int(views or rng.integers(1, 5))
    verts, faces = make_mesh(family, rng)
    scale = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
    center = rng.uniform(-1.0, 1.0, 3)
    verts = center + scale * verts
    radius = scale
    colors = _colors((verts - center) / scale, rng)
    mesh = Mesh(verts=verts.astype(dtype), faces=faces, colors=colors.astype(dtype))
    # cameras: the first in a random direction, the others 45-120 degrees from a previous one
    dirs = [_unit(rng.normal(size=3))]
    while len(dirs) < V:
        base = dirs[rng.integers(len(dirs))]
        ang = np.deg2rad(rng.uniform(45, 120))
        perp = _unit(np.cross(base, rng.normal(size=3)))
        d = _unit(np.cos(ang) * base + np.sin(ang) * perp)
        if all(np.dot(d, e) < np.cos(np.deg2rad(30)) for e in dirs):
            dirs.append(d)
    cams = [_camera(center, radius, d, resolution, dtype, rng) for d in dirs]
    # lights: visible side of some camera, >= 30 degrees apart
    ldirs = []
    while len(ldirs) < L:
        d = _unit(rng.normal(size=3))
        if max(np.dot(d, e) for e in dirs) > 0.15 and all(np.dot(d, e) < np.cos(np.deg2rad(30)) for e in ldirs):
            ldirs.append(d)
    dist = rng.uniform(*light_distance, size=L) * radius
    lpos = center + dist[:, None] * np.stack(ldirs)
    inten = np.full((L, 3), 0.9 / np.sqrt(L))
    shape = (3,) if rgb else ()
    mat = dict(ka=rng.uniform(0.05, 0.3, shape), kd=rng.uniform(0.3, 0.9, shape), ks=rng.uniform(0.2, 0.8, shape),
               n=float(np.exp(rng.uniform(np.log(3.0), np.log(60.0)))))
    mat.update(material or {})
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    truth_scene = Scene(mesh=mesh, camera=cams[0], lights=PointLights(positions=f(lpos), intensities=f(inten)),
                        material=Material(**{k: f(v) for k, v in mat.items()}), ambient=f(ambient),
                        background=f((1.0, 1.0, 1.0)))
    clean = render_views(truth_scene, cams, shader=shader).astype(dtype)
    targets = clean
    if noise > 0:
        targets = clean + rng.normal(0.0, noise, clean.shape).astype(dtype)
        if clip_noise:
            targets = np.clip(targets, 0.0, 1.0)
    placeholder = PointLights(positions=f(np.broadcast_to(np.asarray(cams[0].eye), (L, 3))), intensities=f(inten))
    scene = truth_scene.replace(material=Material(), lights=placeholder)
    return Problem(scene=scene, cameras=cams, targets=targets, clean=clean, truth=Truth.of(truth_scene),
                   truth_scene=truth_scene, family=family, seed=seed, noise=float(noise))


def problem_set(count: int, *, seed: int = 0, **kw) -> list[Problem]:
    """``count`` problems with seeds ``seed, seed + 1, ...`` (keyword arguments as :func:`make_problem`)."""
    return [make_problem(seed + i, **kw) for i in range(count)]


# ----------------------------------------------------------------------------- problems unlike make_problem's
#: Light colors of :func:`make_scene_problem` with ``colored=True``: red-, green-, blue-ish and a warm white.
LIGHT_COLORS = np.array([[1.0, 0.35, 0.25], [0.3, 1.0, 0.35], [0.3, 0.4, 1.0], [0.95, 0.85, 0.55]])
#: Meshes :func:`make_scene_problem` builds by name (others are passed as arrays).
SCENE_MESHES = ("cat", "blob", "torus")


def scene_mesh(name: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices float64 [V, 3] and faces int32 [F, 3] of a named mesh of :data:`SCENE_MESHES`.

    "cat": the bundled cat's geometry in its own coordinates; "blob": a bumpy sphere and "torus": a torus
    (:func:`make_mesh`, drawn from ``seed``).
    """
    if name == "cat":
        m = js.cat_scene(resolution=(8, 8), dtype=np.float64).mesh
        return np.asarray(m.verts, np.float64), np.asarray(m.faces, np.int32)
    if name in ("blob", "torus"):
        return make_mesh("bumpy" if name == "blob" else "torus", np.random.default_rng(seed))
    raise ValueError(f"unknown scene mesh {name!r}: choose from {SCENE_MESHES} or pass (name, verts, faces)")


def _light_directions(rng, cam_dirs, L: int, separation_deg: float) -> np.ndarray:
    """L unit directions on the visible side of some camera; each light after the first is exactly
    ``separation_deg`` from a previous one (a chain of close lights, the hard case), float64 [L, 3]."""
    out = []
    for _ in range(10000):
        if len(out) == L:
            break
        if not out:
            d = _unit(rng.normal(size=3))
        else:
            base = out[rng.integers(len(out))]
            perp = _unit(np.cross(base, rng.normal(size=3)))
            ang = np.deg2rad(separation_deg)
            d = _unit(np.cos(ang) * base + np.sin(ang) * perp)
        ok_side = max(np.dot(d, e) for e in cam_dirs) > 0.3
        ok_sep = all(np.dot(d, e) < np.cos(np.deg2rad(separation_deg) * 0.999) for e in out)
        if ok_side and ok_sep:
            out.append(d)
    return np.stack(out)


def make_scene_problem(seed: int, *, mesh="blob", num_lights: int = 3, views: int = 1, separation_deg: float = 15.0,
                       colored: bool = True, resolution: tuple[int, int] = (128, 128), noise: float = 0.0,
                       light_distance: tuple[float, float] = (2.0, 4.0), ambient: float = 0.2,
                       dtype=np.float32) -> Problem:
    """A problem unlike :func:`make_problem`'s: real meshes, colored lights close together, one or two views.

    Args:
      mesh: a name of :data:`SCENE_MESHES`, or ``(name, verts [V, 3], faces [F, 3])`` (e.g. a classic
        ``.npy`` scene's mesh), used in its own coordinates (no normalization).
      num_lights: 1-4; with ``colored`` their intensities are the rows of :data:`LIGHT_COLORS` (distinct
        colors, so the lights are not interchangeable), else equal white, scaled by ``0.9 / sqrt(L)``.
      views: cameras, the second 45-90 degrees from the first.
      separation_deg: angle between a light and the previous one it is placed next to.
      noise: standard deviation of Gaussian noise added to the targets (not clipped).
    The material, light directions and distances, cameras and vertex colors are drawn from ``seed``;
    targets are hard-path renders (:func:`render_views`).
    """
    rng = np.random.default_rng(seed)
    if isinstance(mesh, str):
        name, (verts, faces) = mesh, scene_mesh(mesh, seed)
    else:
        name, verts, faces = mesh
    verts, faces = np.asarray(verts, np.float64), np.asarray(faces, np.int32)
    used = verts[np.unique(faces)]
    center = (used.min(0) + used.max(0)) / 2
    radius = float(np.max(np.linalg.norm(used - center, axis=1)))
    colors = _colors((verts - center) / radius, rng)
    m = Mesh(verts=verts.astype(dtype), faces=faces, colors=colors.astype(dtype))
    dirs = [_unit(rng.normal(size=3))]
    while len(dirs) < views:
        ang = np.deg2rad(rng.uniform(45, 90))
        perp = _unit(np.cross(dirs[0], rng.normal(size=3)))
        dirs.append(_unit(np.cos(ang) * dirs[0] + np.sin(ang) * perp))
    cams = [_camera(center, radius, d, resolution, dtype, rng) for d in dirs]
    L = int(num_lights)
    ldirs = _light_directions(rng, dirs, L, separation_deg)
    lpos = center + rng.uniform(*light_distance, size=L)[:, None] * radius * ldirs
    base = LIGHT_COLORS[:L] if colored else np.ones((L, 3))
    inten = base * 0.9 / np.sqrt(L)
    mat = dict(ka=rng.uniform(0.05, 0.3), kd=rng.uniform(0.3, 0.9), ks=rng.uniform(0.2, 0.8),
               n=float(np.exp(rng.uniform(np.log(3.0), np.log(60.0)))))
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    truth_scene = Scene(mesh=m, camera=cams[0], lights=PointLights(positions=f(lpos), intensities=f(inten)),
                        material=Material(**{k: f(v) for k, v in mat.items()}), ambient=f(ambient),
                        background=f((1.0, 1.0, 1.0)))
    clean = render_views(truth_scene, cams).astype(dtype)
    targets = clean + rng.normal(0.0, noise, clean.shape).astype(dtype) if noise > 0 else clean
    placeholder = PointLights(positions=f(np.broadcast_to(np.asarray(cams[0].eye), (L, 3))), intensities=f(inten))
    scene = truth_scene.replace(material=Material(), lights=placeholder)
    return Problem(scene=scene, cameras=cams, targets=targets, clean=clean, truth=Truth.of(truth_scene),
                   truth_scene=truth_scene, family=name, seed=seed, noise=float(noise))


@dataclasses.dataclass
class GeometryProblem:
    """A noisy camera or pose problem with its answer (:func:`geometry_problem`).

    Attributes:
      kind: "camera" or "pose" (the fit's free name); start: the scene the fit starts from; target: float32
      [M, N, 3], the hard render of the truth plus noise; truth: float64 [6], the parameters the fit should
      recover (:func:`fitting.geometry.camera_correction` of the start camera, or the applied pose);
      noise: the noise's standard deviation; shader: the shader that rendered the target.
    """

    kind: str
    start: Scene
    target: np.ndarray
    truth: np.ndarray
    noise: float
    shader: str


def geometry_problem(scene: Scene, kind: str, rng: np.random.Generator, *, noise: float = 0.01,
                     shader: str | None = None) -> GeometryProblem:
    """A camera or pose problem on ``scene`` (its camera and mesh are the truth), drawn from ``rng``.

    * "camera": the start's eye moved by 1-4% of its distance in a random direction (target and up kept);
    * "pose": the truth is the object turned by 1-4 degrees about a random axis and moved by a
      N(0, 0.02) bounding-radius shift per axis (:func:`fitting.geometry.pose_vertices`); the start is the scene.

    The target is the hard render of the truth plus i.i.d. Gaussian noise of standard deviation ``noise``
    (not clipped, so the report's noise model holds), with ``shader`` (default: "texture" for a textured
    mesh, else "phong").
    """
    shader = shader or ("texture" if scene.mesh.textured else "phong")
    if kind == "camera":
        cam = scene.camera
        d = rng.normal(size=3)
        dist = float(np.linalg.norm(np.asarray(cam.eye, np.float64) - np.asarray(cam.target, np.float64)))
        d *= float(rng.uniform(0.01, 0.04)) * dist / np.linalg.norm(d)
        start_cam = dataclasses.replace(cam, eye=np.asarray(np.asarray(cam.eye, np.float64) + d,
                                                            np.asarray(cam.eye).dtype))
        truth_scene, start, truth = scene, scene.replace(camera=start_cam), camera_correction(start_cam, cam)
    elif kind == "pose":
        axis = _unit(rng.normal(size=3))
        truth = np.concatenate([axis * np.radians(rng.uniform(1.0, 4.0)), rng.normal(size=3) * 0.02])
        frame = object_frame(scene)
        verts = pose_vertices(scene.mesh.verts, np.asarray(truth, np.asarray(scene.mesh.verts).dtype), frame.center,
                              frame.radius)
        truth_scene = scene.replace(mesh=dataclasses.replace(scene.mesh, verts=np.asarray(verts)))
        start = scene
    else:
        raise js.OptionError(f"unknown geometry problem kind {kind!r}: choose 'camera' or 'pose'")
    clean = np.asarray(js.render(truth_scene, shader=shader), np.float64)
    target = (clean + rng.normal(size=clean.shape) * float(noise)).astype(np.float32)
    return GeometryProblem(kind=kind, start=start, target=target, truth=truth, noise=float(noise), shader=shader)


def interval_z(report, truth: np.ndarray) -> np.ndarray:
    """float [p]: each estimate's error against ``truth`` (float [p], the report's order) in standard errors;
    a 95% interval contains the truth where ``|z| <= 1.96``."""
    est = np.asarray([e.value for e in report.estimates], np.float64)
    se = np.asarray([e.se for e in report.estimates], np.float64)
    return (est - np.asarray(truth, np.float64)) / np.maximum(se, 1e-300)

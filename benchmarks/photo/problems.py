"""The photograph benchmark's problems: jaxshade truth scenes and their Mitsuba 3 path-tracer specs.

:func:`photo_problems` returns deterministic problems (``quick=True``: seven that cover every feature), each a
:class:`PhotoProblem`: a truth :class:`jaxshade.Scene` (ambient 0, background black), one or two cameras at
128 x 128, and the spec :func:`mitsuba_spec` makes of them for ``render_mitsuba.py``. Meshes (normalized to
bounding radius 1 at the origin, y up): the bundled cat, the older assignment mesh (``tests/data/
old_h3_2023.npy``), a blob and a torus (:func:`fitting.problems.scene_mesh`) and the
:func:`fitting.problems.make_mesh` families. A ground plane, when present, is part of the truth mesh: a
square of 2 x 2 cells (8 triangles) of half-size 3 radii, its own grey vertex color, under the object (which
rests on it or floats up to 0.1 radii above it). Shadows: cast by the object on the plane, and by the torus,
the cat and the old mesh on themselves (``shadows``); every Mitsuba render has them, jaxshade's model has none.

Units (exact on a Lambertian surface; ``targets.crosscheck`` measures them). jaxshade's diffuse term is
``kd c I a(d) max(N.L, 0)`` for a point light (``a(d) = 1 / d^2``, ``attenuation="inverse_square"``),
``kd c I max(N.L, 0)`` for a directional light and ``kd c E(N) / pi`` for an environment (``E`` the irradiance
of the order-2 SH radiance). Mitsuba's ``diffuse`` BSDF of reflectance ``rho`` reflects the radiance
``rho E / pi`` of the irradiance ``E``. With ``rho = kd c`` (the mesh attribute ``vertex_reflectance``):

* a point light of jaxshade intensity ``I`` is Mitsuba's ``point`` of intensity ``pi I`` (W/sr; its
  irradiance ``pi I cos / d^2`` reflects ``kd c I cos / d^2``);
* a directional light of jaxshade intensity ``I`` towards ``l`` is Mitsuba's ``directional`` of irradiance
  ``pi I`` travelling along ``-l``;
* an environment is the same radiance: ``constant`` when the SH has band 0 only, else an ``envmap`` of the
  SH radiance evaluated on a 64 x 128 lat-long grid in Mitsuba's orientation (texel row i, column j is the
  direction ``(sin t sin p, cos t, -sin t cos p)``, ``t = pi (i + 0.5) / 64``, ``p = 2 pi (j + 0.5) / 128``;
  jaxshade's world y is Mitsuba's y, no rotation). The environment's radiance must be non-negative.
* jaxshade's ambient term ``ka I_a`` has no physical counterpart: the truth scenes have ``ambient = 0``
  (light from everywhere is the environment's job) and :func:`mitsuba_spec` refuses any other.

Rough plastic (``surface="roughplastic"``): Mitsuba's ``roughplastic`` (GGX, roughness ``alpha``, interior
IOR 1.5, ``nonlinear=False``) with ``diffuse_reflectance = kd c``. The truth ``kd`` is that nominal value.
Mitsuba scales the diffuse lobe by ``t(cos_i) t(cos_o) / (eta^2 (1 - R_int))`` (the rough interface's
transmittances and internal reflectance): measured 0.85 (alpha 0.15) to 0.65 (alpha 0.35) lit and seen along
the normal (:data:`PLASTIC_DIFFUSE_SCALE`), less at grazing angles; ``truth["kd_effective"]`` is kd times the
normal-incidence scale, what a Lambertian fit of the diffuse part should come near. The truth's Phong
``(ks, n)`` (:func:`phong_approximation`) only approximates the GGX lobe: reported, not exact.

Cameras come from :mod:`fitting.problems` (3.2-4 radii away, the object filling ~80% of the view); with a
ground plane they look down from 20-45 degrees elevation. Lights (1-3 points, white or
:data:`fitting.problems.LIGHT_COLORS`, 2-4 radii from the center, above the plane, on the visible side,
>= 30 degrees apart; a directional light; an environment) deliver an irradiance of about ``0.8 / sqrt(L)``
at the object center. Vertex colors: :mod:`fitting.problems`'s smooth random field.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np

import jaxshade as js
from fitting.problems import LIGHT_COLORS, _camera, _colors, _unit, make_mesh, scene_mesh
from jaxshade import Camera, DirectionalLights, Environment, Material, Mesh, PointLights, Scene
from jaxshade.errors import OptionError, SceneError

__all__ = ["PhotoProblem", "photo_problems", "make_photo_problem", "mitsuba_spec", "envmap_grid", "SURFACES",
           "LIGHTINGS", "MESHES", "ENVMAP_SHAPE", "RESOLUTION", "phong_approximation", "fov_y_degrees", "ground_plane",
           "object_mesh", "PLASTIC_DIFFUSE_SCALE"]

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SURFACES = ("lambertian", "roughplastic")
#: lighting setups: point lights (1-3, inverse square), a directional light, a non-constant environment,
#: and mixes with a dim constant environment
LIGHTINGS = ("point1", "point2", "point3", "directional", "env", "env+point1", "dimenv+point1",
             "dimenv+directional")
#: real meshes, then the make_mesh families
MESHES = ("cat", "old_h3", "blob", "torus", "icosphere", "ellipsoid", "bumpy", "box", "capsule")
SELF_SHADOWING = ("cat", "old_h3", "torus")
#: (alpha, scale): Mitsuba 3.9.1's ``roughplastic`` (GGX, IOR 1.5, nonlinear=False) diffuse lobe over a Lambertian
#: lobe of the same reflectance, lit and seen along the normal (measured by ``targets.plastic_diffuse_scale``;
#: a test checks the table against Mitsuba); interpolated linearly in alpha for ``kd_effective``
PLASTIC_DIFFUSE_SCALE = ((0.15, 0.8526), (0.2, 0.7929), (0.25, 0.7384), (0.3, 0.6902), (0.35, 0.6484))
ENVMAP_SHAPE = (64, 128)
RESOLUTION = (128, 128)
PLASTIC_IOR = 1.5


@dataclasses.dataclass(frozen=True, eq=False)
class PhotoProblem:
    """One benchmark problem.

    Attributes:
      name: unique, ``"{index:02d}-{mesh}-{lighting}-{surface}[-ground]"``.
      seed: what drew it.
      scene: the truth :class:`jaxshade.Scene` (mesh with the ground plane if any, ``cameras[0]``, ambient 0,
        black background).
      cameras: list of :class:`jaxshade.Camera` (1 or 2 views, 128 x 128).
      mesh_name, lighting, surface: see :data:`MESHES`, :data:`LIGHTINGS`, :data:`SURFACES`.
      ground: a ground plane is present (its triangles are the mesh's last ``ground_faces``).
      ground_faces: number of plane triangles at the end of ``scene.mesh.faces`` (0 without a plane).
      shadows: cast shadows are present (on the plane, or the object's own).
      truth: the parameters to report (JSON-able dict): kd (float), kd_effective (kd times the rough plastic's
        diffuse scale; kd for Lambertian), albedo_mean (mean kd c over the object's vertices, RGB), surface,
        alpha (rough plastic), ks_phong / n_phong (the Phong approximation), lights
        (list of dicts: kind, position / direction, distance from the center, intensity), environment SH.
      spec: the Mitsuba spec (:func:`mitsuba_spec`).
    """

    name: str
    seed: int
    scene: Scene
    cameras: list
    mesh_name: str
    lighting: str
    surface: str
    ground: bool
    ground_faces: int
    shadows: bool
    truth: dict
    spec: dict

    @property
    def resolution(self) -> tuple[int, int]:
        return self.cameras[0].resolution


# ----------------------------------------------------------------------------- the Mitsuba spec
def fov_y_degrees(camera: Camera) -> float:
    """The vertical field of view (degrees) of a camera with square pixels; :class:`SceneError` otherwise."""
    M, N = camera.resolution
    H, W = (float(x) for x in np.asarray(camera.sensor, np.float64))
    if not math.isclose(H / W, M / N, rel_tol=1e-6):
        raise SceneError(f"Mitsuba's perspective camera needs square pixels: sensor {H:g} x {W:g} for {M} x {N}")
    return math.degrees(2 * math.atan(H / 2 / float(camera.focal)))


def envmap_grid(shape: tuple[int, int] = ENVMAP_SHAPE) -> np.ndarray:
    """Unit directions float64 [H, W, 3] of the texel centers of Mitsuba's lat-long ``envmap`` (see the
    module docstring; checked against Mitsuba's own lookup in ``targets.crosscheck``)."""
    H, W = shape
    t = np.pi * (np.arange(H) + 0.5) / H
    p = 2 * np.pi * (np.arange(W) + 0.5) / W
    t, p = np.meshgrid(t, p, indexing="ij")
    return np.stack([np.sin(t) * np.sin(p), np.cos(t), -np.sin(t) * np.cos(p)], -1)


def _environment_emitter(env: Environment):
    """(emitter dict, envmap float32 [H, W, 3] or None) of a jaxshade environment: the same radiance."""
    sh = np.asarray(env.sh, np.float64)
    if not np.any(sh[1:]):
        c = sh[0] * 0.5 * math.sqrt(1 / math.pi)  # L = L_00 Y_00
        return {"type": "constant", "radiance": c.tolist()}, None
    radiance = np.asarray(env.radiance(envmap_grid()), np.float64)
    if radiance.min() < 0:
        raise SceneError(f"the environment's SH radiance is negative in some directions (min {radiance.min():.3g}): "
                         "Mitsuba cannot emit negative light; add a constant")
    return {"type": "envmap"}, radiance.astype(np.float32)


def mitsuba_spec(scene: Scene, cameras, *, surface: str = "lambertian", alpha: float | None = None, spp: int = 256,
                 integrator: dict | None = None, seed: int = 0) -> dict:
    """The Mitsuba spec of a jaxshade scene, in Mitsuba's units (module docstring): a dict of arrays
    (verts float32 [V, 3], faces uint32 [F, 3], normals float32 [V, 3] (jaxshade's vertex normals),
    reflectance float32 [V, 3] (``kd c``), envmap float32 [64, 128, 3] when the environment is not constant)
    and ``meta`` (JSON-able dict: cameras, emitters, bsdf, integrator, spp, seed), as
    ``render_mitsuba.py`` reads it.

    Args:
      scene: point lights must have inverse-square falloff; ambient must be 0; kd a scalar or RGB.
      cameras: :class:`jaxshade.Camera` list (square pixels).
      surface: "lambertian" (Mitsuba ``diffuse``) or "roughplastic" (GGX ``alpha``, IOR 1.5).
      integrator: Mitsuba integrator dict (default ``{"type": "path", "max_depth": 8}``).
    Raises:
      SceneError: a scene with no physical counterpart (ambient light, point lights without inverse-square
        falloff, negative environment radiance, non-square pixels); OptionError: an unknown surface.
    """
    if surface not in SURFACES:
        raise OptionError(f"unknown surface {surface!r}: choose one of {SURFACES}")
    if surface == "roughplastic" and not (alpha and alpha > 0):
        raise OptionError(f"surface='roughplastic' needs a GGX roughness alpha > 0, got {alpha!r}")
    if np.any(np.asarray(scene.ambient) * np.asarray(scene.material.ka) != 0):
        raise SceneError("the ambient term ka * ambient has no physical counterpart in Mitsuba: set ambient=0 "
                         "(use an Environment for light from everywhere)")
    lights = scene.lights
    if lights.num_lights and (lights.attenuation is None or
                              not np.allclose(np.asarray(lights.attenuation), js.FALLOFFS["inverse_square"])):
        raise SceneError("Mitsuba's point lights fall off with inverse square distance: give the scene's "
                         "PointLights attenuation='inverse_square'")
    mesh = scene.mesh
    verts = np.asarray(mesh.verts, np.float64)
    colors = np.ones_like(verts) if mesh.colors is None else np.asarray(mesh.colors, np.float64)
    rho = np.asarray(scene.material.kd, np.float64) * colors
    emitters = [{"type": "point", "position": p.tolist(), "intensity": (math.pi * i).tolist()}
                for p, i in zip(np.asarray(lights.positions, np.float64), np.asarray(lights.intensities, np.float64))]
    if scene.directional is not None:
        for d, i in zip(np.asarray(scene.directional.directions, np.float64),
                        np.asarray(scene.directional.intensities, np.float64)):
            emitters.append({"type": "directional", "direction": (-_unit(d)).tolist(),  # Mitsuba: travel direction
                             "irradiance": (math.pi * i).tolist()})
    arrays = {"verts": verts.astype(np.float32), "faces": np.asarray(mesh.faces).astype(np.uint32),
              "normals": np.asarray(js.vertex_normals(mesh.verts, mesh.faces), np.float32),
              "reflectance": rho.astype(np.float32)}
    if scene.environment is not None:
        e, envmap = _environment_emitter(scene.environment)
        emitters.append(e)
        if envmap is not None:
            arrays["envmap"] = envmap
    bsdf = {"type": "diffuse"} if surface == "lambertian" else {"type": "roughplastic", "alpha": float(alpha),
                                                                "int_ior": PLASTIC_IOR}
    cams = [{"eye": np.asarray(c.eye, np.float64).tolist(), "target": np.asarray(c.target, np.float64).tolist(),
             "up": np.asarray(c.up, np.float64).tolist(), "fov_y": fov_y_degrees(c),
             "resolution": list(c.resolution)} for c in cameras]
    meta = {"cameras": cams, "emitters": emitters, "bsdf": bsdf,
            "integrator": dict(integrator or {"type": "path", "max_depth": 8}), "spp": int(spp), "seed": int(seed)}
    return dict(arrays, meta=meta)


def spec_bytes(spec: dict) -> dict:
    """The spec as ``np.savez`` arguments (``meta`` as a JSON string)."""
    return {k: (np.asarray(json.dumps(v, sort_keys=True)) if k == "meta" else v) for k, v in spec.items()}


# ----------------------------------------------------------------------------- drawing problems
def _normalized(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    used = verts[np.unique(faces)]
    center = (used.min(0) + used.max(0)) / 2
    return (verts - center) / np.max(np.linalg.norm(used - center, axis=1))


def _yaw(rng) -> np.ndarray:
    a = rng.uniform(0, 2 * np.pi)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def object_mesh(name: str, rng) -> tuple[np.ndarray, np.ndarray]:
    """Vertices float64 [V, 3] (bounding radius 1 at the origin; real meshes y up, turned about y) and faces
    int32 [F, 3] of a mesh of :data:`MESHES`."""
    if name == "old_h3":
        m = js.load_classic_npy(os.path.join(ROOT, "tests", "data", "old_h3_2023.npy"), dtype=np.float64).mesh
        v, f = np.asarray(m.verts, np.float64), np.asarray(m.faces, np.int32)
    elif name in ("cat", "blob", "torus"):
        v, f = scene_mesh(name, int(rng.integers(1 << 30)))
    elif name in MESHES:
        v, f = make_mesh(name, rng)
    else:
        raise OptionError(f"unknown mesh {name!r}: choose one of {MESHES}")
    v = _normalized(v, f)
    if name in ("cat", "old_h3"):
        v = v @ _yaw(rng).T
    return v, f


def ground_plane(y: float, half: float, *, cells: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal square at height ``y`` of ``cells`` x ``cells`` squares: vertices float64 [(c+1)^2, 3],
    faces int32 [2 c^2, 3], counter-clockwise seen from above (normals +y)."""
    s = np.linspace(-half, half, cells + 1)
    x, z = np.meshgrid(s, s, indexing="ij")
    verts = np.stack([x.ravel(), np.full(x.size, y), z.ravel()], -1)
    k = lambda i, j: i * (cells + 1) + j  # noqa: E731
    faces = [f for i in range(cells) for j in range(cells)
             for f in ((k(i, j), k(i, j + 1), k(i + 1, j)), (k(i + 1, j), k(i, j + 1), k(i + 1, j + 1)))]
    return verts, np.asarray(faces, np.int32)


def _view_directions(rng, views: int, ground: bool) -> list[np.ndarray]:
    """Unit directions from the center to each camera; above the plane (20-45 degrees) with a ground, the
    second view 50-90 degrees of azimuth from the first."""
    if not ground:
        first = _unit(rng.normal(size=3))
        dirs = [first]
        while len(dirs) < views:
            perp = _unit(np.cross(first, rng.normal(size=3)))
            ang = np.deg2rad(rng.uniform(45, 90))
            dirs.append(_unit(np.cos(ang) * first + np.sin(ang) * perp))
        return dirs
    az = rng.uniform(0, 2 * np.pi)
    out = []
    for k in range(views):
        a = az + k * np.deg2rad(rng.uniform(50, 90))
        el = np.deg2rad(rng.uniform(20, 45))
        out.append(np.array([np.cos(el) * np.cos(a), np.sin(el), np.cos(el) * np.sin(a)]))
    return out


def _light_directions(rng, cam_dirs, count: int, ground: bool) -> np.ndarray:
    """``count`` unit directions from the center: on the visible side of the first camera, >= 30 degrees
    apart, and 25-75 degrees above the horizon with a ground plane, float64 [count, 3]."""
    out = []
    while len(out) < count:
        d = _unit(rng.normal(size=3))
        if ground and not np.sin(np.deg2rad(25)) < d[1] < np.sin(np.deg2rad(75)):
            continue
        if np.dot(d, cam_dirs[0]) > 0.2 and all(np.dot(d, e) < np.cos(np.deg2rad(30)) for e in out):
            out.append(d)
    return np.stack(out)


def _sky(up_color, down_color):
    """A low-frequency sky: radiance ``(a + b y + c x z)`` per channel (bands 0-2, positive everywhere)."""
    up, down = np.asarray(up_color), np.asarray(down_color)
    return lambda w: ((up + down) / 2 + (up - down) / 2 * w[:, 1:2] + 0.1 * (up + down) / 2 * (w[:, 0:1] * w[:, 2:3]))


def phong_approximation(alpha: float | None) -> tuple[float, float]:
    """(ks, n) of the Phong lobe that approximates a GGX rough plastic of roughness ``alpha`` (IOR 1.5): the
    peak height ``F0 / (4 pi alpha^2) * pi = 0.01 / alpha^2`` (Mitsuba's intensities are pi times jaxshade's)
    and width (Blinn-Phong ``2 / alpha^2 - 2``, a quarter of it for the reflection vector's doubled angle).
    ``(0, 1)`` for a Lambertian surface (``alpha`` None). An approximation: no Fresnel or shadowing-masking
    changes with the angles, and a different lobe shape."""
    if alpha is None:
        return 0.0, 1.0
    return 0.01 / alpha ** 2, 0.5 / alpha ** 2 - 0.5


def make_photo_problem(index: int, *, mesh: str, lighting: str, surface: str, ground: bool, views: int = 1,
                       seed: int | None = None, resolution: tuple[int, int] = RESOLUTION,
                       spp: int = 256) -> PhotoProblem:
    """One problem; everything not given is drawn from ``seed`` (default ``1000 + index``)."""
    if lighting not in LIGHTINGS:
        raise OptionError(f"unknown lighting {lighting!r}: choose one of {LIGHTINGS}")
    if surface not in SURFACES:
        raise OptionError(f"unknown surface {surface!r}: choose one of {SURFACES}")
    seed = 1000 + index if seed is None else int(seed)
    rng = np.random.default_rng(seed)
    verts, faces = object_mesh(mesh, rng)
    colors = _colors(verts, rng)
    center, radius = np.zeros(3), 1.0
    ground_faces, n_obj = 0, len(verts)
    if ground:
        gap = float(rng.uniform(0.0, 0.1)) if rng.uniform() < 0.5 else 0.0
        pv, pf = ground_plane(float(verts[np.unique(faces)][:, 1].min()) - gap, 3.0)
        faces = np.concatenate([faces, pf + len(verts)])
        verts = np.concatenate([verts, pv])
        colors = np.concatenate([colors, np.full((len(pv), 3), rng.uniform(0.55, 0.8))])  # grey
        ground_faces = len(pf)
    cam_dirs = _view_directions(rng, views, ground)
    # framed radius: 90% of the object's vertices (the cat's tail may leave the view); with a plane, 25% more
    # of it around the object (its shadow)
    framed = float(np.percentile(np.linalg.norm(verts[:n_obj] - center, axis=1), 90)) * (1.25 if ground else 1.0)
    cams = [_camera(center, framed, d, resolution, np.float32, rng) for d in cam_dirs]
    kd = float(rng.uniform(0.5, 0.9))
    alpha = float(rng.uniform(0.15, 0.35)) if surface == "roughplastic" else None
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    parts = lighting.split("+")
    truth_lights, lights, directional, environment = [], None, None, None
    for part in parts:
        if part.startswith("point"):
            L = int(part[-1])
            ldirs = _light_directions(rng, cam_dirs, L, ground)
            dist = rng.uniform(2.0, 4.0, L) * radius
            pos = center + dist[:, None] * ldirs
            color = LIGHT_COLORS[:L] if L > 1 else np.ones((1, 3))
            irr = (0.8 if len(parts) == 1 else 0.6) / np.sqrt(L)
            inten = color * irr * dist[:, None] ** 2  # irradiance ~irr at the center, facing the light
            lights = PointLights(positions=f32(pos), intensities=f32(inten), attenuation="inverse_square")
            truth_lights += [{"kind": "point", "position": p.tolist(), "distance": float(d), "intensity": i.tolist()}
                             for p, d, i in zip(pos, dist, inten)]
        elif part == "directional":
            d = _light_directions(rng, cam_dirs, 1, ground)
            inten = np.full((1, 3), 0.8 if len(parts) == 1 else 0.6)
            directional = DirectionalLights(directions=f32(d), intensities=f32(inten))
            truth_lights.append({"kind": "directional", "direction": d[0].tolist(), "intensity": inten[0].tolist()})
        elif part == "env":
            strength = 0.5 if len(parts) == 1 else 0.25
            environment = Environment.from_function(_sky(strength * np.array([0.7, 0.85, 1.2]),
                                                         strength * np.array([0.45, 0.35, 0.25])))
        elif part == "dimenv":
            environment = Environment.constant(0.08)
    if environment is not None:
        environment = Environment(sh=f32(environment.sh))
        truth_lights.append({"kind": "environment", "sh": np.asarray(environment.sh, np.float64).tolist()})
    ks, n = phong_approximation(alpha)
    scene = Scene(mesh=Mesh(verts=f32(verts), faces=faces, colors=f32(colors)), camera=cams[0], lights=lights,
                  material=Material(ka=f32(0.0), kd=f32(kd), ks=f32(ks), n=f32(n)), ambient=f32(0.0),
                  background=f32((0.0, 0.0, 0.0)), directional=directional, environment=environment)
    scale = 1.0 if alpha is None else float(np.interp(alpha, *np.transpose(PLASTIC_DIFFUSE_SCALE)))
    truth = {"kd": kd, "kd_effective": kd * scale, "albedo_mean": (kd * colors[:n_obj].mean(0)).tolist(),
             "surface": surface, "alpha": alpha,
             "ks_phong": ks if alpha else None, "n_phong": n if alpha else None, "lights": truth_lights}
    name = f"{index:02d}-{mesh}-{lighting}-{surface}" + ("-ground" if ground else "")
    return PhotoProblem(name=name, seed=seed, scene=scene, cameras=cams, mesh_name=mesh, lighting=lighting,
                        surface=surface, ground=ground, ground_faces=ground_faces,
                        shadows=ground or mesh in SELF_SHADOWING, truth=truth,
                        spec=mitsuba_spec(scene, cams, surface=surface, alpha=alpha, spp=spp, seed=seed))


#: the quick set: every mesh kind, lighting kind, surface, plane and two views at least once
_QUICK = (("torus", "point1", "lambertian", True, 1), ("cat", "point2", "roughplastic", False, 2),
          ("old_h3", "dimenv+directional", "lambertian", True, 1), ("blob", "env", "lambertian", False, 1),
          ("icosphere", "point3", "roughplastic", True, 1), ("box", "env+point1", "lambertian", True, 2),
          ("capsule", "dimenv+point1", "roughplastic", False, 1))


def _recipes(count: int):
    """The full set: the quick recipes, then meshes and lightings cycled (9 and 8 coprime: every pairing),
    the surface and plane alternating, a second view every fourth problem."""
    out = list(_QUICK)
    k = 0
    while len(out) < count:
        out.append((MESHES[k % len(MESHES)], LIGHTINGS[(k * 3 + 1) % len(LIGHTINGS)], SURFACES[(k // 2) % 2],
                    k % 3 != 2, 2 if k % 4 == 3 else 1))
        k += 1
    return out


def photo_problems(*, quick: bool = False, count: int = 32, spp: int = 256) -> list[PhotoProblem]:
    """The benchmark's problems: ``count`` (default 32), or the quick set of 7 that covers every feature
    (meshes: real and generated; Lambertian and rough plastic; 1-3 point lights, a directional light, a
    constant and a non-constant environment; a ground plane; self-shadowing; two views). Deterministic."""
    recipes = _QUICK if quick else _recipes(count)
    return [make_photo_problem(i, mesh=m, lighting=li, surface=s, ground=g, views=v, spp=spp)
            for i, (m, li, s, g, v) in enumerate(recipes)]

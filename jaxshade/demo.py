"""Scene set-up for the command line, and the classic demo grid with contact sheets.

* :func:`build_scene`: a :class:`~jaxshade.Scene` from a mesh file, a classic
  ``.npy`` scene or the built-in default, with command-line overrides. A bare
  mesh file gets a camera framing its bounding sphere (:func:`frame_camera`),
  three lights around it (:func:`default_lights`) and a neutral material.
* :func:`render_image`: what :func:`jaxshade.render` computes, with the
  rasterization and shading times reported separately (``jaxshade render``).
* :func:`run_demo`: the classic demo grid -- shaders gouraud and phong x terms
  combined/ambient/diffuse/specular x (all lights, then each light alone), plus
  the textured image -- as PNGs, one labelled contact sheet per scene
  (:func:`contact_sheet`) and ``report.md`` / ``report.json``.

The demo rasterizes each scene once (:func:`jaxshade.rasterize`) and shades
the fragments for every grid cell (:func:`jaxshade.shade` then
:func:`jaxshade.composite`, jitted per shader and terms): the same
composition :func:`jaxshade.render` performs, without recompiling the
rasterizer for each of the eight shader/terms pairs. "Light j alone" keeps the
other lights with zero intensity, which adds exact zeros (the image equals a
render with that light only) and keeps the array shapes, so it needs no
recompilation either.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._jit import program_jit
from .color import check_encoding, linear_to_srgb_numpy
from .errors import SceneError
from .lighting import parse_terms
from .mesh import load_mesh
from .raster import plan_raster, rasterize
from .render import cast_scene, composite, render
from .scenes import default_scene, load_classic_npy
from .shading import check_shader, shade
from .types import Camera, Material, PointLights, Scene
from .validate import validate_scene

__all__ = ["build_scene", "frame_camera", "default_lights", "render_image", "to_uint8", "save_png", "run_demo",
           "demo_images", "contact_sheet", "sheet_geometry", "thumbnail_size", "DEMO_SHADERS", "DEMO_TERMS",
           "MESH_MATERIAL", "MESH_AMBIENT", "MESH_BACKGROUND"]

DEMO_SHADERS = ("gouraud", "phong")
DEMO_TERMS = ("combined", "ambient", "diffuse", "specular")

#: Defaults for a bare mesh file (no material in the file is used).
MESH_MATERIAL = dict(ka=0.3, kd=0.75, ks=0.35, n=32.0)
MESH_AMBIENT = 0.6
MESH_BACKGROUND = (0.92, 0.93, 0.95)
#: Default camera of a bare mesh file: 24 units tall sensor, 50 units focal
#: length (vertical field of view about 27 degrees), seen from the front
#: (+z), a little from the right and above, with +y up.
MESH_SENSOR_H = 24.0
MESH_FOCAL = 50.0
MESH_VIEW_DIR = (0.45, 0.35, 1.0)
MESH_FILL = 0.8  # fraction of the narrower field of view the bounding sphere spans


# ----------------------------------------------------------------------------- scenes
def _bounding_sphere(verts: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = verts.min(0), verts.max(0)
    center = (lo + hi) / 2
    radius = float(np.max(np.linalg.norm(verts - center, axis=1)))
    return center, radius if radius > 0 else 1.0


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise SceneError(f"direction {tuple(v)} has zero length")
    return v / n


def frame_camera(verts, resolution=(512, 512), *, eye=None, target=None, up=None, focal=None,
                 sensor=None, dtype=np.float32) -> Camera:
    """A camera that frames the bounding sphere of ``verts`` (float [V, 3]).

    The sensor keeps square pixels (W = H N / M) unless given; the distance is
    chosen so the sphere fills :data:`MESH_FILL` of the narrower field of
    view; ``eye``, ``target``, ``up``, ``focal`` and ``sensor`` override the
    defaults (``target`` defaults to the sphere center). The near plane is
    placed in front of the sphere, so small objects are not clipped.
    """
    verts = np.asarray(verts, np.float64)
    center, radius = _bounding_sphere(verts)
    M, N = resolution
    focal = MESH_FOCAL if focal is None else float(focal)
    sensor = (MESH_SENSOR_H, MESH_SENSOR_H * N / M) if sensor is None else tuple(float(s) for s in sensor)
    target = center if target is None else np.asarray(target, np.float64)
    up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, np.float64)
    if eye is None:
        half = np.arctan(min(sensor) / 2 / focal)
        dist = radius / np.sin(half) / MESH_FILL
        eye = target + dist * _unit(MESH_VIEW_DIR)
    eye = np.asarray(eye, np.float64)
    if np.allclose(eye, target):
        raise SceneError(f"camera eye {tuple(eye)} and target {tuple(target)} coincide")
    if np.linalg.norm(np.cross(_unit(target - eye), _unit(up))) < 1e-6:
        raise SceneError(f"camera up {tuple(up)} is parallel to the viewing direction")
    gap = np.linalg.norm(eye - center) - radius  # distance from the eye to the sphere
    near = min(1e-2, 0.5 * gap) if gap > 0 else min(1e-2, 1e-3 * radius)
    return Camera(eye=eye.astype(dtype), target=target.astype(dtype), up=up.astype(dtype), focal=dtype(focal),
                  sensor=np.asarray(sensor, dtype), resolution=(int(M), int(N)), near=float(near))


def default_lights(verts, camera: Camera, *, dtype=np.float32) -> PointLights:
    """Three lights around the object, placed in the camera's frame.

    A white key light above right in front, a cool fill light at the left and
    a warm rim light above behind, each at three bounding radii from the center.
    """
    center, radius = _bounding_sphere(np.asarray(verts, np.float64))
    eye, target, up = (np.asarray(a, np.float64) for a in (camera.eye, camera.target, camera.up))
    back = _unit(eye - target)  # toward the camera
    right = _unit(np.cross(-back, up))
    upv = np.cross(right, -back)
    dirs = [0.5 * right + 0.6 * upv + 1.0 * back, -1.0 * right + 0.2 * upv + 0.7 * back,
            0.3 * right + 0.9 * upv - 1.0 * back]
    pos = np.stack([center + 3 * radius * _unit(d) for d in dirs])
    inten = np.array([[0.85, 0.85, 0.85], [0.3, 0.34, 0.42], [0.5, 0.44, 0.34]])
    return PointLights(positions=pos.astype(dtype), intensities=inten.astype(dtype))


def _load_texture(path) -> np.ndarray:
    import imageio.v3 as iio

    try:
        img = np.asarray(iio.imread(path))
    except Exception as e:
        raise SceneError(f"could not read texture image {path}: {type(e).__name__}: {e}") from None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4):
        raise SceneError(f"texture image {path} must be RGB or RGBA, got shape {img.shape}")
    img = img[..., :3]
    return (img.astype(np.float32) / np.iinfo(img.dtype).max) if img.dtype.kind in "ui" else img.astype(np.float32)


def _rgb_arg(v):
    return None if v is None else (float(v[0]) if len(v) == 1 else np.asarray(v, np.float32))


def build_scene(path=None, *, texture=None, resolution=None, eye=None, target=None, up=None, focal=None,
                sensor=None, lights=None, ambient=None, ka=None, kd=None, ks=None, n=None, background=None,
                texture_wrap=None) -> tuple[Scene, str]:
    """The scene of ``jaxshade render``: from ``path`` (mesh file or classic ``.npy``) or the default scene.

    Args:
      path: mesh file read by trimesh, a classic ``.npy`` scene dict, or None
        for :func:`jaxshade.default_scene`.
      texture: image file for the uvs (a ``.npy`` scene; replaces a mesh file's texture).
      resolution: (M, N) or None (512 x 512, or the ``.npy``'s own).
      eye, target, up: 3-tuples; focal: float; sensor: (H, W): camera overrides.
      lights: list of ((x, y, z), (r, g, b)) replacing the scene's lights.
      ambient, ka, kd, ks, background: 1- or 3-tuples; n: float.
      texture_wrap: "repeat" or "clamp".
    Returns:
      (scene, a short description of the source).
    """
    is_mesh = path is not None and not str(path).lower().endswith(".npy")
    if path is None:
        M, N = resolution or (512, 512)
        scene = default_scene(resolution=(M, N))
        if (M, N) != (512, 512) and sensor is None:  # keep square pixels
            h = float(scene.camera.sensor[0])
            scene = scene.replace(camera=scene.camera.replace(sensor=np.array([h, h * N / M], np.float32)))
        source = "default scene"
    elif not is_mesh:
        scene = load_classic_npy(path, texture=texture, resolution=resolution)
        source = os.path.basename(path)
    else:
        mesh = load_mesh(path)
        verts = np.asarray(mesh.verts)
        cam = frame_camera(verts, resolution or (512, 512), eye=eye, target=target, up=up, focal=focal,
                           sensor=sensor, dtype=np.asarray(mesh.verts).dtype.type)
        scene = Scene(mesh=mesh, camera=cam, lights=default_lights(verts, cam), material=Material(**MESH_MATERIAL),
                      ambient=MESH_AMBIENT, background=MESH_BACKGROUND)
        source = os.path.basename(path)
    if texture is not None:
        if not scene.mesh.textured:
            raise SceneError(f"a texture image was given but {source} has no uvs to map it with")
        if is_mesh or path is None:  # (load_classic_npy has read it already)
            scene = scene.replace(mesh=scene.mesh.replace(texture=_load_texture(texture)))
    dt = np.asarray(scene.mesh.verts).dtype.type
    if not is_mesh:
        cam_changes = {k: np.asarray(v, dt) for k, v in (("eye", eye), ("target", target), ("up", up)) if v is not None}
        if focal is not None:
            cam_changes["focal"] = dt(focal)
        if sensor is not None:
            cam_changes["sensor"] = np.asarray(sensor, dt)
        if cam_changes:
            scene = scene.replace(camera=scene.camera.replace(**cam_changes))
    if lights:
        scene = scene.replace(lights=PointLights(positions=np.asarray([p for p, _ in lights], dt),
                                                 intensities=np.asarray([i for _, i in lights], dt)))
    mat = {k: _rgb_arg(v) for k, v in (("ka", ka), ("kd", kd), ("ks", ks)) if v is not None}
    if n is not None:
        mat["n"] = float(n)
    if mat:
        scene = scene.replace(material=scene.material.replace(**mat))
    if ambient is not None:
        scene = scene.replace(ambient=_rgb_arg(ambient))
    if background is not None:
        scene = scene.replace(background=np.broadcast_to(np.asarray(background, dt), (3,)).copy())
    if texture_wrap is not None:
        scene = scene.replace(mesh=scene.mesh.replace(texture_wrap=texture_wrap))
    validate_scene(scene)
    return scene, source


# ----------------------------------------------------------------------------- images
def _block(x):
    return jax.block_until_ready(x)


def _shade_composite(scene, face_id, bary, mask, shader, terms, classic):
    colors = shade(scene, face_id, bary, shader=shader, terms=terms, tint_specular=classic, gate_specular=not classic)
    return composite(colors, mask, scene.background)


_shade_jit = program_jit(_shade_composite, static_argnames=("shader", "terms", "classic"))


def _timed(f):
    t = time.perf_counter()
    out = _block(f())
    return out, time.perf_counter() - t


def render_image(scene: Scene, *, shader="phong", terms="combined", classic=False, plan=None, cull_backfaces="auto"):
    """Render like :func:`jaxshade.render`, timing the two compiled stages separately.

    The composition is the one ``render`` performs: :func:`jaxshade.validate_scene`
    and :func:`jaxshade.plan_raster` (skipped when ``plan`` is given, as
    ``render`` skips them for a scene it has seen), :func:`jaxshade.rasterize`,
    then :func:`jaxshade.shade` and :func:`jaxshade.composite` (jitted here per
    shader and terms, so shading the same fragments several times compiles the
    rasterizer once).

    Returns:
      (image float [M, N, 3] as NumPy, {"raster_s": seconds (planning
      included), "shade_s": seconds, "plan": the RasterPlan}).
    """
    check_shader(shader, scene)
    terms = parse_terms(terms)
    scene = cast_scene(scene, scene.mesh.verts.dtype)
    t = time.perf_counter()
    if plan is None:
        validate_scene(scene)
        plan = plan_raster(scene.mesh, scene.camera, cull_backfaces=cull_backfaces, window_sizes="fewest")  # as render
    frags = _block(rasterize(scene.mesh, scene.camera, plan=plan, cull_backfaces=cull_backfaces))
    t_raster = time.perf_counter() - t
    img, t_shade = _timed(lambda: _shade_jit(scene, frags.face_id, frags.bary, frags.mask, shader, terms, classic))
    return np.asarray(img), dict(raster_s=t_raster, shade_s=t_shade, plan=plan)


def render_timed(scene: Scene, *, shader="phong", terms="combined", plan=None, cull_backfaces="auto"):
    """One :func:`jaxshade.render` call (one compiled program, as a user makes it), timed.

    Validation and planning (skipped when ``plan`` is given) are timed apart from the render.

    Returns:
      (image float [M, N, 3] as NumPy, {"plan_s": seconds, "render_s": seconds, "plan": the RasterPlan}).
    """
    check_shader(shader, scene)
    t = time.perf_counter()
    if plan is None:
        validate_scene(scene)
        plan = plan_raster(scene.mesh, scene.camera, cull_backfaces=cull_backfaces, window_sizes="fewest")  # as render
    t_plan = time.perf_counter() - t
    img, t_render = _timed(lambda: render(scene, shader=shader, terms=terms, plan=plan, cull_backfaces=cull_backfaces))
    return np.asarray(img), dict(plan_s=t_plan, render_s=t_render, plan=plan)


def to_uint8(image, encoding: str = "linear") -> np.ndarray:
    """float [M, N, 3] linear values in [0, 1] -> uint8 [M, N, 3] in ``encoding`` ("srgb": sRGB-encoded, then
    rounded once; "linear": rounded as they are)."""
    x = np.clip(np.asarray(image, np.float64), 0.0, 1.0)
    if check_encoding(encoding) == "srgb":
        x = linear_to_srgb_numpy(x)
    return (x * 255.0 + 0.5).astype(np.uint8)


def save_png(image, path, *, encoding: str = "srgb") -> str:
    """Save an image with Pillow (creates parent folders): a float [M, N, 3] image of linear values in [0, 1]
    is written in ``encoding`` (default "srgb", the convention of every PNG the project writes and reads, as
    of cameras); a uint8 image is written as it is."""
    from PIL import Image

    arr = image if np.asarray(image).dtype == np.uint8 else to_uint8(image, encoding)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    Image.fromarray(np.asarray(arr)).save(path)
    return path


# ----------------------------------------------------------------------------- contact sheet
SHEET_PAD = 4
SHEET_BG = (48, 48, 52)
SHEET_FG = (235, 235, 235)
SHEET_MAX_TILE = 256  # tiles larger than this are downscaled in the contact sheet


def _font_size(tile_w: int) -> int:
    return int(min(16, max(10, tile_w // 20)))


def sheet_geometry(rows: int, cols: int, tile_hw: tuple[int, int]) -> dict:
    """Layout of a contact sheet: a title strip, then ``rows`` x ``cols`` cells.

    Each cell is a label strip of ``label_h`` pixels above an M x N tile;
    cells are ``pad`` pixels apart and from the border.

    Returns:
      dict with ``size`` (width, height), ``pad``, ``label_h``, ``title_h``,
      ``font_size`` and ``cell`` (width, height).
    """
    M, N = tile_hw
    fs = _font_size(N)
    label_h, title_h, pad = fs + 6, fs + 12, SHEET_PAD
    cell = (N, label_h + M)
    size = (pad + cols * (cell[0] + pad), title_h + pad + rows * (cell[1] + pad))
    return dict(size=size, pad=pad, label_h=label_h, title_h=title_h, font_size=fs, cell=cell)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError, AttributeError, ImportError):  # old Pillow or no FreeType: bitmap font
        return ImageFont.load_default()


def thumbnail_size(tile_hw: tuple[int, int], max_tile: int = SHEET_MAX_TILE) -> tuple[int, int]:
    """(M, N) of a tile in the contact sheet: the image size, scaled down so that max(M, N) <= max_tile."""
    M, N = tile_hw
    scale = min(1.0, max_tile / max(M, N))
    return max(1, round(M * scale)), max(1, round(N * scale))


def contact_sheet(grid, title: str = "", *, max_tile: int = SHEET_MAX_TILE):
    """A labelled grid of images.

    Args:
      grid: list of rows; each row a list of ``(image uint8 [M, N, 3], label)``
        or None for an empty cell (rows may be shorter than the longest).
      title: text of the title strip.
      max_tile: larger images are shown downscaled to this many pixels on their long side.
    Returns:
      PIL.Image RGB of size ``sheet_geometry(rows, cols, thumbnail_size((M, N), max_tile))["size"]``.
    """
    from PIL import Image, ImageDraw

    tiles = [c for row in grid for c in row if c is not None]
    M, N = thumbnail_size(tiles[0][0].shape[:2], max_tile)
    rows, cols = len(grid), max(len(r) for r in grid)
    geo = sheet_geometry(rows, cols, (M, N))
    pad, label_h = geo["pad"], geo["label_h"]
    font = _font(geo["font_size"])
    sheet = Image.new("RGB", geo["size"], SHEET_BG)
    ImageDraw.Draw(sheet).text((pad, 4), title, fill=SHEET_FG, font=font)
    for i, row in enumerate(grid):
        for j, c in enumerate(row):
            if c is None:
                continue
            img, label = c
            x, y = pad + j * (N + pad), geo["title_h"] + pad + i * (geo["cell"][1] + pad)
            strip = Image.new("RGB", (N, label_h), SHEET_BG)  # drawn separately so long labels are clipped
            ImageDraw.Draw(strip).text((2, 2), label, fill=SHEET_FG, font=font)
            sheet.paste(strip, (x, y))
            tile = Image.fromarray(np.asarray(img, np.uint8))
            if tile.size != (N, M):
                tile = tile.resize((N, M), Image.Resampling.LANCZOS)
            sheet.paste(tile, (x, y + label_h))
    return sheet


# ----------------------------------------------------------------------------- demo
def _lights_alone(lights: PointLights):
    """[("all", lights), ("light1", only light 1 on), ...]; the others keep zero intensity."""
    out = [("all", lights)]
    for j in range(lights.num_lights):
        on = (jnp.arange(lights.num_lights) == j)[:, None].astype(lights.intensities.dtype)
        out.append((f"light{j + 1}", PointLights(positions=lights.positions, intensities=lights.intensities * on)))
    return out


def _light_label(key: str) -> str:
    return "all lights" if key == "all" else f"light {key[5:]}"


def demo_images(scene: Scene) -> list[tuple[str, str, str]]:
    """The (shader, terms, lights) of each image of the grid, in order; lights "all", "light1", ..."""
    keys = ["all"] + [f"light{j + 1}" for j in range(scene.lights.num_lights)]
    cells = [(s, t, k) for s in DEMO_SHADERS for t in DEMO_TERMS for k in keys]
    if scene.mesh.textured:
        cells.append(("texture", "combined", "all"))
    return cells


def _render_scene_grid(name, scene, out_dir, *, classic, progress, stream):
    scene = cast_scene(scene, scene.mesh.verts.dtype)
    validate_scene(scene)
    mesh, cam = scene.mesh, scene.camera
    plan = plan_raster(mesh, cam, window_sizes="fewest")
    frags, t_r0 = _timed(lambda: rasterize(mesh, cam, plan=plan))
    frags, t_r1 = _timed(lambda: rasterize(mesh, cam, plan=plan))
    mask = frags.mask
    print(f"  rasterized once: {t_r0 * 1e3:.1f} ms first call (includes compilation), {t_r1 * 1e3:.1f} ms warm",
          file=stream, flush=True)
    lights = dict(_lights_alone(scene.lights))
    scenes = {k: scene.replace(lights=v) for k, v in lights.items()}
    images, shading, tiles = [], [], {}
    per_combo: dict = {}
    cells = demo_images(scene)
    for shader, terms, key in cells:
        first = (shader, terms) not in per_combo
        sc = scenes[key]
        img, t = _timed(lambda: _shade_jit(sc, frags.face_id, frags.bary, mask, shader, parse_terms(terms), classic))
        if shader == "texture":  # a single image: render it again for a warm time
            _, t_warm = _timed(lambda: _shade_jit(sc, frags.face_id, frags.bary, mask, shader, parse_terms(terms),
                                                  classic))
            per_combo[(shader, terms)] = [t, t_warm]
        else:
            per_combo.setdefault((shader, terms), []).append(t)
        rel = f"{name}/{shader}_{terms}_{key}.png"
        u8 = to_uint8(img, "srgb")
        save_png(u8, os.path.join(out_dir, rel))
        tiles[(shader, terms, key)] = u8
        images.append(dict(file=rel, shader=shader, terms=terms, lights=key, time_s=t, first_call=first))
        progress(rel, t, first)
    for (shader, terms), ts in per_combo.items():
        shading.append(dict(shader=shader, terms=terms, first_call_s=ts[0],
                            warm_median_s=statistics.median(ts[1:]) if len(ts) > 1 else None))
    keys = list(lights)
    grid = [[(tiles[(s, t, k)], f"{s} {t} | {_light_label(k)}") for k in keys]
            for s in DEMO_SHADERS for t in DEMO_TERMS]
    if mesh.textured:
        grid.append([(tiles[("texture", "combined", "all")], "texture combined | all lights")])
    M, N = cam.resolution
    tm, tn = thumbnail_size((M, N))
    shown = f" (shown at {tm}x{tn})" if (tm, tn) != (M, N) else ""
    title = (f"{name}: {M}x{N} images{shown}, {mesh.num_faces} triangles, {scene.lights.num_lights} lights"
             f"{' (classic color model)' if classic else ''}")
    sheet_rel = f"{name}_contact_sheet.png"
    contact_sheet(grid, title).save(os.path.join(out_dir, sheet_rel))
    return dict(name=name, image_size=[M, N], triangles=int(mesh.num_faces), vertices=int(mesh.num_verts),
                lights=int(scene.lights.num_lights), textured=bool(mesh.textured), contact_sheet=sheet_rel,
                grid=dict(rows=len(grid), cols=max(len(r) for r in grid), tile=[tm, tn]),
                raster=dict(first_call_s=t_r0, warm_s=t_r1), shading=shading, images=images)


def run_demo(out_dir, *, npy=None, texture=None, name=None, resolution=None, classic_model=False,
             include_default=True, stream=None) -> dict:
    """Render the demo grid for the default scene and/or a classic ``.npy`` scene into ``out_dir``.

    Args:
      out_dir: output folder (created).
      npy: optional classic scene file; texture: its texture image (default:
        ``cat_diff.png`` next to it); name: its name in file names (default: file stem).
      resolution: (M, N) for every scene, or None for each scene's own
        (512 x 512 for the default scene).
      classic_model: the classic color model (``tint_specular=True, gate_specular=False``).
      include_default: render the built-in default scene.
      stream: where progress goes (default stdout).
    Returns:
      the report dict (also written to ``report.json`` and ``report.md``).
    """
    stream = stream or sys.stdout
    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    todo = []
    if include_default:
        todo.append(("default", "built-in default scene", lambda: build_scene(None, resolution=resolution)[0]))
    if npy is not None:
        nm = name or os.path.splitext(os.path.basename(npy))[0]
        if nm == "default" and include_default:
            nm = "default_npy"
        todo.append((nm, os.path.basename(npy), lambda: build_scene(npy, texture=texture, resolution=resolution)[0]))
    loaded = [(nm, src, make()) for nm, src, make in todo]
    total = sum(len(demo_images(sc)) for _, _, sc in loaded)
    count = [0]

    def progress(rel, t, first):
        count[0] += 1
        note = "  (first call: includes compilation)" if first else ""
        print(f"[{count[0]:{len(str(total))}d}/{total}] {rel:<40s} {t * 1e3:8.1f} ms{note}", file=stream, flush=True)

    scenes = []
    for nm, src, sc in loaded:
        M, N = sc.camera.resolution
        print(f"{nm}: {src}, {sc.mesh.num_faces} triangles, {sc.lights.num_lights} lights, {M}x{N}",
              file=stream, flush=True)
        rep = _render_scene_grid(nm, sc, out_dir, classic=classic_model, progress=progress, stream=stream)
        rep["source"] = src
        scenes.append(rep)
    report = dict(out_dir=os.path.abspath(out_dir), color_model="classic" if classic_model else "jaxshade",
                  device=str(jax.devices()[0]), jax_version=jax.__version__,
                  total_wall_s=time.perf_counter() - t0, scenes=scenes)
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(report, f, indent=1)
    with open(os.path.join(out_dir, "report.md"), "w") as f:
        f.write(_report_md(report))
    print(f"\ndone in {report['total_wall_s']:.1f} s; wrote {total} images under {report['out_dir']}", file=stream)
    for s in scenes:
        print(f"  {s['name']}: {len(s['images'])} images in {os.path.join(out_dir, s['name'])}/, contact sheet "
              f"{os.path.join(out_dir, s['contact_sheet'])}", file=stream)
    print(f"  report: {os.path.join(out_dir, 'report.md')} (and report.json)", file=stream, flush=True)
    return report


def _ms(t) -> str:
    return "-" if t is None else f"{t * 1e3:.1f}"


def _report_md(r: dict) -> str:
    lines = ["# jaxshade demo report", "",
             f"Device: {r['device']}, jax {r['jax_version']}; color model: {r['color_model']}; "
             f"total wall time {r['total_wall_s']:.1f} s.", "",
             "Each scene is rasterized once (`jaxshade.rasterize`), then every image is shaded from the same "
             "fragments (`jaxshade.shade` + `jaxshade.composite`, jitted per shader and terms). A *first call* "
             "includes XLA compilation; *warm* is the median of the later calls with the same shapes "
             "(the other light settings). A full warm render costs about raster warm + shading warm.", ""]
    for s in r["scenes"]:
        M, N = s["image_size"]
        lines += [f"## {s['name']} ({s['source']})", "",
                  f"* image size: {M} x {N} (height x width)",
                  f"* triangles: {s['triangles']}, vertices: {s['vertices']}, lights: {s['lights']}, "
                  f"textured: {'yes' if s['textured'] else 'no'}",
                  f"* contact sheet: `{s['contact_sheet']}` ({s['grid']['rows']} rows x {s['grid']['cols']} columns, "
                  f"tiles {s['grid']['tile'][0]} x {s['grid']['tile'][1]})",
                  f"* rasterization: first call {_ms(s['raster']['first_call_s'])} ms, "
                  f"warm {_ms(s['raster']['warm_s'])} ms", "",
                  "| shader | terms | first call (ms, with compile) | warm median (ms) |", "|---|---|---:|---:|"]
        lines += [f"| {c['shader']} | {c['terms']} | {_ms(c['first_call_s'])} | {_ms(c['warm_median_s'])} |"
                  for c in s["shading"]]
        lines += ["", "| image | shader | terms | lights | shading time (ms) |", "|---|---|---|---|---:|"]
        lines += [f"| `{i['file']}` | {i['shader']} | {i['terms']} | {i['lights']} | {_ms(i['time_s'])}"
                  f"{' (first call)' if i['first_call'] else ''} |" for i in s["images"]]
        lines.append("")
    return "\n".join(lines)

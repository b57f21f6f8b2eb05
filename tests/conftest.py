"""Shared fixtures and scene builders for the correctness tests.

Compile budget: every distinct (shader, terms, array shapes, plan, dtype) is
one XLA compile of several seconds on a 2-core CPU. So the small test scenes
all share one *class* of shapes: they are padded to ``V_PAD`` vertices and
``F_PAD`` faces (padding faces are degenerate and cover nothing), carry vertex
colors, per-vertex uvs and the same 8 x 8 texture, two lights, the same
material leaf shapes, a 32 x 32 image and near plane ``NEAR``, and are
rendered with one raster plan per dtype (the union of their plans, see
:func:`small_plan`). A test that renders any of them with a shader and terms
that another test already used costs no compile.
"""
from __future__ import annotations

import functools
import os
import time

import jax
import numpy as np
import pytest

import jaxshade as js

V_PAD = 384
F_PAD = 384
RES = (32, 32)
NEAR = 0.1


# ----------------------------------------------------------------------------- compile cost per test
#: JAXSHADE_TEST_PROFILE=FILE appends, per test, "nodeid<TAB>wall s<TAB>backend compile s<TAB>programs compiled
#: <TAB>trace + lowering s<TAB>cache loads" to FILE (tests/profile_report.py sums it up)
_PROFILE = os.environ.get("JAXSHADE_TEST_PROFILE")

if _PROFILE:
    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        t = time.perf_counter()
        with js.count_compiles() as d:
            yield
        with open(_PROFILE, "a") as f:
            f.write(f"{item.nodeid}\t{time.perf_counter() - t:.3f}\t{d.seconds:.3f}\t{d.programs}\t"
                    f"{d.traces:.3f}\t{d.loads}\n")


_INITIAL_CACHE_CONFIG = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)


@pytest.fixture(autouse=True, scope="session")
def _cli_cache_directory(tmp_path_factory):
    """The command line's default persistent-cache directory is a temporary one during the tests.

    The CLI turns JAX's persistent compilation cache on for the whole process (``enable_compilation_cache``),
    and the CLI tests run it in-process (some from module-scoped fixtures): it must not fill the user's cache.
    """
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXSHADE_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "xla-cache"))
        yield


@pytest.fixture(autouse=True)
def _isolated_compilation_cache():
    """JAX's persistent-cache settings are back to the session's initial ones after every test.

    Otherwise every test after a CLI test would write its programs into the cache (and one float64
    gradient program crashed a whole run inside JAX's executable serialization).
    """
    yield
    now = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    if now != _INITIAL_CACHE_CONFIG:
        from jax.experimental.compilation_cache import compilation_cache as cc

        jax.config.update("jax_compilation_cache_dir", _INITIAL_CACHE_CONFIG[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", _INITIAL_CACHE_CONFIG[1])
        cc.reset_cache()


@pytest.fixture
def x64():
    """Enable float64 for one test and restore the previous setting afterwards."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        yield np.float64
    finally:
        jax.config.update("jax_enable_x64", old)


@pytest.fixture
def nan_checks():
    """``jax_debug_nans`` on for one test (restored afterwards).

    Under ``jit`` it checks every output of a compiled program -- images,
    losses and whole Jacobians -- and re-runs the program op by op to name the
    primitive if any is NaN.
    """
    old = jax.config.jax_debug_nans
    jax.config.update("jax_debug_nans", True)
    try:
        yield
    finally:
        jax.config.update("jax_debug_nans", old)


@pytest.fixture(params=["float32", "float64"])
def fdtype(request):
    """Parametrize a test over float32 and float64 (x64 enabled for the latter, then restored)."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param == "float64")
    try:
        yield np.dtype(request.param).type
    finally:
        jax.config.update("jax_enable_x64", old)


# comparison tolerances against the float64 reference: colors (absolute), depth (relative), barycentrics
TOL = {np.float64: dict(color=1e-5, depth=1e-9, bary=1e-8), np.float32: dict(color=1e-4, depth=1e-5, bary=2e-3)}
EDGE_TOL = 1e-4  # pixels: face ids are compared wherever the center is farther than this from any relevant edge
DEPTH_TIE_TOL = {np.float64: 1e-9, np.float32: 1e-5}  # relative depth gap below which the visible face is ambiguous


def current_float():
    return np.float64 if jax.config.jax_enable_x64 else np.float32


# ----------------------------------------------------------------------------- the small scene class


def _texture():
    return np.random.default_rng(1234).uniform(0, 1, (8, 8, 3))


def make_scene(verts, faces, *, eye, target, up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5), colors=None,
               uvs=None, light_pos=((2.0, 3.0, 4.0), (-3.0, 1.0, 2.0)),
               light_int=((1.0, 1.0, 1.0), (0.5, 0.25, 0.125)), ka=0.1, kd=(0.8, 0.7, 0.9), ks=0.5, n=10.0,
               ambient=(0.2, 0.25, 0.3), background=(1.0, 0.9, 0.8), dtype=None, seed=0) -> js.Scene:
    """A scene of the small class (padded shapes, see the module docstring)."""
    dtype = dtype or current_float()
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    V, F = len(verts), len(faces)
    assert V <= V_PAD and F <= F_PAD, (V, F)
    rng = np.random.default_rng(seed)
    if colors is None:
        colors = rng.uniform(0.2, 1.0, (V, 3))
    if uvs is None:
        uvs = rng.uniform(-0.5, 1.5, (V, 2))
    pv = np.zeros((V_PAD, 3))
    pv[:V] = verts
    pf = np.zeros((F_PAD, 3), np.int32)  # degenerate padding faces (0, 0, 0)
    pf[:F] = faces
    pc = np.full((V_PAD, 3), 0.5)
    pc[:V] = colors
    pu = np.zeros((V_PAD, 2))
    pu[:V] = uvs
    f = lambda x: np.asarray(x, dtype)  # noqa: E731
    mesh = js.Mesh(verts=f(pv), faces=pf, colors=f(pc), uvs=f(pu), texture=f(_texture()))
    cam = js.Camera(eye=f(eye), target=f(target), up=f(up), focal=f(focal), sensor=f(sensor), resolution=RES,
                    near=NEAR)
    lights = js.PointLights(positions=f(light_pos), intensities=f(light_int))
    mat = js.Material(ka=f(ka), kd=f(np.broadcast_to(kd, (3,))), ks=f(ks), n=f(n))
    return js.Scene(mesh=mesh, camera=cam, lights=lights, material=mat, ambient=f(np.broadcast_to(ambient, (3,))),
                    background=f(background))


def real_faces(scene):
    """Number of non-padding faces of a small-class scene."""
    faces = np.asarray(scene.mesh.faces)
    return int(np.max(np.nonzero(np.any(faces != 0, axis=1))[0])) + 1


def soup(seed, n=20, size=0.6, dtype=None):
    """Independent random triangles (many intersect)."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.8, 0.8, (n, 1, 3))
    verts = (c + rng.uniform(-size, size, (n, 3, 3))).reshape(-1, 3)
    faces = np.arange(3 * n).reshape(n, 3)
    return make_scene(verts, faces, eye=(0.3, 0.5, 4.0), target=(0.0, 0.0, 0.0), dtype=dtype, seed=seed)


def random_mesh(seed, V=20, F=24, dtype=None):
    """Random faces on shared vertices (shared edges, folds, intersections)."""
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-1, 1, (V, 3))
    faces = np.array([rng.choice(V, 3, replace=False) for _ in range(F)])
    return make_scene(verts, faces, eye=(-0.5, 1.0, 3.5), target=(0.1, 0.0, 0.0), up=(0.2, 1.0, 0.1), focal=1.5,
                      sensor=(1.6, 1.4), dtype=dtype, seed=seed)


def intersecting(dtype=None):
    """Three cyclically overlapping slats (painter's order fails) and two triangles piercing each other."""
    verts = [
        # cyclic overlap: each slat is above the next at one end and below it at the other
        (-1.0, -0.2, 0.3), (1.0, -0.05, -0.3), (1.0, 0.15, -0.3),
        (0.65, -0.9, 0.3), (-0.35, 0.85, -0.3), (-0.15, 0.95, -0.3),
        (-0.3, 0.9, 0.3), (-0.5, -0.9, -0.3), (-0.7, -0.85, -0.3),
        # piercing pair
        (-0.6, -0.5, 0.6), (0.6, -0.4, -0.5), (0.0, 0.6, 0.1),
        (-0.5, 0.3, -0.6), (0.5, 0.2, 0.7), (0.1, -0.7, 0.0),
    ]
    faces = [(0, 1, 2), (3, 4, 5), (6, 7, 8), (9, 10, 11), (12, 13, 14)]
    return make_scene(verts, faces, eye=(0.2, 0.3, 3.0), target=(0.0, 0.0, 0.0), focal=2.0, sensor=(2.0, 2.0),
                      dtype=dtype, seed=7)


def near_plane(dtype=None):
    """Triangles crossing the near plane (one / two vertices behind), behind it, and through the eye plane.

    The camera frame equals the world frame (eye at 0, looking along +z, y down).
    """
    verts = [
        (-0.5, -0.5, 1.0), (0.5, -0.4, 1.5), (0.1, 0.6, -1.0),  # one vertex behind
        (-0.6, 0.3, 2.0), (0.4, 0.5, -0.5), (0.2, -0.7, -2.0),  # two vertices behind
        (0.0, 0.0, -1.0), (1.0, 0.0, -1.0), (0.0, 1.0, -1.0),  # all behind
        (-3.0, 0.2, -0.5), (3.0, 0.1, -0.5), (0.0, -0.2, 3.0),  # wide, through the eye plane (would wrap)
        (-0.2, 0.1, 0.05), (0.4, 0.1, 0.8), (0.1, -0.4, 0.9),  # a vertex between the eye and near
        (-0.8, -0.8, 0.1), (0.9, -0.7, 0.1), (0.0, 0.9, 2.5),  # two vertices exactly on the near plane
        (0.7, 0.8, 0.3), (-0.8, 0.6, 0.3), (0.5, 0.3, -0.4),  # near crossing, small
    ]
    faces = [(3 * k, 3 * k + 1, 3 * k + 2) for k in range(len(verts) // 3)]
    return make_scene(verts, faces, eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, 1.0), up=(0.0, -1.0, 0.0), focal=1.0,
                      sensor=(2.0, 2.0), light_pos=((0.5, -1.0, -0.5), (-1.0, 0.5, 2.0)), dtype=dtype, seed=3)


def icosphere(subdivisions=1, radius=1.0):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def closed_outside(dtype=None):
    v, f = icosphere(1, 1.0)
    return make_scene(v, f, eye=(2.2, 1.5, 3.0), target=(0.0, 0.0, 0.0), focal=2.0, sensor=(1.6, 1.6), dtype=dtype,
                      seed=11)


def closed_inside(dtype=None):
    v, f = icosphere(1, 3.0)
    return make_scene(v, f, eye=(0.2, 0.1, 0.3), target=(1.0, 0.3, 0.2), focal=1.0, sensor=(2.5, 2.5),
                      light_pos=((0.0, 0.5, 0.0), (6.0, 4.0, 5.0)), dtype=dtype, seed=12)


def duplicate_tie(dtype=None):
    """Exact depth ties: the same triangle twice (own vertex copies, other colors); the lower index must win."""
    tri = np.array([(-0.8, -0.6, 0.0), (0.7, -0.5, 0.1), (0.0, 0.8, -0.2)])
    other = np.array([(-0.2, -0.9, 0.3), (0.9, 0.2, -0.4), (-0.6, 0.5, 0.2)])
    verts = np.concatenate([tri, other, tri, other])
    faces = [(0, 1, 2), (3, 4, 5), (6, 7, 8), (9, 10, 11)]
    colors = np.array([[1, 0, 0]] * 3 + [[0, 1, 0]] * 3 + [[0, 0, 1]] * 3 + [[1, 1, 0]] * 3, float)
    return make_scene(verts, faces, eye=(0.1, 0.2, 3.0), target=(0.0, 0.0, 0.0), colors=colors, dtype=dtype, seed=5)


# analytic scenes: the camera looks down -z at the plane z = 0 from z = 1 with focal 1 and a 32 x 32 sensor,
# so world (X, Y, 0) lands exactly on pixel (x, y) = (X + 16, 16 - Y).


def pixel_plane_camera():
    return dict(eye=(0.0, 0.0, 1.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=1.0,
                sensor=(float(RES[0]), float(RES[1])))


def grid(jitter=0.0, seed=0, dtype=None, step=4.0, start=-3.5, cells=10):
    """A watertight grid of triangles in the plane z = 0; vertices on pixel centers (unless jittered).

    Returns (scene, pixel-space vertex positions [V, 2]).
    """
    rng = np.random.default_rng(seed)
    g = start + step * np.arange(cells + 1)
    X, Y = np.meshgrid(g, g, indexing="xy")  # pixel coordinates
    pxy = np.stack([X, Y], -1).reshape(-1, 2)
    if jitter:
        interior = (pxy > start) & (pxy < g[-1])
        moved = pxy + rng.uniform(-jitter, jitter, pxy.shape)
        # snap to multiples of 1/4 pixel: exactly representable, many centers on edges
        moved = np.round(moved * 4) / 4
        pxy = np.where(interior.all(axis=1, keepdims=True), moved, pxy)
    idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    # alternate the diagonal direction so both diagonal orientations occur
    flip = (np.add.outer(np.arange(cells), np.arange(cells)) % 2).astype(bool)
    t1 = np.where(flip[..., None], np.stack([a, b, c], -1), np.stack([a, b, d], -1)).reshape(-1, 3)
    t2 = np.where(flip[..., None], np.stack([a, c, d], -1), np.stack([b, c, d], -1)).reshape(-1, 3)
    faces = np.concatenate([t1, t2])
    verts = np.stack([pxy[:, 0] - RES[1] / 2, RES[0] / 2 - pxy[:, 1], np.zeros(len(pxy))], -1)
    sc = make_scene(verts, faces, dtype=dtype, seed=seed, **pixel_plane_camera())
    return sc, pxy


def lambert_quad(dtype=None):
    """A large quad facing the camera, lit from 45 degrees by a far light; white, kd = 1, diffuse only."""
    s = 40.0
    verts = [(-s, -s, 0.0), (s, -s, 0.0), (s, s, 0.0), (-s, s, 0.0)]
    faces = [(0, 1, 2), (0, 2, 3)]
    far = 1e7
    light = (far * np.sin(np.pi / 4), 0.0, far * np.cos(np.pi / 4))
    return make_scene(verts, faces, colors=np.ones((4, 3)), light_pos=(light, (0.0, 0.0, -1e7)),
                      light_int=((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), ka=0.0, kd=1.0, ks=0.0, dtype=dtype,
                      **pixel_plane_camera())


def lit_sphere(dtype=None):
    """An icosphere lit head-on by a light at the eye, seen along the axis through its center."""
    v, f = icosphere(2, 1.0)
    eye = (0.0, 0.0, 4.0)
    return make_scene(v, f, eye=eye, target=(0.0, 0.0, 0.0), focal=2.0, sensor=(1.5, 1.5),
                      colors=np.ones((len(v), 3)), light_pos=(eye, (0.0, 0.0, -50.0)),
                      light_int=((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)), ka=0.0, kd=0.9, ks=0.0, dtype=dtype, seed=2)


SMALL_SCENES = {
    "soup0": lambda dt: soup(0, dtype=dt),
    "soup1": lambda dt: soup(1, dtype=dt),
    "soup2": lambda dt: soup(2, n=40, size=0.3, dtype=dt),
    "mesh0": lambda dt: random_mesh(0, dtype=dt),
    "mesh1": lambda dt: random_mesh(1, dtype=dt),
    "intersecting": intersecting,
    "near_plane": near_plane,
    "closed_outside": closed_outside,
    "closed_inside": closed_inside,
    "duplicate_tie": duplicate_tie,
    "grid": lambda dt: grid(dtype=dt)[0],
    "grid_jitter": lambda dt: grid(jitter=1.6, seed=4, dtype=dt)[0],
    "lambert": lambert_quad,
    "sphere": lit_sphere,
}


@functools.lru_cache(maxsize=None)
def small_plan(dtype) -> js.RasterPlan:
    """One raster plan covering every small-class scene (per dtype): one compile per shader/terms."""
    plan = None
    for build in SMALL_SCENES.values():
        sc = build(dtype)
        p = js.plan_raster(sc.mesh, sc.camera, headroom=1.25, cull_backfaces=False)  # one plan serves all
        plan = p if plan is None else plan.union(p)
    return plan


def render_small(scene, shader="phong", terms="combined", **kw):
    """render_with_fragments with the shared small-class plan; returns NumPy (image, face_id, bary, depth)."""
    plan = small_plan(np.dtype(scene.mesh.verts.dtype).type)
    img, fr = js.render_with_fragments(scene, shader=shader, terms=terms, plan=plan, **kw)
    return np.asarray(img), np.asarray(fr.face_id), np.asarray(fr.bary), np.asarray(fr.depth)

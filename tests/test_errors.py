"""Bad input gets a clear error naming the problem, before any work.

Every test asserts the exception type and that the message names the input
(``Mesh.faces``, ``Camera.resolution``, ...). The ``no_work`` fixture replaces
the rasterization / rendering entry points by a function that fails the test,
so an error that is only noticed after work started (or never) cannot pass.
"""
from __future__ import annotations

import dataclasses
import importlib
import re

import jax
import numpy as np
import pytest

import jaxshade as js
from jaxshade import OptionError, SceneError


class WorkStarted(AssertionError):
    pass


@pytest.fixture
def no_work(monkeypatch):
    """Make any rasterization, planning or rendering work fail the test."""
    def boom(*args, **kwargs):
        raise WorkStarted("rendering work started before the bad input was reported")

    patched = 0
    for modname, names in (("jaxshade.render", ("_render_hard_jit", "_render_soft_jit", "plan_raster")),
                           ("jaxshade.raster.hard", ("_rasterize_jit", "plan_raster", "_count"))):
        mod = importlib.import_module(modname)
        for n in names:
            if hasattr(mod, n):
                monkeypatch.setattr(mod, n, boom)
                patched += 1
    assert patched >= 3, "the render entry points moved: update the no_work fixture"
    return boom


def scene(**changes):
    """A valid one-triangle scene (16 x 16) with uvs and a texture."""
    mesh = js.Mesh(verts=np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]]), faces=[[0, 1, 2]],
                   colors=np.full((3, 3), 0.5), uvs=np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 1.0]]),
                   texture=np.full((4, 4, 3), 0.5))
    cam = js.Camera(eye=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=1.0, sensor=(1.0, 1.0),
                    resolution=(16, 16))
    lights = js.PointLights(positions=[[1.0, 2.0, 3.0]], intensities=[[1.0, 1.0, 1.0]])
    sc = js.Scene(mesh=mesh, camera=cam, lights=lights, material=js.Material(), ambient=0.2, background=(1, 1, 1))
    return sc.replace(**changes) if changes else sc


def mesh_with(**changes):
    return dataclasses.replace(scene().mesh, **changes)


def camera_with(**changes):
    return dataclasses.replace(scene().camera, **changes)


def unchecked(obj, **leaves):
    """The pytree ``obj`` with some leaves replaced *without* running its constructor checks.

    This is what a transformation (tree_map, vmap outputs, device_put) produces; ``render`` must
    still catch bad values before any work.
    """
    new = jax.tree_util.tree_map(lambda x: x, obj)  # unflattening bypasses __post_init__
    for k, v in leaves.items():
        object.__setattr__(new, k, v)
    return new


def raises(exc, *names):
    """pytest.raises for ``exc`` whose message contains every string in ``names`` (literally)."""
    return pytest.raises(exc, match="(?s)" + "".join(f"(?=.*{re.escape(n)})" for n in names))


def test_no_work_fixture_intercepts_a_valid_render(no_work):
    with pytest.raises(WorkStarted):
        js.render(scene())
    with pytest.raises(WorkStarted):
        js.rasterize(scene().mesh, scene().camera)


# ----------------------------------------------------------------------------- triangle indices


@pytest.mark.parametrize("bad", (-1, -7, 3, 4, 1000))
def test_face_index_out_of_range(bad, no_work):
    faces = np.array([[0, 1, 2], [0, 2, 1]])
    faces[1, 2] = bad
    with raises(SceneError, "Mesh.faces", str(bad), "out of range"):
        mesh_with(faces=faces)
    # a mesh that skipped its constructor (e.g. rebuilt by a transformation) is caught by render
    m = unchecked(scene().mesh, faces=np.asarray(faces, np.int32))
    with raises(SceneError, "Mesh.faces", str(bad), "out of range"):
        js.render(scene(mesh=m))
    with raises(SceneError, "Mesh.faces", str(bad)):
        js.validate_scene(scene(mesh=m))


def test_face_index_beyond_int32_does_not_wrap(no_work):
    """2**32 + 1 would wrap to 1 (a valid index) in the int32 cast."""
    for faces in (np.array([[0, 1, 2 ** 32 + 1]], np.int64), np.array([[0.0, 1.0, 2.0 ** 32 + 1]])):
        with raises(SceneError, "Mesh.faces", "int32"):
            mesh_with(faces=faces)


def test_face_uv_index_out_of_range(no_work):
    with raises(SceneError, "Mesh.face_uvs", "3", "out of range"):
        mesh_with(face_uvs=[[0, 1, 3]])
    m = unchecked(scene().mesh, face_uvs=np.array([[0, 1, 3]], np.int32))
    with raises(SceneError, "Mesh.face_uvs", "out of range"):
        js.render(scene(mesh=m), shader="texture")


@pytest.mark.parametrize("faces", (np.zeros((2, 4), int), np.zeros((2, 2), int), np.zeros((3,), int),
                                   np.zeros((1, 2, 4), int)), ids=("quads", "edges", "flat", "3d-quads"))
def test_non_triangular_faces(faces, no_work):
    with raises(SceneError, "Mesh.faces", "[F, 3]", str(tuple(faces.shape))):
        mesh_with(faces=faces)


# ----------------------------------------------------------------------------- NaN / Inf


def _bad_value_cases():
    nan, inf = np.nan, np.inf
    v = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    vn = v.copy()
    vn[1, 2] = nan
    vi = v.copy()
    vi[2, 0] = -inf
    return {
        "verts-nan": ("Mesh.verts", lambda: scene(mesh=mesh_with(verts=vn))),
        "verts-inf": ("Mesh.verts", lambda: scene(mesh=mesh_with(verts=vi))),
        "colors-nan": ("Mesh.colors", lambda: scene(mesh=mesh_with(colors=np.full((3, 3), nan)))),
        "uv-texture-inf": ("Mesh.texture", lambda: scene(mesh=mesh_with(texture=np.full((4, 4, 3), inf)))),
        "light-pos-nan": ("PointLights.positions",
                          lambda: scene(lights=js.PointLights(positions=[[nan, 0, 1.0]], intensities=[[1.0] * 3]))),
        "light-pos-inf": ("PointLights.positions",
                          lambda: scene(lights=js.PointLights(positions=[[0, inf, 1.0]], intensities=[[1.0] * 3]))),
        "light-int-nan": ("PointLights.intensities",
                          lambda: scene(lights=js.PointLights(positions=[[0, 0, 1.0]], intensities=[[1.0, nan, 1]]))),
        "ka-nan": ("Material.ka", lambda: scene(material=js.Material(ka=nan))),
        "kd-rgb-nan": ("Material.kd", lambda: scene(material=js.Material(kd=(0.5, nan, 0.5)))),
        "ks-inf": ("Material.ks", lambda: scene(material=js.Material(ks=inf))),
        "n-nan": ("Material.n", lambda: scene(material=js.Material(n=nan))),
        "ambient-nan": ("Scene.ambient", lambda: scene(ambient=nan)),
        "background-inf": ("Scene.background", lambda: scene(background=(1.0, inf, 1.0))),
        "eye-nan": ("Camera.eye", lambda: scene(camera=camera_with(eye=(nan, 0.0, 3.0)))),
        "target-inf": ("Camera.target", lambda: scene(camera=camera_with(target=(0.0, inf, 0.0)))),
        "up-nan": ("Camera.up", lambda: scene(camera=camera_with(up=(0.0, nan, 0.0)))),
        "focal-inf": ("Camera.focal", lambda: scene(camera=camera_with(focal=inf))),
        "sensor-nan": ("Camera.sensor", lambda: scene(camera=camera_with(sensor=(1.0, nan)))),
    }


BAD_VALUES = _bad_value_cases()


@pytest.mark.parametrize("case", tuple(BAD_VALUES))
def test_nan_or_inf_is_reported(case, no_work):
    name, build = BAD_VALUES[case]
    sc = build()  # constructors accept the values (they may be traced); render must refuse them
    with raises(SceneError, name, "NaN or Inf"):
        js.render(sc, shader="texture" if "texture" in case else "phong")
    with raises(SceneError, name):
        js.validate_scene(sc)


# ----------------------------------------------------------------------------- shapes and dtypes


SHAPE_CASES = {
    "verts-V2": ("Mesh.verts", "[V, 3]", lambda: mesh_with(verts=np.zeros((3, 2)))),
    "verts-1d": ("Mesh.verts", "[V, 3]", lambda: mesh_with(verts=np.zeros(9))),
    "colors": ("Mesh.colors", "[V, 3]", lambda: mesh_with(colors=np.zeros((2, 3)))),
    "uvs-T3": ("Mesh.uvs", "[T, 2]", lambda: mesh_with(uvs=np.zeros((3, 3)))),
    "face-uvs-shape": ("Mesh.face_uvs", "shape", lambda: mesh_with(face_uvs=[[0, 1, 2], [0, 1, 2]])),
    "texture-2d": ("Mesh.texture", "[h, w, 3]", lambda: mesh_with(texture=np.zeros((4, 4)))),
    "light-pos": ("PointLights.positions", "[L, 3]",
                  lambda: js.PointLights(positions=np.zeros((2, 2)), intensities=np.ones((2, 3)))),
    "light-int": ("PointLights.intensities", "[L, 3]",
                  lambda: js.PointLights(positions=np.zeros((2, 3)), intensities=np.ones((3, 3)))),
    "eye": ("Camera.eye", "[3]", lambda: camera_with(eye=(0.0, 3.0))),
    "focal": ("Camera.focal", "scalar", lambda: camera_with(focal=(1.0, 2.0))),
    "sensor": ("Camera.sensor", "(H, W)", lambda: camera_with(sensor=(1.0, 2.0, 3.0))),
    "shininess": ("Material.n", "scalar", lambda: js.Material(n=(1.0, 2.0, 3.0))),
    "kd": ("Material.kd", "RGB", lambda: js.Material(kd=(0.5, 0.5))),
    "background": ("Scene.background", "[3]", lambda: scene(background=(1.0, 1.0))),
    "scene-mesh-type": ("Scene.mesh", "jaxshade.Mesh", lambda: scene(mesh="cat.obj")),
    "scene-material-type": ("Scene.material", "jaxshade.Material", lambda: scene(material={"ka": 0.1})),
}


@pytest.mark.parametrize("case", tuple(SHAPE_CASES))
def test_wrong_shape_or_type(case, no_work):
    name, what, build = SHAPE_CASES[case]
    with raises(SceneError, name, what):
        build()


DTYPE_CASES = {
    "faces-fractional": ("Mesh.faces", "integer", lambda: mesh_with(faces=np.array([[0, 1, 1.5]]))),
    "faces-nan": ("Mesh.faces", "integer", lambda: mesh_with(faces=np.array([[0, 1, np.nan]]))),
    "faces-strings": ("Mesh.faces", "integer", lambda: mesh_with(faces=np.array([["0", "1", "2"]]))),
    "faces-bool": ("Mesh.faces", "integer", lambda: mesh_with(faces=np.ones((1, 3), bool))),
    "verts-strings": ("Mesh.verts", "numeric", lambda: mesh_with(verts=np.array([["a", "b", "c"]] * 3))),
    "verts-string-list": ("Mesh.verts", "numeric", lambda: mesh_with(verts=[["0", "0", "1"]] * 3)),
    "verts-bool": ("Mesh.verts", "numeric", lambda: mesh_with(verts=np.ones((3, 3), bool))),
    "verts-complex": ("Mesh.verts", "numeric", lambda: mesh_with(verts=np.ones((3, 3), complex))),
    "eye-string": ("Camera.eye", "numeric", lambda: camera_with(eye="origin")),
    "ka-string": ("Material.ka", "numeric", lambda: js.Material(ka="shiny")),
}


@pytest.mark.parametrize("case", tuple(DTYPE_CASES))
def test_wrong_dtype(case, no_work):
    name, what, build = DTYPE_CASES[case]
    with raises(SceneError, name, what):
        build()


def test_integral_float_faces_are_accepted():
    m = mesh_with(faces=np.array([[0.0, 1.0, 2.0]]))
    assert m.faces.dtype == np.int32 and np.array_equal(np.asarray(m.faces), [[0, 1, 2]])


@pytest.mark.parametrize("res", ((0, 16), (16, 0), (0, 0), (-4, 16), (16.5, 16), (16,), "16x16", None))
def test_bad_resolution(res, no_work):
    with raises(SceneError, "Camera.resolution", repr(res)):
        camera_with(resolution=res)


@pytest.mark.parametrize("near", (0.0, -1.0, np.inf, np.nan))
def test_bad_near_plane(near):
    with raises(SceneError, "Camera.near"):
        camera_with(near=near)


# ----------------------------------------------------------------------------- options


@pytest.mark.parametrize("shader", ("lambert", "Phong", "", None))
def test_unknown_shader(shader, no_work):
    with raises(OptionError, "shader", repr(shader)):
        js.render(scene(), shader=shader)


@pytest.mark.parametrize("terms", ("Combined", "Diffusion", "all", ("diffuse", "glossy"), (), ["ambient", 3]),
                         ids=repr)
def test_unknown_terms(terms, no_work):
    with raises(OptionError, "terms"):
        js.render(scene(), terms=terms)
    bad = [t for t in (terms if isinstance(terms, (tuple, list)) else (terms,))
           if t not in ("ambient", "diffuse", "specular")]
    if bad:
        with raises(OptionError, repr(bad[0])):
            js.render(scene(), terms=terms)


def test_unknown_coverage_and_plan(no_work):
    with raises(OptionError, "coverage", "'fuzzy'"):
        js.render(scene(), coverage="fuzzy")
    with raises(OptionError, "plan", "RasterPlan"):
        js.render(scene(), plan="auto")
    with raises(OptionError, "jaxshade.Scene", "Mesh"):
        js.render(scene().mesh)
    with raises(OptionError, "check_capacity", "'no'"):
        js.render(scene(), check_capacity="no")
    with raises(OptionError, "check_capacity", "None"):
        js.rasterize(scene().mesh, scene().camera, check_capacity=None)


def test_texture_shader_needs_a_texture(no_work):
    sc = scene(mesh=js.Mesh(verts=scene().mesh.verts, faces=scene().mesh.faces))
    with raises(SceneError, "texture", "uvs"):
        js.render(sc, shader="texture")


# ----------------------------------------------------------------------------- mesh files


@pytest.mark.parametrize("ext", ("obj", "ply", "glb", "off", "stl"))
def test_load_mesh_garbage_bytes(ext, tmp_path):
    path = tmp_path / f"garbage.{ext}"
    path.write_bytes(np.random.default_rng(0).bytes(512))
    with raises(SceneError, str(path)):
        js.load_mesh(path)


def test_load_mesh_garbage_text(tmp_path):
    path = tmp_path / "notes.obj"
    path.write_text("this is not a mesh\nf 1 2\n")
    with raises(SceneError, str(path)):
        js.load_mesh(path)


def test_load_mesh_missing_path(tmp_path):
    path = tmp_path / "nowhere" / "cat.obj"
    with raises(SceneError, str(path), "not found"):
        js.load_mesh(path)
    with raises(SceneError, str(tmp_path)):
        js.load_mesh(tmp_path)  # a directory


def test_load_mesh_unknown_format(tmp_path):
    path = tmp_path / "mesh.xyz123"
    path.write_bytes(b"v 0 0 0\n")
    with raises(SceneError, str(path)):
        js.load_mesh(path)


# ----------------------------------------------------------------------------- camera geometry and material


def test_eye_equals_target(no_work):
    with raises(SceneError, "Camera.eye", "Camera.target"):
        js.render(scene(camera=camera_with(eye=(0.5, 0.5, 0.5), target=(0.5, 0.5, 0.5))))


@pytest.mark.parametrize("up", ((0.0, 0.0, -1.0), (0.0, 0.0, 2.5), (0.0, 0.0, 0.0)))
def test_up_parallel_to_the_view_direction(up, no_work):
    with raises(SceneError, "Camera.up", "parallel"):
        js.render(scene(camera=camera_with(up=up)))


@pytest.mark.parametrize("n", (-2.0, -1e-9, 0.0))
def test_non_positive_shininess(n, no_work):
    with raises(SceneError, "Material.n"):
        js.render(scene(material=js.Material(n=n)))


@pytest.mark.parametrize("field", ("ka", "kd", "ks"))
def test_negative_reflection_coefficients(field, no_work):
    with raises(SceneError, f"Material.{field}", "non-negative"):
        js.render(scene(material=js.Material(**{field: -0.1})))


def test_bad_camera_intrinsics_and_lights(no_work):
    with raises(SceneError, "Camera.focal", "positive"):
        js.render(scene(camera=camera_with(focal=0.0)))
    with raises(SceneError, "Camera.sensor", "positive"):
        js.render(scene(camera=camera_with(sensor=(1.0, -1.0))))
    with raises(SceneError, "PointLights.intensities", "non-negative"):
        js.render(scene(lights=js.PointLights(positions=[[0, 0, 1.0]], intensities=[[1.0, -1.0, 1.0]])))


def test_a_fit_near_the_memory_mapping_limit_is_a_named_error(monkeypatch):
    """Each compiled XLA:CPU program keeps its memory mappings; past Linux's vm.max_map_count XLA fails inside
    its compiler and the process dies. A fit that would cross the limit says so before compiling, and what
    to do."""
    import fitting
    from fitting import problems
    from jaxshade import _jit

    m = _jit.memory_mappings()
    if m is not None:  # Linux: the real numbers are plausible
        assert 0 < m[0] < m[1]
    monkeypatch.setattr(_jit, "memory_mappings", lambda: (60000, 65530))
    pb = problems.make_problem(0, family="icosphere", resolution=(16, 16), views=1, num_lights=1)
    for free in (("kd",), ("camera",)):
        with pytest.raises(js.CompileLimitError, match=r"vm\.max_map_count.*fresh process"):
            fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, free=free)

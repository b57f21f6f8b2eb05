"""The public surface: exported names, ``.replace``, the stage signature convention, no import cycles, and the
README's and notebooks' imports and code."""
from __future__ import annotations

import ast
import importlib
import inspect
import json
import os
import re

import jax
import numpy as np
import pytest

import fitting
import jaxshade as js

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _readme() -> str:
    with open(os.path.join(ROOT, "README.md")) as f:
        return f.read()


def _notebook_code() -> dict:
    out = {}
    folder = os.path.join(ROOT, "notebooks")
    for name in sorted(os.listdir(folder)):
        if name.endswith(".ipynb"):
            with open(os.path.join(folder, name)) as f:
                cells = json.load(f)["cells"]
            out[name] = "\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "code")
    return out


def _docs() -> dict:
    """{path: text} of README.md and the documentation pages in docs/."""
    out = {"README.md": _readme()}
    for name in sorted(os.listdir(os.path.join(ROOT, "docs"))):
        if name.endswith(".md"):
            with open(os.path.join(ROOT, "docs", name)) as f:
                out[os.path.join("docs", name)] = f.read()
    return out


def _python_blocks(markdown: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", markdown, flags=re.S)


def _resolve(dotted: str):
    """The object a dotted name refers to, importing modules as needed (AttributeError / ImportError if none)."""
    parts = dotted.split(".")
    obj = importlib.import_module(parts[0])
    for i, p in enumerate(parts[1:], 1):
        if not hasattr(obj, p):
            obj = importlib.import_module(".".join(parts[: i + 1]))
        else:
            obj = getattr(obj, p)
    return obj


@pytest.mark.parametrize("module", [js, fitting])
def test_every_exported_name_exists(module):
    assert len(set(module.__all__)) == len(module.__all__)
    missing = [n for n in module.__all__ if not hasattr(module, n)]
    assert not missing, missing


def test_names_users_need_are_exported():
    for name in ("batch_plan", "cast_scene", "WINDOW_SIZES", "shade_points", "interpolate", "render_cameras",
                 "render_cameras_numpy", "render_scenes_numpy", "data_path", "Soft", "composite_soft"):
        assert name in js.__all__, name


def test_readme_and_notebook_names_resolve():
    """Every import and every ``js.X`` / ``jaxshade.X`` / ``fitting.X`` in the README's python blocks and the
    notebooks' code refers to something that exists."""
    sources = {**{path: "\n".join(_python_blocks(text)) for path, text in _docs().items()}, **_notebook_code()}
    checked = 0
    for where, code in sources.items():
        tree = ast.parse("\n".join(line for line in code.splitlines() if not line.lstrip().startswith(("%", "!"))))
        aliases = {"js": "jaxshade", "jaxshade": "jaxshade", "fitting": "fitting"}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    _resolve(a.name)
                    checked += 1
            elif isinstance(node, ast.ImportFrom) and node.module.split(".")[0] in ("jaxshade", "fitting"):
                for a in node.names:
                    _resolve(f"{node.module}.{a.name}")
                    checked += 1
            elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
                try:
                    _resolve(f"{aliases[node.value.id]}.{node.attr}")
                except (AttributeError, ImportError) as e:
                    raise AssertionError(f"{where}: {node.value.id}.{node.attr} does not exist ({e})") from None
                checked += 1
    assert checked > 30, checked


def test_replace_on_every_pytree_type():
    mesh = js.Mesh(verts=np.eye(3, dtype=np.float32), faces=[[0, 1, 2]])
    cam = js.Camera(eye=(0.0, 0, 3), target=(0.0, 0, 0), up=(0.0, 1, 0), focal=1.0, sensor=(1.0, 1.0),
                    resolution=(4, 4))
    lights = js.PointLights(positions=[[0.0, 0, 5]], intensities=1.0)
    scene = js.Scene(mesh=mesh, camera=cam, lights=lights)
    objs = [mesh, cam, lights, js.Material(), scene, js.Soft()]
    for obj in objs:
        assert callable(obj.replace), type(obj).__name__
    assert mesh.replace(texture_wrap="clamp").texture_wrap == "clamp"
    assert cam.replace(resolution=(8, 6)).resolution == (8, 6)
    assert float(js.Material().replace(kd=0.3).kd) == pytest.approx(0.3)
    assert scene.replace(ambient=0.5).mesh is mesh
    with pytest.raises(js.SceneError, match="Camera.focal must be a scalar"):  # the constructor's checks run
        cam.replace(focal=[1.0, 2.0])
    with pytest.raises(TypeError):
        lights.replace(colour=1.0)
    frags = js.Fragments(face_id=np.zeros((2, 2), np.int32), bary=np.zeros((2, 2, 3)), depth=np.zeros((2, 2)),
                         dropped=np.zeros((), np.int32))
    assert frags.replace(dropped=3).dropped == 3
    assert js.Scene.replace is js.Mesh.replace is js.Soft.replace  # one implementation (jaxshade._pytree)


HARD_STAGES = ("rasterize", "plan_raster", "interpolate", "shade", "shade_points", "light_factors", "sample_bilinear",
               "composite", "render", "render_with_fragments", "world_to_camera", "project", "to_pixels", "look_at",
               "load_mesh", "vertex_normals", "face_normals")


@pytest.mark.parametrize("name", HARD_STAGES)
def test_stage_signature_convention(name):
    """Required arguments (arrays, scene objects) positional; everything with a default keyword-only."""
    for p in inspect.signature(getattr(js, name)).parameters.values():
        if p.default is inspect.Parameter.empty:
            assert p.kind is p.POSITIONAL_OR_KEYWORD, (name, p.name)
        else:
            assert p.kind is p.KEYWORD_ONLY, (name, p.name)


def _module_graph(*packages) -> dict:
    """Intra-project imports (top-level and inside functions) of every module, from the source."""
    graph = {}
    for pkg in packages:
        for folder, _, files in os.walk(os.path.join(ROOT, pkg)):
            for f in files:
                if not f.endswith(".py"):
                    continue
                path = os.path.join(folder, f)
                mod = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".").removesuffix(".__init__")
                parts = mod.split(".") if f != "__init__.py" else mod.split(".") + ["__init__"]
                deps = set()
                with open(path) as fh:
                    tree = ast.parse(fh.read())
                for node in ast.walk(tree):
                    if isinstance(node, ast.ImportFrom):
                        base = parts[: len(parts) - node.level] if node.level else []
                        name = ".".join(base + ([node.module] if node.module else []))
                        deps.add(name)
                        deps.update(f"{name}.{a.name}" for a in node.names)
                    elif isinstance(node, ast.Import):
                        deps.update(a.name for a in node.names)
                graph[mod] = deps
    # only modules; importing a parent package is not an edge (Python imports it first anyway)
    return {m: {d for d in ds if d in graph and d != m and not m.startswith(d + ".")} for m, ds in graph.items()}


def test_no_import_cycles():
    graph = _module_graph("jaxshade", "fitting")
    assert "jaxshade.raster.common" in graph["jaxshade.raster.soft"]
    state: dict = {}

    def visit(m, path):
        state[m] = "open"
        for d in sorted(graph[m]):
            if state.get(d) == "open":
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(d):] + [d]))
            if d not in state:
                visit(d, path + [d])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_documentation_links_resolve():
    """Every relative link and image of README.md and docs/*.md points at a file or folder of the repository."""
    checked = 0
    for path, text in _docs().items():
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
            if "://" in target:
                continue
            full = os.path.normpath(os.path.join(ROOT, os.path.dirname(path), target))
            assert os.path.exists(full), f"{path}: link to {target} points at nothing"
            checked += 1
    assert checked > 20


def test_readme_is_a_front_door():
    """The README stays short (measurement logs and design notes live in docs/)."""
    assert len(_readme().splitlines()) <= 220


@pytest.mark.slow
def test_readme_snippet_runs():
    """The README's first python block, at 24 x 24 pixels."""
    code = _python_blocks(_readme())[0]
    assert "resolution=(512, 512)" in code
    ns: dict = {}
    exec(compile(code.replace("(512, 512)", "(24, 24)"), "README.md", "exec"), ns)
    assert ns["image"].shape == (24, 24, 3) and ns["soft"].shape == (24, 24, 3)
    grads = jax.tree_util.tree_leaves(ns["grad"])
    assert grads and all(np.all(np.isfinite(np.asarray(g))) for g in grads)


@pytest.mark.slow
def test_readme_fit_examples_run(capsys):
    """The README's fit examples, as written (material and lights; a camera), with the results they claim:
    every parameter recovered with the verdict converged, and the eye back to within 1e-5 of its distance
    (3.6e-7 measured)."""
    render, appearance, camera = _python_blocks(_readme())
    ns: dict = {}
    exec(compile(render.replace("(512, 512)", "(24, 24)"), "README.md", "exec"), ns)
    exec(compile(appearance, "README.md", "exec"), ns)
    rep = ns["res"].report
    assert rep.verdict.converged and max(e.rel_error for e in rep.estimates) < 1e-5
    exec(compile(camera, "README.md", "exec"), ns)
    assert ns["res"].camera_errors(ns["cam"])[0] < 1e-5
    assert "camera[0].rotation.x" in capsys.readouterr().out

"""The counting pass on the host (jaxshade/raster/hostplan.py): an upper bound of the compiled pass's counts,
window_sizes="fewest", and an eager first render that compiles one program.

The compiled pass (``jaxshade.raster.hard._count``) is the exact reference: the host counts must be at least
its counts for every window size, on views built so that box sides sit on (or within float32 rounding of)
pixel-center thresholds, where a float64 count without the error bound counts fewer windows than the device
needs (checked too, so that the bound is shown to matter).
"""
from __future__ import annotations

import json
import re

import batchutil as U
import numpy as np
import pytest
from conftest import closed_outside, grid, icosphere, near_plane, random_mesh, soup

import jaxshade as js
from jaxshade.raster import hostplan
from jaxshade.raster.binning import ALL_SIZES
from jaxshade.raster.common import concrete
from jaxshade.raster.hard import _count, _rasterize_jit


def threshold_grid(step: int, jitter: float, seed: int = 0, N: int = 64):
    """A plane of (step x step)-pixel cells whose vertices project onto pixel centers (box sides exactly on
    the thresholds of the pixel box), optionally moved by ``jitter`` pixels (within float32 rounding)."""
    rng = np.random.default_rng(seed)
    xs = (np.arange(0, N + 1, step) + 0.5 - N / 2) / N
    X, Y = np.meshgrid(xs, xs)
    verts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    verts[:, :2] += jitter * rng.standard_normal((len(verts), 2)) / N
    n = len(xs)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = js.Mesh(verts=verts.astype(np.float32), faces=faces.astype(np.int32))
    cam = js.Camera(eye=np.float32([0, 0, -1]), target=np.zeros(3, np.float32), up=np.float32([0, 1, 0]),
                    focal=np.float32(1), sensor=(np.float32(1), np.float32(1)), resolution=(N, N))
    return mesh, cam


def _host(mesh, cam, margin=0.0, cull=False, window_sizes="all"):
    v = concrete((mesh.verts, mesh.faces, cam))
    return hostplan.host_counts(v[0], v[1], v[2], margin, cull, mesh.verts.dtype, window_sizes)


def _exact(mesh, cam, margin=0.0, cull=False):
    counts, clip, drawn = _count(mesh.verts, mesh.faces, cam, float(margin), cull)
    return np.asarray(counts), bool(clip), int(drawn)


def _views():
    """(name, mesh, camera, margin, cull): the threshold grids, small-class scenes, spheres from many sides."""
    for step in (1, 2, 5, 8, 13):
        for jitter in (0.0, 1e-7, 3e-7):
            yield (f"grid{step}/{jitter}", *threshold_grid(step, jitter), 0.0, False)
    for name, sc in (("soup", soup(3)), ("random_mesh", random_mesh(4)), ("closed", closed_outside()),
                     ("grid", grid(jitter=1.0, seed=2)[0])):
        for margin, cull in ((0.0, False), (0.0, True), (1.5, False)):
            yield f"{name}/{margin}/{cull}", sc.mesh, sc.camera, margin, cull
    v, f = icosphere(3)
    mesh = js.Mesh(verts=np.float32(v), faces=np.int32(f))
    rng = np.random.default_rng(7)
    for k in range(8):
        d = rng.normal(size=3)
        eye = np.float32(d / np.linalg.norm(d) * rng.uniform(1.6, 6.0))
        cam = js.Camera(eye=eye, target=np.float32(rng.uniform(-0.3, 0.3, 3)), up=np.float32([0, 1, 0]), focal=1.0,
                        sensor=(1.0, 1.0), resolution=(int(rng.integers(40, 200)), int(rng.integers(40, 200))))
        yield f"sphere{k}", mesh, cam, 0.0, bool(k % 2)


VIEWS = list(_views())


@pytest.mark.parametrize("view", VIEWS, ids=[v[0] for v in VIEWS])
def test_host_count_bounds_the_compiled_count(view):
    """Every size's window count and the drawn-triangle count are at least the compiled pass's; the host
    count declines (None) only where a face may cross the near plane."""
    _, mesh, cam, margin, cull = view
    counts, clip, drawn = _exact(mesh, cam, margin, cull)
    host = _host(mesh, cam, margin, cull)
    assert host is not None and not clip
    assert np.all(host[0] >= counts), (host[0], counts)
    assert host[1] >= drawn and host[2] == ALL_SIZES


GENERIC = [v for v in VIEWS if not re.fullmatch(r"grid\d+/.*", v[0])]  # all but the threshold grids


@pytest.mark.parametrize("view", GENERIC, ids=[v[0] for v in GENERIC])
def test_host_count_is_tight_on_generic_views(view):
    """The rounding bound costs little where vertices do not sit on pixel-center thresholds: no size gets more
    than 2% of the device's windows (all sizes together) plus 8 extra (measured: at most 16 extra of 4913, on a
    sphere). On the threshold grids, built so that every box is ambiguous, it is up to 10x a small count."""
    _, mesh, cam, margin, cull = view
    counts, _, drawn = _exact(mesh, cam, margin, cull)
    host = np.asarray(_host(mesh, cam, margin, cull)[0])
    assert np.all(host - counts <= 0.02 * counts.sum() + 8), (host, counts)
    assert _host(mesh, cam, margin, cull)[1] <= 1.02 * drawn + 8


def test_the_error_bound_matters(monkeypatch):
    """Without the rounding bound (a plain float64 count) some threshold grid gets fewer windows of a size
    than the device needs: the bound is what makes the host count safe."""
    monkeypatch.setattr(hostplan, "ULPS", 0)
    short = [name for name, mesh, cam, margin, cull in VIEWS[:15]
             if np.any(_host(mesh, cam, margin, cull)[0] < _exact(mesh, cam, margin, cull)[0])]
    assert short, "a plain float64 count matched the device on every threshold grid"


@pytest.mark.parametrize("view", VIEWS[::3], ids=[v[0] for v in VIEWS[::3]])
def test_plans_from_host_counts_render_exactly(view):
    """Plans of every size and of the fewest sizes drop nothing and give the image of the dense path."""
    _, mesh, cam, margin, cull = view
    dense = _rasterize_jit(mesh.verts, mesh.faces, cam, None, cull)
    for sizes in ("all", "fewest"):
        plan = js.plan_raster(mesh, cam, cull_backfaces=cull, window_sizes=sizes)
        frags = js.rasterize(mesh, cam, plan=plan, cull_backfaces=cull)
        assert int(frags.dropped) == 0, sizes
        np.testing.assert_array_equal(np.asarray(frags.face_id), np.asarray(dense.face_id))


def _shifted_views():
    """Views whose principal point is off-center: threshold grids moved by whole pixels (their box sides stay on
    the thresholds) and by half a pixel, a random mesh and a sphere moved by fractions of a pixel."""
    grids = [v for v in VIEWS if v[0] in ("grid1/0.0", "grid5/1e-07", "grid8/3e-07")]
    for (name, mesh, cam, margin, cull), shift in zip(grids, ((3, -5), (0.5, 0.5), (-7, 2))):
        W = float(cam.sensor[1]) / cam.resolution[1]  # sensor units per pixel (square pixels)
        yield f"{name}+{shift}", mesh, cam.replace(principal=np.float32(shift) * np.float32(W)), margin, cull
    for name in ("random_mesh/0.0/True", "sphere1", "sphere2"):
        _, mesh, cam, margin, cull = next(v for v in VIEWS if v[0] == name)
        yield f"{name}+shift", mesh, cam.replace(principal=np.float32([0.137, -0.071])), margin, cull


SHIFTED = list(_shifted_views())


@pytest.mark.parametrize("view", SHIFTED, ids=[v[0] for v in SHIFTED])
def test_shifted_principal_point_plans(view):
    """An off-center principal point moves every box: the host count still bounds the compiled count, and its
    plans drop nothing and give the dense path's image."""
    _, mesh, cam, margin, cull = view
    counts, clip, drawn = _exact(mesh, cam, margin, cull)
    host = _host(mesh, cam, margin, cull)
    assert host is not None and not clip
    assert np.all(host[0] >= counts), (host[0], counts)
    assert host[1] >= drawn
    dense = _rasterize_jit(mesh.verts, mesh.faces, cam, None, cull)
    plan = js.plan_raster(mesh, cam, cull_backfaces=cull, window_sizes="fewest")
    frags = js.rasterize(mesh, cam, plan=plan, cull_backfaces=cull)
    assert int(frags.dropped) == 0
    np.testing.assert_array_equal(np.asarray(frags.face_id), np.asarray(dense.face_id))
    unshifted = _rasterize_jit(mesh.verts, mesh.faces, cam.replace(principal=np.zeros(2, np.float32)), None, cull)
    assert not np.array_equal(np.asarray(dense.face_id), np.asarray(unshifted.face_id))


def test_near_plane_views_count_on_the_device():
    """A face across the near plane: the host declines and the plan clips, counted exactly, every size."""
    sc = near_plane()
    assert _host(sc.mesh, sc.camera) is None
    plan = js.plan_raster(sc.mesh, sc.camera, cull_backfaces=False, window_sizes="fewest")
    assert plan.clip and _exact(sc.mesh, sc.camera)[1] and plan.sizes == ALL_SIZES


def test_fewest_sizes():
    """The cat at 512^2 uses one window size with "fewest" (its three sizes cut the cost by 1%), and a
    scene of large and tiny triangles keeps both kinds; each choice is within the slack of the best."""
    cat = js.cat_scene(resolution=(512, 512))
    assert js.plan_raster(cat.mesh, cat.camera).sizes == ALL_SIZES
    few = js.plan_raster(cat.mesh, cat.camera, window_sizes="fewest")
    assert len(few.sizes) == 1 and sum(c > 0 for c in few.capacities) == 1
    w = np.array([1] * 2000 + [300] * 4)  # tiny triangles and a few covering much of a 512^2 image
    assert hostplan.choose_sizes(w, w) == (0, 2)  # 1-pixel windows for the tiny ones, 16-pixel for the rest
    assert hostplan.choose_sizes(np.full(10, 3), np.full(10, 3)) == (1,)  # 3 x 3 boxes: size 4 alone is best


def test_plan_options_and_union():
    cat = js.cat_scene(resolution=(64, 64))
    few = js.plan_raster(cat.mesh, cat.camera, window_sizes="fewest")
    every = js.plan_raster(cat.mesh, cat.camera)
    assert every.union(every) == every and few.union(few) == few
    with pytest.raises(ValueError, match="different window sizes"):
        few.union(every)
    with pytest.raises(js.OptionError, match="window_sizes"):
        js.plan_raster(cat.mesh, cat.camera, window_sizes="some")
    with pytest.raises(ValueError, match="sizes"):
        js.RasterPlan((8, 0, 8, 0), sizes=(0, 1))
    with pytest.raises(ValueError, match="sizes"):
        js.RasterPlan((8, 0, 0, 0), sizes=(1, 0))


def test_other_backends_count_on_the_device(monkeypatch):
    """Off the CPU backend (simulated) plan_raster does not use the host count."""
    from jaxshade import _jit
    from jaxshade.raster import hard

    calls = []
    monkeypatch.setattr(hard, "host_counts", lambda *a, **k: calls.append(a))
    cat = js.cat_scene(resolution=(32, 32))
    js.plan_raster(cat.mesh, cat.camera)
    assert calls  # used on the CPU
    calls.clear()
    monkeypatch.setattr(_jit, "platform", lambda: "gpu")
    plan = js.plan_raster(cat.mesh, cat.camera, window_sizes="fewest")
    assert not calls and plan.sizes == ALL_SIZES


FIRST_RENDER = r"""
import json, logging
import jax
jax.config.update("jax_log_compiles", True)
names = []
class H(logging.Handler):
    def emit(self, record):
        m = record.getMessage()
        if m.startswith("Finished XLA compilation of "):
            names.append(m.split("Finished XLA compilation of ")[1].split(" ")[0])
logging.getLogger("jax").addHandler(H())
import jaxshade as js
import numpy as np
img = np.asarray(js.render(js.cat_scene(resolution=(64, 64))))
print("RESULT " + json.dumps({"compiled": names, "finite": bool(np.isfinite(img).all())}))
"""


def test_first_eager_render_compiles_one_program():
    """A fresh process builds the cat scene and renders it: one XLA compilation, the render program (no
    counting pass, no per-array copy programs of the scene's construction, no read-back reduction)."""
    proc = U.run_python(FIRST_RENDER)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.split("RESULT ", 1)[1])
    assert out["finite"] and out["compiled"] == ["jit(_render_hard)"], out["compiled"]

"""fitting.fit with geometry free: cameras, object pose and vertices, from hard targets, with soft coverage.

Small problems (a bumpy, colored icosphere of 320 faces at 64 x 64, few steps) so that the default suite stays
fast; one fit per fixture, several checks on it. Recovery to the benchmark's precision is @slow
(``benchmarks/geometry.py`` measures it on real meshes).
"""
from __future__ import annotations

import dataclasses
import warnings

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import icosphere

import fitting
import jaxshade as js
from fitting import geometry as G

RES = (64, 64)


def blob(subdivisions=2):
    """A bumpy, asymmetric, vertex-colored icosphere (no rotational symmetry)."""
    v, f = icosphere(subdivisions, 1.0)
    v = v * (1 + 0.3 * np.sin(4 * v[:, 0]) * np.cos(3 * v[:, 1]) + 0.15 * np.sin(5 * v[:, 2]))[:, None] \
        * np.array([1.3, 1.0, 0.8])
    colors = 0.5 + 0.5 * np.stack([np.sin(7 * v[:, 0] + 1), np.cos(6 * v[:, 1]), np.sin(9 * v[:, 2])], -1)
    return js.Mesh(verts=v.astype(np.float32), faces=f, colors=colors.astype(np.float32))


def camera(eye=(0.0, 1.0, 5.0), res=RES):
    return js.Camera(eye=eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5),
                     resolution=res)


def scene(mesh=None, cam=None):
    return js.Scene(mesh=blob() if mesh is None else mesh, camera=camera() if cam is None else cam,
                    lights=js.PointLights(positions=[[2.0, 3.0, 4.0]], intensities=[[1.0, 1.0, 1.0]]),
                    material=js.Material(ka=0.2, kd=0.7, ks=0.3, n=20.0))


def moved(cam: js.Camera, fraction: float, seed: int) -> js.Camera:
    """The camera with its eye moved by ``fraction`` of its distance in a random direction (target kept)."""
    d = np.random.default_rng(seed).normal(size=3)
    d *= fraction * float(np.linalg.norm(np.asarray(cam.eye) - np.asarray(cam.target))) / np.linalg.norm(d)
    return dataclasses.replace(cam, eye=np.asarray(cam.eye) + d.astype(np.float32))


TRUTH = scene()
TARGET = np.asarray(js.render(TRUTH))


@pytest.fixture(scope="module")
def camera_fit():
    """Joint camera + kd + light position fit from a 3% camera error and a perturbed material and light."""
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.03, 1),
                          material=js.Material(ka=0.2, kd=0.6, ks=0.3, n=20.0),
                          lights=js.PointLights(positions=[[2.4, 2.7, 4.3]], intensities=[[1.0, 1.0, 1.0]]))
    before = dict(G.TRACE_COUNTS)
    seen = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no CapacityWarning (or any other) may reach the user
        res = fitting.fit(start, TARGET, free=("kd", "light_positions", "camera"),
                          schedule=[G.Stage(steps=30)], refine=6, callback=seen.append, light_search=False)
    return res, start, before, dict(G.TRACE_COUNTS), seen


def test_camera_fit_improves_pose_material_and_light(camera_fit):
    res, start, *_ = camera_fit
    assert isinstance(res, fitting.GeometryResult)
    before = float(G.GeometryResult.camera_errors(dataclasses.replace(res, cameras=[start.camera]), TRUTH.camera)[0])
    after = float(res.camera_errors(TRUTH.camera)[0])
    assert after < 0.5 * before, (before, after)
    assert abs(float(res.material.kd) - 0.7) < abs(0.6 - 0.7)
    truth_light = np.asarray(TRUTH.lights.positions[0], np.float64)
    light_err = [float(np.linalg.norm(np.asarray(r.lights.positions[0], np.float64) - truth_light))
                 for r in (start, res)]
    assert light_err[1] < 0.6 * light_err[0], light_err  # measured 0.583 -> 0.255 in this short schedule
    assert res.loss < res.history[0]


def test_camera_fit_compiles_once_per_plan_not_per_step(camera_fit):
    res, _, before, after, seen = camera_fit
    steps = [s for s in seen if s["phase"] == "adam"]
    assert len(steps) == 30
    n_plans = sum(len(set(p)) for k, p in res.plans.items() if k != "refine")
    traced = after["geometry_step"] - before["geometry_step"]
    assert traced <= n_plans <= 3, (traced, n_plans)
    assert after["geometry_jacobian"] - before["geometry_jacobian"] <= len(set(res.plans["refine"]))
    assert sum(res.traces.values()) == traced + sum(after[k] - before[k] for k in ("geometry_jacobian",
                                                                                  "geometry_residuals"))


def test_camera_fit_report_has_pose_uncertainty(camera_fit):
    res, *_ = camera_fit
    rep = res.report
    labels = [e.label for e in rep.estimates]
    assert labels[:1] == ["kd"] and "camera[0].rotation.x" in labels and "camera[0].translation.z" in labels
    cam = [e for e in rep.estimates if e.name.startswith("camera_")]
    assert len(cam) == 6 and all(np.isfinite(e.se) and e.se > 0 and e.lo < e.value < e.hi for e in cam)
    assert rep.covariance.shape == (len(labels), len(labels))
    assert rep.to_dict()["estimates"][-1]["label"] == "camera[0].translation.z"
    assert "camera[0].rotation.x" in str(rep)


def test_fitter_replans_when_a_plan_overflows(monkeypatch):
    """The first plan of every stage is made too small: the fitter notices ``dropped`` after the step, re-plans
    from the current geometry outside the compiled step, re-runs it, and nothing reaches the user."""
    import jaxshade.replan as R

    real = R.plan_views
    calls = []

    def stingy(views, **kw):
        plans = real(views, **kw)
        calls.append(len(calls))
        if len(calls) == 1:  # the first plan: half the edge capacity, an eighth of the windows
            plans = tuple(dataclasses.replace(p, edges=max(p.edges // 2, 1),
                                              capacities=tuple(c // 8 for c in p.capacities)) for p in plans)
        return plans

    monkeypatch.setattr(R, "plan_views", stingy)
    monkeypatch.setattr(G, "_LAST_PLANS", {})  # no plan remembered from an earlier fit
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.03, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = fitting.fit(start, TARGET, free=("camera",), schedule=[G.Stage(steps=4)], refine=0, report=False)
    assert len(res.plans[0]) == 2 and res.plans[0][0] != res.plans[0][1]
    assert res.traces[0] <= 2
    assert np.all(np.isfinite(res.history)) and len(res.history) == 4


def test_gauss_newton_stages_refine_the_camera_coarse_to_fine():
    """A schedule of Gauss-Newton stages (half size, then full) moves the camera toward the truth; each stage's
    iterations are reported with their stage index, and the loss never rises within a stage."""
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.03, 2))
    seen = []
    res = fitting.fit(start, TARGET, free=("camera",), schedule=[G.Stage(steps=8, scale=2, method="gauss-newton"),
                                                                 G.Stage(steps=8, method="gauss-newton")],
                      refine=0, report=False, callback=seen.append, restarts=0)
    err0 = float(np.linalg.norm(np.asarray(start.camera.eye) - np.asarray(TRUTH.camera.eye))
                 / np.linalg.norm(np.asarray(TRUTH.camera.eye) - np.asarray(TRUTH.camera.target)))
    assert res.camera_errors(TRUTH.camera)[0] < 0.3 * err0
    stages = [s["stage"] for s in seen]
    assert set(stages) == {0, 1} and stages == sorted(stages) and all(s["phase"] == "refine" for s in seen)
    assert len(res.stage_ends) == 2 and res.stage_ends[1] == len(res.history)
    for lo, hi in ((0, res.stage_ends[0]), (res.stage_ends[0], res.stage_ends[1])):
        assert np.all(np.diff(res.history[lo:hi]) < 0)
    assert set(res.traces) == {0, 1}  # one Jacobian program per level, compiled once per plan
    assert all(res.traces[k] <= len(res.plans[k]) for k in (0, 1))


def test_a_hard_stage_fits_what_the_silhouette_rows_pin():
    """Near the truth the silhouettes are right and the rest of the error lies along directions they barely
    see; the straight-through stage's silhouette rows (residual 0, Jacobian not) hold it there, and a hard
    stage (interior pixels, exact Jacobian) removes most of what is left, without raising the hard loss."""
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.03, 4))
    st = [G.Stage(steps=6, scale=2, method="gauss-newton"),
          G.Stage(steps=8, method="gauss-newton", coverage=js.Soft(straight_through=True))]
    a = fitting.fit(start, TARGET, free=("camera",), schedule=st, refine=0, report=False, restarts=0)
    b = fitting.fit(start, TARGET, free=("camera",), refine=0, report=False, restarts=0,
                    schedule=st + [G.Stage(steps=8, method="gauss-newton", coverage="hard")])
    ea, eb = a.camera_errors(TRUTH.camera)[0], b.camera_errors(TRUTH.camera)[0]
    assert eb < 0.5 * ea, (ea, eb)
    hard_loss = [float(np.mean((np.asarray(js.render(r.scene)) - TARGET) ** 2)) for r in (a, b)]
    assert hard_loss[1] <= hard_loss[0]
    assert b.traces[2] == 0  # the hard stage (Soft(width=0)) ran the straight-through stage's compiled program
    assert G.default_schedule(150, [TRUTH.camera], method="gauss-newton", coverage="soft")[-1].coverage == "hard"


def test_a_hard_stage_after_blur_coverage_runs_a_hard_program():
    """Blur-mode soft coverage has no width: a hard stage after it traces a hard program of its own (with a hard
    plan) and iterates."""
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.03, 4))
    schedule = [G.Stage(steps=4, method="gauss-newton", coverage=js.Soft(mode="blur", sigma=0.5)),
                G.Stage(steps=6, method="gauss-newton", coverage="hard")]
    b = fitting.fit(start, TARGET, free=("camera",), schedule=schedule, refine=0, report=False, restarts=0)
    assert b.traces[1] >= 1 and b.plans[1][-1][0].edges == 0  # a hard program and a hard plan
    assert b.stage_ends[1] - b.stage_ends[0] >= 2  # Levenberg-Marquardt iterations of the hard stage
    assert np.all(np.isfinite(np.asarray(b.cameras[0].eye)))


def test_restarts_rerun_the_last_stages_from_the_best_point_and_keep_the_lowest_loss():
    """A restart runs the schedule's last full-size Gauss-Newton stages again (from the first straight-through
    or hard one) from the best point moved a little; restarts run while the loss is above a
    tenth of the noise floor squared, and the result is never worse than without them."""
    default = G.default_schedule(150, [TRUTH.camera], method="gauss-newton", coverage="soft")
    tail = G._restart_stages(default)
    assert [si for si, _ in tail] == [len(default) - 3, len(default) - 2, len(default) - 1]
    assert [st.coverage.straight_through for _, st in tail[:2]] == [True, True] and tail[2][1].coverage == "hard"
    assert G._restart_stages([G.Stage(steps=5)]) == []  # Adam stages: none
    two = [G.Stage(steps=4, scale=2, method="gauss-newton"), G.Stage(steps=4, method="gauss-newton")]
    assert [si for si, _ in G._restart_stages(two)] == [1]
    noisy = TARGET + 0.02 * np.random.default_rng(0).normal(size=TARGET.shape)  # its loss stays above the floor
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.02, 3))
    kw = dict(free=("camera",), schedule=two, refine=2, report=False)
    a = fitting.fit(start, noisy, restarts=0, **kw)
    b = fitting.fit(start, noisy, restarts=2, seed=1, **kw)
    assert a.restarts == 0 and b.restarts == 2 and len(b.stage_ends) == 2 + 2  # each restart reruns stage 1
    assert b.loss <= a.loss and len(b.history) > len(a.history)
    c = fitting.fit(start, noisy, restarts=2, noise_floor=0.5, **kw)  # already below (0.05)^2: none run
    assert c.restarts == 0 and c.loss == a.loss


def test_light_search_brings_back_a_light_started_on_the_wrong_side():
    """With free light positions the geometry fit first fits the camera from the scene's (wrong) light, then
    searches the appearance globally on that view, then fits everything from there. A light started on the
    wrong side of the object, which a local joint fit sends away (1.2e4 of its distance measured), comes back
    to within 7% of its distance in this six-iteration schedule (4.5% measured; the camera to 0.73%, against
    3.3% for the local fit)."""
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.02, 4),
                          material=js.Material(ka=0.2, kd=0.5, ks=0.3, n=20.0),
                          lights=js.PointLights(positions=[[-3.0, -2.0, 4.0]], intensities=[[1.0, 1.0, 1.0]]))
    kw = dict(free=("kd", "light_positions", "camera"), schedule=[G.Stage(steps=6, method="gauss-newton")],
              refine=4, report=False, restarts=0)
    seen = []
    a = fitting.fit(start, TARGET, light_search=False, **kw)
    b = fitting.fit(start, TARGET, callback=seen.append, **kw)
    truth = np.asarray(TRUTH.lights.positions[0], np.float64)
    err = [np.linalg.norm(np.asarray(r.lights.positions[0], np.float64) - truth) / np.linalg.norm(truth)
           for r in (a, b)]
    assert a.search is None and set(b.search) == {"geometry_loss", "appearance_loss", "seconds"}
    assert b.loss < b.search["geometry_loss"] and b.loss < a.loss, (a.loss, b.search, b.loss)
    assert err[1] < 0.07 and err[0] > 10, err
    assert b.camera_errors(TRUTH.camera)[0] < min(0.01, a.camera_errors(TRUTH.camera)[0])  # few steps here
    assert 0 < b.timings["light_search"] < b.seconds
    assert seen and {s["phase"] for s in seen} == {"refine"}  # the geometry fits' steps reach the callback

    def stop(info):
        raise KeyboardInterrupt

    c = fitting.fit(start, TARGET, callback=stop, **kw)  # interrupted in the first fit: its best so far
    assert c.interrupted and c.search is None


def test_geometry_init_starts_from_a_given_correction():
    """init={"camera": ...} starts the correction there (the light search's third fit uses it)."""
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.02, 3))
    kw = dict(free=("camera",), schedule=[G.Stage(steps=6, method="gauss-newton")], refine=2, report=False,
              restarts=0)
    a = fitting.fit(start, TARGET, **kw)
    none = dict(kw, schedule=[G.Stage(steps=0, method="gauss-newton")], refine=0, report=True)  # no step
    b = fitting.fit(start, TARGET, init={"camera": a.physical["camera"]}, **none)
    c = fitting.fit(start, TARGET, **none)
    np.testing.assert_array_equal(b.physical["camera"], a.physical["camera"])
    assert not np.any(c.physical["camera"])
    np.testing.assert_allclose(b.loss, a.loss, rtol=1e-4)
    assert c.loss > a.loss  # the start


def test_interior_rows_leave_out_blended_pixels_and_outliers():
    scale = np.full(8, 0.5)
    hard = np.array([0.0, 0.01, 0.02, 0.5, 0.01, 0.0, -0.01, 0.0]) * 0.5
    soft = hard.copy()
    soft[1] += 0.1 * 0.5  # an edge blend changed this pixel
    keep, cap = G._interior_rows(hard, soft, scale)
    assert keep.tolist() == [True, False, True, False, True, True, True, True]  # index 3: a 0.5 outlier
    sigma = 1.4826 * np.median([0.02, 0.5, 0.01, 0.01])  # of the interior nonzero residuals (pixel units)
    assert cap == pytest.approx(np.full(8, G.HARD_OUTLIER_K * sigma * 0.5))  # the limit, weighted
    assert G._interior_rows(hard, soft, np.zeros(8))[0].sum() == 0  # rows without weight are never kept


def test_residual_blur_is_a_separable_normalized_gaussian():
    k = G.gaussian_kernel(1.5)
    assert k.shape == (11,) and k.sum() == pytest.approx(1.0) and np.argmax(k) == 5
    np.testing.assert_array_equal(G.gaussian_kernel(0.0), [1.0])
    img = np.zeros((15, 17, 3))
    img[7, 8] = (1.0, 2.0, 3.0)
    out = np.asarray(G.blur_image(jnp.asarray(img), jnp.asarray(k)))
    np.testing.assert_allclose(out[2:13, 3:14, 1], 2.0 * np.outer(k, k), rtol=1e-6, atol=1e-9)  # float32
    assert out.sum() == pytest.approx(6.0, rel=1e-6)
    np.testing.assert_array_equal(np.asarray(G.blur_image(jnp.asarray(img), jnp.ones(1))), img)


def test_pose_fit_brings_the_object_ten_times_closer():
    """The object turned by 0.05 rad and moved by 2% of its radius: free=("pose",) with a short schedule (25
    Adam steps, 6 Gauss-Newton) brings every vertex about ten times closer (measured 0.0847 -> 0.0088 of the
    farthest vertex; the default schedule recovers poses to ~1e-7, docs/cameras-pose-shape.md)."""
    truth = TRUTH
    turned = truth.replace(mesh=dataclasses.replace(truth.mesh, verts=G.pose_vertices(
        truth.mesh.verts, jnp.asarray([0.03, -0.04, 0.01, 0.02, 0.0, -0.01], jnp.float32),
        jnp.asarray(fitting.params.object_frame(truth).center), fitting.params.object_frame(truth).radius)))
    res = fitting.fit(turned, TARGET, free=("pose",), schedule=[G.Stage(steps=25)], refine=6)
    verts_err = np.max(np.linalg.norm(np.asarray(res.scene.mesh.verts) - np.asarray(truth.mesh.verts), axis=1))
    start_err = np.max(np.linalg.norm(np.asarray(turned.mesh.verts) - np.asarray(truth.mesh.verts), axis=1))
    assert verts_err < 0.2 * start_err, (start_err, verts_err)
    labels = [e.label for e in res.report.estimates]
    assert labels == [f"pose.{k}.{a}" for k in ("rotation", "translation") for a in "xyz"]
    # stopped a hundredth of the radius away, far from the optimum the images call for: suspect, nothing
    # identifiable (the verdict of every geometry fit: tests/test_geometry_verdict.py)
    assert not res.report.verdict.converged and res.report.unidentifiable() == labels, res.report.verdict


def _umbrella_deviation(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """float [V]: each vertex's distance from its neighbors' mean, in units of its mean edge length."""
    neighbors = [set() for _ in range(len(verts))]
    for a, b, c in faces:
        neighbors[a] |= {b, c}
        neighbors[b] |= {a, c}
        neighbors[c] |= {a, b}
    out = np.zeros(len(verts))
    for i, n in enumerate(neighbors):
        if n:
            ring = verts[sorted(n)]
            out[i] = np.linalg.norm(verts[i] - ring.mean(0)) / np.linalg.norm(ring - verts[i], axis=1).mean()
    return out


@pytest.mark.slow
def test_vertices_from_silhouettes_of_four_views():
    """A sphere deformed toward the blob from four silhouettes (no shading): the silhouette error and the Chamfer
    distance drop, and the regularizer keeps the mesh smooth: the normal consistency rises and no vertex moves
    far from its neighbors."""
    v, f = icosphere(2, 1.0)
    sphere = js.Mesh(verts=v.astype(np.float32), faces=f)
    cams = [camera(eye=e, res=(48, 48)) for e in ((0, 1, 5), (5, 1, 0), (0, 1, -5), (-5, 1, 0))]
    white = TRUTH.replace(mesh=js.Mesh(verts=TRUTH.mesh.verts, faces=TRUTH.mesh.faces))
    masks = [np.asarray(js.render(white.replace(camera=c, background=(0.0, 0.0, 0.0), ambient=1.0,
                                                material=js.Material(ka=1.0, kd=0.0, ks=0.0, n=1.0)),
                                  shader="flat", terms="ambient"))[..., 0] for c in cams]
    start = TRUTH.replace(mesh=sphere, camera=cams[0])
    res = fitting.fit(start, None, masks=masks, cameras=cams, free=("vertices",), regularizer="laplacian",
                      regularizer_weight=0.1, schedule=[G.Stage(steps=25)])
    assert res.history[-1] < 0.6 * res.history[0]
    before, nc_before = G.chamfer_and_normals(sphere.verts, f, TRUTH.mesh.verts, TRUTH.mesh.faces, samples=1500)
    after, nc_after = G.chamfer_and_normals(res.scene.mesh.verts, f, TRUTH.mesh.verts, TRUTH.mesh.faces,
                                            samples=1500)
    assert after < before  # measured Chamfer 0.079 -> 0.040
    assert nc_after > nc_before  # smoother against the truth's normals, not rougher: measured 0.771 -> 0.822
    # no vertex far from its neighbors' mean: at most 1 mean edge length (measured 0.54; the sphere's 0.17)
    assert _umbrella_deviation(np.asarray(res.scene.mesh.verts, np.float64), f).max() < 1.0
    # vertices are not in the report, but the verdict judges every geometry fit: this short one (silhouettes
    # still pixels off) is suspect
    assert res.report.estimates == [] and not res.report.verdict.converged, res.report.verdict


def test_regularizers_grow_with_roughness():
    """Noise on the vertices raises every regularizer; the edge term vanishes on the initial mesh, and both
    Laplacians vanish on a flat grid (interior vertices at the mean of their neighbors)."""
    v, f = icosphere(2, 1.0)
    noisy = v + np.random.default_rng(0).normal(0, 0.05, v.shape)
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="xy"), -1).reshape(-1, 2)
    grid = np.concatenate([g, np.zeros((25, 1))], 1)
    idx = np.arange(25).reshape(5, 5)
    gf = np.concatenate([np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:]], -1).reshape(-1, 3),
                         np.stack([idx[:-1, :-1], idx[1:, 1:], idx[1:, :-1]], -1).reshape(-1, 3)])
    interior = np.zeros(25, bool)
    interior[idx[1:-1, 1:-1].reshape(-1)] = True
    for kind in G.REGULARIZERS:
        reg = {k: jnp.asarray(x) for k, x in G.regularizer_data(kind, v, f, len(v)).items()}
        smooth = float(G.regularizer(kind, jnp.asarray(v), reg, 1.0))
        rough = float(G.regularizer(kind, jnp.asarray(noisy), reg, 1.0))
        assert rough > 1.5 * smooth and rough > 1e-4, (kind, smooth, rough)
        if kind == "edge":
            assert smooth < 1e-10
        else:  # the flat grid, interior vertices only
            data = G.regularizer_data(kind, grid, gf, 25)
            data["used"] = interior.astype(np.float64)
            flat = float(G.regularizer(kind, jnp.asarray(grid), {k: jnp.asarray(x) for k, x in data.items()}, 1.0))
            assert flat < 1e-10, (kind, flat)


def test_rotation_matrix_is_a_rotation_with_finite_gradient_at_zero():
    import jax

    w = jnp.asarray([0.3, -0.2, 0.5])
    R = np.asarray(G.rotation_matrix(w))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(R @ np.asarray(w), np.asarray(w), atol=1e-6)  # the axis is fixed
    g = jax.jacfwd(lambda w: G.rotation_matrix(w) @ jnp.asarray([1.0, 2.0, 3.0]))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(g)))
    np.testing.assert_allclose(np.asarray(g), -np.asarray([[0, -3, 2], [3, 0, -1], [-2, 1, 0]]), atol=1e-6)  # -[p]x


def test_a_nan_step_stops_with_the_parameter_the_step_and_the_best_so_far(monkeypatch):
    real = G._adam_step

    def poisoned(plans, static, u, opt_state, lrs, data):
        (u_new, opt, val), dropped = real(plans, static, u, opt_state, lrs, data)
        bad = opt_state.count >= 2  # from the third step on
        u_new = dict(u_new, camera=jnp.where(bad, jnp.nan, u_new["camera"]))
        return (u_new, opt, val), dropped

    monkeypatch.setattr(G, "_adam_step", poisoned)
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.03, 3))
    with pytest.raises(G.FitDiverged, match=r"step 2 made camera\[0\] non-finite") as info:
        fitting.fit(start, TARGET, free=("camera",), schedule=[G.Stage(steps=10)], refine=0)
    e = info.value
    assert e.parameter == "camera[0]" and e.step == 2
    assert np.all(np.isfinite(e.best.physical["camera"]))
    assert e.best.loss == min(e.best.history)


def test_a_camera_whose_eye_reaches_its_target_is_named():
    frame = fitting.params.object_frame(TRUTH)
    bad = dataclasses.replace(TRUTH.camera, eye=TRUTH.camera.target)  # (not validated: as a step could make it)
    host = G._Host.of(TRUTH.mesh, (TRUTH.camera, bad), np.asarray([5.0, 5.0]), frame)
    with pytest.raises(G.FitDiverged, match=r"Adam step 7 made camera\[1\] degenerate") as info:
        G._check_step({"camera": np.zeros((2, 6))}, host, 7, "Adam", lambda: "best")
    assert info.value.parameter == "camera[1]" and info.value.best == "best"


@pytest.mark.parametrize("kw, match", [
    (dict(free=("camera", "shape")), "unknown free parameter"),
    (dict(free=("camera", "camera")), "more than once"),
    (dict(free=("camera",), fixed={"pose": 0.0}), "cannot be fixed"),
    (dict(free=("camera",), coverage="hard"), "only a Gauss-Newton stage"),
    (dict(free=("camera",), coverage="fuzzy"), "unknown coverage"),
    (dict(free=("vertices",), regularizer="bending"), "unknown regularizer"),
    (dict(free=("vertices",), regularizer_weight=-1.0), "regularizer_weight"),
    (dict(free=("camera",), schedule=[G.Stage(steps=5, scale=3)]), "scale 3"),
    (dict(free=("camera",), schedule=[]), "non-empty"),
    (dict(free=("camera",), schedule=[G.Stage(steps=5, coverage="hard")]), "stage 0: coverage"),
    (dict(free=("camera",), schedule=[G.Stage(steps=5, method="newton")]), "stage 0: unknown method 'newton'"),
    (dict(free=("camera",), schedule=[G.Stage(steps=5, blur=-1.0)]), "stage 0: blur must be"),
    (dict(free=("camera",), lr={"cameras": 0.1}), "unknown lr group"),
    (dict(free=("camera",), lr={"camera": -0.1}), "positive"),
    (dict(free=("camera",), init={"kd": 0.5}), "not free"),
    (dict(free=("camera",), steps=-1), "steps"),
    (dict(free=("camera",), restarts=-1), "restarts must be"),
    (dict(free=("camera",), restart_scale=0.0), "restart_scale must be"),
    (dict(free=("camera",), starts_per_view=3), "not options of a geometry fit"),
    (dict(free=("camera",), init={"camera": np.zeros((2, 6))}), r"init for camera must have shape \(1, 6\)"),
    (dict(free=("pose",), init={"pose": [np.nan] * 6}), "init for pose must be finite"),
    (dict(free=("camera", "light_positions"), light_search="yes"), "light_search must be True or False"),
])
def test_bad_options_name_the_problem(kw, match):
    with pytest.raises(js.OptionError, match=match):
        fitting.fit(TRUTH, TARGET, **kw)


@pytest.mark.parametrize("kw, match", [
    (dict(masks=[np.zeros((10, 10))]), "mask 0 must have shape"),
    (dict(masks=[np.zeros(RES), np.zeros(RES)]), "2 mask"),
    (dict(masks=[np.full(RES, 2.0)]), r"\[0, 1\]"),
])
def test_bad_masks_name_the_problem(kw, match):
    with pytest.raises(js.SceneError, match=match):
        fitting.fit(TRUTH, TARGET, free=("vertices",), **kw)


def test_no_targets_and_no_masks_is_an_error():
    with pytest.raises(js.OptionError, match="targets, masks"):
        fitting.fit(TRUTH, None, free=("camera",))


def test_cli_accepts_the_geometry_names():
    from fitting.cli import _parse_names

    assert _parse_names("kd,camera,pose") == ("kd", "camera", "pose")
    assert _parse_names("vertices") == ("vertices",)
    import argparse

    from fitting.cli import add_parser

    p = add_parser(argparse.ArgumentParser().add_subparsers())
    assert p.parse_args(["s.json", "t.png"]).light_search is True
    assert p.parse_args(["s.json", "t.png", "--no-light-search"]).light_search is False


@pytest.mark.slow
def test_camera_recovered_to_a_thousandth_of_the_distance():
    start = TRUTH.replace(camera=moved(TRUTH.camera, 0.08, 0))
    res = fitting.fit(start, TARGET, free=("camera",), steps=150, refine=15)
    assert res.camera_errors(TRUTH.camera)[0] < 1e-3


def _curved_problem(seed=0):
    """A small nonlinear least-squares problem (NumPy float64): (evaluate(phi) -> residuals [40], Jacobian
    [40, 3]; its smooth residuals). ``evaluate``'s residuals carry a ripple of 1e-9 that the Jacobian does not
    see, as a float32 render's rounding: near the minimum no damping lowers the cost."""
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(40, 3)), rng.normal(size=40)

    def smooth(phi):
        z = A @ phi
        return z + 0.3 * np.sin(z) - b

    def evaluate(phi):
        z = A @ phi
        return smooth(phi) + 1e-9 * np.sin(1e5 * z + np.arange(40)), A * (1 + 0.3 * np.cos(z))[:, None]

    return evaluate, smooth


def test_levenberg_marquardt_stops_on_a_step_below_tiny_without_evaluating_it():
    """The geometry fit's Levenberg-Marquardt reaches scipy's minimum (of the smooth residuals) to ``tiny``; with
    ``tiny`` it stops on a step that small without evaluating it, where without it the fit ends on ten rejected
    trials (the ripple: no damping lowers the cost)."""
    from scipy.optimize import least_squares

    evaluate, smooth = _curved_problem()
    ref = least_squares(smooth, np.zeros(3), jac=lambda p: evaluate(p)[1], xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    runs = {}
    for name, tiny in (("off", None), ("on", np.full(3, 1e-6)), ("huge", np.full(3, 1e3))):
        points = []

        def counted(phi, points=points):
            points.append(phi)
            return evaluate(phi)

        r, J = evaluate(np.zeros(3))
        phi, r, J, it, _ = G._levenberg_marquardt(np.zeros(3), r, J, counted, 100, bounds=(np.full(3, -np.inf),
                                               np.full(3, np.inf)), check=lambda p, i: None,
                                               record=lambda p, c, i: None, tiny=tiny)
        runs[name] = (phi, len(points), it)
    for name in ("off", "on"):
        np.testing.assert_allclose(runs[name][0], ref, rtol=0, atol=1e-6)
    assert runs["on"][2] == runs["off"][2] > 0, runs  # the same accepted steps
    assert runs["on"][1] == runs["on"][2] and runs["off"][1] == runs["off"][2] + 10, runs  # measured: 3 and 13
    assert runs["huge"][1:] == (0, 0)  # a first step below tiny: converged, nothing evaluated
    np.testing.assert_array_equal(runs["huge"][0], np.zeros(3))


def test_levenberg_marquardt_leaves_out_a_row_that_jumps_and_is_exact_without_jumps():
    """With ``cap`` (a hard stage's outlier limit), a kept residual that a rejected trial moves farther than its
    cap from its linear prediction (a pixel that flips with any step: a sub-pixel part crossing its center)
    leaves the rows, and the fit reaches the smooth residuals' minimum, where without ``cap`` every trial is
    rejected; a cap no residual reaches changes nothing, bit for bit."""
    evaluate, smooth = _curved_problem(2)
    unbounded = (np.full(3, -np.inf), np.full(3, np.inf))

    def popping(phi):
        r, J = evaluate(phi)
        pop = 0.0 if np.array_equal(phi, np.zeros(3)) else 3.0  # zero at the start, 3 everywhere else
        return np.append(r, pop), np.vstack([J, np.zeros((1, 3))])

    def run(ev, cap, n):
        r, J = ev(np.zeros(3))
        return G._levenberg_marquardt(np.zeros(3), r, J, ev, 100, bounds=unbounded, check=lambda p, i: None,
                                      record=lambda p, c, i: None, keep=np.ones(n, bool), cap=cap)

    stuck = run(popping, None, 41)
    assert stuck[3] == 0 and np.array_equal(stuck[0], np.zeros(3))  # every trial costs 9 more: none accepted
    free = run(evaluate, None, 40)
    jumped = run(popping, np.append(np.full(40, np.inf), 0.5), 41)  # only the popping row can jump
    assert jumped[3] > 0 and jumped[4].tolist() == [True] * 40 + [False]
    np.testing.assert_allclose(jumped[0], free[0], rtol=0, atol=1e-6)  # the smooth minimum
    never = run(evaluate, np.full(40, 1e6), 40)
    for a, b in zip(never, free):
        np.testing.assert_array_equal(a, b)


def test_levenberg_marquardt_with_a_residual_program_computes_jacobians_only_where_it_accepts():
    """With ``residuals`` (a trial's residuals alone), the same accepted steps and the same minimum as with
    ``evaluate`` alone; ``evaluate`` (the Jacobian) then runs once per accepted step and never for a rejected
    trial, and every trial costs one residual evaluation."""
    evaluate, _ = _curved_problem(1)
    unbounded = (np.full(3, -np.inf), np.full(3, np.inf))
    runs = {}
    for name in ("jacobian", "residuals"):
        calls = {"evaluate": [], "residuals": []}

        def counted(phi, calls=calls):
            calls["evaluate"].append(np.array(phi))
            return evaluate(phi)

        def residuals(phi, calls=calls):
            calls["residuals"].append(np.array(phi))
            return evaluate(phi)[0]

        accepted = []
        r, J = evaluate(np.zeros(3))
        phi, r, J, it, _ = G._levenberg_marquardt(np.zeros(3), r, J, counted, 100, bounds=unbounded,
                                               check=lambda p, i: None, record=lambda p, c, i: accepted.append(p),
                                               residuals=residuals if name == "residuals" else None)
        runs[name] = (phi, it, calls, accepted)
    (phi_j, it_j, calls_j, acc_j), (phi_r, it_r, calls_r, acc_r) = runs["jacobian"], runs["residuals"]
    np.testing.assert_array_equal(phi_r, phi_j)
    np.testing.assert_array_equal(np.asarray(acc_r), np.asarray(acc_j))
    assert it_r == it_j > 0 and len(calls_j["evaluate"]) > it_j  # the run ends on rejected trials
    assert len(calls_r["residuals"]) == len(calls_j["evaluate"])  # one residual evaluation per trial
    assert len(calls_r["evaluate"]) == it_r  # a Jacobian at every accepted point, at no other
    np.testing.assert_array_equal(np.asarray(calls_r["evaluate"]), np.asarray(acc_r))

"""fitting: parameter map, deferred objective, recovery, compile-once step, errors, interrupt, report.

Compile budget: every fit here uses problems of one shape class (icosphere
family, 2 views of 32 x 32, one light, ``starts == keep`` so one Adam step
shape), so the rasterizer, the Adam step and the Jacobian compile once per
parameter set (``free``), and most fits take well under a second.
"""
from __future__ import annotations

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
import jaxshade as js
from fitting import objective, problems, solve
from fitting import params as P
from fitting import report as R
from jaxshade import OptionError, SceneError

RES = (32, 32)
FAST = dict(steps=60, starts=8, keep=8, progress=False)
MATERIAL = ("ka", "kd", "ks", "n")


def tiny(seed=1, **kw):
    kw.setdefault("family", "icosphere")
    kw.setdefault("resolution", RES)
    kw.setdefault("views", 2)
    kw.setdefault("num_lights", 1)
    return problems.make_problem(seed, **kw)


@pytest.fixture(scope="module")
def pb():
    return tiny(1)


@pytest.fixture(scope="module")
def full_fit(pb):
    """The default free set (material + light positions) on the shared tiny problem."""
    return fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, truth=pb, **FAST)


def material_fit(problem, **kw):
    return fitting.fit(problem.scene, problem.targets, cameras=problem.cameras, truth=problem, free=MATERIAL,
                       fixed={"light_positions": problem.truth.light_positions}, **{**FAST, **kw})


# ----------------------------------------------------------------------------- parameter map
def test_parameter_map_round_trips_and_ranges():
    frame = P.Frame(center=jnp.array([0.5, -1.0, 2.0]), radius=jnp.array(3.0))
    phys = {"ka": jnp.array(0.1), "kd": jnp.array([0.2, 0.5, 0.9]), "ks": jnp.array(0.999), "n": jnp.array(37.0),
            "light_positions": jnp.array([[4.0, 5.0, -6.0], [0.5, -1.0, 2.0]]),
            "light_intensities": jnp.array([[1.0, 0.5, 2.0], [0.01, 3.0, 1.0]]), "ambient": jnp.array(0.25)}
    u = P.to_unconstrained(phys, frame)
    back = P.to_physical(u, frame)
    for k in phys:
        np.testing.assert_allclose(np.asarray(back[k]), np.asarray(phys[k]), rtol=2e-5, atol=1e-6, err_msg=k)
    # any unconstrained value maps into the physical range
    wild = {k: jnp.full(np.shape(v), x) for k, v in phys.items() for x in (-40.0,)}
    out = P.to_physical({**wild, "light_positions": jnp.full((2, 3), 1e3)}, frame)
    for k in ("ka", "kd", "ks"):
        assert np.all((np.asarray(out[k]) >= 0) & (np.asarray(out[k]) <= 1))
    for k in ("n", "light_intensities", "ambient"):
        assert np.all(np.asarray(out[k]) >= 0) and np.all(np.isfinite(np.asarray(out[k])))
    # positions are free, in bounding radii around the center
    phys = P.to_physical({"light_positions": jnp.ones((1, 3))}, frame)
    np.testing.assert_allclose(np.asarray(phys["light_positions"]), [[3.5, 2.0, 5.0]])


def test_spec_flatten_labels_and_bounds(pb):
    spec, values = P.make_spec(pb.scene, ("kd", "n", "light_positions"), rgb=("kd",))
    assert spec.free == ("kd", "n", "light_positions") and spec.size == 3 + 1 + 3
    assert spec.labels() == ["kd[r]", "kd[g]", "kd[b]", "n", "light_positions[0].x", "light_positions[0].y",
                             "light_positions[0].z"]
    vec = jnp.arange(7.0)
    parts = spec.unflatten(vec)
    assert parts["kd"].shape == (3,) and parts["light_positions"].shape == (1, 3)
    np.testing.assert_array_equal(np.asarray(spec.flatten(parts)), np.arange(7.0))
    lo, hi = spec.bounds()
    assert lo[0] == 0 and hi[0] == 1 and lo[3] > 0 and np.isinf(lo[4])


def test_light_starts_shell_and_mirrors(pb):
    frame = P.object_frame(pb.scene)
    starts = P.light_starts(frame, pb.cameras, 2, 6, seed=3)
    c, r = np.asarray(frame.center), float(frame.radius)
    np.testing.assert_allclose(np.linalg.norm(starts - c, axis=-1), P.DEFAULT_SHELL * r, rtol=1e-6)
    axis = P._view_axis(frame, pb.cameras)
    for s in (1, 3, 5):  # mirror of the previous start through the plane perpendicular to the view axis
        a, b = (starts[s - 1] - c), (starts[s] - c)
        np.testing.assert_allclose(b, a - 2 * (a @ axis)[:, None] * axis, atol=1e-9)
    assert not np.allclose(starts[2], starts[4])  # random starts differ


# ----------------------------------------------------------------------------- bad input: clear errors, no work
@pytest.fixture
def no_render(monkeypatch):
    def boom(*a, **k):
        raise AssertionError("rasterization started before the bad input was reported")

    monkeypatch.setattr(solve, "make_renderer", boom)


@pytest.mark.parametrize("kw, needle", [
    (dict(free=("ka", "kdd")), "unknown free parameter(s) ['kdd']"),
    (dict(free=("ka",), fixed={"shininess": 3.0}), "unknown fixed parameter(s) ['shininess']"),
    (dict(free=("ka", "n"), fixed={"n": 5.0}), "both free and fixed"),
    (dict(free=("ka", "ka")), "more than once"),
    (dict(free=()), "nothing to fit"),
    (dict(free=("ka",), fixed={"ks": 2.0}), "outside its range"),
    (dict(free=("ka",), init={"kd": 0.5}), "not free"),
    (dict(steps=-1), "steps >= 0"),
])
def test_option_errors(pb, no_render, kw, needle):
    with pytest.raises(OptionError) as e:
        fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, progress=False, **kw)
    assert needle in str(e.value)


def test_target_errors(pb, no_render):
    fit = lambda t, **kw: fitting.fit(pb.scene, t, cameras=pb.cameras, progress=False, **kw)  # noqa: E731
    with pytest.raises(SceneError, match=r"target 0 is 31x32 pixels but camera 0 renders 32x32"):
        fit(pb.targets[:, :31])
    bad = pb.targets.copy()
    bad[1, 5, 7, 2] = np.nan
    with pytest.raises(SceneError, match=r"target 1 has 1 pixel\(s\) with NaN or Inf \(first at row 5, column 7\)"):
        fit(bad)
    with pytest.raises(SceneError, match=r"got 1 target image\(s\) for 2 camera\(s\)"):
        fit(pb.targets[:1])
    with pytest.raises(SceneError, match=r"must be an RGB image"):
        fit(pb.targets[..., :2])


# ----------------------------------------------------------------------------- the deferred objective
def test_deferred_renderer_and_problem_targets_equal_render(pb):
    truth = pb.truth_scene
    r = objective.make_renderer(pb.scene, pb.cameras)
    imgs = r.render(truth.material, truth.lights, truth.ambient)
    render = jax.jit(js.render)  # traced geometry: render's documented dense path (same fragments, one compile)
    for v, cam in enumerate(pb.cameras):
        ref = np.asarray(render(truth.replace(camera=cam)))
        # equal up to float32 rounding: XLA fuses the composed stages differently from render's one program,
        # and the specular power n (up to ~60 here) multiplies a relative rounding error of cos by n:
        # 64 float32 ulps of 1.0 (one pixel of 3072 measured 2.15e-6 on one machine, 18 ulps)
        tol = 64 * np.finfo(np.float32).eps
        np.testing.assert_allclose(imgs[v], ref, atol=tol)
        np.testing.assert_allclose(pb.clean[v], ref, atol=tol)
        # the same pixels are covered
        bg = np.all(ref == np.asarray(truth.background), axis=-1)
        np.testing.assert_array_equal(np.all(pb.clean[v] == np.asarray(truth.background), axis=-1), bg)


def test_loss_is_the_image_mse(full_fit, pb):
    np.testing.assert_allclose(full_fit.loss, np.mean((full_fit.images() - pb.targets) ** 2), rtol=1e-3, atol=1e-12)


# ----------------------------------------------------------------------------- recovery
def test_material_recovery_tight(pb):
    res = material_fit(pb)
    assert not res.interrupted and res.loss < 1e-12
    for e in res.report.estimates:
        assert e.identifiable, e.label
        assert e.rel_error < 1e-4, (e.label, e.value, e.truth)


def test_light_and_material_recovery(pb, full_fit):
    rep = full_fit.report
    assert full_fit.loss < 1e-12
    assert all(e.identifiable for e in rep.estimates) and rep.lights[0].identifiable
    assert rep.success(), rep.failures()
    assert max(e.rel_error for e in rep.estimates) < 1e-3
    assert rep.lights[0].rel_error < 1e-3
    # intensities are not free here: the fit keeps the problem's true ones (its scene holds them)
    np.testing.assert_allclose(np.asarray(full_fit.lights.intensities), pb.truth.light_intensities, rtol=1e-6)


def test_batched_camera_equals_list(pb, full_fit):
    stacked = objective.stack_cameras(pb.cameras)
    res = fitting.fit(pb.scene, pb.targets, cameras=stacked, truth=pb, **FAST)
    np.testing.assert_allclose(res.report.lights[0].position, full_fit.report.lights[0].position, rtol=1e-5)


# ----------------------------------------------------------------------------- compile once, no rasterization
def test_progress_bar_auto_and_forced(pb, full_fit, capsys):
    """Auto (the default): no bar when stderr is not a terminal (here: captured); True: a bar that ends at
    its total, never past it."""
    import re

    kw = dict(cameras=pb.cameras, **{**FAST, "progress": None})
    fitting.fit(pb.scene, pb.targets, **kw)
    assert "fit:" not in capsys.readouterr().err
    res = fitting.fit(pb.scene, pb.targets, **{**kw, "progress": True})
    frames = [(int(a), int(b)) for a, b in re.findall(r"(\d+)/(\d+) ", capsys.readouterr().err)]
    assert frames and all(n <= t for n, t in frames), frames
    # ends full: every Adam step and every Gauss-Newton iteration of every refined candidate
    assert frames[-1][0] == frames[-1][1] >= FAST["steps"] + res.iterations, (frames[-1], res.iterations)


def test_step_compiles_once(pb, full_fit):
    # a start count not used elsewhere: the step is traced at the first step only, not at the 39 others
    n0 = solve.TRACE_COUNTS["adam_step"]
    fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, **{**FAST, "starts": 3, "keep": 3, "steps": 40,
                                                             "refine": 0, "report": False})
    assert solve.TRACE_COUNTS["adam_step"] == n0 + 1
    before = dict(solve.TRACE_COUNTS)
    size = solve.adam_step._cache_size()
    other = tiny(2)  # same shapes, other values
    res = fitting.fit(other.scene, other.targets, cameras=other.cameras, **FAST)
    assert len(res.history_starts) == FAST["steps"]
    assert solve.TRACE_COUNTS == before, "a fit of the same shapes traced the step or the Jacobian again"
    assert solve.adam_step._cache_size() == size


def _primitives(jaxpr) -> set:
    out = set()
    for eqn in jaxpr.eqns:
        out.add(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in (v if isinstance(v, (list, tuple)) else [v]):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    out |= _primitives(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    out |= _primitives(sub)
    return out


RASTER_PRIMITIVES = {"scatter-max", "scatter-min", "scatter_max", "scatter_min", "scan", "while", "cumsum", "argmin",
                     "argmax", "sort"}


def test_step_jaxpr_contains_no_rasterization(pb):
    static, data, renderer, values, imgs, cams = solve.prepare(pb.scene, pb.targets, cameras=pb.cameras)
    init = P.default_init(static.spec, values, data.frame, cams, starts=2)
    u = P.to_unconstrained(init, data.frame)
    import optax

    st = optax.scale_by_adam().init(u)
    step = jax.make_jaxpr(lambda u, st: solve._adam_step(static, u, st, u, jnp.full((2,), jnp.inf), 0.01, data))
    prims = _primitives(step(u, st).jaxpr)
    assert not prims & RASTER_PRIMITIVES, prims & RASTER_PRIMITIVES
    # the check is meaningful: both rasterizer paths use such primitives
    plan = js.plan_raster(pb.scene.mesh, cams[0])
    win = _primitives(jax.make_jaxpr(lambda v: js.rasterize(js.Mesh(verts=v, faces=pb.scene.mesh.faces), cams[0],
                                                            plan=plan).face_id)(pb.scene.mesh.verts).jaxpr)
    dense = _primitives(jax.make_jaxpr(lambda v: js.rasterize(js.Mesh(verts=v, faces=pb.scene.mesh.faces),
                                                              cams[0]).face_id)(pb.scene.mesh.verts).jaxpr)
    assert win & RASTER_PRIMITIVES and dense & RASTER_PRIMITIVES


# ----------------------------------------------------------------------------- interrupt
def test_keyboard_interrupt_returns_best_so_far(pb):
    seen = []

    def callback(info):
        seen.append(info)
        if info.phase == "adam" and info.step == 9:
            raise KeyboardInterrupt

    res = fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, callback=callback, **FAST)
    assert res.interrupted and res.report is None and res.iterations == 0
    assert len(res.history_starts) == 10 and len(seen) == 10
    best = np.nanmin(res.history_starts)
    assert res.loss == pytest.approx(best, rel=1e-6)
    assert res.start_losses[res.best_start] == pytest.approx(best, rel=1e-6)
    # the returned parameters are the best start's best point, and they render with that loss
    np.testing.assert_allclose(np.mean((res.images() - pb.targets) ** 2), best, rtol=1e-3)
    assert best < res.history_starts[0].min()


# ----------------------------------------------------------------------------- uncertainty and identifiability
def test_no_highlight_flags_shininess():
    p0 = tiny(4, material={"ks": 0.0})
    res = fitting.fit(p0.scene, p0.targets, cameras=p0.cameras, truth=p0, **FAST)
    rep = res.report
    assert not rep["n"].identifiable
    assert rep["ks"].value < 1e-3
    assert not rep.identifiable("n") and rep.identifiable("kd")
    assert any("n" in [lab for lab, _ in d] for _, d in rep.near_null)
    assert not rep.success()  # strict: n's error counts unless the truth itself cannot determine it
    assert rep.success(exempt=["n"])
    assert "NO" in str(rep)


def test_ka_and_ambient_are_not_separately_identifiable(pb):
    res = fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, truth=pb, free=("ka", "kd", "ambient"),
                      fixed={"light_positions": pb.truth.light_positions, "ks": pb.truth.ks, "n": pb.truth.n},
                      **FAST)
    rep = res.report
    assert not rep["ka"].identifiable and not rep["ambient"].identifiable and rep["kd"].identifiable
    assert rep["kd"].rel_error < 1e-4
    # the product is what the images determine
    assert rep["ka"].value * rep["ambient"].value == pytest.approx(float(pb.truth.ka * pb.truth.ambient), rel=1e-4)
    (lam, direction), = rep.near_null
    assert {lab for lab, _ in direction} == {"ka", "ambient"}


def test_far_light_distance_is_flagged_direction_is_not():
    far = tiny(5, light_distance=(300.0, 400.0))
    res = fitting.fit(far.scene, far.targets, cameras=far.cameras, truth=far, **FAST)
    light = res.report.lights[0]
    assert light.direction_identifiable and not light.distance_identifiable and not light.identifiable
    assert light.direction_error_deg < 0.5
    assert res.report.identifiable("kd")


def test_intervals_are_calibrated_under_small_noise():
    """Five material fits under Gaussian noise 0.01 (12 identifiable values): the standard errors have the
    right size, and the 95% intervals contain the truth.

    * Width: the normalized errors z = error / se of a calibrated report are standard normal, so mean(z^2) is
      chi-square(12) / 12, inside [0.25, 2.4] with probability 0.99 (measured 0.82). Intervals twice too
      wide or twice too narrow give about 0.25 or 4 on average.
    * Coverage: at least 9 of the 12 intervals contain the truth (measured 12). At a true coverage of 95%,
      fewer happen with probability 0.002. The 93-97% calibration over many fits is the recovery benchmark's.
    * The residual noise estimate is 0.01 to 10%.
    """
    covered, sigmas, z = [], [], []
    for seed in range(10, 15):
        p0 = tiny(seed, noise=0.01)
        res = material_fit(p0)
        rep = res.report
        sigmas.append(rep.sigma)
        ident = [e for e in rep.estimates if e.identifiable]
        covered += [e.covered for e in ident]
        z += [e.error / e.se for e in ident]
    assert len(covered) >= 12
    assert 0.25 < np.mean(np.square(z)) < 2.4, z
    assert np.mean(covered) >= 0.75, covered
    np.testing.assert_allclose(sigmas, 0.01, rtol=0.1)


# ----------------------------------------------------------------------------- light matching
def test_assignment_matches_bruteforce():
    rng = np.random.default_rng(0)
    for n in range(1, 7):
        for _ in range(5):
            C = rng.uniform(0, 1, (n, n))
            if n > 2:
                C[0, 1] = C[1, 0] = C[0, 0]  # ties
            p = R.assign(C)
            b = R.assign_bruteforce(C)
            assert sorted(p) == list(range(n))
            assert C[np.arange(n), p].sum() == pytest.approx(C[np.arange(n), b].sum())


def test_lights_matched_by_assignment():
    rng = np.random.default_rng(1)
    true = rng.normal(size=(4, 3)) * 5
    perm = np.array([2, 0, 3, 1])
    fit = true[perm] + rng.normal(size=(4, 3)) * 0.01
    np.testing.assert_array_equal(R.match_lights(fit, true, np.zeros(3)), perm)
    # lights with different fixed intensities are not interchangeable
    inten = np.array([[1, 1, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    swapped = true[[1, 0, 2, 3]]
    np.testing.assert_array_equal(
        R.match_lights(swapped, true, np.zeros(3), intensities=inten, true_intensities=inten), [0, 1, 2, 3])


def test_report_compare_uses_matching(full_fit, pb):
    """A report of two lights (the fitted one, and a copy moved far from it) against a truth listing them in the
    other order: each is paired with its own true light (truth indices 1, 0), not by index."""
    import dataclasses
    import json

    rep, t = full_fit.report, pb.truth
    light = rep.lights[0]
    shift = np.array([0.0, 0.0, -2.0]) * np.linalg.norm(light.position - np.asarray(rep.center))
    moved = dataclasses.replace(light, index=1, position=light.position + shift)
    extra = [dataclasses.replace(e, light=1, label=e.label.replace("[0]", "[1]"), value=e.value + shift[e.component],
                                 lo=e.lo + shift[e.component], hi=e.hi + shift[e.component])
             for e in rep.estimates if e.name == "light_positions"]
    assert len(extra) == 3
    two = dataclasses.replace(rep, lights=[light, moved], estimates=rep.estimates + extra)
    truth = R.Truth(**{**t.__dict__, "light_positions": np.stack([t.light_positions[0] + shift, t.light_positions[0]]),
                       "light_intensities": np.repeat(np.asarray(t.light_intensities).reshape(1, 3), 2, axis=0)})
    cmp = two.compare(truth)
    assert [li.truth_index for li in cmp.lights] == [1, 0]
    assert all(li.rel_error < 1e-3 for li in cmp.lights), [li.rel_error for li in cmp.lights]
    for e in cmp.estimates:
        if e.name == "light_positions":
            assert abs(e.error) < 1e-3 * np.linalg.norm(shift), e
    d = rep.compare(pb).to_dict()
    assert d["success"] is True and d["estimates"][0]["label"] == "ka"
    json.dumps(d)
    json.dumps(cmp.to_dict())


# ----------------------------------------------------------------------------- problems and helpers
@pytest.mark.parametrize("family", problems.FAMILIES)
def test_problem_meshes_are_closed_outward_unit(family):
    v, f = problems.make_mesh(family, np.random.default_rng(0))
    assert f.dtype == np.int32 and f.min() >= 0 and f.max() < len(v)
    np.testing.assert_allclose(np.max(np.linalg.norm(v, axis=1)), 1.0)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = np.sum(np.einsum("ij,ij->i", a, np.cross(b, c))) / 6
    assert volume > 0  # outward (counter-clockwise seen from outside)


def test_problem_generator_draws_within_its_ranges():
    p0 = tiny(7, num_lights=1, noise=0.02)
    t = p0.truth
    assert 0.05 <= float(t.ka) <= 0.3 and 0.3 <= float(t.kd) <= 0.9 and 3 <= float(t.n) <= 60
    c = np.asarray(P.object_frame(p0.truth_scene).center)
    r = float(P.object_frame(p0.truth_scene).radius)
    d = np.linalg.norm(t.light_positions - c, axis=1) / r
    assert np.all((d >= 1.99) & (d <= 4.01))
    assert np.std(p0.targets - p0.clean) == pytest.approx(0.02, rel=0.1)
    np.testing.assert_array_equal(np.asarray(p0.scene.material.kd), np.asarray(js.Material().kd))  # no truth leak


def test_outlier_mask():
    real = np.ones((1, 100), bool)
    r = np.random.default_rng(0).normal(0, 0.01, (1, 100, 3))
    r[0, 7, 1] = 0.5
    keep = solve.outlier_mask(r.reshape(-1), real)
    assert keep.reshape(1, 100, 3)[0, 7].sum() == 0 and keep.sum() == 99 * 3


def test_robust_cost_caps_outliers():
    """Each real residual entry costs min(r^2, tau^2), tau the outlier threshold; padding costs nothing."""
    real = np.ones((1, 100), bool)
    real[0, 90:] = False
    r = np.random.default_rng(0).normal(0, 0.01, (1, 100, 3))
    r[0, 7, 1] = 0.5
    r[0, 95] = 9.0  # padding
    pix = np.abs(r).max(-1)[real]
    tau = max(6 * 1.4826 * np.median(pix), 5 / 255)
    want = np.sum(np.minimum(r[real] ** 2, tau ** 2))
    assert solve.robust_cost(r.reshape(-1), real) == pytest.approx(want)
    assert want == pytest.approx(np.sum(r[real] ** 2) - 0.25 + tau ** 2)


def test_lighting_basis_guess_finds_the_light_directions():
    p0 = tiny(6, num_lights=2, views=2, material={"ks": 0.0})
    static, data, renderer, values, imgs, cams = solve.prepare(p0.scene, p0.targets, cameras=p0.cameras)
    rd = data.render
    frame = data.frame
    g = P.lighting_basis_guess(rd.mesh.verts, rd.normals, rd.mesh.colors, np.asarray(data.target).reshape(-1, 3),
                               frame, 2)
    c = np.asarray(frame.center)
    unit = lambda x: (x - c) / np.linalg.norm(x - c, axis=-1, keepdims=True)  # noqa: E731
    cos = unit(g) @ unit(p0.truth.light_positions).T
    perm = R.assign(-cos)
    angles = np.degrees(np.arccos(np.clip(cos[np.arange(2), perm], -1, 1)))
    assert np.all(angles < 20), angles


@pytest.mark.slow
def test_soft_coverage_renderer_equals_render_and_fits():
    """coverage="soft": the fixed blend weights reproduce jaxshade.render(coverage="soft"); recovery is exact."""
    p0 = tiny(1, resolution=(24, 24))
    t = p0.truth_scene
    soft = js.Soft(mode="blur", sigma=0.5, gamma=0.05)
    r = objective.make_renderer(p0.scene, p0.cameras, coverage=soft)
    imgs = r.render(t.material, t.lights, t.ambient)
    targets = np.stack([np.asarray(js.render(t.replace(camera=c), coverage=soft)) for c in p0.cameras])
    np.testing.assert_allclose(imgs, targets, atol=2e-6)
    res = fitting.fit(p0.scene, targets, cameras=p0.cameras, coverage=soft, truth=p0, **FAST)
    assert res.loss < 1e-12 and res.report.success()

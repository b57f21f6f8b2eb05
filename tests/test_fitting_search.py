"""fitting: the search that knows light identity, the goodness-of-fit verdict, strict success, calibration,
and recovery of free light intensities and ambient.

The colored-light problems are :func:`fitting.problems.make_scene_problem` (a bumpy blob, three lights of
distinct colors 15 degrees apart, one 48 x 48 view); the others share the shape class of
tests/test_fitting.py (icosphere, two 32 x 32 views, one light).
"""
from __future__ import annotations

import os

import numpy as np
import pytest

import fitting
import jaxshade as js
from fitting import params as P
from fitting import problems, solve
from fitting import report as R
from jaxshade import OptionError

FAST = dict(steps=60, starts=8, keep=8, progress=False)


def tiny(seed=1, **kw):
    kw.setdefault("family", "icosphere")
    kw.setdefault("resolution", (32, 32))
    kw.setdefault("views", 2)
    kw.setdefault("num_lights", 1)
    return problems.make_problem(seed, **kw)


def colored(seed=0, num_lights=3, **kw):
    return problems.make_scene_problem(seed, mesh="blob", num_lights=num_lights, views=1, resolution=(48, 48), **kw)


def fit(pb, **kw):
    return fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, truth=pb, **{"progress": False, **kw})


def _unit(x, c):
    d = np.asarray(x, np.float64) - c
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------- the problems
def test_scene_problem_lights_are_colored_close_and_visible():
    pb = colored(3, num_lights=4, separation_deg=15.0)
    t = pb.truth
    np.testing.assert_allclose(t.light_intensities, problems.LIGHT_COLORS * 0.9 / 2.0, rtol=1e-6)
    c = pb.scene.mesh.verts.mean(0)
    u = _unit(t.light_positions, np.asarray(c))
    ang = np.degrees(np.arccos(np.clip(u @ u.T, -1, 1)))
    nearest = np.sort(ang + np.eye(4) * 1e3, axis=1)[:, 0]
    assert np.all(np.abs(nearest - 15.0) < 1.0), ang  # each light 15 degrees from its nearest neighbor
    assert pb.targets.shape == (1, 48, 48, 3)
    assert problems.make_scene_problem(3, mesh="blob", num_lights=2, colored=False, resolution=(48, 48)) \
        .truth.light_intensities.std(0).max() == 0


# ----------------------------------------------------------------------------- light identity
def test_assignments_all_permutations_then_sampled():
    assert P.assignments(3) == [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    assert len(P.assignments(4)) == 24
    five = P.assignments(5, limit=24, seed=1)
    assert len(five) == 24 == len(set(five)) and five[0] == (0, 1, 2, 3, 4)
    assert all(sorted(q) == list(range(5)) for q in five)


def test_distinct_lights():
    pb = colored(0)
    spec, values = P.make_spec(pb.scene, P.DEFAULT_FREE)
    assert P.distinct_lights(spec, values)
    spec_i, _ = P.make_spec(pb.scene, P.DEFAULT_FREE + ("light_intensities",))
    assert not P.distinct_lights(spec_i, values)  # free intensities: the lights are interchangeable
    white = tiny(2, num_lights=2)
    assert not P.distinct_lights(*P.make_spec(white.scene, P.DEFAULT_FREE))


def test_colored_guess_assigns_each_light_and_ranking_puts_it_first():
    """The colored lighting-basis guess puts every light near its own true light (lights 15 degrees apart),
    and the true assignment ranks first among all 3! assignments and their mirrors."""
    pb = colored(0)
    static, data, renderer, values, imgs, cams = solve.prepare(pb.scene, pb.targets, cameras=pb.cameras)
    surface, guess, cands = solve._light_guesses(static.spec, data, values, cams, seed=0)
    c = np.asarray(data.frame.center, np.float64)
    cos = np.sum(_unit(guess, c) * _unit(pb.truth.light_positions, c), axis=1)
    assert np.all(np.degrees(np.arccos(np.clip(cos, -1, 1))) < 16), cos
    assert len(cands) == 12
    best = cands[0]
    assert np.array_equal(best, guess)  # the guess's own assignment explains the diffuse shading best
    # a swapped assignment of the true positions explains the target worse than the true one
    rd = data.render
    tgt = np.take_along_axis(np.asarray(data.target), np.asarray(rd.slot)[..., None], axis=1).reshape(-1, 3)
    T = pb.truth.light_positions
    mis = P.diffuse_misfit(*surface, np.asarray(rd.mesh.colors), tgt, np.stack([T, T[[1, 0, 2]], T[[2, 1, 0]]]),
                           values["light_intensities"], values["ambient"])
    assert mis[0] < mis[1] and mis[0] < mis[2]


def test_three_colored_lights_recovered():
    """Three lights of distinct colors 15 degrees apart, one view: the fit before the assignment search
    settled in a local minimum (ka 37% off, kd 16% off and called identifiable); now every parameter is exact."""
    pb = colored(0)
    res = fit(pb)
    rep = res.report
    assert res.search["assignments"] == 12
    assert rep.verdict.converged, rep.verdict
    assert rep.success(), rep.failures()  # strict: every parameter, identifiable or not
    assert max(light.rel_error for light in rep.lights) < 1e-3
    assert max(e.rel_error for e in rep.estimates if e.name != "light_positions") < 1e-3


def test_dead_lights_found_and_moved():
    pb = tiny(3, views=1)
    static, data, renderer, values, imgs, cams = solve.prepare(pb.scene, pb.targets, cameras=pb.cameras)
    surface = (np.asarray(data.render.mesh.verts), np.asarray(data.render.normals))
    c = np.asarray(data.frame.center, np.float64)
    R_ = float(data.frame.radius)
    view = _unit(np.asarray(cams[0].eye), c)
    behind, front = c - 3 * R_ * view, c + 3 * R_ * view
    dead = P.dead_lights(np.stack([[behind, front]]), *surface)
    assert dead.tolist() == [[True, False]]
    pos, moved = P.revive_dead_lights(np.stack([[behind, front]]), surface, data.frame, preferred=None, seed=0)
    assert moved == 1 and not P.dead_lights(pos, *surface).any()
    np.testing.assert_array_equal(pos[0, 1], front)
    pref = np.stack([front + 0.1, front])
    pos, moved = P.revive_dead_lights(np.stack([[behind, front]]), surface, data.frame, preferred=pref)
    np.testing.assert_allclose(pos[0, 0], pref[0])
    # random starts are drawn with every light lit
    starts = P.light_starts(data.frame, cams, 2, 16, seed=0, surface=surface)
    assert not P.dead_lights(starts[2::2], *surface).any()


# ----------------------------------------------------------------------------- the verdict
def test_noise_estimate_from_the_target():
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:64, 0:64] / 64.0
    smooth = np.stack([0.5 + 0.3 * np.sin(3 * x + y), 0.4 + 0.2 * x * y, 0.6 - 0.2 * y * y], -1)
    mask = (x - 0.5) ** 2 + (y - 0.5) ** 2 < 0.2
    assert R.estimate_noise([smooth], [mask]) < 1e-3
    noisy = smooth + rng.normal(0, 0.01, smooth.shape)
    assert R.estimate_noise([noisy], [mask]) == pytest.approx(0.01, rel=0.1)
    eight = np.round(smooth * 255) / 255
    assert R.quantized([eight], [mask]) and not R.quantized([noisy], [mask])
    assert R.estimate_noise([eight], [mask]) >= R.QUANTIZATION_SIGMA


def test_residual_structure_tells_a_pattern_from_noise():
    rng = np.random.default_rng(1)
    keep = np.ones((64, 64), bool)
    white = rng.normal(0, 0.01, (64, 64, 3))
    smooth_rms, limit, corr = R.residual_structure([white], [keep])
    assert smooth_rms < limit and abs(corr) < 0.05
    y, x = np.mgrid[0:64, 0:64] / 64.0
    pattern = 0.01 * np.sin(4 * x)[..., None] * np.ones(3)
    smooth_rms, limit, corr = R.residual_structure([white + pattern], [keep])
    assert smooth_rms == pytest.approx(np.sqrt(np.mean(pattern ** 2)), rel=0.15) and smooth_rms > limit
    v = R.goodness_of_fit([white + pattern], [keep], [0.5 + white], [keep], noise=0.01)
    assert v.status == "suspect" and any("smooth pattern" in r for r in v.reasons)
    v = R.goodness_of_fit([white], [keep], [0.5 + white], [keep], noise=0.01)
    assert v.converged and not v.reasons
    v = R.goodness_of_fit([3 * white], [keep], [0.5 + white], [keep], noise=0.01)
    assert not v.converged and "times the noise level" in v.reasons[0]
    with pytest.raises(OptionError, match="noise must be"):
        R.goodness_of_fit([white], [keep], [white], [keep], noise=-1.0)


def test_structure_in_the_noise_estimate_does_not_hide_a_correlated_misfit():
    """A finely faceted target inflates the noise estimate (its Laplacian is structure, not noise); a fit
    whose residuals sit far below that estimate but form a pattern (neighbors correlated) is suspect, one
    whose residuals are white at the same level is not, and neither when the noise level is given."""
    rng = np.random.default_rng(3)
    keep = np.ones((64, 64), bool)
    target = 0.5 + 0.05 * rng.choice([-1.0, 1.0], (64, 64, 1)) * np.ones(3)  # a checker of facets
    assert R.estimate_noise([target], [keep]) > 0.04
    yy, xx = np.mgrid[0:64, 0:64]
    facets = ((yy // 3 + xx // 3) % 2 * 2 - 1.0)[..., None] * np.ones(3)  # a misfit constant on 3 x 3 facets
    white = rng.normal(0, 0.003, (64, 64, 3))
    v = R.goodness_of_fit([0.003 * facets], [keep], [target], [keep])
    assert v.status == "suspect" and any("correlated between neighboring pixels" in r for r in v.reasons), v
    assert v.correlation > 0.3 and v.residual_rms < 0.5 * v.noise
    assert R.goodness_of_fit([white], [keep], [target], [keep]).converged
    assert R.goodness_of_fit([0.003 * facets], [keep], [target], [keep], noise=0.04).converged
    # 8-bit targets: rounding alone leaves correlated residuals of ~QUANTIZATION_SIGMA; not a misfit
    eight = np.round(target * 255) / 255
    rounding = R.QUANTIZATION_SIGMA * facets
    assert R.goodness_of_fit([rounding], [keep], [eight], [keep]).converged
    assert not R.goodness_of_fit([3 * rounding], [keep], [eight], [keep]).converged


def _linear_fit(y, X):
    """Least squares of y [R] on X [R, p]: (coefficients, residuals fitted - y)."""
    beta = np.linalg.lstsq(X, y, rcond=None)[0]
    return beta, X @ beta - y


def test_block_sandwich_is_the_noise_covariance_for_noise_and_wider_for_a_missing_effect():
    """Linear least squares on a 64 x 64 image (8 x 8 blocks: 64 of them): a shading ramp and a constant.
    With independent noise the block sandwich equals sigma^2 (X^T X)^-1 to its own sampling spread; with an
    effect the model lacks (a smooth pattern of about the noise's size, which biases the ramp's coefficient
    by several of its standard errors) it is several times wider, and the model-error check names the
    coefficient; a model with the effect passes."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[0:64, 0:64] / 64.0
    pixel = np.arange(64 * 64)[None]
    blocks = R.pixel_blocks(pixel, [64])[::3]  # one entry per pixel here
    assert blocks.shape == (4096,) and np.unique(blocks).size == 64
    assert blocks[0] == blocks[7] != blocks[8] and blocks[7 * 64] == blocks[0] != blocks[8 * 64]
    ramp, const = (0.3 + 0.6 * xx * yy).ravel(), np.ones(4096)
    missing = (0.01 * np.cos(5 * xx) * np.sin(4 * yy + 1)).ravel()
    X = np.stack([ramp, const], 1)
    sigma = 0.01
    ratios = []
    for seed in range(20):
        noise = np.random.default_rng(seed).normal(0, sigma, 4096)
        _, r = _linear_fit(0.5 * ramp + 0.2 + noise, X)
        C, count = R.block_sandwich(X, r, blocks)
        ratios.append(np.sqrt(np.diag(C) / (np.var(r) * np.diag(np.linalg.inv(X.T @ X)))))
    assert count == 64
    ratios = np.asarray(ratios)
    assert 0.8 < np.median(ratios) < 1.2 and ratios.max() < R.PATTERN_RATIO
    noise = rng.normal(0, sigma, 4096)
    beta, r = _linear_fit(0.5 * ramp + 0.2 + missing + noise, X)
    se = np.sqrt(np.var(r) * np.diag(np.linalg.inv(X.T @ X)))
    assert abs(beta[0] - 0.5) > 4 * se[0]  # the missing effect biases the ramp's coefficient
    C, _ = R.block_sandwich(X, r, blocks)
    assert np.sqrt(C[0, 0]) > 2.5 * se[0]
    noise_tol = R.Z95 * se / 0.002  # a tolerance of 0.002 on both
    robust_tol = R.Z95 * np.sqrt(np.diag(C)) / 0.002
    reason = R._pattern_reason(["ramp", "constant"], robust_tol, noise_tol, R.PATTERN_RATIO)
    assert reason is not None and "ramp +-" in reason
    _, r = _linear_fit(0.5 * ramp + 0.2 + missing + noise, np.stack([ramp, const, missing], 1))
    C, _ = R.block_sandwich(X, r, blocks)
    assert R._pattern_reason(["ramp", "constant"], R.Z95 * np.sqrt(np.diag(C)) / 0.002, noise_tol,
                             R.PATTERN_RATIO) is None


def test_a_few_pixels_another_renderer_drew_differently_do_not_bend_the_fit():
    """Silhouette pixels of the target replaced (another rasterizer's edge rule): the refinement leaves them
    out and keeps that point, though bending the parameters toward them lowers the full image error."""
    pb = tiny(2)
    targets = np.array(pb.targets)
    for v, cam in enumerate(pb.cameras):
        inside = np.asarray(js.rasterize(pb.truth_scene.mesh, cam).mask)
        interior = np.roll(inside, 1, 0) & np.roll(inside, -1, 0) & np.roll(inside, 1, 1) & np.roll(inside, -1, 1)
        edge = inside & ~interior
        for i, j in np.argwhere(edge)[::7][:4]:
            targets[v, i, j] = 1.0
    rep = fitting.fit(pb.scene, targets, cameras=pb.cameras, truth=pb, **FAST).report
    assert rep.excluded >= 4 and rep.success(), rep.failures()
    assert max(e.rel_error for e in rep.estimates if e.name != "light_positions") < 2e-3


def test_eight_bit_targets_carry_the_rounding_error_in_the_intervals(monkeypatch):
    """8-bit targets: rounding is shared by pixels of equal value and does not average out. The older
    assignment mesh (tests/data) with one white light at 96^2 has a flat ambient-only region of ~14 levels,
    whose rounding moves ka by 3.2%: taken for white noise, that was a confident miss at 26 standard errors.
    The report's standard errors now include the rounding's effect (patterns drawn from the model image)."""
    old = js.load_classic_npy(os.path.join(os.path.dirname(__file__), "data", "old_h3_2023.npy"), resolution=(8, 8))
    pb = problems.make_scene_problem(29, mesh=("old_h3_2023", np.asarray(old.mesh.verts), np.asarray(old.mesh.faces)),
                                     num_lights=1, views=1, separation_deg=15.0, colored=False, resolution=(96, 96))
    eight = np.round(np.asarray(pb.targets, np.float64) * 255) / 255
    rep = fitting.fit(pb.scene, eight, cameras=pb.cameras, truth=pb, **FAST).report
    assert rep["ka"].rel_error > 0.02  # the rounding's bias is real ...
    assert rep.confident_misses() == []  # ... and the report says how large it can be
    for e in rep.estimates:
        assert abs(e.value - e.truth) <= 4 * e.se, e
    real = np.ones((2, 5), bool)
    assert R.quantization_patterns(np.full((2, 5, 3), 0.3), np.full((2, 5, 3), 0.3), real) is None
    S = R.quantization_patterns(np.full((2, 5, 3), 77 / 255), np.full((2, 5, 3), 0.3), real, samples=8)
    assert S.shape == (30, 8) and np.abs(S).max() <= 0.5 / 255 / np.sqrt(8) + 1e-12
    monkeypatch.setattr(solve, "_systematic", lambda *a: None)  # the same fit, rounding taken for white noise
    white = fitting.fit(pb.scene, eight, cameras=pb.cameras, truth=pb, **FAST).report
    assert "ka" in white.confident_misses() and rep["ka"].se > 5 * white["ka"].se


def test_stuck_fit_is_suspect_and_calls_nothing_identifiable():
    """No optimization from the default start: the report says the fit failed instead of reporting it."""
    pb = tiny(1)
    res = fit(pb, steps=0, refine=0, starts=1)
    rep = res.report
    assert rep.verdict.status == "suspect" and rep.verdict.reasons
    assert not any(e.identifiable for e in rep.estimates) and not any(light.identifiable for light in rep.lights)
    assert rep.confident_misses() == [] and not rep.success()
    assert "SUSPECT" in str(rep) and rep.to_dict()["verdict"]["status"] == "suspect"
    good = fit(pb, **FAST).report
    assert good.verdict.converged and good.identifiable("kd") and good.success()


def test_stuck_fit_with_a_given_noise_level():
    pb = tiny(7, noise=0.01)
    rep = fit(pb, steps=0, refine=0, starts=1, noise=0.01).report
    assert rep.verdict.status == "suspect" and rep.verdict.noise_source == "given"
    rep = fit(pb, noise=0.01, **FAST).report
    assert rep.verdict.converged and rep.verdict.noise == 0.01
    assert rep.verdict.residual_rms == pytest.approx(0.01, rel=0.1)


def test_failures_are_strict_unless_unidentifiable_at_the_truth():
    """No highlight (ks = 0): n is flagged by the fit, and the truth's own Jacobian agrees; only then is
    its error exempt."""
    pb = tiny(4, material={"ks": 0.0})
    rep = fit(pb, **FAST).report
    assert not rep["n"].identifiable
    at_truth = solve.truth_report(pb.scene, pb.targets, pb, cameras=pb.cameras)
    assert "n" in at_truth.unidentifiable() and "kd" not in at_truth.unidentifiable()
    assert any(f.startswith("n:") for f in rep.failures()) and not rep.success()
    assert rep.success(exempt=at_truth.unidentifiable())


def test_confident_miss_counted():
    pb = tiny(1)
    rep = fit(pb, **FAST).report
    wrong = R.Truth.of({**pb.truth.__dict__, "kd": np.asarray(pb.truth.kd * 1.2)})
    rep_w = rep.compare(wrong)
    assert "kd" in rep_w.confident_misses() and "kd" in " ".join(rep_w.failures())
    assert rep.compare(pb).confident_misses() == []


@pytest.mark.slow
def test_intervals_calibrated_on_converged_noisy_fits():
    """Noise sigma 0.01, default free set: the 95% intervals of the converged fits cover the truth ~95%."""
    covered, verdicts = [], []
    for seed in range(20, 36):
        pb = tiny(seed, noise=0.01)
        rep = fit(pb, **FAST).report
        verdicts.append(rep.verdict.converged)
        if rep.verdict.converged:
            covered += [e.covered for e in rep.estimates if e.identifiable]
    assert sum(verdicts) >= 14, verdicts
    assert len(covered) >= 80
    assert 0.88 <= np.mean(covered) <= 0.99, np.mean(covered)


# ----------------------------------------------------------------------------- free intensities and ambient
def _fixed_truth(pb, free):
    t = pb.truth
    return {k: getattr(t, k) for k in ("ka", "kd", "ks", "n", "light_positions", "light_intensities", "ambient")
            if k not in free}


@pytest.mark.parametrize("free", [("light_intensities",), ("ambient",)])
def test_intensities_or_ambient_alone_recovered(free):
    pb = tiny(2, num_lights=2)
    rep = fit(pb, free=free, fixed=_fixed_truth(pb, free), **FAST).report
    assert rep.verdict.converged
    for e in rep.estimates:
        assert e.identifiable and e.rel_error < 1e-4, (e.label, e.rel_error)


def test_colored_intensities_with_positions_recovered():
    """Two lights of different colors: their positions and RGB intensities (material known)."""
    pb = colored(5, num_lights=2, separation_deg=40.0)
    free = ("light_positions", "light_intensities")
    rep = fit(pb, free=free, fixed=_fixed_truth(pb, free)).report
    assert rep.verdict.converged, rep.verdict
    assert rep.success(), rep.failures()
    ints = [e for e in rep.estimates if e.name == "light_intensities"]
    assert max(e.rel_error for e in ints) < 1e-3


def test_ambient_with_positions_recovered():
    pb = tiny(3, num_lights=2)
    free = ("light_positions", "ambient")
    rep = fit(pb, free=free, fixed=_fixed_truth(pb, free), **FAST).report
    assert rep.verdict.converged
    assert rep["ambient"].identifiable and rep["ambient"].rel_error < 1e-4
    assert max(light.rel_error for light in rep.lights) < 1e-3


def test_swapped_interchangeable_lights_are_the_same_solution():
    """Two white lights swapped explain the images equally: not 'another start' for the verdict's gap."""
    pb = tiny(2, num_lights=2)
    spec, _ = P.make_spec(pb.scene, P.DEFAULT_FREE)
    t = pb.truth
    phi = np.concatenate([np.ravel(t.ka), np.ravel(t.kd), np.ravel(t.ks), np.ravel(t.n),
                          t.light_positions.reshape(-1)])
    swapped = phi.copy()
    swapped[4:] = t.light_positions[::-1].reshape(-1)
    np.testing.assert_allclose(solve._match_lights_to(spec, swapped, phi, True), phi)
    np.testing.assert_allclose(solve._match_lights_to(spec, swapped, phi, False), swapped)


@pytest.mark.parametrize("answers", ["differ", "agree"])
def test_suspect_fit_restarts_with_the_next_seed(monkeypatch, answers):
    """restarts=4 (the default): a suspect verdict runs the search again with seed + 1, up to four times; the
    lowest loss is kept. When two restarts in a row end where the search before them did, the search is not
    what is wrong, and the restarts stop (here every round reaches the same point: "agree")."""
    pb = tiny(1)
    seeds, starts = [], []
    real = solve.fit_steps

    def spy(*a, **k):
        seeds.append(k.get("seed"))
        starts.append(k.get("starts"))
        return real(*a, **k)

    # the rounds' own results, with losses set so that neither the first nor the last round is the lowest
    # (from this start every round reaches the same point, so the real losses could not tell)
    own, losses = [], [0.5, 0.3, 0.1, 0.4, 0.2]
    real_result = solve._result

    def result_spy(*a, **k):
        r = real_result(*a, **k)
        if len(own) < len(losses):
            r.loss = losses[len(own)]
            own.append(r)
        return r

    monkeypatch.setattr(solve, "fit_steps", spy)
    monkeypatch.setattr(solve, "_result", result_spy)
    if answers == "differ":
        monkeypatch.setattr(solve, "_same_answer", lambda *a: False)
    # steps=2 from the default start: far from converged, so suspect, then restarts
    res = solve.run_steps(solve.fit_steps(pb.scene, pb.targets, cameras=pb.cameras, truth=pb, progress=False,
                                          steps=2, starts=2, keep=2, refine=0, seed=5))
    rounds = 5 if answers == "differ" else 1 + solve.SAME_ANSWERS
    assert seeds == list(range(5, 5 + rounds)) and starts == [2] * rounds and res.search["restarts"] == rounds - 1
    assert len(own) == rounds and res is own[2] and res.loss == 0.1  # the lowest loss is kept
    none = fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, progress=False, steps=2, starts=2, keep=2, refine=0,
                       restarts=0)
    assert none.search["restarts"] == 0 and not none.report.verdict.converged
    with pytest.raises(OptionError, match="restarts"):
        fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, restarts=-1)


@pytest.fixture
def step_kinds(monkeypatch):
    """[[the kind of each program step run] per fit]: a spy on ``solve._run_step``; append [] before each fit."""
    runs = []
    real = solve._run_step

    def spy(step):
        runs[-1].append(step.kind)
        return real(step)

    monkeypatch.setattr(solve, "_run_step", spy)
    return runs


def _noisy_tiny():
    """:func:`tiny` (3 views) and its targets with Gaussian noise of 0.01."""
    pb = tiny(3)
    rng = np.random.default_rng(0)
    return pb, [t + rng.normal(0.0, 0.01, t.shape) for t in pb.targets]


def _largest_gap(a, b, pb) -> float:
    """The largest difference of two fits' free parameters, each in units of its tolerance scale."""
    pa, pb_ = (r.spec.flatten({k: np.asarray(v) for k, v in r.physical.items()}) for r in (a, b))
    scale = R._scales(a.spec, np.asarray(pb_, np.float64), np.asarray(P.object_frame(pb.scene).center))
    return float(np.max(np.abs(np.asarray(pa) - np.asarray(pb_)) / scale))


def test_refinement_stops_at_a_step_no_report_resolves(monkeypatch, step_kinds):
    """The refinement stops once its next Gauss-Newton step moves every parameter by less than
    solve.STEP_TOLERANCE of its tolerance: on noisy targets the iterations before it stalled on steps far
    below the tolerances (and their rejected trials), each a Jacobian; the answer is the same to a small
    fraction of the tolerances."""
    pb, noisy = _noisy_tiny()
    results = []
    for tol in (solve.STEP_TOLERANCE, 0.0):  # 0: the rule off (the old stopping tests only)
        monkeypatch.setattr(solve, "STEP_TOLERANCE", tol)
        step_kinds.append([])
        results.append(fitting.fit(pb.scene, noisy, cameras=pb.cameras, truth=pb, refine=40, restarts=0, **FAST))
    new, old = results
    counts = [kinds.count("jacobian") for kinds in step_kinds]
    assert counts[0] < counts[1], counts  # measured: 19 Jacobians against 42 (4 and 5 iterations)
    assert _largest_gap(new, old, pb) < 0.05
    assert abs(new.loss - old.loss) <= 1e-6 * old.loss  # measured: 1e-8 of it


def test_trials_by_their_residuals_reach_the_same_answer(monkeypatch, step_kinds):
    """With ``solve.TRIAL_PROGRAM_SAMPLES`` at or below the fit's samples, a Levenberg-Marquardt trial runs the
    residual program and an accepted one the Jacobian program: the same steps (their residuals are the Jacobian
    program's to rounding), so the same answer, with fewer Jacobians (one per accepted step and the start)."""
    pb, noisy = _noisy_tiny()
    results = []
    for threshold in (0, 10 ** 9):  # every fit; none (a Jacobian per trial)
        monkeypatch.setattr(solve, "TRIAL_PROGRAM_SAMPLES", threshold)
        step_kinds.append([])
        results.append(fitting.fit(pb.scene, noisy, cameras=pb.cameras, truth=pb, refine=40, restarts=0, **FAST))
    by_residuals, by_jacobians = results
    kinds = step_kinds
    assert "residuals" in kinds[0] and "residuals" not in kinds[1]
    assert kinds[0].count("jacobian") < kinds[1].count("jacobian")
    # every trial is one program call either way: a rejected one a residual, an accepted one both
    assert kinds[0].count("residuals") + kinds[0].count("jacobian") > kinds[1].count("jacobian")
    assert by_residuals.iterations == by_jacobians.iterations
    assert by_residuals.loss == pytest.approx(by_jacobians.loss, rel=1e-6)
    assert _largest_gap(by_residuals, by_jacobians, pb) < 1e-3

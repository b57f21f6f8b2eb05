"""Accuracy versus time: soft coverage, supersampling, float32 vs float64, scaling.

    python benchmarks/accuracy_vs_time.py [--quick] [--only SECTION[,SECTION]] [--out benchmarks/results]

Sections (each writes ``accuracy_<section>.md`` / ``.json`` and PNG plots into
``--out``; ``accuracy_vs_time.md`` is then rebuilt from every section report
present there, so ``--only`` refreshes one section and keeps the others):

* ``soft``: soft coverage on the cat scene, sigma (edge softness, px) x support
  eps. There is no top-K truncation in jaxshade's soft path: every fragment
  within the support radius ``r = sigma ln((1 - eps) / eps)`` is blended, so
  eps is the K knob; the *effective K* reported is the measured mean number of
  live fragments (mask > 0) per covered pixel (and its maximum). Error is
  against the hard render of the same scene: mean |difference| over all pixels
  and channels, and the mean and max over *interior* pixels (covered in the hard
  image, more than 2 px from any uncovered pixel). Time: warm forward render,
  and forward + backward of an L2 image loss w.r.t. the vertex positions.
* ``supersampling``: the hard render at f x the resolution, box-downsampled
  (inside the jitted program), f = 1, 2, 3, 4, 8, against a 16x reference.
  Edge pixels: the pixels whose 16 x 16 reference block mixes covered and
  uncovered samples or spans a depth jump over 2 % of the mesh's depth range
  (silhouettes and occlusion boundaries). Error: mean |difference| per pixel
  (over channels) on edge pixels (mean and max) and over all pixels.
* ``dtype``: float32 versus float64, each in its own subprocess (x64 is
  enabled only in the float64 one). Image error: the float32 render minus the
  float64 render of the same (float32-representable) scene. Gradient error: of
  a fixed random linear image functional ``sum(W * image) / pixels``, the
  relative error ``|a - g| / |g|`` of autodiff's directional derivatives ``a``
  against float64 central finite differences ``g`` -- for the material
  (ka, kd, ks, n; hard coverage, cat scene), the light positions (hard, cat)
  and the vertex positions (soft coverage, 3 random directions, icosphere). The FD column is the FD's
  own floor (step h versus h / 4).
* ``scaling``: warm time and peak memory versus triangles (icospheres, 1k to
  1.3M at 512^2; soft up to 80k) and versus pixels (128^2 to 2048^2; soft up to
  1024^2; 20k-triangle icosphere),
  for the hard forward render and the soft forward + backward (w.r.t.
  vertices). Memory: XLA's memory analysis of the compiled program
  (arguments + outputs + temporaries) and the growth of the process's RSS
  during that point (peak, reset before the point, minus the RSS before). Growth exponent: the
  least-squares slope of log(y) against log(size) over all points.

Times are medians of warm calls of compiled programs (``jax.jit``; plans
computed beforehand, as ``jaxshade.render`` does); compile time is lowering +
XLA compilation.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import compile_s, machine_stamp, md_table, program_bytes, sphere_scene, write_report  # noqa: E402

SECTIONS = ("soft", "supersampling", "dtype", "scaling")
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


# ----------------------------------------------------------------------------- helpers
def measure(fn, *args, repeats: int, budget_s: float = 4.0):
    """Compile ``jax.jit(fn)`` for ``args``; return (compile s, warm ms median, compiled).

    The first call warms up; slow programs then get fewer timed calls (at least 3) so a point costs
    about ``budget_s``."""
    import jax

    import jaxshade as js

    c_s, compiled = compile_s(jax.jit(fn, compiler_options=js.compiler_options()), *args)
    t = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    reps = max(3, min(repeats, int(budget_s / max(time.perf_counter() - t, 1e-6))))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(time.perf_counter() - t)
    return c_s, 1e3 * statistics.median(ts), compiled


def slope(xs, ys) -> float:
    """Least-squares slope of log(ys) against log(xs)."""
    return float(np.polyfit(np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float)), 1)[0])


def _status_mb(field: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def reset_peak_rss() -> float:
    """Reset the process's peak RSS to its current RSS (Linux; elsewhere a no-op); return the current RSS, MiB."""
    try:  # writing 5 to clear_refs resets VmHWM
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass
    return _status_mb("VmRSS") or 0.0


def peak_rss_mb() -> float:
    from _common import max_rss_mb

    return _status_mb("VmHWM") or max_rss_mb()


def pixel_error(img, ref):
    """float [M, N]: |img - ref| averaged over the channels."""
    return np.abs(np.asarray(img, np.float64) - np.asarray(ref, np.float64)).mean(-1)


def erode(mask, k: int):
    """Pixels of ``mask`` more than ``k`` pixels (Chebyshev) from any pixel outside it (or the image)."""
    m = np.pad(mask, k, constant_values=False)
    out = np.ones_like(mask)
    M, N = mask.shape
    for di in range(2 * k + 1):
        for dj in range(2 * k + 1):
            out &= m[di:di + M, dj:dj + N]
    return out


def with_verts(scene, verts):
    return scene.replace(mesh=scene.mesh.replace(verts=verts))


def figure(ncols: int, title: str, nrows: int = 1):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.2 * nrows), squeeze=False)
    fig.suptitle(title, fontsize=12)
    return fig, axes.ravel()


def save(fig, out_dir, name, stamp, legend_size=7):
    """Grid and legend on every panel, the machine stamp at the bottom; write ``out_dir/name``; return ``name``."""
    for a in fig.axes:
        a.grid(True, which="both", alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=legend_size)
    fig.text(0.01, 0.005, stamp, fontsize=6, color="0.4")
    fig.tight_layout(rect=(0, 0.025, 1, 0.95))
    fig.savefig(os.path.join(out_dir, name), dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return name


def report(ctx, name, title, intro, tables, plots, data):
    """Write ``accuracy_<name>.md`` (stamped, with the command and the plots) and its json."""
    cmd = f"python benchmarks/accuracy_vs_time.py --only {name}" + (" --quick" if ctx.quick else "")
    quick = "QUICK (smoke) RUN: sizes reduced, timings meaningless. " if ctx.quick else ""
    body = "\n\n".join(tables) + "\n\n" + "\n".join(f"![{p}]({p})" for p in plots)
    write_report(os.path.join(ctx.out, f"accuracy_{name}.md"), title, ctx.stamp,
                 f"{quick}{intro}\n\nCommand: `{cmd}` (or every section: "
                 "`python benchmarks/accuracy_vs_time.py`).", body)
    with open(os.path.join(ctx.out, f"accuracy_{name}.json"), "w") as f:
        json.dump(dict(stamp=ctx.stamp, command=cmd, quick=ctx.quick, **data), f, indent=1, default=float)


def combine(out_dir, stamp):
    """Rebuild ``accuracy_vs_time.md`` from the section reports in ``out_dir``."""
    parts = []
    for name in SECTIONS:
        path = os.path.join(out_dir, f"accuracy_{name}.md")
        if os.path.exists(path):
            with open(path) as f:
                text = f.read()
            parts.append("#" + text if text.startswith("# ") else text)  # the section title one level down
    text = ("# Accuracy versus time\n\nAssembled " + stamp.rsplit(";", 1)[-1].strip() + " from the section reports "
            "below (each carries its own machine stamp and command). Regenerate everything with "
            "`python benchmarks/accuracy_vs_time.py`.\n\n" + "\n".join(parts))
    with open(os.path.join(out_dir, "accuracy_vs_time.md"), "w") as f:
        f.write(text)


# ----------------------------------------------------------------------------- soft coverage
def section_soft(ctx):
    import jax
    import jax.numpy as jnp

    import jaxshade as js

    res = 48 if ctx.quick else 256
    # sigma x eps: the default eps gets the finest sigma sweep; a point whose live fragments exceed
    # --max-fragments is planned (its K reported) but not rendered or timed
    grid = ({1e-2: (0.1, 0.5)} if ctx.quick else
            {1e-2: (0.1, 0.3, 1.0, 2.0), 1e-3: (0.05, 0.1, 0.3, 1.0, 2.0), 1e-4: (0.1, 0.3, 1.0, 2.0)})
    epss = tuple(grid)
    scene = js.cat_scene((res, res))
    M, N = scene.camera.resolution
    hard = np.asarray(js.render(scene))
    interior = erode(np.asarray(js.rasterize(scene.mesh, scene.camera).face_id) >= 0, 2)
    target = jnp.asarray(hard)
    rows, data, skipped = [], [], []
    hplan = js.plan_raster(scene.mesh, scene.camera)
    h_c, h_ms, _ = measure(lambda v: js.render(with_verts(scene, v), plan=hplan), scene.mesh.verts, repeats=ctx.repeats)
    h_cb, h_bms, _ = measure(jax.grad(lambda v: jnp.mean((js.render(with_verts(scene, v), plan=hplan) - target) ** 2)),
                             scene.mesh.verts, repeats=ctx.repeats)
    for eps in epss:
        for sigma in grid[eps]:
            soft = js.Soft(mode="blur", sigma=sigma, eps=eps)
            plan = js.plan_raster(scene.mesh, scene.camera, soft=soft)
            if plan.fragments > ctx.max_fragments:
                skipped.append((sigma, eps, plan.fragments))
                print("soft: skipped", skipped[-1], flush=True)
                continue
            img, frags = js.render_with_fragments(scene, coverage=soft, plan=plan)
            live = np.asarray(frags.mask) > 0
            counts = np.bincount(np.asarray(frags.pixel)[live], minlength=M * N + 1)[:M * N]
            covered = counts > 0
            err = pixel_error(img, hard)

            def fwd(v, soft=soft, plan=plan):
                return js.render(with_verts(scene, v), coverage=soft, plan=plan)

            def loss(v, fwd=fwd):
                return jnp.mean((fwd(v) - target) ** 2)

            c_f, f_ms, _ = measure(fwd, scene.mesh.verts, repeats=ctx.repeats)
            c_b, b_ms, _ = measure(jax.grad(loss), scene.mesh.verts, repeats=ctx.repeats)
            d = dict(sigma=sigma, eps=eps, support_px=soft.support(), k_mean=float(counts[covered].mean()),
                     k_max=int(counts.max()), fragments=int(live.sum()), capacity=plan.fragments,
                     mean_abs=float(err.mean()), interior_mean=float(err[interior].mean()),
                     interior_max=float(err[interior].max()), fwd_ms=f_ms, fwdbwd_ms=b_ms, compile_s=[c_f, c_b])
            data.append(d)
            rows.append((f"{sigma:g}", f"{eps:g}", f"{d['support_px']:.2f}", f"{d['k_mean']:.1f}", d["k_max"],
                         f"{d['mean_abs']:.4f}", f"{d['interior_mean']:.4f}", f"{d['interior_max']:.3f}",
                         f"{f_ms:.1f}", f"{b_ms:.1f}", f"{c_f:.1f} / {c_b:.1f}"))
            print("soft", rows[-1], flush=True)
    rows += [(f"{sg:g}", f"{e:g}", f"{js.Soft(mode='blur', sigma=sg, eps=e).support():.2f}",
              f"not run: plan needs {n} live fragments (> --max-fragments)", "-", "", "", "", "", "", "")
             for sg, e, n in skipped]
    rows.append(("hard", "-", "0", "1", 1, "0", "0", "0", f"{h_ms:.1f}", f"{h_bms:.1f}", f"{h_c:.1f} / {h_cb:.1f}"))
    table = md_table(["sigma px", "eps", "support r px", "effective K (mean live frags / covered px)", "max K",
                      "mean abs err (all px)", "mean abs err (interior)", "max abs err (interior)", "forward ms",
                      "fwd+bwd ms (w.r.t. vertices)", "compile s (fwd / fwd+bwd)"], rows)

    fig, ax = figure(2, f"Soft coverage vs hard: cat scene {M}x{N}, gamma = {js.Soft(mode='blur').gamma}", nrows=2)
    for eps, color in zip(epss, ("C0", "C1", "C2")):
        ds = [d for d in data if d["eps"] == eps]
        s = [d["sigma"] for d in ds]
        ax[0].plot(s, [d["mean_abs"] for d in ds], "o-", color=color, label=f"eps={eps:g}: mean, all pixels")
        ax[0].plot(s, [d["interior_max"] for d in ds], "s--", color=color, label=f"eps={eps:g}: max, interior")
        ax[1].plot(s, [d["k_mean"] for d in ds], "o-", color=color, label=f"eps={eps:g}: mean")
        ax[1].plot(s, [d["k_max"] for d in ds], "s--", color=color, label=f"eps={eps:g}: max")
        ax[2].plot(s, [d["fwd_ms"] for d in ds], "o-", color=color, label=f"eps={eps:g}: forward")
        ax[2].plot(s, [d["fwdbwd_ms"] for d in ds], "s--", color=color, label=f"eps={eps:g}: fwd+bwd")
        ax[3].plot([d["fwdbwd_ms"] for d in ds], [d["mean_abs"] for d in ds], "o-", color=color, label=f"eps={eps:g}")
        for d in ds:
            ax[3].annotate(f"{d['sigma']:g}", (d["fwdbwd_ms"], d["mean_abs"]), fontsize=7, xytext=(3, 3),
                           textcoords="offset points")
    ax[2].axhline(h_ms, color="k", lw=0.8, label="hard forward")
    ax[2].axhline(h_bms, color="k", lw=0.8, ls="--", label="hard fwd+bwd")
    for a, yl, t in ((ax[0], "|soft - hard| (image units, 0..1)", "Image error vs sigma"),
                     (ax[1], "live fragments per covered pixel", "Effective K vs sigma (no truncation)"),
                     (ax[2], "warm time (ms)", "Time vs sigma")):
        a.set(xscale="log", yscale="log", xlabel="sigma (pixels)", ylabel=yl, title=t)
    ax[3].set(xscale="log", yscale="log", xlabel="forward+backward warm time (ms)",
              ylabel="mean |soft - hard|, all pixels", title="Error vs time (labels: sigma px)")
    plots = [save(fig, ctx.out, "accuracy_soft.png", ctx.stamp, legend_size=6)]
    report(ctx, "soft", "Soft coverage: sigma and support versus error and time",
           f"Cat scene ({scene.mesh.num_faces} triangles) at {M}x{N}, Phong, combined terms, "
           f"Soft(mode='blur', sigma, gamma={js.Soft(mode='blur').gamma}, eps). Every fragment within the support "
           "radius r = sigma ln((1-eps)/eps) is blended "
           "(no top-K): effective K is measured, not set. Error against the hard render; interior = hard-covered "
           "pixels more than 2 px from any uncovered pixel. Backward: gradient of the mean squared difference to the "
           "hard image w.r.t. the vertex positions. Last row: the hard path for comparison.", [table], plots,
           dict(resolution=[M, N], points=data, skipped=skipped, hard=dict(fwd_ms=h_ms, fwdbwd_ms=h_bms)))


# ----------------------------------------------------------------------------- supersampling
def section_supersampling(ctx):
    import jax

    import jaxshade as js

    base = 32 if ctx.quick else 128
    factors = (1, 2, 4) if ctx.quick else (1, 2, 3, 4, 8)
    ref_f = 8 if ctx.quick else 16
    scene0 = js.cat_scene((base, base))

    def at(f):
        return scene0.replace(camera=scene0.camera.replace(resolution=(base * f, base * f)))

    def program(f):
        sc = at(f)
        plan = js.plan_raster(sc.mesh, sc.camera)

        def fn(s):
            return js.render(s, plan=plan).reshape(base, f, base, f, 3).mean(axis=(1, 3))

        return sc, fn

    ref_scene, ref_fn = program(ref_f)
    ref = np.asarray(jax.jit(ref_fn)(ref_scene))
    frags = js.rasterize(ref_scene.mesh, ref_scene.camera)
    fid = np.asarray(frags.face_id).reshape(base, ref_f, base, ref_f)
    depth = np.asarray(frags.depth).reshape(base, ref_f, base, ref_f)
    cov = (fid >= 0).mean(axis=(1, 3))
    z_lo = np.where(fid >= 0, depth, np.inf).min(axis=(1, 3))
    z_hi = np.where(fid >= 0, depth, -np.inf).max(axis=(1, 3))
    covered_z = depth[fid >= 0]
    jump = 0.02 * (covered_z.max() - covered_z.min())
    edge = ((cov > 0) & (cov < 1)) | ((cov > 0) & (z_hi - z_lo > jump))
    rows, data = [], []
    for f in factors:
        sc, fn = program(f)
        c_s, ms, compiled = measure(fn, sc, repeats=ctx.repeats)
        err = pixel_error(compiled(sc), ref)
        d = dict(factor=f, render_px=base * f, edge_mean=float(err[edge].mean()), edge_max=float(err[edge].max()),
                 all_mean=float(err.mean()), ms=ms, compile_s=c_s)
        data.append(d)
        rows.append((f, f"{base * f}^2", f"{d['edge_mean']:.4f}", f"{d['edge_max']:.3f}", f"{d['all_mean']:.5f}",
                     f"{ms:.1f}", f"{c_s:.2f}"))
        print("supersampling", rows[-1], flush=True)
    table = md_table(["factor", "rendered at", "edge mean abs err", "edge max abs err", "all-pixel mean abs err",
                      "warm ms (render + downsample)", "compile s"], rows)
    fig, ax = figure(2, f"Supersampled hard render vs {ref_f}x reference: cat scene at {base}x{base}")
    fs = [d["factor"] for d in data]
    for key, lab, st in (("edge_mean", "edge pixels: mean", "o-"), ("edge_max", "edge pixels: max", "s--"),
                         ("all_mean", "all pixels: mean", "^-")):
        ax[0].plot(fs, [d[key] for d in data], st, label=f"{lab} (slope {slope(fs, [d[key] for d in data]):.2f})")
        ax[1].plot([d["ms"] for d in data], [d[key] for d in data], st, label=lab)
    for d in data:
        ax[1].annotate(f"{d['factor']}x", (d["ms"], d["edge_mean"]), fontsize=7, xytext=(3, 3),
                       textcoords="offset points")
    ax[0].set(xscale="log", yscale="log", xlabel="supersampling factor (per axis)", ylabel="|image - reference| (0..1)",
              title="Error vs factor")
    ax[0].set_xticks(fs, [str(f) for f in fs])
    ax[1].set(xscale="log", yscale="log", xlabel="warm time, render + box downsample (ms)",
              ylabel="|image - reference| (0..1)", title="Error vs time (labels: factor)")
    plots = [save(fig, ctx.out, "accuracy_supersampling.png", ctx.stamp)]
    report(ctx, "supersampling", "Antialiasing by supersampling: factor versus edge error and time",
           f"Cat scene at {base}x{base}: the hard Phong render at factor x the resolution, box-downsampled inside the "
           f"compiled program, against a {ref_f}x reference. Edge pixels ({int(edge.sum())} of {base * base}): the "
           f"reference block mixes covered and uncovered samples or spans a depth jump over 2 % of the depth range.",
           [table], plots, dict(base=base, reference_factor=ref_f, edge_pixels=int(edge.sum()), points=data))


# ----------------------------------------------------------------------------- float32 vs float64
def dtype_worker(dtype: str, out_path: str, quick: bool, repeats: int):
    """One dtype, in its own process: images, autodiff and (float64) finite-difference directional derivatives,
    times. Six compiled programs: hard and soft forward, the gradients w.r.t. (material, lights) and vertices,
    and (float64 only) the two functionals for the differences."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    import jaxshade as js
    from jaxshade.render import cast_scene

    res = 32 if quick else 128
    scene = cast_scene(js.cat_scene((res, res)), jnp.dtype(dtype))  # hard coverage
    sphere = cast_scene(sphere_scene(2 if quick else 4, res), jnp.dtype(dtype))  # soft coverage (see DTYPE_INTRO)
    soft = js.Soft()
    hplan = js.plan_raster(scene.mesh, scene.camera)
    splan = js.plan_raster(sphere.mesh, sphere.camera, soft=soft, headroom=1.25)
    W = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (res, res, 3)), dtype)
    mat0, mat_un = ravel_pytree(scene.material)
    light0, verts0 = scene.lights.positions.ravel(), sphere.mesh.verts.ravel()

    def hard_scene(m, lp):
        return scene.replace(material=mat_un(m), lights=js.PointLights(lp.reshape(-1, 3), scene.lights.intensities))

    def hard_img(s):
        return js.render(s, plan=hplan)

    def soft_img(s):
        return js.render(s, coverage=soft, plan=splan)

    def hard_functional(m, lp):  # the linear functional sum(W * image) / pixels
        return jnp.sum(W * hard_img(hard_scene(m, lp))) / res ** 2

    def soft_functional(v):
        return jnp.sum(W * soft_img(with_verts(sphere, v.reshape(-1, 3)))) / res ** 2

    times, out = {}, {}
    for name, fn, args in (("hard forward", hard_img, (scene,)), ("soft forward", soft_img, (sphere,)),
                           ("hard fwd+bwd (material, lights)", jax.grad(hard_functional, argnums=(0, 1)),
                            (mat0, light0)),
                           ("soft fwd+bwd (vertices)", jax.grad(soft_functional), (verts0,))):
        c_s, ms, compiled = measure(fn, *args, repeats=repeats)
        out["time/" + name] = np.array([ms, c_s])
        times[name] = compiled(*args)
    out["image/hard"], out["image/soft"] = (np.asarray(times[k], np.float64) for k in ("hard forward", "soft forward"))
    g_mat, g_light = (np.asarray(g, np.float64) for g in times["hard fwd+bwd (material, lights)"])
    g_verts = np.asarray(times["soft fwd+bwd (vertices)"], np.float64)
    rng = np.random.default_rng(1)
    D_verts = rng.normal(size=(3, verts0.shape[0]))  # 3 random directions, unit RMS displacement per coordinate
    D_verts /= np.sqrt((D_verts ** 2).mean(1, keepdims=True))
    f_hard, f_soft = (jax.jit(hard_functional), jax.jit(soft_functional)) if dtype == "float64" else (None, None)
    groups = {  # name -> (directions, autodiff gradient, functional of a displacement along a direction)
        "material (hard)": (np.eye(mat0.shape[0]), g_mat, lambda d: f_hard(mat0 + d, light0)),
        "light positions (hard)": (np.eye(light0.shape[0]), g_light, lambda d: f_hard(mat0, light0 + d)),
        "vertex positions (soft)": (D_verts, g_verts, lambda d: f_soft(verts0 + d)),
    }
    scales = {"material (hard)": mat0, "light positions (hard)": light0, "vertex positions (soft)": verts0}
    for name, (D, g, f) in groups.items():
        out[name + "/autodiff"] = D @ g
        if dtype == "float64":  # vertices: a smaller step (see DTYPE_INTRO)
            h = (1e-6 if name.startswith("vertex") else 1e-5) * max(1.0, float(jnp.max(jnp.abs(scales[name]))))
            Dj = jnp.asarray(D, mat0.dtype)
            fd = lambda step: np.array([(f(step * d) - f(-step * d)) / (2 * step) for d in Dj])  # noqa: E731
            out[name + "/fd"] = fd(h)
            out[name + "/fd_quarter"] = fd(h / 4)
    np.savez(out_path, **out)


def section_dtype(ctx):
    with tempfile.TemporaryDirectory() as tmp:
        res = {}
        for dt in ("float32", "float64"):
            path = os.path.join(tmp, dt + ".npz")
            cmd = [sys.executable, os.path.abspath(__file__), "--dtype-worker", dt, "--worker-out", path,
                   "--repeats", str(ctx.repeats)] + (["--quick"] if ctx.quick else [])
            subprocess.run(cmd, check=True)
            with np.load(path) as z:
                res[dt] = dict(z)
    f32, f64 = res["float32"], res["float64"]
    img_rows, data = [], dict(images={}, gradients={}, times={})
    for kind in ("hard", "soft"):
        e = np.abs(f32["image/" + kind] - f64["image/" + kind])
        data["images"][kind] = dict(mean_abs=float(e.mean()), max_abs=float(e.max()))
        img_rows.append((kind, f"{e.mean():.2e}", f"{e.max():.2e}", f"{e.max() * 255:.3f}"))
    grad_rows = []
    for name in [k.split("/")[0] for k in f64 if k.endswith("/fd")]:
        fd, fd4 = f64[name + "/fd"], f64[name + "/fd_quarter"]
        norm = np.linalg.norm(fd)
        errs = {dt: float(np.linalg.norm(res[dt][name + "/autodiff"] - fd) / norm) for dt in res}
        floor = float(np.linalg.norm(fd - fd4) / norm)
        data["gradients"][name] = dict(fd_floor=floor, directions=len(fd), **errs)
        grad_rows.append((name, len(fd), f"{floor:.1e}", f"{errs['float64']:.1e}", f"{errs['float32']:.1e}"))
    time_rows = []
    for k in [k for k in f32 if k.startswith("time/")]:
        (m32, c32), (m64, c64) = f32[k], f64[k]
        data["times"][k[5:]] = dict(float32_ms=float(m32), float64_ms=float(m64), compile_s=[float(c32), float(c64)])
        time_rows.append((k[5:], f"{m32:.1f}", f"{m64:.1f}", f"{m64 / m32:.2f}x", f"{c32:.1f} / {c64:.1f}"))
    tables = [md_table(["image", "mean abs (f32 - f64)", "max abs", "max in 8-bit levels"], img_rows),
              md_table(["gradient of sum(W * image) / pixels w.r.t.", "directions", "FD floor (h vs h/4)",
                        "float64 autodiff rel. error", "float32 autodiff rel. error"], grad_rows),
              md_table(["program", "float32 warm ms", "float64 warm ms", "f64 / f32", "compile s (f32 / f64)"],
                       time_rows)]
    fig, ax = figure(2, "float32 vs float64 (hard: cat scene; soft: icosphere)")
    names = list(data["gradients"])
    x = np.arange(len(names))
    for i, (key, lab) in enumerate((("fd_floor", "FD floor (h vs h/4)"), ("float64", "float64 autodiff"),
                                    ("float32", "float32 autodiff"))):
        ax[0].bar(x + (i - 1) * 0.27, [max(data["gradients"][n][key], 1e-17) for n in names], 0.27, label=lab)
    ax[0].set_xticks(x, [n.replace(" (", "\n(") for n in names], fontsize=8)
    ax[0].set(yscale="log", ylabel="relative error vs float64 central FD", title="Gradient error")
    tk = list(data["times"])
    x = np.arange(len(tk))
    ax[1].bar(x - 0.2, [data["times"][k]["float32_ms"] for k in tk], 0.4, label="float32")
    ax[1].bar(x + 0.2, [data["times"][k]["float64_ms"] for k in tk], 0.4, label="float64")
    ax[1].set_xticks(x, [k.replace(" (", "\n(") for k in tk], fontsize=7)
    ax[1].set(ylabel="warm time (ms)", title="Time")
    plots = [save(fig, ctx.out, "accuracy_dtype.png", ctx.stamp)]
    res_px = 32 if ctx.quick else 128
    report(ctx, "dtype", "float32 versus float64: image error, gradient error, time",
           f"{res_px}x{res_px}, Phong, combined terms. " + DTYPE_INTRO, tables, plots, data)


DTYPE_INTRO = (
    "Hard coverage: the cat scene; soft coverage (default Soft()): the icosphere workload (5k triangles; 1k in the "
    "quick run). Each dtype runs in its own process (x64 enabled only for float64), on the same "
    "float32-representable scenes. Gradients of the linear functional sum(W * image) / pixels (W fixed, uniform in "
    "[-1, 1]): relative error |a - g| / |g| of autodiff's directional derivatives a against float64 central "
    "differences g (material and light positions: every coordinate, step 1e-5 x scale; vertices: 3 random "
    "directions, step 1e-6). The soft vertex check uses a convex mesh and a small step because the soft image "
    "is not continuous in the vertices where a triangle turns edge-on (its outside fragments' shading point "
    "jumps when the screen orientation flips): on the cat, differences at steps 1e-5 .. 1e-6 hit such jumps.")


# ----------------------------------------------------------------------------- scaling
def section_scaling(ctx):
    import jax
    import jax.numpy as jnp

    import jaxshade as js

    soft = js.Soft()

    def point(scene, soft_ok=True):
        d = dict(triangles=scene.mesh.num_faces, pixels=scene.camera.resolution[0] * scene.camera.resolution[1])
        hplan = js.plan_raster(scene.mesh, scene.camera)
        rss0 = reset_peak_rss()
        c_s, ms, comp = measure(lambda s: js.render(s, plan=hplan), scene, repeats=ctx.repeats)
        d["hard"] = dict(ms=ms, compile_s=c_s, program_mb=program_bytes(comp) / 2**20, rss_mb=peak_rss_mb() - rss0)
        del comp
        if soft_ok:
            splan = js.plan_raster(scene.mesh, scene.camera, soft=soft)
            target = js.render(scene)
            rss0 = reset_peak_rss()
            c_s, ms, comp = measure(jax.grad(lambda v: jnp.mean((js.render(with_verts(scene, v), coverage=soft,
                                                                            plan=splan) - target) ** 2)),
                                    scene.mesh.verts, repeats=ctx.repeats)
            d["soft"] = dict(ms=ms, compile_s=c_s, program_mb=program_bytes(comp) / 2**20, rss_mb=peak_rss_mb() - rss0,
                             fragments=splan.fragments)
            del comp
        print("scaling", d, flush=True)
        return d

    res_t = 64 if ctx.quick else 512
    subs = (1, 2) if ctx.quick else (3, 4, 5, 6, 7, 8)
    soft_max_sub = 2 if ctx.quick else ctx.soft_max_sub
    tri = [point(sphere_scene(s, res_t), soft_ok=s <= soft_max_sub) for s in subs]
    sub_p = 2 if ctx.quick else 5
    sizes = (32, 64) if ctx.quick else (128, 256, 512, 1024, 2048)
    pix = [point(sphere_scene(sub_p, r), soft_ok=r <= ctx.soft_max_res) for r in sizes]
    tables, plots, fits = [], [], {}
    for sweep, pts, key, label in (("triangles", tri, "triangles", f"triangles (icospheres at {res_t}^2)"),
                                   ("pixels", pix, "pixels", f"pixels ({pix[0]['triangles']} triangles)")):
        fits[sweep] = {}
        for path in ("hard", "soft"):
            p = [q for q in pts if path in q]
            if len(p) >= 2:
                fits[sweep][path] = {m: slope([q[key] for q in p], [q[path][m] for q in p])
                                     for m in ("ms", "program_mb")}
        rows = []
        for q in pts:
            s = q.get("soft")
            rows.append((q["triangles"], f"{int(np.sqrt(q['pixels']))}^2", f"{q['hard']['ms']:.1f}",
                         f"{q['hard']['program_mb']:.1f}", f"{q['hard']['rss_mb']:.0f}",
                         f"{s['ms']:.1f}" if s else "not run", f"{s['program_mb']:.1f}" if s else "-",
                         f"{s['rss_mb']:.0f}" if s else "-", s["fragments"] if s else "-"))
        fit = fits[sweep]
        rows.append(("**growth exponent**", "", *(f"{fit['hard'][m]:.2f}" for m in ("ms", "program_mb")), "",
                     *((f"{fit['soft'][m]:.2f}" for m in ("ms", "program_mb")) if "soft" in fit else ("-",) * 2),
                     "", ""))
        tables.append(f"Versus {label}:\n\n" + md_table(
            ["triangles", "pixels", "hard fwd ms", "hard program MiB", "hard RSS growth MiB", "soft fwd+bwd ms",
             "soft program MiB", "soft RSS growth MiB", "soft fragments (capacity)"], rows))
        fig, ax = figure(2, f"Scaling with {label}")
        for path, st in (("hard", "o-"), ("soft", "s--")):
            p = [q for q in pts if path in q]
            if len(p) < 2:
                continue
            xs = [q[key] for q in p]
            what = "hard forward" if path == "hard" else "soft fwd+bwd"
            ax[0].plot(xs, [q[path]["ms"] for q in p], st, label=f"{what}: slope {fit[path]['ms']:.2f}")
            ax[1].plot(xs, [q[path]["program_mb"] for q in p], st,
                       label=f"{what}, XLA program: slope {fit[path]['program_mb']:.2f}")
            ax[1].plot(xs, [max(q[path]["rss_mb"], 1.0) for q in p], st[0] + ":", alpha=0.7,
                       label=f"{what}, process RSS growth")
        ax[0].set(ylabel="warm time (ms)", title="Time (slope = fitted growth exponent)")
        ax[1].set(ylabel="memory (MiB)", title="Peak memory")
        for a in ax:
            a.set(xscale="log", yscale="log", xlabel=sweep)
        plots.append(save(fig, ctx.out, f"scaling_{sweep}.png", ctx.stamp))
    report(ctx, "scaling", "Scaling: time and peak memory versus triangles and pixels",
           "Icosphere workload (vertex colors, Phong, 3 lights). Hard: the forward render. Soft: forward + backward "
           "of an L2 image loss w.r.t. the vertex positions, default Soft() "
           f"(support {soft.support():.2f} px). Memory: "
           "XLA's memory analysis of the compiled program (arguments + outputs + temporaries) and the growth of the "
           "process's RSS while compiling and timing that point (peak minus the RSS before; what earlier points "
           "left allocated is not counted again). Growth exponent: least-squares slope in log-log over all points "
           "(fixed costs flatten it at the small end)"
           + ("" if ctx.quick else f"; soft is not run above icosphere subdivision {ctx.soft_max_sub} or "
              f"{ctx.soft_max_res}^2 (memory: see --soft-max-sub / --soft-max-res)") + ".",
           tables, plots, dict(triangles=tri, pixels=pix, exponents=fits))


# ----------------------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, few repeats (a smoke run; timings meaningless)")
    ap.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated sections of {SECTIONS}")
    ap.add_argument("--out", default=RESULTS, help="output directory (default benchmarks/results)")
    ap.add_argument("--repeats", type=int, default=None, help="max warm calls per timing (default 7; --quick 2)")
    ap.add_argument("--soft-max-sub", type=int, default=6,
                    help="largest icosphere subdivision for soft scaling (6: 80k triangles, ~3M fragments, ~3 GiB)")
    ap.add_argument("--soft-max-res", type=int, default=1024,
                    help="largest image side for soft scaling (2048^2: ~8M fragments, ~8 GiB)")
    ap.add_argument("--max-fragments", type=int, default=2_000_000,
                    help="soft section: skip settings needing more live fragments (5M at sigma 2, eps 1e-4: ~5 GiB)")
    ap.add_argument("--dtype-worker", choices=("float32", "float64"), help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    args.repeats = args.repeats or (2 if args.quick else 7)
    if args.dtype_worker:
        return dtype_worker(args.dtype_worker, args.worker_out, args.quick, args.repeats)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = [s for s in only if s not in SECTIONS]
    if bad:
        ap.error(f"unknown section(s) {bad}: choose from {SECTIONS}")
    os.makedirs(args.out, exist_ok=True)
    args.stamp = machine_stamp()
    print(args.stamp, flush=True)
    for name in SECTIONS:
        if name in only:
            t = time.perf_counter()
            globals()["section_" + name](args)
            print(f"section {name}: {time.perf_counter() - t:.0f} s", flush=True)
    combine(args.out, args.stamp)
    print("wrote", ", ".join(sorted(os.path.basename(p) for p in glob.glob(os.path.join(args.out, "accuracy*")))))


if __name__ == "__main__":
    main()

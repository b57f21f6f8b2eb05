"""Recovery benchmark: how often, how fast and how honestly ``fitting.fit`` recovers material and lights.

    python benchmarks/recovery.py                      # the full set (see --problems), three kinds of targets
    python benchmarks/recovery.py --problems 8 --no-cat    # a quick look

Problems (:func:`problem_specs`, :func:`fitting.problems.make_scene_problem`): real meshes -- the bundled
cat, the older assignment mesh in tests/data (``old_h3_2023.npy``) -- and generated ones (a bumpy blob, a
torus), in turn; 1-4 point lights, most of distinct colors (red-, green-, blue-ish, warm white: not
interchangeable), each placed 15, 25 or 40 degrees from a previous one; one view or two; all drawn from the
problem's seed.

Targets, three kinds: the hard path noise-free; the same with Gaussian noise sigma 0.01; and 8-bit images
rendered by OpenGL (moderngl in the peers' environment that ``make bench-peers`` installs,
``benchmarks/peers/render_moderngl.py``: an independent renderer; the column is skipped, with a message, where
that environment is missing).

Fit: ``fitting.fit`` with its defaults (free ka, kd, ks, n, light positions; known intensities and ambient).

Strict success: every parameter within tolerance -- ka, kd, ks 2%, n 5% and light positions 2% of their
distance to the object center for noise-free and 8-bit targets; 3%, 8%, 3% under noise -- whatever the fit
says of its identifiability, except the parameters the images cannot determine *at the truth*
(:func:`fitting.solve.truth_report`: the Jacobian at the true values, never the fit). A confident miss: a
parameter the fit calls identifiable whose error exceeds the tolerance and 4 standard errors
(:meth:`fitting.report.Report.confident_misses`). Calibration: how often the 95% intervals of the parameters
called identifiable contain the truth, on the noisy fits whose verdict is converged.

Time per problem: the whole ``fit`` call (rasterization, search, refinement, report); "warm" is the median
over the fits that compiled nothing (no new array shapes).

Writes ``benchmarks/results/recovery.md`` (+ ``recovery.json``) and, unless ``--no-cat``,
``benchmarks/results/cat_recovery.md``, stamped with the machine, versions, load and date.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

import jax  # noqa: E402

import fitting  # noqa: E402
import jaxshade as js  # noqa: E402
from fitting import problems, solve  # noqa: E402

sys.path.insert(0, HERE)
from _common import cpu_model  # noqa: E402

#: Tolerances of the strict criterion, per kind of target.
TOLERANCES = {"exact": {"ka": 0.02, "kd": 0.02, "ks": 0.02, "n": 0.05, "light_positions": 0.02},
              "noisy": {"ka": 0.03, "kd": 0.03, "ks": 0.03, "n": 0.08, "light_positions": 0.03}}
KINDS = ("noise-free", "noise sigma=0.01", "8-bit OpenGL")
MODERNGL = os.path.join(HERE, ".peers", "moderngl", "bin", "python")
OLD_MESH = os.path.join(ROOT, "tests", "data", "old_h3_2023.npy")


def machine() -> dict:
    cpu = cpu_model()
    import optax

    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "jaxlib": getattr(jax.lib, "__version__", jax.__version__),
            "optax": optax.__version__, "numpy": np.__version__, "jaxshade": js.__version__,
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "backend": jax.default_backend()}


def load() -> str:
    try:
        return ", ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def load_note(loads, cores: int) -> str:
    """A sentence on what the load averages say: shared with other jobs when the 15-minute load at the start
    exceeded this run's own threads (about one per core) by more than one."""
    try:
        busy = float(str(loads[0]).split(",")[2]) > cores + 1.0
    except (IndexError, ValueError):
        return "Load averages could not be read."
    if busy:
        return (f"**The machine was shared with other jobs during this run** (load averages above, {cores} cores), "
                "so wall times are inflated relative to an idle machine; CPU seconds (all threads of this process) "
                "are given too.")
    return (f"The machine ran this job alone (a load of about {cores} is its own threads); CPU seconds (all "
            "threads of this process) are given too.")


def meshes() -> dict:
    """name -> mesh argument of :func:`fitting.problems.make_scene_problem`."""
    old = js.load_classic_npy(OLD_MESH, resolution=(8, 8))
    return {"cat": "cat", "old_h3_2023": ("old_h3_2023", np.asarray(old.mesh.verts), np.asarray(old.mesh.faces)),
            "blob": "blob", "torus": "torus"}


def problem_specs(count: int, seed: int = 0) -> list[dict]:
    """The problem set: mesh in turn, lights 1-4, views 1-2, separation 15/25/40 degrees, 3 in 4 colored."""
    names = ("cat", "old_h3_2023", "blob", "torus")
    out = []
    for i in range(count):
        rng = np.random.default_rng(10_000 + seed + i)
        out.append({"seed": seed + i, "mesh": names[i % len(names)], "num_lights": int(1 + (i // 4 + i) % 4),
                    "views": int(1 + (i // 2) % 2), "separation_deg": float(rng.choice([15.0, 15.0, 25.0, 40.0])),
                    "colored": bool(rng.random() < 0.75)})
    return out


def build_problem(spec: dict, mesh_args: dict, resolution: int, noise: float) -> problems.Problem:
    return problems.make_scene_problem(spec["seed"], mesh=mesh_args[spec["mesh"]], num_lights=spec["num_lights"],
                                       views=spec["views"], separation_deg=spec["separation_deg"],
                                       colored=spec["colored"], resolution=(resolution, resolution), noise=noise)


def opengl_status() -> str | None:
    """None when the peers' moderngl environment is installed, else why the 8-bit OpenGL column is skipped."""
    if not os.path.exists(MODERNGL):
        return ("skipped: the peers' moderngl environment (benchmarks/.peers/moderngl) is not installed; "
                "`make bench-peers` (or `bash benchmarks/peers/setup.sh moderngl`) installs it")
    return None


def opengl_targets(pbs: list) -> list[np.ndarray]:
    """8-bit OpenGL images (uint8 [V, M, N, 3]) of the problems' true scenes (render_moderngl.py, its own env)."""
    arrays = {}
    for i, pb in enumerate(pbs):
        sc = pb.truth_scene
        m = sc.mesh
        arrays.update({f"{i}/verts": np.asarray(m.verts, np.float32), f"{i}/faces": np.asarray(m.faces, np.int32),
                       f"{i}/normals": np.asarray(js.vertex_normals(m.verts, m.faces), np.float32),
                       f"{i}/colors": np.asarray(m.colors, np.float32),
                       f"{i}/lpos": np.asarray(sc.lights.positions, np.float32),
                       f"{i}/lint": np.asarray(sc.lights.intensities, np.float32),
                       f"{i}/material": np.asarray([float(sc.material.ka), float(sc.material.kd),
                                                    float(sc.material.ks), float(sc.material.n)], np.float32),
                       f"{i}/ambient": np.broadcast_to(np.asarray(sc.ambient, np.float32), (3,)),
                       f"{i}/background": np.asarray(sc.background, np.float32)})
        for v, cam in enumerate(pb.cameras):
            arrays[f"{i}/cam{v}"] = np.concatenate([np.asarray(cam.eye), np.asarray(cam.target), np.asarray(cam.up),
                                                    [float(cam.focal)], np.asarray(cam.sensor)]).astype(np.float64)
            arrays[f"{i}/res{v}"] = np.asarray(cam.resolution, np.int64)
    with tempfile.TemporaryDirectory() as d:
        src, dst = os.path.join(d, "scenes.npz"), os.path.join(d, "images.npz")
        np.savez(src, **arrays)
        subprocess.run([MODERNGL, os.path.join(HERE, "peers", "render_moderngl.py"), src, dst], check=True)
        z = np.load(dst)
        return [np.stack([z[f"{i}/view{v}"] for v in range(len(pb.cameras))]) for i, pb in enumerate(pbs)]


def run_one(spec: dict, pb: problems.Problem, targets, kind: str) -> dict:
    """Fit one problem's targets; the strict verdict against the truth."""
    from fitting import objective

    tol = TOLERANCES["noisy" if kind.startswith("noise ") else "exact"]
    before = (dict(solve.TRACE_COUNTS), objective._rasterize_dense._cache_size())
    t0, c0 = time.perf_counter(), time.process_time()
    # the OpenGL images hold the classic model's linear values rounded to 8 bits (no sRGB framebuffer): uint8
    # arrays, which encoding="auto" would take for sRGB
    res = fitting.fit(pb.scene, targets, cameras=pb.cameras, truth=pb, progress=False, seed=spec["seed"],
                      tolerances=tol, encoding="linear")
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    compiled = before != (dict(solve.TRACE_COUNTS), objective._rasterize_dense._cache_size())
    at_truth = solve.truth_report(pb.scene, targets, pb, cameras=pb.cameras, tolerances=tol, encoding="linear")
    exempt = at_truth.unidentifiable()
    rep = res.report
    v = rep.verdict
    converged = v is not None and v.converged
    ident = [e for e in rep.estimates if e.identifiable]
    return {
        **spec, "kind": kind, "compiled": compiled, "seconds": wall, "cpu_seconds": cpu, "timings": res.timings,
        "search": res.search, "loss": res.loss, "iterations": res.iterations,
        "success": rep.success(exempt), "failures": rep.failures(exempt), "exempt": exempt,
        "confident_misses": rep.confident_misses(), "verdict": None if v is None else v.status,
        "verdict_reasons": [] if v is None else v.reasons, "noise_estimate": None if v is None else v.noise,
        "gap": None if v is None else v.gap, "flagged_unidentifiable": rep.unidentifiable(),
        "residual": None if v is None else {"rms": v.residual_rms, "smooth_rms": v.smooth_rms,
                                            "smooth_limit": v.smooth_limit, "correlation": v.correlation},
        "covered": [bool(e.covered) for e in ident] if converged else [],
        "max_rel_error": {g: max([e.rel_error for e in rep.estimates if e.name == g], default=None)
                          for g in ("ka", "kd", "ks", "n")} | {
            "light position": max([light.rel_error for light in rep.lights], default=None)},
    }


def summarize(rows: list[dict]) -> dict:
    secs = np.array([r["seconds"] for r in rows])
    cpu = np.array([r["cpu_seconds"] for r in rows])
    warm = ~np.array([r["compiled"] for r in rows])
    cov = [c for r in rows for c in r["covered"]]
    by = {}
    for key in ("num_lights", "views", "mesh", "colored"):
        by[key] = {str(k): f"{sum(r['success'] for r in rows if r[key] == k)}/{sum(1 for r in rows if r[key] == k)}"
                   for k in sorted({r[key] for r in rows}, key=str)}
    by["separation 15 deg"] = (f"{sum(r['success'] for r in rows if r['separation_deg'] == 15 and r['num_lights'] > 1)}"
                               f"/{sum(1 for r in rows if r['separation_deg'] == 15 and r['num_lights'] > 1)}")
    return {"count": len(rows), "success": int(sum(r["success"] for r in rows)),
            "confident_misses": int(sum(len(r["confident_misses"]) > 0 for r in rows)),
            "suspect": int(sum(r["verdict"] == "suspect" for r in rows)),
            "suspect_failed": int(sum(r["verdict"] == "suspect" and not r["success"] for r in rows)),
            "converged_failed": int(sum(r["verdict"] == "converged" and not r["success"] for r in rows)),
            "median_s": float(np.median(secs)), "worst_s": float(secs.max()),
            "median_warm_s": float(np.median(secs[warm])) if warm.any() else None, "warm_count": int(warm.sum()),
            "median_warm_cpu_s": float(np.median(cpu[warm])) if warm.any() else None,
            "median_phase_s": {k: float(np.median([r["timings"][k] for r in rows])) for k in rows[0]["timings"]},
            "coverage": float(np.mean(cov)) if cov else None, "coverage_n": len(cov), "by": by}


def _fmt(x, pct=True):
    if x is None:
        return "-"
    return f"{100 * x:.3g}%" if pct else f"{x:.3g}"


def markdown(m: dict, runs: dict, rows_by: dict, skipped: dict, args, loads: tuple, note: str) -> str:
    L = ["# Parameter recovery benchmark", "",
         f"Generated by `python benchmarks/recovery.py {' '.join(args.argv)}` on {m['date']}.", "",
         "| machine | |", "|---|---|",
         f"| platform | {m['platform']} |", f"| CPU | {m['cpu']}, {m['cores']} cores ({m['backend']} backend) |",
         f"| versions | python {m['python']}, jax {m['jax']}, optax {m['optax']}, numpy {m['numpy']}, "
         f"jaxshade {m['jaxshade']} |",
         f"| load average (1, 5, 15 min) | start {loads[0]}; end {loads[1]} |", "",
         load_note(loads, int(m["cores"])), ""]
    if note:
        L += [note, ""]
    L += [f"Problems: {args.problems} from `problem_specs` (module docstring): meshes cat / old_h3_2023 / blob / "
          "torus in turn, 1-4 lights (3 in 4 problems of distinct colors), each 15, 25 or 40 degrees from "
          f"another, 1 or 2 views of {args.resolution} x {args.resolution}. Fit: `fitting.fit` defaults.", "",
          "Strict success: every parameter within tolerance (noise-free and 8-bit: ka, kd, ks 2%, n 5%, light "
          "position 2% of its distance; noisy: 3%, 8%, 3%), except what is unidentifiable *at the truth* (Jacobian "
          "at the true values). Confident miss: reported identifiable, error > tolerance and > 4 standard errors.",
          "", "## Summary", "",
          "| targets | problems | strict success | confident misses | verdict suspect (of them failed) | "
          "failed with verdict converged | median time | warm median (CPU s) | worst | 95% intervals contain "
          "the truth (converged fits) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name in KINDS:
        if name in skipped:
            L.append(f"| {name} | - | {skipped[name]} | | | | | | | |")
            continue
        if name not in runs:
            continue
        s = runs[name]
        cov = ("-" if not name.startswith("noise ") or s["coverage"] is None
               else f"{_fmt(s['coverage'])} of {s['coverage_n']}")
        L.append(f"| {name} | {s['count']} | **{s['success']}/{s['count']} ({100 * s['success'] / s['count']:.0f}%)** "
                 f"| {s['confident_misses']} | {s['suspect']} ({s['suspect_failed']}) | {s['converged_failed']} | "
                 f"{s['median_s']:.2f} s | {_fmt(s['median_warm_s'], False)} s ({_fmt(s['median_warm_cpu_s'], False)}"
                 f" CPU s; {s['warm_count']} fits) | {s['worst_s']:.2f} s | {cov} |")
    L += ["", "Median time per phase: " + "; ".join(
        f"{name}: " + ", ".join(f"{k} {v:.2f} s" for k, v in s["median_phase_s"].items()) for name, s in runs.items())
        + ".", ""]
    for name, s in runs.items():
        L += [f"Success by group ({name}): " + "; ".join(f"{k}: " + (", ".join(f"{a} {b}" for a, b in v.items())
                                                                    if isinstance(v, dict) else v)
                                                         for k, v in s["by"].items()), ""]
    for name, rows in rows_by.items():
        L += [f"## Per problem: {name}", "", "(c): the fit compiled something (new shapes).", "",
              "| seed | mesh | lights | colored | sep. | views | time | starts from assignments | verdict | "
              "success | max error ka / kd / ks / n / light | exempt at truth | failures |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            e = r["max_rel_error"]
            errs = " / ".join(_fmt(e[g]) for g in ("ka", "kd", "ks", "n", "light position"))
            L.append(f"| {r['seed']} | {r['mesh']} | {r['num_lights']} | {'yes' if r['colored'] else 'no'} | "
                     f"{r['separation_deg']:g} | {r['views']} | "
                     f"{r['seconds']:.1f} s{' (c)' if r['compiled'] else ''} | "
                     f"{r['search']['assignments']} | {r['verdict']} | {'yes' if r['success'] else 'NO'} | {errs} | "
                     f"{', '.join(r['exempt']) or '-'} | {'; '.join(r['failures']) or '-'}"
                     f"{' CONFIDENT MISS: ' + ', '.join(r['confident_misses']) if r['confident_misses'] else ''} |")
        L.append("")
    return "\n".join(L) + "\n"


def cat_benchmark(args, m) -> str:
    res_ = (args.cat_resolution, args.cat_resolution)
    truth = js.cat_scene(resolution=res_)
    t0 = time.perf_counter()
    target = np.asarray(js.render(truth, shader="phong"))
    t_render = time.perf_counter() - t0
    guess = truth.replace(material=js.Material(), lights=js.PointLights(
        positions=np.zeros((3, 3), np.float32), intensities=truth.lights.intensities))
    t0 = time.perf_counter()
    res = fitting.fit(guess, target, truth=truth, progress=False)
    wall = time.perf_counter() - t0
    rep = res.report
    init = fitting.params.DEFAULT_INIT
    lines = ["# Cat scene: recovery from its classic demo image", "",
             f"Generated by `python benchmarks/recovery.py` on {m['date']} ({m['cpu']}, {m['cores']} cores, "
             f"jax {m['jax']}; load average {load()}).", "",
             f"Target: `jaxshade.render(cat_scene(resolution={res_}), shader='phong')` -- the classic demo's "
             f"Phong image with all three lights (hard path, float32, not quantized; rendered in {t_render:.1f} s). "
             f"Start: the default guess (ka {init['ka']}, kd {init['kd']}, ks {init['ks']}, n {init['n']}, "
             "lights on a shell of 3 bounding radii, 32 starts). Free: ka, kd, ks, n and the three light positions; "
             "the light intensities, ambient, geometry, vertex colors and camera are known.", "",
             f"Fit: {wall:.1f} s wall ({res.timings['prepare']:.1f} s rasterization/preparation, "
             f"{res.timings['adam']:.1f} s Adam, {res.timings['refine']:.1f} s Gauss-Newton, XLA compilation "
             f"included), final image MSE {res.loss:.2e}, {res.iterations} Gauss-Newton iterations, "
             f"{sum(res.renderer.counts)} covered pixels.", "",
             "| parameter | truth | recovered | std. error | rel. error | identifiable |", "|---|---|---|---|---|---|"]
    for e in rep.estimates:
        if e.name == "light_positions":
            continue
        lines.append(f"| {e.label} | {e.truth:.6g} | {e.value:.6g} | {e.se:.2g} | {100 * e.rel_error:.4f}% | "
                     f"{'yes' if e.identifiable else 'NO'} |")
    for light in rep.lights:
        lines.append(f"| light {light.index} position | {np.round(light.truth, 4).tolist()} | "
                     f"{np.round(light.position, 4).tolist()} | {np.round(light.se, 2).tolist()} | "
                     f"{100 * light.rel_error:.4f}% of its distance | {'yes' if light.identifiable else 'NO'} |")
    lines += ["", "```", str(rep), "```", ""]
    print("\n".join(lines))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--resolution", type=int, default=96)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma list of " + ", ".join(KINDS))
    ap.add_argument("--no-cat", action="store_true")
    ap.add_argument("--cat-resolution", type=int, default=256)
    ap.add_argument("--note", default="", help="a sentence for the results file (e.g. why the set is reduced)")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        ap.error(f"unknown kind(s) {bad}: choose from {KINDS}")
    os.makedirs(args.out, exist_ok=True)
    m = machine()
    l0 = load()
    specs = problem_specs(args.problems, args.seed)
    mesh_args = meshes()
    runs, rows_by, skipped = {}, {}, {}
    for kind in kinds:
        noise = args.noise if kind.startswith("noise ") else 0.0
        pbs = [build_problem(s, mesh_args, args.resolution, noise) for s in specs]
        if kind == "8-bit OpenGL":
            why = opengl_status()
            if why is not None:
                print(f"[{kind}] {why}", flush=True)
                skipped[kind] = why
                continue
            targets = opengl_targets(pbs)
        else:
            targets = [pb.targets for pb in pbs]
        rows = []
        for s, pb, tg in zip(specs, pbs, targets):
            r = run_one(s, pb, tg, kind)
            rows.append(r)
            print(f"[{kind}] {s['seed']:3d} {s['mesh']:11s} L={s['num_lights']} V={s['views']} "
                  f"sep={s['separation_deg']:g} {'colored' if s['colored'] else 'white'} {r['seconds']:6.1f} s "
                  f"{r['verdict']} {'ok' if r['success'] else 'FAIL ' + '; '.join(r['failures'])}"
                  f"{' CONFIDENT MISS ' + str(r['confident_misses']) if r['confident_misses'] else ''}", flush=True)
        rows_by[kind] = rows
        runs[kind] = summarize(rows)
        sm = runs[kind]
        print(f"[{kind}] strict success {sm['success']}/{sm['count']}, confident misses {sm['confident_misses']}, "
              f"median {sm['median_s']:.2f} s, warm {sm['median_warm_s']}, coverage {sm['coverage']}", flush=True)
    l1 = load()
    with open(os.path.join(args.out, "recovery.md"), "w") as f:
        f.write(markdown(m, runs, rows_by, skipped, args, (l0, l1), args.note))
    with open(os.path.join(args.out, "recovery.json"), "w") as f:
        json.dump({"machine": m, "load": [l0, l1], "summary": runs, "skipped": skipped, "problems": rows_by,
                   "note": args.note}, f, indent=1, default=str)
    if not args.no_cat:
        with open(os.path.join(args.out, "cat_recovery.md"), "w") as f:
            f.write(cat_benchmark(args, m))
    print(f"wrote {args.out}/recovery.md" + ("" if args.no_cat else " and cat_recovery.md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

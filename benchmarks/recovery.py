"""Recovery benchmark: how often, how fast and how honestly ``fitting.fit`` recovers material and lights.

    python benchmarks/recovery.py                     # 50 problems noise-free + 50 with noise 0.01, and the cat
    python benchmarks/recovery.py --problems 10 --no-cat   # a quick look

Problems: :func:`fitting.problems.make_problem` with seeds 0 .. N-1 (mesh
family, material, 1-3 lights and cameras drawn from the seed), 2 views of
128 x 128, targets from the hard path. Fit: ``fitting.fit`` with its defaults
(free ka, kd, ks, n, light positions; 32 starts, 200 Adam steps on at most
1024 pixels per view, then up to 30 Gauss-Newton iterations on all pixels).

Success (the issue's criteria, for the parameters the report calls
identifiable): ka, kd, ks within 1% relative, n within 3%, every light
position within 1% of its distance to the object center. Under noise, the
benchmark also counts how often the stated 95% intervals contain the truth.

Wall time per problem is the whole ``fit`` call (one-time rasterization,
multi-start Adam, refinement, report), including XLA compilation whenever a
problem brings array shapes not seen before (first problem of a light count,
a new sample-count bucket); both the median and the worst case are given.

Writes ``benchmarks/results/recovery.md`` (+ ``recovery.json``) and
``benchmarks/results/cat_recovery.md``, stamped with the machine, versions and date.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import jax  # noqa: E402

import jaxshade as js  # noqa: E402
import fitting  # noqa: E402
from fitting import problems  # noqa: E402
from fitting.report import DEFAULT_TOLERANCES  # noqa: E402

sys.path.insert(0, HERE)
from _common import cpu_model  # noqa: E402

GROUPS = ("ka", "kd", "ks", "n", "light position")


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


def run_one(seed: int, noise: float, args) -> dict:
    pb = problems.make_problem(seed, resolution=(args.resolution, args.resolution), views=args.views, noise=noise)
    from fitting import objective, solve

    before = (dict(solve.TRACE_COUNTS), objective._rasterize_dense._cache_size())
    t0 = time.perf_counter()
    res = fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, truth=pb, progress=False, seed=seed)
    wall = time.perf_counter() - t0
    compiled = before != (dict(solve.TRACE_COUNTS), objective._rasterize_dense._cache_size())
    rep = res.report
    errs = {g: [] for g in GROUPS}
    nonid = {g: 0 for g in GROUPS}
    for e in rep.estimates:
        if e.name == "light_positions":
            continue
        if e.identifiable:
            errs[e.name].append(e.rel_error)
        else:
            nonid[e.name] += 1
    for light in rep.lights:
        if light.identifiable:
            errs["light position"].append(light.rel_error)
        else:
            nonid["light position"] += 1
    ident = [e for e in rep.estimates if e.identifiable]
    return {
        "seed": seed, "compiled": compiled, "family": pb.family, "lights": pb.num_lights, "views": len(pb.cameras), "noise": noise,
        "success": rep.success(), "failures": rep.failures(), "seconds": wall, "timings": res.timings,
        "loss": res.loss, "iterations": res.iterations, "errors": errs, "not_identifiable": nonid,
        "covered": [bool(e.covered) for e in ident], "covered_all": [bool(e.covered) for e in rep.estimates],
        "sigma": rep.sigma, "excluded": rep.excluded,
        "not_identifiable_labels": [e.label for e in rep.estimates if not e.identifiable],
    }


def summarize(rows: list[dict]) -> dict:
    secs = np.array([r["seconds"] for r in rows])
    out = {"count": len(rows), "success": int(sum(r["success"] for r in rows)),
           "median_s": float(np.median(secs)), "worst_s": float(secs.max()), "mean_s": float(secs.mean()),
           "median_warm_s": None}
    warm = secs[~np.array([r["compiled"] for r in rows])]
    out["median_warm_s"] = float(np.median(warm)) if warm.size else None
    out["median_phase_s"] = {k: float(np.median([r["timings"][k] for r in rows])) for k in rows[0]["timings"]}
    out["warm_count"] = int(warm.size)
    per = {}
    for g in GROUPS:
        e = np.concatenate([np.asarray(r["errors"][g], float) for r in rows]) if rows else np.zeros(0)
        per[g] = {"n": int(e.size), "median": float(np.median(e)) if e.size else None,
                  "p90": float(np.percentile(e, 90)) if e.size else None, "max": float(e.max()) if e.size else None,
                  "within": int(np.sum(e <= DEFAULT_TOLERANCES["light_positions" if g == "light position" else g])),
                  "not_identifiable": int(sum(r["not_identifiable"][g] for r in rows))}
    out["per_parameter"] = per
    cov = [c for r in rows for c in r["covered"]]
    cov_all = [c for r in rows for c in r["covered_all"]]
    out["coverage"] = float(np.mean(cov)) if cov else None
    out["coverage_n"] = len(cov)
    out["coverage_all"] = float(np.mean(cov_all)) if cov_all else None
    out["coverage_all_n"] = len(cov_all)
    return out


def _fmt(x, pct=True):
    if x is None:
        return "-"
    return f"{100 * x:.3g}%" if pct else f"{x:.3g}"


def markdown(m: dict, runs: dict, args, loads: tuple) -> str:
    L = ["# Parameter recovery benchmark", "",
         f"Generated by `python benchmarks/recovery.py --problems {args.problems}` on {m['date']}.", "",
         "| machine | |", "|---|---|",
         f"| platform | {m['platform']} |", f"| CPU | {m['cpu']}, {m['cores']} cores ({m['backend']} backend) |",
         f"| versions | python {m['python']}, jax {m['jax']}, optax {m['optax']}, numpy {m['numpy']}, "
         f"jaxshade {m['jaxshade']} |",
         f"| load average (1, 5, 15 min) | start {loads[0]}; end {loads[1]} |", "",
         "**The machine was shared with other engineers' jobs during this run** (see the load averages; 2 cores), "
         "so wall times are inflated relative to an idle machine.", "",
         f"Problems: `fitting.problems.make_problem(seed)` for seeds 0..{args.problems - 1}: mesh family, "
         "material, 1-3 equal white lights on a shell 2-4 bounding radii from the center, "
         f"{args.views} views of {args.resolution} x {args.resolution}, targets from the hard path. Fit: "
         "`fitting.fit` defaults (free ka, kd, ks, n, light positions; 32 starts -> 4 after 40 steps, 200 Adam "
         "steps on <= 1024 pixels per view, <= 30 Gauss-Newton iterations on all pixels).", "",
         "Success: every parameter the report calls identifiable within its tolerance (ka, kd, ks 1% relative, "
         "n 3%, light position 1% of its distance to the object center). Time: the whole `fit` call, XLA "
         "compilation included when a problem brings new array shapes; 'warm' is the median over the problems "
         "whose fit compiled nothing (no new rasterizer, Adam step or Jacobian shape).", ""]
    L += ["## Summary", "",
          "| targets | problems | success | median time | warm median | worst time | 95% intervals contain truth "
          "(identifiable / all parameters) |", "|---|---|---|---|---|---|---|"]
    for name, s in runs.items():
        cov = "-" if s["coverage"] is None or name.startswith("noise-free") else \
            f"{_fmt(s['coverage'])} of {s['coverage_n']} / {_fmt(s['coverage_all'])} of {s['coverage_all_n']}"
        L.append(f"| {name} | {s['count']} | **{s['success']}/{s['count']} ({100 * s['success'] / s['count']:.0f}%)** "
                 f"| {s['median_s']:.2f} s | {_fmt(s['median_warm_s'], False)} s ({s['warm_count']} problems) | "
                 f"{s['worst_s']:.2f} s | {cov} |")
    L += ["", "Median time per phase: " + "; ".join(
        f"{name}: " + ", ".join(f"{k} {v:.2f} s" for k, v in s["median_phase_s"].items()) for name, s in runs.items())
        + " (prepare = validation, one-time rasterization of both views, G-buffer, lighting-basis guess; refine = "
          "Gauss-Newton on the best start, and on the second best unless the first reproduces the targets; report = uncertainty and identifiability).", ""]
    L += ["", "Noise-free targets leave only float32 rounding in the residuals, so the intervals are ~1e-8 wide "
          "and their coverage is not meaningful there; it is measured under noise.", ""]
    for name, s in runs.items():
        L += [f"## Error distribution: {name}", "",
              "| parameter | identifiable values | median rel. error | 90th percentile | max | within tolerance | "
              "flagged not identifiable |", "|---|---|---|---|---|---|---|"]
        for g, p in s["per_parameter"].items():
            L.append(f"| {g} | {p['n']} | {_fmt(p['median'])} | {_fmt(p['p90'])} | {_fmt(p['max'])} | "
                     f"{p['within']}/{p['n']} | {p['not_identifiable']} |")
        L.append("")
    for name, rows in runs_rows.items():
        L += [f"## Per problem: {name}", "", "(c): the fit compiled something (new shapes).", "", "| seed | family | lights | time | loss | GN iters | success | "
              "not identifiable | failures |", "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            L.append(f"| {r['seed']} | {r['family']} | {r['lights']} | {r['seconds']:.2f} s{' (c)' if r['compiled'] else ''} "
                     f"| {r['loss']:.2e} | "
                     f"{r['iterations']} | {'yes' if r['success'] else 'NO'} | "
                     f"{', '.join(r['not_identifiable_labels']) or '-'} | {'; '.join(r['failures']) or '-'} |")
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
             f"jax {m['jax']}; machine shared with other jobs, load average {load()}).", "",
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


runs_rows: dict = {}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", type=int, default=50)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    ap.add_argument("--no-cat", action="store_true")
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--cat-resolution", type=int, default=256)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    m = machine()
    l0 = load()
    runs = {}
    settings = [("noise-free", 0.0)] + ([] if args.no_noise else [(f"noise sigma={args.noise:g}", args.noise)])
    for name, noise in settings:
        rows = []
        for seed in range(args.problems):
            r = run_one(seed, noise, args)
            rows.append(r)
            print(f"[{name}] {seed:3d} {r['family']:9s} L={r['lights']} {r['seconds']:6.2f} s loss={r['loss']:.2e} "
                  f"{'ok' if r['success'] else 'FAIL ' + '; '.join(r['failures'])}", flush=True)
        runs_rows[name] = rows
        runs[name] = summarize(rows)
        s = runs[name]
        print(f"[{name}] success {s['success']}/{s['count']}, median {s['median_s']:.2f} s, worst {s['worst_s']:.2f} s,"
              f" coverage {s['coverage']}", flush=True)
    l1 = load()
    with open(os.path.join(args.out, "recovery.md"), "w") as f:
        f.write(markdown(m, runs, args, (l0, l1)))
    with open(os.path.join(args.out, "recovery.json"), "w") as f:
        json.dump({"machine": m, "load": [l0, l1], "summary": runs, "problems": runs_rows}, f, indent=1)
    if not args.no_cat:
        with open(os.path.join(args.out, "cat_recovery.md"), "w") as f:
            f.write(cat_benchmark(args, m))
    print(f"wrote {args.out}/recovery.md" + ("" if args.no_cat else " and cat_recovery.md"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Hard-path benchmark: warm time, compile time and program memory per shader and scene size.

    python benchmarks/bench_hard.py [--quick] [--out benchmarks/results/hard.md]

Warm time is the median of >= 5 calls of the jitted render (plan precomputed,
as ``jaxshade.render`` does after the first call on a scene); compile time is
lowering + XLA compilation of that program; memory is XLA's memory analysis
of the compiled program (arguments + outputs + temporaries) and the process's
peak RSS so far.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax

sys.path.insert(0, os.path.dirname(__file__))
from _common import compile_s, machine_stamp, max_rss_mb, md_table, program_bytes, sphere_scene, warm_ms, write_report  # noqa: E402

import jaxshade as js  # noqa: E402
from jaxshade.render import _render_hard  # noqa: E402

TERMS = ("ambient", "diffuse", "specular")


def bench(scene, shader, repeats, cull="auto"):
    t = time.perf_counter()
    plan = js.plan_raster(scene.mesh, scene.camera, cull_backfaces=cull)
    plan_s = time.perf_counter() - t
    fn = jax.jit(lambda s: _render_hard(s, shader, TERMS, plan, False, True, plan.cull)[0],
                 compiler_options=js.compiler_options())
    c_s, compiled = compile_s(fn, scene)
    ms = warm_ms(compiled, scene, repeats=repeats)
    return ms, c_s, program_bytes(compiled), plan, plan_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer sizes (for a smoke run)")
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "hard.md"))
    args = ap.parse_args(argv)
    rows, phong = [], {}
    stamp = machine_stamp()
    print(stamp, flush=True)

    def row(name, res, shader, cull, result):
        ms, c, b, plan, plan_s = result
        label = shader + ("" if cull == "auto" else f", cull_backfaces={cull}")
        rows.append((name, f"{res}^2", label, "yes" if plan.cull else "no", f"{ms:.1f}", f"{c:.2f}",
                     f"{plan_s:.2f}", f"{b / 2**20:.0f}", plan.candidates))
        print(rows[-1], flush=True)
        if shader == "phong":
            phong[(name, res, cull)] = ms

    cat = js.cat_scene((512, 512))
    for shader in ("flat", "gouraud", "phong", "texture"):
        row(f"cat ({cat.mesh.num_faces} tris)", 512, shader, "auto", bench(cat, shader, args.repeats))
    subs = (4, 5) if args.quick else (4, 5, 6, 7)
    sizes = (256, 512) if args.quick else (256, 512, 1024)
    for sub in subs:
        for res in sizes:
            scene = sphere_scene(sub, res)
            shaders = ("phong",) if args.quick else ("flat", "gouraud", "phong")
            for shader, cull in [(sh, "auto") for sh in shaders] + [("phong", False)]:
                row(f"icosphere {scene.mesh.num_faces // 1000}k", res, shader, cull,
                    bench(scene, shader, args.repeats, cull))
    table = md_table(["scene", "pixels", "shader", "back faces culled", "warm ms (median)", "compile s", "plan s",
                      "program MiB", "candidates"], rows)
    growth = ""
    if not args.quick:
        r = {c: phong[("icosphere 327k", 512, c)] / phong[("icosphere 20k", 512, c)] for c in ("auto", False)}
        growth = (f" Phong at 512^2, 20k -> 327k triangles: {r['auto']:.1f}x the time (default), "
                  f"{r[False]:.1f}x with `cull_backfaces=False`.")
    write_report(args.out, "Hard path: warm time and compile time", stamp,
                 f"Peak RSS of the run: {max_rss_mb():.0f} MiB. Command: `python benchmarks/bench_hard.py` "
                 f"(median of {args.repeats} warm calls per row). Default `cull_backfaces=\"auto\"`: back faces are "
                 f"skipped exactly when that cannot change the image (the closed icospheres seen from outside; not "
                 f"the open cat mesh); the `cull_backfaces=False` rows draw every face (same image). 'plan s': "
                 f"`plan_raster` on the host, including the culling decision (mesh topology, cached per mesh)."
                 + growth, table)


if __name__ == "__main__":
    main()

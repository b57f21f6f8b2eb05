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

import jax

sys.path.insert(0, os.path.dirname(__file__))
from _common import (compile_s, machine_stamp, max_rss_mb, md_table, program_bytes, sphere_scene, warm_ms,  # noqa: E402
                     write_report)

import jaxshade as js  # noqa: E402
from jaxshade.render import _render_hard  # noqa: E402

TERMS = ("ambient", "diffuse", "specular")


def bench(scene, shader, repeats, cull=False):
    plan = js.plan_raster(scene.mesh, scene.camera, cull_backfaces=cull)
    fn = jax.jit(lambda s: _render_hard(s, shader, TERMS, plan, False, True, cull)[0])
    c_s, compiled = compile_s(fn, scene)
    ms = warm_ms(compiled, scene, repeats=repeats)
    return ms, c_s, program_bytes(compiled), plan


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer sizes (for a smoke run)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "hard.md"))
    args = ap.parse_args(argv)
    rows = []
    stamp = machine_stamp()
    print(stamp, flush=True)
    cat = js.cat_scene((512, 512))
    for shader in ("flat", "gouraud", "phong", "texture"):
        ms, c, b, plan = bench(cat, shader, args.repeats)
        rows.append(("cat (3954 tris)", "512^2", shader, f"{ms:.1f}", f"{c:.2f}", f"{b / 2**20:.0f}", plan.candidates))
        print(rows[-1], flush=True)
    subs = (4, 5) if args.quick else (4, 5, 6, 7)
    sizes = (256, 512) if args.quick else (256, 512, 1024)
    for sub in subs:
        for res in sizes:
            scene = sphere_scene(sub, res)
            variants = [("phong", False)] if args.quick else [("flat", False), ("gouraud", False), ("phong", False)]
            for shader, cull in variants + [("phong", True)]:
                ms, c, b, plan = bench(scene, shader, args.repeats, cull)
                rows.append((f"icosphere {scene.mesh.num_faces // 1000}k", f"{res}^2",
                             shader + (", cull_backfaces" if cull else ""), f"{ms:.1f}", f"{c:.2f}",
                             f"{b / 2**20:.0f}", plan.candidates))
                print(rows[-1], flush=True)
    table = md_table(["scene", "pixels", "shader", "warm ms (median)", "compile s", "program MiB", "candidates"], rows)
    write_report(args.out, "Hard path: warm time and compile time", stamp,
                 f"Peak RSS of the run: {max_rss_mb():.0f} MiB. Command: `python benchmarks/bench_hard.py`. "
                 f"`cull_backfaces`: back faces skipped "
                 f"(same image for these closed spheres).", table)


if __name__ == "__main__":
    main()

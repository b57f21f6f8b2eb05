"""Soft versus hard coverage: warm forward and forward+backward times, fragments and memory.

    python benchmarks/bench_soft.py [--quick] [--out benchmarks/results/soft.md]

Forward: the jitted render of the scene. Forward+backward: gradient of an L2
image loss (against the hard render of the true scene) with respect to the
material, the light positions and the vertex positions. Times are medians of
warm calls; memory is XLA's memory analysis of the compiled gradient program
(arguments + outputs + temporaries); bytes per fragment divide it by the
plan's capacities.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(__file__))
from _common import compile_s, machine_stamp, md_table, program_bytes, sphere_scene, write_report  # noqa: E402

import jaxshade as js  # noqa: E402


def programs(scene, cov, plan, target):
    """(forward, forward+backward) jitted programs of one coverage and their arguments."""
    mesh = scene.mesh

    def img(mat, lpos, verts):
        s = scene.replace(material=mat, lights=js.PointLights(lpos, scene.lights.intensities),
                          mesh=dataclasses.replace(mesh, verts=verts))
        return js.render(s, coverage=cov, plan=plan, check_capacity=False)

    def loss(*a):
        return jnp.mean((img(*a) - target) ** 2)

    args = (scene.material, scene.lights.positions + 0.05, mesh.verts)
    opts = js.compiler_options()  # jaxshade's per-program XLA options (its own programs get them)
    return (jax.jit(img, compiler_options=opts), jax.jit(jax.grad(loss, argnums=(0, 1, 2)), compiler_options=opts),
            args)


def case(name, scene, coverages, repeats):
    """One scene: every coverage compiled, then timed interleaved (round by round), medians."""
    target = js.render(scene)
    compiled, rows = [], []
    for label, cov in coverages:
        plan = js.plan_raster(scene.mesh, scene.camera, soft=None if cov == "hard" else cov)
        _, fr = js.render_with_fragments(scene, coverage=cov, plan=plan)
        assert int(fr.dropped) == 0
        fwd, bwd, args = programs(scene, cov, plan, target)
        c_f, fwd_c = compile_s(fwd, *args)
        c_b, bwd_c = compile_s(bwd, *args)
        compiled.append((label, cov, plan, fwd_c, bwd_c, args, c_f, c_b))
    times = {label: ([], []) for label, *_ in compiled}
    for _ in range(repeats):  # interleaved: a load change hits every coverage alike
        for label, _, _, fwd_c, bwd_c, args, _, _ in compiled:
            for k, fn in enumerate((fwd_c, bwd_c)):
                jax.block_until_ready(fn(*args))
                t = time.perf_counter()
                jax.block_until_ready(fn(*args))
                times[label][k].append(1e3 * (time.perf_counter() - t))
    hard_b = statistics.median(times["hard"][1])
    for label, cov, plan, _fwd_c, bwd_c, _args, c_f, c_b in compiled:
        f_ms, b_ms = (statistics.median(t) for t in times[label])
        mem = program_bytes(bwd_c)
        if cov == "hard":
            work = f"{plan.candidates} candidates"
        elif cov.mode == "edge":
            work = f"{plan.candidates} candidates + {plan.edges} edge pairs"
        else:
            work = f"{plan.fragments} live fragments"
        rows.append((name, f"{scene.camera.resolution[0]}^2", label, f"{f_ms:.1f}", f"{b_ms:.1f}",
                     f"{b_ms / hard_b:.2f}x", f"{c_f:.1f} / {c_b:.1f}", work, f"{mem / 2**20:.0f}"))
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--no-blur", action="store_true", help="leave out the blur-mode rows")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "soft.md"))
    args = ap.parse_args(argv)
    stamp = machine_stamp()
    print(stamp, flush=True)
    edge, blur = js.Soft(), js.Soft(mode="blur")
    small = [("hard", "hard"), ("soft (edge, default)", edge)] + ([] if args.no_blur else [("soft (blur)", blur)])
    large = [("hard", "hard"), ("soft (edge, default)", edge)]  # the blur needs GBs here (see docs/performance.md)
    rows = []
    sizes = (256,) if args.quick else (256, 512)
    for res in sizes:
        rows += case("cat (3954 tris)", js.cat_scene((res, res)), small, args.repeats)
    if not args.quick:
        rows += case("icosphere 20k", sphere_scene(5, 512), large, args.repeats)
        rows += case("icosphere 80k", sphere_scene(6, 512), large, args.repeats)
    table = md_table(["scene", "pixels", "coverage", "forward ms", "fwd+bwd ms", "fwd+bwd / hard fwd+bwd",
                      "compile s (fwd / fwd+bwd)", "work per image (plan capacities)", "fwd+bwd program MiB"], rows)
    write_report(args.out, "Soft versus hard coverage", stamp,
                 f"Soft coverage, edge mode (the default `coverage=\"soft\"`, `Soft()`: width {edge.width} px) and "
                 f"blur mode (`Soft(mode=\"blur\")`: sigma {blur.sigma} px, gamma {blur.gamma}, eps {blur.eps}, "
                 f"support radius {blur.support():.2f} px). Forward: the jitted render; forward+backward: the gradient "
                 "w.r.t. material, light positions and vertex positions of an L2 loss against the hard image. Medians "
                 f"of {args.repeats} warm calls, the coverages of a scene timed interleaved round by round; compile "
                 "time separately. Command: `python benchmarks/bench_soft.py`.", table)


if __name__ == "__main__":
    main()

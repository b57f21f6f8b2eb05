"""Soft versus hard coverage: warm forward and forward+backward times, fragments and memory.

    python benchmarks/bench_soft.py [--quick] [--out benchmarks/results/soft.md]

Forward: the jitted render of the scene. Forward+backward: gradient of an L2
image loss (against the hard render of the true scene) with respect to the
material, the light positions and the vertex positions. Times are medians of
warm calls; memory is XLA's memory analysis of the compiled gradient program
(arguments + outputs + temporaries); bytes per fragment divide it by the
plan's live-fragment capacity.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(__file__))
from _common import compile_s, machine_stamp, md_table, program_bytes, sphere_scene, warm_ms, write_report  # noqa: E402

import jaxshade as js  # noqa: E402


def case(name, scene, soft, repeats):
    target = js.render(scene)
    mesh = scene.mesh
    rows = []
    for label, cov in (("hard", "hard"), ("soft", soft)):
        plan = js.plan_raster(mesh, scene.camera, soft=soft) if cov != "hard" else js.plan_raster(mesh, scene.camera)

        def img(mat, lpos, verts, cov=cov, plan=plan):
            s = scene.replace(material=mat, lights=js.PointLights(lpos, scene.lights.intensities),
                              mesh=dataclasses.replace(mesh, verts=verts))
            return js.render(s, coverage=cov, plan=plan)

        def loss(*a):
            return jnp.mean((img(*a) - target) ** 2)

        args = (scene.material, scene.lights.positions + 0.05, mesh.verts)
        fwd = jax.jit(img, compiler_options=js.compiler_options())
        bwd = jax.jit(jax.grad(loss, argnums=(0, 1, 2)), compiler_options=js.compiler_options())
        c_f, fwd_c = compile_s(fwd, *args)
        c_b, bwd_c = compile_s(bwd, *args)
        f_ms = warm_ms(fwd_c, *args, repeats=repeats)
        b_ms = warm_ms(bwd_c, *args, repeats=repeats)
        mem = program_bytes(bwd_c)
        frags = plan.fragments if cov != "hard" else plan.candidates
        rows.append((name, f"{scene.camera.resolution[0]}^2", label, f"{f_ms:.1f}", f"{b_ms:.1f}", f"{c_f:.1f} / {c_b:.1f}",
                     frags, f"{mem / 2**20:.0f}", f"{mem / max(frags, 1):.0f}"))
        print(rows[-1], flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "soft.md"))
    args = ap.parse_args(argv)
    stamp = machine_stamp()
    print(stamp, flush=True)
    soft = js.Soft()
    rows = []
    sizes = (256,) if args.quick else (256, 512)
    for res in sizes:
        rows += case("cat (3954 tris)", js.cat_scene((res, res)), soft, args.repeats)
    if not args.quick:
        rows += case("icosphere 20k", sphere_scene(5, 512), soft, args.repeats)
        for res in sizes:
            rows += case("icosphere 80k", sphere_scene(6, res), soft, args.repeats)
    table = md_table(["scene", "pixels", "coverage", "forward ms", "fwd+bwd ms", "compile s (fwd / fwd+bwd)",
                      "fragments (soft: live capacity; hard: candidates)", "fwd+bwd program MiB", "bytes / fragment"], rows)
    write_report(args.out, "Soft versus hard coverage", stamp,
                 f"Default softness: sigma = {soft.sigma} px, gamma = {soft.gamma}, eps = {soft.eps} (support radius "
                 f"{soft.support():.2f} px). Gradient w.r.t. material, light positions and vertex positions of an L2 "
                 f"image loss. Command: `python benchmarks/bench_soft.py`.", table)


if __name__ == "__main__":
    main()

"""Program sizes and compile times per stage, and the time to the first image in a fresh process.

    python benchmarks/compile_sizes.py [--quick] [--out benchmarks/results/compile.md]
    make bench-compile

1. First image: a fresh interpreter renders the cat at 512^2 (``jaxshade.cat_scene``,
   ``jaxshade.render``) with no compilation cache, then a second one with JAX's persistent
   cache filled by a first run (``jaxshade.enable_compilation_cache``); each split into scene
   set-up, validation, planning (on the host, with the fewest window sizes, as ``render`` plans) and
   the render program's trace / lower / compile / run.
2. Sizes per stage (this process): jaxpr equations (sub-jaxprs included), StableHLO text size,
   instructions of the optimized HLO, and trace / lower / compile seconds (wall; CPU seconds in
   parentheses, a better measure on a loaded machine), for the compiled counting pass, the
   rasterizer, the whole render program (rasterizer + shading + compositing) with every window size
   and with the fewest, a soft render and the ambient-only render of a 320-face sphere.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import jax
import jax.extend

sys.path.insert(0, os.path.dirname(__file__))
from _common import machine_stamp, md_table, sphere_scene, write_report  # noqa: E402

import jaxshade as js  # noqa: E402
from jaxshade.raster import hard as H  # noqa: E402

RENDER = sys.modules["jaxshade.render"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TERMS = ("ambient", "diffuse", "specular")


def equations(jaxpr) -> int:
    """Equations of a jaxpr, those of its sub-jaxprs (conditionals, scans, nested jits) included."""
    return sum(1 + sum(equations(s) for s in jax.extend.core.jaxprs_in_params(e.params)) for e in jaxpr.eqns)


class Clock:
    """Wall and CPU seconds of a block."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c

    def __str__(self):
        return f"{self.wall:.2f} ({self.cpu:.2f})"


def stage(jitted, *args, **kwargs) -> dict:
    """Trace, lower and compile ``jitted`` (a jaxshade program) for the arguments; sizes and times."""
    with Clock() as t_trace:
        traced = jitted.trace(*args, **kwargs)
    with Clock() as t_lower:
        lowered = traced.lower()
    with Clock() as t_compile:
        compiled = lowered.compile()
    hlo = compiled.as_text() or ""
    return dict(eqns=equations(traced.jaxpr.jaxpr), stablehlo_kb=len(lowered.as_text()) / 1024,
                hlo=sum(1 for line in hlo.splitlines() if " = " in line), trace=t_trace, lower=t_lower,
                compile=t_compile, compiled=compiled)


def sizes(quick: bool) -> list:
    cat = js.cat_scene(resolution=(512, 512))
    cat = RENDER.cast_scene(cat, cat.mesh.verts.dtype)
    # measured before plan_raster runs it: each program's first trace, lowering and compile in this process
    rows = [("cat 512^2: compiled counting pass (plan_raster off the CPU or at the near plane)",
             stage(H._count, cat.mesh.verts, cat.mesh.faces, cat.camera, 0.0, False))]
    plan = js.plan_raster(cat.mesh, cat.camera)
    fewest = js.plan_raster(cat.mesh, cat.camera, window_sizes="fewest")
    rows += [("cat 512^2: rasterizer (windows of " + str(sum(c > 0 for c in plan.capacities)) + " sizes)",
              stage(H._rasterize_jit, cat.mesh.verts, cat.mesh.faces, cat.camera, plan, False)),
             ("cat 512^2: render, phong (rasterize + shade + composite), every window size",
              stage(RENDER._render_hard_jit, cat, "phong", TERMS, plan, False, True, False)),
             (f"cat 512^2: render, phong, the fewest window sizes ({len(fewest.sizes)}; eager render's plan)",
              stage(RENDER._render_hard_jit, cat, "phong", TERMS, fewest, False, True, False))]
    sphere = sphere_scene(2, 256)
    splan = js.plan_raster(sphere.mesh, sphere.camera)
    rows.append(("sphere 320 faces 256^2: render, flat, ambient only",
                 stage(RENDER._render_hard_jit, sphere, "flat", ("ambient",), splan, False, True, splan.cull)))
    if not quick:
        small = js.cat_scene(resolution=(256, 256))
        soft = js.Soft()
        soft_plan = js.plan_raster(small.mesh, small.camera, soft=soft)
        topology = RENDER.plan_topology(soft_plan, small.mesh.faces)
        rows.append(("cat 256^2: render, soft, phong",
                     stage(RENDER._render_soft_jit, small, soft, topology, "phong", TERMS, soft_plan, False, True,
                           soft_plan.cull)))
    return [(name, r["eqns"], f"{r['stablehlo_kb']:.0f}", r["hlo"], str(r["trace"]), str(r["lower"]), str(r["compile"]))
            for name, r in rows]


# ----------------------------------------------------------------------------- the first image, in a child
CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import jax
import jaxshade as js
t_import = time.perf_counter() - t0
if sys.argv[1]:
    js.enable_compilation_cache(sys.argv[1])
R = sys.modules["jaxshade.render"]
out = {"import": t_import}
c0 = time.process_time()
t = time.perf_counter(); scene = js.cat_scene(resolution=(512, 512)); out["scene"] = time.perf_counter() - t
t = time.perf_counter(); js.validate_scene(scene); out["validate"] = time.perf_counter() - t
t = time.perf_counter(); plan = js.plan_raster(scene.mesh, scene.camera, window_sizes="fewest")  # as render plans
out["plan"] = time.perf_counter() - t
sc = R.cast_scene(scene, scene.mesh.verts.dtype)
args = (sc, "phong", ("ambient", "diffuse", "specular"), plan, False, True, False)
t = time.perf_counter(); traced = R._render_hard_jit.trace(*args); out["trace"] = time.perf_counter() - t
t = time.perf_counter(); lowered = traced.lower(); out["lower"] = time.perf_counter() - t
t = time.perf_counter(); compiled = lowered.compile(); out["compile"] = time.perf_counter() - t
t = time.perf_counter(); jax.block_until_ready(compiled(sc)); out["run"] = time.perf_counter() - t
out["first_image"] = sum(v for k, v in out.items() if k != "import")
out["first_image_cpu"] = time.process_time() - c0
# the public call, as a user makes it, in a second fresh process (see first_image_public)
print("RESULT " + json.dumps(out))
"""

PUBLIC = r"""
import json, sys, time
import jax
import jaxshade as js
if sys.argv[1]:
    js.enable_compilation_cache(sys.argv[1])
t = time.perf_counter()
jax.block_until_ready(js.render(js.cat_scene(resolution=(512, 512))))
print("RESULT " + json.dumps({"render": time.perf_counter() - t}))
"""


def child(code: str, cache: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", code, cache], capture_output=True, text=True, env=env, timeout=900,
                          check=True)
    return json.loads(proc.stdout.split("RESULT ", 1)[1])


def first_image_rows() -> list:
    keys = ("scene", "validate", "plan", "trace", "lower", "compile", "run", "first_image", "first_image_cpu")
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        cold = child(CHILD, "")
        public_cold = child(PUBLIC, "")
        child(PUBLIC, cache)  # fills the cache (jaxshade.render's programs)
        warm = child(CHILD, cache)
        public_warm = child(PUBLIC, cache)
    rows.append(["no cache"] + [f"{cold[k]:.2f}" for k in keys]
                + [f"{public_cold['render']:.2f}", f"{cold['import']:.2f}"])
    rows.append(["persistent cache filled"] + [f"{warm[k]:.2f}" for k in keys]
                + [f"{public_warm['render']:.2f}", f"{warm['import']:.2f}"])
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="sizes only, no soft render (a smoke run)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "compile.md"))
    args = ap.parse_args(argv)
    stamp = machine_stamp()
    print(stamp, flush=True)
    first = md_table(["fresh process", "scene s", "validate s", "plan s", "trace s", "lower s", "compile s", "run s",
                      "first image s (sum)", "first image CPU s",
                      "js.render(cat_scene) s", "import jaxshade s"],
                     [] if args.quick else first_image_rows())
    print(first, flush=True)
    table = md_table(["program", "jaxpr equations", "StableHLO KiB", "optimized HLO instructions",
                      "trace s (cpu)", "lower s (cpu)", "compile s (cpu)"], sizes(args.quick))
    if args.quick:
        print(table)
        return
    write_report(args.out, "Program sizes, compile times and the first image", stamp,
                 "Command: `python benchmarks/compile_sizes.py`. First image: the cat at 512^2, Phong, in a fresh "
                 "interpreter, stage by stage, wall seconds (and the CPU seconds of the whole, a better measure on "
                 "a loaded machine; the last columns: the plain `jaxshade.render(jaxshade.cat_scene("
                 "resolution=(512, 512)))` call in another fresh interpreter, and the import). Sizes: this process, "
                 "no cache; times are wall seconds with CPU seconds in parentheses.\n\n" + first,
                 "Sizes per stage:\n\n" + table)


if __name__ == "__main__":
    main()

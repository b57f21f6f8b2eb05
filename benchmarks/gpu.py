"""The renderer on a GPU: hard and soft paths, a small fit, and the fences on and off.

    python benchmarks/gpu.py [--quick] [--out benchmarks/results/gpu.md]
    python benchmarks/gpu.py --force-cpu --quick      # smoke run of every code path on the CPU
    make bench-gpu

Without a GPU (``jax.devices("gpu")`` empty or failing) it prints why and exits 0. Runs on the
first GPU (``jax.default_device``), so :func:`jaxshade._jit.platform` is "gpu": no XLA:CPU options,
no fences, and eager renders read nothing back.

* hard: the cat and an 80k-triangle icosphere at two sizes, Phong: warm ms of the jitted render
  (median), compile s, and the eager ``jaxshade.render`` call (validation and plan cached);
* soft: the cat, forward and forward+backward (material and light positions) of an L2 loss;
* fitting: ``fitting.fit`` of a small generated problem (2 views, 64^2), warm wall time;
* fences: the hard render and the soft gradient compiled with the fences forced on
  (``jaxshade._fence.set_fences("on")``, as on the CPU) and off (this backend's default),
  timed interleaved in one process.

``--force-cpu`` runs the same code on the CPU (with its own defaults: fences on) and writes to
``out/gpu_smoke.md`` unless ``--out`` is given: a check of the script, not a result.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)
from _common import machine_stamp, md_table, sphere_scene, warm_ms, write_report  # noqa: E402

import jaxshade as js  # noqa: E402
from jaxshade import _fence  # noqa: E402

TERMS = ("ambient", "diffuse", "specular")


def gpu_device():
    """The first GPU, or None."""
    try:
        devices = jax.devices("gpu")
    except RuntimeError:
        return None
    return devices[0] if devices else None


def compiled(fn, *args, fences: str | None = None):
    """(compile seconds, compiled program) of ``jax.jit(fn)``, traced with the given fence setting."""
    _fence.set_fences(fences)
    try:
        t = time.perf_counter()
        prog = jax.jit(fn, compiler_options=js.compiler_options()).lower(*args).compile()
        return time.perf_counter() - t, prog
    finally:
        _fence.set_fences(None)


def interleaved_ms(progs: dict, args, repeats: int) -> dict:
    """Median warm ms of each compiled program, the programs called in turn."""
    for p in progs.values():
        jax.block_until_ready(p(*args))
    ts = {k: [] for k in progs}
    for _ in range(repeats):
        for k, p in progs.items():
            t = time.perf_counter()
            jax.block_until_ready(p(*args))
            ts[k].append(time.perf_counter() - t)
    return {k: 1e3 * statistics.median(v) for k, v in ts.items()}


def hard_rows(scenes, repeats):
    rows = []
    for name, scene in scenes:
        plan = js.plan_raster(scene.mesh, scene.camera)
        c, prog = compiled(lambda mat: js.render(scene.replace(material=mat), plan=plan), scene.material)
        warm = warm_ms(prog, scene.material, repeats=repeats)
        eager = warm_ms(lambda s: js.render(s), scene, repeats=repeats)
        M, N = scene.camera.resolution
        rows.append((name, f"{M}x{N}", f"{warm:.2f}", f"{eager:.2f}", f"{c:.1f}"))
        print(rows[-1], flush=True)
    return rows


def soft_case(scene):
    """(loss gradient function, its arguments) for the soft path."""
    soft = js.Soft()
    plan = js.plan_raster(scene.mesh, scene.camera, soft=soft)
    target = js.render(scene)

    def image(mat, lpos):
        s = scene.replace(material=mat, lights=js.PointLights(lpos, scene.lights.intensities))
        return js.render(s, coverage=soft, plan=plan)

    def loss(mat, lpos):
        return jnp.mean((image(mat, lpos) - target) ** 2)

    return image, jax.grad(loss, argnums=(0, 1)), (scene.material, scene.lights.positions + 0.05)


def soft_rows(scenes, repeats):
    rows = []
    for name, scene in scenes:
        image, grad, args = soft_case(scene)
        c_f, fwd = compiled(image, *args)
        c_b, bwd = compiled(grad, *args)
        M, N = scene.camera.resolution
        rows.append((name, f"{M}x{N}", f"{warm_ms(fwd, *args, repeats=repeats):.2f}",
                     f"{warm_ms(bwd, *args, repeats=repeats):.2f}", f"{c_f:.1f} / {c_b:.1f}"))
        print(rows[-1], flush=True)
    return rows


def fitting_rows(resolution, steps):
    import fitting
    from fitting import problems

    pb = problems.make_problem(3, family="icosphere", resolution=resolution, views=2, num_lights=1)
    kw = dict(cameras=pb.cameras, steps=steps, progress=False, report=False)
    t = time.perf_counter()
    fitting.fit(pb.scene, pb.targets, **kw)
    first = time.perf_counter() - t
    t = time.perf_counter()
    res = fitting.fit(pb.scene, pb.targets, **kw)
    warm = time.perf_counter() - t
    row = (f"icosphere, 2 views, {resolution[0]}x{resolution[1]}, {steps} Adam steps + refinement", f"{warm:.2f}",
           f"{first - warm:.1f}", f"{res.loss:.2e}")
    print(row, flush=True)
    return [row]


def fence_rows(hard_scene, soft_scene, repeats):
    rows = []
    plan = js.plan_raster(hard_scene.mesh, hard_scene.camera)
    cases = [("hard render, phong", hard_scene,
              lambda mat: js.render(hard_scene.replace(material=mat), plan=plan), (hard_scene.material,))]
    _, grad, args = soft_case(soft_scene)
    cases.append(("soft forward+backward", soft_scene, grad, args))
    for name, scene, fn, args in cases:
        progs = {mode: compiled(fn, *args, fences=mode)[1] for mode in ("on", "off")}
        ms = interleaved_ms(progs, args, repeats)
        M, N = scene.camera.resolution
        rows.append((name, f"{M}x{N}", f"{ms['on']:.2f}", f"{ms['off']:.2f}", f"{ms['on'] / ms['off']:.2f}"))
        print(rows[-1], flush=True)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes, few repeats (a smoke run)")
    ap.add_argument("--force-cpu", action="store_true", help="run on the CPU (smoke test of the code paths)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--out", default=None, help="markdown report (default: benchmarks/results/gpu.md; "
                                                "with --force-cpu: out/gpu_smoke.md)")
    args = ap.parse_args(argv)
    device = jax.devices("cpu")[0] if args.force_cpu else gpu_device()
    if device is None:
        print("benchmarks/gpu.py: skipped: no GPU (jax.devices('gpu') is empty here; install jax with CUDA "
              "support on a machine with a GPU, or pass --force-cpu to check the script)")
        return 0
    out = args.out or (os.path.join("out", "gpu_smoke.md") if args.force_cpu
                       else os.path.join(HERE, "results", "gpu.md"))
    repeats = args.repeats or (2 if args.quick else 15)
    with jax.default_device(device):
        stamp = f"{machine_stamp()}; device {device.device_kind} ({device.platform})"
        print(stamp, flush=True)
        if args.quick:
            hard = [("cat (3954 tris)", js.cat_scene(resolution=(64, 64)))]
            soft = [("cat (3954 tris)", js.cat_scene(resolution=(48, 48)))]
            fit_res, fit_steps = (24, 24), 4
        else:
            hard = [("cat (3954 tris)", js.cat_scene(resolution=(r, r))) for r in (512, 1024)]
            hard += [("icosphere 80k", sphere_scene(6, r)) for r in (512, 1024)]
            soft = [("cat (3954 tris)", js.cat_scene(resolution=(r, r))) for r in (256, 512)]
            fit_res, fit_steps = (64, 64), 100
        tables = [
            "Hard path (jitted render with a plan; eager `jaxshade.render`: validation and plan cached):\n\n"
            + md_table(["scene", "pixels", "jitted ms", "eager ms", "compile s"], hard_rows(hard, repeats)),
            "Soft path (L2 loss; gradient w.r.t. material and light positions):\n\n"
            + md_table(["scene", "pixels", "forward ms", "fwd+bwd ms", "compile s (fwd / fwd+bwd)"],
                       soft_rows(soft, repeats)),
            "Fitting (`fitting.fit`, second call: compiled programs reused):\n\n"
            + md_table(["problem", "warm s", "compile s", "final loss"], fitting_rows(fit_res, fit_steps)),
            "Fences forced on (as on the CPU) versus off (this backend's default), interleaved:\n\n"
            + md_table(["program", "pixels", "fences on ms", "fences off ms", "on / off"],
                       fence_rows(hard[0][1], soft[0][1], repeats)),
        ]
    write_report(out, "jaxshade on a GPU" if not args.force_cpu else "jaxshade GPU benchmark: CPU smoke run", stamp,
                 "Command: `python benchmarks/gpu.py`" + (" --force-cpu" if args.force_cpu else "")
                 + (" --quick" if args.quick else "") + f". Medians of {repeats} warm calls.",
                 "\n\n".join(tables))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The bounce light's cost in a fit (issue 24): one-time set-up and a Jacobian's time with and without it.

    python benchmarks/photo/bounce_cost.py [--problems 23,28,31] [--repeats 5] [--options matching,no-bounce]

For each problem, the benchmark's matching model (``run.start_scene``) and its ``no-bounce`` ablation (or the
``--options`` given; ``no-bounce-specular``, the coated bounce without its GGX view, on rough plastic only): the
seconds to set the fit up (``fitting.solve.prepare``: rasterization, the samples' form factors, the patches'
``G_pp``), the size of the samples' form factors, and the warm time of one residual-and-Jacobian evaluation
(``fitting.solve.residuals_and_jacobian`` at the fit's start, every sample of the EXR target; best of
``--repeats``), and of a plain ``jaxshade.render`` of the first view at the true lights. Prints a Markdown
table.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE]
import run as R  # noqa: E402

import jaxshade as js  # noqa: E402
from fitting import solve as S  # noqa: E402

P, T = R.P, R.T


def measure(pb, tgt, option: str, repeats: int) -> dict:
    scene = R.start_scene(pb, option)
    t = time.perf_counter()
    static, data, renderer, values, _, _ = S.prepare(scene, list(tgt.linear), free=R.free_names(pb),
                                                     cameras=pb.cameras, encoding="linear",
                                                     masks=[a >= R.MASK_ALPHA for a in tgt.alpha])
    jax.block_until_ready(data)
    setup = time.perf_counter() - t
    phi = static.spec.flatten(values)
    jax.block_until_ready(S.residuals_and_jacobian(static, phi, data))  # compiled here
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(S.residuals_and_jacobian(static, phi, data))
        best = min(best, time.perf_counter() - t)
    view = scene.replace(lights=pb.scene.lights, directional=pb.scene.directional, camera=pb.cameras[0])
    jax.block_until_ready(js.render(view))
    render = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(js.render(view))
        render = min(render, time.perf_counter() - t)
    b = data.render.bounce
    return {"setup_s": setup, "jacobian_s": best, "render_s": render, "samples": int(np.sum(renderer.counts)),
            "patches": 0 if b is None else b.interreflection.num_patches,
            "form_factor_mb": 0.0 if b is None else sum(w.size * w.dtype.itemsize for w in (b.weights, b.specular)
                                                        if w is not None) / 2 ** 20}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default="23,28,31")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--options", default="matching,no-bounce", help="comma list of run.py model options")
    args = ap.parse_args(argv)
    pbs = P.photo_problems()
    pbs = [pbs[int(k)] for k in args.problems.split(",")]
    tgts = T.make_targets(pbs, quiet=True)
    print(f"{R.machine_stamp()}\n")
    print("| problem | model | samples | patches | form factors (MB) | set-up (s) | Jacobian (s, warm) | render (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for pb, tgt in zip(pbs, tgts):
        for option in args.options.split(","):
            if option == "no-bounce-specular" and not R.uses_ggx(pb, "matching"):
                continue
            m = measure(pb, tgt, option, args.repeats)
            print(f"| {pb.name} | {option} | {m['samples']} | {m['patches']} | {m['form_factor_mb']:.0f} | "
                  f"{m['setup_s']:.2f} | {m['jacobian_s']:.3f} | {m['render_s']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

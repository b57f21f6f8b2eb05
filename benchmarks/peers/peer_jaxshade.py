"""jaxshade on the peers' workload (run with the project's .venv python; see workload.py).

    python benchmarks/peers/peer_jaxshade.py [--quick] [--images DIR] [--out FILE]

forward: the hard path (plan from ``jaxshade.plan_raster`` computed once and checked to fit), jitted with
``check_capacity=False``, phong shader (per-pixel lighting, perspective-correct interpolation), float32.
fwd+bwd: jitted ``jax.grad`` of the image MSE w.r.t. material and light positions through the same render.
soft forward / soft fwd+bwd: the same with ``coverage=jaxshade.Soft()`` (the default edge mode).
fit step: what the fitter runs per step with fixed geometry -- the MSE and its gradient through
``fitting.objective.predict`` (deferred shading of the fragments rasterized once by ``make_renderer``).

Variants (set by run_all.py): ``JAXSHADE_PEER_NOCULL=1`` draws every face; ``JAXSHADE_PEER_SHADER=gouraud``
lights per vertex (DEODR's model). Both run the hard-path workloads only.
"""
from __future__ import annotations

import importlib.util
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxshade as js

_spec = importlib.util.spec_from_file_location("peers_workload", os.path.join(os.path.dirname(__file__), "workload.py"))
W = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(W)

DT = np.float32
#: the default culls back faces where that is exact (here: yes); run_all's "jaxshade, cull_backfaces=False"
#: column draws every face
NOCULL = os.environ.get("JAXSHADE_PEER_NOCULL", "0") == "1"
CULL = False if NOCULL else "auto"
#: run_all's "jaxshade, gouraud" column lights per vertex, DEODR's shading model
SHADER = os.environ.get("JAXSHADE_PEER_SHADER", "phong")
VARIANT = "jaxshade_nocull" if NOCULL else "jaxshade" if SHADER == "phong" else f"jaxshade_{SHADER}"


def scene_of(sub: int, res: int) -> js.Scene:
    v, f = W.icosphere(sub)
    sensor = DT(2 * np.tan(np.radians(W.FOV_Y_DEG) / 2))
    cam = js.Camera(eye=W.EYE.astype(DT), target=W.TARGET.astype(DT), up=W.UP.astype(DT), focal=DT(1.0),
                    sensor=(sensor, sensor), resolution=(res, res))
    return js.Scene(mesh=js.Mesh(verts=v.astype(DT), faces=f, colors=W.vertex_colors(v).astype(DT)), camera=cam,
                    lights=js.PointLights(positions=W.LIGHT_POSITIONS.astype(DT),
                                          intensities=W.LIGHT_INTENSITIES.astype(DT)),
                    material=js.Material(**{k: DT(x) for k, x in W.MATERIAL.items()}), ambient=DT(W.AMBIENT),
                    background=W.BACKGROUND.astype(DT))


def perturbed_args():
    return (js.Material(**{k: DT(x) for k, x in W.PERTURBED.items()}), jnp.asarray(W.LIGHT_POSITIONS_PERTURBED, DT))


def flat_grad(g):
    mat, lpos = g
    return np.concatenate([[float(mat.ka), float(mat.kd), float(mat.ks), float(mat.n)], np.asarray(lpos).ravel()])


_LIT = {"phong": "per-pixel lighting", "gouraud": "lit per vertex, interpolated"}
_RENDERS = {}


def renderer_of(sub: int, res: int, soft: bool):
    """(scene, image function of (scene, material, light positions), its jitted version), built once per
    configuration so that a forward compiled for one workload also serves as the target render of the others.

    The scene is an argument, not a closure: closed-over geometry is a constant under jit, and XLA may
    fold the parts that depend on it alone (vertex normals) at compile time, out of the timed calls."""
    key = (sub, res, soft)
    if key not in _RENDERS:
        scene = scene_of(sub, res)
        coverage = js.Soft() if soft else "hard"
        plan = js.plan_raster(scene.mesh, scene.camera, soft=coverage if soft else None, cull_backfaces=CULL)

        # the plan fits this geometry (the timed calls change only material and lights): checked here once,
        # so the timed programs leave the in-program check out (it would cost JAX's fast dispatch path)
        _, frags = js.render_with_fragments(scene, coverage=coverage, plan=plan, cull_backfaces=CULL, shader=SHADER)
        if int(frags.dropped):
            raise RuntimeError(f"the plan dropped {int(frags.dropped)} windows/fragments")

        def img(sc, m, p):
            return js.render(sc.replace(material=m, lights=js.PointLights(p, sc.lights.intensities)),
                             coverage=coverage, plan=plan, cull_backfaces=CULL, shader=SHADER, check_capacity=False)

        _RENDERS[key] = (scene, img, jax.jit(img, compiler_options=js.compiler_options()))
    return _RENDERS[key]


def run(kind, sub, res, repeats):
    soft = kind.startswith("soft")
    scene, img, fwd = renderer_of(sub, res, soft)
    mat, lpos = perturbed_args()
    if kind.endswith("forward"):  # timed first: its first call includes the compile
        first, ms, _ = W.time_calls(lambda: jax.block_until_ready(fwd(scene, mat, lpos)), repeats)
        return {"ms": ms, "first_s": first, "image": np.asarray(fwd(scene, scene.material, scene.lights.positions)),
                "computes": (f"soft coverage (jaxshade.Soft(): edge mode, width {js.Soft().width} px, on the exact "
                             "z-buffer)" if soft else "hard z-buffer")
                + f", {SHADER} shader ({_LIT[SHADER]}), float32, jitted with a precomputed plan (checked once to fit)"}
    true = fwd(scene, scene.material, scene.lights.positions)  # compiled already when the forward workload ran
    if kind == "fit step":
        from fitting.objective import make_renderer, predict

        renderer = make_renderer(scene)  # rasterizes once (not part of the step)
        target = jnp.asarray(renderer.samples_of([true]))
        cfg, data = renderer.config, renderer.data
        real = data.real[..., None].astype(target.dtype)

        def loss(m, p):
            pred = predict(cfg, data, m, js.PointLights(p, scene.lights.intensities), scene.ambient)
            return jnp.sum(real * (pred - target) ** 2) / (3 * res * res)  # background pixels: constant error 0

        step = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), compiler_options=js.compiler_options())
        first, ms, (_, g) = W.time_calls(lambda: jax.block_until_ready(step(mat, lpos)), repeats)
        return {"ms": ms, "first_s": first, "setup_s": renderer.seconds, "samples": renderer.counts[0],
                "grad": flat_grad(g), "computes": "fitting step with fixed geometry: deferred phong shading of the "
                                                  "covered pixels (no rasterization), MSE + gradient"}
    grad = jax.jit(jax.grad(lambda sc, m, p: jnp.mean((img(sc, m, p) - true) ** 2), argnums=(1, 2)),
                   compiler_options=js.compiler_options())
    first, ms, g = W.time_calls(lambda: jax.block_until_ready(grad(scene, mat, lpos)), repeats)
    return {"ms": ms, "first_s": first, "grad": flat_grad(g),
            "computes": ("soft coverage" if soft else "hard z-buffer") + f", {SHADER} shader, float32; "
                        "jax.grad of the image MSE w.r.t. material and light positions"}


def main(argv=None):
    # the soft rows: the default (Phong) and the Gouraud variant (DEODR's shading model, the like-for-like row)
    hard_only = lambda key: (VARIANT == "jaxshade" or key.startswith(("forward", "fwd+bwd"))  # noqa: E731
                             or (VARIANT == "jaxshade_gouraud" and key.startswith("soft")))
    return W.runner_main(VARIANT, run, hard_only,
                         {"jaxshade": getattr(js, "__version__", "dev"), "jax": jax.__version__,
                          "backend": jax.default_backend()}, argv)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))  # fitting/
    main()

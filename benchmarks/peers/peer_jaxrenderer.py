"""jaxrenderer 0.3.2 on the peers' workload (run with benchmarks/.peers/jaxrenderer/bin/python; jax 0.4.38 CPU).

jaxrenderer's pipeline (``renderer.pipeline.render``) evaluates every pixel against every triangle
(a scan over rows, vmapped over columns and primitives): its cost grows with pixels x triangles, so
only the small configurations are run. Its bundled shaders light with one directional light, so the
workload's model runs in a custom shader written against its Shader API: the vertex stage passes
world position, normal and color (interpolated perspective-correctly by jaxrenderer), the fragment
stage evaluates jaxshade's Phong model with the three point lights (specular gated by N.L > 0, clip),
the mixer keeps the closest fragment. Forward and ``jax.grad`` of the image MSE w.r.t. material and
light positions, both jitted.
"""
from __future__ import annotations

import importlib.util
import os
import warnings
from typing import NamedTuple

warnings.simplefilter("ignore")  # jaxtyping's decorator-syntax notices, one per function
import jax  # noqa: E402

_update = jax.config.update
# jaxrenderer 0.3.2 sets the option "jax_array", which jax 0.4.38 no longer has; ignore just that call
jax.config.update = lambda k, v: None if k == "jax_array" else _update(k, v)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import renderer as jr  # noqa: E402
from renderer.geometry import Camera, normalise, to_homogeneous  # noqa: E402
from renderer.pipeline import render as jr_render  # noqa: E402
from renderer.shader import MixerOutput, PerFragment, PerVertex, Shader  # noqa: E402

_spec = importlib.util.spec_from_file_location("peers_workload", os.path.join(os.path.dirname(__file__), "workload.py"))
W = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(W)

#: pixels x triangles above which a configuration is not run (each call would take tens of seconds)
MAX_PIXEL_TRIANGLES = 256 * 256 * 5120


class Extra(NamedTuple):
    position: jnp.ndarray  # [V, 3] world
    normal: jnp.ndarray  # [V, 3] world
    colour: jnp.ndarray  # [V, 3]
    lpos: jnp.ndarray  # [3, 3]
    lint: jnp.ndarray  # [3, 3]
    mat: jnp.ndarray  # [4] ka, kd, ks, n
    eye: jnp.ndarray  # [3]


class Varying(NamedTuple):
    position: jnp.ndarray = jnp.zeros(3)
    normal: jnp.ndarray = jnp.zeros(3)
    colour: jnp.ndarray = jnp.zeros(3)


class Canvas(NamedTuple):
    canvas: jnp.ndarray


class PhongPointShader(Shader):
    @staticmethod
    def vertex(gl_VertexID, gl_InstanceID, camera: Camera, extra: Extra):
        p = extra.position[gl_VertexID]
        return (PerVertex(gl_Position=camera.to_clip(to_homogeneous(p))),
                Varying(position=p, normal=extra.normal[gl_VertexID], colour=extra.colour[gl_VertexID]))

    @staticmethod
    def fragment(gl_FragCoord, gl_FrontFacing, gl_PointCoord, varying: Varying, extra: Extra):
        built_in = Shader.fragment(gl_FragCoord, gl_FrontFacing, gl_PointCoord, varying, extra)[0]
        ka, kd, ks, n = extra.mat[0], extra.mat[1], extra.mat[2], extra.mat[3]
        N = normalise(varying.normal)
        V = normalise(extra.eye - varying.position)
        L = jax.vmap(lambda lp: normalise(lp - varying.position))(extra.lpos)  # [3, 3]
        ndl = L @ N
        lit = ndl > 0
        rv = jnp.maximum((2 * ndl[:, None] * N[None] - L) @ V, 0.0)
        spec = jnp.where(lit, jnp.where(rv > 0, rv, 1.0) ** n * (rv > 0), 0.0)
        colour = varying.colour * (ka * W.AMBIENT + kd * jnp.sum(extra.lint * jnp.maximum(ndl, 0)[:, None], 0))
        colour = jnp.clip(colour + ks * jnp.sum(extra.lint * spec[:, None], 0), 0.0, 1.0)
        return (PerFragment(keeps=built_in.keeps, use_default_depth=built_in.use_default_depth),
                Varying(position=varying.position, normal=varying.normal, colour=colour))

    @staticmethod
    def mix(gl_FragDepth, keeps, extra: Varying):
        out, chosen = Shader.mix(gl_FragDepth, keeps, extra)
        return MixerOutput(keep=out.keep, zbuffer=out.zbuffer), Canvas(canvas=chosen.colour)


def setup(sub: int, res: int):
    v, f = W.icosphere(sub)
    cam = jr.Renderer.create_camera_from_parameters(jr.CameraParameters(
        viewWidth=res, viewHeight=res, near=0.01, far=100.0, hfov=W.FOV_Y_DEG, vfov=W.FOV_Y_DEG,
        position=jnp.asarray(W.EYE, jnp.float32), target=jnp.asarray(W.TARGET, jnp.float32),
        up=jnp.asarray(W.UP, jnp.float32)))
    nrm, col = W.vertex_normals(v, f), W.vertex_colors(v)
    faces = jnp.asarray(f)

    def image(mat, lpos):
        extra = Extra(position=jnp.asarray(v, jnp.float32), normal=jnp.asarray(nrm, jnp.float32),
                      colour=jnp.asarray(col, jnp.float32), lpos=lpos,
                      lint=jnp.asarray(W.LIGHT_INTENSITIES, jnp.float32),
                      mat=mat, eye=jnp.asarray(W.EYE, jnp.float32))
        buffers = jr.Renderer.create_buffers(res, res, colour_default=jnp.asarray(W.BACKGROUND, jnp.float32))
        canvas = jr_render(cam, PhongPointShader, buffers, faces, extra).targets[0]  # [width, height, 3], y up
        return jnp.swapaxes(canvas, 0, 1)[::-1]  # [row, column, 3], row 0 at the top

    return image


def run(kind, sub, res, repeats):
    image = setup(sub, res)
    vec = lambda m: jnp.asarray([m[k] for k in ("ka", "kd", "ks", "n")], jnp.float32)  # noqa: E731
    mat, lpos = vec(W.PERTURBED), jnp.asarray(W.LIGHT_POSITIONS_PERTURBED, jnp.float32)
    what = "every pixel against every triangle (pixels x triangles), custom per-pixel Phong shader, float32, jitted"
    fwd = jax.jit(image)
    if kind == "forward":
        first, ms, _ = W.time_calls(lambda: jax.block_until_ready(fwd(mat, lpos)), repeats)
        true = np.asarray(fwd(vec(W.MATERIAL), jnp.asarray(W.LIGHT_POSITIONS, jnp.float32)))
        return {"ms": ms, "first_s": first, "image": true, "computes": what}
    target = fwd(vec(W.MATERIAL), jnp.asarray(W.LIGHT_POSITIONS, jnp.float32))
    grad = jax.jit(jax.grad(lambda m, p: jnp.mean((image(m, p) - target) ** 2), argnums=(0, 1)))
    first, ms, g = W.time_calls(lambda: jax.block_until_ready(grad(mat, lpos)), repeats)
    return {"ms": ms, "first_s": first, "grad": np.concatenate([np.asarray(g[0]), np.asarray(g[1]).ravel()]),
            "computes": what + "; jax.grad of the image MSE w.r.t. material and light positions"}


def supports(key: str) -> bool:
    kind, sub, res = next((k, s, r) for name, k, s, r in W.WORKLOADS if name == key)
    return kind in ("forward", "fwd+bwd") and res * res * 20 * 4 ** sub <= MAX_PIXEL_TRIANGLES


def main(argv=None):
    return W.runner_main("jaxrenderer", run, supports,
                         {"jaxrenderer": "0.3.2", "jax": jax.__version__, "backend": jax.default_backend()}, argv)


if __name__ == "__main__":
    main()

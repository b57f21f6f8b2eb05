"""Mitsuba 3 (LLVM CPU variant llvm_ad_rgb) on the peers' workload (run with benchmarks/.peers/mitsuba/bin/python).

Needs DRJIT_LIBLLVM_PATH pointing at LLVM >= 16 (run_all.py sets it to Debian's libLLVM.so.19.1).
A ray tracer, not a rasterizer: ``direct`` integrator, 1 sample per pixel, box filter, one emitter
sample per pixel (one of the three point lights, chosen at random: the image is noisy by design),
no BSDF samples (a point light cannot be hit). Material: physically based, approximating Phong --
``blendbsdf`` (weight 0.5) of a ``diffuse`` lobe with reflectance 2 kd * vertex color (mesh
attribute) and a Beckmann ``roughconductor`` (no Fresnel) with alpha = sqrt(2 / (n + 2)) and
reflectance 2 ks * 8 / (n + 2); no ambient term (so no ka gradient). Point lights have inverse-square
falloff: intensities are scaled by pi (|l| - 1)^2 so that the diffuse term matches the workload's
(unattenuated) one on the sphere point closest to each light. Gradients: standard AD
(``dr.backward``) of the image MSE w.r.t. kd, ks, n and the light positions.
The cross-check image is rendered with 64 samples per pixel (the timed renders use 1).
"""
from __future__ import annotations

import importlib.util
import os

import drjit as dr
import mitsuba as mi
import numpy as np

mi.set_variant("llvm_ad_rgb")

_spec = importlib.util.spec_from_file_location("peers_workload", os.path.join(os.path.dirname(__file__), "workload.py"))
W = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(W)

SCALE = np.pi * (np.linalg.norm(W.LIGHT_POSITIONS, axis=1) - 1.0) ** 2
CHECK_SPP = 64


def build(sub: int, res: int):
    v, f = W.icosphere(sub)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({
        "type": "blendbsdf", "weight": 0.5,
        "bsdf_0": {"type": "diffuse", "reflectance": {"type": "mesh_attribute", "name": "vertex_color"}},
        "bsdf_1": {"type": "roughconductor", "material": "none", "distribution": "beckmann", "alpha": 0.3,
                   "specular_reflectance": 1.0}})
    mesh = mi.Mesh("icosphere", vertex_count=len(v), face_count=len(f), has_vertex_normals=True,
                   has_vertex_texcoords=False, props=props)
    mesh.add_attribute("vertex_color", 3, np.zeros(3 * len(v), np.float32))
    mp = mi.traverse(mesh)
    mp["vertex_positions"] = v.astype(np.float32).ravel()
    mp["faces"] = f.astype(np.uint32).ravel()
    mp["vertex_normals"] = W.vertex_normals(v, f).astype(np.float32).ravel()
    mp.update()
    d = {"type": "scene",
         "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
         "sensor": {"type": "perspective", "fov": W.FOV_Y_DEG, "fov_axis": "y",
                    "to_world": mi.ScalarTransform4f().look_at(origin=W.EYE.tolist(), target=W.TARGET.tolist(),
                                                               up=W.UP.tolist()),
                    "film": {"type": "hdrfilm", "width": res, "height": res, "rfilter": {"type": "box"},
                             "pixel_format": "rgba"},
                    "sampler": {"type": "independent", "sample_count": 1}},
         "mesh": mesh}
    for j in range(3):
        d[f"light{j}"] = {"type": "point", "position": W.LIGHT_POSITIONS[j].tolist(),
                          "intensity": {"type": "rgb", "value": (W.LIGHT_INTENSITIES[j] * SCALE[j]).tolist()}}
    scene = mi.load_dict(d)
    return scene, mi.traverse(scene), mi.Float(W.vertex_colors(v).astype(np.float32).ravel())


def set_params(params, colors, kd, ks, n, lpos):
    params["mesh.vertex_color"] = colors * (2 * kd)
    params["mesh.bsdf.bsdf_1.alpha.value"] = dr.sqrt(2 / (n + 2))
    params["mesh.bsdf.bsdf_1.specular_reflectance.value"] = 2 * ks * 8 / (n + 2)
    for j in range(3):
        params[f"light{j}.position"] = lpos[j]
    params.update()


def leaves(p, grad=False):
    kd, ks, n = (mi.Float(float(p[k])) for k in ("kd", "ks", "n"))
    lpos = [mi.Point3f(*(float(x) for x in row)) for row in p["lights"]]
    if grad:
        dr.enable_grad(kd, ks, n, *lpos)
    return kd, ks, n, lpos


def run(kind, sub, res, repeats):
    scene, params, colors = build(sub, res)
    true = dict(W.MATERIAL, lights=W.LIGHT_POSITIONS)
    pert = dict(W.PERTURBED, lights=W.LIGHT_POSITIONS_PERTURBED)
    what = "ray-traced (direct integrator, 1 spp, one light sample per pixel), diffuse + Beckmann lobes, no ambient"
    seed = [0]

    def render(p, spp=1):
        set_params(params, colors, *leaves(p))
        seed[0] += 1
        img = mi.render(scene, params, spp=spp, seed=seed[0])
        dr.eval(img)
        return img

    if kind == "forward":
        first, ms, _ = W.time_calls(lambda: np.asarray(render(pert)), repeats)
        rgba = np.asarray(render(true, CHECK_SPP))
        image = rgba[..., :3] + (1 - rgba[..., 3:]) * W.BACKGROUND  # misses: the white background
        return {"ms": ms, "first_s": first, "image": image, "computes": what}
    target = mi.TensorXf(render(true, 16))

    def fwd_bwd():
        kd, ks, n, lpos = leaves(pert, grad=True)
        set_params(params, colors, kd, ks, n, lpos)
        seed[0] += 1
        img = mi.render(scene, params, spp=1, seed=seed[0])
        loss = dr.sum(dr.square(img - target).array) / (res * res * 3)
        dr.backward(loss)
        g = [0.0] + [float(dr.grad(x)[0]) for x in (kd, ks, n)]
        for p in lpos:
            g += [float(c[0]) for c in dr.grad(p)]
        return np.array(g)

    first, ms, g = W.time_calls(fwd_bwd, repeats)
    return {"ms": ms, "first_s": first, "grad": g,
            "computes": what + "; dr.backward of the image MSE w.r.t. kd, ks, n, light positions (no ka: no ambient)"}


def main(argv=None):
    return W.runner_main("mitsuba", run, lambda key: key.startswith(("forward", "fwd+bwd")),
                         {"mitsuba": mi.__version__, "drjit": dr.__version__, "variant": mi.variant()}, argv)


if __name__ == "__main__":
    main()

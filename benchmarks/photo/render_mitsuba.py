"""Render photograph-benchmark specs with Mitsuba 3 (standalone: runs in the Mitsuba venv, imports no jaxshade).

    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1 \\
        benchmarks/.peers/mitsuba/bin/python benchmarks/photo/render_mitsuba.py SPEC.npz [SPEC.npz ...]

A spec (written by ``benchmarks/photo/targets.py``) is an ``.npz`` holding, in Mitsuba's own units (the
conversion from jaxshade's lives in ``problems.py``, :func:`mitsuba_spec`):

* ``verts`` float32 [V, 3], ``faces`` uint32 [F, 3], ``normals`` float32 [V, 3] (jaxshade's vertex normals:
  the shading normals), ``reflectance`` float32 [V, 3] (the diffuse reflectance ``rho = kd * c`` per vertex,
  given to the BSDF as the mesh attribute ``vertex_reflectance``), optional ``envmap`` float32 [H, W, 3]
  (lat-long radiance, Mitsuba's orientation);
* ``meta``: a JSON string {"cameras": [{eye, target, up, fov_y, resolution: [M, N]}], "emitters": [{"type":
  "point", "position", "intensity"} | {"type": "directional", "direction" (the direction light travels),
  "irradiance"} | {"type": "constant", "radiance"} | {"type": "envmap"}], "bsdf": {"type": "diffuse"} |
  {"type": "roughplastic", "alpha", "int_ior", optional "specular_reflectance" (default 1)}, "integrator":
  {"type": "path", "max_depth": 8} | {"type": "direct"} | ..., "spp", "seed"}; optional "plane_faces" (the
  last faces, a ground plane) with "plane_bsdf" (their own BSDF: ``bounce_plastic.py`` switches the object's
  and the plane's GGX reflection off one at a time).

For each view k it writes, next to the spec (``NAME.npz`` -> folder ``NAME/``): ``view{k}.npy`` float32
[M, N, 4] (linear RGB radiance premultiplied by the coverage alpha: pixels that hit nothing are 0; emitters
are hidden, so alpha is the object's coverage), ``view{k}.exr`` (the same, written by Mitsuba's Bitmap),
``view{k}.png`` (8-bit sRGB of the un-premultiplied color, with the alpha channel), and ``done.json`` (render
seconds per view, Mitsuba version, variant). A spec whose ``done.json`` exists is skipped (the caller keys
specs by a hash of their content). Progress goes to stdout, one line per spec.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def _srgb8(linear: np.ndarray) -> np.ndarray:
    """uint8 sRGB (IEC 61966-2-1) of linear values (clipped to [0, 1]); the formula of jaxshade.color,
    written out here because this script must not import jaxshade."""
    x = np.clip(linear, 0.0, 1.0)
    v = np.where(x > 0.0031308, 1.055 * np.maximum(x, 0.0031308) ** (1 / 2.4) - 0.055, 12.92 * x)
    return np.round(v * 255.0).astype(np.uint8)


def _register_vertex_texture(mi) -> None:
    """Register ``vertex_mean_attribute``: Mitsuba's ``mesh_attribute`` texture with a declared mean.

    ``roughplastic`` weighs its specular and diffuse sampling by the mean of its reflectance textures, which
    ``mesh_attribute`` does not implement (``Texture::mean(): not implemented!``). The mean only steers
    sampling; the value is the interpolated attribute, as ``mesh_attribute`` gives it.
    """

    class VertexMeanAttribute(mi.Texture):
        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.attribute, self.average = props["name"], props["mean"]

        def eval(self, si, active=True):
            return si.shape.eval_attribute_3(self.attribute, si, active)

        def mean(self):
            return self.average

        def is_spatially_varying(self):
            return True

    mi.register_texture("vertex_mean_attribute", lambda props: VertexMeanAttribute(props))


def _mesh(mi, spec):
    verts, faces = spec["verts"], spec["faces"]
    props = mi.Properties()
    props["bsdf"] = _bsdf(mi, spec["meta"]["bsdf"], float(np.mean(spec["reflectance"])))
    mesh = mi.Mesh("object", vertex_count=len(verts), face_count=len(faces), has_vertex_normals=True,
                   has_vertex_texcoords=False, props=props)
    mesh.add_attribute("vertex_reflectance", 3, spec["reflectance"].astype(np.float32).ravel().tolist())
    mp = mi.traverse(mesh)
    mp["vertex_positions"] = verts.astype(np.float32).ravel().tolist()
    mp["faces"] = faces.astype(np.uint32).ravel().tolist()
    mp["vertex_normals"] = spec["normals"].astype(np.float32).ravel().tolist()
    mp.update()
    return mesh


def _bsdf(mi, b: dict, mean: float):
    if b["type"] == "diffuse":
        return mi.load_dict({"type": "diffuse",
                             "reflectance": {"type": "mesh_attribute", "name": "vertex_reflectance"}})
    if b["type"] == "roughplastic":
        rho = {"type": "vertex_mean_attribute", "name": "vertex_reflectance", "mean": mean}
        return mi.load_dict({"type": "roughplastic", "distribution": "ggx", "alpha": float(b["alpha"]),
                             "int_ior": float(b["int_ior"]), "nonlinear": False, "diffuse_reflectance": rho,
                             "specular_reflectance": float(b.get("specular_reflectance", 1.0))})
    raise ValueError(f"unknown bsdf type {b['type']!r}")


def _emitter(e: dict, spec) -> dict:
    rgb = lambda v: {"type": "rgb", "value": [float(x) for x in v]}  # noqa: E731
    if e["type"] == "point":
        return {"type": "point", "position": [float(x) for x in e["position"]], "intensity": rgb(e["intensity"])}
    if e["type"] == "directional":
        return {"type": "directional", "direction": [float(x) for x in e["direction"]],
                "irradiance": rgb(e["irradiance"])}
    if e["type"] == "constant":
        return {"type": "constant", "radiance": rgb(e["radiance"])}
    if e["type"] == "envmap":
        import mitsuba as mi

        return {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(spec["envmap"], np.float32))}
    raise ValueError(f"unknown emitter type {e['type']!r}")


def _scene_dict(mi, spec, cam: dict) -> dict:
    meta = spec["meta"]
    M, N = cam["resolution"]
    integ = dict(meta["integrator"])
    integ["hide_emitters"] = True  # the environment is not seen behind the object: alpha is the coverage
    d = {"type": "scene", "integrator": integ,
         "sensor": {"type": "perspective", "fov": float(cam["fov_y"]), "fov_axis": "y",
                    "to_world": mi.ScalarTransform4f().look_at(origin=cam["eye"], target=cam["target"],
                                                               up=cam["up"]),
                    "film": {"type": "hdrfilm", "width": int(N), "height": int(M), "rfilter": {"type": "box"},
                             "pixel_format": "rgba"},
                    "sampler": {"type": "independent", "sample_count": int(meta["spp"])}},
         }
    plane = int(meta.get("plane_faces", 0))
    if plane and "plane_bsdf" in meta:  # the last plane_faces triangles a shape of their own, with their own BSDF
        first = len(spec["faces"]) - plane
        d["object"] = _mesh(mi, dict(spec, faces=spec["faces"][:first]))
        d["plane"] = _mesh(mi, dict(spec, faces=spec["faces"][first:], meta=dict(meta, bsdf=meta["plane_bsdf"])))
    else:
        d["object"] = _mesh(mi, spec)
    for j, e in enumerate(meta["emitters"]):
        d[f"emitter{j}"] = _emitter(e, spec)
    return d


def load_spec(path: str) -> dict:
    with np.load(path) as z:
        spec = {k: z[k] for k in z.files}
    spec["meta"] = json.loads(str(spec["meta"]))
    return spec


def render_spec(mi, path: str) -> dict:
    """Render every view of the spec at ``path``; returns the done.json record."""
    spec = load_spec(path)
    out = os.path.splitext(path)[0]
    os.makedirs(out, exist_ok=True)
    seconds = []
    for k, cam in enumerate(spec["meta"]["cameras"]):
        t = time.perf_counter()
        scene = mi.load_dict(_scene_dict(mi, spec, cam))
        img = np.array(mi.render(scene, spp=int(spec["meta"]["spp"]), seed=int(spec["meta"]["seed"]) + k),
                       np.float32)
        seconds.append(time.perf_counter() - t)
        np.save(os.path.join(out, f"view{k}.npy"), img)
        mi.Bitmap(img, mi.Bitmap.PixelFormat.RGBA).write(os.path.join(out, f"view{k}.exr"))
        alpha = img[..., 3:]
        straight = np.where(alpha > 0, img[..., :3] / np.maximum(alpha, 1e-12), 0.0)
        rgba8 = np.concatenate([_srgb8(straight), np.round(np.clip(alpha, 0, 1) * 255).astype(np.uint8)], -1)
        png = mi.Bitmap(rgba8, mi.Bitmap.PixelFormat.RGBA)
        png.set_srgb_gamma(True)  # the values are sRGB-encoded (the PNG's color space)
        png.write(os.path.join(out, f"view{k}.png"))
    done = {"seconds": seconds, "mitsuba": mi.__version__, "variant": mi.variant()}
    with open(os.path.join(out, "done.json"), "w") as f:
        json.dump(done, f)
    return done


def plastic_diffuse_scale(mi, alphas, angles_deg) -> dict:
    """{alpha: [scale per angle]}: ``roughplastic``'s diffuse lobe (specular off, reflectance 1) over a
    Lambertian one (cos / pi), lit along the normal and seen at each angle from it."""
    out = {}
    for a in alphas:
        b = mi.load_dict({"type": "roughplastic", "distribution": "ggx", "alpha": float(a), "int_ior": 1.5,
                          "nonlinear": False, "diffuse_reflectance": 1.0, "specular_reflectance": 0.0})
        si = mi.SurfaceInteraction3f()
        si.wi, si.sh_frame = mi.Vector3f(0, 0, 1), mi.Frame3f(mi.Vector3f(0, 0, 1))
        row = []
        for th in np.radians(angles_deg):
            value = b.eval(mi.BSDFContext(), si, mi.Vector3f(np.sin(th), 0, np.cos(th)))
            row.append(float(np.asarray(value).ravel()[0]) / (np.cos(th) / np.pi))
        out[str(a)] = row
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("specs", nargs="*", help="spec .npz files")
    ap.add_argument("--variant", default="llvm_ad_rgb", help="llvm_ad_rgb (default) or scalar_rgb")
    ap.add_argument("--plastic-scale", metavar="ALPHAS", help="print plastic_diffuse_scale of these comma-separated "
                    "alphas at 0, 30, 60 and 75 degrees (JSON) and exit")
    args = ap.parse_args(argv)
    import mitsuba as mi

    mi.set_variant("scalar_rgb" if args.plastic_scale else args.variant)
    if args.plastic_scale:
        print(json.dumps(plastic_diffuse_scale(mi, [float(a) for a in args.plastic_scale.split(",")],
                                               [0, 30, 60, 75])))
        return 0
    _register_vertex_texture(mi)
    total = time.perf_counter()
    for i, path in enumerate(args.specs):
        if os.path.exists(os.path.join(os.path.splitext(path)[0], "done.json")):
            print(f"[{i + 1}/{len(args.specs)}] {os.path.basename(path)}: cached", flush=True)
            continue
        done = render_spec(mi, path)
        print(f"[{i + 1}/{len(args.specs)}] {os.path.basename(path)}: "
              f"{' + '.join(f'{s:.1f}' for s in done['seconds'])} s", flush=True)
    print(f"total {time.perf_counter() - total:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

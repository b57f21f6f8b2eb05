"""What the rough plastic's bounce light is made of, and how much of it the matching model has (no fit).

    python benchmarks/photo/bounce_plastic.py [--problems 10,13,26,29]
                                              [--out benchmarks/results/photo_bounce_plastic_model]

For each problem (rough plastic over a ground plane: the plane is the same ``roughplastic`` as the object, its
own grey color), Mitsuba renders the benchmark's target (``path``, max depth 8), its direct light (max depth 2,
``direct_only.py``), and three variants with a GGX reflection switched off (``specular_reflectance`` 0; the
plane its own shape, ``render_mitsuba.py``'s ``plane_bsdf``): both surfaces' (``nospec``, full and direct), the
object's only (``planespec``), the plane's only (``objspec``). Over the covered object pixels of the first view
(1 pixel inside its silhouette; also split by the normal's height: underside ``n_y < -0.3``, sides, top
``n_y > 0.3``) the target's indirect light (full - direct, over full) splits into

* diffuse-diffuse: ``nospec`` full - direct: what a diffuse bounce should match;
* the plane's GGX reflection of the lights onto the object: ``planespec - nospec``;
* the rest, mostly the object's GGX reflection of the plane: what is left of the indirect light.

The matching model (``run.start_scene``'s, at the truth: its lights, kd = ``kd_effective``, ks 1) is rendered by
jaxshade with its bounce light (the coated bounce and the patches in the GGX lobe), without the GGX part
(``no-bounce-specular``), and without any (``no-bounce``); its diffuse bounce (ks = 0) over Mitsuba's
diffuse-diffuse light, and the target over the model (sums over the pixels).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [HERE]
import direct_only as D  # noqa: E402
import run as R  # noqa: E402

import jaxshade as js  # noqa: E402
from jaxshade import interreflection as IR  # noqa: E402
from jaxshade.shadows import draw_for  # noqa: E402

P, T = R.P, R.T
#: the variants' renders (git-ignored, as benchmarks/.photo/)
OUT_DIR = os.path.join(R.ROOT, "benchmarks", ".photo-bounce")
#: model name -> run.py option
MODELS = {"bounce": "matching", "diffuse bounce": "no-bounce-specular", "none": "no-bounce"}
REGIONS = ("object", "underside", "sides", "top")


def _variant(pb: P.PhotoProblem, obj: float, plane: float, integrator: dict | None = None) -> dict:
    """``pb``'s spec with the object's and the plane's GGX reflection scaled by ``obj`` and ``plane``."""
    bsdf = pb.spec["meta"]["bsdf"]
    meta = dict(pb.spec["meta"], bsdf=dict(bsdf, specular_reflectance=obj), plane_faces=pb.ground_faces,
                plane_bsdf=dict(bsdf, specular_reflectance=plane))
    if integrator is not None:
        meta["integrator"] = integrator
    return dict(pb.spec, meta=meta)


def renders(pb: P.PhotoProblem) -> dict:
    """{name: first view's linear radiance float64 [M, N, 3]} and "alpha": Mitsuba's renders of ``pb``."""
    full = T.make_targets([pb], quiet=True)[0]
    out = {"full": full.linear[0], "alpha": full.alpha[0],
           "direct": T.make_targets([pb], out_dir=D.DIRECT_DIR, integrator=D.DIRECT_PATH, quiet=True)[0].linear[0]}
    specs = {"nospec": _variant(pb, 0.0, 0.0), "nospec-direct": _variant(pb, 0.0, 0.0, D.DIRECT_PATH),
             "planespec": _variant(pb, 0.0, 1.0), "objspec": _variant(pb, 1.0, 0.0)}
    paths = {k: T.write_spec(v, f"{pb.name}-{k}", OUT_DIR) for k, v in specs.items()}
    T.run_renderer(list(paths.values()), quiet=True)
    out.update({k: T.load_target(k, p).linear[0] for k, p in paths.items()})
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


def model_image(pb: P.PhotoProblem, option: str, ks: float):
    """(jaxshade's render float64 [M, N, 3], fragments) of the matching model of ``option`` at the truth."""
    sc = R.start_scene(pb, option)
    sc = sc.replace(lights=pb.scene.lights, directional=pb.scene.directional,
                    material=sc.material.replace(kd=np.float32(pb.truth["kd_effective"]), ks=np.float32(ks)))
    img, frags = js.render_with_fragments(sc)
    return np.asarray(img, np.float64), frags


def lambertian_bounce(pb: P.PhotoProblem, fid, bary) -> np.ndarray:
    """float64 [M, N]: the diffuse radiance (channel mean) the coated model at the truth gains from a *Lambertian*
    bounce (the patches without the coating, gathered into the coated diffuse term: what the matching model
    would have without the coated form factors), at the pixels' surface points (fragments ``fid``, ``bary``)."""
    sc = js.plan_shadows(R.start_scene(pb, "no-bounce").replace(
        lights=pb.scene.lights, directional=pb.scene.directional))
    sc = sc.replace(material=sc.material.replace(kd=np.float32(pb.truth["kd_effective"]), ks=np.float32(0.0)))
    inter = js.Interreflection.from_patches(*(x.astype(np.float32) for x in R.bounce_patches(pb)), bounces=3)
    mesh, hit = sc.mesh, fid >= 0
    corner = lambda a: np.einsum("pk,pkc->pc", bary[hit], np.asarray(a, np.float64)[  # noqa: E731
        np.asarray(mesh.faces)[fid[hit]]]).astype(np.float32)
    pts, nrm = corner(mesh.verts), corner(js.vertex_normals(mesh.verts, mesh.faces))
    maps = draw_for(sc)
    L = IR.radiosity(inter, sc.lights, sc.material.kd, directional=sc.directional, shadow_maps=maps)
    with_it, without = (js.shade_points(sc, pts, nrm, corner(mesh.colors), terms=("diffuse",), shadow_maps=maps,
                                        indirect=ind) for ind in (IR.gather_at(inter, L, pts, nrm), None))
    out = np.zeros(fid.shape)
    out[hit] = np.asarray(with_it - without, np.float64).mean(-1)
    return out


def measure(pb: P.PhotoProblem) -> dict:
    mi = renders(pb)
    imgs = {(m, ks): model_image(pb, opt, ks) for m, opt in MODELS.items() for ks in (1.0, 0.0)}
    frags = imgs[("none", 1.0)][1]
    fid, bary = np.asarray(frags.face_id), np.asarray(frags.bary, np.float64)
    lambertian = lambertian_bounce(pb, fid, bary)
    faces = np.asarray(pb.scene.mesh.faces)
    vn = np.asarray(js.vertex_normals(pb.scene.mesh.verts, pb.scene.mesh.faces), np.float64)
    ny = np.einsum("mnk,mnkc->mnc", bary, vn[faces[np.maximum(fid, 0)]])
    ny = ny[..., 1] / np.maximum(np.linalg.norm(ny, axis=-1), 1e-12)
    is_obj = (fid >= 0) & (fid < pb.scene.mesh.num_faces - pb.ground_faces)
    obj = (mi["alpha"] >= R.MASK_ALPHA) & is_obj & T._erode(is_obj, 1)
    sels = {"object": obj, "underside": obj & (ny < -0.3), "sides": obj & (np.abs(ny) <= 0.3), "top": obj & (ny > 0.3)}
    lum = {k: v.mean(-1) for k, v in mi.items() if k != "alpha"}
    model = {k: v[0].mean(-1) for k, v in imgs.items()}
    out = {}
    for region, sel in sels.items():
        s = lambda a: float(a[sel].sum())  # noqa: E731
        full, ind, dd = s(lum["full"]), s(lum["full"]) - s(lum["direct"]), s(lum["nospec"]) - s(lum["nospec-direct"])
        plane = s(lum["planespec"]) - s(lum["nospec"])
        row = {"pixels": int(sel.sum()), "indirect": ind / full, "diffuse_diffuse": dd / full,
               "plane_ggx": plane / full, "rest": (ind - dd - plane) / full}
        row["diffuse_bounce_over_mitsuba[lambertian]"] = s(lambertian) / dd
        for m in MODELS:
            row[f"full_over[{m}]"] = full / s(model[(m, 1.0)])
            if m != "none":
                row[f"diffuse_bounce_over_mitsuba[{m}]"] = (s(model[(m, 0.0)]) - s(model[("none", 0.0)])) / dd
        out[region] = row
    return out


def markdown(res: dict, meta: dict) -> str:
    lines = ["# The rough plastic's bounce light: Mitsuba's parts and the matching model's (no fit)", "",
             f"`{meta['command']}` on {meta['machine']}; {meta['date']}; {meta['seconds']:.0f} s. Object pixels of "
             "the first view (1 pixel inside the silhouette); each share is a sum over the pixels over the "
             "target's (Mitsuba, path max depth 8, 256 spp); the model at the truth's parameters "
             "(`run.start_scene`, kd = kd_effective, ks 1). Columns: the target's indirect light (full - direct), "
             "its diffuse-diffuse part (both GGX reflections off), the plane's GGX reflection of the lights onto "
             "the object, the rest (mostly the object's GGX reflection of the plane); the model's diffuse bounce "
             "(ks 0) over Mitsuba's diffuse-diffuse light, and the same of a Lambertian bounce (the patches "
             "without the coating, gathered into the coated diffuse term: the model before the coated form "
             "factors); the target over the model with the coated bounce and "
             "its GGX view (bounce), the diffuse bounce only, and none.", "",
             "| problem | region | pixels | indirect | diffuse-diffuse | plane's GGX | rest | model's diffuse bounce "
             "/ Mitsuba's | the Lambertian bounce's | target / model: bounce | diffuse bounce | none |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, regions in res.items():
        for region in REGIONS:
            r = regions[region]
            if r["pixels"] < 5:
                continue
            lines.append(f"| {name} | {region} | {r['pixels']} | {r['indirect']:.3f} | {r['diffuse_diffuse']:.3f} | "
                         f"{r['plane_ggx']:.3f} | {r['rest']:.3f} | {r['diffuse_bounce_over_mitsuba[bounce]']:.3f} | "
                         f"{r['diffuse_bounce_over_mitsuba[lambertian]']:.3f} | "
                         f"{r['full_over[bounce]']:.3f} | {r['full_over[diffuse bounce]']:.3f} | "
                         f"{r['full_over[none]']:.3f} |")
    return "\n".join(lines + [""])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default="10,13,26,29", help="comma list of problem numbers (rough plastic, plane)")
    ap.add_argument("--out", default=os.path.join(R.ROOT, "benchmarks", "results", "photo_bounce_plastic_model"))
    args = ap.parse_args(argv)
    t0, want = time.perf_counter(), {int(x) for x in args.problems.split(",")}
    res = {pb.name: measure(pb) for pb in P.photo_problems()
           if int(pb.name[:2]) in want and pb.ground and pb.surface == "roughplastic"}
    meta = {"command": "python benchmarks/photo/bounce_plastic.py --problems " + args.problems,
            "machine": R.machine_stamp(), "date": time.strftime("%Y-%m-%d"), "seconds": time.perf_counter() - t0}
    outputs = {".json": json.dumps({"meta": meta, "problems": res}, indent=1), ".md": markdown(res, meta)}
    for ext, text in outputs.items():
        with open(args.out + ext, "w") as f:
            f.write(text)
    print(outputs[".md"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

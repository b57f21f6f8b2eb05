"""Inverse lighting on path-traced images (``make bench-photo``): Mitsuba 3 targets, jaxshade fits.

    python benchmarks/photo/run.py [--quick] [--count 32] [--ablation-problems 4] [--out benchmarks/results/photo]
    python benchmarks/photo/run.py --only 01,04,10,18,21,29,30 --models matching,phong-specular --out ...

Each problem of ``benchmarks/photo/problems.py`` (real and generated meshes, Lambertian and rough-plastic
surfaces, point lights with inverse-square falloff, a directional light, environments, shadows on the object
and on a ground plane) is rendered by Mitsuba 3's path tracer (``targets.make_targets``, cached in
``benchmarks/.photo/``) and fitted by :func:`fitting.fit` from two inputs: the linear radiance (as an EXR holds
it) and the 8-bit sRGB PNG. The fit is told what a user knows of such an image: the mesh, the cameras, the
light intensities and kinds, the environment; it recovers kd, ks, n and every point light's position and
directional light's direction (``free``), from a default start and its global search.

Model options (all on: "matching"): the falloff (``PointLights(attenuation="inverse_square")``), the
directional light and the environment, cast shadows (``jaxshade.Shadows``, 128 texels a cube face) and the
environment's visibility (``Shadows(environment=ENV_DIRECTIONS)``, where there is an environment), the
target's encoding, a mask (the alpha channel; mixed-coverage edge pixels left out), and on rough plastic the
coating's diffuse lobe (``jaxshade.Coating`` at the plastic's IOR 1.5 and GGX roughness, which the user is
taken to know: held fixed, not fitted) and its GGX reflection (``Material(specular="ggx")``, ``ks`` held at 1:
a dielectric interface's reflectance is its Fresnel factor, Mitsuba's ``specular_reflectance`` 1; ``ks`` and
``n`` are then not free), and on problems with a ground plane the bounce light between the object and the plane
(``jaxshade.Interreflection``: :func:`bounce_patches`, 3 bounces; point and directional lights and the environment
through its visibility; on rough plastic through the coating, its patches also seen in the GGX lobe). On the first
``--ablation-problems`` (the quick set) each option is switched off in turn on the same targets, to show what
it buys:

* ``no-falloff``: the classic unattenuated light, its intensity the true one at the object's center distance;
* ``no-shadows``: the model casts none;
* ``no-env-visibility``: the environment lights every sample from its whole hemisphere (no
  ``Shadows(environment=)``; problems with an environment and shadows only);
* ``srgb-as-linear``: the PNG's values taken for linear radiance (PNG input only);
* ``no-mask``: every pixel compared (the environment's own radiance behind the object, or black);
* ``no-coating``: rough plastic fitted with a Lambertian diffuse lobe and the Phong highlight (rough-plastic
  problems only);
* ``phong-specular``: rough plastic fitted with the coated diffuse lobe and the Phong highlight (``ks`` and ``n``
  free) in place of the GGX one (rough-plastic problems only).
* ``no-bounce``: no interreflection (problems the matching model gives it to); ``bounce``: the opposite, on
  the problems it does not give it to (without a plane: the object's bounce on itself);
* ``no-bounce-specular``: rough plastic's coated bounce without the patches seen in the GGX lobe
  (``Interreflection(specular=False)``; problems the matching model gives the bounce and the GGX lobe to).

Reported per problem and fit: the light direction error (degrees; for a point light, its direction from the
object's center), the light distance error (relative), the kd error (relative to the truth's ``kd_effective``:
the rough plastic's diffuse lobe is Mitsuba's ``kd`` times a Fresnel factor), the verdict, the fit's seconds.
A fit is *within goal* when every light is within 2 degrees and kd within 3%; *wrong converged* when its
verdict is "converged" but it is not within goal. The warm time of each matching fit of the first input is
measured by running it again (compilation excluded: every program is then compiled).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [HERE, os.path.dirname(HERE), ROOT]
import problems as P  # noqa: E402
import targets as T  # noqa: E402
from _common import machine_stamp  # noqa: E402

import fitting  # noqa: E402
import jaxshade as js  # noqa: E402

#: model options switched off one at a time (see the module docstring)
ABLATIONS = ("no-falloff", "no-shadows", "no-env-visibility", "srgb-as-linear", "no-mask", "no-coating",
             "phong-specular", "no-bounce", "bounce", "no-bounce-specular")
#: the goals: light directions within 2 degrees and kd within 3%
GOAL_DEG, GOAL_KD = 2.0, 0.03
#: a pixel is compared when its coverage is at least this (mixed edge pixels are left out)
MASK_ALPHA = 0.99
#: no restart: the model never explains a path-traced image exactly (its indirect light), so the verdict stays
#: suspect and a restart mostly repeats the search's answer at twice the time (2026-12-24, all 32 problems: the
#: same within-goal outcome in 63 of the 64 fits; the one restart that paid, 04 from its linear values, kept
#: kd at 2.87% where no restart gives 3.26%; docs/photographs.md has the measurements)
FIT_OPTIONS = dict(steps=120, starts=16, keep=4, refine=20, restarts=0, polish=1)
#: the model's shadow maps: 128 texels a cube face (a shadow edge then moves by 1/128 of the face's 90 degrees;
#: 256 texels cost 2-4x the refinement's time for problems with three lights)
SHADOWS = js.Shadows(resolution=128)
#: the environment's visibility maps of a problem with an environment and shadows (the same 128 texels):
#: ENV_DIRECTIONS directions over the sphere, drawn once per fit
ENV_DIRECTIONS = 128


def uses_env_visibility(pb: P.PhotoProblem) -> bool:
    """Whether the matching model has the environment's visibility (an environment, and shadows)."""
    return pb.shadows and pb.scene.environment is not None


#: the bounce light's patches: a G x G grid on the ground plane and area-weighted samples of the object
PLANE_GRID, OBJECT_PATCHES = 32, 768
#: the surfaces whose matching model has the bounce light (a rough plastic's would need the plastic's lobe)
BOUNCE_SURFACES = ("lambertian", "roughplastic")


def bounce_patches(pb: P.PhotoProblem, *, grid: int = PLANE_GRID, count: int = OBJECT_PATCHES, seed: int = 0):
    """The patches of problem ``pb``'s object and plane (float64 NumPy): positions, normals [Q, 3], areas [Q],
    colors [Q, 3]. The object: ``count`` area-weighted samples of its triangles (interpolated vertex normal and
    color, an equal share of its area); the plane: a ``grid`` x ``grid`` grid over its extent (its normal +y, the
    mean of its vertex colors)."""
    mesh = pb.scene.mesh
    verts, faces = np.asarray(mesh.verts, np.float64), np.asarray(mesh.faces)
    colors = np.asarray(mesh.colors, np.float64)
    normals = np.asarray(js.vertex_normals(mesh.verts, mesh.faces), np.float64)
    n_obj = len(faces) - pb.ground_faces
    tri = verts[faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=-1)
    rng = np.random.default_rng(seed)
    f = rng.choice(n_obj, size=count, p=areas[:n_obj] / areas[:n_obj].sum())
    b = rng.dirichlet(np.ones(3), size=count)
    unit = lambda v: v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)  # noqa: E731
    pos = [np.einsum("pk,pkc->pc", b, tri[f])]
    nrm = [unit(np.einsum("pk,pkc->pc", b, normals[faces[f]]))]
    col = [np.einsum("pk,pkc->pc", b, colors[faces[f]])]
    area = [np.full(count, areas[:n_obj].sum() / count)]
    if pb.ground_faces:
        pv = verts[np.unique(faces[n_obj:])]
        lo, hi = pv.min(0), pv.max(0)
        s = (np.arange(grid) + 0.5) / grid
        gx, gz = np.meshgrid(lo[0] + s * (hi[0] - lo[0]), lo[2] + s * (hi[2] - lo[2]), indexing="ij")
        pos.append(np.stack([gx.ravel(), np.full(gx.size, pv[:, 1].mean()), gz.ravel()], -1))
        nrm.append(np.tile([0.0, 1.0, 0.0], (gx.size, 1)))
        col.append(np.tile(colors[np.unique(faces[n_obj:])].mean(0), (gx.size, 1)))
        area.append(np.full(gx.size, areas[n_obj:].sum() / gx.size))
    pos, nrm, col, area = (np.concatenate(x) for x in (pos, nrm, col, area))
    return pos, nrm, area, col


def has_bounce(pb: P.PhotoProblem, option: str) -> bool:
    """Whether the model of ``option`` has the bounce light on problem ``pb`` (a light needed: point,
    directional or the environment; the matching model on :data:`BOUNCE_SURFACES` with a plane; ``"bounce"``
    forces it on, without a plane the object's bounce on itself)."""
    if not pb.scene.lights.num_lights and pb.scene.directional is None and pb.scene.environment is None:
        return False
    if option == "bounce":
        return True
    return bool(pb.ground_faces) and option not in ("no-bounce",) and pb.surface in BOUNCE_SURFACES


def start_scene(pb: P.PhotoProblem, option: str) -> js.Scene:
    """The scene a fit starts from: the truth's mesh, cameras, light kinds and intensities, environment; a
    default material and light placement (the fit's search finds them), with ``option`` switched off."""
    sc = pb.scene
    lights = sc.lights
    if lights.num_lights:  # placeholders at the camera (the search does not start from them)
        at_eye = np.tile(np.asarray(pb.cameras[0].eye, np.float32), (lights.num_lights, 1))
        inten = np.asarray(lights.intensities, np.float64)
        if option == "no-falloff":
            c = np.asarray(fitting.params.object_frame(sc).center, np.float64)
            inten = inten / np.sum((np.asarray(lights.positions, np.float64) - c) ** 2, axis=1, keepdims=True)
        lights = js.PointLights(positions=at_eye, intensities=inten.astype(np.float32),
                                attenuation=None if option == "no-falloff" else lights.attenuation)
    directional = sc.directional
    if directional is not None:  # the fit's own start, not the truth's direction
        directional = js.DirectionalLights(directions=np.tile(np.float32([0, 0, 1]), (directional.num_lights, 1)),
                                           intensities=directional.intensities)
    coating = None
    if pb.surface == "roughplastic" and option != "no-coating":  # the plastic's lobe, at its known IOR and alpha
        coating = js.Coating(ior=np.float32(P.PLASTIC_IOR), roughness=np.float32(pb.truth["alpha"]))
    ggx = uses_ggx(pb, option)
    out = sc.replace(lights=lights, directional=directional,
                     material=js.Material(ka=0.0, kd=0.5, ks=1.0 if ggx else 0.3, n=10.0, coating=coating,
                                          specular="ggx" if ggx else "phong"))
    if pb.shadows and option != "no-shadows":
        env = uses_env_visibility(pb) and option != "no-env-visibility"
        out = out.replace(shadows=dataclasses.replace(SHADOWS, environment=ENV_DIRECTIONS) if env else SHADOWS)
    if has_bounce(pb, option):
        out = out.replace(interreflection=js.Interreflection.from_patches(
            *(x.astype(np.float32) for x in bounce_patches(pb)), bounces=3, coating=coating,
            specular=option != "no-bounce-specular"))
    return out


def uses_ggx(pb: P.PhotoProblem, option: str) -> bool:
    """Whether the model's highlight is the coating's GGX lobe (rough plastic, unless an ablation says not)."""
    return pb.surface == "roughplastic" and option not in ("no-coating", "phong-specular")


def free_names(pb: P.PhotoProblem, option: str = "matching") -> tuple:
    out = ["kd"] if uses_ggx(pb, option) else ["kd", "ks", "n"]  # the GGX lobe's scale is held at 1
    if pb.scene.lights.num_lights:
        out.append("light_positions")
    if pb.scene.directional is not None:
        out.append("light_directions")
    return tuple(out)


def _angle(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def light_errors(pb: P.PhotoProblem, res) -> list[dict]:
    """Per true light: kind, direction error (degrees), distance error (relative; point lights). Point lights
    are matched to the fitted ones by angle (the report's assignment where the fit has one)."""
    c = np.asarray(fitting.params.object_frame(pb.scene).center, np.float64)
    out = []
    true_pos = np.asarray(pb.scene.lights.positions, np.float64)
    if len(true_pos):
        fit_pos = np.asarray(res.lights.positions, np.float64)
        cost = np.array([[_angle(f - c, t - c) for t in true_pos] for f in fit_pos])
        perm = fitting.assign(cost)
        for k, j in enumerate(perm):
            t, f = true_pos[j], fit_pos[k]
            out.append({"kind": "point", "direction_deg": _angle(f - c, t - c),
                        "distance_rel": abs(np.linalg.norm(f - c) / np.linalg.norm(t - c) - 1)})
    if pb.scene.directional is not None:
        fit_dirs = np.asarray(res.extra["directional"].directions, np.float64)
        for t, f in zip(np.asarray(pb.scene.directional.directions, np.float64), fit_dirs):
            out.append({"kind": "directional", "direction_deg": _angle(f, t), "distance_rel": None})
    return out


def fit_one(pb: P.PhotoProblem, tgt: T.Target, *, source: str, option: str = "matching", warm: bool = False,
            **kw) -> dict:
    """One fit of problem ``pb`` from its ``source`` ("exr": linear, "png": 8-bit sRGB) with ``option``: the
    report's row (:func:`fit_result`'s first)."""
    return fit_result(pb, tgt, source=source, option=option, warm=warm, **kw)[0]


def fit_result(pb: P.PhotoProblem, tgt: T.Target, *, source: str, option: str = "matching", warm: bool = False,
               scene: js.Scene | None = None, **fit_kw) -> tuple[dict, fitting.FitResult]:
    """:func:`fit_one`'s row and the :class:`fitting.FitResult`. A diagnosis (``direct_only.py``) may give its
    own start ``scene`` (default :func:`start_scene`) and :func:`fitting.fit` keywords ``fit_kw`` over the
    benchmark's (``masks``, ``init``, ``starts``, ...)."""
    scene = start_scene(pb, option) if scene is None else scene
    if source == "exr":
        targets, encoding = list(tgt.linear), "linear"
    else:
        targets = list(tgt.srgb[..., :3])
        encoding = "linear" if option == "srgb-as-linear" else "srgb"
    masks = None if option == "no-mask" else [a >= MASK_ALPHA for a in tgt.alpha]
    kw = dict(dict(cameras=pb.cameras, free=free_names(pb, option), masks=masks, encoding=encoding, progress=False,
                   **FIT_OPTIONS), **fit_kw)
    res = fitting.fit(scene, targets, **kw)
    row = {"problem": pb.name, "source": source, "option": option, "seconds": res.seconds,
           "verdict": res.report.verdict.status if res.report is not None else None}
    if warm:
        row["warm_seconds"] = fitting.fit(scene, targets, **kw).seconds
    kd_true = float(pb.truth["kd_effective"])
    row["kd"] = float(np.mean(np.asarray(res.material.kd)))
    row["kd_rel"] = abs(row["kd"] / kd_true - 1)
    row["lights"] = light_errors(pb, res)
    row["max_direction_deg"] = max(x["direction_deg"] for x in row["lights"]) if row["lights"] else 0.0
    dist = [x["distance_rel"] for x in row["lights"] if x["distance_rel"] is not None]
    row["max_distance_rel"] = max(dist) if dist else None
    row["within_goal"] = bool(row["max_direction_deg"] <= GOAL_DEG and row["kd_rel"] <= GOAL_KD)
    row["wrong_converged"] = bool(row["verdict"] == "converged" and not row["within_goal"])
    return row, res


def summarize(rows: list[dict]) -> list[dict]:
    """One line per (source, option): counts and medians."""
    out = []
    keys = sorted({(r["source"], r["option"]) for r in rows}, key=lambda k: (k[0], (("matching",) + ABLATIONS)
                                                                              .index(k[1])))
    for source, option in keys:
        rs = [r for r in rows if r["source"] == source and r["option"] == option]
        warm = [r["warm_seconds"] for r in rs if "warm_seconds" in r]
        out.append({"source": source, "option": option, "fits": len(rs),
                    "within_goal": sum(r["within_goal"] for r in rs),
                    "converged": sum(r["verdict"] == "converged" for r in rs),
                    "wrong_converged": sum(r["wrong_converged"] for r in rs),
                    "median_direction_deg": statistics.median(r["max_direction_deg"] for r in rs),
                    "median_kd_rel": statistics.median(r["kd_rel"] for r in rs),
                    "median_seconds": statistics.median(r["seconds"] for r in rs),
                    "warm_median_seconds": statistics.median(warm) if warm else None})
    return out


def markdown(rows: list[dict], summary: list[dict], meta: dict) -> str:
    lines = [f"# Inverse lighting on path-traced images (`make bench-photo`{' --quick' if meta['quick'] else ''})",
             "", f"{meta['machine']}; {meta['date']}; {meta['problems']} problems, Mitsuba 3 path tracer "
             f"({meta['spp']} spp, max depth 8), {meta['resolution'][0]} x {meta['resolution'][1]}; "
             f"shadow maps in the model: {meta['shadows']} texels a face; "
             f"the environment's visibility: {meta.get('env_directions', 0)} directions; "
             f"fit options {meta['fit_options']}; one run, {meta['fit_seconds'] / 60:.1f} min of fits."
             + (f" {meta['note']}." if meta.get("note") else ""), "",
             f"Goal: every light within {GOAL_DEG:g} degrees and kd within {GOAL_KD:.0%} "
             "(of the truth's effective diffuse reflectance).", "",
             "| input | model | fits | within goal | converged | wrong converged | median worst light (deg) | "
             "median kd error | median time (s) | warm median (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        warm = "-" if s["warm_median_seconds"] is None else f"{s['warm_median_seconds']:.2f}"
        lines.append(f"| {s['source']} | {s['option']} | {s['fits']} | **{s['within_goal']}/{s['fits']}** "
                     f"({s['within_goal'] / s['fits']:.0%}) | {s['converged']} | {s['wrong_converged']} | "
                     f"{s['median_direction_deg']:.3g} | {s['median_kd_rel']:.2%} | {s['median_seconds']:.2f} | "
                     f"{warm} |")
    lines += ["", "The matching model by surface (rough plastic's diffuse lobe is not Lambertian: Mitsuba scales it "
              "by a Fresnel factor that changes with the angles, kd_effective is its value at normal incidence; the "
              "matching model's jaxshade.Coating has that angular factor, its highlight the coating's GGX lobe):",
              "",
              "| input | surface | fits | within goal | light within 2 deg | kd within 3% | median kd error |",
              "|---|---|---|---|---|---|---|"]
    for source in sorted({r["source"] for r in rows}):
        for surface in ("lambertian", "roughplastic"):
            rs = [r for r in rows if r["source"] == source and r["option"] == "matching" and surface in r["problem"]]
            if rs:
                lines.append(f"| {source} | {surface} | {len(rs)} | {sum(r['within_goal'] for r in rs)} | "
                             f"{sum(r['max_direction_deg'] <= GOAL_DEG for r in rs)} | "
                             f"{sum(r['kd_rel'] <= GOAL_KD for r in rs)} | "
                             f"{statistics.median(r['kd_rel'] for r in rs):.2%} |")
    lines += ["", "## Every fit", "", "| problem | input | model | verdict | worst light (deg) | worst distance | "
              "kd error | within goal | s |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        dist = "-" if r["max_distance_rel"] is None else f"{r['max_distance_rel']:.2%}"
        lines.append(f"| {r['problem']} | {r['source']} | {r['option']} | {r['verdict']} | "
                     f"{r['max_direction_deg']:.3g} | {dist} | {r['kd_rel']:.2%} | "
                     f"{'yes' if r['within_goal'] else 'NO'} | {r['seconds']:.1f} |")
    return "\n".join(lines) + "\n"


def release_between_problems() -> None:
    """Release the process's compiled programs (:func:`jaxshade.release_programs`) at a problem's start when it
    holds so many memory mappings that a fit's own guard (:func:`jaxshade._jit.check_mappings`, past
    ``RELEASE_MAPPINGS``) could fire within the problem's fits, between its first fit and the warm one: that
    warm fit would then compile everything again (a run measured 11's warm fit at 31.8 s against 6.4 s)."""
    from jaxshade._jit import FIT_MAPPINGS, RELEASE_MAPPINGS, memory_mappings

    m = memory_mappings()
    if m is not None and m[0] > RELEASE_MAPPINGS - FIT_MAPPINGS:
        before, after = js.release_programs() or (m[0], None)
        print(f"released the compiled programs: {before} -> {after} memory mappings", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="the quick set (7 problems covering every feature)")
    ap.add_argument("--count", type=int, default=32, help="problems of the full set")
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--ablation-problems", type=int, default=4,
                    help="the model options are switched off one at a time on the first N problems (the quick "
                         "set's seven lead the full set; its first four have a point light, a directional light, "
                         "an environment, both surfaces, a plane and self-shadowing); 0: none")
    ap.add_argument("--sources", default="exr,png", help="comma list of exr, png")
    ap.add_argument("--only", "--problems", dest="only", default="",
                    help="comma list of problem numbers to fit (1,4 or 01,04; default: all of the set)")
    ap.add_argument("--options", "--models", dest="options", default="",
                    help="comma list of model options fitted on every problem (matching and ablation names, e.g. "
                         "matching,phong-specular; default: matching, and the ablations on the first "
                         "--ablation-problems problems)")
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "photo"),
                    help="output stem (.md and .json are written; every fit is appended to .jsonl as it ends)")
    ap.add_argument("--start", type=int, default=0,
                    help="begin at problem K (appending to the .jsonl: a run continued in a fresh process)")
    ap.add_argument("--from-log", action="store_true",
                    help="write .md and .json from the fits already in .jsonl (an interrupted run), fitting nothing")
    args = ap.parse_args(argv)
    if T.mitsuba_python() is None:
        print("Mitsuba 3 is not installed: run `bash benchmarks/peers/setup.sh mitsuba` (make bench-photo does)")
        return 2
    t0 = time.perf_counter()
    pbs = P.photo_problems(quick=args.quick, count=args.count, spp=args.spp)
    if args.from_log:
        with open(args.out + ".jsonl") as f:
            rows = [json.loads(line) for line in f if line.strip()]
        done = len({r["problem"] for r in rows})
        return _write(args, rows, pbs, t0, note=f"written from the fits of {done} of the {len(pbs)} problems (.jsonl)")
    print(f"{len(pbs)} problems; rendering the targets (cached) ...", flush=True)
    tgts = T.make_targets(pbs, spp=args.spp)
    rows = []
    if not args.start:
        open(args.out + ".jsonl", "w").close()
    sources = [s for s in args.sources.split(",") if s]
    for k, (pb, tgt) in enumerate(zip(pbs, tgts)):
        if k < args.start or (args.only and int(pb.name[:2]) not in {int(x) for x in args.only.split(",")}):
            continue
        release_between_problems()
        for source in sources:
            options = ["matching"] + ([o for o in ABLATIONS if o != "srgb-as-linear" or source == "png"]
                                      if k < args.ablation_problems else [])
            if args.options:
                options = args.options.split(",")
            for option in options:
                if option == "no-falloff" and not pb.scene.lights.num_lights:
                    continue
                if option == "no-shadows" and not pb.shadows:
                    continue
                if option in ("no-coating", "phong-specular") and pb.surface != "roughplastic":
                    continue
                if option == "no-env-visibility" and not uses_env_visibility(pb):
                    continue
                if option == "no-bounce" and not has_bounce(pb, "matching"):
                    continue
                if option == "bounce" and (has_bounce(pb, "matching") or not has_bounce(pb, "bounce")):
                    continue
                if option == "no-bounce-specular" and not (has_bounce(pb, "matching") and uses_ggx(pb, "matching")):
                    continue
                warm = option == "matching" and source == sources[0]
                row = fit_one(pb, tgt, source=source, option=option, warm=warm)
                rows.append(row)
                with open(args.out + ".jsonl", "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"[{k + 1}/{len(pbs)}] {pb.name} {source} {option}: {row['verdict']}, worst light "
                      f"{row['max_direction_deg']:.3g} deg, kd {row['kd_rel']:.2%}, {row['seconds']:.1f} s"
                      + (f" (warm {row['warm_seconds']:.1f} s)" if "warm_seconds" in row else ""), flush=True)
    return _write(args, rows, pbs, t0)


def _write(args, rows: list, pbs: list, t0: float, note: str = "") -> int:
    summary = summarize(rows)
    meta = {"machine": machine_stamp(), "date": time.strftime("%Y-%m-%d"), "problems": len(pbs), "spp": args.spp,
            "resolution": list(pbs[0].resolution), "quick": args.quick, "shadows": SHADOWS.resolution,
            "env_directions": ENV_DIRECTIONS,
            "fit_options": FIT_OPTIONS, "wall_minutes": (time.perf_counter() - t0) / 60, "note": note,
            "fit_seconds": sum(r["seconds"] + r.get("warm_seconds", 0.0) for r in rows)}
    with open(args.out + ".json", "w") as f:
        json.dump({"meta": meta, "summary": summary, "rows": rows}, f, indent=1)
    text = markdown(rows, summary, meta)
    with open(args.out + ".md", "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

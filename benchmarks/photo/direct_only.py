"""What the path tracer's indirect light costs the photograph fits (issue 24): full transport against direct only.

    python benchmarks/photo/direct_only.py [--problems 23,26,28,31 | --ground] [--variants full,direct]
                                           [--sources exr,png] [--out benchmarks/results/photo_direct_only]

The benchmark's targets (``targets.make_targets``: Mitsuba's ``path`` integrator, max depth 8) hold direct
light, shadows and the interreflections between the object and its ground plane; jaxshade's model has the
first two. Here each problem is rendered again with ``path`` max depth 2 (Mitsuba counts the camera ray's
first segment as depth 1: depth 2 is the emitter seen through one bounce, direct illumination, cast shadows
included; :func:`check_direct` verifies it on a problem with one point light and no environment: a pixel
in the cast shadow is then exactly 0) into ``benchmarks/.photo-direct/`` (git-ignored), and both are fitted
exactly as ``run.py`` fits the benchmark (``run.fit_one``: same model options, fit options and inputs).

A variant is a transport, ``full`` or ``direct``, with optional modifiers joined by ``+``:

* ``shadows256``, ``shadows512``: the model's shadow maps at 256 or 512 texels a cube face (run.py's: 128);
* ``object-mask``: the plane's pixels left out of the fit (``fitting.fit``'s masks; the plane's triangles are
  the truth mesh's last ``ground_faces``);
* ``true-start``: one start at the truth (lights, directional light, material), no global search.

Reported per problem, input and variant: the worst light's direction error (degrees), the worst point light's
distance error (relative), the kd error (relative to ``kd_effective``), as ``run.py`` reports them; and per
problem what the indirect light adds: its share of the target's radiance on the object's and the plane's
pixels, from the two renders.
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
import run as R  # noqa: E402  (puts problems.py, targets.py, benchmarks/ and the project on sys.path)

import jaxshade as js  # noqa: E402

P, T = R.P, R.T
#: the direct-only renders (git-ignored, as benchmarks/.photo/)
DIRECT_DIR = os.path.join(R.ROOT, "benchmarks", ".photo-direct")
#: Mitsuba's path tracer limited to direct illumination: the camera segment (depth 1) and one bounce to an emitter
DIRECT_PATH = {"type": "path", "max_depth": 2}
#: the four undiagnosed point-light-over-a-plane misses of the benchmark
DEFAULT_PROBLEMS = (23, 26, 28, 31)
MODIFIERS = ("shadows256", "shadows512", "object-mask", "true-start")


def plane_masks(pb: P.PhotoProblem) -> list[np.ndarray]:
    """bool [M, N] per view: pixels whose visible face is one of the ground plane's (hard rasterization)."""
    first = pb.scene.mesh.num_faces - pb.ground_faces
    out = []
    for cam in pb.cameras:
        frags = js.render_with_fragments(pb.scene.replace(camera=cam), shader="phong")[1]
        out.append(np.asarray(frags.face_id) >= first if pb.ground_faces else np.zeros(cam.resolution, bool))
    return out


def indirect_share(pb: P.PhotoProblem, full: T.Target, direct: T.Target) -> dict:
    """What the indirect light adds: (full - direct) / full summed over the covered object and plane pixels of
    every view, and the fraction of covered pixels that are exactly 0 in the direct render (the cast shadows
    of a scene lit by point lights alone)."""
    plane = np.stack(plane_masks(pb))
    covered = full.alpha >= R.MASK_ALPHA
    f, d = full.linear.astype(np.float64).sum(-1), direct.linear.astype(np.float64).sum(-1)
    share = lambda sel: float((f[sel] - d[sel]).sum() / max(f[sel].sum(), 1e-12)) if sel.any() else None  # noqa: E731
    return {"object": share(covered & ~plane), "plane": share(covered & plane),
            "direct_zero": float(np.mean(d[covered] == 0)), "full_zero": float(np.mean(f[covered] == 0))}


def check_direct(pb: P.PhotoProblem, full: T.Target, direct: T.Target) -> dict:
    """Mitsuba's convention, on ``pb`` (one point light, no environment): max depth 2 against the ``direct``
    integrator (median ratio over lit pixels: 1 within noise if both are direct illumination), the covered pixels
    that are exactly 0 (in a point light's cast shadow: 0 with no interreflection), and the same pixels in the
    full render."""
    (other,) = T.make_targets([pb], out_dir=DIRECT_DIR, integrator=T.DIRECT, quiet=True)
    covered = full.alpha >= R.MASK_ALPHA
    d, o, f = (t.linear.astype(np.float64).sum(-1) for t in (direct, other, full))
    lit = covered & (o > 0.05 * o[covered].max())
    zero = covered & (d == 0)
    return {"problem": pb.name, "lit_pixels": int(lit.sum()),
            "depth2_over_direct_median": float(np.median(d[lit] / o[lit])),
            "depth2_over_direct_p5_p95": [float(x) for x in np.percentile(d[lit] / o[lit], [5, 95])],
            "covered_pixels": int(covered.sum()), "depth2_zero": int(zero.sum()),
            "direct_integrator_zero": int((covered & (o == 0)).sum()),
            "full_on_depth2_zero_median": float(np.median(f[zero])) if zero.any() else None,
            "full_on_depth2_zero_min": float(f[zero].min()) if zero.any() else None,
            "full_median_lit": float(np.median(f[lit]))}


def variant_fit(pb: P.PhotoProblem, tgt: T.Target, *, source: str, variant: str) -> dict:
    """``run.fit_one`` with the variant's modifiers (see the module docstring)."""
    mods = variant.split("+")[1:]
    unknown = [m for m in mods if m not in MODIFIERS]
    if unknown:
        raise ValueError(f"unknown modifiers {unknown} in variant {variant!r} (choose from {MODIFIERS})")
    scene, kw = R.start_scene(pb, "matching"), {}
    for m in mods:
        if m.startswith("shadows") and pb.shadows:
            scene = scene.replace(shadows=js.Shadows(resolution=int(m[len("shadows"):])))
        elif m == "object-mask":
            kw["masks"] = [(a >= R.MASK_ALPHA) & ~p for a, p in zip(tgt.alpha, plane_masks(pb))]
        elif m == "true-start":
            scene = scene.replace(lights=pb.scene.lights, directional=pb.scene.directional,
                                  material=pb.scene.material)
            kw.update(init="scene", starts=1, keep=1)
    row = R.fit_one(pb, tgt, source=source, scene=scene, **kw)
    row["variant"] = variant
    return row


def _cell(r: dict | None) -> str:
    if r is None:
        return "| - | - | - "
    dist = "-" if r["max_distance_rel"] is None else f"{r['max_distance_rel']:.2%}"
    goal = "**" if r["within_goal"] else ""
    return f"| {goal}{r['max_direction_deg']:.2f}{goal} | {dist} | {goal}{r['kd_rel']:.2%}{goal} "


def markdown(rows: list[dict], shares: dict, check: dict | None, meta: dict) -> str:
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    lines = ["# Photograph benchmark: full transport against direct light only (issue 24)", "",
             f"`python benchmarks/photo/direct_only.py {meta['args']}` on {meta['machine']}; "
             f"{meta['fit_minutes']:.1f} min of fits.", "",
             f"Targets: Mitsuba 3 `path`, {meta['spp']} spp, max depth 8 (*full*: the benchmark's) and max depth 2 "
             "(*direct*: direct illumination and cast shadows, no interreflection). Fits: `run.fit_one`, the "
             f"benchmark's model and fit options ({meta['fit_options']}, shadow maps {meta['shadows']} texels a "
             "face) unless a modifier says otherwise (`direct_only.py`'s docstring). Cells: worst light direction "
             "error (degrees) | worst point-light distance error | kd error (of `kd_effective`); bold: within the "
             "goal (2 degrees, 3%).", ""]
    base = sorted({r["problem"] for r in rows if r.get("baseline")})
    if base:
        lines += [f"The full transport's fits of {len(base)} of the problems are `--baseline`'s (run.py's own run, "
                  "not refitted here: the fits are deterministic, and the refitted ones gave its numbers).", ""]
    if check:
        lines += [f"Convention check on {check['problem']}: max depth 2 over the `direct` integrator, median "
                  f"{check['depth2_over_direct_median']:.4f} (5th-95th percentile "
                  f"{check['depth2_over_direct_p5_p95'][0]:.3f}-{check['depth2_over_direct_p5_p95'][1]:.3f}) over "
                  f"{check['lit_pixels']} lit pixels; of {check['covered_pixels']} covered pixels "
                  f"{check['depth2_zero']} are exactly 0 at max depth 2 ({check['direct_integrator_zero']} with "
                  "`direct`): the point light's cast shadow, which no bounce lights; the full render gives them a "
                  f"median {check['full_on_depth2_zero_median']:.4f} (lit pixels: median "
                  f"{check['full_median_lit']:.3f}).", ""]
    lines += ["Indirect light's share of the full target's radiance (sum over the covered pixels of every view):", "",
              "| problem | on the object | on the plane | covered pixels black when direct |", "|---|---|---|---|"]
    pct = lambda x: "-" if x is None else f"{x:.1%}"  # noqa: E731
    for name, s in sorted(shares.items()):
        lines.append(f"| {name} | {pct(s['object'])} | {pct(s['plane'])} | {pct(s['direct_zero'])} |")
    head = "| problem | input " + "".join(f"| {v}: deg | dist | kd " for v in variants) + "|"
    lines += ["", head, "|" + "---|" * (2 + 3 * len(variants))]
    for name in sorted({r["problem"] for r in rows}):
        for source in dict.fromkeys(r["source"] for r in rows):
            got = {r["variant"]: r for r in rows if r["problem"] == name and r["source"] == source}
            if got:
                lines.append(f"| {name} | {source} " + "".join(_cell(got.get(v)) for v in variants) + "|")
    lines += ["", "| variant | fits | within goal | median worst light (deg) | median kd error | median s |",
              "|---|---|---|---|---|---|"]
    for v in variants:
        rs = [r for r in rows if r["variant"] == v]
        lines.append(f"| {v} | {len(rs)} | {sum(r['within_goal'] for r in rs)} | "
                     f"{np.median([r['max_direction_deg'] for r in rs]):.2f} | "
                     f"{np.median([r['kd_rel'] for r in rs]):.2%} | {np.median([r['seconds'] for r in rs]):.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default=",".join(map(str, DEFAULT_PROBLEMS)), help="comma list of problem indices")
    ap.add_argument("--ground", action="store_true", help="every problem with a ground plane (21 of the 32)")
    ap.add_argument("--variants", default="full,direct",
                    help="comma list of full|direct[+shadows256|+shadows512|+object-mask|+true-start]")
    ap.add_argument("--sources", default="exr,png", help="comma list of exr, png")
    ap.add_argument("--spp", type=int, default=256)
    ap.add_argument("--out", default=os.path.join(R.ROOT, "benchmarks", "results", "photo_direct_only"),
                    help="output stem (.md, .json; every fit is appended to .jsonl as it ends)")
    ap.add_argument("--append", action="store_true", help="keep the fits already in .jsonl (skipping them)")
    ap.add_argument("--from-log", action="store_true", help="write .md and .json from .jsonl, fitting nothing")
    ap.add_argument("--baseline", default=None,
                    help="run.py's .json (benchmarks/results/photo.json): its matching fits are the full variant's "
                         "where this run has none (the fits are deterministic: refitted, they give the same numbers)")
    args = ap.parse_args(argv)
    if T.mitsuba_python() is None:
        print("Mitsuba 3 is not installed: run `bash benchmarks/peers/setup.sh mitsuba`")
        return 2
    pbs = P.photo_problems(spp=args.spp)
    pbs = [p for p in pbs if p.ground] if args.ground else [pbs[int(k)] for k in args.problems.split(",")]
    full = dict(zip((p.name for p in pbs), T.make_targets(pbs, spp=args.spp, quiet=True)))
    direct = dict(zip((p.name for p in pbs), T.make_targets(pbs, out_dir=DIRECT_DIR, spp=args.spp,
                                                            integrator=DIRECT_PATH, quiet=True)))
    shares = {p.name: indirect_share(p, full[p.name], direct[p.name]) for p in pbs}
    one = [p for p in pbs if p.scene.lights.num_lights == 1 and p.scene.environment is None
           and p.scene.directional is None and p.ground]
    check = check_direct(one[0], full[one[0].name], direct[one[0].name]) if one else None
    log = args.out + ".jsonl"
    rows = []
    if (args.append or args.from_log) and os.path.exists(log):
        with open(log) as f:
            rows = [json.loads(line) for line in f if line.strip()]
    elif not args.from_log:
        open(log, "w").close()
    if args.baseline:
        with open(args.baseline) as f:
            have = {(r["problem"], r["source"], r["variant"]) for r in rows}
            rows += [dict(r, variant="full", baseline=True) for r in json.load(f)["rows"] if r["option"] == "matching"
                     and (r["problem"], r["source"], "full") not in have]
    done = {(r["problem"], r["source"], r["variant"]) for r in rows}
    if not args.from_log:
        for pb in pbs:
            for source in args.sources.split(","):
                for variant in args.variants.split(","):
                    if (pb.name, source, variant) in done:
                        continue
                    tgt = (full if variant.split("+")[0] == "full" else direct)[pb.name]
                    row = variant_fit(pb, tgt, source=source, variant=variant)
                    rows.append(row)
                    with open(log, "a") as f:
                        f.write(json.dumps(row) + "\n")
                    print(f"{pb.name} {source} {variant}: worst light {row['max_direction_deg']:.3g} deg, distance "
                          f"{row['max_distance_rel'] or 0:.2%}, kd {row['kd_rel']:.2%}, {row['seconds']:.1f} s",
                          flush=True)
    names = {p.name for p in pbs}
    rows = [r for r in rows if r["problem"] in names]
    meta = {"machine": R.machine_stamp(), "args": " ".join(argv if argv is not None else sys.argv[1:]),
            "spp": args.spp, "fit_options": R.FIT_OPTIONS, "shadows": R.SHADOWS.resolution,
            "fit_minutes": sum(r["seconds"] for r in rows) / 60, "date": time.strftime("%Y-%m-%d")}
    with open(args.out + ".json", "w") as f:
        json.dump({"meta": meta, "check": check, "shares": shares, "rows": rows}, f, indent=1)
    text = markdown(rows, shares, check, meta)
    with open(args.out + ".md", "w") as f:
        f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Compile cost per fit kind: programs compiled, their compile seconds, first versus warm fit time.

    python benchmarks/compile_fits.py             # make bench-compile: the framed cat at 128^2 (shape: 4 views)
    python benchmarks/compile_fits.py --quick     # the generated blob at 64^2, fewer steps
    python benchmarks/compile_fits.py --kinds camera,pose

Each kind runs in a fresh process (empty in-memory caches, no persistent cache), which fits twice from two
starts of the same problem: the first fit compiles what it needs, the second shows the warm time and what a
second fit still compiles. ``pose`` runs right after a camera fit of the same mesh and resolution in its
process, so its first-fit programs are those a pose fit adds to a camera fit's. Counts come from
``jaxshade.count_compiles`` (XLA backend compiles, every program). Writes
``benchmarks/results/compile_fits.{md,json}`` (``compile_fits_quick`` with ``--quick``) stamped with the
machine and its load; ``make bench-compile`` runs it after ``compile_sizes.py`` (the render programs and
the first image, ``compile.md``). With ``--kinds``, the kinds left out keep their rows of the earlier results
(the table names the run each comes from).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results")
KINDS = ("appearance", "camera", "pose", "joint", "shape")
sys.path[:0] = [HERE, ROOT]  # the benchmarks' helpers (geometry, _common) and the project; JAX loads in the child


def problem(kind: str, res: int, quick: bool, seed: int):
    """(scene to start from, targets, fit options) of ``kind`` on the benchmark's mesh, start ``seed``."""
    import geometry as B

    import fitting
    import jaxshade as js
    from fitting import problems

    rng = np.random.default_rng(seed)
    if kind == "appearance":
        pb = problems.make_problem(seed, family="icosphere", resolution=(res, res), views=2, num_lights=1)
        return pb.scene, pb.targets, {"cameras": pb.cameras}
    sc = B.scenes((res, res))["blob" if quick else "cat_framed"]
    if kind in ("camera", "pose"):
        pb = problems.geometry_problem(sc, kind, rng, noise=0.0)
        return pb.start, pb.target, {"free": (kind,), "shader": pb.shader}
    if kind == "joint":
        pb = problems.geometry_problem(sc, "camera", rng, noise=0.0)
        lights = np.asarray(sc.lights.positions, np.float64)
        center = np.asarray(fitting.params.object_frame(sc).center, np.float64)
        moved = center + (lights - center) * (1 + 0.1 * rng.normal(size=lights.shape))
        start = pb.start.replace(lights=js.PointLights(positions=moved.astype(np.float32),
                                                       intensities=sc.lights.intensities))
        return start, pb.target, {"free": ("camera", "kd", "light_positions"), "shader": pb.shader}
    if kind == "shape":
        import dataclasses

        import trimesh

        truth = B.scenes((res, res))["blob"]
        sph = trimesh.creation.icosphere(subdivisions=2 if quick else 3)
        sphere = js.Mesh(verts=np.asarray(sph.vertices, np.float32), faces=np.asarray(sph.faces),
                         colors=np.full((len(sph.vertices), 3), 0.6, np.float32))
        eyes = [(0.0, 1.5, 5.0), (5.0, 1.5, 0.0), (0.0, 1.5, -5.0), (-5.0, 1.5, 0.0)]
        cams = [dataclasses.replace(truth.camera, eye=np.asarray(e, np.float32)) for e in eyes]
        masks = [B.silhouette(truth.replace(camera=c)) for c in cams]
        start = truth.replace(mesh=sphere, camera=cams[0])
        return start, None, {"free": ("vertices",), "masks": masks, "cameras": cams,
                             "steps": 40 if quick else 150, "regularizer_weight": 0.1}
    raise SystemExit(f"unknown kind {kind!r}: choose from {KINDS}")


def child(kind: str, res: int, quick: bool) -> dict:
    """Two fits of ``kind`` in this (fresh) process; for "pose", a camera fit first."""
    import fitting
    import jaxshade as js
    from jaxshade._jit import memory_mappings

    def maps():
        m = memory_mappings()
        return None if m is None else m[0]

    out = {"kind": kind, "mappings_at_start": maps()}
    if kind == "pose":
        start, targets, opts = problem("camera", res, quick, 0)
        t = time.perf_counter()
        with js.count_compiles() as c:
            fitting.fit(start, targets, **opts)
        out["camera_before"] = {"programs": c.programs, "compile_s": c.seconds, "seconds": time.perf_counter() - t,
                                "mappings_after": maps()}
    for run, seed in (("first", 1), ("warm", 2)):
        start, targets, opts = problem(kind, res, quick, seed)
        t = time.perf_counter()
        with js.count_compiles() as c:
            fitting.fit(start, targets, **opts)
        out[run] = {"programs": c.programs, "compile_s": c.seconds, "trace_s": c.traces,
                    "seconds": time.perf_counter() - t, "mappings_after": maps()}
    return out


def run_child(kind: str, res: int, quick: bool) -> dict:
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false")
    cmd = [sys.executable, os.path.abspath(__file__), "--child", kind, "--resolution", str(res)] + \
        (["--quick"] if quick else [])
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"{kind}: exit {p.returncode}\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def earlier_rows(path: str, args, kinds) -> list:
    """The rows of an earlier run in ``path`` (same resolution and quick setting) of the kinds this run leaves out,
    each stamped with its run's machine line (``--kinds`` reruns some kinds and keeps the others' rows)."""
    try:
        with open(path) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return []
    same = {k: old.get("settings", {}).get(k) for k in ("resolution", "quick")} == \
        {"resolution": args.resolution, "quick": args.quick}
    if not same:
        return []
    return [dict(r, machine=r.get("machine", old.get("machine"))) for r in old.get("rows", [])
            if r["kind"] not in kinds]


def markdown(rows, args, stamp) -> str:
    lines = ["# Compile cost per fit kind (`make bench-compile`, `benchmarks/compile_fits.py`)", "",
             f"Machine: {stamp}.", "",
             f"Settings: {'the generated blob' if args.quick else 'the framed cat'} at {args.resolution}^2 "
             "(appearance: an icosphere problem, 2 views; shape: an icosphere deformed toward the blob from 4 "
             "silhouettes), the fitter's defaults; each kind in a fresh process, two fits from two starts; pose "
             "after a camera fit of the same mesh in its process." + (" QUICK run." if args.quick else ""), "",
             "| kind | first fit: programs | compile s | fit s | second fit: programs | fit s | first / second | "
             "memory mappings after (at start) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, w = r["first"], r["warm"]
        lines.append(f"| {r['kind']} | {f['programs']} | {f['compile_s']:.1f} | {f['seconds']:.1f} | "
                     f"{w['programs']} | {w['seconds']:.1f} | {f['seconds'] / max(w['seconds'], 1e-9):.1f}x | "
                     f"{w.get('mappings_after', '-')} ({r.get('mappings_at_start', '-')}) |")
    earlier = [r for r in rows if r.get("machine", stamp) != stamp]
    if earlier:
        lines += ["", "Rows from earlier runs (not rerun here): " + "; ".join(
            f"{r['kind']}: {r['machine']}" for r in earlier) + "."]
    pose = next((r for r in rows if "camera_before" in r), None)
    if pose:
        c = pose["camera_before"]
        lines += ["", f"The pose fit's process first fitted a camera: {c['programs']} programs, "
                      f"{c['seconds']:.1f} s; the pose fit after it compiled {pose['first']['programs']} more."]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=RESULTS)
    args = ap.parse_args(argv)
    args.resolution = args.resolution or (64 if args.quick else 128)
    if args.child:
        print(json.dumps(child(args.child, args.resolution, args.quick)))
        return
    from _common import machine_stamp

    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        ap.error(f"unknown kind(s) {bad}: choose from {KINDS}")
    rows = []
    for k in kinds:
        rows.append(run_child(k, args.resolution, args.quick))
        print(json.dumps(rows[-1]), flush=True)
    stamp = machine_stamp()
    os.makedirs(args.out, exist_ok=True)
    name = "compile_fits_quick" if args.quick else "compile_fits"
    kept = earlier_rows(os.path.join(args.out, name + ".json"), args, kinds)
    for r in rows:
        r["machine"] = stamp
    rows = sorted(rows + kept, key=lambda r: KINDS.index(r["kind"]))
    with open(os.path.join(args.out, name + ".json"), "w") as f:
        json.dump({"machine": stamp, "settings": dict(vars(args), out=os.path.relpath(args.out, ROOT)), "rows": rows},
                  f, indent=1)  # no machine path
    with open(os.path.join(args.out, name + ".md"), "w") as f:
        f.write(markdown(rows, args, stamp))
    print(f"wrote {os.path.join(args.out, name + '.md')}")


if __name__ == "__main__":
    main()

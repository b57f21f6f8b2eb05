"""Geometry benchmark: camera poses, object poses, joint camera + appearance, and shape, fitted to hard-path targets.

    python benchmarks/geometry.py                 # the full run (make bench-geometry)
    python benchmarks/geometry.py --quick         # a smoke test: 64 x 64, 2 perturbations per mesh, few steps
    python benchmarks/geometry.py --perturbations 5 --parts pose

Parts (``--parts``, default all):

* **pose**: camera-pose recovery on three meshes -- the bundled cat (``jaxshade.cat_scene``: its own
  camera, a 12-degree telephoto view in which the cat is about 35 pixels wide at 128^2, and
  ``cat_framed``: the same scene seen by :func:`perspective_camera`), the older
  assignment mesh (``tests/data/old_h3_2023.npy``, seen by a perspective camera: :func:`perspective_camera`)
  and a generated bumpy, vertex-colored icosphere -- each
  with ``--perturbations`` random starts: the eye moved by 3-15% of its distance to the look-at target in
  a random direction (target and up kept). ``fitting.fit(..., free=("camera",))`` with its defaults and the
  target's hard silhouette (``--silhouette-weight``)
  (the resolution pyramid of the default soft coverage, then Gauss-Newton). Success: the fitted eye
  within 0.1% of the distance of the true eye. Reported: success rate, median and worst error, median time.
* **object**: object-pose recovery on the same meshes, ``--perturbations`` starts each: the object turned by
  1-4 degrees about a random axis and moved by N(0, 0.02) radii per axis (``fitting.problems.geometry_problem``,
  noise-free), ``fitting.fit(..., free=("pose",))`` with its defaults. Success: every pose parameter within
  1e-3 (radians, bounding radii) of the truth.
* **joint**: camera + kd + ks + light position of the cat from a 5% camera error, kd and ks off by 20%
  and the light moved by 10% of its distance.
* **shape**: an icosphere deformed into the generated mesh from 4 views of silhouettes and shading
  (``free=("vertices",)``, Laplacian regularizer and normal consistency), with the Chamfer distance and
  the normal consistency against the true surface (PyTorch3D's mesh-fitting figures: 5000 points sampled
  on each surface), the time and the programs compiled; once with the blob's light, once with a second
  light behind the object (:data:`BACK_LIT`). Writes the fitted mesh (``geometry_shape.obj``) and a
  render of it beside the truth from two unfitted views (``geometry_shape.png``).
* **calibration**: noisy camera and pose fits (Gaussian noise of sigma 0.01, ``--calibration-fits`` per mesh
  on the framed cat, the older assignment mesh and the blob): each fit's verdict, and how often the 95%
  intervals of the converged fits contain the truth (:func:`fitting.geometry.camera_correction` of the start
  camera, or the applied pose), with the fits wrong by more than 5 standard errors counted by verdict.
* **schedule**: the camera error versus time of three softness schedules on one problem: the default
  edge coverage at full resolution only, the default pyramid (1/4, 1/2, full size), and a decreasing blur
  (``Soft(mode="blur")``, sigma 1 then 0.5 pixels) before the edge mode.

Times are wall seconds per ``fit`` call, XLA compilation included where a fit brings a plan not seen
before (the fitter reuses the last plans of a step kind, so a series of fits compiles once per plan
growth). Writes ``benchmarks/results/geometry.{md,json,png}`` stamped with the machine and its load.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

import jax.numpy as jnp  # noqa: E402
from _common import machine_stamp  # noqa: E402

import fitting  # noqa: E402
import jaxshade as js  # noqa: E402
from fitting import geometry as G  # noqa: E402

RESULTS = os.path.join(HERE, "results")


def blob_mesh(subdivisions: int = 3) -> js.Mesh:
    """A generated, asymmetric, vertex-colored mesh: an icosphere with low-frequency bumps, squashed."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(s.vertices)
    v = v * (1 + 0.25 * np.sin(3 * v[:, 0]) * np.cos(2 * v[:, 1]))[:, None] * np.array([1.3, 1.0, 0.8])
    col = 0.5 + 0.5 * np.stack([np.sin(4 * v[:, 0]), np.cos(3 * v[:, 1]), np.sin(5 * v[:, 2])], -1)
    return js.Mesh(verts=v.astype(np.float32), faces=np.asarray(s.faces), colors=col.astype(np.float32))


def scenes(res) -> dict:
    """name -> scene (its camera is the truth)."""
    blob = js.Scene(mesh=blob_mesh(), camera=js.Camera(eye=(0.0, 1.0, 5.0), target=(0.0, 0.0, 0.0),
                                                       up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5),
                                                       resolution=res),
                    lights=js.PointLights(positions=[[2.0, 3.0, 4.0]], intensities=[[1.0, 1.0, 1.0]]),
                    material=js.Material(ka=0.2, kd=0.7, ks=0.3, n=20.0))
    old = js.load_classic_npy(os.path.join(ROOT, "tests", "data", "old_h3_2023.npy"), resolution=res)
    cat = js.cat_scene(resolution=res)
    return {"cat": cat, "cat_framed": cat.replace(camera=perspective_camera(cat.mesh, res)),
            "old_h3_2023": old.replace(camera=perspective_camera(old.mesh, res)), "blob": blob}


def perspective_camera(mesh: js.Mesh, res) -> js.Camera:
    """A look-at camera 4 bounding radii from the mesh's center, slightly above it, with the object filling
    about two thirds of the frame.

    The classic file's own camera stands 15000 units away with a 70/15 lens, almost orthographic: there
    the eye's position along the orbit-versus-sideways-shift direction changes no image measurably, so
    no fit can recover it to 0.1% of the distance (measured: every start ended 8-11% away).
    """
    v = np.asarray(mesh.verts, np.float64)
    center = 0.5 * (v.min(0) + v.max(0))
    radius = 0.5 * float(np.linalg.norm(v.max(0) - v.min(0)))
    view = np.array([0.25, 0.35, 1.0]) / np.linalg.norm([0.25, 0.35, 1.0])
    return js.Camera(eye=(center + 4 * radius * view).astype(np.float32), target=center.astype(np.float32),
                     up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5), resolution=res)


def shader_of(scene) -> str:
    return "texture" if scene.mesh.textured else "phong"


def perturbed(cam: js.Camera, fraction: float, rng) -> js.Camera:
    d = rng.normal(size=3)
    dist = float(np.linalg.norm(np.asarray(cam.eye, np.float64) - np.asarray(cam.target, np.float64)))
    d *= fraction * dist / np.linalg.norm(d)
    return dataclasses.replace(cam, eye=np.asarray(np.asarray(cam.eye, np.float64) + d, np.asarray(cam.eye).dtype))


def silhouette(scene) -> np.ndarray:
    """The hard-path silhouette float [M, N] of ``scene``: its mesh, white and unlit, on black."""
    white = scene.replace(mesh=js.Mesh(verts=scene.mesh.verts, faces=scene.mesh.faces), background=(0.0, 0.0, 0.0),
                          ambient=1.0, material=js.Material(ka=1.0, kd=0.0, ks=0.0, n=1.0))
    return np.asarray(js.render(white, shader="flat", terms="ambient"))[..., 0]


def silhouettes_of(truth, weight: float) -> dict:
    """fit options that add the true silhouette (a hard render, like the target) with ``weight``."""
    return {"masks": [silhouette(truth)], "silhouette_weight": float(weight)} if weight > 0 else {}


def recovery_summary(rows, faces: int, tol: float = 1e-3) -> dict:
    """A recovery part's per-mesh figures from its rows ({"error", "seconds", "verdict"}): successes (error
    below ``tol``), median and worst error, verdicts converged and of them failed, median seconds."""
    e = np.asarray([r_["error"] for r_ in rows])
    converged = [r_["verdict"] == "converged" for r_ in rows]
    return {"faces": faces, "rows": rows, "success": int(np.sum(e < tol)), "n": len(rows),
            "median_error": float(np.median(e)), "worst_error": float(e.max()), "converged": sum(converged),
            "failed_converged": int(np.sum(np.asarray(converged) & (e >= tol))),
            "median_seconds": float(np.median([r_["seconds"] for r_ in rows]))}


def run_pose(args, res) -> dict:
    out = {}
    for name, sc in scenes(res).items():
        shader = shader_of(sc)
        target = np.asarray(js.render(sc, shader=shader))
        rng = np.random.default_rng(0)
        rows = []
        for k in range(args.perturbations):
            frac = float(rng.uniform(0.03, 0.15))
            start = sc.replace(camera=perturbed(sc.camera, frac, rng))
            t = time.perf_counter()
            r = fitting.fit(start, target, free=("camera",), shader=shader, steps=args.steps, refine=args.refine,
                            **silhouettes_of(sc, args.silhouette_weight))
            sec = time.perf_counter() - t
            err = float(r.camera_errors(sc.camera)[0])
            rows.append({"start": frac, "error": err, "seconds": sec, "loss": r.loss,
                         "verdict": r.report.verdict.status})
            print(f"pose {name} {k}: start {frac:.3f} -> error {err:.2e} of the distance, {sec:.1f} s, "
                  f"verdict {rows[-1]['verdict']}", flush=True)
        e = np.asarray([r_["error"] for r_ in rows])
        out[name] = dict(recovery_summary(rows, sc.mesh.num_faces), **{"within_0.5%": int(np.sum(e < 5e-3)),
                                                                        "within_1%": int(np.sum(e < 1e-2))})
    return out


def run_object(args, res) -> dict:
    from fitting import problems

    out = {}
    for name, sc in scenes(res).items():
        rng = np.random.default_rng(0)
        rows = []
        for k in range(args.perturbations):
            pb = problems.geometry_problem(sc, "pose", rng, noise=0.0)
            t = time.perf_counter()
            r = fitting.fit(pb.start, pb.target, free=("pose",), shader=pb.shader, steps=args.steps,
                            refine=args.refine)
            sec = time.perf_counter() - t
            err = float(np.abs(np.asarray(r.physical["pose"], np.float64) - pb.truth).max())
            rows.append({"error": err, "seconds": sec, "loss": r.loss, "restarts": int(r.restarts),
                         "verdict": r.report.verdict.status})
            print(f"object {name} {k}: error {err:.2e}, {sec:.1f} s, {r.restarts} restarts, verdict "
                  f"{rows[-1]['verdict']}", flush=True)
        out[name] = dict(recovery_summary(rows, sc.mesh.num_faces),
                         restarted=sum(r_["restarts"] > 0 for r_ in rows))
    return out


def run_joint(args, res) -> dict:
    sc = scenes(res)["cat"]
    shader = shader_of(sc)
    target = np.asarray(js.render(sc, shader=shader))
    rng = np.random.default_rng(1)
    rows = []
    for k in range(max(1, args.perturbations // 4)):
        c = np.asarray(sc.lights.positions, np.float64)
        center = np.asarray(fitting.params.object_frame(sc).center, np.float64)
        dirs = rng.normal(size=c.shape)
        dirs *= 0.10 * np.linalg.norm(c - center, axis=1, keepdims=True) / np.linalg.norm(dirs, axis=1, keepdims=True)
        m = sc.material
        ks = np.asarray(m.ks)
        start = sc.replace(camera=perturbed(sc.camera, 0.05, rng),  # ks 20% up, or down where that leaves [0, 1]
                           material=js.Material(ka=m.ka, kd=np.asarray(m.kd) * 0.8,
                                                ks=ks * np.where(ks * 1.2 <= 1, 1.2, 0.8), n=m.n),
                           lights=js.PointLights(positions=(c + dirs).astype(np.float32),
                                                 intensities=sc.lights.intensities))
        t = time.perf_counter()
        r = fitting.fit(start, target, free=("kd", "ks", "light_positions", "camera"), shader=shader,
                        steps=args.steps, refine=args.refine)
        sec = time.perf_counter() - t
        lp = np.asarray(r.lights.positions, np.float64)
        light_err = float(np.max(np.linalg.norm(lp - c, axis=1) / np.linalg.norm(c - center, axis=1)))
        row = {"camera_error": float(r.camera_errors(sc.camera)[0]),
               "kd_error": float(abs(float(r.material.kd) - float(m.kd)) / float(m.kd)),
               "ks_error": float(abs(float(r.material.ks) - float(m.ks)) / float(m.ks)),
               "light_error": light_err, "seconds": sec, "light_search_seconds": r.timings.get("light_search"),
               "identifiable": {e.label: e.identifiable for e in r.report.estimates} if r.report else None}
        rows.append(row)
        print(f"joint {k}: {row}", flush=True)
    return {"rows": rows}


#: the shape part's second lighting: the blob's light and one behind and below the object (0.8 each), so that
#: no fitted surface is lit by the ambient term alone
BACK_LIT = js.PointLights(positions=[[2.0, 3.0, 4.0], [-2.0, -1.0, -4.0]], intensities=[[0.8] * 3, [0.8] * 3])


def shape_problem(res, subdivisions: int = 3, lights=None):
    """The shape part's problem: (truth scene, start scene (an icosphere of ``subdivisions``), cameras [4],
    target images [4], target silhouettes [4]).

    Four views around the generated mesh, 1.5 units above its center; the targets are hard renders of the
    true mesh with a grey material (the true surface colors are unknown to the fit: it sees the targets'
    shading with the grey material it fits with) and its hard silhouettes; ``lights``: the scene's (None: the
    blob's one light, in front, above) or e.g. :data:`BACK_LIT`."""
    import trimesh

    truth = scenes(res)["blob"]
    sph = trimesh.creation.icosphere(subdivisions=subdivisions)
    sphere = js.Mesh(verts=np.asarray(sph.vertices, np.float32), faces=np.asarray(sph.faces),
                     colors=np.full((len(sph.vertices), 3), 0.6, np.float32))
    eyes = [(0.0, 1.5, 5.0), (5.0, 1.5, 0.0), (0.0, 1.5, -5.0), (-5.0, 1.5, 0.0)]
    cams = [dataclasses.replace(truth.camera, eye=np.asarray(e, np.float32)) for e in eyes]
    masks = [silhouette(truth.replace(camera=c)) for c in cams]
    grey = truth.replace(mesh=dataclasses.replace(truth.mesh, colors=np.full_like(np.asarray(truth.mesh.colors), 0.6)))
    if lights is not None:
        grey = grey.replace(lights=lights)
    targets = [np.asarray(js.render(grey.replace(camera=c))) for c in cams]
    return grey, grey.replace(mesh=sphere, camera=cams[0]), cams, targets, masks


#: views of the shape figure, none of them a fitted view: from above (45 degrees) and from below (30)
SHAPE_FIGURE_EYES = ((3.0, 4.2, 3.0), (-3.5, -2.5, 3.5))


def shape_figure(truth, fitted, start, path):
    """PNG: the true and the fitted mesh (and the start) rendered, grey, by the hard path from the unfitted
    views of :data:`SHAPE_FIGURE_EYES` (rows), 256^2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = [("truth", truth), ("fitted", fitted), ("start (icosphere)", start)]
    fig, axes = plt.subplots(len(SHAPE_FIGURE_EYES), len(cols), figsize=(3 * len(cols), 3 * len(SHAPE_FIGURE_EYES)))
    for i, eye in enumerate(SHAPE_FIGURE_EYES):
        cam = dataclasses.replace(truth.camera, eye=np.asarray(eye, np.float32), resolution=(256, 256))
        for j, (name, sc) in enumerate(cols):
            img = np.asarray(js.render(sc.replace(camera=cam, lights=js.PointLights(
                positions=[np.asarray(eye, np.float32) * 1.5], intensities=[[1.0, 1.0, 1.0]]))))
            axes[i, j].imshow(np.clip(img, 0, 1))
            axes[i, j].set_axis_off()
            if i == 0:
                axes[i, j].set_title(name)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def fit_shape(args, res, lights=None) -> tuple:
    """One shape fit (:func:`shape_problem` with ``lights``): (its row of figures, the truth, the result)."""
    grey, start, cams, targets, masks = shape_problem(res, 3 if not args.quick else 2, lights)
    sphere = start.mesh
    before = G.chamfer_and_normals(sphere.verts, sphere.faces, grey.mesh.verts, grey.mesh.faces)
    t = time.perf_counter()
    with js.count_compiles() as compiles:
        r = fitting.fit(start, targets, masks=masks, cameras=cams, free=("vertices",), regularizer="laplacian",
                        regularizer_weight=args.regularizer_weight, normal_weight=args.normal_weight,
                        silhouette_weight=args.shape_silhouette_weight, steps=args.shape_steps)
    sec = time.perf_counter() - t
    after = G.chamfer_and_normals(r.scene.mesh.verts, sphere.faces, grey.mesh.verts, grey.mesh.faces)
    ends = [0] + list(r.stage_ends)
    times = np.concatenate([[r.timings["prepare"]], r.times])  # seconds since the start after each step
    stages = [{"steps": ends[i + 1] - ends[i], "scale": int(st.scale), "seconds": float(times[ends[i + 1]] -
                                                                                        times[ends[i]]),
               "traces": int(r.traces.get(i, 0))} for i, st in enumerate(G.default_schedule(args.shape_steps, cams))]
    row = {"lights": len(grey.lights.positions), "chamfer_before": before[0], "chamfer_after": after[0],
           "normal_before": before[1], "normal_after": after[1], "seconds": sec, "compiles": compiles.programs,
           "compile_seconds": compiles.seconds, "trace_seconds": compiles.traces, "timings": r.timings,
           "stages": stages, "history": r.history.tolist()}
    print(f"shape ({row['lights']} light(s)): chamfer {before[0]:.4f} -> {after[0]:.4f}, normal consistency "
          f"{before[1]:.3f} -> {after[1]:.3f}, {sec:.1f} s ({compiles.programs} programs compiled in "
          f"{compiles.seconds:.1f} s)", flush=True)
    return row, grey, start, r


def run_shape(args, res) -> dict:
    out, grey, start, r = fit_shape(args, res)
    floor = G.chamfer_and_normals(grey.mesh.verts, grey.mesh.faces, grey.mesh.verts, grey.mesh.faces, seed=1)
    out.update(views=4, sphere_vertices=int(start.mesh.num_verts), target_faces=int(grey.mesh.num_faces),
               chamfer_floor=floor[0], normal_floor=floor[1], radius=float(fitting.params.object_frame(grey).radius),
               steps=args.shape_steps, normal_weight=args.normal_weight, regularizer_weight=args.regularizer_weight,
               silhouette_weight=args.shape_silhouette_weight)
    js.save_mesh(r.scene.mesh, os.path.join(args.out, "geometry_shape.obj"))
    shape_figure(grey, r.scene, start, os.path.join(args.out, "geometry_shape.png"))
    out["back_lit"], *_ = fit_shape(args, res, BACK_LIT)
    return out


CALIBRATION_MESHES = ("cat_framed", "old_h3_2023", "blob")


def run_calibration(args, res) -> dict:
    """Noisy camera and pose fits (``fitting.problems.geometry_problem``): the verdicts, and how often the 95%
    intervals of the converged fits' rotation and translation parameters contain the truth.

    Each mesh runs in a process of its own (:func:`calibration_rows`): one process fitting 28 cameras and
    poses of two meshes at 128^2 and starting on a third ran out of memory mappings inside XLA's compiler
    ("LLVM compilation error: Cannot allocate memory", then a segmentation fault; issue 23)."""
    import subprocess

    rows = []
    for name in CALIBRATION_MESHES:
        cmd = [sys.executable, os.path.abspath(__file__), "--calibration-child", name, "--resolution", str(res[0]),
               "--calibration-fits", str(args.calibration_fits), "--calibration-noise", str(args.calibration_noise),
               "--steps", str(args.steps), "--refine", str(args.refine)]
        p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)  # progress lines go to stderr as they come
        if p.returncode != 0:
            raise RuntimeError(f"calibration of {name}: exit status {p.returncode}")
        rows += json.loads(p.stdout.strip().splitlines()[-1])
    return {"rows": rows, "summary": calibration_summary(rows), "noise": args.calibration_noise}


def calibration_rows(name: str, args, res) -> list:
    """The calibration fits of one mesh (in this process): one row per fit."""
    from fitting import problems

    rows = []
    rng = np.random.default_rng(7)
    sc = scenes(res)[name]
    for k in range(args.calibration_fits):
        kind = ("camera", "pose")[k % 2]
        pb = problems.geometry_problem(sc, kind, rng, noise=args.calibration_noise)
        t = time.perf_counter()
        r = fitting.fit(pb.start, pb.target, free=(kind,), shader=pb.shader, steps=args.steps, refine=args.refine)
        z = problems.interval_z(r.report, pb.truth)
        rows.append({"mesh": name, "kind": kind, "verdict": r.report.verdict.status, "z": z.tolist(),
                     "seconds": time.perf_counter() - t, "reasons": r.report.verdict.reasons})
        print(f"calibration {name} {kind} {k}: {rows[-1]['verdict']}, |z| max {np.abs(z).max():.2f}, "
              f"{rows[-1]['seconds']:.1f} s", file=sys.stderr, flush=True)
    return rows


def calibration_summary(rows) -> dict:
    """Per kind and in all: fits, converged fits, interval coverage and mean z^2 over the converged fits'
    parameters, and converged fits with a parameter more than 5 standard errors from the truth."""
    out = {}
    for kind in ("camera", "pose", "all"):
        sel = [r for r in rows if kind in ("all", r["kind"])]
        conv = [r for r in sel if r["verdict"] == "converged"]
        z = np.asarray([r["z"] for r in conv], np.float64).reshape(-1)
        out[kind] = {"fits": len(sel), "converged": len(conv),
                     "coverage": float(np.mean(np.abs(z) <= 1.96)) if z.size else None,
                     "intervals": int(z.size), "mean_z2": float(np.mean(z * z)) if z.size else None,
                     "wrong_converged": sum(1 for r in conv if np.max(np.abs(r["z"])) > 5),
                     "suspect_far": sum(1 for r in sel if r["verdict"] != "converged" and np.max(np.abs(r["z"])) > 5)}
    return out


def run_schedule(args, res) -> dict:
    sc = scenes(res)["blob"]
    target = np.asarray(js.render(sc))
    start = sc.replace(camera=perturbed(sc.camera, 0.10, np.random.default_rng(5)))
    d0 = float(np.linalg.norm(np.asarray(start.camera.eye) - np.asarray(start.camera.target)))
    schedules = {"edge, full size": [G.Stage(steps=args.steps)],
                 "edge, pyramid (default)": None,
                 "blur 1 -> 0.5 px, then edge": list(G.blur_schedule(args.steps, (1.0, 0.5)))}
    out = {}
    for name, sched in schedules.items():
        trace = []
        t0 = time.perf_counter()

        def record(info):
            cam = G.correct_camera(start.camera, jnp.asarray(info["physical"]["camera"][0]), d0)
            err = float(np.linalg.norm(np.asarray(cam.eye) - np.asarray(sc.camera.eye))) / d0
            trace.append((time.perf_counter() - t0, err, info["phase"]))

        r = fitting.fit(start, target, free=("camera",), schedule=sched, steps=args.steps, refine=args.refine,
                        report=False, callback=record)
        out[name] = {"trace": trace, "final_error": float(r.camera_errors(sc.camera)[0]),
                     "seconds": time.perf_counter() - t0}
        print(f"schedule {name}: final error {out[name]['final_error']:.2e}, {out[name]['seconds']:.1f} s", flush=True)
    return out


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    a = axes[0]
    for name, r in results.get("schedule", {}).items():
        tr = np.asarray([(t, e) for t, e, _ in r["trace"]])
        if len(tr):
            a.semilogy(tr[:, 0], np.maximum(tr[:, 1], 1e-6), label=name)
    a.axhline(1e-3, color="0.5", ls=":", label="success (0.1% of the distance)")
    a.set_xlabel("seconds (compilation included)")
    a.set_ylabel("eye error / camera distance")
    a.set_title("camera error versus time, three softness schedules")
    a.legend(fontsize=8)
    b = axes[1]
    for _k, (name, r) in enumerate(results.get("pose", {}).items()):
        e = np.asarray([x["error"] for x in r["rows"]])
        s = np.asarray([x["start"] for x in r["rows"]])
        b.loglog(s, np.maximum(e, 1e-7), "o", label=f"{name} ({r['success']}/{r['n']})")
    b.axhline(1e-3, color="0.5", ls=":")
    b.set_xlabel("start error / camera distance")
    b.set_ylabel("final error / camera distance")
    b.set_title("camera-pose recovery")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def markdown(results, args, stamp) -> str:
    lines = ["# Geometry benchmark (`make bench-geometry`, `benchmarks/geometry.py`)", "",
             f"Machine: {stamp}.", ""]
    machines = results.get("machines", {})
    if len(set(machines.values())) > 1:  # parts measured by separate runs (``--parts``)
        lines += ["Parts were measured in separate runs: " + "; ".join(f"{p}: {m}" for p, m in machines.items()) + ".",
                  ""]
    lines += [f"Settings: {args.resolution} x {args.resolution} images, the default schedule of `steps={args.steps}` "
              "(cameras and pose: Gauss-Newton at 1/4 size (parts run before 2026-12-25 10:00: 1/4 and 1/2) and "
              "full size, the coarse level blurred first, then "
              "straight-through stages (residuals blurred by 1 px, then unblurred) and a hard stage at full "
              "size; vertices: "
              f"Adam) + up to {args.refine} Gauss-Newton iterations; camera fits also see the target's silhouette "
              f"(a hard render of the true mesh, white on black) with weight {args.silhouette_weight:g} "
              "(0: shading alone); times are wall seconds per fit with XLA compilation included when a fit brings a "
              "new plan" + (" (QUICK smoke run: not the benchmark's numbers)" if args.quick else "") + ".", ""]
    if "pose" in results:
        lines += ["## Camera-pose recovery (success: eye within 0.1% of the camera distance)", "",
                  "| mesh | faces | success (< 0.1%) | < 0.5% | < 1% | median error | worst error | median time | "
                  "verdict converged (of them failed) |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, r in results["pose"].items():
            lines.append(f"| {name} | {r['faces']} | {r['success']}/{r['n']} ({100 * r['success'] / r['n']:.0f}%) | "
                         f"{r['within_0.5%']}/{r['n']} | {r['within_1%']}/{r['n']} | "
                         f"{r['median_error']:.2e} | {r['worst_error']:.2e} | {r['median_seconds']:.1f} s | "
                         f"{r.get('converged', '-')} ({r.get('failed_converged', '-')}) |")
        lines.append("")
    if "object" in results:
        lines += ["## Object-pose recovery (success: every pose parameter within 1e-3 of the truth)", "",
                  "| mesh | faces | success | median error | worst error | restarted | median time | "
                  "verdict converged (of them failed) |", "|---|---|---|---|---|---|---|---|"]
        for name, r in results["object"].items():
            lines.append(f"| {name} | {r['faces']} | {r['success']}/{r['n']} | {r['median_error']:.2e} | "
                         f"{r['worst_error']:.2e} | {r['restarted']} | {r['median_seconds']:.1f} s | "
                         f"{r['converged']} ({r['failed_converged']}) |")
        lines.append("")
    if "joint" in results:
        lines += ["## Joint camera + kd + ks + light position (cat)", "",
                  "| camera error | kd error | ks error | light error (of its distance) | time |",
                  "|---|---|---|---|---|"]
        for r in results["joint"]["rows"]:
            lines.append(f"| {r['camera_error']:.2e} | {r['kd_error']:.2e} | {r['ks_error']:.2e} | "
                         f"{r['light_error']:.2e} | {r['seconds']:.1f} s |")
        lines.append("")
    if "shape" in results:
        lines += shape_markdown(results["shape"])
    if "calibration" in results:
        c = results["calibration"]
        lines += ["## Verdicts and calibrated intervals (noisy camera and pose fits)", "",
                  f"Targets: hard renders plus Gaussian noise of sigma {c['noise']:g} (not given to the fit: the "
                  f"verdict estimates it); {', '.join(CALIBRATION_MESHES)}; camera: the eye moved by 1-4% of its "
                  "distance; pose: the object turned by 1-4 degrees and moved by 2% of its radius per axis "
                  "(`fitting.problems.geometry_problem`). Coverage: the fraction of the converged fits' 95% "
                  "intervals (6 per fit) that contain the truth; a fit is wrong when a parameter lies more than 5 "
                  "standard errors from it.", "",
                  "| fits | converged | 95% intervals contain the truth | mean z^2 | wrong with verdict converged | "
                  "wrong, called suspect |", "|---|---|---|---|---|---|"]
        for kind, r in c["summary"].items():
            cov = "-" if r["coverage"] is None else f"{100 * r['coverage']:.1f}% of {r['intervals']}"
            z2 = "-" if r["mean_z2"] is None else f"{r['mean_z2']:.2f}"
            lines.append(f"| {kind}: {r['fits']} | {r['converged']} | {cov} | {z2} | {r['wrong_converged']} | "
                         f"{r['suspect_far']} |")
        lines.append("")
    if "schedule" in results:
        lines += ["## Softness schedules (blob, 10% start error)", "", "| schedule | final error | time |",
                  "|---|---|---|"]
        for name, r in results["schedule"].items():
            lines.append(f"| {name} | {r['final_error']:.2e} | {r['seconds']:.1f} s |")
        lines += ["", "![error versus time](geometry.png)", ""]
    return "\n".join(lines)


def shape_markdown(s) -> list:
    """The shape part's section of geometry.md (lines)."""
    lines = ["## Shape from silhouettes and shading", "",
             f"An icosphere of {s['sphere_vertices']} vertices deformed toward the generated mesh "
             f"({s['target_faces']} faces, bounding radius {s['radius']:.2f}) from {s['views']} views "
             "(`fitting.fit(..., free=(\"vertices\",))`, silhouettes and shading"
             + (f", {s['steps']} Adam steps, silhouette weight {s['silhouette_weight']:g}, Laplacian weight "
                f"{s['regularizer_weight']:g}, normal-consistency weight {s['normal_weight']:g}" if "steps" in s
                else "") + "). Metrics: "
             "`fitting.geometry.chamfer_and_normals`, 5000 points sampled on each surface (PyTorch3D's figures); "
             "the floor is the true mesh against itself (other samples): what a perfect fit measures.", ""]
    if "back_lit" not in s:
        return lines + ["| | Chamfer distance | normal consistency |", "|---|---|---|",
                        f"| start (sphere) | {s['chamfer_before']:.4f} | {s['normal_before']:.3f} |",
                        f"| fitted | {s['chamfer_after']:.4f} | {s['normal_after']:.3f} |", "",
                        f"Time: {s['seconds']:.1f} s.", ""]
    b = s["back_lit"]
    lines += ["| targets | Chamfer distance: start -> fitted | normal consistency: start -> fitted | time "
              "(compilation included) | programs compiled (seconds) |", "|---|---|---|---|---|"]
    for name, r in (("the blob's light (in front, above)", s), ("two lights (a second one behind, below)", b)):
        lines.append(f"| {name} | {r['chamfer_before']:.4f} -> {r['chamfer_after']:.4f} | "
                     f"{r['normal_before']:.3f} -> {r['normal_after']:.3f} | {r['seconds']:.1f} s | "
                     f"{r['compiles']} ({r['compile_seconds']:.1f} s) |")
    lines += [f"| floor (truth vs truth) | {s['chamfer_floor']:.4f} | {s['normal_floor']:.3f} | | |", "",
              "Time by phase (first row): " + ", ".join(f"{k} {v:.1f} s" for k, v in s["timings"].items()) + "; "
              + "; ".join(f"stage {i}: {st['steps']} steps at 1/{st['scale']} size, {st['seconds']:.1f} s, "
                          f"{st['traces']} compile(s) of the step" for i, st in enumerate(s["stages"])) + ".", "",
              "![the fitted mesh next to the truth, from two views the fit did not see](geometry_shape.png)", "",
              "The fitted mesh of the first row: `geometry_shape.obj`.", ""]
    return lines


def _earlier(path, args, parts) -> dict:
    """The parts of an earlier run (same resolution and quick setting) that this run does not redo, each with
    the machine stamp it was measured on; {} when there is none."""
    try:
        with open(path) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return {}
    same = {k: old.get("settings", {}).get(k) for k in ("resolution", "quick")} == \
        {"resolution": args.resolution, "quick": args.quick}
    if not same:
        return {}
    names = ("pose", "object", "joint", "shape", "schedule", "calibration")
    stamps = old.get("machines") or {p: old.get("machine") for p in names if p in old}
    kept = {p: old[p] for p in names if p in old and p not in parts}
    return dict(kept, machines={p: stamps.get(p) for p in kept}) if kept else {}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke test: 64 x 64, 2 perturbations, few steps")
    ap.add_argument("--parts", default="pose,object,joint,shape,schedule,calibration")
    ap.add_argument("--calibration-fits", type=int, default=None, help="noisy fits per mesh (calibration)")
    ap.add_argument("--calibration-noise", type=float, default=0.01)
    ap.add_argument("--calibration-child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--perturbations", type=int, default=None)
    ap.add_argument("--resolution", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--refine", type=int, default=15)
    ap.add_argument("--shape-steps", type=int, default=None)
    ap.add_argument("--regularizer-weight", type=float, default=0.01, help="shape: weight of the Laplacian")
    ap.add_argument("--shape-silhouette-weight", type=float, default=0.2, help="shape: weight of the silhouettes")
    ap.add_argument("--normal-weight", type=float, default=0.01,
                    help="shape: weight of the normal-consistency term (fitting.shape.normal_consistency)")
    ap.add_argument("--silhouette-weight", type=float, default=10.0,
                    help="weight of the target silhouette in camera fits (0: shading alone)")
    ap.add_argument("--out", default=RESULTS)
    args = ap.parse_args(argv)
    q = args.quick
    args.perturbations = args.perturbations or (2 if q else 20)
    args.resolution = args.resolution or (64 if q else 128)
    args.steps = args.steps or (30 if q else 150)
    args.shape_steps = args.shape_steps or (30 if q else 300)
    args.calibration_fits = args.calibration_fits or (2 if q else 14)
    if q:
        args.refine = min(args.refine, 4)
    res = (args.resolution, args.resolution)
    if args.calibration_child:
        print(json.dumps(calibration_rows(args.calibration_child, args, res)))
        return
    os.makedirs(args.out, exist_ok=True)
    stamp = machine_stamp()
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    runners = {"pose": run_pose, "object": run_object, "joint": run_joint, "shape": run_shape, "schedule": run_schedule,
               "calibration": run_calibration}
    bad = [p for p in parts if p not in runners]
    if bad:
        ap.error(f"unknown part(s) {bad}: choose from {sorted(runners)}")
    results = _earlier(os.path.join(args.out, "geometry.json"), args, parts)
    results.update(settings=dict(vars(args), out=os.path.relpath(args.out, ROOT)), machine=stamp)  # no machine path
    for p in parts:
        results[p] = runners[p](args, res)
        results.setdefault("machines", {})[p] = stamp
        with open(os.path.join(args.out, "geometry.json"), "w") as f:  # after every part: a partial run is kept
            json.dump(results, f, indent=1)
    plot(results, os.path.join(args.out, "geometry.png"))
    with open(os.path.join(args.out, "geometry.md"), "w") as f:
        f.write(markdown(results, args, stamp))
    print(f"wrote {os.path.join(args.out, 'geometry.md')}, geometry.json, geometry.png")


if __name__ == "__main__":
    main()

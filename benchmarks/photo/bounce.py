"""A prototype model of the interreflections between an object and its ground plane (issue 24), in NumPy.

    python benchmarks/photo/bounce.py [--problems 23,28,31,26] [--sources exr,png] [--iterations 2]
                                      [--out benchmarks/results/photo_bounce]

Lambertian radiosity between a few hundred surface patches, gathered at the visible samples, for a fit of fixed
geometry (the form factors are computed once; a step recomputes only the patches' direct light):

* patches: a G x G grid on the ground plane and an area-weighted sample of the object's triangles (position,
  interpolated vertex normal, vertex color c, area A);
* their direct light, in jaxshade's units (diffuse radiance = kd c e): ``e = sum_l I_l max(n.l, 0) / d_l^2`` for
  point lights and ``I max(n.w, 0)`` for directional ones, each zero when a ray from the patch to the light hits
  the mesh (NumPy ray casting against every triangle; the patches are few);
* form factor of patch q at a point x (normal n_x): ``G = max(n_x.w, 0) max(-n_q.w, 0) A / (pi r^2 + A)``
  (w = (q - x) / r; the on-axis disk of area A, finite at r = 0), no visibility term: exact for a convex object
  on a plane (a segment between two points that see each other's front sides leaves a convex body at once),
  an overestimate where a concave object hides part of the plane or itself (the torus, the cat, the old mesh);
* radiosity: ``L = rho (e + G_pp L)`` among the patches (``bounces`` Jacobi sweeps, rho = kd c), then the
  indirect radiance at a visible sample x is ``rho_x sum_q G(x, q) L_q``.

The fit uses it as a fixed-point correction rather than inside the model: fit (``run.fit_result``, the
benchmark's options), subtract the indirect light the fitted parameters give from the targets (linear values;
the PNG decoded, corrected and encoded again), and fit again from the previous answer (one start, no search),
``--iterations`` times. The truth is a fixed point when the model is exact. :func:`accuracy` compares the model
with Mitsuba's own indirect light (full transport minus the direct-only render of ``direct_only.py``) at the
true parameters. Not handled: environments (their bounce light), the rough plastic's own lobe (the bounce is
Lambertian with the fitted kd), the plane's color taken as the mean of its vertex colors.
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
sys.path[:0] = [HERE]
import direct_only as D  # noqa: E402
import run as R  # noqa: E402

import jaxshade as js  # noqa: E402

P, T = R.P, R.T
#: patches: the plane's grid (G x G) and the object's samples (run.bounce_patches)
PLANE_GRID, OBJECT_PATCHES = R.PLANE_GRID, R.OBJECT_PATCHES


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def form_factors(x, nx, q, nq, area, *, chunk: int = 1024) -> np.ndarray:
    """float64 [X, Q] ``max(n_x.w, 0) max(-n_q.w, 0) A_q / (pi r^2 + A_q)`` of points x [X, 3] (normals nx) and
    patches q [Q, 3] (normals nq, areas area [Q]), ``chunk`` points at a time."""
    if len(x) > chunk:
        return np.concatenate([form_factors(x[s:s + chunk], nx[s:s + chunk], q, nq, area, chunk=chunk)
                               for s in range(0, len(x), chunk)])
    d = q[None] - x[:, None]
    r2 = np.sum(d * d, -1)
    w = d / np.sqrt(np.maximum(r2, 1e-24))[..., None]  # (a patch and itself: r = 0, w = 0, no contribution)
    cx = np.maximum(np.einsum("xqk,xk->xq", w, nx), 0.0)
    cq = np.maximum(-np.einsum("xqk,qk->xq", w, nq), 0.0)
    return cx * cq * area[None] / (np.pi * r2 + area[None])


def occluded(origins, targets, tris, *, chunk: int = 64) -> np.ndarray:
    """bool [R]: the segment from each origin [R, 3] to its target [R, 3] hits a triangle of tris [F, 3, 3]
    (Moller-Trumbore; the ends excluded by a relative 1e-4)."""
    a, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    out = np.zeros(len(origins), bool)
    for s in range(0, len(origins), chunk):
        o, d = origins[s:s + chunk, None], (targets - origins)[s:s + chunk, None]
        p = np.cross(d, e2[None])
        det = np.sum(e1[None] * p, -1)
        ok = np.abs(det) > 1e-12
        inv = 1.0 / np.where(ok, det, 1.0)  # (parallel rays: det 0, left out by ok)
        tv = o - a[None]
        u = np.sum(tv * p, -1) * inv
        qv = np.cross(tv, e1[None])
        v = np.sum(d * qv, -1) * inv
        t = np.sum(e2[None] * qv, -1) * inv
        out[s:s + chunk] = np.any(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-4) & (t < 1 - 1e-4), -1)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Bounce:
    """What a fit of fixed geometry computes once. Patches: pos, nrm float64 [Q, 3], area [Q], color [Q, 3];
    g_pp [Q, Q] their form factors; per view: pixels (flat indices of the covered pixel centers), color [S, 3]
    of the samples there, g [S, Q]; tris [F, 3, 3] the mesh (shadow rays); shape (M, N) of each view."""

    pos: np.ndarray
    nrm: np.ndarray
    area: np.ndarray
    color: np.ndarray
    g_pp: np.ndarray
    pixels: list
    colors: list
    g: list
    shapes: list
    tris: np.ndarray

    @classmethod
    def build(cls, pb: P.PhotoProblem, *, grid: int = PLANE_GRID, count: int = OBJECT_PATCHES, seed: int = 0):
        mesh = pb.scene.mesh
        verts, faces = np.asarray(mesh.verts, np.float64), np.asarray(mesh.faces)
        colors, normals = np.asarray(mesh.colors, np.float64), np.asarray(js.vertex_normals(mesh.verts, mesh.faces),
                                                                           np.float64)
        tri = verts[faces]
        pos, nrm, area, col = R.bounce_patches(pb, grid=grid, count=count, seed=seed)
        pixels, cols, gs, shapes = [], [], [], []
        for cam in pb.cameras:
            fr = js.render_with_fragments(pb.scene.replace(camera=cam), shader="phong")[1]
            fid, bary = np.asarray(fr.face_id).ravel(), np.asarray(fr.bary, np.float64).reshape(-1, 3)
            idx = np.flatnonzero(fid >= 0)
            fv = faces[fid[idx]]
            x = np.einsum("pk,pkc->pc", bary[idx], verts[fv])
            nx = _unit(np.einsum("pk,pkc->pc", bary[idx], normals[fv]))
            pixels.append(idx)
            cols.append(np.einsum("pk,pkc->pc", bary[idx], colors[fv]))
            gs.append(form_factors(x, nx, pos, nrm, area))
            shapes.append(tuple(cam.resolution))
        return cls(pos=pos, nrm=nrm, area=area, color=col, g_pp=form_factors(pos, nrm, pos, nrm, area),
                   pixels=pixels, colors=cols, g=gs, shapes=shapes, tris=tri)

    def direct(self, lights, directional) -> np.ndarray:
        """float64 [Q, 3] the patches' direct light e (jaxshade units, shadowed) under point ``lights``
        (``jaxshade.PointLights``, inverse-square) and ``directional`` (``DirectionalLights`` or None)."""
        e = np.zeros((len(self.pos), 3))
        start = self.pos + 1e-4 * self.nrm
        if lights is not None and lights.num_lights:
            for p, inten in zip(np.asarray(lights.positions, np.float64), np.asarray(lights.intensities, np.float64)):
                d = p - self.pos
                r2 = np.sum(d * d, -1)
                cos = np.maximum(np.sum(_unit(d) * self.nrm, -1), 0.0)
                lit = cos > 0
                vis = np.zeros(len(cos), bool)
                vis[lit] = ~occluded(start[lit], np.broadcast_to(p, start[lit].shape), self.tris)
                e += (cos * vis / r2)[:, None] * inten
        if directional is not None:
            for w, inten in zip(np.asarray(directional.directions, np.float64),
                                np.asarray(directional.intensities, np.float64)):
                w = w / np.linalg.norm(w)
                cos = np.maximum(self.nrm @ w, 0.0)
                lit = cos > 0
                vis = np.zeros(len(cos), bool)
                far = start[lit] + 100.0 * w  # (a segment far past the scene for the ray test)
                vis[lit] = ~occluded(start[lit], far, self.tris)
                e += (cos * vis)[:, None] * inten
        return e

    def indirect(self, kd, lights, directional, *, bounces: int = 3) -> list[np.ndarray]:
        """float64 [M, N, 3] per view: the indirect radiance at the covered pixel centers (0 elsewhere) of a
        Lambertian scene of diffuse reflectance ``kd`` (scalar or RGB) times the vertex colors."""
        e = self.direct(lights, directional)
        rho = np.asarray(kd, np.float64) * self.color
        L = rho * e
        for _ in range(bounces - 1):
            L = rho * (e + self.g_pp @ L)
        out = []
        for idx, col, g, shape in zip(self.pixels, self.colors, self.g, self.shapes):
            img = np.zeros((shape[0] * shape[1], 3))
            img[idx] = np.asarray(kd, np.float64) * col * (g @ L)
            out.append(img.reshape(*shape, 3))
        return out


def corrected(tgt: T.Target, indirect: list) -> T.Target:
    """``tgt`` with ``indirect`` (float [M, N, 3] per view) taken out: from the linear values, and from the PNG's
    (decoded, corrected, encoded again: float sRGB values in [0, 1])."""
    lin = tgt.linear.astype(np.float64) - np.stack(indirect)
    srgb = js.color.srgb_to_linear_numpy(tgt.srgb[..., :3] / 255.0) - np.stack(indirect)
    srgb = js.color.linear_to_srgb_numpy(np.clip(srgb, 0.0, 1.0))
    return dataclasses.replace(tgt, linear=lin.astype(np.float32), srgb=srgb.astype(np.float32))


def accuracy(pb: P.PhotoProblem, b: Bounce, full: T.Target, direct: T.Target) -> dict:
    """The model at the true parameters against Mitsuba's indirect light (full - direct): the ratio of their
    sums over the covered object and plane pixels, and the RMS of what is left of Mitsuba's indirect light
    after the model's is taken out, over that of Mitsuba's (all covered pixels; 1: no better than no model)."""
    kd = pb.truth["kd_effective"]
    ours = np.stack(b.indirect(kd, pb.scene.lights, pb.scene.directional)).sum(-1)
    theirs = (full.linear.astype(np.float64) - direct.linear).sum(-1)
    covered = full.alpha >= R.MASK_ALPHA
    plane = np.stack(D.plane_masks(pb))
    ratio = lambda sel: float(ours[sel].sum() / theirs[sel].sum()) if sel.any() else None  # noqa: E731
    return {"object_ratio": ratio(covered & ~plane), "plane_ratio": ratio(covered & plane),
            "rms_left": float(np.sqrt(np.mean((theirs - ours)[covered] ** 2)) / np.sqrt(np.mean(theirs[covered] ** 2)))}


def corrected_fits(pb: P.PhotoProblem, b: Bounce, tgt: T.Target, *, source: str, iterations: int) -> list[dict]:
    """The benchmark's fit, then ``iterations`` fits of the corrected targets, each from the previous answer."""
    row, res = R.fit_result(pb, tgt, source=source)
    rows = [dict(row, iteration=0)]
    for k in range(iterations):
        t = time.perf_counter()
        directional = res.extra.get("directional")
        ind = b.indirect(np.asarray(res.material.kd), res.lights if pb.scene.lights.num_lights else None, directional)
        seconds = time.perf_counter() - t
        scene = R.start_scene(pb, "matching").replace(lights=res.lights if pb.scene.lights.num_lights
                                                      else pb.scene.lights, directional=directional,
                                                      material=res.material)
        row, res = R.fit_result(pb, corrected(tgt, ind), source=source, scene=scene, init="scene", starts=1, keep=1)
        rows.append(dict(row, iteration=k + 1, bounce_seconds=seconds))
    return rows


def markdown(rows, acc, meta) -> str:
    lines = ["# Photograph benchmark: a patch radiosity model of the bounce light (prototype, issue 24)", "",
             f"`python benchmarks/photo/bounce.py {meta['args']}` on {meta['machine']}.", "",
             f"Patches: a {PLANE_GRID} x {PLANE_GRID} grid on the plane, {OBJECT_PATCHES} samples of the object; "
             "3 bounces among them, no visibility between patches and samples (`bounce.py`'s docstring). "
             "Iteration 0: the benchmark's fit of the full-transport target; k: the fit of the target less the "
             "indirect light of iteration k - 1's answer, from that answer.", "",
             "Model at the true parameters against Mitsuba's indirect light (full minus direct only):", "",
             "| problem | model / Mitsuba, object | plane | RMS left / RMS of Mitsuba's | build s |",
             "|---|---|---|---|---|"]
    f = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
    for name, a in acc.items():
        lines.append(f"| {name} | {f(a['object_ratio'])} | {f(a['plane_ratio'])} | {a['rms_left']:.2f} | "
                     f"{a['build_seconds']:.1f} |")
    lines += ["", "| problem | input | iteration | worst light (deg) | worst distance | kd error | within goal | s |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        dist = "-" if r["max_distance_rel"] is None else f"{r['max_distance_rel']:.2%}"
        lines.append(f"| {r['problem']} | {r['source']} | {r['iteration']} | {r['max_direction_deg']:.2f} | {dist} | "
                     f"{r['kd_rel']:.2%} | {'yes' if r['within_goal'] else 'NO'} | {r['seconds']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", default="23,28,31,26", help="comma list of problem indices")
    ap.add_argument("--sources", default="exr,png")
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--accuracy-only", action="store_true", help="the model against Mitsuba only, no fits")
    ap.add_argument("--out", default=os.path.join(R.ROOT, "benchmarks", "results", "photo_bounce"))
    ap.add_argument("--append", action="store_true", help="keep the problems already in the .json (not refitted)")
    args = ap.parse_args(argv)
    pbs = P.photo_problems()
    pbs = [pbs[int(k)] for k in args.problems.split(",")]
    full = T.make_targets(pbs, quiet=True)
    direct = T.make_targets(pbs, out_dir=D.DIRECT_DIR, integrator=D.DIRECT_PATH, quiet=True)
    acc, rows = {}, []
    if args.append and os.path.exists(args.out + ".json"):
        with open(args.out + ".json") as f:
            old = json.load(f)
        acc, rows = old["accuracy"], old["rows"]
    for pb, ft, dt in zip(pbs, full, direct):
        if pb.name in acc:
            continue
        t = time.perf_counter()
        b = Bounce.build(pb)
        acc[pb.name] = dict(accuracy(pb, b, ft, dt), build_seconds=time.perf_counter() - t)
        print(pb.name, acc[pb.name], flush=True)
        if args.accuracy_only:
            continue
        for source in args.sources.split(","):
            for r in corrected_fits(pb, b, ft, source=source, iterations=args.iterations):
                rows.append(r)
                print(f"{pb.name} {source} iteration {r['iteration']}: worst light {r['max_direction_deg']:.3g} deg, "
                      f"distance {r['max_distance_rel'] or 0:.2%}, kd {r['kd_rel']:.2%}, {r['seconds']:.1f} s",
                      flush=True)
    meta = {"machine": R.machine_stamp(), "args": " ".join(argv if argv is not None else sys.argv[1:])}
    if not args.accuracy_only:
        with open(args.out + ".json", "w") as f:
            json.dump({"meta": meta, "accuracy": acc, "rows": rows}, f, indent=1)
        with open(args.out + ".md", "w") as f:
            f.write(markdown(rows, acc, meta))
    print(markdown(rows, acc, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

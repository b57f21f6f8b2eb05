"""Mitsuba 3 targets of the photograph benchmark: render (cached), cross-check the units, write the sample.

    python benchmarks/photo/targets.py render [--quick] [--spp 256] [--out benchmarks/results/photo_targets.md]
    python benchmarks/photo/targets.py crosscheck [--out benchmarks/results/photo_crosscheck.md]
    python benchmarks/photo/targets.py sample [--out notebooks/data/photo]

:func:`make_targets` writes each problem's spec (``problems.mitsuba_spec``) to ``benchmarks/.photo/`` (git-
ignored) under a name keyed by a hash of its content (and of ``render_mitsuba.py``), runs the renderer once,
in one subprocess of the Mitsuba venv (``benchmarks/.peers/mitsuba``, ``bash benchmarks/peers/setup.sh
mitsuba``; another python with ``MITSUBA_PYTHON``), for the specs not rendered yet, and loads the images.
:func:`crosscheck` compares Mitsuba's direct lighting of a Lambertian sphere with ``jaxshade.render`` under
each light kind (the units of ``problems.py``) and measures what shadows and interreflections add.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time

import imageio.v3 as iio
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path[:0] = [HERE, os.path.dirname(HERE), ROOT]  # problems.py, benchmarks/_common.py, the project
import problems as P  # noqa: E402

import jaxshade as js  # noqa: E402

RENDERER = os.path.join(HERE, "render_mitsuba.py")
MITSUBA_PYTHON = os.path.join(ROOT, "benchmarks", ".peers", "mitsuba", "bin", "python")
LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
DIRECT = {"type": "direct"}  # direct lighting only: one emitter and one BSDF sample per spp (MIS)


@dataclasses.dataclass(frozen=True, eq=False)
class Target:
    """A problem's Mitsuba images.

    Attributes:
      name: the problem's name; spec: path of its spec file.
      linear: float32 [V, M, N, 3] linear radiance, premultiplied by the coverage (0 where nothing is hit;
        over a background b: ``linear + (1 - alpha) b``).
      srgb: uint8 [V, M, N, 4] the 8-bit sRGB PNGs (un-premultiplied color, alpha).
      alpha: float32 [V, M, N] coverage (object and ground plane) in [0, 1].
      seconds: render seconds per view.
    """

    name: str
    spec: str
    linear: np.ndarray
    srgb: np.ndarray
    alpha: np.ndarray
    seconds: list


def _renderer_hash() -> str:
    with open(RENDERER, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def spec_key(spec: dict) -> str:
    """Hex digest of a spec's arrays, meta and the renderer's source: equal keys render equal images."""
    h = hashlib.sha256(_renderer_hash().encode())
    for k in sorted(spec):
        v = spec[k]
        h.update(k.encode())
        h.update(json.dumps(v, sort_keys=True).encode() if k == "meta" else
                 np.ascontiguousarray(v).tobytes() + str(v.dtype).encode() + str(v.shape).encode())
    return h.hexdigest()


def _with(spec: dict, **meta) -> dict:
    return dict(spec, meta=dict(spec["meta"], **{k: v for k, v in meta.items() if v is not None}))


def write_spec(spec: dict, name: str, out_dir: str) -> str:
    """Write ``spec`` as ``out_dir/NAME-KEY.npz`` (unless there) and return the path."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, f"{name}-{spec_key(spec)[:16]}.npz")
    if not os.path.exists(path):
        np.savez(path + ".tmp.npz", **P.spec_bytes(spec))
        os.replace(path + ".tmp.npz", path)
    return path


def mitsuba_python() -> str | None:
    """The Mitsuba venv's python (``MITSUBA_PYTHON`` overrides), or None when it is not installed."""
    python = os.environ.get("MITSUBA_PYTHON", MITSUBA_PYTHON)
    return python if os.path.exists(python) else None


def _renderer(args: list[str], **kw) -> subprocess.Popen:
    python = mitsuba_python()
    if python is None:
        raise FileNotFoundError("Mitsuba's python not found: run `bash benchmarks/peers/setup.sh mitsuba` (or set "
                                "MITSUBA_PYTHON)")
    env = dict(os.environ)
    env.setdefault("DRJIT_LIBLLVM_PATH", LLVM)
    return subprocess.Popen([python, RENDERER, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


def plastic_diffuse_scale(alphas=tuple(a for a, _ in P.PLASTIC_DIFFUSE_SCALE)) -> dict:
    """{alpha: [scale at 0, 30, 60, 75 degrees]} of Mitsuba's rough plastic diffuse lobe over a Lambertian
    one of the same reflectance (``render_mitsuba.plastic_diffuse_scale``)."""
    with _renderer(["--plastic-scale", ",".join(str(a) for a in alphas)]) as proc:
        text = proc.communicate()[0]
    if proc.returncode != 0:
        raise RuntimeError("render_mitsuba.py --plastic-scale failed:\n" + text[-3000:])
    return json.loads(text.strip().splitlines()[-1])


def run_renderer(paths: list[str], *, variant: str = "llvm_ad_rgb", quiet: bool = False) -> float:
    """Render the spec files not rendered yet in one Mitsuba subprocess (progress lines to stdout);
    returns its wall seconds (0 when all were cached)."""
    todo = [p for p in paths if not os.path.exists(os.path.join(os.path.splitext(p)[0], "done.json"))]
    if not todo:
        return 0.0
    t = time.perf_counter()
    lines = []
    with _renderer(["--variant", variant, *todo]) as proc:
        for line in proc.stdout:
            lines.append(line)
            if not quiet:
                print("  mitsuba " + line, end="", flush=True)
    if proc.returncode != 0:
        raise RuntimeError("render_mitsuba.py failed:\n" + "".join(lines[-30:]))
    return time.perf_counter() - t


def load_target(name: str, path: str) -> Target:
    out = os.path.splitext(path)[0]
    with open(os.path.join(out, "done.json")) as f:
        done = json.load(f)
    views = range(len(done["seconds"]))
    rgba = np.stack([np.load(os.path.join(out, f"view{k}.npy")) for k in views]).astype(np.float32)
    srgb = np.stack([iio.imread(os.path.join(out, f"view{k}.png")) for k in views]).astype(np.uint8)
    return Target(name=name, spec=path, linear=rgba[..., :3], srgb=srgb, alpha=rgba[..., 3], seconds=done["seconds"])


def make_targets(problems, *, out_dir: str = os.path.join(ROOT, "benchmarks", ".photo"), spp: int = 256,
                 integrator: dict | None = None, variant: str = "llvm_ad_rgb", quiet: bool = False) -> list[Target]:
    """Mitsuba targets of ``problems`` (:class:`problems.PhotoProblem` list), rendered once and cached.

    Args:
      spp: samples per pixel; integrator: Mitsuba integrator dict (default: the spec's, path max_depth 8).
      variant: "llvm_ad_rgb" or "scalar_rgb".
    Returns:
      one :class:`Target` per problem, in order.
    """
    paths = [write_spec(_with(p.spec, spp=int(spp), integrator=integrator), p.name, out_dir) for p in problems]
    run_renderer(paths, variant=variant, quiet=quiet)
    return [load_target(p.name, path) for p, path in zip(problems, paths)]


# ----------------------------------------------------------------------------- cross-checks
#: the cross-check's spheres: label -> (light kind, GGX alpha of a rough plastic or None for Lambertian, model of
#: the plastic: "phong" (Lambertian kd and the Phong approximation of the lobe) or "coated" (the matching model:
#: jaxshade.Coating with Material(specular="ggx"), kd the truth's effective diffuse reflectance))
SPHERES = {"point": ("point", None, None), "directional": ("directional", None, None),
           "constant environment": ("constant environment", None, None),
           "sky environment": ("sky environment", None, None),
           "point, rough plastic alpha 0.25 (Phong approximation)": ("point", 0.25, "phong"),
           "point, rough plastic alpha 0.25 (coating and GGX lobe)": ("point", 0.25, "coated"),
           "directional, rough plastic alpha 0.15 (coating and GGX lobe)": ("directional", 0.15, "coated"),
           "constant environment, rough plastic alpha 0.25 (coating and GGX lobe)":
               ("constant environment", 0.25, "coated"),
           "sky environment, rough plastic alpha 0.15 (coating and GGX lobe)": ("sky environment", 0.15, "coated")}


def _sphere_scene(kind: str, resolution, alpha: float | None = None, model: str | None = None) -> js.Scene:
    """An icosphere (radius 1, off the image center) with smooth colors under one light kind: Lambertian
    (``alpha`` None) or a rough plastic of GGX ``alpha``, modelled by the Phong approximation of its lobe
    (``model="phong"``, ``problems.phong_approximation``) or by the matching model (``"coated"``: the coating's
    angular factor and GGX lobe, kd 0.8 times ``problems.PLASTIC_DIFFUSE_SCALE``)."""
    rng = np.random.default_rng(7)
    verts, faces = P.make_mesh("icosphere", rng)
    verts = verts + np.array([0.25, -0.15, 0.0])  # off center: a flipped or shifted image would show
    colors = P._colors(verts, rng)
    cam = js.Camera.from_fov(eye=np.array([0.0, 0.0, 4.0], np.float32), target=np.zeros(3, np.float32),
                             up=np.array([0.0, 1.0, 0.0], np.float32), fov_y_degrees=40.0, resolution=resolution)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    if model == "coated":
        scale = float(np.interp(alpha, *np.transpose(P.PLASTIC_DIFFUSE_SCALE)))
        material = js.Material(ka=f32(0), kd=f32(0.8 * scale), ks=f32(1), n=f32(1), specular="ggx",
                               coating=js.Coating(ior=f32(P.PLASTIC_IOR), roughness=f32(alpha)))
    else:
        material = js.Material(ka=f32(0), kd=f32(0.8), **{k: f32(v) for k, v in zip(
            ("ks", "n"), P.phong_approximation(alpha))})
    kw = dict(mesh=js.Mesh(verts=f32(verts), faces=faces, colors=f32(colors)), camera=cam, material=material,
              ambient=f32(0), background=f32((0, 0, 0)))
    if kind == "point":
        kw["lights"] = js.PointLights(positions=f32([[2.5, 2.0, 2.5]]), intensities=f32([[9.0, 8.0, 7.0]]),
                                      attenuation="inverse_square")
    elif kind == "directional":
        kw["directional"] = js.DirectionalLights(directions=f32([[-1.0, 1.5, 1.2]]), intensities=f32([[0.9, 0.8, 1.0]]))
    elif kind == "constant environment":
        kw["environment"] = js.Environment.constant(f32([0.6, 0.7, 0.8]))
    elif kind == "sky environment":
        kw["environment"] = js.Environment(sh=f32(js.Environment.from_function(
            P._sky(np.array([0.8, 0.9, 1.3]), np.array([0.3, 0.2, 0.1]))).sh))
    return js.Scene(**kw)


def _stats(r: np.ndarray) -> dict:
    return {"median": float(np.median(r)), "p5": float(np.percentile(r, 5)), "p95": float(np.percentile(r, 95)),
            "pixels": int(r.size)}


def _centroid(w: np.ndarray) -> np.ndarray:
    i, j = np.indices(w.shape)
    return np.array([(w * i).sum(), (w * j).sum()]) / w.sum()


def _erode(mask: np.ndarray, r: int) -> np.ndarray:
    out = mask.copy()
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            out &= np.roll(np.roll(mask, di, 0), dj, 1)
    return out


def crosscheck(*, spp: int = 1024, resolution=(128, 128), out_dir: str = os.path.join(ROOT, "benchmarks", ".photo"),
               problem=None) -> dict:
    """Mitsuba / jaxshade on a Lambertian sphere under each light kind (Mitsuba's direct lighting, ``spp``
    samples) and, for ``problem`` (default: the quick set's torus over a plane), what shadows and
    interreflections add to jaxshade's unshadowed model.

    Returns a dict: per light kind the ratio statistics (median, 5th and 95th percentiles over interior lit
    pixels: 3 pixels inside the silhouette, brighter than 10% of the maximum), the coverage centroid offset
    (rows, columns) of Mitsuba's alpha from jaxshade's mask, and the problem's comparison.
    """
    kinds = tuple(SPHERES)
    scenes = {k: _sphere_scene(light, resolution, alpha, model) for k, (light, alpha, model) in SPHERES.items()}
    # Mitsuba's diffuse_reflectance is the truth's kd (0.8), the Lambertian or Phong-approximation scene's
    specs = {k: P.mitsuba_spec(s, [s.camera], surface="roughplastic" if alpha else "lambertian", alpha=alpha,
                               spp=spp, integrator=DIRECT)
             for k, (light, alpha, _) in SPHERES.items() for s in [_sphere_scene(light, resolution, alpha, "phong")]}
    problem = problem or P.photo_problems(quick=True)[0]
    paths = [write_spec(specs[k], f"check-{i}", out_dir) for i, k in enumerate(kinds)]
    paths += [write_spec(_with(problem.spec, spp=256), problem.name, out_dir),
              write_spec(_with(problem.spec, spp=256, integrator={"type": "path", "max_depth": 2}),
                         problem.name + "-direct", out_dir)]
    run_renderer(paths, quiet=True)
    out = {"spp": spp, "resolution": list(resolution), "spheres": {}, "plastic_diffuse_scale": plastic_diffuse_scale()}
    for k, path in zip(kinds, paths):
        t = load_target(k, path)
        frags = js.render_with_fragments(scenes[k], shader="phong")
        ours, mask = np.asarray(frags[0], np.float64), np.asarray(frags[1].mask)
        lum = ours.mean(-1)
        sel = _erode(mask, 3) & (lum > 0.1 * lum.max())
        ratio = t.linear[0][sel] / np.maximum(ours[sel], 1e-6)
        out["spheres"][k] = dict(_stats(ratio.ravel()), offset=(_centroid(t.alpha[0]) - _centroid(mask)).tolist(),
                                 seconds=t.seconds[0])
    path_t, direct_t = load_target(problem.name, paths[-2]), load_target(problem.name, paths[-1])
    ours = js.render_with_fragments(problem.scene, shader="phong")
    model, mask = np.asarray(ours[0], np.float64), np.asarray(ours[1].mask)
    sel = _erode(mask, 1) & (model.mean(-1) > 0.02)
    mi_path, mi_direct = path_t.linear[0].astype(np.float64), direct_t.linear[0].astype(np.float64)
    r_path = mi_path.mean(-1)[sel] / model.mean(-1)[sel]
    r_direct = mi_direct.mean(-1)[sel] / model.mean(-1)[sel]
    inter = (mi_path - mi_direct).mean(-1)[sel] / np.maximum(mi_path.mean(-1)[sel], 1e-6)
    out["problem"] = {"name": problem.name, "pixels": int(sel.sum()),
                      "direct_over_model": _stats(r_direct), "path_over_model": _stats(r_path),
                      "shadowed_fraction": float(np.mean(r_direct < 0.9)),
                      "interreflection_share": _stats(inter),
                      "rms_path_minus_model": float(np.sqrt(np.mean((mi_path - model)[sel] ** 2))),
                      "rms_direct_minus_model_unshadowed": float(np.sqrt(np.mean(
                          (mi_direct - model)[sel][r_direct >= 0.9] ** 2))),
                      "seconds": path_t.seconds + direct_t.seconds}
    return out


def crosscheck_markdown(c: dict) -> str:
    from _common import machine_stamp

    f = lambda s: f"{s['median']:.4f} | {s['p5']:.4f} | {s['p95']:.4f} | {s['pixels']}"  # noqa: E731
    lines = ["# Photograph benchmark: Mitsuba 3 versus jaxshade units and conventions", "",
             f"`python benchmarks/photo/targets.py crosscheck` on {machine_stamp()}.", "",
             f"Lambertian icosphere (kd 0.8, smooth vertex colors, off the image center), {c['resolution'][0]} x "
             f"{c['resolution'][1]}; Mitsuba 3.9.1 `llvm_ad_rgb`, integrator `direct`, {c['spp']} spp, box filter; "
             "jaxshade `render(..., shader=\"phong\")`, ka = ks = 0, ambient 0. Ratio Mitsuba / jaxshade per pixel "
             "and channel over interior lit pixels (3 pixels inside the silhouette, brighter than 10% of the "
             "maximum); offset: centroid of Mitsuba's alpha minus that of jaxshade's coverage mask, in pixels "
             "(rows, columns).", "",
             "| light | median | 5th pct | 95th pct | pixels x channels | offset (rows, cols) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for k, s in c["spheres"].items():
        lines.append(f"| {k} | {f(s)} | ({s['offset'][0]:+.3f}, {s['offset'][1]:+.3f}) |")
    lines += ["", "The first four rows check the units (`problems.py`'s docstring): within Monte Carlo noise of 1, no "
              "offset (the centroid differences are the hard mask's pixel-center sampling against the box filter's "
              "area coverage). The rough-plastic rows are no units check but a check of the plastic's model: with the "
              "Phong approximation (Lambertian kd plus a Phong lobe) the diffuse part is off by the factor the "
              "next table shows; the matching model (the coating's angular factor on kd_effective, the coating's "
              "GGX lobe for the point and directional highlights and its reflection of the environment, "
              "`jaxshade.ggx_reflection_transfer`) should stay within Monte Carlo noise of 1.",
              "", "## Rough plastic: the diffuse lobe's scale", "",
              "Mitsuba's `roughplastic` (GGX, IOR 1.5, nonlinear=False) diffuse lobe over a Lambertian lobe of the "
              "same `diffuse_reflectance`, lit along the normal, seen at 0, 30, 60 and 75 degrees (BSDF "
              "evaluations, `scalar_rgb`); `problems.PLASTIC_DIFFUSE_SCALE` holds the 0-degree column "
              "(`kd_effective` of the truth).", "", "| alpha | 0 | 30 | 60 | 75 |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {a} | " + " | ".join(f"{x:.4f}" for x in row) + " |" for a, row in c["plastic_diffuse_scale"].items()]
    p = c["problem"]
    lines += ["", f"## Shadows and interreflections: `{p['name']}`", "",
              "Mitsuba (256 spp) with the benchmark's integrator (`path`, max_depth 8) and with direct lighting only "
              "(`path`, max_depth 2), against jaxshade's unshadowed model of the same truth scene, over "
              f"{p['pixels']} covered pixels (1 pixel inside the coverage, model brighter than 0.02; channel mean).",
              "", "| ratio | median | 5th pct | 95th pct | pixels |", "| --- | --- | --- | --- | --- |",
              f"| direct / model | {f(p['direct_over_model'])} |", f"| path / model | {f(p['path_over_model'])} |",
              f"| (path - direct) / path: interreflections' share | {f(p['interreflection_share'])} |", "",
              f"Shadowed pixels (direct / model < 0.9): {100 * p['shadowed_fraction']:.1f}%. RMS of path - model: "
              f"{p['rms_path_minus_model']:.4f}; RMS of direct - model outside the shadows: "
              f"{p['rms_direct_minus_model_unshadowed']:.4f} (linear units)."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the tutorial sample
def sample_problem() -> P.PhotoProblem:
    """The tutorial sample's problem: the quick set's first (a torus over a ground plane, one point light with
    inverse-square falloff, shadows, one view), at 96 x 96."""
    mesh, lighting, surface, ground, views = P._QUICK[0]
    return P.make_photo_problem(0, mesh=mesh, lighting=lighting, surface=surface, ground=ground, views=views,
                                resolution=(96, 96))


def sample_scene(truth: dict) -> js.Scene:
    """The truth :class:`jaxshade.Scene` of a sample's ``truth.json`` (float32)."""
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    m, c, li = truth["mesh"], truth["camera"], truth["lights"]
    cam = js.Camera(eye=f32(c["eye"]), target=f32(c["target"]), up=f32(c["up"]), focal=f32(c["focal"]),
                    sensor=f32(c["sensor"]), resolution=tuple(c["resolution"]))
    return js.Scene(mesh=js.Mesh(verts=f32(m["verts"]), faces=np.asarray(m["faces"], np.int32),
                                 colors=f32(m["colors"])), camera=cam,
                    lights=js.PointLights(positions=f32(li["positions"]), intensities=f32(li["intensities"]),
                                          attenuation=li["attenuation"]),
                    material=js.Material(**{k: f32(v) for k, v in truth["material"].items()}),
                    ambient=f32(truth["ambient"]), background=f32(truth["background"]))


def write_sample(out: str, *, spp: int = 256) -> dict:
    """Write the committed sample (:func:`sample_problem`) to ``out``: ``target_linear.npy`` float32 [96, 96, 3]
    (premultiplied linear radiance), ``target.png`` (8-bit sRGB with alpha) and ``truth.json`` (mesh arrays,
    camera, lights, material: :func:`sample_scene` rebuilds the scene). Returns the truth dict."""
    prob = sample_problem()
    t = make_targets([prob], spp=spp)[0]
    os.makedirs(out, exist_ok=True)
    np.save(os.path.join(out, "target_linear.npy"), t.linear[0])
    iio.imwrite(os.path.join(out, "target.png"), t.srgb[0])
    s, cam = prob.scene, prob.cameras[0]
    arr = lambda x: np.round(np.asarray(x, np.float64), 6).tolist()  # noqa: E731
    truth = {"problem": prob.name, "seed": prob.seed, "surface": prob.surface, "ground_faces": prob.ground_faces,
             "mesh": {"verts": arr(s.mesh.verts), "faces": np.asarray(s.mesh.faces).tolist(),
                      "colors": arr(s.mesh.colors)},
             "camera": {"eye": arr(cam.eye), "target": arr(cam.target), "up": arr(cam.up), "focal": arr(cam.focal),
                        "sensor": arr(cam.sensor), "resolution": list(cam.resolution),
                        "fov_y_degrees": P.fov_y_degrees(cam)},
             "lights": {"positions": arr(s.lights.positions), "intensities": arr(s.lights.intensities),
                        "attenuation": "inverse_square"},
             "material": {k: arr(getattr(s.material, k)) for k in ("ka", "kd", "ks", "n")},
             "ambient": 0.0, "background": [0.0, 0.0, 0.0], "truth": prob.truth,
             "mitsuba": {k: v for k, v in prob.spec["meta"].items() if k != "cameras"}}
    with open(os.path.join(out, "truth.json"), "w") as f:
        json.dump(truth, f, separators=(",", ":"))
    return truth


def targets_markdown(problems, targets, *, wall: float, build: float, spp: int, variant: str) -> str:
    """The problem table with each target's render seconds (``targets.py render``'s report)."""
    from _common import machine_stamp

    views = sum(len(t.seconds) for t in targets)
    lines = ["# Photograph benchmark: the Mitsuba 3 targets", "",
             f"`python benchmarks/photo/targets.py render` on {machine_stamp()}.", "",
             f"{len(problems)} problems, {views} views at {problems[0].resolution[0]} x {problems[0].resolution[1]}, "
             f"Mitsuba 3.9.1 `{variant}`, `path` max_depth 8, {spp} spp: rendered in {wall:.1f} s (one subprocess; "
             f"{sum(sum(t.seconds) for t in targets):.1f} s of it in the renders), problems built in {build:.1f} s. "
             "kd: the truth's (rough plastic: nominal, then `kd_effective`); max: the largest linear value; "
             "coverage: mean alpha of the first view.", "",
             "| problem | triangles | views | shadows | kd | lights | max | coverage | seconds |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for p, t in zip(problems, targets):
        kd = f"{p.truth['kd']:.3f}" + (f" ({p.truth['kd_effective']:.3f})" if p.surface == "roughplastic" else "")
        lights = ", ".join(li["kind"] + (f" at {li['distance']:.2f}" if "distance" in li else "")
                           for li in p.truth["lights"])
        lines.append(f"| {p.name} | {p.scene.mesh.num_faces} | {len(p.cameras)} | {'yes' if p.shadows else 'no'} | "
                     f"{kd} | {lights} | {t.linear.max():.2f} | {t.alpha[0].mean():.2f} | "
                     f"{' + '.join(f'{x:.1f}' for x in t.seconds)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("render", "crosscheck", "sample"))
    ap.add_argument("--quick", action="store_true", help="render: the quick set")
    ap.add_argument("--spp", type=int, default=None)
    ap.add_argument("--variant", default="llvm_ad_rgb")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.what == "render":
        t = time.perf_counter()
        probs = P.photo_problems(quick=args.quick)
        print(f"{len(probs)} problems built in {time.perf_counter() - t:.1f} s", flush=True)
        build, t = time.perf_counter() - t, time.perf_counter()
        targets = make_targets(probs, spp=args.spp or 256, variant=args.variant)
        wall = time.perf_counter() - t
        views = sum(len(x.seconds) for x in targets)
        print(f"{len(targets)} targets ({views} views) ready in {wall:.1f} s; render seconds summed over views "
              f"{sum(sum(x.seconds) for x in targets):.1f}", flush=True)
        if args.out:
            with open(args.out, "w") as f:
                f.write(targets_markdown(probs, targets, wall=wall, build=build, spp=args.spp or 256,
                                         variant=args.variant))
    elif args.what == "crosscheck":
        c = crosscheck(spp=args.spp or 1024)
        md = crosscheck_markdown(c)
        print(md)
        out = args.out or os.path.join(ROOT, "benchmarks", "results", "photo_crosscheck.md")
        with open(out, "w") as f:
            f.write(md)
        with open(os.path.splitext(out)[0] + ".json", "w") as f:
            json.dump(c, f, indent=1)
    else:
        write_sample(args.out or os.path.join(ROOT, "notebooks", "data", "photo"), spp=args.spp or 256)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``jaxshade fit``: recover material and lights from images of a known scene.

Registered by ``jaxshade.cli`` through :func:`add_parser` (its extension
point); also runnable as ``python -m fitting.cli fit ...``. Imports no JAX at
import time: the handler imports the renderer when it runs.

Outputs in ``--out DIR``:

* ``params.json``: recovered material, lights and ambient, the loss, timings,
  and the report (value, standard error, 95% interval and identifiability of
  every free parameter; errors against the truth with ``--truth``);
* ``comparison.png``: one row per view: target | fit | difference (x ``--diff-gain``);
* ``mesh.obj`` and ``mesh.ply`` (geometry fits with free vertices or pose): the fitted mesh (vertices, faces
  and vertex colors, written by trimesh), in the scene's coordinates;
* ``progress.png``: the loss per step (Adam, then Gauss-Newton) and the
  parameters per step (their error against the truth with ``--truth``, else
  their distance to the final value, in tolerances).

Ctrl-C stops the fit; the best parameters so far are written and the exit
status is 130. The report's verdict (goodness of fit, of appearance and geometry fits alike) is printed
and written to ``params.json``; a "suspect" verdict (the residuals are not noise: the fit looks stuck,
or the model does not match the targets) exits with status 3 unless ``--accept-suspect``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from ._progress import add_progress_flag

__all__ = ["add_parser", "main", "run_fit", "SUSPECT_STATUS"]

#: Exit status of ``jaxshade fit`` when the verdict is suspect (without ``--accept-suspect``).
SUSPECT_STATUS = 3

_EPILOG = """\
scene:
  SCENE.npy            a classic assignment scene: mesh, camera, lights (their number and intensities),
                       ambient and background come from the file; its camera is used unless --eye is given
  SCENE.obj|.ply|...   a mesh file (vertex colors or texture used when present); give the camera
                       (--eye, --target, --up, --focal, --sensor) and --lights K

targets: one image per view (PNG, JPEG, ... read by imageio; 8- or 16-bit, RGB or RGBA), in the order of
  the --eye options; each image's size is the resolution of its view.
  (Write --eye=-1,2,3 with '=' when the first coordinate is negative.)

examples:
  jaxshade fit jaxshade/data/cat_h3.npy cat_target.png --out fit_cat --truth
  jaxshade fit bunny.obj front.png side.png --eye 0,0.2,0.6 --eye 0.6,0.2,0 --target 0,0.1,0 --lights 2
  jaxshade fit scene.npy photo.png --free ka,kd,ks,n,light_positions,light_intensities --steps 400
  jaxshade fit scene.npy photo.png --free kd,light_positions --fix ks=0.3 --fix n=20
"""


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keep the epilog's layout and show defaults, except for on/off flags (whose "default: True" of a
    ``--no-...`` flag reads as the opposite of what happens) and helps that state their default themselves."""

    def _get_help_string(self, action):
        flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
        if flag or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _types():
    from jaxshade.cli import parse_nonneg_rgb, parse_positive, parse_rgb, parse_sensor, parse_vector

    return parse_vector, parse_positive, parse_sensor, parse_rgb, parse_nonneg_rgb


def _parse_names(text: str) -> tuple[str, ...]:
    from fitting.geometry import GEOMETRY_NAMES
    from fitting.params import NAMES

    names = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [n for n in names if n not in NAMES + GEOMETRY_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: choose a comma list of {', '.join(NAMES + GEOMETRY_NAMES)}")
    return names


def _parse_fix(text: str):
    name, sep, val = text.partition("=")
    name = name.strip()
    try:
        vals = [float(v) for v in val.split(",")]
    except ValueError:
        vals = []
    if not sep or not name or not vals:
        raise argparse.ArgumentTypeError(f"{text!r} is not NAME=VALUE (VALUE a number or comma list)")
    return name, vals[0] if len(vals) == 1 else vals


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fit`` on the ``jaxshade`` subparsers (the jaxshade.cli extension contract)."""
    parse_vector, parse_positive, parse_sensor, parse_rgb, parse_nonneg_rgb = _types()
    p = subparsers.add_parser(
        "fit", help="recover material and light positions from target images of a known scene",
        description="Fit the Phong material (ka, kd, ks, n) and point-light positions (optionally intensities\n"
                    "and ambient) to target images of a scene whose geometry and cameras are known.\n"
                    "Loss: mean squared error over all pixels of all views. Multi-start Adam, then Gauss-Newton;\n"
                    "the report gives standard errors, 95% intervals and which parameters the images determine.",
        epilog=_EPILOG, formatter_class=_Formatter)
    p.add_argument("scene", metavar="SCENE", help="classic .npy scene or mesh file (see below)")
    p.add_argument("targets", nargs="+", metavar="TARGET", help="target image(s), one per view")
    p.add_argument("--out", "-o", default="fit_out", metavar="DIR", help="output directory (created)")
    g = p.add_argument_group("cameras (one --eye per target; the other options are shared)")
    g.add_argument("--eye", action="append", type=parse_vector, metavar="X,Y,Z", help="camera position, per view")
    g.add_argument("--target", type=parse_vector, metavar="X,Y,Z", help="point looked at (mesh default: its center)")
    g.add_argument("--up", type=parse_vector, metavar="X,Y,Z", help="world up (default 0,1,0)")
    g.add_argument("--focal", type=parse_positive, metavar="F", help="focal length (sensor units)")
    g.add_argument("--sensor", type=parse_sensor, metavar="H,W", help="image plane size (sensor units)")
    g = p.add_argument_group("model")
    g.add_argument("--lights", type=int, metavar="K", help="number of point lights (mesh files; default 1)")
    g.add_argument("--intensity", type=parse_nonneg_rgb, metavar="I|R,G,B",
                   help="light intensity of every light (mesh files; default 1)")
    g.add_argument("--ambient", type=parse_nonneg_rgb, metavar="I|R,G,B", help="ambient intensity (mesh default 0.2)")
    g.add_argument("--falloff", choices=("none", "inverse_square"), default="none",
                   help="the point lights' falloff with distance: 'inverse_square' for physically based renderers' "
                        "and real lights, 'none' for the classic model (held fixed by the fit; --intensity is then "
                        "the intensity at unit distance)")
    g.add_argument("--background", type=parse_rgb, metavar="V|R,G,B", help="background color (mesh default 1,1,1)")
    g.add_argument("--shader", choices=("phong", "gouraud", "flat", "texture"), default=None,
                   help="default: texture if the scene has a texture, else phong")
    g.add_argument("--terms", default="combined", metavar="TERMS", help="light terms (as jaxshade render)")
    g.add_argument("--encoding", choices=("auto", "linear", "srgb"), default="auto",
                   help="the targets' color encoding: 'srgb' for photographs and 8-bit images from cameras, "
                        "physically based renderers and jaxshade render (the model is shaded in linear radiance "
                        "and sRGB-encoded before it is compared); 'linear' for images whose values are linear "
                        "radiance; 'auto' (default): 8/16-bit files (PNG, JPEG) are srgb, float files (.npy, "
                        "EXR) linear. A target's alpha channel is its mask: only pixels with alpha > 0.5 are "
                        "compared")
    g.add_argument("--weighting", choices=("noise", "uniform"), default="noise",
                   help="how sRGB targets' pixels are weighted: 'noise' (default), by the inverse of each pixel's "
                        "noise (the 8-bit rounding plus a radiance noise estimated from the targets, stretched by "
                        "the encoding in the dark); 'uniform': every pixel alike. Linear targets: alike")
    g = p.add_argument_group("what to fit")
    g.add_argument("--free", type=_parse_names, default=None, metavar="NAMES",
                   help="comma list of ka,kd,ks,n,light_positions,light_intensities,ambient "
                        "(default ka,kd,ks,n,light_positions) and of the geometry names camera (a pose "
                        "correction per view), pose (the object's rotation and translation), vertices "
                        "(per-vertex offsets): these start from the given scene and cameras")
    g.add_argument("--regularizer", choices=("laplacian", "cotangent", "edge"), default="laplacian",
                   help="shape regularizer of free vertices")
    g.add_argument("--regularizer-weight", type=float, default=1.0, help="weight of the shape regularizer")
    g.add_argument("--normal-weight", type=float, default=0.0,
                   help="free vertices: weight of the fitted mesh's normal consistency (PyTorch3D's, "
                        "fitting.shape.normal_consistency)")
    g.add_argument("--large-steps", type=float, default=None, metavar="LAMBDA",
                   help="free vertices: lambda of the smooth parametrization u = (I + lambda L) x that Adam moves "
                        "(Nicolet et al.'s Large Steps; fitting.shape.smooth_parametrization); default 10 on meshes "
                        "of at most 4096 vertices; 0: per-vertex steps")
    g.add_argument("--points", metavar="FILE", default=None,
                   help="free vertices: target points, a .npy array [P, 3] or a mesh file (its vertices), in scene "
                        "units: adds their Chamfer distance to the fitted surface (fitting.shape)")
    g.add_argument("--chamfer-weight", type=float, default=1.0, help="weight of the Chamfer term of --points")
    g.add_argument("--no-light-search", dest="light_search", action="store_false",
                   help="geometry fits with free light positions: one local fit of everything from the given "
                        "lights, instead of fitting the geometry, then searching the lights, then both")
    g.add_argument("--fix", type=_parse_fix, action="append", default=[], metavar="NAME=VALUE",
                   help="hold a parameter at a value (repeat); e.g. --fix ks=0.3 --fix kd=0.8,0.7,0.6")
    g.add_argument("--rgb", type=_parse_names, default=None, metavar="NAMES",
                   help="coefficients fitted per channel, e.g. kd or ka,kd")
    g.add_argument("--truth", action="store_true",
                   help="report errors against the scene file's own material and lights (synthetic targets)")
    g = p.add_argument_group("optimizer")
    g.add_argument("--steps", type=int, default=200, help="Adam steps")
    g.add_argument("--starts", type=int, default=32, help="multi-start: number of light-position starts")
    g.add_argument("--keep", type=int, default=4, help="starts kept after the exploration fifth of the steps")
    g.add_argument("--refine", type=int, default=30, help="Gauss-Newton iterations after Adam")
    g.add_argument("--lr", type=float, default=0.05, help="Adam peak learning rate (unconstrained units)")
    g.add_argument("--seed", type=int, default=0, help="seed of the random starts (geometry: of the restarts' moves)")
    add_progress_flag(g)
    g.add_argument("--diff-gain", type=float, default=4.0, help="gain of the difference image")
    g = p.add_argument_group("verdict (goodness of fit)")
    g.add_argument("--noise", type=float, default=None, metavar="SIGMA",
                   help="noise standard deviation of the targets, if known (default: estimated from the targets)")
    g.add_argument("--accept-suspect", action="store_true",
                   help="exit 0 even when the verdict is 'suspect' (the fit looks stuck; default: exit status 3)")
    p.set_defaults(func=handler)
    return p


def _read_image(path):
    """(image float64 [M, N, 3] or [M, N, 4] with alpha, in [0, 1], the dtype its file holds: integer for 8- and
    16-bit files (PNG, JPEG, ...), float for .npy, EXR, HDR; :func:`fitting.objective.target_encoding` makes an
    encoding of it)."""
    import imageio.v3 as iio
    import numpy as np

    from jaxshade import SceneError

    if not os.path.isfile(path):
        raise SceneError(f"target image not found: {path}")
    try:
        img = np.load(path) if path.lower().endswith(".npy") else np.asarray(iio.imread(path))
    except Exception as e:
        hint = (" (EXR and HDR need an imageio plugin that reads them; a linear float image can be given as .npy)"
                if path.lower().endswith((".exr", ".hdr")) else "")
        raise SceneError(f"could not read target image {path}: {type(e).__name__}: {e}{hint}") from None
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, -1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4):
        raise SceneError(f"target image {path} must be RGB or RGBA, got shape {img.shape}")
    if img.dtype.kind in "ui":
        return img.astype(np.float64) / np.iinfo(img.dtype).max, img.dtype
    if img.dtype.kind != "f":
        raise SceneError(f"target image {path} has dtype {img.dtype}: give 8/16-bit images or float arrays")
    return img.astype(np.float64), img.dtype


def build_problem(args):
    """(scene, cameras, targets) from the command-line arguments."""
    import dataclasses

    import numpy as np

    import jaxshade as js
    from fitting.objective import target_encoding
    from jaxshade import SceneError

    read = [_read_image(t) for t in args.targets]
    imgs = [img for img, _ in read]
    args.encoding = target_encoding(imgs, args.encoding, dtypes=[dtype for _, dtype in read])
    eyes = args.eye or []
    if eyes and len(eyes) != len(imgs):
        raise SceneError(f"{len(imgs)} target(s) but {len(eyes)} --eye option(s): give one --eye per target")
    M, N = imgs[0].shape[:2]
    path = args.scene
    if not os.path.isfile(path):
        raise SceneError(f"scene file not found: {path}")
    if path.lower().endswith(".npy"):
        scene = js.load_classic_npy(path, resolution=(M, N))
        dt = np.asarray(scene.mesh.verts).dtype.type
        if args.lights is not None and args.lights != scene.lights.num_lights:
            raise SceneError(f"{path} has {scene.lights.num_lights} lights; --lights applies to mesh files")
        base = scene.camera
        if len(imgs) > 1 and not eyes:
            raise SceneError("several targets need one --eye per target (the .npy holds one camera)")
        if args.intensity is not None:
            scene = scene.replace(lights=js.PointLights(
                positions=scene.lights.positions,
                intensities=np.broadcast_to(np.asarray(args.intensity, dt), (scene.lights.num_lights, 3)).copy()))
    else:
        from jaxshade.demo import frame_camera

        mesh = js.load_mesh(path)
        dt = np.asarray(mesh.verts).dtype.type
        if len(imgs) > 1 and not eyes:
            raise SceneError("several targets need one --eye per target")
        base = frame_camera(np.asarray(mesh.verts), (M, N), eye=eyes[0] if eyes else None, target=args.target,
                            up=args.up, focal=args.focal, sensor=args.sensor, dtype=dt)
        K = 1 if args.lights is None else int(args.lights)
        if K < 1:
            raise SceneError(f"--lights must be >= 1, got {K}")
        inten = np.broadcast_to(np.asarray(args.intensity if args.intensity is not None else (1.0,), dt), (K, 3))
        lights = js.PointLights(positions=np.broadcast_to(np.asarray(base.eye, dt), (K, 3)).copy(),
                                intensities=inten.copy())
        scene = js.Scene(mesh=mesh, camera=base, lights=lights, material=js.Material(), ambient=dt(0.2),
                         background=np.ones(3, dt))
    if args.ambient is not None:
        scene = scene.replace(ambient=np.asarray(args.ambient, dt))
    if args.falloff != "none":
        scene = scene.replace(lights=js.PointLights(positions=scene.lights.positions,
                                                    intensities=scene.lights.intensities, attenuation=args.falloff))
    if args.background is not None:
        scene = scene.replace(background=np.broadcast_to(np.asarray(args.background, dt), (3,)).copy())
    changes = {k: np.asarray(v, dt) for k, v in (("target", args.target), ("up", args.up)) if v is not None}
    if args.focal is not None:
        changes["focal"] = dt(args.focal)
    if args.sensor is not None:
        changes["sensor"] = np.asarray(args.sensor, dt)
    cams = []
    for v, img in enumerate(imgs):
        c = dict(changes, resolution=tuple(img.shape[:2]))
        if eyes:
            c["eye"] = np.asarray(eyes[v], dt)
        cams.append(dataclasses.replace(base, **c))
    scene = scene.replace(camera=cams[0])
    js.validate_scene(scene)
    return scene, cams, imgs


def _save_comparison(path, targets, fitted, gain):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    V = len(targets)
    fig, axes = plt.subplots(V, 3, figsize=(9, 3 * V + 0.4), squeeze=False)
    for v in range(V):
        t, f = np.clip(targets[v][..., :3], 0, 1), np.clip(fitted[v], 0, 1)
        d = np.clip(np.abs(f - t) * gain, 0, 1)
        for k, (img, title) in enumerate(((t, "target"), (f, "fit"), (d, f"|fit - target| x {gain:g}"))):
            ax = axes[v, k]
            ax.imshow(img, interpolation="nearest")
            ax.set_title(f"view {v}: {title}" if V > 1 else title, fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _save_progress(path, result, report):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from fitting.report import DEFAULT_TOLERANCES

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    h = np.asarray(result.history)
    steps = len(result.history_starts)
    a.semilogy(np.arange(min(steps, len(h))), h[:steps], label="Adam (kept start)")
    for s in range(result.history_starts.shape[1]):
        a.semilogy(result.history_starts[:, s], color="0.8", lw=0.5, zorder=0)
    if len(h) > steps:
        a.semilogy(np.arange(steps, len(h)), h[steps:], "o-", ms=3, label="Gauss-Newton")
    a.set_xlabel("step")
    a.set_ylabel("image MSE")
    a.set_title("loss (grey: all starts)")
    a.legend()
    ph = np.asarray(result.param_history)
    final = ph[-1] if len(ph) else None
    has_truth = report is not None and report.has_truth
    groups = {}
    for i, (name, j, _c) in enumerate(result.spec.owners() if len(ph) else ()):  # (no steps: nothing to draw)
        groups.setdefault(name if j is None else f"{name}[{j}]", []).append(i)
    for gname, idx in groups.items():
        name = gname.split("[")[0]
        if has_truth:
            ests = [report.estimates[i] for i in idx]
            truth = np.asarray([e.truth for e in ests])
            if name == "light_positions":
                err = np.linalg.norm(ph[:, idx] - truth, axis=1) / np.linalg.norm(truth - report.center)
            else:
                err = np.max(np.abs(ph[:, idx] - truth) / np.maximum(np.abs(truth), 1e-12), axis=1)
            b.semilogy(np.maximum(err, 1e-12), label=gname)
        else:
            scale = np.maximum(np.abs(final[idx]), 1e-3) * DEFAULT_TOLERANCES[name]
            b.semilogy(np.maximum(np.max(np.abs(ph[:, idx] - final[idx]) / scale, axis=1), 1e-12), label=gname)
    b.axvline(steps - 0.5, color="0.6", ls=":")
    b.set_xlabel("step")
    b.set_ylabel("relative error vs truth" if has_truth else "distance to final value (tolerances)")
    b.set_title("parameters" + (" (error against the truth)" if has_truth else ""))
    if groups:
        b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _jsonable(x):
    import numpy as np

    a = np.asarray(x, np.float64)
    return float(a) if a.ndim == 0 else a.tolist()


def run_fit(args) -> int:
    """Run ``jaxshade fit`` (the handler's work). Returns the exit status."""

    import fitting
    from fitting.params import DEFAULT_FREE

    t0 = time.perf_counter()
    scene, cams, imgs = build_problem(args)
    shader = args.shader or ("texture" if scene.mesh.textured else "phong")
    from jaxshade.cli import parse_terms_option

    try:
        terms = parse_terms_option(args.terms)
    except argparse.ArgumentTypeError as e:
        from jaxshade import OptionError

        raise OptionError(str(e)) from None
    truth = None
    if args.truth:
        if not args.scene.lower().endswith(".npy"):
            from jaxshade import OptionError

            raise OptionError("--truth compares with the material and lights stored in a .npy scene; "
                              f"{args.scene} is a mesh file")
        truth = scene
    free = args.free or DEFAULT_FREE
    fixed = {}
    for name, val in args.fix:
        fixed[name] = val
    os.makedirs(args.out, exist_ok=True)
    if fitting.geometry.wants_geometry(free):
        return _run_geometry(args, scene, cams, imgs, free, fixed, shader, terms, t0)
    if args.points is not None or args.normal_weight or args.large_steps is not None:
        from jaxshade import OptionError

        raise OptionError("--points, --normal-weight and --large-steps are shape options: they need --free vertices")
    res = fitting.fit(scene, imgs, cameras=cams, free=free, fixed=fixed, rgb=args.rgb, steps=args.steps,
                      starts=args.starts, keep=args.keep, refine=args.refine, lr=args.lr, seed=args.seed,
                      shader=shader, terms=terms, truth=truth, progress=args.progress, noise=args.noise,
                      encoding=args.encoding, weighting=args.weighting)
    rep = res.report
    out = {
        "scene": os.path.abspath(args.scene), "targets": [os.path.abspath(t) for t in args.targets],
        "free": list(res.spec.free), "fixed": {k: _jsonable(v) for k, v in fixed.items()}, "encoding": args.encoding,
        "weighting": args.weighting, "falloff": args.falloff,
        "material": {k: _jsonable(getattr(res.material, k)) for k in ("ka", "kd", "ks", "n")},
        "lights": {"positions": _jsonable(res.lights.positions), "intensities": _jsonable(res.lights.intensities)},
        "ambient": _jsonable(res.ambient), "loss": res.loss, "seconds": res.seconds, "timings": res.timings,
        "steps": len(res.history_starts), "starts": len(res.start_losses), "gauss_newton_iterations": res.iterations,
        "interrupted": res.interrupted, "report": rep.to_dict() if rep is not None else None,
    }
    with open(os.path.join(args.out, "params.json"), "w") as f:
        json.dump(out, f, indent=2)
    fitted = res.images()
    _save_comparison(os.path.join(args.out, "comparison.png"), imgs, fitted, args.diff_gain)
    _save_progress(os.path.join(args.out, "progress.png"), res, rep)
    print(res.summary())
    print(f"wrote {os.path.join(args.out, 'params.json')}, comparison.png, progress.png "
          f"({time.perf_counter() - t0:.1f} s in all)")
    return _exit_status(args, res.interrupted, rep)


def _exit_status(args, interrupted: bool, rep) -> int:
    """130 after an interrupt; :data:`SUSPECT_STATUS` for a suspect verdict without ``--accept-suspect``; else 0."""
    if interrupted:
        print("jaxshade fit: interrupted: wrote the best parameters found so far", file=sys.stderr)
        return 130
    verdict = rep.verdict if rep is not None else None
    if verdict is not None and not verdict.converged:
        if args.accept_suspect:
            print("jaxshade fit: the verdict is SUSPECT (accepted with --accept-suspect)", file=sys.stderr)
            return 0
        print("jaxshade fit: the verdict is SUSPECT: the fit looks stuck or the model does not match the targets "
              "(see the reasons above); no parameter is reported identifiable. Try what the reasons suggest, more "
              "--starts or --steps, or pass --accept-suspect to accept it", file=sys.stderr)
        return SUSPECT_STATUS
    return 0


def _run_geometry(args, scene, cams, imgs, free, fixed, shader, terms, t0) -> int:
    """``jaxshade fit --free ...camera|pose|vertices``: params.json (cameras, pose, appearance, report),
    comparison.png and, with free vertices or pose, the fitted mesh (mesh.obj and mesh.ply: vertices, faces,
    colors)."""
    import fitting

    res = fitting.fit(scene, imgs, cameras=cams, free=free, fixed=fixed, rgb=args.rgb, steps=args.steps,
                      refine=args.refine, shader=shader, terms=terms, regularizer=args.regularizer,
                      regularizer_weight=args.regularizer_weight, seed=args.seed, light_search=args.light_search,
                      noise=args.noise, encoding=args.encoding, normal_weight=args.normal_weight,
                      points=_read_points(args.points), chamfer_weight=args.chamfer_weight,
                      large_steps=args.large_steps)
    out = {
        "scene": os.path.abspath(args.scene), "targets": [os.path.abspath(t) for t in args.targets],
        "free": list(free), "fixed": {k: _jsonable(v) for k, v in fixed.items()}, "falloff": args.falloff,
        "cameras": [{k: _jsonable(getattr(c, k)) for k in ("eye", "target", "up")} for c in res.cameras],
        "pose": _jsonable(res.physical["pose"]) if "pose" in res.physical else None,
        "material": {k: _jsonable(getattr(res.material, k)) for k in ("ka", "kd", "ks", "n")},
        "lights": {"positions": _jsonable(res.lights.positions), "intensities": _jsonable(res.lights.intensities)},
        "ambient": _jsonable(res.ambient), "loss": res.loss, "seconds": res.seconds, "timings": res.timings,
        "history": _jsonable(res.history), "restarts": res.restarts, "interrupted": res.interrupted,
        "search": res.search, "report": res.report.to_dict() if res.report is not None else None,
    }
    written = ["comparison.png"]
    if "vertices" in free or "pose" in free:  # the fitted surface, in the scene's coordinates
        import jaxshade as js

        out["mesh"] = js.save_mesh(res.scene.mesh, os.path.join(args.out, "mesh.ply"))
        out["mesh_obj"] = js.save_mesh(res.scene.mesh, os.path.join(args.out, "mesh.obj"))
        written += ["mesh.ply", "mesh.obj"]
    with open(os.path.join(args.out, "params.json"), "w") as f:
        json.dump(out, f, indent=2)
    fitted = res.images(shader=shader, terms=terms, encoding=args.encoding)
    _save_comparison(os.path.join(args.out, "comparison.png"), imgs, fitted, args.diff_gain)
    print(res.summary())
    print(f"wrote {os.path.join(args.out, 'params.json')}, {', '.join(written)} "
          f"({time.perf_counter() - t0:.1f} s in all)")
    return _exit_status(args, res.interrupted, res.report)


def _read_points(path):
    """``--points FILE``: float [P, 3] from a .npy array or a mesh file's vertices (None without the option);
    SceneError for a file that is neither."""
    if path is None:
        return None
    import numpy as np

    from jaxshade import SceneError, load_mesh

    if path.lower().endswith(".npy"):
        try:
            return np.load(path)
        except (OSError, ValueError) as e:
            raise SceneError(f"cannot read --points {path!r}: {e}") from None
    return np.asarray(load_mesh(path).verts)


def handler(args) -> int:
    return run_fit(args)


def main(argv=None) -> int:
    """``python -m fitting.cli ...``: the ``jaxshade`` command line (which registers ``fit`` from here)."""
    from jaxshade.cli import main as jaxshade_main

    return jaxshade_main(sys.argv[1:] if argv is None else list(argv))


if __name__ == "__main__":
    sys.exit(main())

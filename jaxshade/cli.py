"""The ``jaxshade`` command line: ``jaxshade render`` and ``jaxshade demo``.

Entry point: :func:`main` (``pyproject.toml``: ``jaxshade = "jaxshade.cli:main"``).
``main(argv)`` parses ``argv`` (default ``sys.argv[1:]``), runs the chosen
subcommand and returns its exit status (0 ok, 2 bad input: a missing file, a
malformed option value, an invalid scene). User errors are printed as one line
``jaxshade <command>: error: <what is wrong>`` without a traceback; set the
environment variable ``JAXSHADE_DEBUG=1`` to get the traceback instead.

Extension point (``fit``, ``fit-batch``, ...)
---------------------------------------------
Other packages add subcommands without editing this file. For each module
named in :data:`EXTENSION_MODULES` (``"fitting.cli"``) that can be imported,
``main`` calls its function ``add_parser(subparsers)`` while building the
parser. The contract:

* ``subparsers`` is the :mod:`argparse` subparsers action of the ``jaxshade``
  parser; register each subcommand with ``p = subparsers.add_parser(name,
  help=..., description=..., epilog=...)`` (several names are fine, e.g.
  ``fit`` and ``fit-batch``). ``p`` inherits this module's parser class, so
  its usage errors also print one line and exit 2.
* Give each subcommand a handler with ``p.set_defaults(func=handler)``;
  ``handler(args: argparse.Namespace) -> int | None`` runs the command and
  returns its exit status (``None`` means 0).
* User errors inside a handler: raise :class:`UsageError` (or
  ``jaxshade.SceneError`` / ``jaxshade.OptionError``, or an ``OSError`` for
  files); ``main`` prints the message on one line and returns 2.
* Keep the module cheap to import: import jax, optax, ... inside the handler.
  ``jaxshade --help`` imports every extension module.

A module that is absent is skipped silently; one that fails to import, or has
no ``add_parser``, is skipped with a one-line warning on stderr so that
``render`` and ``demo`` keep working.

This module imports no JAX at import time (the subcommands import the
renderer when they run).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

__all__ = ["main", "build_parser", "UsageError", "EXTENSION_MODULES", "parse_resolution", "parse_vector",
           "parse_light", "parse_terms_option"]

PROG = "jaxshade"
#: Modules whose ``add_parser(subparsers)`` registers extra subcommands (see module docstring).
EXTENSION_MODULES = ("fitting.cli", "fitting.batch_cli")

SHADERS = ("flat", "gouraud", "phong", "texture")
TERMS = ("ambient", "diffuse", "specular")
_TERM_ALIASES = {"diffusion": "diffuse"}  # the classic assignment's 'Diffusion'
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class UsageError(Exception):
    """A user error: printed as one line by :func:`main`, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (and exit 2)."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keep the description's and epilog's layout (examples); defaults are written in each help."""


# ----------------------------------------------------------------------------- option value parsers
def _floats(text: str, what: str) -> list[float]:
    try:
        vals = [float(t) for t in text.replace(" ", "").split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
    if not all(v == v and abs(v) != float("inf") for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: values must be finite numbers")
    return vals


def parse_vector(text: str) -> tuple[float, float, float]:
    """``"X,Y,Z"`` -> a 3-tuple of floats."""
    vals = _floats(text, "X,Y,Z (three comma-separated numbers)")
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y,Z (three comma-separated numbers)")
    return tuple(vals)


def parse_rgb(text: str) -> tuple[float, ...]:
    """``"V"`` (grey) or ``"R,G,B"`` -> a tuple of 1 or 3 floats."""
    vals = _floats(text, "a number or R,G,B")
    if len(vals) not in (1, 3):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number or R,G,B (one or three comma-separated numbers)")
    return tuple(vals)


def parse_nonneg_rgb(text: str) -> tuple[float, ...]:
    vals = parse_rgb(text)
    if min(vals) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: values must be >= 0")
    return vals


def parse_light(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``"X,Y,Z"`` or ``"X,Y,Z:R,G,B"`` or ``"X,Y,Z:V"`` -> (position, RGB intensity); default intensity 1."""
    pos_text, sep, int_text = text.partition(":")
    form = "X,Y,Z[:R,G,B] (a position, optionally ':' and an intensity: one number or R,G,B)"
    try:
        pos = parse_vector(pos_text)
        inten = parse_nonneg_rgb(int_text) if sep else (1.0,)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {form}") from None
    if len(inten) == 1:
        inten = inten * 3
    return pos, tuple(inten)


def parse_resolution(text: str) -> tuple[int, int]:
    """``"MxN"`` (rows x columns, i.e. height x width) or ``"N"`` (square) -> (M, N)."""
    parts = text.lower().replace("*", "x").split("x")
    try:
        vals = [int(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not MxN (height x width in pixels, e.g. 480x640) or N")
    return vals[0], vals[1]


def parse_sensor(text: str) -> tuple[float, float]:
    """``"H,W"`` or ``"S"`` (square) -> (H, W), positive."""
    vals = _floats(text, "H,W (sensor height and width)")
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or min(vals) <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not H,W (two positive numbers: sensor height and width)")
    return vals[0], vals[1]


def parse_positive(text: str) -> float:
    vals = _floats(text, "a number")
    if len(vals) != 1 or vals[0] <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return vals[0]


def parse_terms_option(text: str):
    """``"combined"``, a term name or a comma list of them (``"diffuse,specular"``) -> the ``terms`` argument."""
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    names = [_TERM_ALIASES.get(t, t) for t in names]
    if names == ["combined"]:
        return "combined"
    bad = [t for t in names if t not in TERMS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"{text!r}: choose 'combined' or a comma list of {', '.join(TERMS)} (e.g. diffuse,specular)")
    return tuple(t for t in TERMS if t in names)


def _terms_label(terms) -> str:
    return terms if isinstance(terms, str) else "+".join(terms)


# ----------------------------------------------------------------------------- parser
_RENDER_EPILOG = """\
input:
  no INPUT            the built-in default scene (a textured, vertex-colored sphere on a slab)
  model.obj|.ply|.glb|.gltf|.off|.stl
                      a mesh file (uvs and texture are used when the file has them);
                      camera, lights and material get sensible defaults that frame the object
  scene.npy           a classic assignment scene dict (camera, lights and material from the file)

conventions:
  world is right-handed; the camera looks from --eye at --target with --up pointing up in
  the image. --resolution is MxN = height x width in pixels; --sensor H,W and --focal are in
  the same (arbitrary) units: the vertical field of view is 2*atan(H / (2*focal)).
  Lighting: color * (ka*ambient + kd*sum_j I_j max(N.L_j, 0)) + ks*sum_j I_j max(R_j.V, 0)^n.

examples:
  jaxshade render                                    # default scene -> render.png
  jaxshade render bunny.obj --out bunny.png          # frame a mesh with default lights
  jaxshade render bunny.obj --shader gouraud --terms diffuse,specular --resolution 480x640
  jaxshade render model.glb --shader texture --background 0,0,0
  jaxshade render scene.npy --texture cat_diff.png --shader texture --resolution 256
  jaxshade render scene.npy --light 0,5,10 --light -5,0,3:1,0,0   # replace the lights
  jaxshade render bunny.obj --eye 0,0.2,0.5 --target 0,0.1,0 --focal 35 --ks 0 --kd 0.9
"""

_DEMO_EPILOG = """\
what it writes (DIR = --out):
  DIR/<scene>/<shader>_<terms>_<lights>.png   e.g. DIR/cat_h3/phong_specular_light2.png
      shader in gouraud, phong; terms in combined, ambient, diffuse, specular;
      lights: all, light1, light2, ... (each light alone); plus texture_combined_all.png
  DIR/<scene>_contact_sheet.png               all images of a scene in one labelled grid
  DIR/report.md, DIR/report.json              images, triangles, sizes, compile and warm times
  <scene> is "default" for the built-in scene and the file name (or --name) for --npy.

examples:
  jaxshade demo --out out/demo                                   # built-in scene only
  jaxshade demo --out out/demo --npy jaxshade/data/cat_h3.npy    # also the cat (what `make demo` runs)
  jaxshade demo --out /tmp/small --resolution 128                # quicker, 128 x 128 images
"""


def build_parser() -> argparse.ArgumentParser:
    """The full ``jaxshade`` parser, extension subcommands included."""
    try:
        from importlib.metadata import version as _version

        ver = _version("jaxshade")
    except Exception:  # not installed (running from a source tree)
        ver = "unknown"
    parser = _Parser(prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
                     description="jaxshade: a differentiable triangle-mesh renderer in JAX.",
                     epilog="Run 'jaxshade <command> --help' for the options and examples of a command.\n"
                            "Quick start:  jaxshade render --out render.png    |    jaxshade demo --out out/demo")
    parser.add_argument("--version", action="version", version=f"%(prog)s {ver}")
    sub = parser.add_subparsers(dest="command", metavar="<command>", title="commands")

    r = sub.add_parser("render", help="render one image of a mesh file, a classic .npy scene or the default scene",
                       description="Render one image and save it. With no INPUT the built-in default scene is used.",
                       epilog=_RENDER_EPILOG, formatter_class=_Formatter)
    r.add_argument("input", nargs="?", metavar="INPUT",
                   help="mesh file (OBJ, PLY, GLB/glTF, OFF, STL, ... read by trimesh) or classic .npy scene; "
                        "omit it for the built-in default scene")
    r.add_argument("--out", "-o", default="render.png", metavar="PATH.png",
                   help="output image (default: render.png; parent folders are created)")
    r.add_argument("--encoding", choices=("srgb", "linear"), default="srgb",
                   help="the PNG's color encoding: 'srgb' (default; as cameras write them, and as jaxshade fit "
                        "reads 8-bit images) or 'linear' (the radiance values themselves, rounded to 8 bits: the "
                        "classic assignment's convention)")
    g = r.add_argument_group("shading")
    g.add_argument("--shader", choices=SHADERS, default=None,
                   help="texture = Phong lighting with the color sampled from the texture; "
                        "default: texture if the scene has uvs and a texture, else phong")
    g.add_argument("--terms", type=parse_terms_option, default="combined", metavar="TERMS",
                   help="light terms: combined (default), ambient, diffuse, specular, or a comma list such as "
                        "diffuse,specular")
    g.add_argument("--cull-backfaces", nargs="?", choices=("auto", "on", "off"), default="auto", const="on",
                   help="skip faces whose normal points away from the camera: 'auto' (default) exactly when that "
                        "cannot change the image (a closed, outward-oriented mesh seen from outside), 'on' "
                        "(also the bare flag) always, 'off' never; culling halves the rasterization work")
    g.add_argument("--texture", metavar="IMAGE",
                   help="texture image for the scene's uvs (a .npy scene's default: cat_diff.png next to it)")
    g.add_argument("--texture-wrap", choices=("repeat", "clamp"), default=None,
                   help="sampling of uv outside [0, 1] (default: repeat)")
    g = r.add_argument_group("lights (replace the scene's lights; mesh files default to 3 lights around the object)")
    g.add_argument("--light", action="append", type=parse_light, metavar="X,Y,Z[:R,G,B]",
                   help="a point light at X,Y,Z with RGB intensity R,G,B (or one grey value; default 1); "
                        "repeat for more lights")
    g.add_argument("--ambient", type=parse_nonneg_rgb, metavar="I|R,G,B",
                   help="ambient light intensity I_a (mesh files: 0.6)")
    g = r.add_argument_group("camera (a mesh file gets one that frames its bounding sphere)")
    g.add_argument("--eye", type=parse_vector, metavar="X,Y,Z",
                   help="camera position (mesh files: in front (+z), a little right and above)")
    g.add_argument("--target", type=parse_vector, metavar="X,Y,Z",
                   help="point looked at (mesh files: the bounding-sphere center)")
    g.add_argument("--up", type=parse_vector, metavar="X,Y,Z",
                   help="world direction that is up in the image (mesh files: 0,1,0)")
    g.add_argument("--focal", type=parse_positive, metavar="F", help="focal length, in sensor units (mesh files: 50)")
    g.add_argument("--sensor", type=parse_sensor, metavar="H,W",
                   help="image plane height and width (mesh files and the default scene: 24 tall, square pixels)")
    g.add_argument("--resolution", type=parse_resolution, metavar="MxN",
                   help="image height x width in pixels, or N for N x N (default: 512x512, or the .npy's own; "
                        "a .npy scene keeps its sensor size)")
    g = r.add_argument_group("material and background (a mesh file's own material is not used)")
    g.add_argument("--ka", type=parse_nonneg_rgb, metavar="K|R,G,B",
                   help="ambient reflection coefficient (mesh files: 0.3)")
    g.add_argument("--kd", type=parse_nonneg_rgb, metavar="K|R,G,B",
                   help="diffuse reflection coefficient (mesh files: 0.75)")
    g.add_argument("--ks", type=parse_nonneg_rgb, metavar="K|R,G,B",
                   help="specular reflection coefficient (mesh files: 0.35)")
    g.add_argument("--n", type=parse_positive, metavar="N", help="Phong shininess exponent (mesh files: 32)")
    g.add_argument("--background", type=parse_rgb, metavar="V|R,G,B",
                   help="color of empty pixels, in [0, 1] (mesh files: 0.92,0.93,0.95)")
    g = r.add_argument_group("timing")
    g.add_argument("--repeat", type=int, default=0, metavar="K",
                   help="also time K warm re-renders and print their median (the first render includes "
                        "compilation; default: 0)")
    r.set_defaults(func=_cmd_render)

    d = sub.add_parser("demo", help="the classic demo grid (shaders x light terms x lights) with contact sheets",
                       description="Render the classic demo grid: shaders gouraud and phong x terms combined,\n"
                                   "ambient, diffuse, specular x (all lights, then each light alone), plus the\n"
                                   "textured image, for the built-in default scene and, with --npy, a classic\n"
                                   "scene. Saves PNGs, one labelled contact sheet per scene and a report.",
                       epilog=_DEMO_EPILOG, formatter_class=_Formatter)
    d.add_argument("--out", "-o", required=True, metavar="DIR", help="output directory (created if missing)")
    d.add_argument("--npy", metavar="PATH", help="a classic .npy scene to render too (e.g. jaxshade/data/cat_h3.npy)")
    d.add_argument("--texture", metavar="IMAGE",
                   help="texture image for the --npy scene (default: cat_diff.png next to it, if any)")
    d.add_argument("--name", metavar="NAME", help="name of the --npy scene in file names (default: its file stem)")
    d.add_argument("--resolution", type=parse_resolution, metavar="N",
                   help="render N x N (or MxN) images (default: 512 x 512 for the built-in scene, the .npy's own)")
    d.add_argument("--classic-model", action="store_true",
                   help="use the classic assignment's color model: specular tinted by the surface color "
                        "and not switched off where N.L <= 0 (default: jaxshade's model)")
    d.add_argument("--no-default", action="store_true", help="skip the built-in default scene")
    d.set_defaults(func=_cmd_demo)

    _add_extensions(sub)
    for name in CACHED_COMMANDS:
        if name in sub.choices:
            _add_cache_option(sub.choices[name])
    return parser


#: Commands that turn on JAX's persistent compilation cache (``--no-compile-cache`` opts out).
CACHED_COMMANDS = ("render", "fit", "demo")


def _add_cache_option(p) -> None:
    p.add_argument("--no-compile-cache", dest="compile_cache", action="store_false",
                   help="do not use the persistent compilation cache (default: compiled programs are kept in "
                        "$JAXSHADE_CACHE_DIR or JAX_COMPILATION_CACHE_DIR, else ~/.cache/jaxshade/xla, so that "
                        "the next run skips XLA compilation)")


def _add_extensions(sub) -> None:
    for name in EXTENSION_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is not None and (name == e.name or name.startswith(e.name + ".")):
                continue  # the extension is not there: nothing to add
            _warn(f"extension {name} failed to import ({type(e).__name__}: {e}); its commands are unavailable")
            continue
        except Exception as e:  # a broken extension must not break render/demo
            _warn(f"extension {name} failed to import ({type(e).__name__}: {e}); its commands are unavailable")
            continue
        add = getattr(mod, "add_parser", None)
        if not callable(add):
            _warn(f"extension {name} has no add_parser(subparsers); skipped")
            continue
        add(sub)


def _warn(msg: str) -> None:
    print(f"{PROG}: warning: {msg}", file=sys.stderr)


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    """Run the ``jaxshade`` command line; returns the exit status (0 ok, 2 user error)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, usage errors (already printed)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    prog = f"{PROG} {args.command}"
    try:
        if getattr(args, "compile_cache", False):
            from ._jit import enable_compilation_cache  # imports jax

            enable_compilation_cache()
        status = args.func(args)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        if os.environ.get("JAXSHADE_DEBUG") or not _is_user_error(e):
            raise
        print(f"{prog}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    return 0 if status is None else int(status)


def _is_user_error(e: BaseException) -> bool:
    if isinstance(e, (UsageError, OSError)):
        return True
    try:  # jaxshade is imported by every command that can raise these
        from .errors import OptionError, SceneError
    except Exception:
        return False
    return isinstance(e, (SceneError, OptionError))


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        return f"{e.strerror}: {e.filename}"
    return " ".join(str(e).split()) or type(e).__name__


# ----------------------------------------------------------------------------- render
def _check_out(path: str) -> str:
    if os.path.splitext(path)[1].lower() not in IMAGE_SUFFIXES:
        raise UsageError(f"--out {path!r}: the file name must end in one of {', '.join(IMAGE_SUFFIXES)}")
    if os.path.isdir(path):
        raise UsageError(f"--out {path!r} is a directory; give a file name such as {os.path.join(path, 'render.png')}")
    return path


def _cmd_render(args) -> int:
    out = _check_out(args.out)
    if args.input is not None and not os.path.isfile(args.input):
        raise UsageError(f"input file not found: {args.input}")
    if args.texture is not None and not os.path.isfile(args.texture):
        raise UsageError(f"texture file not found: {args.texture}")
    if args.repeat < 0:
        raise UsageError(f"--repeat must be >= 0, got {args.repeat}")
    from . import demo  # imports jax and the renderer

    t0 = time.perf_counter()
    scene, source = demo.build_scene(
        args.input, texture=args.texture, resolution=args.resolution, eye=args.eye, target=args.target, up=args.up,
        focal=args.focal, sensor=args.sensor, lights=args.light, ambient=args.ambient, ka=args.ka, kd=args.kd,
        ks=args.ks, n=args.n, background=args.background, texture_wrap=args.texture_wrap)
    t_load = time.perf_counter() - t0
    shader = args.shader or ("texture" if scene.mesh.textured else "phong")
    if shader == "texture" and not scene.mesh.textured:
        raise UsageError(f"--shader texture needs uvs and a texture, and {source} has none"
                         + (" (give --texture IMAGE)" if args.input and args.input.endswith(".npy") else ""))
    cull = {"auto": "auto", "on": True, "off": False}[args.cull_backfaces]
    image, first = demo.render_timed(scene, shader=shader, terms=args.terms, cull_backfaces=cull)
    warm = []
    for _ in range(args.repeat):
        warm.append(demo.render_timed(scene, shader=shader, terms=args.terms, plan=first["plan"],
                                      cull_backfaces=cull)[1]["render_s"])
    demo.save_png(image, out, encoding=args.encoding)
    M, N = scene.camera.resolution
    print(f"wrote {out} ({M}x{N}, {source}: {_plural(scene.mesh.num_faces, 'triangle')}, "
          f"{_plural(scene.lights.num_lights, 'light')}, "
          f"shader {shader}, terms {_terms_label(args.terms)}"
          + (", back faces culled" + (" (auto: exact for this view)" if cull == "auto" else "")
             if first["plan"].cull else "") + ")")
    line = (f"render time {first['plan_s'] + first['render_s']:.3f} s (first call, includes XLA compilation: "
            f"plan {first['plan_s']:.3f} s, render {first['render_s']:.3f} s); scene set-up {t_load:.3f} s")
    if warm:
        line += f"; warm median {sorted(warm)[len(warm) // 2] * 1e3:.1f} ms over {len(warm)} re-renders"
    print(line)
    return 0


def _plural(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


# ----------------------------------------------------------------------------- demo
def _cmd_demo(args) -> int:
    if args.npy is not None and not os.path.isfile(args.npy):
        raise UsageError(f"--npy file not found: {args.npy}")
    if args.texture is not None and args.npy is None:
        raise UsageError("--texture applies to the --npy scene; give --npy too")
    if args.texture is not None and not os.path.isfile(args.texture):
        raise UsageError(f"texture file not found: {args.texture}")
    if args.no_default and args.npy is None:
        raise UsageError("--no-default leaves nothing to render; give --npy")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UsageError(f"--out {args.out!r} exists and is not a directory")
    from . import demo  # imports jax and the renderer

    demo.run_demo(args.out, npy=args.npy, texture=args.texture, name=args.name, resolution=args.resolution,
                  classic_model=args.classic_model, include_default=not args.no_default)
    return 0


if __name__ == "__main__":  # python -m jaxshade.cli
    sys.exit(main())

"""Mitsuba's rough-plastic diffuse lobe against :func:`jaxshade.coating_factor` (the table of
docs/materials-and-lights.md and :data:`jaxshade.lighting.COATING_FIT`).

    python benchmarks/photo/coating_fit.py [--alphas 0.02,0.05,...] [--out benchmarks/results/coating]

Mitsuba 3's ``roughplastic`` (GGX, IOR 1.5, ``nonlinear=False``, specular off, reflectance 1) is evaluated in
its own venv (this script runs itself there with ``--measure``; ``render_mitsuba.plastic_diffuse_scale``, lit
along the normal and seen at each angle, over a Lambertian lobe), and at pairs of incident and outgoing
angles to check that the lobe is a product ``g(cos_i) g(cos_o)``. Then, per alpha, the factor normalized to 1
at normal incidence is fitted by the form of :func:`jaxshade.coating_factor` (spread ``s`` and loss ``b``;
least squares weighted by the cosine, ``s`` on a grid, ``b`` in closed form), and jaxshade's factor (its table
interpolated) and the smooth interface's exact Fresnel factor are compared with the measurement.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
ANGLES = (0, 15, 30, 45, 50, 55, 60, 65, 70, 75, 80, 85, 89)
#: the table's alphas, then alphas between them (the interpolation's error)
ALPHAS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.12, 0.175, 0.225, 0.275, 0.325)
#: (incident, outgoing) angles of the product check
PAIRS = ((30, 60), (60, 75), (75, 85), (45, 89))


def measure(alphas) -> dict:
    """In Mitsuba's venv: {"normal": {alpha: [lobe over Lambert per angle]}, "pairs": {alpha: [[lobe at (i, o)],
    [lobe at (i, 0)], [lobe at (0, o)]]}}."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    sys.path.insert(0, HERE)
    import render_mitsuba as RM

    out = {"normal": RM.plastic_diffuse_scale(mi, alphas, list(ANGLES)), "pairs": {}}
    for a in alphas:
        b = mi.load_dict({"type": "roughplastic", "distribution": "ggx", "alpha": float(a), "int_ior": 1.5,
                          "nonlinear": False, "diffuse_reflectance": 1.0, "specular_reflectance": 0.0})
        si = mi.SurfaceInteraction3f()
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))

        def lobe(ti, to):
            ti, to = np.radians(ti), np.radians(to)
            si.wi = mi.Vector3f(np.sin(ti), 0, np.cos(ti))
            v = b.eval(mi.BSDFContext(), si, mi.Vector3f(0, np.sin(to), np.cos(to)))
            return float(np.asarray(v).ravel()[0]) / (np.cos(to) / np.pi)

        out["pairs"][str(a)] = [[lobe(i, o) for i, o in PAIRS], [lobe(i, 0) for i, _ in PAIRS],
                                [lobe(0, o) for _, o in PAIRS]]
    return out


def run_in_mitsuba(script: str, alphas) -> dict:
    """``script --measure ALPHAS`` run in Mitsuba's venv: the JSON of its last line."""
    sys.path.insert(0, HERE)
    import targets as T

    python = T.mitsuba_python()
    if python is None:
        raise SystemExit("Mitsuba 3 is not installed: run `bash benchmarks/peers/setup.sh mitsuba`")
    env = dict(os.environ)
    env.setdefault("DRJIT_LIBLLVM_PATH", T.LLVM)
    text = subprocess.run([python, os.path.abspath(script), "--measure", ",".join(map(str, alphas))], env=env,
                          check=True, capture_output=True, text=True).stdout
    return json.loads(text.strip().splitlines()[-1])


def fit_form(c: np.ndarray, f: np.ndarray, eta: float = 1.5) -> tuple[float, float]:
    """(s, b) of ``T(c_e) / T(1) (1 - b (1 - c^2))`` closest to ``f`` at cosines ``c`` (weights c): s on a grid
    of 1e-4 steps, b by weighted least squares for each."""
    from jaxshade.lighting import fresnel_transmittance

    s = np.arange(0.0, 0.1, 1e-4)[:, None]
    ce = np.sqrt(c * c + s * (1 - c * c))  # [S, A]
    g = np.asarray(fresnel_transmittance(ce, eta), np.float64) / (4 * eta / (1 + eta) ** 2)
    h = -g * (1 - c * c)  # f ~ g + b h
    b = np.sum(c * h * (f - g), axis=1) / np.maximum(np.sum(c * h * h, axis=1), 1e-30)
    k = int(np.argmin(np.sum(c * (g + b[:, None] * h - f) ** 2, axis=1)))
    return float(s[k, 0]), float(b[k])


def parse_args(doc: str, alphas, stem: str, measure, argv):
    """The command line of a Mitsuba comparison (``--alphas``, ``--out``): its arguments, or None after printing
    ``measure``'s JSON when run in Mitsuba's venv (``--measure ALPHAS``)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--alphas", default=",".join(map(str, alphas)))
    ap.add_argument("--measure", metavar="ALPHAS", help=argparse.SUPPRESS)  # in Mitsuba's venv
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", stem))
    args = ap.parse_args(argv)
    if args.measure:
        print(json.dumps(measure([float(a) for a in args.measure.split(",")])))
        return None
    return args


def main(argv=None) -> int:
    args = parse_args(__doc__, ALPHAS, "coating", measure, argv)
    if args is None:
        return 0
    sys.path.insert(0, ROOT)
    import jax.numpy as jnp

    import jaxshade as js

    alphas = [float(a) for a in args.alphas.split(",")]
    m = run_in_mitsuba(__file__, alphas)
    c = np.cos(np.radians(ANGLES))
    smooth = np.asarray(js.coating_factor(jnp.asarray(c, jnp.float32), js.Coating(ior=1.5)), np.float64)
    show = [ANGLES.index(a) for a in (30, 60, 75, 85)]
    lines = ["# Mitsuba's rough-plastic diffuse lobe and jaxshade.Coating (`benchmarks/photo/coating_fit.py`)", "",
             "Mitsuba 3 `roughplastic` (GGX, IOR 1.5, nonlinear=False), lit along the normal, seen at angle theta: "
             "the lobe over a Lambertian one, normalized to 1 at normal incidence (f), and the errors of "
             "`jaxshade.coating_factor` (its table interpolated; `COATING_FIT`) and of the smooth interface's "
             "exact Fresnel factor (roughness 0). Errors are model minus Mitsuba. `fit s, b`: the form's best "
             "parameters at that alpha.", "",
             "| alpha | scale at 0 deg | f at 30 / 60 / 75 / 85 deg | fit s, b | jaxshade error, max 0-85 deg | "
             "at 89 deg | Fresnel error, max 0-85 deg | at 89 deg | product check |",
             "|---|---|---|---|---|---|---|---|---|"]
    rows = []
    for a in alphas:
        v = np.asarray(m["normal"][str(a)], np.float64)
        f = v / v[0]
        s, b = fit_form(c, f)
        ours = np.asarray(js.coating_factor(jnp.asarray(c, jnp.float32), js.Coating(ior=1.5, roughness=a)), np.float64)
        e, es = ours - f, smooth - f
        pair, li, lo = (np.asarray(x) for x in m["pairs"][str(a)])
        prod = float(np.max(np.abs(pair * v[0] / (li * lo) - 1)))  # g(i) g(o) g(0)^-2 against the lobe at (i, o)
        rows.append({"alpha": a, "scale0": float(v[0]), "f": f.tolist(), "fit_s": s, "fit_b": b,
                     "jaxshade_error": e.tolist(), "fresnel_error": es.tolist(), "product_error": prod})
        lines.append(f"| {a:g} | {v[0]:.4f} | {' / '.join(f'{f[i]:.3f}' for i in show)} | {s:.4f}, {b:.4f} | "
                     f"{np.max(np.abs(e[:-1])):.3f} | {e[-1]:+.3f} | {np.max(np.abs(es[:-1])):.3f} | {es[-1]:+.3f} | "
                     f"{prod:.1e} |")
    return write_results(args.out, {"angles": list(ANGLES), "rows": rows}, lines)


def write_results(stem: str, data: dict, lines: list) -> int:
    """``stem.json`` (``data``) and ``stem.md`` (``lines``, also printed); 0."""
    with open(stem + ".json", "w") as fh:
        json.dump(data, fh, indent=1)
    with open(stem + ".md", "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Mitsuba's rough-plastic specular lobe against :func:`jaxshade.ggx_specular` (the table of
docs/materials-and-lights.md, "The coating's reflection: a GGX lobe").

    python benchmarks/photo/specular_fit.py [--alphas 0.05,0.1,...] [--out benchmarks/results/specular]

Mitsuba 3's ``roughplastic`` (GGX, IOR 1.5, ``nonlinear=False``, ``diffuse_reflectance`` 0,
``specular_reflectance`` 1: the interface's reflection alone) is evaluated in its own venv (this script runs
itself there with ``--measure``; ``bsdf.eval`` returns the BSDF times the light's cosine, pi times it is
jaxshade's factor per unit intensity) at :data:`PAIRS` of directions -- in the plane of incidence on the mirror
side, across it and back towards the light -- and compared with jaxshade's lobe at the same cosines (float64).
"""
from __future__ import annotations

import os
import sys

import numpy as np
from coating_fit import parse_args, run_in_mitsuba, write_results

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
ALPHAS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.5)
#: (eye angle, light angle, azimuth between them) in degrees: 180 is the plane of incidence on the mirror side,
#: 0 back towards the light
PAIRS = tuple((ti, to, phi) for ti in (0, 30, 60, 75, 85) for to in (0, 20, 45, 60, 75, 85, 89)
              for phi in (180, 135, 90, 0))


def _direction(theta, phi):
    t, p = np.radians(theta), np.radians(phi)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def measure(alphas) -> dict:
    """In Mitsuba's venv: {alpha: [pi bsdf.eval per pair]} (eye wi at azimuth 0, light wo at the pair's)."""
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    out = {}
    for a in alphas:
        b = mi.load_dict({"type": "roughplastic", "distribution": "ggx", "alpha": float(a), "int_ior": 1.5,
                          "nonlinear": False, "diffuse_reflectance": 0.0, "specular_reflectance": 1.0})
        si = mi.SurfaceInteraction3f()
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        row = []
        for ti, to, phi in PAIRS:
            si.wi = mi.Vector3f(*_direction(ti, 0))
            v = b.eval(mi.BSDFContext(), si, mi.Vector3f(*_direction(to, phi)))
            row.append(np.pi * float(np.asarray(v).ravel()[0]))
        out[str(a)] = row
    return out


def jaxshade_lobe(alpha: float) -> np.ndarray:
    """float64 [len(PAIRS)]: :func:`jaxshade.ggx_specular` at the pairs' cosines (IOR 1.5)."""
    import jax.numpy as jnp

    import jaxshade as js

    V = np.array([_direction(ti, 0) for ti, _, _ in PAIRS])
    L = np.array([_direction(to, phi) for _, to, phi in PAIRS])
    H = (L + V) / np.linalg.norm(L + V, axis=1, keepdims=True)
    cos = [jnp.asarray(x) for x in (L[:, 2], V[:, 2], H[:, 2], np.sum(V * H, axis=1))]
    coat = js.Coating(ior=jnp.float64(1.5), roughness=jnp.float64(alpha))
    return np.asarray(js.ggx_specular(*cos, coat), np.float64)


def main(argv=None) -> int:
    args = parse_args(__doc__, ALPHAS, "specular", measure, argv)
    if args is None:
        return 0
    sys.path.insert(0, ROOT)
    import jax

    jax.config.update("jax_enable_x64", True)

    alphas = [float(a) for a in args.alphas.split(",")]
    m = run_in_mitsuba(__file__, alphas)
    pairs = np.asarray(PAIRS, np.float64)
    grazing = np.maximum(pairs[:, 0], pairs[:, 1]) >= 89
    lines = ["# Mitsuba's rough-plastic specular lobe and jaxshade.ggx_specular (`benchmarks/photo/specular_fit.py`)",
             "", f"Mitsuba 3 `roughplastic` (GGX, IOR 1.5, nonlinear=False, diffuse 0, specular 1), pi times "
             f"`bsdf.eval` (jaxshade's units), at {len(PAIRS)} pairs (eye angle 0-85 deg, light angle 0-89 deg, "
             "azimuth 0/90/135/180 deg), against `jaxshade.ggx_specular` (float64). Relative errors where "
             "Mitsuba's value exceeds 1e-3 (a thousandth of a white Lambertian surface lit along the normal); "
             "`tail`: the lobe at eye 60 deg, light 60 deg across the plane (azimuth 90) and at eye 75, light "
             "45 back towards the light (azimuth 0).", "",
             "| alpha | peak (eye 30, mirror) | tail 60/60/90 | tail 75/45/0 | max rel. error | "
             "median rel. error | max rel. error at 89 deg | pairs compared |", "|---|---|---|---|---|---|---|---|"]
    rows = []
    for a in alphas:
        want = np.asarray(m[str(a)], np.float64)
        got = jaxshade_lobe(a)
        keep = want > 1e-3
        rel = np.where(keep, got / np.where(keep, want, 1) - 1, 0.0)
        i_t1, i_t2 = PAIRS.index((60, 60, 90)), PAIRS.index((75, 45, 0))
        peak = max(want[PAIRS.index((30, to, 180))] for to in (20, 45))
        rows.append({"alpha": a, "mitsuba": want.tolist(), "jaxshade": got.tolist()})
        lines.append(f"| {a:g} | {peak:.3f} | {want[i_t1]:.4f} | {want[i_t2]:.4f} | "
                     f"{np.max(np.abs(rel[~grazing])):.2e} | {np.median(np.abs(rel[keep & ~grazing])):.1e} | "
                     f"{np.max(np.abs(rel[grazing])):.2e} | {int(np.sum(keep))} |")
    return write_results(args.out, {"pairs": [list(p) for p in PAIRS], "rows": rows}, lines)


if __name__ == "__main__":
    raise SystemExit(main())

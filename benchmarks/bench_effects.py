"""Effects on demand: what the light terms, the number of lights and texturing cost.

    python benchmarks/bench_effects.py [--quick] [--repeats 15] [--out benchmarks/results/effects.md]

For each scene (the cat at 512^2, which has both vertex colors and a texture;
the peers' icosphere workload, 80k triangles at 512^2) the hard-path Phong
render is compiled once per variant -- light terms ambient / diffuse /
specular / combined, 1, 3 and 8 point lights, texture versus vertex colors --
and timed warm. To be fair under a noisy machine, the variants of a scene are
timed *interleaved*: each round calls every variant once, in an order that
rotates (and reverses) from round to round; a variant's time is the median
over rounds, its spread the interquartile range. The ratio of two variants is
taken round by round (both measured seconds apart), then summarized the same
way.

Each row also lists what the optimized (compiled) XLA program contains:
``pow/exp/log`` counts the power operations (``x ** n`` is ``exp(n log x)``
here), ``gather`` the gathers (interpolation, texture reads), ``dot`` the
light-mixing contractions, ``instructions`` every HLO instruction.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import re
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _common import compile_s, machine_stamp, md_table, program_bytes, sphere_scene, write_report  # noqa: E402

import jaxshade as js  # noqa: E402
from jaxshade.render import _render_hard  # noqa: E402

COMBINED = ("ambient", "diffuse", "specular")
_OP = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*[^=]*?\s([a-z][a-z0-9\-]*)\(")


def hlo_ops(compiled) -> collections.Counter:
    """Count the instructions of a compiled program's optimized HLO by opcode."""
    ops = collections.Counter()
    for line in compiled.as_text().splitlines():
        m = _OP.match(line)
        if m:
            ops[m.group(1)] += 1
    return ops


def with_lights(scene: js.Scene, n: int) -> js.Scene:
    """The scene with ``n`` point lights: the first ``n`` of its own, or its own plus
    deterministic extra ones near them; intensities rescaled to the same total."""
    pos = np.asarray(scene.lights.positions)
    inten = np.asarray(scene.lights.intensities)
    if n <= len(pos):
        p, i = pos[:n], inten[:n]
    else:
        rng = np.random.default_rng(0)
        extra = len(pos) + np.arange(n - len(pos))
        spread = np.linalg.norm(pos - pos.mean(0), axis=1).mean() + 1e-3
        p = np.concatenate([pos, pos[extra % len(pos)] + rng.normal(0, 0.5 * spread, (len(extra), 3))])
        i = np.concatenate([inten, inten[extra % len(pos)]])
    i = i * inten.sum(0) / np.maximum(i.sum(0), 1e-12)
    dt = pos.dtype
    return scene.replace(lights=js.PointLights(positions=p.astype(dt), intensities=i.astype(dt)))


COMB = "combined, 3 lights, vertex colors"


def variants(scene: js.Scene, textured: bool, quick: bool = False):
    """(label, shader, terms, scene) for one scene (``quick``: one of each kind of variant)."""
    single = ("diffuse",) if quick else ("ambient", "diffuse", "specular")
    out = [(f"terms={t}", "phong", (t,), scene) for t in single]
    out.append((COMB, "phong", COMBINED, scene))
    out += [(f"lights={n}", "phong", COMBINED, with_lights(scene, n)) for n in ((8,) if quick else (1, 8))]
    if textured:
        out.append(("texture", "texture", COMBINED, scene))
    return out


def quartiles(xs):
    q = np.percentile(np.asarray(xs), [25, 50, 75])
    return float(q[0]), float(q[1]), float(q[2])


def bench_scene(name, scene, textured, repeats, quick=False):
    plan = js.plan_raster(scene.mesh, scene.camera)
    runs = []
    for label, shader, terms, sc in variants(scene, textured, quick):
        fn = jax.jit(lambda s, shader=shader, terms=terms: _render_hard(s, shader, terms, plan, False)[0],
                     compiler_options=js.compiler_options())
        c_s, compiled = compile_s(fn, sc)
        jax.block_until_ready(compiled(sc))  # warm
        ops = hlo_ops(compiled)
        runs.append(dict(scene=name, variant=label, shader=shader, terms=list(terms),
                         lights=int(sc.lights.positions.shape[0]),
                         compile_s=c_s, program_bytes=program_bytes(compiled), compiled=compiled, arg=sc,
                         ops={k: ops[k] for k in ("power", "exponential", "log", "gather", "scatter", "dot", "fusion")},
                         instructions=sum(ops.values()), times=[]))
        print(f"  compiled {name} / {label}: {c_s:.2f} s", flush=True)
    n = len(runs)
    for r in range(repeats):  # interleaved rounds, rotating and alternating the order
        order = [(k + r) % n for k in range(n)]
        if r % 2:
            order.reverse()
        for k in order:
            t = time.perf_counter()
            jax.block_until_ready(runs[k]["compiled"](runs[k]["arg"]))
            runs[k]["times"].append(1e3 * (time.perf_counter() - t))
    for run in runs:
        del run["compiled"], run["arg"]
        run["ms_q1"], run["ms"], run["ms_q3"] = quartiles(run["times"])
    return runs


def ratio(runs, a, b):
    """Round-by-round time(b) / time(a): (q1, median, q3, fraction of rounds with a faster)."""
    ta = next(r for r in runs if r["variant"] == a)["times"]
    tb = next(r for r in runs if r["variant"] == b)["times"]
    rs = [y / x for x, y in zip(ta, tb)]
    q1, med, q3 = quartiles(rs)
    return dict(faster=a, slower=b, q1=q1, median=med, q3=q3, wins=sum(x < y for x, y in zip(ta, tb)), rounds=len(rs))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small images, few rounds (a smoke run; timings meaningless)")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved rounds (default 15; --quick 7)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "effects.md"))
    args = ap.parse_args(argv)
    repeats = args.repeats or (7 if args.quick else 15)
    if repeats < 7:
        ap.error("--repeats must be >= 7")
    res = 64 if args.quick else 512
    stamp = machine_stamp()
    print(stamp, flush=True)
    cat = js.cat_scene((res, res))
    scenes = [(f"cat ({cat.mesh.num_faces} tris)", cat, True)]
    if not args.quick:  # the quick run smoke-tests every kind of variant on the cat only
        sphere = sphere_scene(6, res)
        scenes.append((f"icosphere {sphere.mesh.num_faces // 1000}k", sphere, False))
    runs, ratios = [], []
    for name, scene, textured in scenes:
        rs = bench_scene(name, scene, textured, repeats, args.quick)
        runs += rs
        have = {r["variant"] for r in rs}
        for faster, slower in (("terms=diffuse", COMB), ("terms=ambient", COMB), ("terms=specular", COMB),
                               ("lights=1", COMB), (COMB, "lights=8"), (COMB, "texture")):
            if faster in have and slower in have:
                ratios.append(dict(scene=name, **ratio(rs, faster, slower)))
    rows = [(r["scene"], f"{res}^2", r["variant"], r["lights"], f"{r['ms']:.1f}",
             f"{r['ms_q1']:.1f} - {r['ms_q3']:.1f}", f"{r['compile_s']:.2f}",
             r["ops"]["power"] + r["ops"]["exponential"] + r["ops"]["log"], r["ops"]["gather"],
             r["ops"]["scatter"], r["ops"]["dot"], r["instructions"], f"{r['program_bytes'] / 2**20:.0f}")
            for r in runs]
    table = md_table(["scene", "pixels", "variant (phong shader)", "lights", "warm ms (median)", "IQR ms", "compile s",
                      "pow/exp/log", "gather", "scatter", "dot", "instructions", "program MiB"], rows)
    rtable = md_table(["scene", "faster", "slower", "time ratio slower / faster (median)", "IQR", "rounds faster wins",
                       "measurable (IQR above 1)"],
                      [(q["scene"], q["faster"], q["slower"], f"{q['median']:.2f}x", f"{q['q1']:.2f} - {q['q3']:.2f}",
                        f"{q['wins']} / {q['rounds']}", "yes" if q["q1"] > 1 else "no") for q in ratios])
    cmd = "python benchmarks/bench_effects.py" + (" --quick" if args.quick else "")
    intro = (f"{'QUICK (smoke) RUN: timings meaningless. ' if args.quick else ''}"
             f"Hard coverage, {repeats} interleaved rounds per scene (order rotated and reversed every round); "
             "median and interquartile range of the warm time. Op counts are from the optimized HLO of each "
             "compiled program (`pow/exp/log`: power operations; `x ** n` is lowered as `exp(n log x)`). "
             f"Command: `{cmd}`.")
    write_report(args.out, "Effects on demand: time and program contents per variant", stamp, intro,
                 table + "\n\nRatios, taken round by round (both variants timed within one round):\n\n" + rtable)
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump(dict(stamp=stamp, command=cmd, repeats=repeats, runs=runs, ratios=ratios), f, indent=1)


if __name__ == "__main__":
    main()

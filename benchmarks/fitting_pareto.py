"""Fitting settings versus parameter error and wall time: the Pareto front.

    python benchmarks/fitting_pareto.py            # full grid (8 problems x 18 settings)
    python benchmarks/fitting_pareto.py --quick --out /tmp/pareto   # tiny sizes, checks the script

Problems: :func:`fitting.problems.problem_set` (seeds 0..N-1, 2 views, 1-3
lights, Gaussian noise ``--noise`` on the targets), rendered by the hard path
at the *evaluation resolution* (128 x 128). A fit at a lower resolution sees
those targets box-downsampled (what a user does with a photograph) and the
cameras with the lower resolution (same field of view).

Settings (not a full factorial): one axis at a time around the library
default (Adam steps, number of starts, fitting resolution, coarse-to-fine,
hard/soft coverage in the loop, no Gauss-Newton refinement), plus a few
combinations. Coarse-to-fine: ``fitting.fit`` at the coarse resolution, then
``fitting.fit`` at the evaluation resolution from its result (``init=``, one
start, a few Adam steps or none, then the Gauss-Newton refinement); its time
is the sum of both fits.

Metrics per setting and problem:

* error: the largest relative error over ka, kd, ks, n (|value - truth| /
  |truth|) and the light positions (|position - truth| / distance of the true
  light to the object center), lights matched to the truth by
  :meth:`fitting.report.Report.compare`. Only the parameters that the images
  determine count: those the uncertainty report at the *truth* calls
  identifiable (one reference report per problem at the evaluation
  resolution), so a setting cannot hide an error by declaring a parameter
  unidentifiable;
* success: every one of those parameters within its tolerance
  (:data:`fitting.report.DEFAULT_TOLERANCES`: 1%, n 3%);
* wall time of the fit call(s), warm: when a fit compiled anything (counted
  with ``jax.monitoring`` compile events) it is run a second time and the
  second time is kept; compile = first minus second wall time.

Per setting: median and worst warm time, median and 90th percentile error,
success rate. The Pareto front is over (median time, 90th-percentile error),
errors compared at 2 significant digits. The recommended setting is the
fastest point of the front whose success rate is the best observed and whose
90th-percentile error is at most twice the lowest.

Writes ``fitting_pareto.md``, ``.json`` and ``.png`` under ``--out``
(default ``benchmarks/results``), stamped with the machine and the command.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import sys
import textwrap
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.monitoring  # noqa: E402
from _common import machine_stamp, md_table  # noqa: E402

import fitting  # noqa: E402
from fitting import problems  # noqa: E402
from fitting.report import DEFAULT_TOLERANCES  # noqa: E402

FREE = tuple(fitting.DEFAULT_FREE)


# ----------------------------------------------------------------------------- compile accounting
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")
_EVENTS: list = []  # (name, seconds) of every compile stage since the start


def _on_event(name, secs, **_kw):
    if name in _COMPILE_EVENTS:
        _EVENTS.append((name, secs))


jax.monitoring.register_event_duration_secs_listener(_on_event)


def timed(fn):
    """(result, wall seconds, number of XLA compiles, seconds spent tracing/lowering/compiling) of ``fn()``."""
    start = len(_EVENTS)
    t = time.perf_counter()
    out = fn()
    wall = time.perf_counter() - t
    ev = _EVENTS[start:]
    return out, wall, sum(name == _COMPILE_EVENTS[-1] for name, _ in ev), sum(s for _, s in ev)


# ----------------------------------------------------------------------------- settings
@dataclasses.dataclass(frozen=True)
class Setting:
    """One point of the grid.

    resolution: the (first) fit's resolution; fine_steps: None for one fit, else
    coarse-to-fine: a second fit at the evaluation resolution with this many Adam steps.
    subset: run on the first ``subset`` problems only (None: all), compile time subtracted
    (measured) instead of a warm rerun -- for settings too slow to run twice on every problem.
    """

    axis: str
    steps: int
    starts: int
    resolution: int
    coverage: str = "hard"
    refine: int = 30
    fine_steps: int | None = None
    subset: int | None = None

    def label(self, eval_res: int) -> str:
        res = f"{self.resolution}^2" + (f"->{eval_res}^2 (+{self.fine_steps})" if self.fine_steps is not None else "")
        extra = "" if self.coverage == "hard" else f", {self.coverage}"
        extra += "" if self.refine else ", no GN"
        return f"{self.steps} steps x {self.starts} starts @ {res}{extra}"


def library_defaults() -> dict:
    sig = inspect.signature(fitting.fit).parameters
    return {k: sig[k].default for k in ("steps", "starts", "coverage", "refine", "keep", "explore", "adam_pixels")}


def grid(quick: bool, eval_res: int, soft_problems: int) -> list[Setting]:
    """The settings: the base (the library default; scaled down with ``quick``), one axis at a time, combinations."""
    d = library_defaults()
    if quick:
        base = Setting("default", steps=25, starts=4, resolution=eval_res)
        steps, starts, res, c2f = [10], [1], [eval_res // 2], [(eval_res // 2, 0)]
        combos = []
    else:
        base = Setting("default", steps=d["steps"], starts=d["starts"], resolution=eval_res, coverage=d["coverage"],
                       refine=d["refine"])
        steps, starts, res = [25, 50, 100, 400], [1, 4, 8, 16], [32, 64]
        c2f = [(32, 0), (64, 0), (32, 20)]
        combos = [dict(steps=50, starts=8, resolution=32, fine_steps=0),
                  dict(steps=100, starts=16, resolution=64, fine_steps=0)]
    rep = dataclasses.replace
    out = [base]
    out += [rep(base, axis="steps", steps=s) for s in steps]
    out += [rep(base, axis="starts", starts=s) for s in starts]
    out += [rep(base, axis="resolution", resolution=r) for r in res]
    out += [rep(base, axis="coarse-to-fine", resolution=r, fine_steps=f) for r, f in c2f]
    out += [rep(base, axis="coverage", coverage="soft", subset=soft_problems)]
    out += [rep(base, axis="refine", refine=0)]
    out += [rep(base, axis="combination", **c) for c in combos]
    return out


# ----------------------------------------------------------------------------- problems
def downsample(images: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter [V, M, N, 3] by an integer factor (each low-resolution pixel averages its block)."""
    if factor == 1:
        return images
    V, M, N, C = images.shape
    return images.reshape(V, M // factor, factor, N // factor, factor, C).mean(axis=(2, 4)).astype(images.dtype)


def views_at(pb, res: int):
    """(targets, cameras) of a problem at resolution res x res."""
    M = pb.cameras[0].resolution[0]
    cams = [dataclasses.replace(c, resolution=(res, res)) for c in pb.cameras]
    return downsample(pb.targets, M // res), cams


def reference(pb) -> dict:
    """The parameters the images determine: the report at the truth (evaluation resolution)."""
    res = fitting.fit(pb.truth_scene, pb.targets, cameras=pb.cameras, init="scene", steps=0, starts=1, refine=0,
                      truth=pb, progress=False)
    rep = res.report
    return {"labels": [e.label for e in rep.estimates if e.name != "light_positions" and e.identifiable],
            "lights": [light.index for light in rep.lights if light.identifiable],
            "not_identifiable": [e.label for e in rep.estimates if e.name != "light_positions" and not e.identifiable]
            + [f"light {light.index}" for light in rep.lights if not light.identifiable]}


def errors(rep, ref: dict) -> dict:
    """{label: relative error} of the reference-identifiable parameters (lights by their true index)."""
    out = {}
    for lab in ref["labels"]:
        out[lab] = float(rep[lab].rel_error)
    by_truth = {light.truth_index: light for light in rep.lights}
    for j in ref["lights"]:
        out[f"light {j}"] = float(by_truth[j].rel_error)
    return out


def tolerance(label: str) -> float:
    return DEFAULT_TOLERANCES["light_positions" if label.startswith("light") else label.split("[")[0]]


def fit_setting(s: Setting, pb, eval_res: int):
    targets, cams = views_at(pb, s.resolution)
    kw = dict(steps=s.steps, starts=s.starts, coverage=s.coverage, refine=s.refine, progress=False, seed=pb.seed)
    if s.fine_steps is None:
        return fitting.fit(pb.scene, targets, cameras=cams, truth=pb, **kw)
    coarse = fitting.fit(pb.scene, targets, cameras=cams, report=False, **kw)
    init = {k: coarse.physical[k] for k in FREE}
    return fitting.fit(pb.scene, pb.targets, cameras=pb.cameras, init=init, steps=s.fine_steps, starts=1,
                       coverage=s.coverage, refine=s.refine, truth=pb, progress=False, seed=pb.seed)


def run_one(s: Setting, pb, ref: dict, eval_res: int) -> dict:
    """Fit one problem with one setting: warm time, compile time, errors against the reference parameters."""
    try:
        res, wall, nc, comp = timed(lambda: fit_setting(s, pb, eval_res))
    except Exception as exc:  # a failed fit is a data point (error inf), not the end of a 10-minute run
        print(f"  seed {pb.seed}: {type(exc).__name__}: {exc}", flush=True)
        return {"seed": pb.seed, "family": pb.family, "lights": pb.num_lights, "compiles": 0, "first_s": float("nan"),
                "seconds": float("nan"), "compile_s": 0.0, "errors": {}, "error": float("inf"), "success": False,
                "exception": f"{type(exc).__name__}: {exc}"}
    row = {"seed": pb.seed, "family": pb.family, "lights": pb.num_lights, "compiles": nc, "first_s": wall,
           "compile_events_s": comp}
    if nc and s.subset is None:  # warm rerun
        res, wall, nc2, _ = timed(lambda: fit_setting(s, pb, eval_res))
        row["warm_compiles"] = nc2
    elif nc:  # measured compile subtracted
        wall = max(wall - comp, 0.0)
    row["seconds"] = wall
    row["compile_s"] = max(row["first_s"] - wall, 0.0) if nc else 0.0
    row["timings"] = res.timings
    if res.report is None:
        row.update(errors={}, error=float("inf"), success=False)
        return row
    errs = errors(res.report, ref)
    row["errors"] = errs
    row["error"] = max(errs.values(), default=0.0)
    row["success"] = all(v <= tolerance(k) for k, v in errs.items())
    row["loss"] = float(res.loss)
    return row


def summarize(rows: list[dict]) -> dict:
    secs = np.array([r["seconds"] for r in rows if np.isfinite(r["seconds"])] or [np.nan])
    err = np.array([r["error"] for r in rows])
    comp = [r["compile_s"] for r in rows if r["compiles"]]
    return {"median_s": float(np.median(secs)), "worst_s": float(secs.max()),
            "median_err": float(np.median(err)), "p90_err": float(np.percentile(err, 90)),
            "worst_err": float(err.max()), "success": float(np.mean([r["success"] for r in rows])),
            "compile_s": float(sum(comp)), "compiled_problems": len(comp), "problems": len(rows),
            "warm_compiles": int(sum(r.get("warm_compiles", 0) for r in rows))}


# ----------------------------------------------------------------------------- front
def _sig(x: float, digits: int = 2) -> float:
    return float(f"{x:.{digits - 1}e}") if np.isfinite(x) and x > 0 else x


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """on_front[i]: no other point is at most as slow and as wrong, and strictly better in one
    (errors compared at 2 significant digits)."""
    pts = [(t, _sig(e)) for t, e in points]
    on = []
    for i, (t, e) in enumerate(pts):
        dominated = any(t2 <= t and e2 <= e and (t2 < t or e2 < e) for j, (t2, e2) in enumerate(pts) if j != i)
        on.append(not dominated)
    return on


def recommend(summ: list[dict], front: list[bool]) -> int:
    best_succ = max(s["success"] for s in summ)
    best_err = min(_sig(s["p90_err"]) for s in summ)
    ok = [i for i, s in enumerate(summ)
          if front[i] and s["success"] == best_succ and _sig(s["p90_err"]) <= 2 * best_err]
    if not ok:
        ok = [min((i for i in range(len(summ)) if front[i]), key=lambda i: (summ[i]["p90_err"], summ[i]["median_s"]))]
    return min(ok, key=lambda i: summ[i]["median_s"])


# ----------------------------------------------------------------------------- output
def plot(path: str, labels, summ, front, i_default, i_rec, axes_of, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    floor = 1e-9
    fig, ax = plt.subplots(figsize=(8.5, 6))
    groups = sorted(set(axes_of), key=axes_of.index)
    cmap = plt.get_cmap("tab10")
    for g_i, g in enumerate(groups):
        idx = [i for i, a in enumerate(axes_of) if a == g]
        t = [summ[i]["median_s"] for i in idx]
        e = [max(summ[i]["p90_err"], floor) for i in idx]
        em = [max(summ[i]["median_err"], floor) for i in idx]
        ax.vlines(t, em, e, color=cmap(g_i), alpha=0.35, lw=1)
        ax.scatter(t, e, color=cmap(g_i), label=g, s=36, zorder=3)
        ax.scatter(t, em, color=cmap(g_i), s=12, marker="_", zorder=3)
    fi = sorted((i for i in range(len(summ)) if front[i]), key=lambda i: summ[i]["median_s"])
    ax.plot([summ[i]["median_s"] for i in fi], [max(summ[i]["p90_err"], floor) for i in fi], "k--", lw=1,
            label="Pareto front", zorder=2)
    ax.scatter([summ[i]["median_s"] for i in fi], [max(summ[i]["p90_err"], floor) for i in fi], s=110,
               facecolors="none", edgecolors="k", zorder=4)
    for i, name in ((i_default, "library default"), (i_rec, "recommended")):
        if i is None:
            continue
        ax.annotate(f"{name}\n{labels[i]}", (summ[i]["median_s"], max(summ[i]["p90_err"], floor)),
                    xytext=(12, 18 if name == "recommended" else -34), textcoords="offset points", fontsize=8,
                    arrowprops=dict(arrowstyle="->", lw=0.8))
    ax.axhline(0.01, color="grey", lw=0.8, ls=":")
    ax.text(0.01, 0.01, "1% (tolerance of ka, kd, ks, light positions; n: 3%)", fontsize=7, color="grey",
            va="bottom", transform=ax.get_yaxis_transform())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("median warm wall time per problem [s] (compile excluded)")
    ax.set_ylabel("parameter error per problem: max relative error (fraction)\n(dot: 90th percentile over problems; "
                  "tick: median)")
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _pct(x: float) -> str:
    return "inf" if not np.isfinite(x) else f"{100 * x:.2g}%"


def markdown(args, command, stamp, settings, labels, summ, front, i_default, i_rec, refs, pbs, defaults,
             total_s) -> str:
    head = ["setting", "axis", "problems", "median time", "worst time", "compile (total)", "median error",
            "p90 error", "worst error", "success", "front"]
    rows = []
    for i, (s, sm) in enumerate(zip(settings, summ)):
        mark = "**yes**" if front[i] else ""
        name = labels[i] + (" *(default)*" if i == i_default else "") + (" *(recommended)*" if i == i_rec else "")
        rows.append([name, s.axis, sm["problems"], f"{sm['median_s']:.2f} s", f"{sm['worst_s']:.2f} s",
                     f"{sm['compile_s']:.1f} s ({sm['compiled_problems']})", _pct(sm["median_err"]),
                     _pct(sm["p90_err"]), _pct(sm["worst_err"]), f"{100 * sm['success']:.0f}%", mark])
    dflt = settings[0]
    is_lib = (dflt.steps == defaults["steps"] and dflt.starts == defaults["starts"]
              and dflt.coverage == defaults["coverage"] and dflt.refine == defaults["refine"])
    if i_default is None:
        verdict = "The quick grid does not contain the library default (quick mode scales the grid down)."
    elif i_rec == i_default:
        verdict = "The library default is the recommended point of the front."
    elif front[i_default]:
        verdict = (f"The library default is on the front; the recommended point is `{labels[i_rec]}` "
                   f"({summ[i_rec]['median_s']:.2f} s vs {summ[i_default]['median_s']:.2f} s median, p90 error "
                   f"{_pct(summ[i_rec]['p90_err'])} vs {_pct(summ[i_default]['p90_err'])}).")
    else:
        verdict = (f"The library default is NOT on the front: `{labels[i_rec]}` is recommended "
                   f"({summ[i_rec]['median_s']:.2f} s vs {summ[i_default]['median_s']:.2f} s median, p90 error "
                   f"{_pct(summ[i_rec]['p90_err'])} vs {_pct(summ[i_default]['p90_err'])}, success "
                   f"{100 * summ[i_rec]['success']:.0f}% vs {100 * summ[i_default]['success']:.0f}%).")
    prob_rows = [[pb.seed, pb.family, pb.num_lights, ", ".join(r["not_identifiable"]) or "-"] for pb, r in
                 zip(pbs, refs)]
    L = ["# Fitting settings: parameter error versus wall time", "",
         f"Machine: {stamp}", "",
         f"Command: `{command}` ({total_s / 60:.1f} min in all).", "",
         ("**QUICK MODE: tiny sizes, for checking the script only; the numbers mean nothing.**\n"
          if args.quick else ""),
         f"Problems: `fitting.problems.problem_set({args.problems}, resolution=({args.resolution}, {args.resolution}), "
         f"views={args.views}, noise={args.noise:g})` (seeds 0..{args.problems - 1}; mesh family, material, 1-3 lights "
         f"drawn from the seed), targets from the hard path at the evaluation resolution {args.resolution}^2; a fit at "
         "a lower resolution gets the targets box-downsampled and the cameras at that resolution. Free: "
         f"{', '.join(FREE)}. Library defaults of `fitting.fit`: "
         + ", ".join(f"{k}={v!r}" for k, v in defaults.items()) + ".", "",
         "Settings: `S steps x K starts @ R^2` = `fitting.fit(steps=S, starts=K)` at R x R (everything else default: "
         f"{defaults['keep']} starts kept after {defaults['explore']:.0%} of the steps, Adam on <= "
         f"{defaults['adam_pixels']} pixels per view, "
         "<= 30 Gauss-Newton iterations on all pixels); `R^2->E^2 (+F)` = coarse-to-fine: that fit at R^2, then "
         "`fitting.fit(init=<its result>, starts=1, steps=F)` at the evaluation resolution E^2 (time = both fits); "
         "`soft` = `coverage='soft'` in the loop (targets still hard); `no GN` = `refine=0` (Adam only).", "",
         "Error per problem: the largest relative error over ka, kd, ks, n (|value - truth| / |truth|) and the light "
         "positions (|position - truth| / distance of the true light to the object center; lights matched by the "
         "report), over the parameters the uncertainty report at the truth calls identifiable. Success: all of those "
         "within tolerance (1%; n 3%). Time: wall time of the fit call(s) per problem with warm caches (a problem "
         "whose fit compiled is fitted again and the second time kept); compile = the extra time of the first call, "
         "summed over the problems that compiled (their number in parentheses). Front: (median time, 90th "
         "percentile error), errors compared at 2 significant digits. Recommended: the fastest front point with the "
         "best success rate and a 90th percentile error at most twice the lowest.", "",
         md_table(head, rows), "",
         *[f"`{labels[i]}` ran on the first {sm['problems']} problems only (compile time measured with "
           f"`jax.monitoring` and subtracted instead of a warm rerun); on the same problems the base setting took "
           f"{sm['base_on_same']['median_s']:.2f} s median with a {_pct(sm['base_on_same']['p90_err'])} 90th "
           "percentile error.\n" for i, sm in enumerate(summ) if "base_on_same" in sm],
         f"**Default check.** {verdict}" + ("" if is_lib or args.quick else
                                             " (the base setting differs from the library defaults)"), "",
         "![parameter error versus time](fitting_pareto.png)", "",
         "Problems and the parameters not identifiable at the truth (left out of the error):", "",
         md_table(["seed", "family", "lights", "not identifiable"], prob_rows), ""]
    return "\n".join(L) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes (2 problems at 32^2): checks the script")
    ap.add_argument("--problems", type=int, default=None, help="number of problems (default 8; quick 2)")
    ap.add_argument("--resolution", type=int, default=None, help="evaluation resolution (default 128; quick 32)")
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--soft-problems", type=int, default=None,
                    help="problems the soft-coverage setting runs on (default 2; quick 1): it is ~10x slower")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args(argv)
    args.problems = args.problems or (2 if args.quick else 8)
    args.resolution = args.resolution or (32 if args.quick else 128)
    args.soft_problems = args.soft_problems or (1 if args.quick else 2)
    command = "python benchmarks/fitting_pareto.py" + (" " + " ".join(sys.argv[1:]) if argv is None and sys.argv[1:]
                                                      else "")
    t_all = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    E = args.resolution
    defaults = library_defaults()
    settings = grid(args.quick, E, args.soft_problems)
    for s in settings:
        if E % s.resolution:
            raise SystemExit(f"resolution {s.resolution} does not divide the evaluation resolution {E}")
    pbs = problems.problem_set(args.problems, resolution=(E, E), views=args.views, noise=args.noise)
    refs = [reference(pb) for pb in pbs]
    labels = [s.label(E) for s in settings]
    all_rows, summ = [], []
    for s, lab in zip(settings, labels):
        rows = [run_one(s, pb, ref, E) for pb, ref in list(zip(pbs, refs))[:s.subset]]
        all_rows.append(rows)
        summ.append(summarize(rows))
        if s.subset is not None:  # the base setting on the same problems, for a paired comparison
            summ[-1]["base_on_same"] = summarize(all_rows[0][:s.subset])
        sm = summ[-1]
        print(f"[{time.perf_counter() - t_all:5.0f} s] {lab:44s} median {sm['median_s']:6.2f} s worst "
              f"{sm['worst_s']:6.2f} s compile {sm['compile_s']:5.1f} s"
              f" err median {_pct(sm['median_err']):>8s} p90 {_pct(sm['p90_err']):>8s} success "
              f"{100 * sm['success']:3.0f}%" + (f" [{sm['warm_compiles']} compiles in warm reruns]"
                                                 if sm["warm_compiles"] else ""), flush=True)
    front = pareto([(s["median_s"], s["p90_err"]) for s in summ])
    i_rec = recommend(summ, front)
    base = settings[0]
    is_default = not args.quick and base.steps == defaults["steps"] and base.starts == defaults["starts"]
    i_default = 0 if is_default else None
    total = time.perf_counter() - t_all
    stamp = machine_stamp()
    title = (f"fitting settings, {args.problems} problems, {args.views} views, {E}^2, noise {args.noise:g}"
             + (" (QUICK: meaningless)" if args.quick else "") + "\n" + "\n".join(textwrap.wrap(stamp, 110)))
    plot(os.path.join(args.out, "fitting_pareto.png"), labels, summ, front, i_default, i_rec,
         [s.axis for s in settings], title)
    with open(os.path.join(args.out, "fitting_pareto.md"), "w") as f:
        f.write(markdown(args, command, stamp, settings, labels, summ, front, i_default, i_rec, refs, pbs, defaults,
                         total))
    with open(os.path.join(args.out, "fitting_pareto.json"), "w") as f:
        json.dump({"machine": stamp, "command": command, "quick": args.quick, "library_defaults": defaults,
                   "evaluation_resolution": E, "noise": args.noise, "views": args.views,
                   "references": refs, "total_s": total,
                   "settings": [dict(dataclasses.asdict(s), label=lab, summary=sm, on_front=fr, problems=rows)
                                for s, lab, sm, fr, rows in zip(settings, labels, summ, front, all_rows)],
                   "recommended": labels[i_rec], "default": None if i_default is None else labels[i_default]},
                  f, indent=1, default=float)
    print(f"front: {[labels[i] for i in range(len(settings)) if front[i]]}")
    print(f"recommended: {labels[i_rec]}; default {'n/a (quick)' if i_default is None else labels[i_default]}"
          f"{'' if i_default is None else (' on front' if front[i_default] else ' NOT on front')}")
    print(f"wrote {args.out}/fitting_pareto.md, .json, .png in {total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

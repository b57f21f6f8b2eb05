"""Run jaxshade and the peer renderers on the same workload, each in its own process and venv.

    python benchmarks/peers/run_all.py [--quick] [--peers jaxshade,deodr,...] [--out benchmarks/results/peers.md]
    make bench-peers

Installs the peers first if needed (``setup.sh``: one virtual environment each under
benchmarks/.peers/, git-ignored), then runs ``peer_<name>.py`` of every peer in that peer's python
(jaxshade's in this python, the project's .venv), collects their JSON documents and writes a
markdown table (warm ms, ratios jaxshade / peer, first-call seconds, fitting step, image
cross-check) and the JSON, both stamped with the machine. ``--quick``: one workload per peer,
2 repeats, written to out/peers_quick.* (not a result: timings of a smoke run).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
ENVS = os.path.join(os.path.dirname(HERE), ".peers")
sys.path.insert(0, os.path.dirname(HERE))
from _common import machine_stamp, md_table, write_report  # noqa: E402

sys.path.insert(0, HERE)
import workload as W  # noqa: E402

#: name -> (column title, what it is)
PEERS = {
    "jaxshade": ("jaxshade", "this project: hard path with a plan, phong shader, float32, jitted; default "
                 "cull_backfaces='auto', which skips back faces here (exact: a closed sphere seen from outside)"),
    "jaxshade_nocull": ("jaxshade, cull_backfaces=False", "the same drawing every face (same image); hard-path "
                        "workloads only"),
    "jaxshade_gouraud": ("jaxshade, gouraud", "the same with shader='gouraud': Phong lit per vertex and "
                         "interpolated, DEODR's model (the like-for-like comparison with DEODR); hard-path "
                         "workloads only"),
    "moderngl": ("OpenGL on CPU (moderngl + Mesa llvmpipe)", "non-differentiable OpenGL rasterizer, "
                 "per-pixel Phong in GLSL; the practical ceiling for plain forward rendering"),
    "deodr": ("DEODR 0.2.3", "C++ rasterizer with a hand-written adjoint, float64, back faces culled "
              "(backface_culling=True, which DEODR requires for gradients); Gouraud only: "
              "Phong evaluated per vertex (NumPy, with its adjoint), colors interpolated affinely"),
    "mitsuba": ("Mitsuba 3.9.1 (llvm_ad_rgb)", "ray tracer (direct integrator, 1 spp), physically based "
                "diffuse + Beckmann material approximating Phong, no ambient"),
    "pytorch3d": ("PyTorch3D", "not installable from the registries"),
    "jaxrenderer": ("jaxrenderer 0.3.2", "every pixel against every triangle, custom per-pixel Phong shader"),
}
RUNNABLE = ("jaxshade", "jaxshade_nocull", "jaxshade_gouraud", "moderngl", "deodr", "mitsuba", "jaxrenderer")
#: run in this python, by peer_jaxshade.py, with these environment settings
OURS = {"jaxshade": {}, "jaxshade_nocull": {"JAXSHADE_PEER_NOCULL": "1"},
        "jaxshade_gouraud": {"JAXSHADE_PEER_SHADER": "gouraud"}}
NOT_APPLICABLE = {"moderngl": "n/a (not differentiable)", "mitsuba": "n/a (no soft rasterizer)",
                  "jaxrenderer": "n/a (no soft rasterizer)", "deodr": "n/a", "jaxshade_nocull": "(hard path only)"}
BY_DESIGN = {
    "jaxshade_nocull": "same renderer drawing back faces too: identical by construction for a closed sphere",
    "jaxshade_gouraud": "Phong lit per vertex and interpolated (Gouraud) instead of per pixel, as DEODR",
    "moderngl": "same model; 8-bit framebuffer (quantization <= 0.002)",
    "deodr": "Phong lit per vertex and interpolated (Gouraud) instead of per pixel",
    "mitsuba": "different material (diffuse + Beckmann lobes), no ambient, inverse-square light falloff, "
               "Monte Carlo noise (check image 64 spp), antialiased edges",
    "jaxrenderer": "same model; pixel centers / edge rule differ (silhouette pixels)",
}
DRJIT_LLVM = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"


def peer_python(peer: str) -> str:
    return sys.executable if peer in OURS else os.path.join(ENVS, peer, "bin", "python")


def install_status(peer: str):
    """None when installed, else the reason (first lines of the install error)."""
    if peer in OURS:
        return None
    err = os.path.join(ENVS, f"{peer}.error")
    if os.path.exists(err):
        with open(err) as f:
            lines = [ln.strip() for ln in f if ln.strip() and not ln.startswith("WARNING")]
        return "install failed: " + (lines[-1] if lines else "see " + err)
    env = os.path.join(ENVS, peer)
    if not any(n.startswith(".ok-") for n in (os.listdir(env) if os.path.isdir(env) else [])):
        return "not installed"
    return None


def run_peer(peer, args, images, logdir):
    out = os.path.join(logdir, f"{peer}.json")
    script = "jaxshade" if peer in OURS else peer
    cmd = [peer_python(peer), os.path.join(HERE, f"peer_{script}.py"), "--images", images, "--out", out]
    if args.quick:
        cmd.append("--quick")
    if args.repeats:
        cmd += ["--repeats", str(args.repeats)]
    env = dict(os.environ)
    env.setdefault("DRJIT_LIBLLVM_PATH", DRJIT_LLVM)
    if peer in OURS:
        env["PYTHONPATH"] = ROOT  # its runner imports fitting/
        env.update({"JAXSHADE_PEER_NOCULL": "0", "JAXSHADE_PEER_SHADER": "phong", **OURS[peer]})
    t = time.perf_counter()
    print(f"== {peer}: {' '.join(cmd[:2])}", flush=True)
    tail, killed = [], threading.Event()
    with open(os.path.join(logdir, f"{peer}.log"), "w") as log:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        watchdog = threading.Timer(args.timeout, lambda: (killed.set(), proc.kill()))
        watchdog.start()
        try:
            for line in proc.stderr:  # progress lines as they come; everything to the log
                log.write(line)
                if line.startswith(f"[{peer}]") or "Error" in line:
                    tail.append(line.rstrip())
                    print(tail[-1], flush=True)
            rc = proc.wait()
        finally:
            watchdog.cancel()
    if killed.is_set():
        return {"error": f"timed out after {args.timeout} s"}
    if rc != 0 or not os.path.exists(out):
        return {"error": f"exit code {rc}: " + (tail[-1] if tail else "no output")}
    with open(out) as f:
        doc = json.load(f)
    doc["wall_s"] = time.perf_counter() - t
    return doc


def fmt_ms(ms: float) -> str:
    return f"{ms / 1e3:.2f} s" if ms >= 1000 else f"{ms:.1f} ms" if ms >= 10 else f"{ms:.2f} ms"


def cell(peer, key, docs, status):
    if peer == "pytorch3d":
        return "not installable from the registries"
    if status.get(peer):
        return status[peer]
    doc = docs.get(peer, {})
    if "error" in doc:
        return "error (see notes)"
    if key in doc.get("workloads", {}):
        return fmt_ms(doc["workloads"][key]["ms"])
    if key in doc.get("errors", {}):
        return "error (see notes)"
    if key in doc.get("skipped", []):
        if peer == "jaxrenderer" and key.startswith(("forward", "fwd+bwd")):
            return "— (pixels x triangles)"
        return NOT_APPLICABLE.get(peer, "n/a")
    return "not run"


def ms_of(docs, peer, key):
    return docs.get(peer, {}).get("workloads", {}).get(key, {}).get("ms")


def cross_check(images, peers):
    ref_path = os.path.join(images, "jaxshade.npy")
    if not os.path.exists(ref_path):
        return [], "no jaxshade image"
    ref = np.load(ref_path)
    cov_ref = (np.abs(ref - W.BACKGROUND) > 1e-3).any(-1)
    rows = []
    for p in peers:
        path = os.path.join(images, f"{p}.npy")
        if p == "jaxshade" or not os.path.exists(path):
            continue
        img = np.load(path)
        cov = (np.abs(img - W.BACKGROUND) > 1e-3).any(-1)
        both = cov & cov_ref
        d = np.abs(img - ref)
        rows.append((PEERS[p][0], f"{d[both].mean():.4f}", f"{d.mean():.4f}", f"{cov_ref.mean():.3f}",
                     f"{cov.mean():.3f}", f"{both.mean():.3f}", BY_DESIGN.get(p, "")))
    return rows, None


def grad_check(docs):
    ref = docs.get("jaxshade", {}).get("workloads", {}).get(W.GRAD_KEY, {}).get("grad")
    rows = []
    if ref is None:
        return rows
    ref = np.asarray(ref)
    for p, doc in docs.items():
        g = doc.get("workloads", {}).get(W.GRAD_KEY, {}).get("grad")
        if p == "jaxshade" or g is None:
            continue
        g = np.asarray(g)
        m = np.ones(13, bool) if p != "mitsuba" else np.arange(13) > 0  # Mitsuba has no ka (no ambient)
        cos = float(np.dot(g[m], ref[m]) / (np.linalg.norm(g[m]) * np.linalg.norm(ref[m]) + 1e-30))
        four = [" ".join(f"{x:.2e}" for x in v[:4]) for v in (g, ref)]
        rows.append((PEERS[p][0], f"{cos:.3f}", *four))
    return rows


def report(docs, status, images, args, stamp, total_s):
    cols = [p for p in PEERS if p in args.peers or p == "pytorch3d"]
    keys = [k for k, kind, _, _ in W.WORKLOADS if kind != "fit step"]
    if args.quick:
        keys = [k for k in keys if k in W.QUICK_KEYS]
    t_rows = [[k] + [cell(p, k, docs, status) for p in cols] for k in keys]
    times = md_table(["workload"] + [PEERS[p][0] for p in cols], t_rows)
    others = [p for p in cols if p not in ("jaxshade", "pytorch3d")]
    r_rows = []
    for k in keys:
        js_ms = ms_of(docs, "jaxshade", k)
        r_rows.append([k] + [f"{js_ms / ms_of(docs, p, k):.3g}" if js_ms and ms_of(docs, p, k) else "" for p in others])
    ratio_cols = [f"jaxshade / {PEERS[p][0]}" for p in others]
    if "jaxshade_gouraud" in cols and "deodr" in cols:  # the same shading model on both sides
        ratio_cols.append(f"like for like: {PEERS['jaxshade_gouraud'][0]} / {PEERS['deodr'][0]}")
        for row, k in zip(r_rows, keys):
            a, b = ms_of(docs, "jaxshade_gouraud", k), ms_of(docs, "deodr", k)
            row.append(f"{a / b:.3g}" if a and b else "")
    ratios = md_table(["workload"] + ratio_cols, r_rows)
    f_rows = [[k] + [f"{docs[p]['workloads'][k]['first_s']:.2f}" if ms_of(docs, p, k) else "" for p in cols
                     if p != "pytorch3d"] for k in keys]
    firsts = md_table(["workload"] + [PEERS[p][0] for p in cols if p != "pytorch3d"], f_rows)
    fit_rows = []
    for k, kind, _sub, _res in W.WORKLOADS:
        fit = ms_of(docs, "jaxshade", k) if kind == "fit step" else None
        if fit is None:
            continue
        fb = k.replace("fit step", "fwd+bwd")
        fracs = [f"{fit / ms_of(docs, p, fb):.3f}" if ms_of(docs, p, fb) else "" for p in ["jaxshade"] + others
                 if p != "moderngl"]
        fit_rows.append([k.replace("fit step ", ""), fmt_ms(fit)] + fracs)
    fit_tab = md_table(["workload", "jaxshade fit step"] + [f"/ {PEERS[p][0]} fwd+bwd" for p in ["jaxshade"] + others
                                                          if p != "moderngl"], fit_rows) if fit_rows else ""
    x_rows, x_err = cross_check(images, cols)
    xcheck = md_table(["peer", "mean abs diff (pixels both cover)", "mean abs diff (all pixels)", "covered: jaxshade",
                       "covered: peer", "covered: both", "differences by design"], x_rows) if x_rows else (x_err or "")
    g_rows = grad_check(docs)
    gcheck = md_table(["peer", "cosine to jaxshade's gradient (13 params)", "peer d/d(ka, kd, ks, n)",
                       "jaxshade d/d(ka, kd, ks, n)"], g_rows) if g_rows else ""
    notes = []
    for p in cols:
        what = PEERS[p][1]
        doc = docs.get(p, {})
        if status.get(p):
            notes.append(f"* **{PEERS[p][0]}**: {status[p]}.")
            continue
        if p == "pytorch3d":
            probe = os.path.join(ENVS, "pytorch3d.txt")
            msg = open(probe).read().strip() if os.path.exists(probe) else "not installable from the registries"
            notes.append(f"* **PyTorch3D**: PyPI has neither a Linux wheel for Python 3.11 nor a source archive; "
                         f"`pip download --no-deps pytorch3d`: {msg}")
            continue
        vers = ", ".join(f"{a} {b}" for a, b in doc.get("versions", {}).items())
        notes.append(f"* **{PEERS[p][0]}** ({vers}): {what}. Run: {doc.get('wall_s', 0):.0f} s.")
        for k, e in doc.get("errors", {}).items():
            notes.append(f"  * error in {k}: `{e}`")
        if "error" in doc:
            notes.append(f"  * runner failed: `{doc['error']}`")
    computes = {}
    for p, d in docs.items():
        for k, r in d.get("workloads", {}).items():
            kind = next(kd for name, kd, _, _ in W.WORKLOADS if name == k)
            kinds = computes.setdefault((p, r["computes"]), [])
            kinds += [kind] if kind not in kinds else []
    comp_lines = "\n".join(f"* {PEERS[p][0]}, {' / '.join(ks)}: {c}" for (p, c), ks in computes.items())
    repeats = {d.get("repeats") for d in docs.values() if "repeats" in d}
    calls = [r["calls"] for d in docs.values() for r in d.get("workloads", {}).values() if "calls" in r]
    span = f"{min(calls)}-{max(calls)}" if calls else "/".join(str(r) for r in sorted(repeats))
    intro = (("**QUICK RUN** (smoke test: one workload per peer, 2 repeats; timings are not results).\n\n"
              if args.quick else "") +
             (f"Command: `python benchmarks/peers/run_all.py --peers {','.join(args.peers)}`"
              if args.peers != list(RUNNABLE) else "Command: `make bench-peers` (`python benchmarks/peers/run_all.py`)")
             + f"; total {total_s:.0f} s. "
             f"Every peer runs all its workloads in one process, in its own virtual environment; each number is "
             f"the median of {span} warm calls (at least {'/'.join(str(r) for r in sorted(repeats))}, then as many "
             f"as fit in {W.TIME_BUDGET_S:g} s, at most {W.MAX_CALLS}; first call excluded and listed separately). "
             "Workload (benchmarks/peers/workload.py): icospheres of radius 1 (5120, 20480, "
             "81920 triangles) with smooth vertex colors, Phong ka 0.2, kd 0.7, ks 0.5, n 20, three point lights, "
             "camera at (0, 0, 3) looking at the origin, vertical FOV 45 degrees; fwd+bwd = image MSE against the "
             "true render and its gradient w.r.t. (ka, kd, ks, n, three light positions), from perturbed values. "
             "'n/a': the peer has no such mode; '—': not run (jaxrenderer's cost grows with pixels x triangles: "
             "tens of seconds per call).")
    body = "\n\n".join([
        "## Warm time per call", times,
        "## Ratio jaxshade / peer (below 1: jaxshade is faster)", ratios,
        "## Fitting step with fixed geometry (deferred shading), as a fraction of each fwd+bwd", fit_tab or "not run",
        "## First call (compile / first run), seconds", firsts,
        "## What each computes", comp_lines,
        f"## Cross-check: {W.CHECK_KEY} image of each peer against jaxshade's", xcheck,
        f"Gradient of {W.GRAD_KEY} (Mitsuba: Monte Carlo gradient of a 1-spp image, different material, no ka)",
        gcheck or "not run",
        "## Notes", "\n".join(notes)])
    return intro, body


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one workload per peer, 2 repeats (smoke test)")
    ap.add_argument("--peers", default=",".join(RUNNABLE), help=f"comma-separated subset of {','.join(RUNNABLE)}")
    ap.add_argument("--repeats", type=int, default=None, help="minimum warm calls per workload (default 5; quick 2)")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per peer process")
    ap.add_argument("--out", default=None, help="markdown report (json beside it); default "
                    "benchmarks/results/peers.md, quick: out/peers_quick.md")
    ap.add_argument("--skip-setup", action="store_true", help="do not run setup.sh")
    args = ap.parse_args(argv)
    args.peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    unknown = set(args.peers) - set(RUNNABLE)
    if unknown:
        ap.error(f"unknown peers {sorted(unknown)}; choose from {RUNNABLE}")
    out = args.out or os.path.join(ROOT, "out", "peers_quick.md") if args.quick else (
        args.out or os.path.join(ROOT, "benchmarks", "results", "peers.md"))
    t0 = time.perf_counter()
    installable = [p for p in args.peers if p not in OURS]
    if not args.skip_setup:
        subprocess.run(["bash", os.path.join(HERE, "setup.sh")] + installable, check=False)
    status = {p: install_status(p) for p in args.peers}
    stamp = machine_stamp()
    print(stamp, flush=True)
    docs = {}
    with tempfile.TemporaryDirectory(prefix="jaxshade-peers-") as tmp:
        images = os.path.join(tmp, "images")
        os.makedirs(images)
        for p in args.peers:
            if status[p]:
                print(f"== {p}: {status[p]}", flush=True)
                continue
            docs[p] = run_peer(p, args, images, tmp)
        intro, body = report(docs, status, images, args, stamp, time.perf_counter() - t0)
    title = "Peers: jaxshade against other renderers on the same CPU" + (" (QUICK RUN)" if args.quick else "")
    write_report(out, title, stamp, intro, body)
    with open(os.path.splitext(out)[0] + ".json", "w") as f:
        json.dump({"machine": stamp, "quick": args.quick, "install": status, "peers": docs}, f, indent=1)
    print(f"wrote {out} and {os.path.splitext(out)[0]}.json ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

"""The peers' workload, shared by every runner (NumPy only: each runner imports it by path in its own venv).

Icospheres of radius 1 (4, 5, 6 subdivisions: 5120, 20480, 81920 triangles; the
same vertices and faces as ``trimesh.creation.icosphere``) with smooth
per-vertex colors, Phong material ka 0.2, kd 0.7, ks 0.5, n 20, three point
lights without attenuation, ambient intensity 1, white background, camera at
(0, 0, 3) looking at the origin (up +y), vertical field of view 45 degrees,
square images. Backward: the mean squared error between the render with the
perturbed parameters (ka, kd, ks, n, three light positions) and the render with
the true ones; gradient with respect to those 13 numbers.

Also here: the timing rule every runner uses (:func:`time_calls`) and the
command line / JSON output every runner shares (:func:`runner_main`).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import traceback

import numpy as np

MATERIAL = {"ka": 0.2, "kd": 0.7, "ks": 0.5, "n": 20.0}
PERTURBED = {"ka": 0.25, "kd": 0.6, "ks": 0.4, "n": 24.0}
LIGHT_POSITIONS = np.array([[2.0, 2.0, 3.0], [-3.0, 1.0, 2.0], [0.0, -3.0, 2.0]])
LIGHT_POSITIONS_PERTURBED = LIGHT_POSITIONS + np.array([[0.2, -0.1, 0.1], [0.1, 0.2, -0.1], [-0.2, 0.1, 0.1]])
LIGHT_INTENSITIES = np.array([[0.8, 0.8, 0.8], [0.5, 0.2, 0.2], [0.2, 0.3, 0.6]])
AMBIENT = 1.0
BACKGROUND = np.ones(3)
EYE, TARGET, UP = np.array([0.0, 0.0, 3.0]), np.zeros(3), np.array([0.0, 1.0, 0.0])
FOV_Y_DEG = 45.0
#: order of the 13 gradient entries
GRAD_NAMES = ("ka", "kd", "ks", "n") + tuple(f"light{j}.{c}" for j in range(3) for c in "xyz")

SUBDIVISIONS = {4: "5k", 5: "20k", 6: "80k"}
#: (key, kind, subdivisions, resolution) in table order; kind in forward, fwd+bwd, soft forward, soft fwd+bwd, fit step
WORKLOADS = [(f"forward {SUBDIVISIONS[s]} {r}^2", "forward", s, r) for s in (4, 5, 6) for r in (256, 512)]
WORKLOADS += [(f"fwd+bwd {SUBDIVISIONS[s]} {r}^2", "fwd+bwd", s, r) for s, r in ((4, 256), (5, 512), (6, 512))]
WORKLOADS += [(f"soft {k} {SUBDIVISIONS[s]} {r}^2", f"soft {k}", s, r) for k in ("forward", "fwd+bwd")
              for s, r in ((4, 256), (5, 512), (6, 512))]
WORKLOADS += [(f"fit step {SUBDIVISIONS[s]} {r}^2", "fit step", s, r) for s, r in ((4, 256), (5, 512), (6, 512))]
CHECK_KEY = "forward 5k 256^2"  # the workload whose image is saved for the cross-check
GRAD_KEY = "fwd+bwd 5k 256^2"  # the workload whose gradient is reported
QUICK_KEYS = (CHECK_KEY,)

_ICO_V = np.array([[-1, 1, 0], [1, 1, 0], [-1, -1, 0], [1, -1, 0], [0, -1, 1], [0, 1, 1], [0, -1, -1], [0, 1, -1],
                   [1, 0, -1], [1, 0, 1], [-1, 0, -1], [-1, 0, 1]], float)
_ICO_F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                   [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
                   [6, 2, 10], [8, 6, 7], [9, 8, 1]])


def icosphere(subdivisions: int):
    """Vertices float64 [V, 3] (radius 1) and faces int32 [F, 3] (counter-clockwise seen from outside)."""
    phi = (1 + 5 ** 0.5) / 2
    v = np.concatenate([_ICO_V[:4] * [1, phi, 0], _ICO_V[4:8] * [0, 1, phi], _ICO_V[8:] * [phi, 0, 1]])
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    f = _ICO_F.copy()
    for _ in range(subdivisions):
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # [F, 3]: midpoints of edges (a,b), (b,c), (c,a)
        v = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
        v = v / np.linalg.norm(v, axis=1, keepdims=True)
    return v, f.astype(np.int32)


def vertex_colors(verts):
    """Smooth per-vertex colors: 0.5 + 0.5 (x, y, -z), clipped to [0, 1]."""
    return np.clip(0.5 + 0.5 * np.stack([verts[:, 0], verts[:, 1], -verts[:, 2]], 1), 0.0, 1.0)


def vertex_normals(verts, faces):
    """Classic rule: n_f = normalize(B - A) x normalize(C - A), summed per vertex, normalized."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    w = (c - a) / np.linalg.norm(c - a, axis=1, keepdims=True)
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, faces[:, k], np.cross(u, w))
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def look_at(eye=EYE, target=TARGET, up=UP):
    """World-to-camera rotation (rows: right, down, forward); X_cam = R (X - eye)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def focal_px(res: int) -> float:
    """Focal length in pixels of the square image of ``res`` pixels."""
    return 0.5 * res / np.tan(np.radians(FOV_Y_DEG) / 2)


def params_vector(material, light_positions):
    """The 13 parameters in :data:`GRAD_NAMES` order."""
    return np.concatenate([[material[k] for k in ("ka", "kd", "ks", "n")], np.asarray(light_positions).ravel()])


#: warm calls go on past the requested minimum while they fit in this many seconds, up to MAX_CALLS:
#: on a shared machine the median of 5 calls moved by up to 2x between runs
TIME_BUDGET_S = 2.0
MAX_CALLS = 25
#: warm calls made by the latest :func:`time_calls` (read by :func:`runner_main` for the report)
last_calls = 0


def time_calls(fn, repeats: int):
    """Call ``fn`` (which must return only when its result is ready) once cold, then warm: at least
    ``repeats`` times, and more (up to :data:`MAX_CALLS`) while the warm calls fit in :data:`TIME_BUDGET_S`.

    Returns (first-call seconds, median warm ms, result of the first call).
    """
    global last_calls
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    ts = []
    while len(ts) < repeats or (len(ts) < MAX_CALLS and sum(ts) + statistics.median(ts) < TIME_BUDGET_S):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    last_calls = len(ts)
    return first, 1e3 * statistics.median(ts), out


def runner_main(peer: str, run, supports, versions, argv=None):
    """Shared command line of the runners: run every supported workload in this process, print one JSON.

    ``run(kind, subdivisions, resolution, repeats) -> dict`` with at least ``ms``, ``first_s`` and
    ``computes``; it may add ``image`` (the forward render, float [M, N, 3]) and ``grad`` (13 numbers).
    ``supports(key) -> bool``. ``versions``: {package: version}.
    """
    ap = argparse.ArgumentParser(description=f"{peer} on the peers' workload (one JSON document on stdout)")
    ap.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK_KEYS)}, 2 repeats")
    ap.add_argument("--repeats", type=int, default=None, help="minimum warm calls per workload (default 5; quick 2)")
    ap.add_argument("--only", default=None, help="comma-separated workload keys")
    ap.add_argument("--images", default=None, help=f"folder to save the {CHECK_KEY} image as <peer>.npy")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    repeats = args.repeats or (2 if args.quick else 5)
    if args.quick:  # a smoke test: exactly the minimum
        global MAX_CALLS
        MAX_CALLS = repeats
    keys = [k.strip() for k in args.only.split(",")] if args.only else (QUICK_KEYS if args.quick else None)
    doc = {"peer": peer, "versions": versions, "python": platform.python_version(), "repeats": repeats,
           "workloads": {}, "skipped": [], "errors": {}}
    t0 = time.perf_counter()
    for key, kind, sub, res in WORKLOADS:
        if keys is not None and key not in keys:
            continue
        if not supports(key):
            doc["skipped"].append(key)
            continue
        print(f"[{peer}] {key} ...", file=sys.stderr, flush=True)
        try:
            r = run(kind, sub, res, repeats)
            r.setdefault("calls", last_calls)
        except Exception as e:  # one failing workload does not lose the others
            doc["errors"][key] = f"{type(e).__name__}: {e}"
            traceback.print_exc(file=sys.stderr)
            continue
        image = r.pop("image", None)
        if image is not None and key == CHECK_KEY and args.images:
            os.makedirs(args.images, exist_ok=True)
            np.save(os.path.join(args.images, f"{peer}.npy"), np.asarray(image, np.float32))
        if "grad" in r:
            r["grad"] = [float(g) for g in np.asarray(r["grad"]).ravel()]
        doc["workloads"][key] = r
        print(f"[{peer}] {key}: {r['ms']:.1f} ms warm, first call {r['first_s']:.2f} s", file=sys.stderr, flush=True)
    doc["seconds"] = time.perf_counter() - t0
    text = json.dumps(doc, indent=1)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)
    return doc

"""Many meshes in one process: pose fits of N different generated meshes, one after another, with the process's
memory mappings and resident memory after each (issue 23: a long-lived process must stay alive).

    python benchmarks/many_meshes.py                        # 20 meshes at 32^2, jaxshade's release threshold
    python benchmarks/many_meshes.py --meshes 100 --release-mappings 8000

Each mesh is a latitude-longitude sphere of its own size (rows x columns differ, so every mesh compiles its
own programs), bent by random low-frequency bumps and vertex-colored; the target is its hard render after a
random pose change of 1-4 degrees, and the fit is a pose fit with the fitter's defaults but no restarts and
no report; it succeeds when every pose coordinate is within :data:`RECOVERED` of the truth. Every compiled
XLA:CPU program keeps memory mappings while it is cached; fits release the process's programs
(``jaxshade.release_programs``) once it holds more than ``jaxshade._jit.RELEASE_MAPPINGS`` (``--release-mappings``
sets it). Prints one JSON line per fit, then a summary line:
{"fits", "failed", "mappings_max", "mappings_last", "rss_mb_max", "releases", "seconds"}.
``tests/test_compile_budget.py`` runs it with 20 meshes and asserts the bounds.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


#: a fit succeeds when every pose coordinate (radians, bounding radii) ends within this of the truth (the
#: changes are 0.017-0.07 rad and about 0.02 radii; converged fits end near 1e-7)
RECOVERED = 1e-4


def rss_mb() -> float | None:
    """This process's resident memory in MiB (Linux), else None."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def mesh_scene(k: int, res: int):
    """The k-th generated scene: a (6 + k % 7) x (10 + k) sphere, bumped and colored (its camera frames it)."""
    import jaxshade as js

    rng = np.random.default_rng(k)
    v, f, _ = js.uv_sphere(rows=6 + k % 7, cols=10 + k, dtype=np.float64)
    a = rng.uniform(0.1, 0.25, size=3)
    v = v * (1 + a[0] * np.sin(3 * v[:, :1] + k) * np.cos(2 * v[:, 1:2]) + a[1] * v[:, 2:3] ** 2)
    v = v * np.array([1.2, 1.0, 0.8]) * (1 + a[2])
    col = 0.5 + 0.4 * np.stack([np.sin(4 * v[:, 0]), np.cos(3 * v[:, 1]), np.sin(5 * v[:, 2])], -1)
    mesh = js.Mesh(verts=v.astype(np.float32), faces=np.asarray(f), colors=col.astype(np.float32))
    cam = js.Camera(eye=(0.8, 1.2, 4.5), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), focal=2.0, sensor=(1.5, 1.5),
                    resolution=(res, res))
    return js.Scene(mesh=mesh, camera=cam, lights=js.PointLights(positions=[[2.0, 3.0, 4.0]],
                                                                 intensities=[[1.0, 1.0, 1.0]]),
                    material=js.Material(ka=0.2, kd=0.7, ks=0.3, n=20.0))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=int, default=20)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--release-mappings", type=int, default=None)
    args = ap.parse_args(argv)

    import fitting
    import jaxshade as js
    from fitting import problems
    from jaxshade import _jit

    if args.release_mappings is not None:
        _jit.RELEASE_MAPPINGS = int(args.release_mappings)
    releases = []
    real = _jit.release_programs

    def counted(**kw):
        out = real(**kw)
        releases.append(out)
        return out

    _jit.release_programs = counted
    t0 = time.perf_counter()
    rows = []
    for k in range(args.meshes):
        sc = mesh_scene(k, args.resolution)
        t = time.perf_counter()
        row = {"mesh": k, "faces": int(sc.mesh.num_faces)}
        try:
            pb = problems.geometry_problem(sc, "pose", np.random.default_rng(100 + k), noise=0.0)
            r = fitting.fit(pb.start, pb.target, free=("pose",), shader=pb.shader, restarts=0, report=False)
            err = float(np.max(np.abs(np.asarray(r.physical["pose"], np.float64) - np.asarray(pb.truth))))
            row.update(ok=bool(err < RECOVERED), pose_error=err)
        except Exception as e:  # noqa: BLE001 (reported, counted as a failure)
            row.update(ok=False, error=f"{type(e).__name__}: {e}"[:300])
        m = _jit.memory_mappings()
        row.update(seconds=time.perf_counter() - t, mappings=None if m is None else m[0], rss_mb=rss_mb(),
                   releases=len(releases))
        rows.append(row)
        print(json.dumps(row), flush=True)
    maps = [r["mappings"] for r in rows if r["mappings"] is not None]
    rss = [r["rss_mb"] for r in rows if r["rss_mb"] is not None]
    summary = {"fits": len(rows), "failed": sum(not r["ok"] for r in rows), "mappings_max": max(maps, default=None),
               "mappings_last": maps[-1] if maps else None, "rss_mb_max": max(rss, default=None),
               "releases": len(releases), "release_mappings": _jit.RELEASE_MAPPINGS,
               "seconds": time.perf_counter() - t0, "jaxshade": js.__version__}
    print(json.dumps(summary), flush=True)
    return summary


if __name__ == "__main__":
    main()

"""Scaling out: batched render and fit-batch throughput on 1, 2, 4 devices and 1, 2 processes.

    python benchmarks/scaling_out.py            # full run (the lead's quiet machine)
    python benchmarks/scaling_out.py --quick    # tiny sizes, checks the script (results not a measurement)

Configurations (each a fresh interpreter, so that XLA_FLAGS applies):

* 1, 2, 4 devices: one process with ``--xla_force_host_platform_device_count=D``;
  the batch axis is sharded over the D devices (:func:`jaxshade.batch.batch_mesh`).
* 2 processes: :func:`jaxshade.batch.launch_local` starts two ``jax.distributed``
  processes on 127.0.0.1 (gloo), one device each; each takes its round-robin share.

Workloads: render = :func:`jaxshade.render_cameras_numpy` of the icosphere scene
(``benchmarks/_common.sphere_scene``) from an orbit of cameras (hard path,
phong); fit = :func:`fitting.batch.fit_batch` of synthetic problems
(:func:`fitting.problems.make_problem`, icosphere, one view, one light). Each is
run once to compile, then timed warm; the throughput of a multi-process run is
the total over the slowest process's time. Peak RSS of each worker and the
XLA memory analysis of the render program are reported. Forced host devices
share the same CPU cores: on CPU they show the overhead and the parallel
efficiency of the sharded program, not more hardware.

Writes ``benchmarks/results/scaling_out.md`` + ``.json`` (``--quick``: ``scaling_out_quick.*``), stamped
with :func:`_common.machine_stamp`.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)

FULL = dict(cams=256, res=64, subdiv=3, problems=16, fit_res=32, steps=100, starts=8, refine=10)
QUICK = dict(cams=16, res=32, subdiv=2, problems=4, fit_res=16, steps=10, starts=4, refine=3)


# ----------------------------------------------------------------------------- worker
def _cameras(scene, n):
    import dataclasses

    import numpy as np

    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = np.stack([3 * np.sin(t), 0.8 * np.sin(3 * t), 3 * np.cos(t)], 1).astype(np.float32)
    return [dataclasses.replace(scene.camera, eye=e) for e in eyes]


def worker(args) -> None:
    if args.distributed:
        from jaxshade.batch import init_distributed

        init_distributed()
    import jax
    import numpy as np
    from _common import max_rss_mb, sphere_scene

    from fitting.batch import fit_batch
    from fitting.problems import make_problem
    from jaxshade.batch import process_share, render_cameras_numpy

    cfg = json.loads(args.config)
    index, count = jax.process_index(), jax.process_count()
    devs = jax.local_devices()
    scene = sphere_scene(cfg["subdiv"], cfg["res"])
    cams = _cameras(scene, cfg["cams"])
    mine = [cams[i] for i in process_share(len(cams), index, count)]
    pbs = [make_problem(100 + i, family="icosphere", resolution=(cfg["fit_res"],) * 2, views=1, num_lights=1)
           for i in process_share(cfg["problems"], index, count)]
    opts = dict(steps=cfg["steps"], starts=cfg["starts"], keep=cfg["starts"], refine=cfg["refine"])

    def barrier(name):
        if count > 1:
            from jax.experimental import multihost_utils as mh

            mh.sync_global_devices(name)

    t = time.perf_counter()
    _, plan = render_cameras_numpy(scene, mine, devices=devs, return_plan=True)
    render_compile = time.perf_counter() - t
    barrier("render")
    t = time.perf_counter()
    render_cameras_numpy(scene, mine, devices=devs)
    render_s = time.perf_counter() - t
    t = time.perf_counter()
    fit_batch(pbs, devices=devs, progress=False, **opts)
    fit_compile = time.perf_counter() - t
    barrier("fit")
    t = time.perf_counter()
    res = fit_batch(pbs, devices=devs, progress=False, **opts)
    fit_s = time.perf_counter() - t
    row = dict(process=index, processes=count, devices=len(devs), images=len(mine), render_s=render_s,
               render_first_s=render_compile, render_program_mb=plan.program_bytes / 2 ** 20, chunk=plan.chunk,
               problems=len(pbs), fit_s=fit_s, fit_first_s=fit_compile, rss_mb=max_rss_mb(),
               max_loss=max(float(r.loss) for r in res))
    rows = [row]
    if count > 1:
        from jax.experimental import multihost_utils as mh

        blob = np.frombuffer(json.dumps(row).encode().ljust(4096), np.uint8)
        rows = [json.loads(bytes(b).decode().strip()) for b in np.asarray(mh.process_allgather(blob))]
    if index == 0:
        with open(args.result, "w") as f:
            json.dump(rows, f)


# ----------------------------------------------------------------------------- orchestration
def _run(cfg, devices, processes, quick) -> dict:
    from jaxshade.batch import launch_local

    fd, result = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "--config", json.dumps(cfg), "--result", result]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    if devices > 1:
        env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    t = time.perf_counter()
    if processes > 1:
        rc = launch_local(processes, cmd + ["--distributed"], env=env, timeout=900)
    else:
        rc = subprocess.run(cmd, env=env, timeout=900).returncode
    wall = time.perf_counter() - t
    if rc != 0:
        raise SystemExit(f"worker failed ({devices} devices, {processes} processes): exit {rc}")
    with open(result) as f:
        rows = json.load(f)
    os.unlink(result)
    render_s = max(r["render_s"] for r in rows)
    fit_s = max(r["fit_s"] for r in rows)
    return dict(devices=devices, processes=processes, images=sum(r["images"] for r in rows),
                problems=sum(r["problems"] for r in rows), images_per_s=sum(r["images"] for r in rows) / render_s,
                problems_per_min=60 * sum(r["problems"] for r in rows) / fit_s,
                render_first_s=max(r["render_first_s"] for r in rows), fit_first_s=max(r["fit_first_s"] for r in rows),
                render_program_mb=max(r["render_program_mb"] for r in rows), chunk=rows[0]["chunk"],
                rss_mb=max(r["rss_mb"] for r in rows), max_loss=max(r["max_loss"] for r in rows), wall_s=wall,
                workers=rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (checks the script; not a measurement)")
    p.add_argument("--out", default=os.path.join(HERE, "results"), help="results folder")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--distributed", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--config", help=argparse.SUPPRESS)
    p.add_argument("--result", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    from _common import machine_stamp, md_table, write_report

    cfg = QUICK if args.quick else FULL
    rows = []
    for devices, processes in ((1, 1), (2, 1), (4, 1), (1, 2)):
        print(f"... {devices} device(s), {processes} process(es)", flush=True)
        rows.append(_run(cfg, devices, processes, args.quick))
    base = rows[0]
    table = md_table(
        ["devices x processes", "images/s (render)", "speed-up", "problems/min (fit-batch)", "speed-up",
         "first call s (render / fit)", "render program MB (per device)", "peak RSS MB"],
        [[f"{r['devices']} x {r['processes']}", f"{r['images_per_s']:.1f}",
          f"{r['images_per_s'] / base['images_per_s']:.2f}",
          f"{r['problems_per_min']:.1f}", f"{r['problems_per_min'] / base['problems_per_min']:.2f}",
          f"{r['render_first_s']:.1f} / {r['fit_first_s']:.1f}", f"{r['render_program_mb']:.1f}", f"{r['rss_mb']:.0f}"]
         for r in rows])
    intro = (("**QUICK MODE: tiny sizes, a check of the script, not a measurement.**\n\n" if args.quick else "")
             + f"Render: {cfg['cams']} cameras of the icosphere scene (subdivision {cfg['subdiv']}, "
               f"{cfg['res']}x{cfg['res']}, hard, phong), `jaxshade.render_cameras_numpy`, warm. "
               f"Fit: {cfg['problems']} "
               f"synthetic problems (icosphere, 1 view {cfg['fit_res']}x{cfg['fit_res']}, 1 light), "
               f"`fitting.batch.fit_batch` with steps={cfg['steps']}, starts={cfg['starts']}, refine={cfg['refine']}, "
               "warm (the first call, with compilation, is listed separately). 'D x P': D forced host devices per "
               "process (`--xla_force_host_platform_device_count`), P jax.distributed processes on 127.0.0.1. "
               "Forced host devices share the machine's cores.\n\nCommand: `python benchmarks/scaling_out.py"
               + (" --quick" if args.quick else "") + "`")
    name = "scaling_out_quick" if args.quick else "scaling_out"
    stamp = machine_stamp()
    write_report(os.path.join(args.out, name + ".md"), "Scaling out: devices and processes", stamp, intro, table)
    with open(os.path.join(args.out, name + ".json"), "w") as f:
        json.dump({"machine": stamp, "quick": args.quick, "config": cfg, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

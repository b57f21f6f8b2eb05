"""``jaxshade fit-batch``: fit a folder (or manifest) of problems, one result file per problem, resumable.

Registered by ``jaxshade.cli`` (extension module ``fitting.batch_cli``); imports
no JAX at import time.

On-disk problem format (``jaxshade-fit-problem/1``), one folder per problem::

    PROBLEMS/<name>/problem.json
    PROBLEMS/<name>/scene.npz         verts [V,3], faces [F,3] int, optional colors [V,3], uvs [T,2],
                                      face_uvs [F,3], texture [h,w,3], texture_wrap (str); light_positions [L,3]
                                      (initial values; ignored when free), light_intensities [L,3], ambient,
                                      background [3], ka, kd, ks, n (values of the parameters that are not free)
    PROBLEMS/<name>/target_0.npy      one target per camera: float [M,N,3] in [0,1] (.npy) or an image (PNG, 8/16 bit)

``problem.json``::

    {"format": "jaxshade-fit-problem/1", "name": "p000", "scene": "scene.npz",
     "cameras": [{"eye": [x,y,z], "target": [x,y,z], "up": [x,y,z], "focal": f, "sensor": [H,W],
                  "resolution": [M,N], "near": 0.01,
                  "principal": [px,py], "distortion": [k1,k2]}],   # optional: a calibrated camera
     "targets": ["target_0.npy"],
     "options": {"free": [...], "fixed": {...}, "seed": 0},     # optional: fit options of this problem
     "truth": {"ka": .., "kd": .., "ks": .., "n": .., "light_positions": [[..]],
               "light_intensities": [[..]], "ambient": ..}}       # optional: errors in the report

Paths are relative to the problem.json. The input is a folder of such folders
(sorted by name), one problem folder, or a manifest
``{"format": "jaxshade-fit-manifest/1", "problems": ["a/problem.json", "b", ...]}``.
``jaxshade fit-batch --make-synthetic N DIR`` writes N synthetic problems
(:mod:`fitting.problems`) and a manifest.

Outputs in ``--out DIR``: ``<name>.json`` per problem, written when that
problem finishes (temporary file + ``os.replace``: a result file is always
complete); ``fit-batch.log`` (one line per computed problem); ``summary.json``
(every result, once all are done). A rerun skips problems whose result exists
with the same fingerprint (problem.json + fit options), so an interrupted run
resumes where it stopped. SIGINT / SIGTERM stop cleanly: finished results are
already on disk, the running batch is abandoned (exit status 130 / 143); a
second SIGINT stops at once.

Processes: ``--distributed`` starts ``jax.distributed`` (see
:func:`jaxshade.batch.init_distributed`); each process fits its round-robin
share and process 0 gathers every record into ``summary.json`` (and writes
result files it does not see, when the output folder is not shared).
Locally: ``python -m jaxshade.batch -n 2 -- jaxshade fit-batch PROBLEMS --out OUT --distributed``.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import signal
import sys
import time
from typing import Any

from ._progress import add_progress_flag, progress_bar

__all__ = ["add_parser", "write_problem", "read_problem", "write_synthetic", "discover", "atomic_write_json",
           "run_batch", "FORMAT", "RESULT_FORMAT"]

FORMAT = "jaxshade-fit-problem/1"
MANIFEST_FORMAT = "jaxshade-fit-manifest/1"
RESULT_FORMAT = "jaxshade-fit-result/1"
_CAMERA_FIELDS = ("eye", "target", "up", "focal", "sensor")
#: written only where they differ from their defaults (a centered principal point, no distortion)
_CALIBRATION_FIELDS = ("principal", "distortion")
_TRUTH_FIELDS = ("ka", "kd", "ks", "n", "light_positions", "light_intensities", "ambient")
_VOLATILE = ("seconds", "timings", "finished_at", "process", "batch")  # fields that differ between equal runs

#: fit options of the command: (flag, type, default, help), as ``jaxshade fit``.
_OPTIMIZER = (("--steps", int, 200, "Adam steps"),
              ("--starts", int, 32, "multi-start: number of light-position starts"),
              ("--keep", int, 4, "starts kept after the exploration fifth of the steps"),
              ("--refine", int, 30, "Gauss-Newton iterations after Adam"),
              ("--lr", float, 0.05, "Adam peak learning rate"), ("--seed", int, 0, "seed of the random starts"))

_EPILOG = """\
examples:
  jaxshade fit-batch --make-synthetic 8 problems --resolution 32        # write 8 synthetic problems
  jaxshade fit-batch problems --out results --steps 100 --starts 8      # fit them (rerun to resume)
  jaxshade fit-batch problems/manifest.json --out results
  python -m jaxshade.batch -n 2 -- jaxshade fit-batch problems --out results --distributed
  srun -n 4 jaxshade fit-batch problems --out results --distributed     # a Slurm cluster
"""


# ----------------------------------------------------------------------------- files
def atomic_write_json(path: str, obj) -> None:
    """Write JSON so that ``path`` is either absent or complete: temp file in the same folder, fsync, os.replace."""
    d = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(d, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _listify(x):
    import numpy as np

    a = np.asarray(x)
    return a.item() if a.ndim == 0 else a.tolist()


def write_problem(folder: str, scene, cameras, targets, *, name: str | None = None, truth=None,
                  options: dict | None = None) -> str:
    """Write one problem in the on-disk format (see the module docstring); returns the problem.json path."""
    import numpy as np

    os.makedirs(folder, exist_ok=True)
    m = scene.mesh
    arrays = dict(verts=m.verts, faces=m.faces, light_positions=scene.lights.positions,
                  light_intensities=scene.lights.intensities, ambient=scene.ambient, background=scene.background,
                  ka=scene.material.ka, kd=scene.material.kd, ks=scene.material.ks, n=scene.material.n,
                  texture_wrap=np.asarray(m.texture_wrap))
    for k in ("colors", "uvs", "face_uvs", "texture"):
        if getattr(m, k) is not None:
            arrays[k] = getattr(m, k)
    np.savez(os.path.join(folder, "scene.npz"), **{k: np.asarray(v) for k, v in arrays.items()})
    tnames = []
    for v, img in enumerate(targets):
        tnames.append(f"target_{v}.npy")
        np.save(os.path.join(folder, tnames[-1]), np.asarray(img))
    cams = [dict({k: _listify(getattr(c, k)) for k in _CAMERA_FIELDS}, resolution=list(c.resolution), near=c.near,
                 **{k: _listify(getattr(c, k)) for k in _CALIBRATION_FIELDS
                    if getattr(c, k) is not None and np.any(np.asarray(getattr(c, k)) != 0)})
            for c in cameras]
    doc = {"format": FORMAT, "name": name or os.path.basename(os.path.abspath(folder)), "scene": "scene.npz",
           "cameras": cams, "targets": tnames}
    if options:
        doc["options"] = options
    if truth is not None:
        from .report import Truth

        t = Truth.of(truth)
        doc["truth"] = {k: _listify(getattr(t, k)) for k in _TRUTH_FIELDS}
    path = os.path.join(folder, "problem.json")
    atomic_write_json(path, doc)
    return path


def _target(path: str):
    import numpy as np

    if path.lower().endswith(".npy"):
        return np.load(path)
    from .cli import _read_image

    return _read_image(path)[0]  # (the encoding is the problem's option: problem.json states it)


def read_problem(path: str) -> dict:
    """problem.json (or its folder) -> {"name", "path", "kwargs": fit arguments (scene, targets, cameras,
    truth, options)}."""
    import numpy as np

    from jaxshade import Camera, Material, Mesh, PointLights, Scene, SceneError

    if os.path.isdir(path):
        path = os.path.join(path, "problem.json")
    with open(path, "rb") as f:
        raw = f.read()
    try:
        doc = json.loads(raw)
    except ValueError as e:
        raise SceneError(f"{path} is not JSON: {e}") from None
    if doc.get("format") != FORMAT:
        raise SceneError(f"{path}: format {doc.get('format')!r}, expected {FORMAT!r}")
    base = os.path.dirname(os.path.abspath(path))
    z = np.load(os.path.join(base, doc.get("scene", "scene.npz")))
    dt = z["verts"].dtype.type
    opt = {k: z[k] for k in ("colors", "uvs", "face_uvs", "texture") if k in z.files}
    mesh = Mesh(verts=z["verts"], faces=z["faces"], texture_wrap=str(z["texture_wrap"]) if "texture_wrap" in z.files
                else "repeat", **opt)
    cams = [Camera(**{k: np.asarray(c[k], dt) for k in _CAMERA_FIELDS},
                   **{k: np.asarray(c[k], dt) for k in _CALIBRATION_FIELDS if k in c},
                   resolution=tuple(c["resolution"]), near=float(c.get("near", 1e-2))) for c in doc["cameras"]]
    scene = Scene(mesh=mesh, camera=cams[0],
                  lights=PointLights(positions=z["light_positions"], intensities=z["light_intensities"]),
                  material=Material(**{k: z[k] for k in ("ka", "kd", "ks", "n") if k in z.files}),
                  ambient=z["ambient"], background=z["background"])
    targets = [_target(os.path.join(base, t)) for t in doc["targets"]]
    kwargs = dict(scene=scene, targets=targets, cameras=cams, **doc.get("options", {}))
    if "truth" in doc:
        from .report import Truth

        kwargs["truth"] = Truth.of(doc["truth"])
    return {"name": str(doc.get("name") or os.path.basename(base)), "path": path, "kwargs": kwargs}


def discover(path: str) -> list[str]:
    """problem.json paths of a folder of problem folders, one problem folder, or a manifest."""
    from jaxshade import SceneError

    if os.path.isdir(path):
        if os.path.isfile(os.path.join(path, "problem.json")):
            return [os.path.join(path, "problem.json")]
        found = sorted(os.path.join(path, d, "problem.json") for d in os.listdir(path)
                       if os.path.isfile(os.path.join(path, d, "problem.json")))
        if not found:
            raise SceneError(f"{path}: no problem folders (<name>/problem.json) found")
        return found
    if not os.path.isfile(path):
        raise SceneError(f"problems not found: {path}")
    with open(path) as f:
        doc = json.load(f)
    if doc.get("format") == FORMAT:
        return [path]
    if doc.get("format") != MANIFEST_FORMAT or not isinstance(doc.get("problems"), list):
        raise SceneError(f"{path}: not a problem ({FORMAT}) or manifest ({MANIFEST_FORMAT})")
    base = os.path.dirname(os.path.abspath(path))
    out = []
    for p in doc["problems"]:
        p = os.path.join(base, p)
        out.append(os.path.join(p, "problem.json") if os.path.isdir(p) else p)
    return out


def write_synthetic(folder: str, count: int, *, seed: int = 0, **kw) -> list[str]:
    """``count`` problems of :func:`fitting.problems.make_problem` (seeds ``seed, seed+1, ...``, keyword
    arguments passed on) as folders ``p000, p001, ...`` of ``folder``, plus ``manifest.json``."""
    from .problems import make_problem

    paths = []
    for i in range(int(count)):
        pb = make_problem(seed + i, **kw)
        name = f"p{i:03d}"
        paths.append(write_problem(os.path.join(folder, name), pb.scene, pb.cameras, pb.targets, name=name,
                                   truth=pb.truth))
    atomic_write_json(os.path.join(folder, "manifest.json"),
                      {"format": MANIFEST_FORMAT, "problems": [os.path.relpath(os.path.dirname(p), folder)
                                                               for p in paths]})
    return paths


# ----------------------------------------------------------------------------- records
def _record(name: str, sha: str, res, batch: int, process: int) -> dict:
    from jaxshade import OptionError, SceneError

    rec = {"format": RESULT_FORMAT, "name": name, "fingerprint": sha, "process": process, "batch": batch,
           "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if isinstance(res, BaseException):
        user = isinstance(res, (SceneError, OptionError, ValueError, OSError))
        return {**rec, "status": "error", "error": f"{type(res).__name__}: {res}", "user_error": user}
    rep = res.report
    return {**rec, "status": "ok", "free": list(res.spec.free), "loss": res.loss,
            "material": {k: _listify(getattr(res.material, k)) for k in ("ka", "kd", "ks", "n")},
            "lights": {"positions": _listify(res.lights.positions), "intensities": _listify(res.lights.intensities)},
            "ambient": _listify(res.ambient), "steps": len(res.history_starts), "starts": len(res.start_losses),
            "gauss_newton_iterations": res.iterations, "report": None if rep is None else rep.to_dict(),
            "seconds": res.seconds, "timings": res.timings}


def comparable(record: dict) -> dict:
    """A record without the fields that differ between two equal runs (times, process, batch)."""
    return {k: v for k, v in record.items() if k not in _VOLATILE}


def _finished(out: str, name: str, sha: str):
    try:
        with open(os.path.join(out, f"{name}.json")) as f:
            rec = json.load(f)
    except (OSError, ValueError):
        return None
    ok = rec.get("format") == RESULT_FORMAT and rec.get("fingerprint") == sha and rec.get("status") in ("ok", "error")
    return rec if ok else None


# ----------------------------------------------------------------------------- command
class _Stop:
    """SIGINT / SIGTERM: remember the first (stop after the running step); a second SIGINT interrupts now."""

    def __init__(self):
        self.signum = None

    def __call__(self, signum, _frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        if self.signum is None:
            print(f"jaxshade fit-batch: {signal.Signals(signum).name}: stopping after the running step; finished "
                  "results are on disk (rerun the same command to resume)", file=sys.stderr, flush=True)
        self.signum = signum

    def __bool__(self):
        return self.signum is not None


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fit-batch`` on the ``jaxshade`` subparsers (the jaxshade.cli extension contract)."""
    from .cli import _Formatter, _parse_names

    p = subparsers.add_parser(
        "fit-batch", help="fit a folder or manifest of problems in batches (resumable, one result per problem)",
        description="Fit many independent problems (scene + target images each, see the on-disk format in\n"
                    "the fitting.batch_cli docstring) as vmapped batches sharded over all local devices; write\n"
                    "one result JSON per problem as it finishes; rerun the same command to resume after an\n"
                    "interruption.",
        epilog=_EPILOG, formatter_class=_Formatter)
    p.add_argument("problems", metavar="PROBLEMS", help="folder of problem folders, a problem folder, or a manifest")
    p.add_argument("--out", "-o", default="fit_batch_out", metavar="DIR", help="output folder (created)")
    p.add_argument("--make-synthetic", type=int, metavar="N",
                   help="write N synthetic problems into PROBLEMS and exit (see the synthetic options)")
    g = p.add_argument_group("optimizer (problem.json options override these)")
    g.add_argument("--free", type=_parse_names, default=None, metavar="NAMES",
                   help="comma list of parameters to fit (default ka,kd,ks,n,light_positions)")
    for flag, kind, default, text in _OPTIMIZER:
        g.add_argument(flag, type=kind, default=default, help=text)
    g.add_argument("--no-report", action="store_true", help="skip the uncertainty report")
    g = p.add_argument_group("batching and processes")
    g.add_argument("--batch-size", type=int, default=8, help="problems per compiled batch (rounded up to a "
                                                             "multiple of the local device count)")
    g.add_argument("--distributed", action="store_true",
                   help="start jax.distributed (cluster launcher, or 'python -m jaxshade.batch -n N --'); each "
                        "process fits its share")
    add_progress_flag(g)
    g.add_argument("--throttle", type=float, default=0.0, help=argparse.SUPPRESS)  # tests: pause between batches
    g = p.add_argument_group("synthetic problems (--make-synthetic)")
    g.add_argument("--family", default="icosphere", help="mesh family of fitting.problems.FAMILIES")
    g.add_argument("--resolution", type=int, default=32, metavar="N", help="N x N pixels per view")
    g.add_argument("--views", type=int, default=1, help="views per problem")
    g.add_argument("--lights", type=int, default=1, help="lights per problem")
    g.add_argument("--noise", type=float, default=0.0, help="Gaussian noise of the targets")
    p.set_defaults(func=handler)
    return p


def _fit_options(args) -> dict:
    from .params import DEFAULT_FREE

    return dict(free=tuple(args.free or DEFAULT_FREE), steps=args.steps, starts=args.starts, keep=args.keep,
                refine=args.refine, lr=args.lr, seed=args.seed, report=not args.no_report)


def _gather(records: list, index: int, count: int) -> list:
    """All processes' records on every process (jax.distributed collectives: a padded byte allgather)."""
    if count == 1:
        return records
    import numpy as np
    from jax.experimental import multihost_utils as mh

    blob = np.frombuffer(json.dumps(records).encode(), np.uint8)
    sizes = np.asarray(mh.process_allgather(np.asarray([blob.size], np.int64))).reshape(-1)
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[:blob.size] = blob
    every = np.asarray(mh.process_allgather(padded)).reshape(count, -1)
    return [r for k in range(count) for r in json.loads(every[k, :sizes[k]].tobytes().decode())]


def run_batch(args) -> int:
    """Run ``jaxshade fit-batch`` (the handler's work). Returns the exit status.

    Steps: write synthetic problems and stop (``--make-synthetic``); start the processes; find this
    process's share and what is already done (:func:`_plan_share`); fit the rest in batches, writing
    each result as it finishes (:func:`_fit_share`); gather every process's results and write the
    summary (:func:`_write_summary`).
    """
    if args.make_synthetic is not None:
        paths = write_synthetic(args.problems, args.make_synthetic, seed=args.seed, family=args.family,
                                resolution=(args.resolution, args.resolution), views=args.views,
                                num_lights=args.lights, noise=args.noise)
        print(f"wrote {len(paths)} problems and manifest.json into {args.problems}")
        return 0
    index, count = _start_processes(args)
    share = _plan_share(args, index, count)
    tag = f"[process {index}/{count}] " if count > 1 else ""
    print(f"jaxshade fit-batch: {tag}{len(share.paths)} problems, {len(share.mine)} in this process's share, "
          f"{len(share.mine) - len(share.todo)} already done, {len(share.todo)} to fit", file=sys.stderr, flush=True)
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        errors = _fit_share(args, share, index, count, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    every = _write_summary(args, share, index, count)
    left = len(share.paths) - len(every)
    print(f"jaxshade fit-batch: {tag}{len(share.records)} of {len(share.mine)} done"
          + (f", {errors} failed" if errors else "")
          + (f"; {left} of {len(share.paths)} left, rerun the same command to resume" if left else
             f"; results in {args.out}"), file=sys.stderr, flush=True)
    if stop:
        return 128 + stop.signum
    return 1 if errors else 0


def _start_processes(args) -> tuple[int, int]:
    """(process index, process count): ``jax.distributed`` started with ``--distributed``, else (0, 1)."""
    index, count = 0, 1
    if args.distributed:
        from jaxshade.batch import init_distributed

        index, count = init_distributed()
    if args.batch_size < 1:
        from jaxshade import OptionError

        raise OptionError(f"--batch-size must be >= 1, got {args.batch_size}")
    return index, count


@dataclasses.dataclass
class _Share:
    """This process's part of a run: all problem paths, its indices, their fingerprints, the finished records
    (filled in as results arrive) and the (index, name) pairs left to fit."""

    paths: list
    opts: dict
    mine: Any
    fingerprints: dict
    records: dict
    todo: list


def _plan_share(args, index: int, count: int) -> _Share:
    """Discover the problems, take this process's share, and skip those with a result for these options."""
    from jaxshade.batch import process_share

    paths = discover(args.problems)
    os.makedirs(args.out, exist_ok=True)
    opts = _fit_options(args)
    salt = json.dumps(opts, sort_keys=True)
    mine = process_share(len(paths), index, count)
    fingerprints, records, todo = {}, {}, []
    for i in mine:
        with open(paths[i], "rb") as f:
            raw = f.read()
        fingerprints[i] = hashlib.sha256(raw + salt.encode()).hexdigest()
        try:
            name = json.loads(raw).get("name")
        except ValueError:
            name = None
        name = name or os.path.basename(os.path.dirname(os.path.abspath(paths[i])))
        rec = _finished(args.out, name, fingerprints[i])
        if rec is not None:
            records[i] = rec
        else:
            todo.append((i, name))
    return _Share(paths=paths, opts=opts, mine=mine, fingerprints=fingerprints, records=records, todo=todo)


def _fit_share(args, share: _Share, index: int, count: int, stop: _Stop) -> int:
    """Fit the share's problems left to fit, ``--batch-size`` at a time, writing each result (and a log line) as
    it finishes; stops between steps once ``stop`` is set. Returns the number of failed problems."""
    from .batch import fit_batch

    bar = progress_bar(len(share.todo), desc=f"fit-batch{' p' + str(index) if count > 1 else ''}", unit="problem",
                       progress=args.progress, leave=True)
    log = os.path.join(args.out, "fit-batch.log")
    errors = 0

    def write(i, rec):
        atomic_write_json(os.path.join(args.out, f"{rec['name']}.json"), rec)
        share.records[i] = rec

    try:
        for b in range(0, len(share.todo), args.batch_size):
            if stop:
                break
            batch = b // args.batch_size
            loaded, kws = [], []
            for i, name in share.todo[b:b + args.batch_size]:
                try:
                    pr = read_problem(share.paths[i])
                    loaded.append((i, name))
                    kws.append({**share.opts, **pr["kwargs"]})
                except Exception as e:  # noqa: BLE001 - a broken problem file is that problem's result
                    write(i, _record(name, share.fingerprints[i], e, batch, index))
                    errors += 1

            def on_result(j, res, loaded=loaded, batch=batch):
                nonlocal errors
                i, name = loaded[j]
                if not isinstance(res, BaseException) and res.interrupted:
                    return  # stopped midway: not a result
                rec = _record(name, share.fingerprints[i], res, batch, index)
                write(i, rec)
                errors += rec["status"] == "error"
                with open(log, "a") as f:
                    f.write(f"{rec['finished_at']} pid={os.getpid()} process={index} batch={batch} done {name} "
                            f"status={rec['status']} loss={rec.get('loss')}\n")
                if bar is not None:
                    bar.update(1)

            fit_batch(kws, batch_size=args.batch_size, progress=False, on_result=on_result,
                      should_stop=lambda: bool(stop), errors="return")
            deadline = time.monotonic() + args.throttle
            while time.monotonic() < deadline and not stop:
                time.sleep(0.02)
    finally:
        if bar is not None:
            bar.close()
    return errors


def _write_summary(args, share: _Share, index: int, count: int) -> list:
    """Every process's records (gathered); process 0 writes those missing here, and ``summary.json`` once
    every problem has a result. Returns the gathered records."""
    every = _gather([share.records[i] for i in sorted(share.records)], index, count)
    if index == 0:
        for rec in every:
            path = os.path.join(args.out, f"{rec['name']}.json")
            if not os.path.exists(path):  # a process whose output folder is not this one's
                atomic_write_json(path, rec)
        if len(every) == len(share.paths):
            atomic_write_json(os.path.join(args.out, "summary.json"),
                              {"format": RESULT_FORMAT, "problems": len(share.paths), "results": every})
    return every


def handler(args) -> int:
    return run_batch(args)

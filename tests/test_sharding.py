"""The batch axis sharded over 4 forced host devices gives the unsharded results.

Runs in a subprocess: ``XLA_FLAGS=--xla_force_host_platform_device_count=4``
must be set before JAX starts. Hard images: the same coverage, colors
identical or within 1e-5 (measured 1.8e-6; bit-identical before jaxshade's
XLA:CPU defaults of e0e8fcf; XLA vectorizes programs of different per-device
batch sizes differently). Fits (Adam phase;
the Gauss-Newton steps go through the same batched driver, see
tests/test_fit_batch.py): the same problems, one vmapped program of batch 4
on 4 devices (1 problem each) versus on 1 device; parameters equal to rtol
1e-4 (float32 summation order of differently partitioned programs).
"""
from __future__ import annotations

import json

import batchutil as U

SCRIPT = r"""
import json, sys
import numpy as np, jax
sys.path.insert(0, "tests")
from test_batch_render import SCENE, CAMS
import batchutil as U
from jaxshade import batch as B
from fitting.batch import fit_batch
from fitting.batch_cli import discover, read_problem

devs = jax.devices()
assert len(devs) == 4, devs
sharded, plan4 = B.render_cameras_numpy(SCENE, CAMS, devices=devs, return_plan=True)
single, plan1 = B.render_cameras_numpy(SCENE, CAMS, devices=devs[:1], return_plan=True)
kws = [read_problem(p)["kwargs"] for p in discover(sys.argv[1])][:4]
opts = dict(U.FIT_OPTIONS, refine=0, report=False)  # Adam only: two programs to compile, not four
r4 = fit_batch(kws, devices=devs, progress=False, **opts)
r1 = fit_batch(kws, devices=devs[:1], progress=False, **opts)
flat = lambda r: np.concatenate([np.ravel(v) for v in r.physical.values()]).astype(np.float64)
rel = max(float(np.max(np.abs(flat(a) - flat(b)) / np.maximum(np.abs(flat(b)), 1e-6))) for a, b in zip(r4, r1))
cover = lambda im: np.any(im != 1.0, axis=-1)  # covered pixels (the background is white)
print("RESULT " + json.dumps({"images_equal": bool(np.array_equal(sharded, single)), "plan4": plan4.devices,
                              "image_diff": float(np.abs(sharded - single).max()),
                              "coverage_equal": bool(np.array_equal(cover(sharded), cover(single))),
                              "chunk4": plan4.chunk, "plan1": plan1.devices, "max_rel": rel,
                              "exact": all(np.array_equal(flat(a), flat(b)) for a, b in zip(r4, r1)),
                              "losses": [[a.loss, b.loss] for a, b in zip(r4, r1)],
                              "iterations": [[a.iterations, b.iterations] for a, b in zip(r4, r1)]}))
"""


def test_sharded_equals_unsharded():
    folder = U.problem_folder(U.PROBLEMS)
    proc = U.run_python(SCRIPT.replace("sys.argv[1]", repr(folder)),
                        XLA_FLAGS="--xla_force_host_platform_device_count=4")
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.split("RESULT ", 1)[1])
    assert res["plan4"] == 4 and res["chunk4"] == 8 and res["plan1"] == 1
    # hard coverage identical; colors identical or within 1e-5 (measured 1.8e-6; XLA:CPU may vectorize the
    # per-device program of 2 items differently from the 7-item one)
    assert res["coverage_equal"] and res["image_diff"] <= 1e-5, res
    assert res["max_rel"] <= 1e-4, res
    print(res)


RENDER_ONLY = SCRIPT.split("kws = ")[0] + r"""
cover = lambda im: np.any(im != 1.0, axis=-1)  # covered pixels (the background is white)
print("RESULT " + json.dumps({"coverage_equal": bool(np.array_equal(cover(sharded), cover(single))),
                              "image_diff": float(np.abs(sharded - single).max())}))
"""


def test_sharded_hard_images_without_the_xla_setting():
    """Without jaxshade's XLA:CPU option the sharded hard images have the single-device coverage and colors
    within float32 rounding. (They were bit-identical on the Intel Xeon the project ran on before; on an AMD
    EPYC they are not: XLA:CPU vectorizes the per-device programs of different batch sizes differently on
    different CPUs, so bit identity across partitions is not a property of the renderer to assert.)"""
    proc = U.run_python(RENDER_ONLY, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAXSHADE_XLA_DEFAULTS="0")
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout.split("RESULT ", 1)[1])
    assert res["coverage_equal"] and res["image_diff"] <= 1e-5, res

"""The programs a fit compiles, counted (not timed): a change that adds programs fails here.

One fresh process (``benchmarks/compile_fits.py --child pose``, the generated blob at 32 x 32): a camera fit,
then two pose fits of the same mesh and resolution. Counts are XLA backend compiles
(``jaxshade.count_compiles``). The budgets are the counts measured when this test was written; lower them
when a change compiles less.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: measured 2026-12-25 with jax 0.10.2: a camera fit 14 programs (4 of them large: the plan's edge count, the
#: Gauss-Newton program the soft, straight-through and hard stages share (the hard stage renders width 0), the
#: hard renders; the rest small eager ones), a pose fit after it 1 (its flat vector: the Gauss-Newton programs are
#: the camera fit's), a second pose fit 0. Before the hard stage ran the soft program: 15. Before the fit cast
#: its arrays on the host (fitting.geometry._device): 26, 2 and 0; before one program per level served every
#: stage: 95, 5 and 0. At 32^2 no stage has the residual program of Levenberg-Marquardt trials
#: (fitting.geometry.TRIAL_PROGRAM_PIXELS). The camera budget has room for one re-plan (a plan that proves too
#: small on another machine's rounding compiles once more: CI once counted 95 where 94 had been measured).
#: Another jax may compile its own helpers differently: measure again then.
BUDGET = {"camera": 15, "pose_after_camera": 1, "second_pose": 0}


@pytest.mark.slow
def test_camera_then_pose_fits_compile_within_budget():
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false")
    p = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "compile_fits.py"), "--child", "pose",
                        "--resolution", "32", "--quick"], env=env, capture_output=True, text=True, cwd=ROOT,
                       timeout=1200)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    counts = {"camera": out["camera_before"]["programs"], "pose_after_camera": out["first"]["programs"],
              "second_pose": out["warm"]["programs"]}
    over = {k: (counts[k], BUDGET[k]) for k in counts if counts[k] > BUDGET[k]}
    assert not over, f"programs compiled (count, budget): {over}; all counts {counts}"


#: what 20 fits in one process may hold at most: the release threshold the test sets plus what one fit of these
#: small meshes adds (measured: 1,700-3,200 mappings a mesh at 32^2 before any release)
MANY_RELEASE, MANY_FIT = 6000, 6000


@pytest.mark.slow
def test_twenty_meshes_fit_in_one_process_with_bounded_mappings_and_memory():
    """Issue 23, item 6: a long-lived process fits mesh after mesh. Every mesh compiles its own programs (its
    own vertex and face counts), which would keep their memory mappings for the life of the process; fits
    release the process's programs (jaxshade.release_programs) past a threshold, so the count stays bounded and
    every fit succeeds (``benchmarks/many_meshes.py``)."""
    env = dict(os.environ, JAX_ENABLE_COMPILATION_CACHE="false")
    p = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "many_meshes.py"), "--meshes", "20",
                        "--release-mappings", str(MANY_RELEASE)], env=env, capture_output=True, text=True, cwd=ROOT,
                       timeout=2400)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [json.loads(x) for x in p.stdout.strip().splitlines()]
    rows, summary = lines[:-1], lines[-1]
    assert summary["fits"] == 20 and summary["failed"] == 0, [r for r in rows if not r["ok"]]
    if summary["mappings_max"] is not None:  # Linux
        assert summary["releases"] >= 2, summary  # the threshold was crossed and programs released
        assert summary["mappings_max"] <= MANY_RELEASE + MANY_FIT, summary
        # resident memory: released programs give most of it back; without releases it grows with every mesh
        assert summary["rss_mb_max"] < 4096, summary

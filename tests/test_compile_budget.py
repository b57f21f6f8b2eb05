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

#: measured 2026-12-24 with jax 0.10.2 (a camera fit 94 programs, a pose fit after it 5, a second pose fit 0);
#: another jax may compile its own helpers differently: measure again then
BUDGET = {"camera": 94, "pose_after_camera": 5, "second_pose": 0}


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

"""Helpers of the batch / sharding / distributed tests: tiny problem folders, subprocess runs.

Subprocesses share one persistent compilation cache per test session (a temporary
folder), so only the first of them compiles the fit programs.
"""
from __future__ import annotations

import atexit
import functools
import os
import shutil
import subprocess
import sys
import tempfile

#: Fit options of the in-process batch tests: tiny and fast (16 x 16 problems, one view, one light), Adam and
#: Gauss-Newton. The command-line tests run Adam only (one compiled program per process).
FIT_OPTIONS = dict(steps=16, starts=4, keep=4, refine=5)
FIT_ARGS = ["--steps", "16", "--starts", "4", "--keep", "4", "--refine", "0", "--no-report", "--batch-size", "2",
            "--no-progress"]
PROBLEMS = 6
SYNTH = dict(family="icosphere", resolution=(16, 16), views=1, num_lights=1)

_ROOT = tempfile.mkdtemp(prefix="jaxshade-batch-tests-")
atexit.register(shutil.rmtree, _ROOT, True)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def env(**extra) -> dict:
    """Environment of a test subprocess: CPU, the session's compilation cache, the repository importable."""
    e = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=os.path.join(_ROOT, "jax-cache"),
             JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
             PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    e.pop("XLA_FLAGS", None)
    e.update(extra)
    return e


@functools.lru_cache(maxsize=None)
def problem_folder(count: int) -> str:
    """A folder of ``count`` synthetic problems (written once per session)."""
    from fitting.batch_cli import write_synthetic

    path = os.path.join(_ROOT, f"problems{count}")
    write_synthetic(path, count, seed=10, **SYNTH)
    return path


@functools.lru_cache(maxsize=None)
def reference_results() -> dict:
    """{name: comparable record} of an uninterrupted single-process ``fit-batch`` (in-process) of the folder."""
    import json

    from fitting.batch_cli import comparable
    from jaxshade.cli import main

    out = os.path.join(_ROOT, "reference")
    assert main(["fit-batch", problem_folder(PROBLEMS), "--out", out, *FIT_ARGS]) == 0
    recs = {}
    for f in sorted(os.listdir(out)):
        if f.startswith("p") and f.endswith(".json"):
            with open(os.path.join(out, f)) as fh:
                rec = json.load(fh)
            recs[rec["name"]] = comparable(rec)
    assert len(recs) == PROBLEMS
    return recs


def cli(*args) -> list[str]:
    """The command line of ``jaxshade ARGS`` in a subprocess."""
    return [sys.executable, "-m", "jaxshade.cli", *args]


def run_python(code: str, *, timeout: float = 300, **extra_env) -> subprocess.CompletedProcess:
    """Run Python code in a fresh interpreter (e.g. with XLA_FLAGS set before jax starts)."""
    return subprocess.run([sys.executable, "-c", code], env=env(**extra_env), capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)

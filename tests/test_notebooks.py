"""The forward-rendering and gradient notebooks run, at reduced size, so they cannot rot.

Each notebook is executed from an in-memory copy (the committed file, with its
outputs, is never written) by a kernel that runs this interpreter
(``notebooks/_nbutil.py`` writes a temporary kernelspec for ``sys.executable``),
with ``JAXSHADE_NB_FAST=1``: 64 x 64 (01) and 32 x 32 (04) images. The
gradient notebook asserts its finite-difference checks itself, so a gradient
regression fails here. Cost: about 75 s of CPU for both, almost all of it XLA
compiles (about 6 per notebook plus JAX's per-op compiles of the eager
stage-by-stage cells); 90-160 s wall on 2 cores shared with other jobs
(load average 4-9).
"""
from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
OWN = ["01_forward_rendering.ipynb", "04_gradients.ipynb"]
MAX_BYTES = 3_000_000  # committed with outputs; keep figures moderate


def _nbutil():
    spec = importlib.util.spec_from_file_location("jaxshade_nbutil", NOTEBOOKS / "_nbutil.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", OWN)
def test_notebook_executes(name):
    pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    path = NOTEBOOKS / name
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    nb = _nbutil().execute(path, fast=True, timeout=240)  # raises on any failing cell or assert
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before, "the committed notebook was modified"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), "a code cell did not run"
    streams = "".join(o.get("text", "") for c in code for o in c.outputs if o.output_type == "stream")
    assert "fast: True" in streams, "the kernel did not see JAXSHADE_NB_FAST=1"
    images = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert images >= 3, f"only {images} figures were produced"


@pytest.mark.parametrize("name", OWN)
def test_committed_notebook_has_outputs(name):
    import nbformat

    path = NOTEBOOKS / name
    assert path.stat().st_size < MAX_BYTES, f"{name} is {path.stat().st_size / 1e6:.1f} MB"
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.get("execution_count") for c in code), "commit the notebook with the outputs of a full run"
    errors = [o for c in code for o in c.outputs if o.output_type == "error"]
    assert not errors, f"committed outputs contain an error: {errors[0].get('ename')}"
    text = "".join(o.get("text", "") for c in code for o in c.outputs if o.output_type == "stream")
    assert "fast: False" in text, "committed outputs must come from a run at the normal settings"

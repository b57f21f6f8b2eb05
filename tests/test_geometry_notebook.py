"""notebooks/05_pose_and_shape.ipynb executes at reduced size (``JAXSHADE_NB_FAST=1``: 48 x 48, 20 steps):
camera-pose recovery, then shape from silhouettes, with images of the progress."""
from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "05_pose_and_shape.ipynb"


@pytest.mark.slow  # ~10 minutes on the 2-core machine (a camera fit and a shape fit, each compiled)
def test_pose_and_shape_notebook_executes():
    pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    spec = importlib.util.spec_from_file_location("jaxshade_nbutil", NOTEBOOK.parent / "_nbutil.py")
    nbutil = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(nbutil)
    before = hashlib.sha256(NOTEBOOK.read_bytes()).hexdigest()
    nb = nbutil.execute(NOTEBOOK, fast=True, timeout=900)  # raises on any failing cell
    assert hashlib.sha256(NOTEBOOK.read_bytes()).hexdigest() == before, "the committed notebook was modified"
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), "a code cell did not run"
    text = "".join(o.get("text", "") for c in code for o in c.outputs if o.output_type == "stream")
    assert "fast mode" in text and "fast: True" in text
    assert "camera[0].rotation.x" in text and "Chamfer distance" in text
    images = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert images >= 3, f"only {images} figures were produced"

"""The fitting notebooks execute from top to bottom at reduced size (``JAXSHADE_NB_FAST=1``).

The kernel is this interpreter (``sys.executable -m ipykernel_launcher``) through
a kernelspec written to a temporary directory, so the test needs no registered
Jupyter kernel: ``pip install -e .[test]`` is enough.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
KERNEL = "jaxshade-fitting-test"


def _execute(path: Path, kernel_dir: Path):
    import nbformat
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager
    from nbclient import NotebookClient

    spec_dir = kernel_dir / KERNEL
    spec_dir.mkdir(parents=True, exist_ok=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxshade test kernel", "language": "python", "env": {"JAXSHADE_NB_FAST": "1"}}))
    km = KernelManager(kernel_name=KERNEL, kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(kernel_dir)]))
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, km=km, timeout=600, allow_errors=False,
                            resources={"metadata": {"path": str(path.parent)}})
    try:
        client.execute(cleanup_kc=False)
    finally:  # shut down and close every socket now, not at garbage collection (a ResourceWarning is an error here)
        kc = client.kc
        if kc is not None:
            kc.stop_channels()
        if km.has_kernel:
            km.shutdown_kernel(now=True)
        if kc is not None:
            kc.context.destroy(linger=0)
        km.context.destroy(linger=0)
    return nb


def _text(nb) -> str:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            out.append(o.get("text", "") if o.get("output_type") == "stream" else
                       str(o.get("data", {}).get("text/plain", "")))
    return "\n".join(out)


@pytest.mark.parametrize("name, needles", [
    ("02_material_estimation.ipynb", ["fast mode", "identifiable", "95% intervals contain the truth"]),
    ("03_light_estimation.ipynb", ["fast mode", "matched to true light", "NOT identifiable"]),
    ("06_photograph.ipynb", ["fast mode", "physical :", "classic  :", "sRGB read as linear"]),
])
def test_fitting_notebook_runs(name, needles, tmp_path):
    path = NOTEBOOKS / name
    import nbformat

    committed = _text(nbformat.read(path, as_version=4))
    assert "full size" in committed and "fast mode" not in committed, \
        "commit the notebook executed at full size (python notebooks/_nbutil.py NOTEBOOK, or nbclient without " \
        "JAXSHADE_NB_FAST)"
    nb = _execute(path, tmp_path / "kernels")
    text = _text(nb)
    for needle in needles:
        assert needle in text, needle

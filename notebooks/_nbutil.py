"""Execute the notebooks with the current interpreter (used by the tests and to refresh the committed outputs).

The kernel is the Python running this module (``sys.executable``, through a
kernelspec written to a temporary directory), so it works wherever
``pip install -e .[test]`` ran, without a registered Jupyter kernel.

Refresh a notebook's committed outputs (normal settings)::

    python notebooks/_nbutil.py notebooks/01_forward_rendering.ipynb

Run one at the reduced test settings without writing anything::

    python notebooks/_nbutil.py --fast --dry-run notebooks/04_gradients.ipynb
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

KERNEL_NAME = "jaxshade-nb"


@contextlib.contextmanager
def kernel_manager(env: dict | None = None):
    """A jupyter_client kernel manager whose kernel runs ``sys.executable -m ipykernel_launcher``.

    ``env`` is added to the kernel's environment (on top of this process's).
    """
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    with tempfile.TemporaryDirectory(prefix="jaxshade-kernels-") as root:
        kdir = Path(root) / KERNEL_NAME
        kdir.mkdir()
        spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
                "display_name": f"jaxshade ({Path(sys.executable).name})", "language": "python",
                "env": dict(env or {})}
        (kdir / "kernel.json").write_text(json.dumps(spec))
        ksm = KernelSpecManager(kernel_dirs=[root])
        yield AsyncKernelManager(kernel_name=KERNEL_NAME, kernel_spec_manager=ksm)


def execute(path: str | os.PathLike, *, fast: bool = True, timeout: int = 600, env: dict | None = None):
    """Execute a copy of the notebook at ``path`` (the file is not modified) and return it.

    Args:
      fast: set ``JAXSHADE_NB_FAST=1`` in the kernel (reduced resolution and cases).
      timeout: seconds allowed per cell.
      env: extra kernel environment variables.
    Returns:
      the executed ``nbformat.NotebookNode`` (raises ``nbclient.exceptions.CellExecutionError``
      when a cell fails, ``TimeoutError`` / ``CellTimeoutError`` when one runs too long).
    """
    import nbformat
    from nbclient import NotebookClient

    path = Path(path)
    nb = nbformat.read(path, as_version=4)  # an in-memory copy
    # inline figures even where MPLBACKEND is set to something else (e.g. Agg on a headless machine)
    kernel_env = {"MPLBACKEND": "module://matplotlib_inline.backend_inline",
                  "JAXSHADE_NB_FAST": "1" if fast else "0", **(env or {})}
    with kernel_manager(kernel_env) as km:
        client = NotebookClient(nb, km=km, timeout=timeout, allow_errors=False,
                                resources={"metadata": {"path": str(path.parent.resolve())}})
        client.execute(cleanup_kc=True)  # shut the kernel down and close its channels (we own the manager)
    return nb


def cell_times(nb) -> list[tuple[int, float]]:
    """(cell index, seconds) of each executed code cell, from nbclient's execution metadata."""
    from datetime import datetime

    out = []
    for k, cell in enumerate(nb.cells):
        ex = cell.metadata.get("execution", {})
        t0, t1 = ex.get("iopub.execute_input"), ex.get("shell.execute_reply")
        if t0 and t1:
            parse = lambda s: datetime.fromisoformat(s.replace("Z", "+00:00"))  # noqa: E731
            out.append((k, (parse(t1) - parse(t0)).total_seconds()))
    return out


def clean(nb):
    """Drop per-run metadata (timestamps, the temporary kernel's name) before committing."""
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
    return nb


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("notebooks", nargs="+")
    ap.add_argument("--fast", action="store_true", help="reduced settings (JAXSHADE_NB_FAST=1)")
    ap.add_argument("--dry-run", action="store_true", help="execute without writing the outputs back")
    ap.add_argument("--times", action="store_true", help="print the time of every code cell")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per cell")
    args = ap.parse_args(argv)
    import nbformat

    for p in args.notebooks:
        t0 = time.perf_counter()
        nb = execute(p, fast=args.fast, timeout=args.timeout)
        took = time.perf_counter() - t0
        if args.times:
            print("  cell seconds:", ", ".join(f"[{k}] {t:.1f}" for k, t in cell_times(nb)))
        if not args.dry_run:
            nbformat.write(clean(nb), p)
        size = os.path.getsize(p) / 1e6
        print(f"{p}: executed in {took:.1f} s{'' if args.dry_run else ', written'} ({size:.2f} MB on disk)")


if __name__ == "__main__":
    main()

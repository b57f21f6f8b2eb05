"""mkdocs hooks: the site includes the benchmark figures, which live outside docs/.

The pages link them as a reader of the repository sees them (``../benchmarks/results/x.png``); the site
serves them under ``benchmarks/results/``. (The notebooks come in through the ``docs/notebooks`` link to
``notebooks/``, so that the notebook plugin renders them as pages.)
"""
from __future__ import annotations

import glob
import os

from mkdocs.structure.files import File

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUTSIDE = {os.path.join("benchmarks", "results"): "*.png"}


def on_files(files, config):
    for folder, pattern in OUTSIDE.items():
        for path in sorted(glob.glob(os.path.join(ROOT, folder, pattern))):
            files.append(File(os.path.relpath(path, ROOT), ROOT, config["site_dir"], config["use_directory_urls"]))
    return files


def on_page_markdown(markdown, page, config, files):
    for folder in OUTSIDE:
        markdown = markdown.replace(f"](../{folder}/", f"]({folder}/")
    return markdown


def on_post_build(config):
    """Every public name (``__all__``) of jaxshade and fitting has an entry in the API reference."""
    import importlib
    import re

    from mkdocs.exceptions import PluginError

    for name in ("jaxshade", "fitting"):
        module = importlib.import_module(name)
        with open(os.path.join(config["site_dir"], "api", f"{name}.html")) as f:
            ids = set(re.findall(r'id="([^"]+)"', f.read()))
        ends = {i.rsplit(".", 1)[-1] for i in ids if i.startswith(name + ".")}
        missing = [n for n in module.__all__ if n not in ends]
        if missing:
            raise PluginError(f"the API reference lacks these public names of {name}: {missing}")

# The documentation site: `make docs` builds it offline into out/site (strict: a broken reference fails).
site_name: jaxshade
site_description: Differentiable triangle-mesh shading and inverse lighting in JAX
docs_dir: docs
site_dir: out/site
strict: true
use_directory_urls: false
exclude_docs: |
  *.py
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Guides:
      - Materials and lights: materials-and-lights.md
      - Photographs and path tracers: photographs.md
      - Cameras, pose and shape: cameras-pose-shape.md
      - Batches and many devices: scaling-out.md
      - Command line and bad input: command-line.md
      - Classic compatibility and data: compatibility-and-data.md
  - Benchmarks: performance.md
  - Tests: testing.md
  - Tutorials:
      - Forward rendering: notebooks/01_forward_rendering.ipynb
      - Material estimation: notebooks/02_material_estimation.ipynb
      - Light estimation: notebooks/03_light_estimation.ipynb
      - Gradients: notebooks/04_gradients.ipynb
      - Pose and shape: notebooks/05_pose_and_shape.ipynb
      - A path-traced photograph: notebooks/06_photograph.ipynb
  - API reference:
      - jaxshade: api/jaxshade.md
      - fitting: api/fitting.md
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocs-jupyter:
      execute: false
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings give shapes and dtypes in prose ("float [V, 3]") and describe related arguments
            # together ("points, normals, colors: ..."): not griffe's per-name typed form
            docstring_options: {warn_missing_types: false, warn_unknown_params: false}
            show_source: false
            members_order: source
            heading_level: 2
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true

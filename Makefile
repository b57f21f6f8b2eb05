# jaxshade: two commands do all the set-up on a fresh machine.
#   make demo   create .venv, install, render the demo grids and contact sheets into out/demo
#   make test   create .venv if needed, install, run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
DOCS_STAMP := $(VENV)/.docs-stamp
OUT ?= out

.PHONY: venv demo test test-slow docs lint bench bench-recovery bench-fitting bench-geometry bench-peers bench-photo bench-scaling bench-compile bench-gpu clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

$(DOCS_STAMP): pyproject.toml $(STAMP)
	$(BIN)/python -m pip install -q -e '.[docs]'
	touch $(DOCS_STAMP)

# pycodestyle (120 columns), pyflakes, import order and bugbear ([tool.ruff] in pyproject.toml)
lint: $(STAMP)
	$(BIN)/ruff check .

# the documentation site (mkdocs.yml), offline, strict: a broken reference or a public name missing from the
# API reference fails; the pages open from out/site/index.html
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

demo: $(STAMP)
	$(BIN)/jaxshade demo --out $(OUT)/demo --npy jaxshade/data/cat_h3.npy --name cat

# one fresh interpreter per test file (tests/run_isolated.py says why), two files at a time
test: $(STAMP)
	$(BIN)/python tests/run_isolated.py

test-slow: $(STAMP)
	$(BIN)/python tests/run_isolated.py -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_hard.py
	$(BIN)/python benchmarks/bench_soft.py
	$(BIN)/python benchmarks/bench_effects.py
	$(BIN)/python benchmarks/accuracy_vs_time.py

# program sizes and compile times per stage, and the first image in a fresh process (~3 min)
bench-compile: $(STAMP)
	$(BIN)/python benchmarks/compile_sizes.py
	$(BIN)/python benchmarks/compile_fits.py $(COMPILE_ARGS)

# on a GPU: hard, soft and fitting benchmarks and fences on/off (skips, exit 0, without one)
bench-gpu: $(STAMP)
	$(BIN)/python benchmarks/gpu.py

bench-recovery: $(STAMP)
	$(BIN)/python benchmarks/recovery.py

bench-scaling: $(STAMP)
	$(BIN)/python benchmarks/scaling_out.py

# fitting settings versus parameter error and time: the Pareto front (~10 min)
bench-fitting: $(STAMP)
	$(BIN)/python benchmarks/fitting_pareto.py

# cameras, pose and shape from hard targets (GEOMETRY_ARGS=--quick for a smoke run)
bench-geometry: $(STAMP)
	$(BIN)/python benchmarks/geometry.py $(GEOMETRY_ARGS)

# opt-in: installs the peer renderers into benchmarks/.peers/ (apt-get + pip), then compares (~5 min)
bench-peers: $(STAMP)
	$(BIN)/python benchmarks/peers/run_all.py $(PEERS_ARGS)

# inverse lighting on path-traced images: Mitsuba 3 (installed into benchmarks/.peers/ as bench-peers does) renders
# the targets (cached in benchmarks/.photo/), fitting.fit recovers the lights and kd (PHOTO_ARGS=--quick: 7 problems)
bench-photo: $(STAMP)
	bash benchmarks/peers/setup.sh mitsuba
	$(BIN)/python benchmarks/photo/run.py $(PHOTO_ARGS)

clean:
	rm -rf $(OUT) .pytest_cache

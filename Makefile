# The two set-up commands of the README: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed
DEMO_OUT ?= demo_out
PYTEST_WORKERS ?= 2
# the tests and the library packages, whose docstring examples run as doctests (setup.cfg)
TEST_PATHS = tests cameras dem lunar_satnerf cli

.PHONY: test demo install bench clean

install: $(STAMP)

# torch is pinned to the CPU build this machine holds; an unpinned torch would pull CUDA wheels.
$(STAMP): setup.cfg pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	# poses: pycolmap, so the COLMAP tests run instead of skipping; foreign: Mitsuba 3, so the
	# tests of the scenes it renders (tests/lunar_satnerf/scene/test_mitsuba.py) run too; dask: the
	# tiled-build tests
	$(PY) -m pip install --quiet -e '.[test,poses,foreign,dask]'
	# rpcm is a reference in the RPC tests only; its srtm4 dependency needs C headers, so no deps
	$(PY) -m pip install --quiet --no-deps rpcm==1.4.10 geojson==3.3.0
	touch $(STAMP)

# One BLAS/OpenMP thread per test worker: on a shared 2-core machine threaded thin products
# ran 10-100x slower (measured in the camera benchmark), and the workers already fill the cores.
test: $(STAMP)
	OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m pytest -q -n $(PYTEST_WORKERS) $(TEST_PATHS)

demo: $(STAMP)
	$(VENV)/bin/lunar-dem demo --out $(DEMO_OUT) --overwrite

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache $(DEMO_OUT)

# The only two commands anyone needs on a fresh machine: `make demo`, `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-slow fuzz lint typecheck bench browser gdal docs-screenshot clean

# uv resolves and installs the same requirements as pip in ~10 s where pip takes
# ~80 s (a fresh clone's `make test`, issue 22); pip is the fallback when uv cannot
# be had or fails (an index only pip's configuration knows, say).
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@{ $(PY) -m pip install -q --disable-pip-version-check uv && \
	   $(VENV)/bin/uv pip install -q --python $(PY) -e '.[dev]'; } || \
	 { echo "uv unavailable or failed: installing with pip"; \
	   $(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'; }
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/travmap demo

# The live page's tests drive Debian's chromium; best effort (they skip with the reason).
browser:
	-@command -v chromium >/dev/null || { command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && \
		DEBIAN_FRONTEND=noninteractive apt-get update -q >/dev/null && \
		DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null; } || \
		echo "chromium unavailable: the page's browser tests will skip"

# gdaldem (Debian gdal-bin) is what tests/test_dem.py checks our Horn slope against; best effort.
gdal:
	-@command -v gdaldem >/dev/null || { command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && \
		{ DEBIAN_FRONTEND=noninteractive apt-get install -y -q gdal-bin >/dev/null 2>&1 || \
		  { DEBIAN_FRONTEND=noninteractive apt-get update -q >/dev/null && \
		    DEBIAN_FRONTEND=noninteractive apt-get install -y -q gdal-bin >/dev/null; }; }; } || \
		echo "gdal-bin unavailable: tests/test_dem.py's gdaldem check will skip"

# pytest-xdist workers for the parallel tier: one more than the cores. A quarter of
# that tier is waiting (real-time sims, processes starting, sockets), which a third
# worker on 2 cores fills: 286 s against 385 s with one per core, the same clone and
# code (issue 22). A fourth gains little (220 s against 233 s with the .pyc files
# written, below) and starves the real-time tests: a replay lost its first scans.
TEST_WORKERS ?= $(shell $(PYTHON) -c 'import os; print((os.cpu_count() or 1) + 1)')

# Bytecode is written even where the environment says not to (container images
# often set PYTHONDONTWRITEBYTECODE=1, and uv installs without .pyc files). The
# suite starts some hundred Python processes (serve, sim_node, workers, the CLI):
# without .pyc files each compiles numpy, numba, zenoh and travmap from source
# (~3 s of CPU where a cached import takes ~1 s), and each pytest collection
# rewrites every test module's asserts again (16 s against 4.6 s).
unexport PYTHONDONTWRITEBYTECODE

# numba's kernels compile into their on-disk cache (a fresh clone: ~65 s of CPU)
# beside mypy (~45 s cold); a collection writes the .pyc files (travmap's, its
# dependencies' and pytest's rewritten tests) before the xdist workers all import
# them at once. Then the suite in two tiers: everything in parallel, and the
# `serial` tests (they time latencies and rates) alone after it. Each tier prints
# its 15 slowest tests (pyproject's --durations).
test: $(STAMP) browser gdal
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	@$(PY) tests/warm_kernels.py & warm=$$!; \
		$(PY) -m pytest -q --collect-only -p no:cacheprovider >/dev/null & collect=$$!; \
		$(VENV)/bin/mypy || { wait $$warm $$collect; exit 1; }; \
		wait $$warm; w=$$?; wait $$collect && [ $$w = 0 ]
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup -m 'not slow and not serial'
	$(PY) -m pytest -q -m 'serial and not slow'

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# The long fuzzing profile: 100,000 examples per decoder (make test runs 500).
fuzz: $(STAMP)
	TRAVMAP_FUZZ_EXAMPLES=100000 $(PY) -m pytest -q tests/test_fuzz.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

# The README's picture of the live page, made by the page's own test.
docs-screenshot: $(STAMP) browser
	TRAVMAP_DOCS_SCREENSHOT=1 $(PY) -m pytest -q tests/integration/test_live_view.py -k page

bench: $(STAMP) browser gdal
	@# Open3D (the peer) needs Debian's libusb-1.0-0; best effort, the bench runs without it.
	-@command -v apt-get >/dev/null && ! dpkg -s libusb-1.0-0 >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null
	$(PY) -m pip install -q --disable-pip-version-check -e '.[bench]' || echo "open3d-cpu unavailable: the peer column will be empty"
	$(VENV)/bin/travmap bench geometry
	$(VENV)/bin/travmap bench projection
	$(VENV)/bin/travmap bench fusion
	$(VENV)/bin/travmap bench live
	$(VENV)/bin/travmap bench dem
	$(VENV)/bin/travmap bench map

clean:
	rm -rf out .pytest_cache .mypy_cache .ruff_cache

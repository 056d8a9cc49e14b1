# The only two commands anyone needs on a fresh machine: `make demo`, `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-slow fuzz lint typecheck bench clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/travmap demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# The long fuzzing profile: 100,000 examples per decoder (CI runs 2,000).
fuzz: $(STAMP)
	TRAVMAP_FUZZ_EXAMPLES=100000 $(PY) -m pytest -q tests/test_fuzz.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

typecheck: $(STAMP)
	$(VENV)/bin/mypy

bench: $(STAMP)
	@# Open3D (the peer) needs Debian's libusb-1.0-0; best effort, the bench runs without it.
	-@command -v apt-get >/dev/null && ! dpkg -s libusb-1.0-0 >/dev/null 2>&1 && apt-get install -y -q libusb-1.0-0 >/dev/null
	$(PY) -m pip install -q --disable-pip-version-check -e '.[bench]' || echo "open3d-cpu unavailable: the peer column will be empty"
	$(VENV)/bin/travmap bench geometry
	$(VENV)/bin/travmap bench projection
	$(VENV)/bin/travmap bench fusion

clean:
	rm -rf out .pytest_cache .mypy_cache .ruff_cache

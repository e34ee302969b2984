# Two commands do all the set-up on a fresh machine (README):
#   make demo   creates .venv if missing, installs the package, runs the main job
#   make test   the same venv, the whole test suite
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast test-ray venv clean

$(VPY):
	$(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --upgrade pip

# Reinstall when the project's metadata changes; then compile the inner
# loops into their cache (~40 CPU-s once), so no run pays it.
$(STAMP): $(VPY) pyproject.toml
	$(VPY) -m pip install -e '.[test]'
	$(VPY) -m handover precompile
	touch $(STAMP)

venv: $(STAMP)

# The main job: the paper's handover (Sec. IV), camera and NMPC in the loop.
demo: $(STAMP)
	$(VPY) -m handover run --scenario_file diagrams/paper.yaml --scenario_name paper --out out/paper

test: $(STAMP)
	$(VPY) -m pytest -q tests

# A quick check while editing (under a minute): the suite without the tests
# marked slow. `make test` is the whole suite, and what CI runs.
test-fast: $(STAMP)
	$(VPY) -m pytest -q -m "not slow" tests

# Optional: the campaign's Ray backend on a local Ray instance (installs the
# `ray` extra into the same venv; `make test` skips that test without it).
test-ray: $(STAMP)
	$(VPY) -m pip install -e '.[ray]'
	$(VPY) -m pytest -q tests/apps/test_campaign.py -k Ray

clean:
	rm -rf out .pytest_cache

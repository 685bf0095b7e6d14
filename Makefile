# The two commands the README starts with. Both create .venv and install what they need.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP_RUN := $(VENV)/.stamp-run
STAMP_TEST := $(VENV)/.stamp-test

.PHONY: demo test test-fast lint install clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP_RUN): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install -q -e '.[test,bench,dev]'
	touch $@ $(STAMP_RUN)

demo: $(STAMP_RUN)
	$(BIN)/python -m riftd.cli.demo

# Skip reasons are shown (-rs), and one line at the very end sums them up with how to install what was
# missing (tests/support/skip_summary.py); pytest's exit code 5 (no tests collected) is not a failure.
# Two runs: the tests not marked realtime on every core (pytest-xdist), then the realtime ones alone, so
# that no other test competes with the wall clock they run against. The skip line counts both runs.
PYTEST = $(BIN)/python -m pytest -rs -p tests.support.skip_summary
SKIPS := build/test-skips.txt
test: lint
	@mkdir -p build && rm -f $(SKIPS)
	RIFTD_SKIPS_FILE=$(SKIPS) RIFTD_SKIPS_QUIET=1 $(PYTEST) -n auto -m "not realtime"; a=$$?; \
	RIFTD_SKIPS_FILE=$(SKIPS) $(PYTEST) -m realtime; b=$$?; \
	for rc in $$a $$b; do if [ $$rc -ne 0 ] && [ $$rc -ne 5 ]; then exit $$rc; fi; done; \
	if [ $$a -eq 5 ] && [ $$b -eq 5 ]; then echo "pytest: no tests collected"; fi

# The quick loop while developing: everything but the end-to-end tests marked slow.
test-fast: $(STAMP_TEST)
	$(PYTEST) -n auto -m "not slow"; rc=$$?; if [ $$rc -eq 5 ]; then exit 0; fi; exit $$rc

# mypy checks the package as it installs (riftd.drivers is drivers/, riftd.render is render/, a
# package-dir mapping mypy cannot follow): through a tree of links, so that imports across the layers
# are checked against their real types instead of Any.
TYPECHECK := build/typecheck
lint: $(STAMP_TEST)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	rm -rf $(TYPECHECK)/riftd && mkdir -p $(TYPECHECK)/riftd
	for f in riftd/*; do ln -s ../../../$$f $(TYPECHECK)/riftd/; done
	ln -s ../../../drivers $(TYPECHECK)/riftd/drivers && ln -s ../../../render $(TYPECHECK)/riftd/render
	ln -sfn ../../tests $(TYPECHECK)/tests
	cd $(TYPECHECK) && ../../$(BIN)/mypy --config-file ../../pyproject.toml

# Puts the riftd command on PATH (user site), for use outside .venv.
install:
	$(PY) -m pip install --user .

clean:
	rm -rf $(VENV) build dist *.egg-info

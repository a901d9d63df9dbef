# softarm: the two set-up commands are `make serve` and `make test` (README).
# Both create .venv when missing and install the pinned versions of
# constraints.txt; re-running them installs nothing new. `make docs` builds the
# documentation into site/ (offline); `make screenshots` refreshes the images
# the docs show (docs/images/) from the browser walk-through test.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP_RUN  := $(VENV)/.installed-run
STAMP_TEST := $(VENV)/.installed-test
STAMP_DOCS := $(VENV)/.installed-docs
PLANT ?= king-louie
# TEST_WORKERS=2 runs the suite on two pytest-xdist workers: each file's tests on one worker, the
# tests marked browser or realtime one after the other (tests/conftest.py). One process by default:
# a few tests still run the loop on the wall clock, and the other worker's load can make them miss.
TEST_WORKERS ?= 0
XDIST = $(if $(filter-out 0,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadgroup)

.PHONY: serve test docs screenshots results install install-test install-docs chromium lock clean

serve: install
	$(BIN)/softarm serve --plant $(PLANT)

test: install-test chromium
	$(BIN)/python -m pytest $(XDIST) $(PYTEST_ARGS)

# The documentation, strict (a broken link, a missing page or a docstring griffe cannot read
# fails), into site/. Nothing is fetched: the HTTP API page comes from the app's OpenAPI
# document and the results tables from docs/results/*.json (scripts/docs_hooks.py).
docs: install-docs
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# The screenshots of the docs and the README, taken in Chromium by the five-minute walk
# (tests/test_browser_walkthrough.py) and by the comparison of two recordings
# (tests/test_browser_recordings.py); `make test` writes its own into test-artifacts/.
screenshots: install-test chromium
	SOFTARM_SCREENSHOTS_DIR=docs/images $(BIN)/python -m pytest tests/test_browser_walkthrough.py \
		tests/test_browser_recordings.py::test_operator_compares_the_thesis_weights_with_tuned_ones $(PYTEST_ARGS)

# The results tables of the docs: run the shipped experiments and write docs/results/*.json
# (tens of minutes; scripts/results.py --help).
results: install
	$(BIN)/python scripts/results.py --run

install: $(STAMP_RUN)
install-test: $(STAMP_TEST)
install-docs: $(STAMP_DOCS)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet pip==26.3

$(STAMP_RUN): $(BIN)/python pyproject.toml constraints.txt
	$(PIP) install --quiet -c constraints.txt -e .
	touch $@

$(STAMP_TEST): $(BIN)/python pyproject.toml constraints.txt
	$(PIP) install --quiet -c constraints.txt -e '.[test]'
	touch $@ $(STAMP_RUN) $(STAMP_DOCS)

$(STAMP_DOCS): $(BIN)/python pyproject.toml constraints.txt
	$(PIP) install --quiet -c constraints.txt -e '.[docs]'
	touch $@ $(STAMP_RUN)

# Debian's Chromium for the browser tests (never `playwright install`).
chromium:
	@if [ ! -x /usr/bin/chromium ]; then \
		echo "installing Debian's chromium"; \
		$(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium >/dev/null; \
	fi

# Regenerate constraints.txt from the current venv (after changing dependencies).
lock:
	$(PIP) freeze --exclude-editable | grep -v '^softarm' > constraints.txt

clean:
	rm -rf $(VENV) build *.egg-info site

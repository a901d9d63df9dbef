# softarm: the two set-up commands are `make serve` and `make test` (README).
# Both create .venv when missing and install the pinned versions of
# constraints.txt; re-running them installs nothing new.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
PIP    := $(BIN)/python -m pip
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP_RUN  := $(VENV)/.installed-run
STAMP_TEST := $(VENV)/.installed-test
PLANT ?= king-louie

.PHONY: serve test install install-test chromium lock clean

serve: install
	$(BIN)/softarm serve --plant $(PLANT)

test: install-test chromium
	$(BIN)/python -m pytest $(PYTEST_ARGS)

install: $(STAMP_RUN)
install-test: $(STAMP_TEST)

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet pip==26.3

$(STAMP_RUN): $(BIN)/python pyproject.toml constraints.txt
	$(PIP) install --quiet -c constraints.txt -e .
	touch $@

$(STAMP_TEST): $(BIN)/python pyproject.toml constraints.txt
	$(PIP) install --quiet -c constraints.txt -e '.[test]'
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
	rm -rf $(VENV) build *.egg-info

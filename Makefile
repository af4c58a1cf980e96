# The README's quick start: `make serve` (install + the web study on the embedded default data)
# and `make test` (install + the whole test suite). CI runs `bash .ci/run`, which calls `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: install browser serve test bench

install: $(VENV)/.installed

# constraints.txt pins the CPU build of torch that this project's machines install from disk.
$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	touch $@

# Debian's chromium for the browser tests (Playwright drives the system browser).
browser:
	@bash scripts/install-browser.sh

serve: install
	$(VENV)/bin/airloc serve --host $(HOST) --port $(PORT)

test: install browser
	$(PY) -m pytest -q

bench: install
	@for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b; done

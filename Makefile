# The README's quick start: `make serve` (install + the web study on the embedded default data)
# and `make test` (install + the whole test suite). CI runs `bash .ci/run`, which calls `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
HOST ?= 127.0.0.1
PORT ?= 8000

.PHONY: install browser postgres serve test bench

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

# Debian's PostgreSQL server binaries: the web tests run a second time against a throwaway cluster.
postgres:
	@bash scripts/install-postgres.sh

serve: install
	$(VENV)/bin/airloc serve --host $(HOST) --port $(PORT)

# The whole suite on SQLite, then the web tests again on PostgreSQL (skipped where it is absent).
WEB_TESTS := tests/app/test_web_*.py tests/app/test_researcher*.py tests/app/test_study_sim.py

test: install browser postgres
	$(PY) -m pytest -q
	AIRLOC_TEST_DATABASE=postgresql $(PY) -m pytest -q $(WEB_TESTS)

bench: install
	@for b in benchmarks/*.py; do echo "== $$b"; $(PY) $$b; done

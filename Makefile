VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-unit test-slow bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,demo,cluster]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/aonet quickstart --out quickstart

test: $(STAMP)
	$(PY) -m pytest -q

test-unit: $(STAMP)
	$(PY) -m pytest -q -m 'unit and not slow and not gpu'

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

lint: $(STAMP)
	$(VENV)/bin/ruff check aonet tests benchmarks
	$(VENV)/bin/ruff format --check aonet tests benchmarks

clean:
	rm -rf $(VENV) quickstart .pytest_cache

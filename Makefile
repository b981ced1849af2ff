# The two commands of the README. Both create .venv if it is missing and install the project.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: reproduce test lint

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# Every experiment, regenerating results/.
reproduce: $(STAMP)
	$(PY) -m experiments all

# The whole test suite (slow tests included), then lint.
test: $(STAMP)
	$(PY) -m pytest
	$(PY) -m ruff check .

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

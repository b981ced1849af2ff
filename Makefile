# The two commands of the README. Both create .venv if it is missing and install the project.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: reproduce test lint sysdeps

# The renderer needs the system's EGL and Mesa (software) libraries: install them where missing
# (Debian/Ubuntu, as root); elsewhere say what is needed. Without them rendering falls back to
# PyBullet's TinyRenderer, which aliases (docs/rendering.md) and fails the flicker test.
sysdeps:
	@if ldconfig -p | grep -q 'libEGL.so.1' && ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then :; \
	elif command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri; \
	else echo "warning: EGL/Mesa libraries not found (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri)" >&2; fi

$(STAMP): pyproject.toml | sysdeps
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

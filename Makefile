# The two set-up commands of the README: `make train` and `make test`.
# Each creates .venv if needed, installs torch (the CPU wheel where this machine has one)
# and then psvrl with its dev, ray, sb3 and mpc extras (ray: the local-Ray tests of
# psvrl.collectors; sb3: the tests of psvrl.sb3; mpc: casadi for policy=mpc); reinstalling
# only when pyproject.toml changes.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.psvrl-installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: train test lint wheel-check bench install

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[dev,ray,sb3,mpc,export]"
	rm -f $(VENV)/.psvrl-installed-*
	touch $@

# Train the default task (task=qt_servo); pass overrides with ARGS="key=value ...".
train: $(STAMP)
	$(PY) -m psvrl.train $(ARGS)

# Lint (ruff, pinned in the dev extra), then the whole test suite on every core (pytest-xdist;
# the tests that start a local Ray run one after the other, tests/conftest.py).
# PYTEST_WORKERS=0 runs it in one process; `make lint` runs the lint alone.
PYTEST_WORKERS ?= auto
test: lint
	$(PY) -m pytest -n $(PYTEST_WORKERS) --dist loadgroup $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

# Build the wheel, install it into a fresh venv outside the repository, evaluate and train from
# another directory (.ci/wheel_check; CI runs it after `make test`).
wheel-check: $(STAMP)
	TORCH_SPEC="$(TORCH_SPEC)" PYTHON="$(PYTHON)" bash .ci/wheel_check

bench: $(STAMP)
	$(PY) -m benchmarks.qt_throughput $(ARGS)

# Two commands do all the set-up on a fresh machine:
#   make run    install into .venv, then train GEAR on Four Rooms with oracle labels
#   make test   install into .venv (with test extras and system packages), run the tests
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
export PREFECT_SERVER_ANALYTICS_ENABLED ?= false
export PREFECT_LOGGING_LEVEL ?= WARNING

.PHONY: run test install lock system-deps bench clean

# Installs are locked: requirements.lock pins every package (torch as the CPU wheel on
# this machine's disk, /opt/wheels), so two fresh clones get the same versions. uv installs
# it (about 30 s here, against pip's ~6 min for the unlocked resolve); `make lock`
# writes it again after a change of pyproject.toml's dependencies. Then the bytecode of
# what gear's processes import is written, once (scripts/warm_bytecode.py, two processes
# side by side): this machine sets PYTHONDONTWRITEBYTECODE=1 and uv installs without
# bytecode, so otherwise every process compiles torch, prefect and mlflow from source
# again, 28 s to import gear's flow against 11 s. (compileall over site-packages did the
# same with 2.2 times the CPU: it compiles all 24,700 files.) The recipes below also clear
# PYTHONDONTWRITEBYTECODE, so what a test or run imports beyond that is cached once.
export PYTHONDONTWRITEBYTECODE :=
TORCH_WHEEL := /opt/wheels/torch-2.13.0+cpu-cp311-cp311-manylinux_2_28_x86_64.whl
UV := $(VENV)/bin/uv
UV_PIN := uv==0.13.15

$(STAMP): pyproject.toml requirements.lock Makefile scripts/warm_bytecode.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet $(UV_PIN) 2>&1 | grep -v "is ignored: it is neither" || true
	VIRTUAL_ENV=$(abspath $(VENV)) $(UV) pip install --quiet --python $(PY) -r requirements.lock
	VIRTUAL_ENV=$(abspath $(VENV)) $(UV) pip install --quiet --python $(PY) --no-deps -e .
	$(PY) scripts/warm_bytecode.py
	MLFLOW_LOGGING_LEVEL=WARNING $(PY) -c "from infra.tracking import empty_store_template; empty_store_template()"
	touch $(STAMP)

lock:
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet $(UV_PIN) 2>&1 | grep -v "is ignored: it is neither" || true
	printf 'torch @ file://$(TORCH_WHEEL)\n' > $(VENV)/torch-override.txt
	$(UV) pip compile pyproject.toml --extra test --override $(VENV)/torch-override.txt --python-version 3.11 \
	  --python-platform x86_64-unknown-linux-gnu --quiet -o requirements.lock

install: $(STAMP)

# Debian packages the tests need: EGL for MuJoCo's offscreen renderer, Chromium for
# the labelling-page browser test. Installed only when missing.
system-deps:
	@missing=""; \
	ldconfig -p | grep -q libEGL.so.1 || missing="$$missing libegl1 libgl1 libgles2"; \
	ldconfig -p | grep -q libOSMesa || true; \
	[ -x /usr/bin/chromium ] || missing="$$missing chromium"; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	fi

run: $(STAMP)
	$(VENV)/bin/gear run

# Two test processes side by side (pytest-xdist), each test file in one of them (its
# module fixtures are built once); PYTEST_ARGS adds options, e.g. PYTEST_ARGS="-n 0 -x".
test: $(STAMP) system-deps
	$(PY) -m pytest -q -n 2 --dist loadfile $(PYTEST_ARGS)

bench: $(STAMP)
	$(PY) bench/env_speed.py
	$(PY) bench/methods.py

clean:
	rm -rf $(VENV) gear-data

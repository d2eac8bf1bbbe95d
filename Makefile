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

.PHONY: run test install system-deps bench clean

# torch comes from this machine's disk through pip (uv does not look there); the rest
# through uv, which resolves and downloads in parallel (26 s against pip's ~5 min here).
# If uv cannot be had, pip installs the rest.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0 uv 2>&1 | grep -v "is ignored: it is neither" || true
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/uv pip install --quiet --python $(PY) -e '.[test]' \
	  || $(PY) -m pip install --quiet -e '.[test]' 2>&1 | grep -v "is ignored: it is neither" || true
	$(PY) -c "import torch, prefect, mlflow, mujoco, gymnasium, pandas, pyarrow, cv2, boto3" 
	touch $(STAMP)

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

test: $(STAMP) system-deps
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/env_speed.py
	$(PY) bench/methods.py

clean:
	rm -rf $(VENV) gear-data

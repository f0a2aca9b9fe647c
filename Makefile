# The two commands of the quick start are `make run` and `make test`; both install what is
# missing first. `make install` is idempotent: it redoes the venv only when pyproject.toml
# changes, and the system packages only when they are missing.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: install system-deps run test lint bench assets clean-data

install: $(STAMP) system-deps

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[train,sim,dev]'
	touch $(STAMP)

# MuJoCo renders offscreen on the CPU through EGL (Mesa).
system-deps:
	@if ! ldconfig -p | grep -q 'libEGL_mesa.so.0'; then \
		echo "installing EGL/Mesa for offscreen MuJoCo rendering"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1; \
	fi

run: install
	$(PY) -m sim_worker trial --object pulley --stable-pose 0 --demo

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy grasp db training sim_worker service bench

test: install lint
	$(PY) -m pytest -q

bench: install
	$(PY) bench/trial_throughput.py

assets: install
	$(PY) assets/build.py

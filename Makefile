# Two commands matter: `make demo` (the main job) and `make test` (the suite, lint included).
# Both create the environment first when it is missing and are quick the second time.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# torch first, with the exact pin that takes the CPU wheel on this disk (a range pulls CUDA).
TORCH_PIN := torch==2.13.0
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export RMW_IMPLEMENTATION := rmw_fastrtps_cpp
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: all env demo test lint bench clean

all: test

env: $(STAMP)

$(STAMP): setup.py setup.cfg package.xml scripts/install_ament_index.sh
	@bash scripts/install_system_deps.sh
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install -q --disable-pip-version-check $(TORCH_PIN)
	$(VPY) -m pip install -q --disable-pip-version-check -e '.[ros,test]'
	@bash scripts/install_ament_index.sh $(abspath $(VENV))
	@touch $(STAMP)

# A DDS domain of its own unless ROS_DOMAIN_ID is set: two demos (or a test run) on one host
# would otherwise receive each other's bag replay.
demo: $(STAMP)
	ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-$$((RANDOM % 101 + 1))} $(VPY) -m vrhcf_ros.tools.demo --output demo

lint: $(STAMP)
	$(VENV)/bin/ruff check vrhcf_core msg_adapters vrhcf_ros test launch benchmarks setup.py

test: $(STAMP) lint
	$(VPY) -m pytest -q test

bench: $(STAMP)
	$(VENV)/bin/vrhcf bench --output bench

clean:
	rm -rf $(VENV) build install log *.egg-info

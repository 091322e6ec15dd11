# KALM cell. A new user needs two commands: `make demo` and `make test`. Both set everything up first.
SHELL := /bin/bash
.DEFAULT_GOAL := help
ENV := source scripts/env.sh &&

.PHONY: help setup system venv ros2_ws test lint demo lock clean

help:
	@echo "make demo   - set up, then run the main job (record -> distill -> train -> run in the sim cell)"
	@echo "make test   - set up, then ruff + the test suite"
	@echo "make setup  - system libraries, pinned venv (.venv), colcon build of ros2_ws (idempotent)"
	@echo "make lock   - re-resolve requirements/base.in into requirements/lock.txt"

setup: system venv ros2_ws

system:
	@bash scripts/setup_system.sh

venv: system
	@bash scripts/setup_venv.sh

ros2_ws: venv
	@mkdir -p ros2_ws/log && bash scripts/build_ros2_ws.sh

lint: setup
	@$(ENV) ruff check .

test: setup
	@$(ENV) ruff check . && bash scripts/run_tests.sh

demo: setup
	@$(ENV) kalm demo

lock:
	@bash scripts/lock.sh

clean:
	rm -rf .stamps ros2_ws/build ros2_ws/install ros2_ws/log

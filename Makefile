# The two commands of the README's Quick start. Each sets up what it needs first (scripts/setup.sh).
export MUJOCO_GL ?= egl

.PHONY: setup demo test test-all bench

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/arcticnav demo

test: setup
	.venv/bin/python -m pytest -q

test-all: setup
	.venv/bin/python -m pytest -q -m ""

bench: setup
	.venv/bin/python benchmarks/sim_speed.py

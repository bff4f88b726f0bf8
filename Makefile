# The one definition of each check: README, CI (.ci/run) and CONTRIBUTING all call these.
VENV := .venv/bin
.DEFAULT_GOAL := help

.PHONY: help setup demo test test-rust test-python test-slow test-robot lint lint-rust lint-python typecheck bench fmt

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'

setup: ## create .venv, install pinned dependencies, build the native core
	@bash scripts/setup.sh

demo: setup ## run the main job: `lifd demo` on the built-in default
	$(VENV)/lifd demo

test: setup lint test-rust test-python ## the whole default test suite (lints, Rust, Python)

test-rust:
	cargo test --workspace --exclude lifd-py --quiet

test-python:
	$(VENV)/python -m pytest

test-slow: setup ## the slow tier (wheel install into a fresh venv, large inputs)
	$(VENV)/python -m pytest -m slow

test-robot: setup ## the robot tier: ur_rtde and our clients against the simulated UR5e (fixed ports)
	$(VENV)/python -m pytest -m robot

lint: lint-rust lint-python typecheck ## formatting, clippy, ruff

lint-rust:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets --quiet -- -D warnings

lint-python:
	$(VENV)/ruff check python tests benches
	$(VENV)/ruff format --check python tests benches
	$(VENV)/lint-imports --no-cache --no-logo

typecheck: ## mypy strict on python/lifd and stubtest of lifd._core
	$(VENV)/mypy
	$(VENV)/python -m mypy.stubtest lifd._core --allowlist stubtest-allowlist.txt

bench: setup ## criterion benches, then the Python side-by-side comparison
	cargo bench -p lifd-benches
	$(VENV)/python benches/python/bench_sci.py
	$(VENV)/python benches/python/bench_buffer.py
	$(VENV)/python benches/python/bench_encoder.py
	$(VENV)/python benches/python/bench_imagine.py
	$(VENV)/python benches/python/bench_render.py
	$(VENV)/python benches/python/bench_act.py
	$(VENV)/python benches/python/bench_train.py
	$(VENV)/python benches/python/bench_control_timing.py

fmt: ## apply rustfmt and ruff format
	cargo fmt --all
	$(VENV)/ruff format python tests benches
	$(VENV)/ruff check --fix python tests benches

# BREATH-VL navigator. `make demo` and `make test` each run `make setup` first.
SHELL := /bin/bash
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out
PYTEST_ARGS ?=

.PHONY: setup demo test lint unit bench clean help

help:
	@echo "make setup  - Debian packages + .venv with pinned Python packages (idempotent)"
	@echo "make demo   - generate the bundled phantom case, track it (breath-vl), report into $(OUT)/demo"
	@echo "make test   - lint (ruff, mypy) and the whole test suite"
	@echo "make bench  - timed measurements, printed, not asserted: case generation speed; every"
	@echo "              tracking method on five cached phantom cases -> $(OUT)/bench/tracking/bench.md"

setup:
	@bash scripts/setup.sh

demo: setup
	$(BIN)/breathvl sim case --seed 7 --frames 300 --out $(OUT)/demo/case
	$(BIN)/breathvl track --case $(OUT)/demo/case --method breath-vl --out $(OUT)/demo/result
	$(BIN)/breathvl report --case $(OUT)/demo/case --result $(OUT)/demo/result --out $(OUT)/demo/report.html
	@echo "demo: open $(OUT)/demo/report.html"

lint: setup
	$(BIN)/ruff check breathvl tests bench
	$(BIN)/mypy breathvl

test: lint
	$(BIN)/pytest -q $(PYTEST_ARGS)

bench: setup
	$(BIN)/python bench/case_generation.py --frames 1000 --out $(OUT)/bench
	$(BIN)/python bench/tracking.py --out $(OUT)/bench

clean:
	rm -rf $(OUT) .pytest_cache .mypy_cache .ruff_cache

# BREATH-VL navigator. `make demo` and `make test` each run `make setup` first.
SHELL := /bin/bash
VENV := .venv
BIN := $(VENV)/bin
OUT ?= out
PYTEST_ARGS ?=
# test processes (pytest-xdist; each test module stays in one process, so its
# module fixtures, a stack or a redis-server, are started once); 0 = in this process
TEST_WORKERS ?= 2

.PHONY: setup demo up down status protos dist test lint unit bench models vlm clean help

help:
	@echo "make setup   - Debian packages + .venv with pinned Python packages (idempotent)"
	@echo "make demo    - the bundled phantom case tracked through the stack's Track stream"
	@echo "               (make up, breathvl-client track, metrics, report, make down)"
	@echo "make up      - redis-server, perception, registration, vlm, gateway and the job"
	@echo "               worker as local processes (logs: $(OUT)/stack/logs); waits for /readyz"
	@echo "make down    - stop exactly what make up started; make status - what runs"
	@echo "make protos  - regenerate protos/python/breathvl_wire/v1 (the gRPC stubs) from"
	@echo "               protos/ (grpcio-tools; the stubs' imports made relative)"
	@echo "make dist    - the wheels of breathvl-wire, breathvl-client and breathvl -> dist/"
	@echo "               (a UI's machine: pip install dist/breathvl_wire-*.whl"
	@echo "               dist/breathvl_client-*.whl)"
	@echo "make test    - lint (ruff, mypy) and the whole test suite"
	@echo "make models  - retrain the shipped perception models from scratch (cases, torch"
	@echo "               training, ONNX export + cards, held-out evaluation) -> $(OUT)/models,"
	@echo "               copied into breathvl/perception/models"
	@echo "make vlm     - retrain the shipped vision-language model from scratch (phantoms,"
	@echo "               VQA export, training on CPU, served by transformers serve and"
	@echo "               measured with breathvl vqa eval beside the atlas, model card)"
	@echo "               -> $(OUT)/vlm, copied into breathvl/vlm/model (about an hour)"
	@echo "make bench   - timed measurements, printed, not asserted: case generation speed;"
	@echo "               every tracking method on five cached phantom cases; the Track"
	@echo "               stream's frame rate against the library's; concurrent live"
	@echo "               sessions at 15 fps until p95 > 100 ms or > 1 % drops; perception"
	@echo "               with and without the learned models (held-out metrics, tracking);"
	@echo "               the models on real bronchoscope video (a picture); the fault table"
	@echo "               (each process SIGKILLed under load) -> $(OUT)/bench/"

setup:
	@bash scripts/setup.sh

demo: setup
	@OUT=$(OUT) bash scripts/demo.sh

up: setup
	@$(BIN)/python scripts/stack.py up --out $(OUT)

down:
	@$(BIN)/python scripts/stack.py down --out $(OUT)

# exit code 3 is stack.py's "nothing runs": an answer, not a failure
status:
	@$(BIN)/python scripts/stack.py status --out $(OUT) || [ $$? -eq 3 ]

# The generated code is committed (a fresh clone works without this step);
# tests/unit/test_protos_generated.py fails when it is stale. protoc writes stubs
# that import each other as `breathvl.v1`; generate.py makes those imports relative
# (they live in breathvl_wire.v1).
protos: setup
	$(BIN)/python protos/python/generate.py

# The wheels of the three distributions. The client's depends on breathvl-wire by
# name (BREATHVL_WIRE_REQUIREMENT, clients/python/setup.py), not on this folder.
dist: setup
	rm -rf dist
	$(BIN)/python -m pip wheel -q --no-deps --wheel-dir dist ./protos/python .
	BREATHVL_WIRE_REQUIREMENT=breathvl-wire==0.1.0 \
	  $(BIN)/python -m pip wheel -q --no-deps --wheel-dir dist ./clients/python
	@ls dist

lint: setup
	$(BIN)/ruff check breathvl services clients/python protos/python scripts tests bench
	$(BIN)/mypy breathvl services clients/python/breathvl_client protos/python/breathvl_wire \
	  scripts/stack.py scripts/stack_processes.py

test: lint
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

bench: setup
	$(BIN)/python bench/case_generation.py --frames 1000 --out $(OUT)/bench
	$(BIN)/python bench/tracking.py --out $(OUT)/bench
	$(BIN)/python bench/frame_motion.py --out $(OUT)/bench/frame-motion --cases \
	  $(OUT)/bench/cases/seed-201,$(OUT)/bench/cases/seed-202,$(OUT)/bench/cases/seed-203,$(OUT)/bench/cases/heavy-251
	$(BIN)/python bench/stack_throughput.py --out $(OUT)/bench
	$(BIN)/python bench/load.py --out $(OUT)/bench
	$(BIN)/python bench/perception.py --out $(OUT)/bench
	$(BIN)/python bench/real_video_perception.py --out $(OUT)/bench/real-video
	$(BIN)/python bench/faults.py --out $(OUT)/bench
	$(BIN)/python bench/ct_maps.py --out $(OUT)/bench/ct-maps

models: setup
	$(BIN)/breathvl models train --out $(OUT)/models --ship breathvl/perception/models

# one torch thread for the training and the engine: on a 2-core machine that is also
# busy, two threads spin against each other and run up to 9 times slower
# (docs/vlm-model-card.md)
vlm: setup
	$(BIN)/breathvl vlm build --out $(OUT)/vlm --ship breathvl/vlm/model --threads 1

clean:
	rm -rf $(OUT) dist .pytest_cache .mypy_cache .ruff_cache

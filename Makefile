# drarl-sumo: the verbs. Every target that needs the virtualenv builds it first, so a fresh
# clone needs nothing but `make run` or `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# torch first, pinned: an unpinned torch (asked for by torchrl) would pull a multi-GB CUDA build
TORCH  := torch==2.13.0

.PHONY: setup test run bench nets lint clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e ".[test]"
	@touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

# the main job, on the embedded default: `drarl serve` (loopback, one process), a small mix of
# generated cases uploaded with `drarl upload`, their reasons as a table, then a clean stop
DEMO_FAMILIES := pedestrian_rush cut_in casual
run: $(STAMP)
	@rm -rf runs/demo && mkdir -p runs/demo
	@for f in $(DEMO_FAMILIES); do \
		$(BIN)/drarl generate $$f --n 3 --seed 21 --out runs/demo/$$f --quiet || exit 1; done
	$(BIN)/python -m drarl_sumo.service.demo $(addprefix runs/demo/,$(DEMO_FAMILIES)) --data runs/demo/service

# the benchmarks compare against highway-env (the `bench` extra)
bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e ".[bench]"
	@for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

nets: $(STAMP)
	$(BIN)/drarl nets build

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check drarl_sumo benchmarks

clean:
	rm -rf runs .pytest_cache .ruff_cache .hypothesis

# `make run` and `make test` each work on a fresh clone with only Python present. `make run` installs only the
# runtime dependencies; `make test` adds the test extras (pytest, hypothesis, Ray, torch, TensorBoard) to the same venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
CREATED := $(VENV)/.created
RUN_STAMP := $(VENV)/.installed-run
TEST_STAMP := $(VENV)/.installed-test

.PHONY: run test bench clean

$(CREATED):
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	touch $(CREATED)

$(RUN_STAMP): pyproject.toml $(CREATED)
	$(BIN)/python -m pip install --quiet -e .
	touch $(RUN_STAMP)

$(TEST_STAMP): pyproject.toml $(CREATED)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(TEST_STAMP) $(RUN_STAMP)

run: $(RUN_STAMP)
	$(BIN)/covariant reproduce two-state --out results --overwrite

test: $(TEST_STAMP)
	$(BIN)/python -m pytest -q

bench: $(TEST_STAMP)
	$(BIN)/python benchmarks/bench_startup.py
	$(BIN)/python benchmarks/bench_exact.py
	$(BIN)/python benchmarks/bench_solvers.py
	$(BIN)/python benchmarks/bench_sampler.py
	$(BIN)/python benchmarks/bench_two_state_sampled.py
	$(BIN)/python benchmarks/bench_actor_critic.py
	$(BIN)/python benchmarks/bench_ray.py
	$(BIN)/python benchmarks/bench_tetris.py
	$(BIN)/python benchmarks/bench_lqr.py
	$(BIN)/python benchmarks/bench_cartpole.py

clean:
	rm -rf $(VENV) results build src/*.egg-info .pytest_cache

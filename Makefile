# `make run` and `make test` each work on a fresh clone with only Python present. `make run` installs only the
# runtime dependencies; `make test` adds the test extras (pytest, pytest-xdist, hypothesis, Ray, torch, TensorBoard) to the same venv.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
CREATED := $(VENV)/.created
RUN_STAMP := $(VENV)/.installed-run
TEST_STAMP := $(VENV)/.installed-test

.PHONY: run test lint bench figures peers clean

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

# Whole test files spread over this many pytest-xdist workers (1: no workers, one process as plain `pytest` runs).
TEST_WORKERS ?= 2

test: $(TEST_STAMP)
	$(BIN)/python -m pytest -q $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

# ruff (the dev extra) with the rules pyproject.toml names, over the sources, tests and benchmarks.
lint: $(TEST_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,dev]'
	$(BIN)/python -m ruff check src tests benchmarks

# Every figure of benchmarks/RESULTS.md, rerun (about an hour on 2 cores) and its tables regenerated from the
# records the scripts write into benchmarks/results/. MDPTETRIS: a hand-built mdptetris_play_games (docs/tetris.md);
# without it the C comparison is skipped and its old record stays.
MDPTETRIS ?=
peers:
	bash benchmarks/peers/setup_mushroom.sh
	bash benchmarks/peers/setup_sb3.sh
	bash benchmarks/peers/setup_tetris_gymnasium.sh

figures: $(TEST_STAMP) peers
	$(BIN)/python benchmarks/bench_exact.py --dense-max 1000
	$(BIN)/python benchmarks/bench_reproduce.py two-state --repeats 3
	$(BIN)/python benchmarks/bench_sampler.py --episodes 100,1000 --repeats 3 --peer-repeats 1
	$(BIN)/python benchmarks/bench_solvers.py
	$(BIN)/python benchmarks/bench_two_state_sampled.py
	$(BIN)/python benchmarks/bench_actor_critic.py
	$(BIN)/python benchmarks/bench_ray.py
	$(BIN)/python benchmarks/bench_tetris.py
	$(if $(MDPTETRIS),$(BIN)/python benchmarks/bench_tetris_vs_c.py --mdptetris $(MDPTETRIS),@echo "MDPTETRIS not given: the C comparison is skipped")
	$(BIN)/python benchmarks/bench_tetris_learning.py --eval-games 20 --eval-max-pieces 5000000
	$(BIN)/python benchmarks/bench_reproduce.py lqr
	$(BIN)/python benchmarks/bench_lqr.py
	$(BIN)/python benchmarks/bench_cartpole.py
	$(BIN)/python benchmarks/bench_cartpole_loop.py --repeats 5
	$(BIN)/python benchmarks/bench_cartpole_mlp.py
	$(BIN)/python benchmarks/bench_cartpole_mlp.py --baseline value --value-function mlp:64,64 --gae-lambda 0.95 \
		--beta 0.99 --step 0.1414 --max-kl 0.01 --eval-every 1 --out benchmarks/results/cartpole_mlp_value.json
	$(BIN)/python benchmarks/bench_fvp.py --repeats 9 --products 15
	$(BIN)/python benchmarks/bench_pulled_back.py
	$(BIN)/python -m pip install --quiet -e '.[mujoco]'  # the MuJoCo tasks of the env floor
	OMP_NUM_THREADS=1 $(BIN)/python benchmarks/bench_env_floor.py
	$(BIN)/python benchmarks/bench_network_dtype.py --tasks HalfCheetah-v5 Walker2d-v5 --budget 100000 --repeats 3
	$(BIN)/python benchmarks/bench_reproduce.py memory -- --starts 6
	$(BIN)/python benchmarks/bench_startup.py --repeats 10
	$(BIN)/python benchmarks/bench_defaults.py --sizes 0.02,0.05,0.1 --kl-multiples 1,4 --seeds 3
	$(BIN)/python benchmarks/results_tables.py

bench: figures

clean:
	rm -rf $(VENV) results build src/*.egg-info .pytest_cache

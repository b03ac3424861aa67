# The two commands of the README: `make main` (the main job) and `make test` (the test suite).
# Each creates the virtual environment on first use; nothing needs installing by hand.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: main test test-slow bench paper demo study tune10 vs-baselines initial-gains

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

main: $(VENV)/.installed
	$(VENV)/bin/marse-tune --force

# Two pytest workers: a test's time is mostly XLA compiling on one core (~110 % CPU), so two workers
# use both of CI's cores. TEST_WORKERS=0 runs in one process.
TEST_WORKERS ?= 2
test: $(VENV)/.installed
	$(PY) -m pytest -n $(TEST_WORKERS) --dist worksteal --durations=25

test-slow: $(VENV)/.installed
	$(PY) -m pytest -m slow -n $(TEST_WORKERS) --dist worksteal --durations=25

demo: $(VENV)/.installed
	$(VENV)/bin/marse-demo --out results/demo

# The default scenario's gradient by truncated windows (the default) against the whole 10 s gradient
# and a smoothed plant sign (docs/tuning.md)
tune10: $(VENV)/.installed
	$(VENV)/bin/marse-tune --out results/tune10/window1.toml --force
	$(VENV)/bin/marse-tune --grad-window 0 --out results/tune10/whole.toml --force
	$(VENV)/bin/marse-tune --friction-smooth 0.01 --out results/tune10/window1_smooth.toml --force

# The default tuner against the strongest CMA-ES at equal wall-clock, compile included, one process per
# run, nothing else on the machine (docs/tuning.md, "Against CMA-ES"). First the CMA-ES configuration
# (8 configurations x 3 seeds at 60 s, chosen on selection draws; ~27 min on 2 cores), then 10 seeds at
# 60 s (~23 min) and 3 at 240 s (~26 min), each rechecked on 256 other held-out draws.
CMAES_CONFIGS = cmaes_d8_p16 cmaes_d8_p16_lr cmaes_d8_pdef cmaes_d8_pdef_lr cmaes_d16_p16 cmaes_d16_p16_lr cmaes_d16_pdef cmaes_d16_pdef_lr
# the best_gradient_free of cmaes_configs.json (set it to what that run chose)
BEST_CMAES ?= cmaes_d8_pdef
vs-baselines: $(VENV)/.installed
	$(PY) benchmarks/tuner_vs_baselines.py --budget 60 --seeds 0 1 2 --methods $(CMAES_CONFIGS) --out results/tuning/budget_60/cmaes_configs.json --force
	$(PY) benchmarks/tuner_vs_baselines.py --budget 60 --seeds 0 1 2 3 4 5 6 7 8 9 --methods gradient $(BEST_CMAES) --force
	$(PY) benchmarks/heldout_recheck.py results/tuning/budget_60/vs_baselines.json --force
	$(PY) benchmarks/tuner_vs_baselines.py --budget 240 --seeds 0 1 2 --methods gradient $(BEST_CMAES) --force
	$(PY) benchmarks/heldout_recheck.py results/tuning/budget_240/vs_baselines.json --force

# Every controller tuned alike (3 seeds each, the default budget: 60 steps of 8 draws), then evaluated on 1000 draws of the
# scenario and 500 of each of four stress sets (docs/study.md; ~50 min on 2 cores)
# The study's initial gain files: each law's best stable point of a small grid, checked against
# configs/tune_init_*.toml (docs/study.md; ~3 min on 2 cores)
initial-gains: $(VENV)/.installed
	$(PY) -m marse_jax.cli.initial_gains

study: $(VENV)/.installed
	$(VENV)/bin/marse-study --out results/study --force

paper: $(VENV)/.installed
	$(VENV)/bin/marse-reproduce --out results/paper --force

bench: $(VENV)/.installed
	taskset -c 0 $(PY) benchmarks/plant.py --json results/bench/plant_cpu1core.json
	$(PY) benchmarks/fractional.py --json results/bench/fractional_cpu.json
	$(PY) benchmarks/suite.py --batches 1 --json results/bench/suite_cpu_b1.json
	$(PY) benchmarks/suite.py --batches 16 256 1024 --skip mjx ours-mjx numpy --json results/bench/suite_cpu_batch.json
	taskset -c 0 $(PY) benchmarks/suite.py --batches 1 --steps 10000 --reps 2 --skip mjx ours-mjx numpy --integrator euler --json results/bench/suite_cpu1core_10s_euler.json
	taskset -c 0 $(PY) benchmarks/suite.py --batches 1 --steps 10000 --reps 2 --skip mjx ours-mjx numpy mujoco --integrator euler --gl-block 0 --json results/bench/suite_cpu1core_10s_euler_b0.json
	taskset -c 0 $(PY) benchmarks/suite.py --batches 1 --steps 10000 --reps 2 --skip mjx ours-mjx numpy --json results/bench/suite_cpu1core_10s_rk4.json
	taskset -c 0 $(PY) benchmarks/pieces.py --json results/bench/pieces_cpu1core.json
	taskset -c 0 $(PY) benchmarks/grad.py --seeds 1 --horizons 1 5 10 --checkpoint 0 100 --reps 1 --json results/bench/grad_cpu1core.json

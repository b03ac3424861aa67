#!/usr/bin/env bash
# The GPU measurements that docs/*.md and configs/*.toml cite, as named tasks:
#
#   bash benchmarks/gpu.sh TASK [TASK ...]   # on the GPU machine, from the repository root, .wheels carried
#   bash benchmarks/gpu.sh --list            # the tasks, one line each
#
# Before the first task it installs the carried wheels (benchmarks/device_setup.sh: mujoco, mujoco-mjx
# and their pure-Python deps; the GPU machine has jax but no MuJoCo and no internet), sets $OUT
# (default ./gpu_out) and prints the GPU's name and memory. Every command runs under `t LIMIT CMD...`:
# CMD under a time limit of LIMIT s, its output filtered and cut to its last ${TAIL:-$TAIL_DEFAULT}
# lines, then its rc and wall time; so a slow command leaves the others their time. Outputs (JSON,
# logs, gain files) go under $OUT. Each task is sized for one device call of <= 10 min; the knobs
# (environment variables) of each task are listed above its function, each with its default; a knob
# set for a call applies to every task of that call that reads it (LIMIT, M, TOP, ...).
# docs/backends.md, "Running the GPU scripts", says how to fetch the wheels.

# ---- machinery ----------------------------------------------------------------------------------

setup() {
  source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
  export PYTHONUNBUFFERED=1
  OUT=${OUT:-gpu_out}; mkdir -p $OUT; export OUT
  nvidia-smi --query-gpu=name,memory.total --format=csv
}

# t LIMIT CMD...: CMD under a time limit of LIMIT s, output filtered and cut to its last lines, rc, wall time.
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -${TAIL:-${TAIL_DEFAULT:-30}}; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }

# tune_run TAG [marse-tune flags...]: configs/gpu.toml's tuning run (marse-tune, no held-out
# report) writing $OUT/TAG.toml (--force), its .report.json (timing) beside it and the log $OUT/TAG.log. Prints the step
# lines 0, 1, 2, 50, 99 (each with its time; step 0 holds the compile) and the mean time per later step.
tune_run() {
  local tag=$1; shift
  python -m marse_jax.cli.tune --config configs/gpu.toml --out $OUT/$tag.toml --force --no-report "$@" > $OUT/$tag.log 2>&1
  local rc=$?; echo "rc=$rc"
  grep -E "step +(0|1|2|50|99)/|wrote|rror" $OUT/$tag.log
  [ -f $OUT/$tag.report.json ] && python -c "import json, sys
r = json.load(open(sys.argv[1])); t = r['timing']; n = len(r['history'])
print(f'per step {t[\"steps_s\"] / max(n - 1, 1):.3f} s over steps 1-{n - 1}, first step (with the compile) {t[\"first_step_s\"]:.1f} s')" $OUT/$tag.report.json
  return $rc
}
export -f tune_run

# the gains and final loss of gain file $1 (not its header, which names the file)
gains_of() { sed -n '/^\[gains\]/,$p' "$1"; }

# heldout NAME FILES...: held-out cost of configs/tune_init.toml, $PRIOR and FILES (benchmarks/heldout.py:
# configs/gpu.toml's 1024 held-out draws, exact sign, float64) -> $OUT/heldout_NAME.json
heldout() {
  local name=$1; shift
  TAIL=20 t ${LIMIT_HELDOUT:-150} python benchmarks/heldout.py --config configs/gpu.toml --json $OUT/heldout_$name.json \
    configs/tune_init.toml $PRIOR "$@"
}

# ---- the plant and the closed loop --------------------------------------------------------------

# The Pallas plant step alone against the XLA step (RK4, float32, 64 steps, each float32 form's error
# against float64), and float32 closed loops, native and pallas, against native float64.
# BATCHES (4096 262144), CLOSED_LOOP (1024 rollouts of 1 s; 0: none), LIMIT (150).
task_plant_step() {
  local TAIL_DEFAULT=30
  local cl=${CLOSED_LOOP:-1024}
  t ${LIMIT:-150} python benchmarks/pallas_plant.py --batch ${BATCHES:-4096 262144} --steps 64 \
    $([ "$cl" != 0 ] && echo --closed-loop $cl) --json $OUT/pallas_plant.json
}

# The closed loop at large batch: ours with the XLA plant, ours with the Pallas plant, MJX-PD; GL blocks
# of 64, 256 steps, float32; RK4, then semi-implicit Euler. BATCHES (65536 262144), LIMIT (220 each).
task_plant_suite() {
  local TAIL_DEFAULT=30
  for integ in rk4 euler; do
    t ${LIMIT:-220} python benchmarks/suite.py --batches ${BATCHES:-65536 262144} --skip ours-mjx numpy mujoco \
      --gl-block 64 --integrator $integ --json $OUT/suite_${integ}_b64.json
  done
}

# The closed loop at small batch, RK4: the Pallas plant, MJX-PD and MuJoCo C on the host's threads.
# BATCHES (1 1024 16384), LIMIT (250).
task_small_batch_suite() {
  local TAIL_DEFAULT=30
  t ${LIMIT:-250} python benchmarks/suite.py --batches ${BATCHES:-1 1024 16384} --skip ours ours-mjx numpy \
    --gl-block 64 --json $OUT/suite_rk4_b64_sweep.json
}

# Semi-implicit Euler, the Pallas plant against MJX-PD: as compiled by default, then both loops
# unrolled UNROLL steps (LoopConfig.unroll; suite.py --unroll applies it to the MJX loop too).
# BATCHES (4096 65536 262144), BATCHES_UNROLLED (1024 4096 16384 65536), UNROLL (4),
# LIMIT (150), LIMIT_UNROLLED (250).
task_euler_suite() {
  local TAIL_DEFAULT=24 u=${UNROLL:-4}
  t ${LIMIT:-150} python benchmarks/suite.py --batches ${BATCHES:-4096 65536 262144} --skip ours ours-mjx numpy mujoco \
    --gl-block 64 --integrator euler --json $OUT/suite_euler_b64.json
  t ${LIMIT_UNROLLED:-250} python benchmarks/suite.py --batches ${BATCHES_UNROLLED:-1024 4096 16384 65536} \
    --skip ours ours-mjx numpy mujoco --gl-block 64 --integrator euler --unroll $u --json $OUT/suite_euler_b64_u$u.json
}

# Euler, both loops unrolled 4 steps, the Pallas plant against MJX-PD at small batch, then the same in a
# second process with XLA recording whole while loops into CUDA graphs
# (--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL, not in XLA's default list).
# BATCHES (1024 4096), LIMIT (115 each).
task_cuda_graphs() {
  local TAIL_DEFAULT=24
  local a=(--batches ${BATCHES:-1024 4096} --skip ours ours-mjx numpy mujoco --gl-block 64 --integrator euler --unroll 4)
  t ${LIMIT:-115} python benchmarks/suite.py "${a[@]}" --json $OUT/suite_euler_b64_u4.json
  XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL t ${LIMIT:-115} python benchmarks/suite.py "${a[@]}" \
    --json $OUT/suite_euler_b64_u4_graphs.json
}

# Where the closed loop's time goes, kernel by kernel (benchmarks/profile.py: Euler, GL blocks of 64,
# 256 steps): the Pallas plant and the XLA plant at 65 536 (with the optimised HLO to look the kernel
# names up in), the Pallas plant at 4096 with both loops unrolled 4 steps. TOP (12), LIMIT (60 each).
task_profile_loop() {
  local TAIL_DEFAULT=40
  for be in pallas native; do
    t ${LIMIT:-60} python benchmarks/profile.py --batch 65536 --backend $be --top ${TOP:-12} \
      --json $OUT/profile_euler_${be}_65536.json --hlo $OUT/hlo_euler_${be}_65536.txt
  done
  t ${LIMIT:-60} python benchmarks/profile.py --batch 4096 --backend pallas --top ${TOP:-12} --unroll 4 \
    --json $OUT/profile_euler_pallas_4096_u4.json
}

# The GL blocks' flush alone at 65 536 arms in the forms of its multiply-and-sum (the library's, the
# packed Pallas kernel, ...; benchmarks/flush.py), each checked equal to the first.
# ONLY (all forms; e.g. "library packed"), LIMIT (60).
task_flush_kernel() {
  local TAIL_DEFAULT=24
  t ${LIMIT:-60} python benchmarks/flush.py --batch 65536 ${ONLY:+--only $ONLY} --json $OUT/flush_65536.json
}

# ---- the tuning step ----------------------------------------------------------------------------

# Compile time of each Pallas kernel of the tuning gradient alone, per parameter form and dtype
# (benchmarks/kernel_compile.py), JOBS compiles at once, each in its own process (the times include
# the contention). FORMS (constant kinematic drawn), KERNELS (step step_adjoint), JOBS (12), LIMIT (530).
task_kernel_compile() {
  local TAIL_DEFAULT=40
  t ${LIMIT:-530} python benchmarks/kernel_compile.py --forms ${FORMS:-constant kinematic drawn} \
    --kernels ${KERNELS:-step step_adjoint} --jobs ${JOBS:-12} --json $OUT/kernel_compile_gpu.json
}

# configs/gpu.toml's tuning run (100 steps over 1024 rollouts x 10 s, marse-tune without the held-out
# report), once per dtype: logs $OUT/tune_gpu_DTYPE[_mM].log with every step's time, gain file and
# .report.json beside them. DTYPES (float64; "float64 float32" for both, one after the other),
# M (--window-sample M; unset: the config's 3; 0: every window), TUNE_ARGS (more marse-tune flags, e.g.
# "--grad-window 0" with M=0 for the whole gradient, "--steps 12"), LIMIT (300 per run).
task_tune_gpu_config() {
  local TAIL_DEFAULT=20
  for dt in ${DTYPES:-float64}; do
    t ${LIMIT:-300} bash -c 'tune_run "$@"' _ tune_gpu_$dt${M:+_m$M} --dtype $dt ${M:+--window-sample $M} ${TUNE_ARGS:-}
  done
}

# One tuning step's time taken apart (benchmarks/profile_tune.py on configs/gpu.toml, in one process:
# compile apart from run, compiled memory): VARIANTS (forward vg; vg_all is vg with every window
# differentiated, vg_seq the windows one after another, vg_sample1/3/5, vg_bgains, vg_noremat, ...),
# TRACE (a variant profiled kernel by kernel; unset: none), DURATION (10 s), DTYPE (float64),
# REPEAT (2), TOP (30), LIMIT (300).
task_profile_tune() {
  local TAIL_DEFAULT=60
  t ${LIMIT:-300} python benchmarks/profile_tune.py --duration ${DURATION:-10} --dtype ${DTYPE:-float64} \
    --repeat ${REPEAT:-2} --top ${TOP:-30} ${TRACE:+--trace $TRACE} --variants ${VARIANTS:-forward vg} \
    --json $OUT/profile_tune_gpu.json
}

# Is a window-sampled gradient as good a tuner as the full one? configs/gpu.toml's tuning run with
# every window differentiated (FULL=1), then with M of the 10 for each M of MS, then the held-out cost
# of each result, of configs/tune_init.toml and of the gain files in PRIOR: $OUT/window_sample_*.toml,
# .report.json, .log, heldout_window_sample.json.
# FULL (1; 0: not the full run), MS (3 5), PRIOR (none), LIMIT_FULL (200), LIMIT (150 per sampled run),
# LIMIT_HELDOUT (150).
task_window_sample() {
  local TAIL_DEFAULT=20
  [ "${FULL:-1}" != 0 ] && t ${LIMIT_FULL:-200} bash -c 'tune_run "$@"' _ window_sample_all --window-sample 0
  for m in ${MS:-3 5}; do t ${LIMIT:-150} bash -c 'tune_run "$@"' _ window_sample_m$m --window-sample $m; done
  heldout window_sample $OUT/window_sample_*.toml
}

# The copies left in configs/gpu.toml's compiled value_and_grad on the GPU that are not inside a fusion
# (benchmarks/hlo_copies.py: shape, bytes, runs per call), with the law reading the updated GL history
# (the loop's order) and, for comparison, the history before the update writes it (--no-law-state). TOP (40), LIMIT (120).
task_hlo_copies() {
  local TAIL_DEFAULT=45
  t ${LIMIT:-120} python benchmarks/hlo_copies.py --top ${TOP:-40} --json $OUT/hlo_copies_gpu.json
  t ${LIMIT:-120} python benchmarks/hlo_copies.py --top ${TOP:-40} --no-law-state --json $OUT/hlo_copies_gpu_old_order.json
}

# The default tuner against CMA-ES at the same whole wall time (process start, compile included) on
# configs/gpu.toml: benchmarks/tuner_vs_baselines.py, CMA-ES with the same DRAWS draws for every
# candidate of a generation, every result on 1024 held-out draws -> $OUT/vs_baselines_gpu.json.
# BUDGET (120 s per run), SEEDS (0), DRAWS (64), LIMIT (580).
task_vs_baselines() {
  TAIL=40 t ${LIMIT:-580} python benchmarks/tuner_vs_baselines.py --config configs/gpu.toml --budget ${BUDGET:-120} \
    --seeds ${SEEDS:-0} --methods gradient cmaes_d${DRAWS:-64}_p16 --heldout 1024 --selection 256 \
    --out $OUT/vs_baselines_gpu.json --force
}

# ---- the tasks ----------------------------------------------------------------------------------

TASKS=(
  "plant-step|the Pallas plant step alone against the XLA step, and float32 closed loops against float64 (pallas_plant.py)"
  "plant-suite|closed loop at 65 536 / 262 144, RK4 and Euler: XLA plant, Pallas plant, MJX-PD (suite.py)"
  "small-batch-suite|closed loop at 1 / 1024 / 16 384, RK4: Pallas plant, MJX-PD, MuJoCo C (suite.py)"
  "euler-suite|closed loop, Euler, Pallas plant against MJX-PD, as compiled and with both loops unrolled 4 steps (suite.py)"
  "cuda-graphs|Euler, unrolled 4, at 1024 / 4096, without and with XLA's while loops as CUDA graphs (suite.py)"
  "profile-loop|the closed loop kernel by kernel: Pallas and XLA plant at 65 536, Pallas unrolled at 4096 (profile.py)"
  "flush-kernel|the GL blocks' flush alone at 65 536 in each form of its multiply-and-sum (flush.py)"
  "kernel-compile|compile time of each Pallas kernel of the tuning gradient, per parameter form and dtype (kernel_compile.py)"
  "tune-gpu-config|configs/gpu.toml's 100-step tuning run per dtype, time per step (marse-tune)"
  "profile-tune|one tuning step taken apart: forward pass, value_and_grad variants, kernel trace (profile_tune.py)"
  "window-sample|tuning runs with every window and with M of them differentiated, then their held-out costs (marse-tune, heldout.py)"
  "hlo-copies|the copies left in configs/gpu.toml's compiled value_and_grad on the GPU (hlo_copies.py)"
  "vs-baselines|the default tuner against CMA-ES at the same whole wall time on configs/gpu.toml (tuner_vs_baselines.py)"
)

list() { for e in "${TASKS[@]}"; do printf '%-18s %s\n' "${e%%|*}" "${e#*|}"; done; }
known() { for e in "${TASKS[@]}"; do [ "${e%%|*}" = "$1" ] && return 0; done; return 1; }

if [ $# = 0 ] || [ "$1" = -h ] || [ "$1" = --help ]; then
  echo "usage: bash benchmarks/gpu.sh TASK [TASK ...]   (on the GPU machine, from the repository root, .wheels carried)"
  echo "       bash benchmarks/gpu.sh --list"
  echo "knobs: environment variables, listed above each task's function in benchmarks/gpu.sh"
  echo; list; [ $# = 0 ] && exit 2; exit 0
fi
if [ "$1" = --list ]; then list; exit 0; fi
for task in "$@"; do
  known "$task" || { echo "gpu.sh: no task '$task'; the tasks:" >&2; list >&2; exit 2; }
done
setup
for task in "$@"; do
  echo "##### $task"
  task_${task//-/_}
done
true

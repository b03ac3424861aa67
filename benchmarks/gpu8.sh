# Issue 5's GPU target, with the Pallas kernels and their adjoint kernels (pallas_plant.ADJOINT):
# value_and_grad of the tuning loss over 1024 seeds x 10 s against its forward pass, native (XLA)
# against pallas, GL sums per step (the tuning default) and in blocks of 64, float64 as the tuner
# runs: `bash benchmarks/gpu8.sh`, .wheels carried; outputs under $OUT. Not run yet.
source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
OUT=${OUT:-gpu_out}; mkdir -p $OUT
nvidia-smi --query-gpu=name,memory.total --format=csv
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -${TAIL:-24}; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }
t 200 python benchmarks/grad.py --seeds 1024 --horizons 1 10 --checkpoint 100 --backends pallas --gl-block 64 --reps 1 --json $OUT/grad_pallas_b64.json
t 200 python benchmarks/grad.py --seeds 1024 --horizons 1 10 --checkpoint 100 --backends pallas --reps 1 --json $OUT/grad_pallas_b0.json
t 150 python benchmarks/grad.py --seeds 1024 --horizons 1 --checkpoint 100 --backends native --gl-block 64 --reps 1 --json $OUT/grad_native_b64.json

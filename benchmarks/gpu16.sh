# Issue 5's GPU target, attempt 16: configs/gpu.toml (parallel 1 s windows) at 10 s: its sequential
# forward pass, its value_and_grad, the same with the windows one after the other, and with the
# gains batched, measured in one process (benchmarks/profile_tune.py: compile apart from run,
# compiled memory). VARIANTS=... and DT=float32 for others.
TAIL_DEFAULT=40; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
t ${L1:-330} python benchmarks/profile_tune.py --duration 10 --dtype ${DT:-float64} --repeat 2 \
  --variants ${VARIANTS:-forward vg vg_seq vg_bgains vg_noremat} --json $OUT/profile_tune_gpu16_${DT:-float64}.json
true

# Issue 5's GPU target, attempt 17: the fused control period (one Pallas kernel per period,
# backend "fused") in configs/gpu.toml's tuning step. profile_tune in one process: the sequential
# forward pass and value_and_grad, with the Pallas plant (as gpu.toml) and fused; then the
# 100-step tuning run with backend "fused" (float64) with the time left.
TAIL_DEFAULT=40; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
t ${L1:-300} python benchmarks/profile_tune.py --duration 10 --repeat 2 \
  --variants ${VARIANTS:-forward forward_fused forward_fused_b32 vg vg_fused} --json $OUT/profile_tune_gpu17.json
sed 's/^backend = "pallas"/backend = "fused"/' configs/gpu.toml > configs/gpu_fused_run.toml
grep -n '^backend' configs/gpu_fused_run.toml
tune() { python -m tuning.tune --config configs/gpu_fused_run.toml --out /tmp/gpu_fused.toml --no-baseline --no-report > $OUT/tune_gpu17_fused_f64.log 2>&1; echo "rc=$?"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu17_fused_f64.log | tail -${TAIL:-104}; }
export -f tune
[ "${L2:-240}" != 0 ] && TAIL=104 t ${L2:-240} bash -c tune
true

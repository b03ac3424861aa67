# Issue 5's GPU target, attempt 18: sampled gradient windows (train.window_sample) on configs/gpu.toml.
# profile_tune in one process: the sequential forward pass, value_and_grad with all 10 windows and
# with 1, 3 and 5 of them (the time against m), a kernel trace of value_and_grad; then the whole
# 100-step tuning run with --window-sample ${M:-3} (float64) with the time left.
TAIL_DEFAULT=60; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
t ${L1:-300} python benchmarks/profile_tune.py --duration 10 --repeat 2 --top ${TOP:-20} ${TRACE:+--trace $TRACE} \
  --variants ${VARIANTS:-forward vg vg_sample1 vg_sample3 vg_sample5} --json $OUT/profile_tune_gpu18.json
tune() { python -m tuning.tune --config configs/gpu.toml --out /tmp/gpu_sample.toml --window-sample ${M:-3} --no-baseline --no-report > $OUT/tune_gpu18_sample${M:-3}_f64.log 2>&1; echo "rc=$?"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu18_sample${M:-3}_f64.log | tail -${TAIL:-104}; }
export -f tune
[ "${L2:-240}" != 0 ] && TAIL=104 t ${L2:-240} bash -c tune
true

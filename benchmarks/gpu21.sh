# Issue 5's GPU target, attempt 21: configs/gpu.toml's value_and_grad at the present code (the
# kernels jitted: traced once per shape), its kernel-by-kernel trace (where the step's time goes),
# then the whole 100-step tuning run (float64, all 10 windows; --window-sample $M if set).
# Logs: $OUT/profile_tune_gpu21.json, $OUT/tune_gpu21_f64.log (per-step times in each line).
TAIL_DEFAULT=60; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
[ "${L1:-150}" != 0 ] && t ${L1:-150} python benchmarks/profile_tune.py --duration 10 --repeat 2 --top ${TOP:-30} \
    --trace vg --variants ${VARIANTS:-forward vg} --json $OUT/profile_tune_gpu21.json
tune() { python -m tuning.tune --config configs/gpu.toml --out /tmp/gpu_tuned.toml --window-sample ${M:-0} --no-baseline --no-report > $OUT/tune_gpu21${M:+_sample$M}_f64.log 2>&1; echo "rc=$?"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu21${M:+_sample$M}_f64.log | grep -E "step +(0|1|2|3|10|50|98|99)/|wrote|rc=|rror" ; }
export -f tune
[ "${L2:-230}" != 0 ] && TAIL=20 t ${L2:-230} bash -c tune
true

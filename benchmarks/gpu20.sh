# Issue 5's GPU target, attempt 20 (when device time is short): the whole 100-step tuning run of
# configs/gpu.toml (float64, 1024 seeds x 10 s) at the present code, with all 10 windows in the
# backward pass, then with 3 of them sampled per step (--window-sample 3, an unbiased estimate).
# Logs: $OUT/tune_gpu20_f64.log, $OUT/tune_gpu20_sample3_f64.log (per-step times in each line).
TAIL_DEFAULT=60; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
tune() { python -m tuning.tune --config configs/gpu.toml --out /tmp/gpu_tuned.toml --window-sample ${M:-0} --no-baseline --no-report > $OUT/tune_gpu20${M:+_sample$M}_f64.log 2>&1; echo "rc=$?"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu20${M:+_sample$M}_f64.log | grep -E "step +(0|1|2|50|99)/|wrote|rc=|rror" ; }
export -f tune
unset M; [ "${L1:-190}" != 0 ] && TAIL=20 t ${L1:-190} bash -c tune
export M=3; [ "${L2:-170}" != 0 ] && TAIL=20 t ${L2:-170} bash -c tune
true

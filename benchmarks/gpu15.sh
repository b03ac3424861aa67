# Issue 5's GPU target, attempt 15: configs/gpu.toml with its 1 s gradient windows run side by side
# (train.parallel_windows): the 100-step tuning run in float64 alone on the GPU (the target's
# number), then where one step's time goes (benchmarks/profile_tune.py over 3 s, parallel and
# sequential windows), then the same run in float32 with what time is left.
TAIL_DEFAULT=40; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
tune() { python -m tuning.tune --config configs/gpu.toml --dtype $1 --out /tmp/gpu_$1.toml --no-baseline --no-report > $OUT/tune_gpu15_$1.log 2>&1; echo "rc=$? $1"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu15_$1.log | tail -${TAIL:-104}; }
export -f tune
TAIL=104 t ${L1:-290} bash -c "tune float64"
t ${L2:-150} python benchmarks/profile_tune.py --duration 3 --json $OUT/profile_tune_gpu15_par.json
[ "${L3:-0}" != 0 ] && t $L3 python benchmarks/profile_tune.py --duration 3 --parallel-windows 0 --json $OUT/profile_tune_gpu15_seq.json
[ "${L4:-0}" != 0 ] && TAIL=104 t $L4 bash -c "tune float32"
true

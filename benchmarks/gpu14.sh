# Issue 5's GPU target, attempt 14: configs/gpu.toml's tuning run in float32 and float64 side by side
# (step 1's line gives the compile, the later lines the time per step), while
# benchmarks/kernel_compile.py compiles every Pallas kernel alone per parameter form and dtype, 8
# processes at once (16 cores: the compile times include contention). A JAX persistent compilation
# cache in /tmp/jaxcache: a second call on the same warm machine (LT=... bash benchmarks/gpu14.sh
# with L1=0) reuses what the first compiled.
TAIL_DEFAULT=40; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1 JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
for dt in float32 float64; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 timeout ${LT:-560} python -m tuning.tune --config configs/gpu.toml --dtype $dt \
    --out /tmp/gpu_$dt.toml --no-baseline --no-report > $OUT/tune_gpu_$dt.log 2>&1 &
done
[ "${L1:-530}" != 0 ] && t ${L1:-530} python benchmarks/kernel_compile.py --forms constant kinematic drawn --kernels ${KERNELS:-step step_adjoint} --jobs ${JOBS:-12} --json $OUT/kernel_compile_gpu.json
pkill -f kernel_compile.py
wait
for dt in float32 float64; do echo "=== tune $dt"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu_$dt.log | tail -15; done

# Where configs/gpu.toml's compile time goes (issue 5; gpu12.sh: value_and_grad not compiled in
# 300 s, the tuning forward alone 61 s in float32, > 200 s in float64): every Pallas kernel of the
# tuning gradient compiled alone, per parameter form and dtype, each line printed when done; then
# the float32 tuning run if time is left: `bash benchmarks/gpu13.sh` (no wheels needed).
TAIL_DEFAULT=30; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
t ${L1:-280} python benchmarks/kernel_compile.py --json $OUT/kernel_compile_gpu.json
[ -n "$L2" ] && t $L2 bash -c "python -m tuning.tune --config configs/gpu.toml --dtype float32 --out $OUT/gpu32_tuned.toml --no-baseline --no-report 2>&1 | tee $OUT/tune_gpu32.log"

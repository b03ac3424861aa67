# Where configs/gpu.toml's compile time goes (issue 5; gpu12.sh: value_and_grad not compiled in
# 300 s; the tuning forward alone 61 s in float32, forward + gradient > 200 s in float64): every Pallas kernel of the
# tuning gradient compiled alone, per parameter form and dtype, each line printed when done; then
# with L2=seconds the float32 tuning run, with L3 the grad.py rows at 1 and 5 s: `L2=300 bash benchmarks/gpu13.sh`.
TAIL_DEFAULT=30; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
t ${L1:-280} python benchmarks/kernel_compile.py --json $OUT/kernel_compile_gpu.json
[ -n "$L2" ] && t $L2 bash -c "python -m tuning.tune --config configs/gpu.toml --dtype float32 --out $OUT/gpu32_tuned.toml --no-baseline --no-report 2>&1 | tee $OUT/tune_gpu32.log"
# issue 5's value_and_grad / forward rows at 1 and 5 s on the GPU (10 s: grad_h100_1024x10.json), XLA plant, float64
[ -n "$L3" ] && t $L3 python benchmarks/grad.py --seeds 1024 --horizons 1 5 --checkpoint 0 --backends native --reps 1 --json $OUT/grad_gpu_1024_1_5.json

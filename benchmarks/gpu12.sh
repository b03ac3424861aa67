# Issue 5's GPU target alone: configs/gpu.toml's 100 tuning steps (1024 rollouts x 10 s at 1 kHz,
# Pallas plant and model term with the implicit-function adjoint kernels), float64 as configured,
# then the same in float32 (scenario.dtype; benchmarks/precision.py holds it to float64). The first
# step line holds the compile; the others value_and_grad + the optimiser step. The logs and the
# runs' report JSON come back under $OUT: `bash benchmarks/gpu12.sh` (no wheels needed).
TAIL_DEFAULT=${TAIL_DEFAULT:-14}; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
sed 's/^backend = "pallas"/backend = "pallas"\ndtype = "float32"/' configs/gpu.toml > $OUT/gpu32.toml
for c in ${CONFIGS:-configs/gpu.toml:${L64:-300} $OUT/gpu32.toml:${L32:-260}}; do
  n=$(basename ${c%%:*} .toml)
  t ${c##*:} bash -c "python -m tuning.tune --config ${c%%:*} --out $OUT/${n}_tuned.toml --no-baseline --no-report ${TUNE_ARGS:-} 2>&1 | tee $OUT/tune_$n.log"
done

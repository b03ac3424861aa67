# Why configs/gpu.toml's value_and_grad compiled for more than 300 s on an H100 (gpu10.sh): the
# compile times alone, the Pallas kernels' reverse mode as XLA's VJP against the adjoint kernels
# (never compiled on a GPU before), on a short horizon: `bash benchmarks/gpu11.sh`, .wheels carried.
TAIL_DEFAULT=8; source benchmarks/gpu_common.sh
A="--seeds 64 --horizons 0.2 --checkpoint 128 --backends pallas --integrator euler --substeps 1 --gl-block 64 --compile-only"
t ${L1:-80} python benchmarks/grad.py $A --adjoint xla --json $OUT/grad_compile_xla.json
t ${L2:-120} python benchmarks/grad.py $A --adjoint kernel --json $OUT/grad_compile_kernel.json

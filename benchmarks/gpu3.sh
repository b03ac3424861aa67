# The GPU measurements of the fused control period (backend="fused", marse_jax.pallas_loop) and of
# where the closed loop's time goes, one device call (<= 10 min): `bash benchmarks/gpu3.sh` from the
# repository root, .wheels carried. Each command has its own time limit (the fused kernel takes ~65 s
# to compile on an H100, so its commands get the most); outputs under $OUT (or ./gpu_out).
#  1. the GPU traffic census of the Euler loop with the Pallas plant (which XLA kernels move the bytes);
#  2. Pallas plant vs MJX-PD, Euler, 65 536 / 262 144 (suite_euler_pallas.json);
#  3. the fused kernel, Euler, same batches (suite_euler_fused.json);
#  4. the fused kernel's program shapes and near-product forms at 65 536 (fused_sweep.json);
#  5. float32 accuracy of native / pallas / fused against float64 (closed_loop_fused.json).
source benchmarks/gpu_common.sh
t 80 python benchmarks/kernels.py --batch 262144 --integrator euler --backend pallas --json $OUT/kernels_euler_pallas.json
t 100 python benchmarks/suite.py --batches 65536 262144 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_pallas.json
t 170 python benchmarks/suite.py --batches 65536 262144 --skip ours ours-mjx ours-pallas mjx numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_fused.json
t 150 python benchmarks/fused_sweep.py --batch 65536 --configs 128x4:loop 64x2:loop 128x8:tile --json $OUT/fused_sweep.json
t 60 python benchmarks/pallas_plant.py --batch 4096 --steps 64 --closed-loop 1024 --json $OUT/closed_loop_fused.json

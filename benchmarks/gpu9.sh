# The fused kernel's slowness (3.7 ns per arm-step on an H200, more than the ~20 XLA kernels it
# replaces): is it the 2D near-product tiles (and Triton layout conversions between them and the
# 1D per-arm vectors)? The "loop" form has no 2D tiles. `bash benchmarks/gpu9.sh`, .wheels carried.
# Not run yet; each config compiles ~60 s.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 330 python benchmarks/fused_sweep.py --batch 65536 --configs 128x4:tile 128x4:loop 32x1:loop 64x2:loop --json $OUT/fused_sweep_65536.json
t 120 python benchmarks/suite.py --batches 65536 --skip ours ours-mjx ours-fused numpy mujoco mjx --gl-block 64 --integrator euler --json $OUT/suite_euler_pallas_65536.json

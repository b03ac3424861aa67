# One call for both open targets when device time is short: issue 6's Euler rows (Pallas plant vs
# MJX-PD, as compiled by default and with both loops unrolled 4 steps) and issue 5's gradient over
# 1024 seeds x 10 s with the Pallas kernels and their adjoint kernels (GL blocks of 64, float64 as the
# tuner runs): `bash benchmarks/gpu10.sh`, .wheels carried; outputs under $OUT.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 100 python benchmarks/suite.py --batches 4096 65536 262144 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_b64_packed.json
t 120 python benchmarks/suite.py --batches 1024 4096 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_b64_packed_u4.json
t 280 python benchmarks/grad.py --seeds 1024 --horizons 1 10 --checkpoint 100 --backends pallas --gl-block 64 --reps 1 --json $OUT/grad_pallas_b64.json

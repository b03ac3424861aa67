# One call for both open targets when device time is short: issue 6's Euler rows (Pallas plant vs
# MJX-PD, as compiled by default and with both loops unrolled 4 steps) and issue 5's GPU tuning run
# (configs/gpu.toml: 100 steps over 1024 rollouts x 10 s, float64 as the tuner runs; its per-step
# lines are value_and_grad + the optimiser step): `bash benchmarks/gpu10.sh`, .wheels carried;
# outputs under $OUT.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 100 python benchmarks/suite.py --batches 4096 65536 262144 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_b64_packed.json
t 120 python benchmarks/suite.py --batches 1024 4096 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_b64_packed_u4.json
TAIL=40 t ${TUNE_LIMIT:-320} python -m tuning.tune --config configs/gpu.toml --out $OUT/gpu_tuned.toml --no-baseline --no-report

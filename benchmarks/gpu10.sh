# One call for both open targets when device time is short: issue 6's Euler rows at small batch
# (Pallas plant vs MJX-PD, both loops unrolled 4 steps), the same with XLA recording whole while
# loops into CUDA graphs for both (--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL: not in XLA's
# default list; at small batch a step is ~20 kernel launches of ~1 us each), and issue 5's GPU tuning
# run (configs/gpu.toml: 100 steps over 1024 rollouts x 10 s, float64 as the tuner runs; each step
# line is value_and_grad + the optimiser step): `bash benchmarks/gpu10.sh`, .wheels carried.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 115 python benchmarks/suite.py --batches 1024 4096 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_b64_packed_u4.json
XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL t 115 python benchmarks/suite.py --batches 1024 4096 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_b64_packed_u4_graphs.json
TAIL=40 t ${TUNE_LIMIT:-300} python -m tuning.tune --config configs/gpu.toml --out $OUT/gpu_tuned.toml --no-baseline --no-report

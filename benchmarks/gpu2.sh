# The GPU measurements of issue 6, part 2 of 2 (~250 s on an H100): `bash benchmarks/gpu2.sh`.
# Accuracy of float32 on the GPU (the plant step's forms against float64, and 1024 closed loops of
# 1 s, native and pallas in float32 against native float64: results/bench/pallas_closed_loop_h200.json),
# and the pallas closed loop at smaller batches beside MJX-PD and MuJoCo C on the host's threads
# (suite_h100_rk4_b64_sweep.json).
source benchmarks/gpu_common.sh
t 150 python benchmarks/pallas_plant.py --batch 4096 262144 --steps 64 --closed-loop 1024 --json $OUT/pallas_plant_closed_loop.json
t 250 python benchmarks/suite.py --batches 1 1024 16384 --skip ours ours-mjx numpy --gl-block 64 --json $OUT/suite_rk4_b64_sweep.json
# Where the Euler loop with the Pallas plant spends its bytes (issue 6's open Euler-vs-MJX target):
t 90 python benchmarks/kernels.py --batch 262144 --integrator euler --backend pallas --json $OUT/kernels_euler_pallas.json

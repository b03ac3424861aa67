# The GPU measurements of issue 6, part 1 of 2 (each fits one device call of <= 10 min; ~270 s on an H100):
#   bash benchmarks/gpu1.sh    (on the GPU machine, from the repository root, .wheels carried)
# The Pallas plant step alone, and the closed loop (ours with the XLA plant, ours with the Pallas
# plant, MJX-PD) at 65 536 and 262 144 with RK4 and with semi-implicit Euler:
# results/bench/pallas_plant_h100.json, suite_h100_rk4_b64.json, suite_h100_euler_b64.json.
# Each command has its own time limit so that a slow one leaves the others their time; the suite
# writes its JSON after every row. Outputs under $OUT (or ./gpu_out).
source benchmarks/gpu_common.sh
t 90 python benchmarks/pallas_plant.py --batch 262144 --steps 64 --json $OUT/pallas_plant_rk4.json
t 220 python benchmarks/suite.py --batches 65536 262144 --skip ours-mjx numpy mujoco --gl-block 64 --json $OUT/suite_rk4_b64.json
t 220 python benchmarks/suite.py --batches 65536 262144 --skip ours-mjx numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_b64.json

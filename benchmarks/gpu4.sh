# Where the GPU closed loop's time goes, measured kernel by kernel (benchmarks/profile.py), and the
# Euler rows of the suite after the multiply-and-sum flush: `bash benchmarks/gpu4.sh` from the
# repository root, .wheels carried; outputs under $OUT (or ./gpu_out).
TAIL_DEFAULT=40; source benchmarks/gpu_common.sh
t 60 python benchmarks/profile.py --batch 65536 --backend pallas --json $OUT/profile_euler_pallas.json --hlo $OUT/hlo_euler_pallas.txt
t 120 python benchmarks/profile.py --batch 65536 --backend fused --json $OUT/profile_euler_fused.json --hlo $OUT/hlo_euler_fused.txt
t 60 python benchmarks/profile.py --batch 65536 --backend native --json $OUT/profile_euler_native.json --hlo $OUT/hlo_euler_native.txt
t 150 python benchmarks/suite.py --batches 4096 65536 --skip ours ours-mjx numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler.json

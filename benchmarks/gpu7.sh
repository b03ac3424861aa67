# The rows Pallas plant vs MJX-PD of the code as it is (Euler: 4096 .. 262 144 as compiled by default,
# 1024 / 4096 with both loops unrolled 4 steps; RK4), one profile: `bash benchmarks/gpu7.sh`, .wheels
# carried; the last row unrolls both loops 8 steps. (Its one run so far, at e761ba5, timed the near GL part as a multiply-and-sum, since
# dropped: slower; not committed.)
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 90 python benchmarks/suite.py --batches 4096 65536 262144 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_b64_packed.json
t 110 python benchmarks/suite.py --batches 1024 4096 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_b64_packed_u4.json
t 130 python benchmarks/suite.py --batches 4096 65536 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator rk4 --json $OUT/suite_rk4_b64_packed.json
TAIL=14 t 25 python benchmarks/profile.py --batch 4096 --backend pallas --top 10 --unroll 4 --json $OUT/profile_euler_pallas_4096_u4.json
t 150 python benchmarks/suite.py --batches 4096 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 8 --json $OUT/suite_euler_b64_packed_u8.json

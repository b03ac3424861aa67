# After the packed Pallas flush (pallas_gl) and the batch-sized plant-kernel programs
# (pallas_plant.auto_block): the flush alone, the loop profiled, and the Euler rows Pallas plant vs
# MJX-PD (both loops unrolled 4 steps, and not): `bash benchmarks/gpu6.sh`, .wheels carried; outputs under $OUT.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 40 python benchmarks/flush.py --batch 65536 --only library packed --json $OUT/flush_65536.json
TAIL=14 t 40 python benchmarks/profile.py --batch 65536 --backend pallas --top 10 --json $OUT/profile_euler_pallas_65536.json
TAIL=14 t 40 python benchmarks/profile.py --batch 4096 --backend pallas --top 10 --unroll 4 --json $OUT/profile_euler_pallas_4096_u4.json
t 120 python benchmarks/suite.py --batches 1024 4096 16384 65536 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_u4.json
t 100 python benchmarks/suite.py --batches 4096 65536 262144 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler.json

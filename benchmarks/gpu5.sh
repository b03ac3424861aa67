# The flush's forms (benchmarks/flush.py), the Pallas loop at 4096 profiled with and without an
# unrolled step loop, and the Euler rows Pallas plant vs MJX-PD at 4096 / 16384 / 65536:
# `bash benchmarks/gpu5.sh` from the repository root, .wheels carried; outputs under $OUT.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 60 python benchmarks/flush.py --batch 65536 --json $OUT/flush_65536.json
TAIL=10 t 40 python benchmarks/profile.py --batch 4096 --backend pallas --top 8 --json $OUT/profile_euler_pallas_4096.json
TAIL=10 t 40 python benchmarks/profile.py --batch 4096 --backend pallas --top 8 --unroll 4 --json $OUT/profile_euler_pallas_4096_u4.json
t 150 python benchmarks/suite.py --batches 4096 16384 65536 --skip ours ours-mjx ours-fused numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_pallas_mjx.json
t 60 python benchmarks/suite.py --batches 4096 65536 --skip ours ours-mjx ours-fused numpy mujoco mjx --gl-block 64 --integrator euler --unroll 4 --json $OUT/suite_euler_pallas_u4.json

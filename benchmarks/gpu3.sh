# The GPU measurements of the fused control period (backend="fused", marse_jax.pallas_loop), one
# device call (~6 min on an H100): `bash benchmarks/gpu3.sh` from the repository root, .wheels carried.
# The closed loop with the fused kernel beside the Pallas plant and MJX-PD at 65 536 and 262 144, with
# semi-implicit Euler and RK4 (suite_*_fused.json); its float32 accuracy against float64
# (closed_loop_fused.json); program shapes (fused_sweep.json); where its bytes go (kernels_euler_fused.json).
source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
OUT=${OUT:-gpu_out}; mkdir -p $OUT
nvidia-smi --query-gpu=name,memory.total --format=csv
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -30; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }
t 170 python benchmarks/suite.py --batches 65536 262144 --skip ours ours-mjx numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_fused.json
t 80 python benchmarks/fused_sweep.py --json $OUT/fused_sweep.json
t 80 python benchmarks/pallas_plant.py --batch 4096 --steps 64 --closed-loop 1024 --json $OUT/closed_loop_fused.json
t 60 python benchmarks/kernels.py --batch 262144 --integrator euler --backend fused --json $OUT/kernels_euler_fused.json
t 150 python benchmarks/suite.py --batches 65536 262144 --skip ours ours-mjx numpy mujoco --gl-block 64 --json $OUT/suite_rk4_fused.json

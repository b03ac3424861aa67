# Third GPU call of this session: after the GL sums' products were set to full float32 precision
# (no TF32): the float32 closed loop against float64 again, and the speed of both forms at 262 144.
source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
OUT=${OUT:-gpu_out}; mkdir -p $OUT
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -30; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }
t 120 python benchmarks/pallas_plant.py --batch 4096 --steps 64 --closed-loop 1024 --json $OUT/pallas_plant_closed_loop.json
t 150 python benchmarks/suite.py --batches 262144 --skip ours-mjx numpy mujoco mjx --gl-block 64 --json $OUT/suite_rk4_b64_highest.json

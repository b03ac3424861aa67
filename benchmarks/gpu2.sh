# Second GPU call of this session: accuracy of the float32 Pallas plant on the GPU against float64,
# and the pallas closed loop at smaller batches (issue 6's sweep), beside MJX-PD and MuJoCo C on the host's threads.
source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
OUT=${OUT:-gpu_out}; mkdir -p $OUT
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -30; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }
t 150 python benchmarks/pallas_plant.py --batch 4096 262144 --steps 64 --closed-loop 1024 --json $OUT/pallas_plant_rk4.json
t 250 python benchmarks/suite.py --batches 1 1024 16384 --skip ours ours-mjx numpy --gl-block 64 --json $OUT/suite_rk4_b64_sweep.json

source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
nvidia-smi --query-gpu=name,memory.total --format=csv
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -30; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }
t 150 python benchmarks/suite.py --batches 65536 262144 --skip ours-mjx numpy mujoco --gl-block 64 --integrator euler --json $OUT/suite_euler_b64.json
t 100 python benchmarks/pallas_plant.py --batch 4096 262144 --steps 64 --loop-stages --json $OUT/pallas_loop.json

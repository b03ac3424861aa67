# What every device script (benchmarks/gpu*.sh) starts with: the carried wheels installed
# (device_setup.sh), $OUT (default ./gpu_out), the GPU named, and t LIMIT CMD...: CMD under a time
# limit, its output filtered and cut to its last ${TAIL:-$TAIL_DEFAULT} lines, its rc and wall time.
source benchmarks/device_setup.sh >/dev/null 2>&1; export PYTHONPATH=/tmp/py:.
OUT=${OUT:-gpu_out}; mkdir -p $OUT
nvidia-smi --query-gpu=name,memory.total --format=csv
t() { local lim=$1; shift; echo "=== $*"; local s=$(date +%s); timeout $lim "$@" 2>&1 | grep -v "Warning\|ArmParams\|warp" | tail -${TAIL:-${TAIL_DEFAULT:-30}}; echo "--- rc=${PIPESTATUS[0]} $(( $(date +%s)-s )) s"; }

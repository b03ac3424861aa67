# Issue 5's GPU target, attempt 16: configs/gpu.toml (parallel 1 s windows) at 10 s, its forward
# passes and value_and_grad in several forms measured in one process each (benchmarks/profile_tune.py:
# compile apart from run, compiled memory), float64 then float32.
TAIL_DEFAULT=40; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
t ${L1:-300} python benchmarks/profile_tune.py --duration 10 --variants forward forward_win vg vg_seq vg_bgains vg_noremat --json $OUT/profile_tune_gpu16_f64.json
t ${L2:-200} python benchmarks/profile_tune.py --duration 10 --dtype float32 --variants forward forward_win vg --json $OUT/profile_tune_gpu16_f32.json
true

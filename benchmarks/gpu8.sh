# Issue 5's GPU target, with the Pallas kernels and their adjoint kernels (pallas_plant.ADJOINT):
# value_and_grad of the tuning loss over 1024 seeds x 10 s against its forward pass, native (XLA)
# against pallas, GL sums per step (the tuning default) and in blocks of 64, float64 as the tuner
# runs: `bash benchmarks/gpu8.sh`, .wheels carried; outputs under $OUT. Not run yet.
TAIL_DEFAULT=24; source benchmarks/gpu_common.sh
t 200 python benchmarks/grad.py --seeds 1024 --horizons 1 10 --checkpoint 100 --backends pallas --gl-block 64 --reps 1 --json $OUT/grad_pallas_b64.json
t 200 python benchmarks/grad.py --seeds 1024 --horizons 1 10 --checkpoint 100 --backends pallas --reps 1 --json $OUT/grad_pallas_b0.json
t 150 python benchmarks/grad.py --seeds 1024 --horizons 1 --checkpoint 100 --backends native --gl-block 64 --reps 1 --json $OUT/grad_native_b64.json

# Issue 5's GPU target, attempt 22: is a window-sampled gradient (--window-sample M: M of the 10
# parallel windows differentiated per rollout, drawn and scaled, an unbiased estimate) as good a tuner
# as the full one? The 100-step tuning run of configs/gpu.toml with all windows (FULL=1), with each M
# of MS (default "3 5"), then the held-out cost of each result and of the gain files in $PRIOR
# (benchmarks/heldout.py: 1024 unseen draws, exact sign, float64).
# Out: $OUT/tune_gpu22{,_sampleM}_f64.log (per-step times), gpu22_*.toml and .report.json (timing),
# heldout_gpu22.json.
TAIL_DEFAULT=60; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
tune() { local tag=full${M:+_sample$M}; mkdir -p /tmp/gpu22; python -m tuning.tune --config configs/gpu.toml --out /tmp/gpu22/gpu22_$tag.toml --window-sample ${M:-0} --no-baseline --no-report > $OUT/tune_gpu22${M:+_sample$M}_f64.log 2>&1; echo "rc=$?"; cp /tmp/gpu22/gpu22_$tag.toml /tmp/gpu22/gpu22_$tag.report.json $OUT/; grep -E "step +(0|1|2|50|99)/|wrote|rc=|rror" $OUT/tune_gpu22${M:+_sample$M}_f64.log ; }
export -f tune; export OUT
[ "${FULL:-1}" != 0 ] && TAIL=20 t ${L1:-200} bash -c tune
for m in ${MS:-3 5}; do M=$m TAIL=20 t ${L2:-150} bash -c tune; done
TAIL=20 t ${L3:-150} python benchmarks/heldout.py --config configs/gpu.toml --json $OUT/heldout_gpu22${MS:+_${MS// /_}}.json configs/tune_init.toml $PRIOR /tmp/gpu22/gpu22_*.toml
true

# Issue 5's GPU target, attempt 18: configs/gpu.toml's tuning step after the GL blocks' near-part
# reverse rule, against the code before it (carried as $OLD: `mkdir .old_base && git archive 8dee898 |
# tar -x -C .old_base`, run with carry [".wheels", ".old_base"]),
# same card, same call. profile_tune: in $OLD the sequential forward pass and value_and_grad; here
# the same, value_and_grad with 3 and 1 of the 10 windows (train.window_sample), a kernel trace of
# value_and_grad; then the whole 100-step tuning run (float64, --window-sample $M if set).
TAIL_DEFAULT=60; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
here=$PWD
prof() { python benchmarks/profile_tune.py --duration 10 --repeat 2 --top ${TOP:-20} "$@"; }
export -f prof
[ -n "$OLD" ] && (cd $OLD && TAIL=4 t ${L0:-120} bash -c "prof --variants ${OLD_VARIANTS:-forward vg} --json $here/$OUT/profile_tune_gpu18_old.json")
t ${L1:-300} bash -c "prof ${TRACE:+--trace $TRACE} --variants ${VARIANTS:-forward vg vg_sample3 vg_sample1} --json $OUT/profile_tune_gpu18.json"
tune() { python -m tuning.tune --config configs/gpu.toml --out /tmp/gpu_tuned.toml ${M:+--window-sample $M} --no-baseline --no-report > $OUT/tune_gpu18${M:+_sample$M}_f64.log 2>&1; echo "rc=$?"; grep -v "Warning\|ArmParams\|warp" $OUT/tune_gpu18${M:+_sample$M}_f64.log | tail -${TAIL:-104}; }
export -f tune
[ "${L2:-240}" != 0 ] && TAIL=104 t ${L2:-240} bash -c tune
true

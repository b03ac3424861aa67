# Issue 5's GPU target, attempt 24: configs/gpu.toml's 100-step tune with the law reading the updated
# GL history (Controller.law_state: no copy of the history buffer per period, benchmarks/hlo_copies.py),
# against the same code with law_state switched off (the old order: read, then write, and XLA's copy),
# at window_sample 3 (the committed config); the copies left in the GPU's compiled value_and_grad; then
# window_sample 2 on the new code and the held-out cost of the results and of $PRIOR (S2=0: not these).
# Out: $OUT/tune_gpu24_*.log (per-step times), gpu24_*.toml and .report.json (timing), heldout_gpu24.json,
# hlo_copies_gpu.json. OLD=0: not the old law order's run; HLO=0: not the copies; S2=0: not m = 2.
TAIL_DEFAULT=60; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
tune() {  # $1 tag, $2 window_sample, $3 order (new|old)
  mkdir -p /tmp/gpu24
  python -c "import sys; import marse_jax.controllers as C
if sys.argv[1] == 'old':
    for n in ('FPID', 'NFSMC', 'NCFPIDSMC'): C.CONTROLLERS[n] = C.CONTROLLERS[n]._replace(law_state=None)
from tuning.tune import main; sys.exit(main(sys.argv[2:]))" $3 --config configs/gpu.toml --out /tmp/gpu24/gpu24_$1.toml \
    --window-sample $2 --no-baseline --no-report > $OUT/tune_gpu24_$1.log 2>&1
  echo "rc=$?"; cp /tmp/gpu24/gpu24_$1.toml /tmp/gpu24/gpu24_$1.report.json $OUT/
  grep -E "step +(0|1|2|50|99)/|wrote|rc=|rror" $OUT/tune_gpu24_$1.log
  python -c "import json,sys; t=json.load(open(sys.argv[1]))['timing']; print('per step', t['steps_s'] / 99, 'first', t['first_step_s'])" /tmp/gpu24/gpu24_$1.report.json ; }
export -f tune; export OUT
TAIL=20 t ${L2:-150} bash -c "tune s3_new 3 new"
[ "${OLD:-1}" != 0 ] && TAIL=20 t ${L2:-150} bash -c "tune s3_old 3 old"
gains() { sed -n '/^\[gains\]/,$p' /tmp/gpu24/gpu24_$1.toml; }  # the gains and the final loss, not the header naming the file
[ "${OLD:-1}" != 0 ] && diff <(gains s3_new) <(gains s3_old) && echo "s3 new/old: the same gains and final loss"
[ "${HLO:-1}" != 0 ] && TAIL=45 t ${L4:-120} python benchmarks/hlo_copies.py --json $OUT/hlo_copies_gpu.json --top 40
[ "${S2:-1}" != 0 ] && TAIL=20 t ${L2:-150} bash -c "tune s2_new 2 new"
[ "${S2:-1}" != 0 ] && TAIL=20 t ${L3:-150} python benchmarks/heldout.py --config configs/gpu.toml --json $OUT/heldout_gpu24.json configs/tune_init.toml $PRIOR /tmp/gpu24/gpu24_*.toml
true

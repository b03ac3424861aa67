# Issue 5: the first form of parallel windows (ceba98e: a derivative-free forward pass for the
# window starts, then the windows vmapped and differentiated by JAX) against the present form
# (one forward pass inside a custom_vjp, the windows' backward passes batched), on one card in one
# call: marse-tune on configs/gpu.toml for ${STEPS:-12} steps in each tree (the per-step time it
# prints). The first form's tree is carried as .old_ceba98e (`git archive ceba98e`).
TAIL_DEFAULT=8; source benchmarks/gpu_common.sh
export PYTHONUNBUFFERED=1
here=$PWD
for form in old new old new; do
  [ $form = old ] && cd $here/.old_ceba98e || cd $here
  TAIL=6 t ${L:-110} python -m tuning.tune --config configs/gpu.toml --out /tmp/form_$form.toml --steps ${STEPS:-12} --no-baseline --no-report
  [ "${TWICE:-0}" = 0 ] && [ $form = new ] && break
done
cd $here
true

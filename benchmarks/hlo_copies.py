"""The copies in a tuning config's compiled value_and_grad: which buffers XLA copies, where, how often.

A profile of configs/gpu.toml's tuning step on an H100 (results/bench/gpu21_h100_profile_vg.json) had
`memcpy128` as its largest item: 7 432 device-to-device copies per step, 12 % of the time. This lists
the copy instructions of the optimised HLO that are not inside a fusion (a copy inside a fusion is a
layout change in registers, not a memory copy), each with its shape, bytes, the computation it is in
and how many times it runs per call: the product of the trip counts of the while loops around it
(XLA's `known_trip_count`). Runs on any backend; the GPU's program is the one that matters.

    python benchmarks/hlo_copies.py --config configs/gpu.toml [--seeds N] [--duration S] [--grad-window S] [--backend B]
        [--forward] [--no-law-state] [--json FILE] [--hlo FILE.gz]
"""
import argparse
import gzip
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.hlo import copies  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/gpu.toml")
    ap.add_argument("--seeds", type=int, help="override train.seeds")
    ap.add_argument("--window-sample", type=int, help="override train.window_sample")
    ap.add_argument("--duration", type=float, help="override scenario.duration (s)")
    ap.add_argument("--grad-window", type=float, help="override train.grad_window_s (0: the whole gradient)")
    ap.add_argument("--forward", action="store_true", help="the batch loss alone, not its value_and_grad")
    ap.add_argument("--no-law-state", action="store_true",
                    help="the law read from the history before the update writes it (Controller.law_state off: the old order)")
    ap.add_argument("--backend", help="override scenario.backend")
    ap.add_argument("--json", help="write the rows here")
    ap.add_argument("--hlo", help="write the optimised HLO text here (gzip)")
    ap.add_argument("--top", type=int, default=30)
    a = ap.parse_args(argv)

    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from marse_jax.cli.tune import _parse, load_config
    from tuning.tuner import Tuner

    cli = ["--config", a.config, "--out", "/tmp/hlo_copies.toml"]
    cli += ["--seeds", str(a.seeds)] if a.seeds else []
    cli += ["--window-sample", str(a.window_sample)] if a.window_sample is not None else []
    cli += ["--duration", str(a.duration)] if a.duration else []
    cli += ["--grad-window", str(a.grad_window)] if a.grad_window is not None else []
    cfg, table = load_config(_parse(cli))
    if a.backend:
        cfg["scenario"]["backend"] = a.backend
    from marse_jax.controllers import get_controller
    from tuning.objective import make_objective

    ctrl = None
    if a.no_law_state:  # the law reading the history before the update writes it: a variant of the controller
        ctrl = get_controller(cfg["scenario"]["controller"])._replace(law_state=None)
    obj = make_objective(cfg, init=table, controller=ctrl)
    tuner = Tuner(cfg, obj)
    st = tuner.init_state()
    t0 = time.perf_counter()
    fn = tuner._vg
    if a.forward:
        def loss(theta, key, phi):
            return tuner.objective.loss(theta, key, phi)

        fn = jax.jit(loss)
    txt = fn.lower(st["theta"], jax.random.PRNGKey(0), jnp.asarray(tuner.phi(0))).compile().as_text()
    compile_s = time.perf_counter() - t0
    if a.hlo:
        with gzip.open(a.hlo, "wt") as f:
            f.write(txt)
    rows = copies(txt)
    tot_n = sum(r["executions_per_call"] for r in rows)
    tot_b = sum(r["bytes_per_call"] for r in rows)
    print(f"{jax.devices()[0].device_kind}: compile {compile_s:.1f} s; {len(txt) / 1e6:.1f} MB of HLO; unfused copies per call: "
          f"{tot_n} executions, {tot_b / 1e6:.2f} MB")
    for r in rows[:a.top]:
        print(f"{r['bytes_per_call'] / 1e6:10.1f} MB  {r['executions_per_call']:7d} x {r['bytes_each'] / 1e6:8.3f} MB  "
              f"{r['shape']:28s} {r['computation'][:60]}  {r['op_name'][-90:]}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "config": a.config, "argv": sys.argv[1:], "seeds": cfg["train"]["seeds"],
                       "window_sample": cfg["train"]["window_sample"], "backend": cfg["scenario"]["backend"],
                       "compile_s": compile_s, "executions_per_call": tot_n, "bytes_per_call": tot_b, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    sys.exit(main())

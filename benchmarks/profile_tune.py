"""Where one tuning step's time goes: marse-tune's value_and_grad profiled kernel by kernel.

    python benchmarks/profile_tune.py [--config configs/gpu.toml] [--duration 1] [--seeds 1024]
                                      [--dtype float64] [--grad-window S] [--top 25] [--json FILE]

Builds the tuner of ``tuning/tune.py`` for the config (with the overrides given), compiles its
value_and_grad and the forward loss alone (``tuning.loss.batch_loss``, same draws), times each
(compile apart from run, the run the second call's), then runs value_and_grad once more under
``jax.profiler.trace`` and reads the trace back (``benchmarks/profile.py``'s ``summarize``). It
prints, per device line, the number of kernel events and their summed time, and the top kernels
by time, in microseconds per control period (total / periods of one rollout), and the device's
busy share (summed kernel time / wall): a small share means the step waits on launches and loop
control, not on arithmetic. Per period because everything in the step repeats per period
(forward, rematerialised forward, backward), so a 1 s profile says what a 10 s step costs per
second of horizon without a 10x larger trace.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.profile import summarize  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/gpu.toml")
    ap.add_argument("--duration", type=float, default=1.0, help="override scenario.duration (s)")
    ap.add_argument("--seeds", type=int, help="override train.seeds")
    ap.add_argument("--dtype", choices=["float64", "float32"])
    ap.add_argument("--grad-window", type=float, metavar="S", help="override train.grad_window_s")
    ap.add_argument("--checkpoint-every", type=int, help="override train.checkpoint_every (steps)")
    ap.add_argument("--parallel-windows", type=int, choices=[0, 1], help="override train.parallel_windows")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    from tuning.config import atomic_write
    from tuning.tune import Tuner, load_config

    targs = argparse.Namespace(config=args.config, out="/tmp/profile_tune.toml", steps=None, seeds=args.seeds,
                               duration=args.duration, dtype=args.dtype, grad_window=args.grad_window)
    cfg, table = load_config(targs)
    if args.checkpoint_every is not None:
        cfg["train"]["checkpoint_every"] = args.checkpoint_every
    if args.parallel_windows is not None:
        cfg["train"]["parallel_windows"] = bool(args.parallel_windows)
    import jax

    jax.config.update("jax_enable_x64", True)  # as marse-tune: float64 unless the config says float32
    import jax.numpy as jnp
    from jax.profiler import ProfileData

    from tuning import loss as L

    tuner = Tuner(cfg, table)
    sc, t = tuner.sc, cfg["train"]
    theta, key, phi = tuner.theta0, jax.random.PRNGKey(0), jnp.asarray(t["phi_start"])

    def forward(theta, key, phi):
        plants, keys, _ = L.draw(key, t["seeds"], sc)
        return L.batch_loss(theta, tuner.base, plants, keys, phi, sc)

    rows = {}
    for name, fn in (("forward", jax.jit(forward)), ("value_and_grad", tuner._vg)):
        t0 = time.perf_counter()
        comp = fn.lower(theta, key, phi).compile()
        tc = time.perf_counter() - t0
        jax.block_until_ready(comp(theta, key, phi))
        t0 = time.perf_counter()
        jax.block_until_ready(comp(theta, key, phi))
        rows[name] = {"compile_s": tc, "run_s": time.perf_counter() - t0}
        print(f"{name}: compile {tc:.1f} s, run {rows[name]['run_s']:.3f} s", flush=True)
    periods = round(cfg["scenario"]["duration"] * cfg["scenario"]["control_rate"])
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            jax.block_until_ready(comp(theta, key, phi))
            wall = time.perf_counter() - t0
        path = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
        if not path:
            raise SystemExit(f"no .xplane.pb written under {d}")
        # summarize's unit is "per arm-step"; per period here: divide by the periods alone, in us
        lines = summarize(ProfileData.from_file(path[0]), periods / 1e-3, args.top)
    dev = jax.devices()[0]
    print(f"{dev.device_kind}: {args.config}, {cfg['scenario']['dtype']}, {t['seeds']} rollouts x {cfg['scenario']['duration']} s "
          f"({periods} periods), grad window {t['grad_window_s']} s{' parallel' if t['parallel_windows'] else ''}, checkpoint every {t['checkpoint_every']}: "
          f"value_and_grad / forward {rows['value_and_grad']['run_s'] / rows['forward']['run_s']:.2f}x; "
          f"profiled run {wall:.3f} s = {wall / periods * 1e6:.1f} us per period")
    for r in lines:
        busy = r["total_ns_per_arm_step"] * periods * 1e-6  # back to seconds
        r["busy_share"] = busy / wall
        print(f"  {r['plane']} / {r['line']}: {r['events']} events ({r['events'] / periods:.1f} per period), "
              f"{r['total_ns_per_arm_step']:.1f} us per period, busy {100 * r['busy_share']:.0f} % of wall")
        for e in r["top"]:
            print(f"      {e['ns_per_arm_step']:8.2f} us {100 * e['share']:5.1f} %  x{e['count']:<7d} {e['name']}")
    out = {"device": dev.device_kind, "config": args.config, "dtype": cfg["scenario"]["dtype"], "seeds": t["seeds"],
           "duration": cfg["scenario"]["duration"], "periods": periods, "grad_window_s": t["grad_window_s"],
           "parallel_windows": t["parallel_windows"],
           "checkpoint_every": t["checkpoint_every"], **{f"{k}_{m}": v[m] for k, v in rows.items() for m in v},
           "profiled_wall_s": wall, "us_per_period": wall / periods * 1e6, "lines_us_per_period": lines}
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

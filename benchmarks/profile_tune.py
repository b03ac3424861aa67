"""Where one tuning step's time goes: marse-tune's value_and_grad against forward passes, in one process.

    python benchmarks/profile_tune.py [--config configs/gpu.toml] [--duration 10] [--seeds 1024]
                                      [--dtype float64] [--grad-window S] [--variants ...]
                                      [--trace VARIANT] [--top 25] [--json FILE]

Builds the scenario of ``tuning/tune.py`` for the config (with the overrides given) and, for each
variant, compiles one function of theta on the same draws (compile time apart), runs it once to
warm and ``--repeat`` times timed (the fastest counts), and reads its compiled memory (``memory_analysis``: arguments, outputs,
temporaries). Variants (each the config's scenario with one change):

* ``forward``     -- the batch loss without derivatives, the rollouts as one sequential loop
                     (grad_window 0): the sequential forward pass alone;
* ``forward_win`` -- the batch loss as the config runs it, without derivatives (windows in
                     sequence, or parallel windows' one forward pass);
* ``vg``          -- value_and_grad as ``marse-tune`` runs it;
* ``vg_all``      -- ``vg`` differentiating every window (train.window_sample 0; configs/gpu.toml samples 3);
* ``vg_seq``      -- value_and_grad with the windows one after the other (parallel_windows false);
* ``vg_par``      -- value_and_grad with the windows side by side (parallel_windows true);
* ``vg_noremat``  -- value_and_grad without block rematerialisation (checkpoint_every 0);
* ``vg_par_noremat`` -- parallel windows and no rematerialisation;
* ``vg_whole``    -- value_and_grad of the whole rollout (grad_window 0);
* ``vg_sample3``  -- ``vg`` differentiating 3 of the windows per rollout (train.window_sample = 3);
                     ``vg_sample1``, ``vg_sample5`` the same with 1 and 5 (the time against m: the
                     forward part and the cost per differentiated window);
* ``vg_bgains``   -- ``vg`` with the gains handed to the vmapped rollouts as a batched argument
                     (broadcast) instead of a shared constant: the gains' cotangent then sums per
                     rollout in the backward loop and over the batch once, not at every step.

Ratios are printed against ``forward`` (the first variant run). ``--trace V`` runs variant V once
more under ``jax.profiler.trace`` and reads the trace back (``benchmarks/profile.py``'s
``summarize``): per device line the kernel events and their summed time in microseconds per
control period, and the device's busy share (summed kernel time / wall) -- a small share means the
step waits on launches and loop control, not on arithmetic.
"""
from __future__ import annotations

import argparse
import copy
import glob
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.profile import summarize  # noqa: E402

CHANGES = {
    "forward": ({"grad_window_s": 0.0}, False),
    "forward_win": ({}, False),
    "vg": ({}, True),
    "vg_seq": ({"parallel_windows": False}, True),
    "vg_par": ({"parallel_windows": True}, True),
    "vg_par_noremat": ({"parallel_windows": True, "checkpoint_every": 0}, True),
    "vg_noremat": ({"checkpoint_every": 0}, True),
    "vg_whole": ({"grad_window_s": 0.0}, True),
    "vg_bgains": ({}, True),
    "vg_all": ({"window_sample": 0}, True),
    "vg_sample1": ({"window_sample": 1, "parallel_windows": True}, True),
    "vg_sample3": ({"window_sample": 3, "parallel_windows": True}, True),
    "vg_sample5": ({"window_sample": 5, "parallel_windows": True}, True),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/gpu.toml")
    ap.add_argument("--duration", type=float, help="override scenario.duration (s)")
    ap.add_argument("--seeds", type=int, help="override train.seeds")
    ap.add_argument("--dtype", choices=["float64", "float32"])
    ap.add_argument("--grad-window", type=float, metavar="S", help="override train.grad_window_s")
    ap.add_argument("--variants", nargs="+", default=["forward", "forward_win", "vg", "vg_seq"], choices=list(CHANGES))
    ap.add_argument("--trace", choices=list(CHANGES), help="profile this variant kernel by kernel")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per variant (the fastest counts)")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    from marse_jax.config import atomic_write
    from marse_jax.cli.tune import _parse, load_config

    # marse-tune's own argument parsing and overrides, with this script's overrides
    over = {"--seeds": args.seeds, "--duration": args.duration, "--dtype": args.dtype, "--grad-window": args.grad_window}
    cfg0, table = load_config(_parse(["--config", args.config, "--out", "/tmp/profile_tune.toml"]
                                     + [x for k, v in over.items() if v is not None for x in (k, str(v))]))
    import jax

    jax.config.update("jax_enable_x64", True)  # as marse-tune: float64 unless the config says float32
    import jax.numpy as jnp

    import marse_jax as mj
    from tuning import loss as L

    t = cfg0["train"]
    base = mj.make_gains(dtype=jnp.dtype(cfg0["scenario"]["dtype"]), **table)
    theta = L.to_theta(base, t["tune"], t["per_joint"])
    phi = jnp.asarray(t["phi_start"], base.kp.dtype)
    key = jax.random.PRNGKey(0)
    periods = round(cfg0["scenario"]["duration"] * cfg0["scenario"]["control_rate"])
    dev = jax.devices()[0]
    print(f"{dev.device_kind}: {args.config}, {cfg0['scenario']['dtype']}, {t['seeds']} rollouts x "
          f"{cfg0['scenario']['duration']} s ({periods} periods), grad window {t['grad_window_s']} s"
          f"{' parallel' if t['parallel_windows'] else ''}, checkpoint every {t['checkpoint_every']}", flush=True)
    rows, comps = {}, {}
    for name in args.variants + ([args.trace] if args.trace and args.trace not in args.variants else []):
        change, grad = CHANGES[name]
        cfg = copy.deepcopy(cfg0)
        cfg["train"].update(change)
        if not (cfg["train"]["parallel_windows"] and cfg["train"]["grad_window_s"] > 0):
            cfg["train"]["window_sample"] = 0  # (configs/gpu.toml samples windows of its parallel windows)
        sc = L.make_scenario(cfg)
        plants, keys, _ = L.draw(key, t["seeds"], sc)

        def loss(th, plants=plants, keys=keys, sc=sc, batched=name == "vg_bgains"):
            if not batched:
                return L.batch_loss(th, base, plants, keys, phi, sc)
            from marse_jax.sharding import vmap_sharded

            g = L.from_theta(th, base)
            g = jax.tree.map(lambda x: jnp.broadcast_to(x, (t["seeds"],) + x.shape), g)
            costs, div, _ = vmap_sharded(lambda c, g_, p, k: L.rollout_cost(g_, p, k, sc, c), g, plants, keys, consts=phi)
            return L.aggregate(costs, sc.cost.risk_fraction), (costs, jnp.sum(div))

        fn = jax.jit(jax.value_and_grad(loss, has_aux=True) if grad else loss)
        try:
            t0 = time.perf_counter()
            comp = fn.lower(theta).compile()
            tc = time.perf_counter() - t0
            jax.block_until_ready(comp(theta))
            run = float("inf")
            for _ in range(args.repeat):  # the fastest of a few runs: others on the machine only add
                t0 = time.perf_counter()
                out = jax.block_until_ready(comp(theta))
                run = min(run, time.perf_counter() - t0)
        except Exception as e:  # e.g. out of device memory: recorded, the other variants still run
            rows[name] = {"error": f"{type(e).__name__}: {str(e)[:300]}"}
            print(f"  {name:12s} failed: {rows[name]['error']}", flush=True)
            continue
        mem = comp.memory_analysis()
        gb = lambda a: getattr(mem, a, 0) / 2**30 if mem is not None else float("nan")
        value = float(out[0][0] if grad else out[0])
        gnorm = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree.leaves(out[1])))) if grad else float("nan")
        rows[name] = {"compile_s": tc, "run_s": run, "loss": value, "grad_norm": gnorm, "temp_gib": gb("temp_size_in_bytes"),
                      "argument_gib": gb("argument_size_in_bytes"), "output_gib": gb("output_size_in_bytes")}
        comps[name] = comp
        ref = rows.get(args.variants[0], {}).get("run_s", float("nan"))
        print(f"  {name:12s} compile {tc:6.1f} s  run {run:7.3f} s = {run / periods * 1e6:7.1f} us per period  "
              f"({run / ref:5.2f}x {args.variants[0]})  temp {rows[name]['temp_gib']:.2f} GiB  loss {value:.6g}  |grad| {gnorm:.6g}", flush=True)
        if name != args.trace:
            del comps[name]
    out = {"device": dev.device_kind, "config": args.config, "dtype": cfg0["scenario"]["dtype"], "seeds": t["seeds"],
           "duration": cfg0["scenario"]["duration"], "periods": periods, "grad_window_s": t["grad_window_s"],
           "parallel_windows": t["parallel_windows"], "checkpoint_every": t["checkpoint_every"], "variants": rows}
    if args.trace:
        from jax.profiler import ProfileData

        comp = comps[args.trace]
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                t0 = time.perf_counter()
                jax.block_until_ready(comp(theta))
                wall = time.perf_counter() - t0
            path = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
            if not path:
                raise SystemExit(f"no .xplane.pb written under {d}")
            # summarize's unit is "per arm-step"; per period here: divide by the periods alone, in us
            lines = summarize(ProfileData.from_file(path[0]), periods / 1e-3, args.top)
        print(f"trace of {args.trace}: {wall:.3f} s = {wall / periods * 1e6:.1f} us per period")
        for r in lines:
            r["busy_share"] = r["total_ns_per_arm_step"] * periods * 1e-6 / wall
            print(f"  {r['plane']} / {r['line']}: {r['events']} events ({r['events'] / periods:.1f} per period), "
                  f"{r['total_ns_per_arm_step']:.1f} us per period, busy {100 * r['busy_share']:.0f} % of wall")
            for e in r["top"]:
                print(f"      {e['ns_per_arm_step']:8.2f} us {100 * e['share']:5.1f} %  x{e['count']:<7d} {e['name']}")
        out.update(trace=args.trace, traced_wall_s=wall, lines_us_per_period=lines)
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

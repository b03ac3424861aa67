"""The plant step alone: marse_jax.pallas_plant (one Pallas kernel per step) against the XLA step (GPU).

    python benchmarks/pallas_plant.py [--batch 4096 262144] [--steps 256] [--integrator rk4] [--json FILE]

Both forms step a batch of arms (float32, random states, a fixed torque) in a ``lax.scan`` of
--steps steps, vmapped over the batch, in one process; compile time apart (first call minus the best
of three warm calls); the largest difference in q at the end of each float32 form from the XLA
step in float64 (the reference), and between them. ``--closed-loop N``: also N closed-loop
rollouts of 1 s (NCFPIDSMC, sampled loop at 1 kHz, GL blocks of 64) with the native and the
pallas backend in float32, against the native one in float64: largest |q| difference over the
trajectories and the tracking RMSE per joint of each (float32 is used for speed: this shows what
it costs in accuracy). The closed loop with the same
kernels is ``benchmarks/suite.py``'s ours-pallas column. On a CPU the kernel runs in Pallas'
interpreter: correctness only, not a benchmark (``tests/test_pallas_plant.py`` checks it).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[4096, 262144])
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--integrator", default="rk4", choices=["rk4", "euler"])
    ap.add_argument("--closed-loop", type=int, default=0, metavar="N")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # for the float64 reference; the timed forms are float32
    import marse_jax as mj
    from marse_jax import pallas_plant, plant
    from marse_jax.config import atomic_write

    p64 = mj.add_human_arm(mj.etsmarse_params(), 75.0)
    p32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), p64)
    h = 1e-3
    forms = {name: jax.vmap(lambda q, v, f, s=s: s(p32, q, v, f, h, args.integrator)) for name, s in
             (("xla", plant.step), ("pallas", pallas_plant.step))}
    ref = jax.vmap(lambda q, v, f: plant.step(p64, q, v, f, h, args.integrator))
    rows = []
    for B in args.batch:
        q0 = jax.random.uniform(jax.random.PRNGKey(0), (B, 7), jnp.float32, -0.5, 0.5)
        f = jax.random.normal(jax.random.PRNGKey(1), (B, 7), jnp.float32)
        row = {"batch": B}
        finals = {}
        for name, st in forms.items():
            print(f"# batch {B}, {name}: compiling", flush=True)  # a run cut off by a time limit shows where
            run = jax.jit(lambda q, st=st: jax.lax.scan(lambda c, _: (st(*c, f), None), (q, jnp.zeros_like(q)), None, length=args.steps)[0])
            t = time.perf_counter()
            finals[name] = jax.block_until_ready(run(q0))
            first = time.perf_counter() - t
            best = float("inf")
            for _ in range(3):
                t = time.perf_counter()
                jax.block_until_ready(run(q0))
                best = min(best, time.perf_counter() - t)
            row[f"{name}_steps_per_s"] = B * args.steps / best
            row[f"{name}_compile_s"] = first - best
            print(f"# batch {B}, {name}: {row[f'{name}_steps_per_s']:.3g} steps/s, compile {first - best:.1f} s", flush=True)
        q64 = jax.jit(lambda q: jax.lax.scan(lambda c, _: (ref(*c, f.astype(jnp.float64)), None), (q, jnp.zeros_like(q)), None,
                                             length=args.steps)[0])(q0.astype(jnp.float64))[0]
        row["max_abs_diff_q"] = float(jnp.max(jnp.abs(finals["xla"][0] - finals["pallas"][0])))
        for name in forms:
            row[f"{name}_max_abs_err_q_vs_f64"] = float(jnp.max(jnp.abs(finals[name][0] - q64)))
        row["ratio"] = row["pallas_steps_per_s"] / row["xla_steps_per_s"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    closed = _closed_loop(args.closed_loop) if args.closed_loop else None
    dev = jax.devices()[0]
    if args.json:
        atomic_write(args.json, json.dumps({"device": f"{dev.device_kind} ({dev.platform})", "steps": args.steps,
                                            "integrator": args.integrator, "rows": rows,
                                            "closed_loop": closed}, indent=1))


def _closed_loop(n):
    """Float32 native and pallas closed loops against the float64 native one (see the docstring)."""
    import numpy as np

    import marse_jax as mj
    from marse_jax import references as RF

    ref, ctrl = RF.hand_to_mouth(), mj.get_controller("NCFPIDSMC")
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    trs = {}
    for name, dt, be in (("native_f64", jnp.float64, "native"), ("native_f32", jnp.float32, "native"), ("pallas_f32", jnp.float32, "pallas")):
        p = jax.tree.map(lambda x: jnp.asarray(x, dt), mj.add_human_arm(mj.etsmarse_params(), 75.0))
        g = mj.make_gains(dtype=dt, kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
        cfg = mj.LoopConfig(mode="sampled", h=1e-3, substeps=1, disturbance_sigma=0.5)
        opts = mj.ControlOptions(memory_s=1.0, gl_block=64)
        f = jax.jit(jax.vmap(lambda k: mj.rollout(p, p, ctrl, g, ref, 1.0, k, cfg=cfg, options=opts, backend=be)))
        tr = f(keys)
        trs[name] = (np.asarray(tr.q, np.float64), np.asarray(tr.e, np.float64), bool(np.any(tr.diverged)))
    out = {"rollouts": n, "duration_s": 1.0}
    for name, (q, e, div) in trs.items():
        out[name] = {"rmse_per_joint": np.sqrt(np.mean(e**2, axis=(0, 1))).tolist(), "diverged": div,
                     "max_abs_diff_q_vs_native_f64": float(np.max(np.abs(q - trs["native_f64"][0])))}
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()

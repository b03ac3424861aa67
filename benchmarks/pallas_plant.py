"""The plant step alone: marse_jax.pallas_plant (one Pallas kernel per step) against the XLA step (GPU).

    python benchmarks/pallas_plant.py [--batch 4096 262144] [--steps 256] [--integrator rk4] [--json FILE]

Both forms step a batch of arms (float32, random states, a fixed torque) in a ``lax.scan`` of
--steps steps, vmapped over the batch, in one process; compile time apart (first call minus the best
of three warm calls); their largest difference in q at the end. The closed loop with the same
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
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import marse_jax as mj
    from marse_jax import pallas_plant, plant
    from tuning.config import atomic_write

    p32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), mj.add_human_arm(mj.etsmarse_params(), 75.0))
    h = 1e-3
    forms = {name: jax.vmap(lambda q, v, f, s=s: s(p32, q, v, f, h, args.integrator)) for name, s in
             (("xla", plant.step), ("pallas", pallas_plant.step))}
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
        row["max_abs_diff_q"] = float(jnp.max(jnp.abs(finals["xla"][0] - finals["pallas"][0])))
        row["ratio"] = row["pallas_steps_per_s"] / row["xla_steps_per_s"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    dev = jax.devices()[0]
    if args.json:
        atomic_write(args.json, json.dumps({"device": f"{dev.device_kind} ({dev.platform})", "steps": args.steps,
                                            "integrator": args.integrator, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

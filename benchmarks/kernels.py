"""What one compiled closed-loop step is made of: the ops in each loop body of the suite's rollout.

    python benchmarks/kernels.py [--batch 4096] [--gl-block 64] [--dtype float32] [--json FILE] [--hlo FILE]

Compiles the rollout that ``benchmarks/suite.py`` times (NCFPIDSMC, sampled loop, L = 1000) and
counts, in the optimised HLO of every ``while`` body (the scans over steps, blocks and RK4 stages),
the top-level instructions by opcode. On a GPU each ``fusion`` and ``custom-call`` there is (at least)
one kernel launch per iteration, so the count bounds how fast a step can be when the batch is too
small to fill the device (launch latency), and every such kernel boundary is a round trip of its
operands through device memory when the batch is large. Bookkeeping opcodes (parameter, tuple,
get-tuple-element, constant, bitcast) cost nothing and are left out. Per loop body it also
estimates the device-memory traffic of one iteration (result + operand bytes of every op: an upper
bound) and names the ops that move the most (``traffic``); ``--backend pallas`` looks at the loop
with the Pallas plant (on a GPU).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.suite import ours_fn  # noqa: E402
from marse_jax.hlo import census  # noqa: E402
from marse_jax.config import atomic_write  # noqa: E402

def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--gl-block", type=int, default=64)
    ap.add_argument("--integrator", default="rk4", choices=["rk4", "euler"])
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--backend", default="native", choices=["native", "pallas"], help="rollout backend (pallas: GPU)")
    ap.add_argument("--json")
    ap.add_argument("--hlo", help="also write the optimised HLO text here")
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    f, keys, _, _ = ours_fn(args.batch, args.steps, dtype, backend=args.backend, integrator=args.integrator, gl_block=args.gl_block)
    hlo = f.lower(keys).compile().as_text()
    rows = census(hlo)
    dev = jax.devices()[0]
    print(f"device {dev.device_kind} ({dev.platform}), batch {args.batch}, gl_block {args.gl_block}, {args.dtype}")
    for r in rows:
        top = ", ".join(f"{k} {v}" for k, v in list(r["ops"].items())[:8])
        print(f"  while body {r['body']} (trip {r['trip_count']}): {r['launches']} ops -- {top}")
        tr = r["traffic"]
        print(f"    traffic <= {tr['bytes'] / args.batch:.0f} B per arm per iteration; largest: "
              + "; ".join(f"{x['op']} {x['bytes'] / args.batch:.0f} B ({x['result'][:40]})" for x in tr["top"][:4]))
    out = {"device": f"{dev.device_kind} ({dev.platform})", "batch": args.batch, "gl_block": args.gl_block,
           "dtype": args.dtype, "integrator": args.integrator, "backend": args.backend, "loops": rows}
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))
    if args.hlo:
        atomic_write(args.hlo, hlo)


if __name__ == "__main__":
    main()

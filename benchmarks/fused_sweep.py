"""The fused control-period kernel (marse_jax.pallas_loop) at several programs shapes, on a GPU:

    python benchmarks/fused_sweep.py [--batch 262144] [--integrator euler] [--configs 128x4:tile 128x4:loop ...]

Each config is ARMSxWARPS[:NEAR]: arms per program (pallas_loop.BLOCK), Triton warps per program
(pallas_loop.NUM_WARPS) and the form of the block's direct GL products (pallas_loop.NEAR: tile or
loop; default tile). Prints closed-loop arm-steps/s of benchmarks/suite.py's rollout (NCFPIDSMC,
float32, GL blocks of 64) and compile time, each against the first config, in one process."""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.suite import ours  # noqa: E402
from marse_jax.config import atomic_write  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=262144)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--integrator", default="euler", choices=["euler", "rk4"])
    ap.add_argument("--configs", nargs="+", default=["128x4:tile", "128x4:loop", "128x8:tile", "64x2:loop", "32x1:loop"])
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import jax.numpy as jnp

    from marse_jax import pallas_loop

    rows, base = [], None
    for c in args.configs:
        shape, _, near = c.partition(":")
        pallas_loop.BLOCK, pallas_loop.NUM_WARPS = (int(x) for x in shape.split("x"))
        pallas_loop.NEAR = near or "tile"
        comp, rate, _ = ours(args.batch, args.steps, jnp.float32, 3, backend="fused", integrator=args.integrator, gl_block=64)
        base = base or rate
        rows.append({"config": c, "steps_per_s": rate, "compile_s": comp, "ratio_to_first": rate / base})
        print(f"{c:>7}: {rate:.3g} arm-steps/s ({rate / base:.2f}x the first), compile {comp:.1f} s", flush=True)
    if args.json:
        atomic_write(args.json, json.dumps({"batch": args.batch, "integrator": args.integrator, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

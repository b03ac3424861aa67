"""Where the closed loop's time goes, kernel by kernel: one profiled run of the suite's rollout.

    python benchmarks/profile.py [--batch 65536] [--steps 256] [--backend pallas] [--integrator euler] [--unroll 1] [--json FILE]

Compiles and warms the rollout that ``benchmarks/suite.py`` times (NCFPIDSMC, sampled loop, L = 1000,
GL blocks), then runs it once more under ``jax.profiler.trace`` and reads the trace back with
``jax.profiler.ProfileData`` (no TensorBoard needed). For every device plane (on a GPU:
``/device:GPU:0``) and every line of it (streams, "XLA Ops", ...) it sums the events' durations by
name, and prints the top ones in ns per arm-step (total / (batch x steps)) with their share of the
line. On a GPU the "XLA Ops" line names the HLO instructions (fusions, custom calls, copies) whose
kernels ran, so the share of each piece of the step (the plant kernels, the blocks' flush, the per-step
glue) is measured, not estimated; ``--hlo FILE`` writes the optimised HLO to look the names up in.
On a CPU the host plane's XLA lines are read the same way (coarser: thunks, not kernels).
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.suite import ours_fn  # noqa: E402
from marse_jax.config import atomic_write  # noqa: E402


def summarize(space, per: float, top: int = 12) -> list[dict]:
    """Per plane line: the events' total time and the ``top`` event names by total time, in ns
    per ``per`` (arm-steps), from a ``jax.profiler.ProfileData``."""
    rows = []
    for plane in space.planes:
        if not (plane.name.startswith("/device:") or plane.name.startswith("/host:CPU")):
            continue
        for line in plane.lines:
            tot = collections.defaultdict(lambda: [0, 0])
            for ev in line.events:
                t = tot[ev.name]
                t[0] += 1
                t[1] += ev.duration_ns
            if not tot:
                continue
            total = sum(v[1] for v in tot.values())
            best = sorted(tot.items(), key=lambda kv: -kv[1][1])[:top]
            rows.append({"plane": plane.name, "line": line.name, "events": sum(v[0] for v in tot.values()),
                         "total_ns_per_arm_step": total / per,
                         "top": [{"name": k[:120], "count": c, "ns_per_arm_step": d / per, "share": d / total} for k, (c, d) in best]})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--gl-block", type=int, default=64)
    ap.add_argument("--integrator", default="euler", choices=["rk4", "euler"])
    ap.add_argument("--backend", default="pallas", choices=["native", "pallas"])
    ap.add_argument("--unroll", type=int, default=1, help="LoopConfig.unroll: steps per compiled loop iteration")
    ap.add_argument("--top", type=int, default=12)
    ap.add_argument("--json")
    ap.add_argument("--hlo", help="also write the optimised HLO text here")
    args = ap.parse_args(argv)
    import jax
    from jax.profiler import ProfileData

    f, keys, _, _ = ours_fn(args.batch, args.steps, jax.numpy.float32, backend=args.backend, integrator=args.integrator,
                            gl_block=args.gl_block, unroll=args.unroll)
    t0 = time.perf_counter()
    comp = f.lower(keys).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(comp(keys))
    t0 = time.perf_counter()
    jax.block_until_ready(comp(keys))
    wall = time.perf_counter() - t0
    per = args.batch * args.steps
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(comp(keys))
        path = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
        if not path:
            raise SystemExit(f"no .xplane.pb written under {d}")
        rows = summarize(ProfileData.from_file(path[0]), per, args.top)
    dev = jax.devices()[0]
    print(f"{dev.device_kind} ({dev.platform}), {args.backend} {args.integrator} unroll {args.unroll}, batch {args.batch} x {args.steps} steps: "
          f"compile {t_compile:.1f} s, run {wall * 1e3:.1f} ms = {wall / per * 1e9:.2f} ns per arm-step ({per / wall:.3g} arm-steps/s)")
    for r in rows:
        print(f"  {r['plane']} / {r['line']}: {r['events']} events, {r['total_ns_per_arm_step']:.2f} ns per arm-step")
        for e in r["top"]:
            print(f"      {e['ns_per_arm_step']:8.3f} ns {100 * e['share']:5.1f} %  x{e['count']:<6d} {e['name']}")
    out = {"device": f"{dev.device_kind} ({dev.platform})", "backend": args.backend, "integrator": args.integrator,
           "batch": args.batch, "steps": args.steps, "gl_block": args.gl_block, "unroll": args.unroll, "compile_s": t_compile,
           "run_s": wall, "ns_per_arm_step": wall / per * 1e9, "lines": rows}
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))
    if args.hlo:
        atomic_write(args.hlo, comp.as_text())


if __name__ == "__main__":
    main()

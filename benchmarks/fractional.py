"""Benchmark: cost per step of the Grünwald–Letnikov operators against the memory length L.

For 7 joints x 3 orders (D^mu, D^-mu, D^{mu+1}, as the controllers need) and a batch of signals:
* streaming  -- `gl_stream_step` inside `lax.scan` (ring buffer, one slice of weights per step);
* blocked    -- `gl_blocked`: the part of each sum before the current block as one Toeplitz
                matrix product per block of b steps (exact, reads the history once per block);
* fft        -- `gl_derivative` on the whole offline signal (exact, O(N log N)).
Per-step times (run time / steps) are printed side by side with the speed-up over streaming;
compile times are printed apart.

    .venv/bin/python benchmarks/fractional.py [--batch 1 64] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from marse_jax import fractional as fr
from marse_jax.config import atomic_write

MUS = (1.5, -1.5, 2.5)


def _time(fn, *args, repeats=3):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best, t_compile


def bench(batch, L, n_steps, block, dtype):
    h = 1e-3
    x = jnp.asarray(np.random.default_rng(0).normal(size=(n_steps, batch, 7)), dtype)
    table = fr.gl_stream_table(jnp.array(MUS, dtype), h, L, dtype=dtype)

    def streaming(x):
        body = lambda s, xk: fr.gl_stream_step(s, xk, table)
        return jax.lax.scan(body, fr.gl_stream_init((batch, 7), L, dtype), x)[1]

    xt = jnp.moveaxis(x, 0, -1)  # (batch, 7, steps)

    def blocked(xt):
        return jnp.stack([fr.gl_blocked(xt, mu, h, memory=L, block=block) for mu in MUS], -1)

    def fft(xt):
        return jnp.stack([fr.gl_derivative(xt, mu, h, memory=L) for mu in MUS], -1)

    out = {}
    for name, fn, arg in (("streaming", streaming, x), ("blocked", blocked, xt), ("fft", fft, xt)):
        run, comp = _time(fn, arg)
        out[name] = {"us_per_step": run / n_steps * 1e6, "compile_s": comp}
    # Agreement (the schemes are exact up to rounding).
    a = np.asarray(streaming(x))[-1]
    b = np.moveaxis(np.asarray(blocked(xt)), -2, 0)[-1]
    out["max_rel_diff_blocked_vs_streaming"] = float(np.abs(a - b).max() / np.abs(a).max())
    return out


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()  # see marse_jax/sharding.py: XLA:CPU codegen setting, set by the command
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--L", type=int, nargs="+", default=[100, 1000, 10_000])
    ap.add_argument("--block", type=int, default=50)
    ap.add_argument("--float64", action="store_true", help="float64 instead of float32")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.float64:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float64 if args.float64 else jnp.float32
    dev = jax.devices()[0]
    print(f"# GL operators, 7 joints x {len(MUS)} orders, {jnp.dtype(dtype).name}, block {args.block}, "
          f"jax {jax.__version__} on {dev.platform} ({dev.device_kind})")
    rows = []
    for batch in args.batch:
        for L in args.L:
            n = max(2 * L, 2000) // args.block * args.block
            r = bench(batch, L, n, args.block, dtype)
            s = r["streaming"]["us_per_step"]
            print(f"batch {batch:5d} L {L:6d}: streaming {s:9.2f} us/step | blocked "
                  f"{r['blocked']['us_per_step']:9.2f} (x{s / r['blocked']['us_per_step']:.1f}) | fft "
                  f"{r['fft']['us_per_step']:9.2f} (x{s / r['fft']['us_per_step']:.1f}) | compile s "
                  f"{r['streaming']['compile_s']:.1f}/{r['blocked']['compile_s']:.1f}/{r['fft']['compile_s']:.1f}"
                  f" | rel diff {r['max_rel_diff_blocked_vs_streaming']:.1e}", flush=True)
            rows.append({"batch": batch, "L": L, "steps": n, **r})
    if args.json:
        atomic_write(args.json, json.dumps({"device": str(dev), "dtype": jnp.dtype(dtype).name, "block": args.block, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

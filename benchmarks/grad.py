"""value_and_grad of the tuning loss against its forward pass, and peak memory.

    python benchmarks/grad.py [--seeds 1] [--horizons 1 5 10] [--checkpoint 0 100] [--backends native ffi pallas]
                              [--integrator rk4] [--substeps 2] [--gl-block 0] [--unroll 1]
                              [--adjoint kernel|xla] [--dtype float64] [--compile-only] [--json FILE]

For each horizon (s, at the default scenario's 1 kHz sampled loop, 2 RK4 substeps) and each
rematerialisation block (0 = none): compile time and run time of the forward batch loss and of
its value_and_grad, in the same process, their ratio, and peak memory: XLA's buffer assignment
for the compiled program (temp + arguments + outputs; what the program needs on any device) and,
on a GPU, the allocator's peak_bytes_in_use. Each row for each rollout backend: "native" (the
model compiled by XLA) and "ffi" (the model compiled from C++ with its adjoint, CPU only; left out
where it does not run), and "pallas" (the plant and the model term as Pallas kernels, their reverse
mode as adjoint kernels: GPU; in Pallas' interpreter elsewhere). ``--integrator``, ``--gl-block``
and ``--unroll`` change the scenario's plant integrator, GL sums (blocks of b) and loop unrolling;
``--adjoint`` the Pallas kernels' reverse mode (``backends.pallas(adjoint=...)``); ``--dtype`` the
rollouts' (``scenario.dtype``: float32 or the default float64); ``--compile-only``
reports the compile times alone.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def _time(fn, *args, reps=3):
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def _mem(compiled):
    try:
        m = compiled.memory_analysis()
        return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()  # see marse_jax/sharding.py: XLA:CPU codegen setting, set by the command
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--horizons", type=float, nargs="+", default=[1.0, 5.0, 10.0])
    ap.add_argument("--checkpoint", type=int, nargs="+", default=[0, 100])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--backends", nargs="+", default=["native", "ffi"], choices=["native", "ffi", "pallas"])
    ap.add_argument("--integrator", default="rk4", choices=["rk4", "euler"])
    ap.add_argument("--gl-block", type=int, default=0)
    ap.add_argument("--unroll", type=int, default=1)
    ap.add_argument("--adjoint", choices=["kernel", "xla"], help="the Pallas kernels' reverse mode (backends.pallas(adjoint=...))")
    ap.add_argument("--substeps", type=int, help="plant steps per control period (default: the scenario's 2)")
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"], help="the scenario's dtype (rollouts, gains, theta)")
    ap.add_argument("--compile-only", action="store_true", help="compile times only (no runs)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    import marse_jax as mj
    from marse_jax import config as C
    from tuning import loss as L

    from marse_jax import backends as B_
    from marse_jax.ffi_plant import available

    adjoint = args.adjoint or "kernel"

    dev = jax.devices()[0]
    backends = [b for b in args.backends if b != "ffi" or available()[0]]
    _, table = C.load_gain_file(os.path.join(os.path.dirname(__file__), "..", "configs", "tune_init.toml"))
    base = mj.make_gains(dtype=jnp.dtype(args.dtype), **table)
    rows = []
    print(f"device {dev.device_kind} ({dev.platform}), {args.seeds} rollouts per batch, {args.dtype}")
    print(f"{'backend':>7} {'T [s]':>6} {'remat':>6} {'fwd comp':>9} {'vg comp':>8} {'fwd [s]':>8} {'vg [s]':>8} {'ratio':>6} {'fwd MB':>8} {'vg MB':>8} {'peak MB':>8}")
    for be, T, B in ((be, T, B) for be in backends for T in args.horizons for B in args.checkpoint):
        scen = {"duration": T, "backend": be, "integrator": args.integrator, "gl_block": args.gl_block, "unroll": args.unroll,
                "dtype": args.dtype}
        if args.substeps:
            scen["substeps"] = args.substeps
        cfg = C.validate_tuning({"scenario": scen, "train": {"seeds": args.seeds, "checkpoint_every": B}})
        sc = L.make_scenario(cfg)
        if be == "pallas":
            sc = sc._replace(backend=B_.pallas(adjoint=adjoint))
        theta = L.to_theta(base, cfg["train"]["tune"], True)
        plants, keys, _ = L.draw(jax.random.PRNGKey(0), args.seeds, sc)
        phi = jnp.asarray(0.1, args.dtype)
        fwd = lambda th, p, k: L.batch_loss(th, base, p, k, phi, sc)[0]
        vg = jax.value_and_grad(fwd)
        t = time.perf_counter()
        cf = jax.jit(fwd).lower(theta, plants, keys).compile()
        t_cf = time.perf_counter() - t
        print(f"  (forward compiled in {t_cf:.1f} s)", flush=True)  # before value_and_grad's compile, which may not end
        t = time.perf_counter()
        cg = jax.jit(vg).lower(theta, plants, keys).compile()
        t_cg = time.perf_counter() - t
        row = {"backend": be, "adjoint": adjoint, "integrator": args.integrator, "substeps": sc.loop.substeps,
               "gl_block": args.gl_block, "unroll": args.unroll, "dtype": args.dtype, "horizon_s": T, "checkpoint_every": B, "seeds": args.seeds,
               "compile_forward_s": t_cf, "compile_value_and_grad_s": t_cg}
        if args.compile_only:
            print(f"{be:>7} {T:6.1f} {B:6d} {t_cf:9.1f} {t_cg:8.1f}  (compile only, adjoint {adjoint})", flush=True)
            rows.append(row)
            continue
        if dev.platform == "gpu":
            dev.memory_stats()  # peak since process start; measured after the runs below
        t_f = _time(cf, theta, plants, keys, reps=args.reps)
        t_g = _time(cg, theta, plants, keys, reps=args.reps)
        peak = dev.memory_stats().get("peak_bytes_in_use") if dev.platform == "gpu" else None
        row.update(forward_s=t_f, value_and_grad_s=t_g, ratio=t_g / t_f, forward_program_bytes=_mem(cf),
                   value_and_grad_program_bytes=_mem(cg), gpu_peak_bytes_in_use=peak)
        rows.append(row)
        mb = lambda b: f"{b / 2**20:8.1f}" if b else f"{'-':>8}"
        print(f"{be:>7} {T:6.1f} {B:6d} {t_cf:9.1f} {t_cg:8.1f} {t_f:8.3f} {t_g:8.3f} {t_g / t_f:6.1f} {mb(row['forward_program_bytes'])} "
              f"{mb(row['value_and_grad_program_bytes'])} {mb(peak)}", flush=True)
    out = {"device": f"{dev.device_kind} ({dev.platform})", "host": platform.node(), "jax": jax.__version__,
           "cpu_count": os.cpu_count(), "rows": rows}
    if args.json:
        atomic_write(args.json, json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Compile time of each Pallas kernel of the tuning gradient alone, per parameter form and dtype (GPU).

    python benchmarks/kernel_compile.py [--dtypes float32 float64] [--forms constant kinematic traced]
                                        [--kernels step step_adjoint id id_adjoint] [--batch 1024] [--json FILE]
                                        [--jobs N]

One call of ``pallas_plant.step`` (semi-implicit Euler, as configs/gpu.toml) or
``pallas_plant.inverse_dynamics`` on a batch of arms, vmapped, jitted and compiled (lower +
compile, nothing run), or its reverse mode (``jax.vjp`` with respect to the state: the adjoint
kernel, with the forward kernel it needs). Parameter forms: "constant" -- every parameter
compiled in (the suite's form), "kinematic" -- the kinematics compiled in, masses, inertias and
friction traced per arm (what tuning handed over before draws.Family), "drawn" -- a
draws.Family's draw (what tuning hands over: the family compiled in, two scalars per arm),
"traced" -- all 22 rows per arm. Each line is
printed as soon as it is compiled, cheapest cases first, so a run stopped at its time limit still
says which case it was in. configs/gpu.toml's value_and_grad did not compile within 300 s on an
H100: this says which kernel and form the time goes to (H100,
results/bench/kernel_compile_h100.json: the kinematic form's step adjoint 166 s in float64, the
drawn form's 24 s). ``--jobs N``:
every case in its own process, N at a time (a kernel's Triton/ptxas compile is one thread; on a
16-core device machine the cases overlap, each line printed as its process ends; compile times
then include contention for the CPU). On a CPU the
kernels run in Pallas' interpreter: times there say nothing about a GPU.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def case(kernel, form, dtype, batch):
    """(compile seconds, the function's Triton call count) of one kernel in one form."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import marse_jax as mj
    from marse_jax import pallas_plant as PP

    robot = jax.tree.map(lambda x: jnp.asarray(x, dtype), mj.add_human_arm(mj.etsmarse_params(), 75.0))
    rng = np.random.default_rng(0)
    q, v, t = (jnp.asarray(rng.normal(size=(batch, 7)), dtype) for _ in range(3))
    scale = jnp.linspace(0.5, 1.5, batch, dtype=dtype)
    if form == "constant":
        params = lambda s: robot
    elif form == "kinematic":  # drawn inside the vmapped function: the kinematic fields stay closed over
        params = lambda s: mj.scale_params(robot, s, s)
    elif form == "drawn":  # a draws.Family's draw (tuning.loss.draw's): the family compiled in, z = (body mass, friction scale) per arm
        base = jax.tree.map(lambda x: jnp.asarray(x, dtype), mj.etsmarse_params())
        fam = mj.draws.Family(lambda z: mj.scale_params(mj.add_human_arm(base, z[0]), 1.0, z[1]), 2, scale=(75.0, 1.0))
        params = lambda s: fam(jnp.stack([75.0 * s, s]))
    else:
        drawn = jax.vmap(lambda s: mj.scale_params(robot, s, s))(scale)
        params = None
    if kernel.startswith("step"):
        f = lambda p, a, b, c: PP.step(p, a, b, c, 1e-3, "euler")
    else:
        f = lambda p, a, b, c: (PP.inverse_dynamics(p, a, b, c),)
    if kernel.endswith("adjoint"):
        g = lambda p, a, b, c: jax.vjp(lambda a, b, c: f(p, a, b, c), a, b, c)[1](tuple(jnp.ones_like(a) for _ in f(p, a, b, c)))
    else:
        g = f
    if params is None:
        fn, args = jax.vmap(g), (drawn, q, v, t)
    else:
        fn, args = jax.vmap(lambda s, a, b, c: g(params(s), a, b, c)), (scale, q, v, t)
    lowered = jax.jit(fn).trace(*args).lower()
    calls = lowered.as_text().count("xla.gpu.triton") if jax.default_backend() == "gpu" else None
    t0 = time.perf_counter()
    lowered.compile()
    return time.perf_counter() - t0, calls


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=["float32", "float64"])
    ap.add_argument("--forms", nargs="+", default=["constant", "kinematic", "traced"], choices=["constant", "kinematic", "drawn", "traced"])
    ap.add_argument("--kernels", nargs="+", default=["id", "step", "id_adjoint", "step_adjoint"],
                    choices=["id", "step", "id_adjoint", "step_adjoint"])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--json")
    ap.add_argument("--jobs", type=int, default=1, help="cases compiled at once, each in its own process")
    ap.add_argument("--one", nargs=3, metavar=("DTYPE", "KERNEL", "FORM"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    dev = jax.devices()[0]
    print(f"device {dev.device_kind} ({dev.platform}), batch {args.batch}, compile only", flush=True)
    if args.one:  # a worker of --jobs: one case, one JSON line
        dt, kernel, form = args.one
        s, calls = case(kernel, form, dt, args.batch)
        print(json.dumps({"dtype": dt, "kernel": kernel, "form": form, "compile_s": s, "triton_calls": calls}), flush=True)
        return
    cases = [(dt, k, f) for dt in args.dtypes for k in args.kernels for f in args.forms]
    rows = []

    def record(row):
        print(f"{row['dtype']:8s} {row['kernel']:13s} {row['form']:10s} {row['compile_s']:8.1f} s  ({row['triton_calls']} Triton calls)",
              flush=True)
        rows.append(row)
        if args.json:  # after every case: a run stopped at its limit keeps what it measured
            atomic_write(args.json, json.dumps({"device": f"{dev.device_kind} ({dev.platform})", "jax": jax.__version__,
                                                "batch": args.batch, "jobs": args.jobs, "rows": rows}, indent=1))

    if args.jobs <= 1:
        for dt, kernel, form in cases:
            s, calls = case(kernel, form, dt, args.batch)
            record({"dtype": dt, "kernel": kernel, "form": form, "compile_s": s, "triton_calls": calls})
        return
    import subprocess

    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")  # compile only: no process holds the GPU's memory
    pending, running = list(cases), []
    while pending or running:
        while pending and len(running) < args.jobs:
            c = pending.pop(0)
            cmd = [sys.executable, os.path.abspath(__file__), "--one", *c, "--batch", str(args.batch)]
            running.append((c, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)))
        time.sleep(0.5)
        for c, p in [r for r in running if r[1].poll() is not None]:
            running.remove((c, p))
            out = p.stdout.read().strip().splitlines()
            if p.returncode == 0 and out:
                record(json.loads(out[-1]))
            else:
                print(f"{c[0]:8s} {c[1]:13s} {c[2]:10s} failed (rc {p.returncode})", flush=True)


if __name__ == "__main__":
    main()

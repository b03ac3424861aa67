"""Benchmark: one plant step (forward dynamics + integrator) inside lax.scan, against MuJoCo C.

Prints steps/s for batch 1 and 1024 of our step and of `mujoco.rollout` on the MJCF of the same
arm (same integrator, same time step), run in the same process, with compile time apart, and
the ratio ours / MuJoCo. Two forms of ours, each in float64 and float32: "xla", `marse_jax.step`
(the jnp dynamics compiled by XLA), and "ffi", `marse_jax.ffi_plant.step` (the same model in
C++, one custom call inside the same scan; CPU only, skipped on a GPU). Run on one core for the
single-core figures:

    taskset -c 0 .venv/bin/python benchmarks/plant.py            # CPU, one core
    .venv/bin/python benchmarks/plant.py --json results/bench/plant_cpu.json
    taskset -c 0 .venv/bin/python benchmarks/plant.py --robot puma560 --batches 1   # any robot file (n joints)
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import marse_jax as mj  # noqa: E402
from marse_jax.config import atomic_write  # noqa: E402


def start(n):
    """The benchmark's initial angles: the ETS-MARSE's pose for 7 joints, cycled for other n."""
    return np.resize([0.3, 0.6, 0.1, 0.9, 0.0, 0.1, 0.2], n)


def bench_ours(params, batch, n_steps, method, dtype, repeats=3, impl="xla"):
    p = jax.tree.map(lambda x: x.astype(dtype), mj.ideal(params))
    h = 1e-3
    n = int(p.mass.shape[0])
    tau = jnp.zeros((batch, n), dtype)
    q0 = jnp.tile(jnp.array(start(n), dtype), (batch, 1))
    qd0 = jnp.zeros_like(q0)
    from marse_jax import ffi_plant

    one = lambda q, qd, u: (mj.step if impl == "xla" else ffi_plant.step)(p, q, qd, u, h, method=method)
    stepper = jax.vmap(one)
    if batch == 1:  # one rollout: no batch axis at all (what a single simulation runs)
        tau, q0, qd0 = tau[0], q0[0], qd0[0]
        stepper = one

    def run(q, qd):
        def body(c, _):
            return stepper(*c, tau), None

        return jax.lax.scan(body, (q, qd), None, length=n_steps)[0]

    t0 = time.perf_counter()
    compiled = jax.jit(run).lower(q0, qd0).compile()
    t_compile = time.perf_counter() - t0
    jax.block_until_ready(compiled(q0, qd0))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(q0, qd0))
        best = min(best, time.perf_counter() - t0)
    assert np.isfinite(np.asarray(out[0])).all()
    return {"steps_per_s": batch * n_steps / best, "compile_s": t_compile, "run_s": best}


def bench_mujoco(params, batch, n_steps, integrator, nthread, repeats=3):
    import mujoco
    from mujoco import rollout

    model = mujoco.MjModel.from_xml_string(mj.to_mjcf(mj.ideal(params), integrator=integrator))
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    state = np.zeros(mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
    d = datas[0]
    d.qpos[:] = start(model.nq)
    mujoco.mj_getState(model, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    init = np.tile(state, (batch, 1))
    ctrl = np.zeros((batch, n_steps, model.nu))
    rollout.rollout(model, datas, init, ctrl)  # warm-up (thread pool, allocation)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout.rollout(model, datas, init, ctrl)
        best = min(best, time.perf_counter() - t0)
    return {"steps_per_s": batch * n_steps / best, "run_s": best, "threads": nthread}


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()  # see marse_jax/sharding.py: XLA:CPU codegen setting, set by the command
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000, help="scan length per rollout")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 1024])
    ap.add_argument("--method", choices=["rk4", "euler"], default="rk4")
    ap.add_argument("--json", help="also write the results to this JSON file")
    ap.add_argument("--robot", default="etsmarse", help="a shipped robot (etsmarse, planar2, puma560, panda) or a robot file")
    args = ap.parse_args(argv)
    from marse_jax import robots

    params = robots.load(args.robot).arm()
    mj_integrator = {"rk4": "RK4", "euler": "Euler"}[args.method]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"# plant step benchmark: {args.robot} ({int(params.mass.shape[0])} joints), {args.method}, h = 1 ms, {args.steps} steps per rollout")
    print(f"# jax {jax.__version__} on {jax.devices()[0].platform} ({jax.devices()[0].device_kind}), "
          f"{cores} usable core(s), {platform.processor() or platform.machine()}")
    from marse_jax import ffi_plant

    nj = int(params.mass.shape[0])
    impls = ["xla"] + (["ffi"] if ffi_plant.available(nj)[0] else [])
    if len(impls) == 1:
        print(f"# ffi step skipped: {ffi_plant.available(nj)[1]}")
    rows = []
    for batch in args.batches:
        n = max(args.steps // max(1, batch // 64), 50)  # keep large batches short
        ref = bench_mujoco(params, batch, n, mj_integrator, nthread=1 if batch == 1 else cores)
        row = {"batch": batch, "steps": n, "mujoco": ref}
        line = f"batch {batch:6d}: MuJoCo C {ref['steps_per_s']:10.3e} steps/s ({ref['threads']} thr)"
        for impl in impls:
            for dtype in (jnp.float64, jnp.float32):
                r = bench_ours(params, batch, n, args.method, dtype, impl=impl)
                name = jnp.dtype(dtype).name
                row[name if impl == "xla" else f"ffi_{name}"] = r
                line += (f"\n    ours {impl} {name} {r['steps_per_s']:10.3e} steps/s "
                         f"(x{r['steps_per_s'] / ref['steps_per_s']:.2f} MuJoCo C, compile {r['compile_s']:.2f} s)")
        print(line, flush=True)
        rows.append(row)
    if args.json:
        meta = {"jax": jax.__version__, "device": str(jax.devices()[0]), "cores": cores, "method": args.method, "robot": args.robot}
        atomic_write(args.json, json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

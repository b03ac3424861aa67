"""Experiment: the RK4 plant step as one Pallas kernel, against the XLA-compiled step (GPU).

    python benchmarks/pallas_plant.py [--batch 262144] [--steps 256] [--json FILE]

Why: `benchmarks/kernels.py` shows that XLA compiles one forward-dynamics evaluation into ~50
fusions, i.e. ~200 kernel launches per RK4 step on a GPU, each a round trip of its operands
through device memory -- which bounds the closed loop at small batches (launch latency) and at
large ones (intermediate traffic). Here the same step (`marse_jax.plant.step`, method "rk4",
parameters fixed at trace time) is one kernel: each program takes a block of arms, every scalar
of the scalar Newton-Euler / Cholesky code (`marse_jax.dynamics._newton_euler`,
`_mass_matrix_entries`, `_cholesky_solve`, which are elementwise) becomes a (block,) vector, and
the parameters are compile-time constants. State is (8, B): joints on rows (one padded), arms on
the lanes, so every load is contiguous across arms.

Not part of the library: it has no reverse rule and is not wired into `rollout`. It prints
steps/s of both forms in one process (compile apart) and their largest difference; on a CPU it
runs Pallas' interpreter (correctness only; `tests/test_bench_tools.py` checks it against
`plant.step`).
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
import numpy as np  # noqa: E402

from marse_jax import dynamics as D  # noqa: E402
from marse_jax.params import N_JOINTS, ArmParams  # noqa: E402

ROWS = 8  # joints padded to a power of two (Pallas block shapes)


def _constants(params: ArmParams):
    """The parameters as Python floats (they become literals of the kernel)."""
    try:
        P = {k: np.asarray(getattr(params, k), np.float64) for k in ArmParams._fields}
    except jax.errors.TracerArrayConversionError as e:
        raise ValueError("pallas_plant: the plant parameters must be concrete (not traced): they are compiled in") from e
    return P


def _links(P, q):
    """dynamics._links for a list of 7 (block,) joint-angle vectors, with constant parameters."""
    out = []
    for i in range(N_JOINTS):
        th = q[i] + float(P["theta_offset"][i])
        ct, st = jnp.cos(th), jnp.sin(th)
        ca, sa = float(np.cos(P["alpha"][i])), float(np.sin(P["alpha"][i]))
        R = (ct, -st, 0.0, ca * st, ca * ct, -sa, sa * st, sa * ct, ca)
        p = (float(P["a"][i]), -sa * float(P["d"][i]), ca * float(P["d"][i]))
        c = tuple(float(P["com"][i, k]) for k in range(3))
        I = tuple(float(P["inertia"][i, r, k]) for r in range(3) for k in range(3))
        out.append((R, p, c, I, float(P["mass"][i])))
    return out


def _sign(x):
    return jnp.where(x > 0, 1.0, jnp.where(x < 0, -1.0, 0.0)).astype(x.dtype)


def _acceleration(P, q, v, f):
    """qdd = M^-1 (f - F(v) - C v - G) for lists of (block,) vectors; f = tau - external."""
    links = _links(P, q)
    g = tuple(float(x) for x in P["gravity"])
    b = D._newton_euler(links, v, None, g)
    fr = [float(P["friction_viscous"][j]) * v[j] + float(P["friction_coulomb"][j]) * _sign(v[j]) for j in range(N_JOINTS)]
    rhs = [(f[j] - fr[j]) - b[j] for j in range(N_JOINTS)]
    return D._cholesky_solve(D._mass_matrix_entries(links), rhs)


def _rk4(P, q, v, f, h):
    """plant.step(method="rk4") on lists of vectors (the same stage arithmetic)."""
    aq = [0.0] * N_JOINTS
    av = [0.0] * N_JOINTS
    kq = kv = [0.0] * N_JOINTS
    for ci, bi in zip((0.0, 0.5, 0.5, 1.0), (1 / 6, 2 / 6, 2 / 6, 1 / 6)):
        nq = [v[j] + ci * h * kv[j] for j in range(N_JOINTS)]
        nv = _acceleration(P, [q[j] + ci * h * kq[j] for j in range(N_JOINTS)], nq, f)
        aq = [aq[j] + bi * nq[j] for j in range(N_JOINTS)]
        av = [av[j] + bi * nv[j] for j in range(N_JOINTS)]
        kq, kv = nq, nv
    return [q[j] + h * aq[j] for j in range(N_JOINTS)], [v[j] + h * av[j] for j in range(N_JOINTS)]


def _rk4_loop(P, q, v, f, h):
    """_rk4 with the four stages as a loop (one copy of the dynamics in the kernel, not four:
    a quarter of the code for Triton to compile)."""
    z = [jnp.zeros_like(q[0])] * N_JOINTS

    def stage(i, c):
        kq, kv, aq, av = c
        ci = jnp.where(i == 0, 0.0, jnp.where(i == 3, 1.0, 0.5)).astype(q[0].dtype)
        bi = jnp.where((i == 0) | (i == 3), 1 / 6, 2 / 6).astype(q[0].dtype)
        nq = [v[j] + ci * h * kv[j] for j in range(N_JOINTS)]
        nv = _acceleration(P, [q[j] + ci * h * kq[j] for j in range(N_JOINTS)], nq, f)
        return nq, nv, [aq[j] + bi * nq[j] for j in range(N_JOINTS)], [av[j] + bi * nv[j] for j in range(N_JOINTS)]

    _, _, aq, av = jax.lax.fori_loop(0, 4, stage, (z, z, z, z))
    return [q[j] + h * aq[j] for j in range(N_JOINTS)], [v[j] + h * av[j] for j in range(N_JOINTS)]


def make_step(params: ArmParams, h: float, block: int = 128, interpret: bool | None = None, num_warps: int = 4,
              loop_stages: bool = False):
    """(q, v, f) -> (q', v') for batches of shape (B, 7), one RK4 step of ``h`` as one Pallas
    kernel (Triton lowering); f = tau - external. ``interpret`` defaults to True off a GPU.
    ``loop_stages``: the RK4 stages as a loop inside the kernel instead of unrolled."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt  # the Triton lowering (Mosaic GPU's lacks sqrt here)

    P = _constants(params)
    if interpret is None:
        interpret = jax.default_backend() != "gpu"

    def kernel(q_ref, v_ref, f_ref, qo_ref, vo_ref):
        rows = lambda r: [r[j, :] for j in range(N_JOINTS)]
        q1, v1 = (_rk4_loop if loop_stages else _rk4)(P, rows(q_ref), rows(v_ref), rows(f_ref), h)
        for j in range(N_JOINTS):
            qo_ref[j, :] = q1[j]
            vo_ref[j, :] = v1[j]
        qo_ref[N_JOINTS, :] = jnp.zeros_like(q1[0])
        vo_ref[N_JOINTS, :] = jnp.zeros_like(q1[0])

    def step(q, v, f):
        B = q.shape[0]
        Bp = -(-B // block) * block
        lay = lambda x: jnp.pad(x.T, ((0, ROWS - N_JOINTS), (0, Bp - B)))
        spec = pl.BlockSpec((ROWS, block), lambda i: (0, i))
        shape = jax.ShapeDtypeStruct((ROWS, Bp), q.dtype)
        q1, v1 = pl.pallas_call(kernel, out_shape=(shape, shape), grid=(Bp // block,), in_specs=[spec] * 3,
                                out_specs=(spec, spec), interpret=interpret,
                                compiler_params=None if interpret else plt.CompilerParams(num_warps=num_warps, num_stages=1),
                                )(lay(q), lay(v), lay(f))
        return q1[:N_JOINTS, :B].T, v1[:N_JOINTS, :B].T

    return step


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, nargs="+", default=[4096, 262144])
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--block", type=int, default=128)
    ap.add_argument("--loop-stages", action="store_true", help="RK4 stages as a loop inside the kernel (less code to compile)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import marse_jax as mj
    from marse_jax import plant
    from tuning.config import atomic_write

    p32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), mj.add_human_arm(mj.etsmarse_params(), 75.0))
    h = 1e-3
    fused = make_step(p32, h, args.block, loop_stages=args.loop_stages)
    xla = jax.vmap(lambda q, v, f: plant.step(p32, q, v, f, h, "rk4"))
    rows = []
    for B in args.batch:
        q0 = jax.random.uniform(jax.random.PRNGKey(0), (B, 7), jnp.float32, -0.5, 0.5)
        f = jax.random.normal(jax.random.PRNGKey(1), (B, 7), jnp.float32)
        row = {"batch": B}
        finals = {}
        for name, st in (("xla", xla), ("pallas", fused)):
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
                                            "block": args.block, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

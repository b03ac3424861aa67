"""Per-step cost of the pieces of one closed-loop step, forward and reverse, under XLA:CPU's two
fusion code generators (the flag of marse_jax.sharding.cpu_codegen_flags).

    taskset -c 0 python benchmarks/pieces.py [--steps 1000] [--dtype float64] [--json FILE]

Each piece runs inside a lax.scan of --steps steps whose carry feeds the next step (bounded:
q, qd stay near a fixed pose), timed as the best of 3 warm calls; value_and_grad is of the sum of
squares of the outputs with respect to a 7-vector gain. The XLA flag is process-wide, so the
script runs itself twice in subprocesses (fusion emitters on / off) and prints both columns and
their ratio. Compile time is left out (first call).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402

FLAG = "--xla_cpu_use_fusion_emitters"


def _child(steps, dtype_name):
    import jax
    import jax.numpy as jnp

    if dtype_name == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.dtype(dtype_name)
    import marse_jax as mj
    from marse_jax import controllers as C
    from marse_jax import dynamics, plant
    from marse_jax import references as RF

    cast = lambda t: jax.tree.map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, t)
    p = cast(mj.add_human_arm(mj.etsmarse_params(), 75.0))
    q0 = jnp.linspace(0.1, 0.7, 7).astype(dtype)
    v0 = jnp.linspace(-0.3, 0.3, 7).astype(dtype)
    g = mj.make_gains(dtype=dtype, kp=20.0, ki=2.0, kd=1.0, mu=0.5, alpha=5.0, lam=1.0, ks=0.05)
    opts = mj.ControlOptions(memory_s=1.0)

    def best(fn, x):
        jax.block_until_ready(fn(x))
        t_best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(fn(x))
            t_best = min(t_best, time.perf_counter() - t)
        return t_best / steps * 1e6

    def scan_piece(piece):
        # piece(q, v, th) -> (7,) output; the carry stays bounded near (q0, v0)
        def loss(th):
            def body(c, _):
                q, v = c
                y = piece(q, v, th)
                return (q0 + 1e-3 * jnp.tanh(y), v0 + 1e-3 * jnp.tanh(y)), y

            _, ys = jax.lax.scan(body, (q0, v0), None, length=steps)
            return jnp.sum(ys**2)

        return jax.jit(loss), jax.jit(jax.value_and_grad(loss))

    st0 = C.NCFPIDSMC.init(p, g, 1e-3, opts, q0, v0)

    def gl_pair():
        # the controller's GL sums plus the push of the new sample (the history changes every step)
        def loss(th):
            st = st0._replace(orders=st0.orders * th[:, None])

            def body(c, _):
                gl, e = c
                y = C._history_parts(st._replace(gl=gl), 1e-3, opts)[0].sum(-1)
                e1 = q0 + 1e-3 * jnp.tanh(y + e)
                return (C.fractional_update(st._replace(gl=gl), e1, 1e-3).gl, e1), y

            _, ys = jax.lax.scan(body, (st.gl, q0), None, length=steps)
            return jnp.sum(ys**2)

        return jax.jit(loss), jax.jit(jax.value_and_grad(loss))

    pieces = {
        "plant step, semi-implicit Euler": lambda q, v, th: plant.step(p, q, v, -th * (q - q0), 1e-3, method="euler")[1],
        "plant step, RK4": lambda q, v, th: plant.step(p, q, v, -th * (q - q0), 1e-3, method="rk4")[1],
        "bias forces C qd + G": lambda q, v, th: dynamics.bias_forces(p, q, th * v),
        "inverse dynamics, qdd = -th q": lambda q, v, th: dynamics.inverse_dynamics(p, q, v, -th * q),
    }
    rows = {}
    for name, piece in pieces.items():
        f, vg = scan_piece(piece)
        th = jnp.ones(7, dtype)
        rows[name] = {"forward_us": best(f, th), "value_and_grad_us": best(vg, th)}
    f, vg = gl_pair()
    th = jnp.ones(7, dtype)
    rows["GL past sums + push (7 x 4 x L=1000)"] = {"forward_us": best(f, th), "value_and_grad_us": best(vg, th)}
    ref = RF.hand_to_mouth()
    # (GL blocks: the rollout pads the steps to a multiple of the block, 1024 for 1000: counted per 1000)
    for ctrl_name, gl_block in (("PID", 0), ("CTPD", 0), ("NCFPIDSMC", 0), ("NCFPIDSMC", 64)):
        ctrl = mj.get_controller(ctrl_name)
        cfg = mj.LoopConfig(mode="sampled", h=1e-3, substeps=1, disturbance_sigma=0.5, integrator="euler")

        def loop_loss(th, ctrl=ctrl, cfg=cfg, o=opts._replace(gl_block=gl_block)):
            tr = mj.rollout(p, p, ctrl, g._replace(kp=g.kp * th), ref, steps * 1e-3, jax.random.PRNGKey(0), cfg=cfg, options=o)
            return jnp.sum(tr.e**2)

        th = jnp.ones(7, dtype)
        rows[f"closed loop {ctrl_name}, Euler" + (f", GL blocks of {gl_block}" if gl_block else "")] = {"forward_us": best(jax.jit(loop_loss), th),
                                                  "value_and_grad_us": best(jax.jit(jax.value_and_grad(loop_loss)), th)}
    print(json.dumps(rows))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--dtype", default="float64", choices=["float32", "float64"])
    ap.add_argument("--json")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args.steps, args.dtype)
    out = {}
    for label, value in (("emitters_on", "true"), ("emitters_off", "false")):
        env = dict(os.environ)
        env["XLA_FLAGS"] = " ".join([f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(FLAG)] + [f"{FLAG}={value}"])
        res = subprocess.run([sys.executable, __file__, "--child", "--steps", str(args.steps), "--dtype", args.dtype],
                             env=env, capture_output=True, text=True, check=True)
        out[label] = json.loads(res.stdout.strip().splitlines()[-1])
    print(f"# per step, {args.steps}-step scans, {args.dtype}; us (fusion emitters on | off | on/off)")
    print(f"{'piece':36s} {'forward':>26s} {'value_and_grad':>28s}")
    for name in out["emitters_on"]:
        a, b = out["emitters_on"][name], out["emitters_off"][name]
        cell = lambda k: f"{a[k]:8.2f} {b[k]:8.2f} {a[k] / b[k]:6.1f}x"
        print(f"{name:36s} {cell('forward_us'):>26s} {cell('value_and_grad_us'):>28s}", flush=True)
    if args.json:
        atomic_write(args.json, json.dumps({"steps": args.steps, "dtype": args.dtype, **out}, indent=1))


if __name__ == "__main__":
    main()

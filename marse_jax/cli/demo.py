"""`marse-demo`: a short closed-loop rollout of the arm model (the main job until the tuner lands).

Computed-torque PD on the nominal rigid-body model (which knows no friction) tracks a
minimum-jerk reach inside Table 1's workspace for 2 s at 1 ms with RK4; the plant has the
documented friction and saturation, so the light wrist joints show what unmodelled Coulomb
friction does to a PD whose gains are scaled by their small inertia. Writes DIR/demo.json (per-joint RMSE and max |e|) and DIR/demo.png.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/demo", help="output folder")
    ap.add_argument("--duration", type=float, default=2.0, help="seconds of simulated time (> 0)")
    args = ap.parse_args(argv)
    if not args.duration > 0:
        ap.error(f"--duration must be > 0 s, got {args.duration}")

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import marse_jax as mj
    from marse_jax.references import min_jerk

    plant = mj.etsmarse_params()
    model = mj.ideal(plant)
    h = 1e-3
    n = round(args.duration / h)
    lo, hi = plant.q_min, plant.q_max
    q_start = lo + 0.2 * (hi - lo)
    q_goal = lo + 0.6 * (hi - lo)
    T = args.duration

    reference = min_jerk(q_start, q_goal, T)

    kp, kd = 400.0, 40.0

    def body(carry, k):
        q, qd = carry
        qr, qdr, qddr = reference(k * h)
        M, b = mj.dynamics.dynamics_terms(model, q, qd)
        tau = M @ (qddr + kd * (qdr - qd) + kp * (qr - q)) + b  # the model knows no friction
        tau = mj.saturate(tau, plant.torque_limit)
        q_next, qd_next = mj.step(plant, q, qd, tau, h, method="rk4")
        return (q_next, qd_next), (q, qr)

    t0 = time.perf_counter()
    _, (qs, qrs) = jax.jit(lambda c: jax.lax.scan(body, c, jnp.arange(n)))((q_start, jnp.zeros_like(q_start)))
    qs.block_until_ready()
    wall = time.perf_counter() - t0
    e = qrs - qs
    if not bool(jnp.all(jnp.isfinite(e))):
        bad = int(jnp.argmax(~jnp.all(jnp.isfinite(e), axis=1)))
        raise SystemExit(f"marse-demo: rollout diverged at t = {bad * h:.3f} s")
    report = {
        "scenario": {"controller": "computed-torque PD", "kp": kp, "kd": kd, "duration_s": T, "h_s": h,
                     "integrator": "rk4", "plant": "etsmarse_params() with friction and saturation",
                     "model": "rigid body only (no friction)"},
        "rmse_rad": [float(x) for x in jnp.sqrt(jnp.mean(e**2, axis=0))],
        "max_abs_error_rad": [float(x) for x in jnp.max(jnp.abs(e), axis=0)],
        "wall_time_s_including_compile": wall,
    }
    os.makedirs(args.out, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=args.out, suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(report, f, indent=1)
    os.replace(tmp, os.path.join(args.out, "demo.json"))
    t = jnp.arange(n) * h
    fig, axes = plt.subplots(7, 1, figsize=(7, 10), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(t, qrs[:, j], "k--", lw=1, label="reference")
        ax.plot(t, qs[:, j], lw=1, label="joint")
        ax.set_ylabel(f"q{j + 1} [rad]")
    axes[0].legend(loc="upper left", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "demo.png.tmp"), format="png", dpi=80)
    os.replace(os.path.join(args.out, "demo.png.tmp"), os.path.join(args.out, "demo.png"))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()

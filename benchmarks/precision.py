"""The tuning loss and its gradient in float32 against float64 on the same draws.

    python benchmarks/precision.py [--horizons 0.3 3] [--seeds 8] [--backend native] [--integrator euler]
                                   [--substeps 1] [--gl-block 64] [--grad-window S] [--json FILE]

For each horizon: the batch loss and value_and_grad of the default scenario (with the given
backend, integrator, plant steps per period and GL blocks) with the scenario's ``dtype`` float64
and float32: the relative difference of the loss and of each rollout's cost, and of the gradient
(relative norm of the difference, cosine, worst parameter block). Plant draws and disturbance are
the same in both (drawn in float64, rounded). "f64 pert": the float64 gradient against itself with
the plant masses scaled by 1 + ``--perturb`` (default 1e-7, float32's rounding): how far the
gradient moves under a change of that size -- float32 cannot be held to less. A float32 tuning run (``scenario.dtype``) is worth
its speed only where these are small next to the gradient's own noise over seeds.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402


def compare(horizon, seeds, scen, key=0, phi=0.1, perturb=0.0, smooth_plant=0.0, per_draw=False, grad_window=0.0,
            keep_backlash=False):
    """{'loss_rel', 'cost_rel_max', 'grad_rel', 'grad_cos', 'block_rel'} of float32 against float64;
    with ``perturb`` > 0 also 'grad_rel_perturbed': float64 against float64 with every plant mass
    scaled by 1 + perturb (how far the gradient moves under a change of rounding size).
    ``smooth_plant`` > 0: the plant's Coulomb sign as tanh(qd / smooth_plant) and no backlash play
    (its non-smooth parts made smooth; ``keep_backlash``: the play kept, only the sign smooth). ``grad_window`` > 0: truncated backpropagation in windows of
    that many seconds (train.grad_window_s). ``per_draw``: also each rollout's own gradient (norms, and
    its float32 / perturbed error) -- 'draw_norm_64', 'draw_norm_32', 'draw_rel', 'draw_rel_perturbed'."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import marse_jax as mj
    from marse_jax import config as C
    from tuning import loss as L

    _, table = C.load_gain_file(os.path.join(os.path.dirname(__file__), "..", "configs", "tune_init.toml"))
    res = {}
    for dt in ("float64", "float32"):
        cfg = C.validate_tuning({"scenario": {**scen, "duration": horizon, "dtype": dt}, "train": {"seeds": seeds, "grad_window_s": grad_window}})
        sc = L.make_scenario(cfg)
        if smooth_plant > 0:
            sc = sc._replace(robot=sc.robot._replace(backlash=sc.robot.backlash * (1 if keep_backlash else 0)),
                             loop=sc.loop._replace(friction_smooth=smooth_plant))
        base = mj.make_gains(dtype=jnp.dtype(dt), **table)
        theta = L.to_theta(base, cfg["train"]["tune"], cfg["train"]["per_joint"])
        plants, keys, _ = L.draw(jax.random.PRNGKey(key), seeds, sc)
        vg = jax.jit(lambda th, p, k: jax.value_and_grad(L.batch_loss, has_aux=True)(th, base, p, k, jnp.asarray(phi, dt), sc))
        one = lambda th, p, k: L.rollout_cost(L.from_theta(th, base), p, k, sc, jnp.asarray(phi, dt))[0]
        each = jax.jit(jax.vmap(jax.grad(one), in_axes=(None, 0, 0)))  # every rollout's own gradient
        runs = [(dt, plants)]
        if dt == "float64" and perturb:  # the float64 gradient's own sensitivity: masses scaled by 1 + perturb
            pp = mj.draws.params_of(plants)  # (an ArmParams: the native loop)
            runs.append(("perturbed", pp._replace(mass=pp.mass * (1 + perturb))))
        for name, p in runs:
            (loss, (costs, _)), grad = vg(theta, p, keys)
            res[name] = (float(loss), np.asarray(costs, np.float64), {k: np.asarray(v, np.float64) for k, v in grad.items()})
            if per_draw:
                g = each(theta, p, keys)
                res[name] += (np.concatenate([np.asarray(g[k], np.float64).reshape(seeds, -1) for k in sorted(g)], 1),)
    (l64, c64, g64), (l32, c32, g32) = res["float64"][:3], res["float32"][:3]
    flat = lambda g: np.concatenate([g[k].ravel() for k in sorted(g64)])
    a, b = flat(g64), flat(g32)
    out = {"loss_64": l64, "loss_32": l32, "loss_rel": abs(l32 - l64) / abs(l64),
           "cost_rel_max": float(np.max(np.abs(c32 - c64) / np.abs(c64))),
           "grad_rel": float(np.linalg.norm(a - b) / np.linalg.norm(a)),
           "grad_cos": float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b))),
           "block_rel": {k: float(np.linalg.norm(g32[k] - g64[k]) / np.linalg.norm(g64[k])) for k in sorted(g64)}}
    if perturb:
        c = flat(res["perturbed"][2])
        out.update(perturb=perturb, grad_rel_perturbed=float(np.linalg.norm(a - c) / np.linalg.norm(a)),
                   loss_rel_perturbed=abs(res["perturbed"][0] - l64) / abs(l64))
    if per_draw:
        d64, d32 = res["float64"][3], res["float32"][3]
        n64 = np.linalg.norm(d64, axis=1)
        out.update(draw_norm_64=n64.tolist(), draw_norm_32=np.linalg.norm(d32, axis=1).tolist(),
                   draw_rel=(np.linalg.norm(d32 - d64, axis=1) / n64).tolist())
        if perturb:
            out["draw_rel_perturbed"] = (np.linalg.norm(res["perturbed"][3] - d64, axis=1) / n64).tolist()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--horizons", type=float, nargs="+", default=[0.3, 3.0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--backend", default="native", choices=["native", "ffi", "pallas"])
    ap.add_argument("--integrator", default="euler", choices=["rk4", "euler"])
    ap.add_argument("--substeps", type=int, default=1)
    ap.add_argument("--gl-block", type=int, default=64)
    ap.add_argument("--perturb", type=float, default=1e-7, help="relative mass perturbation of the float64 sensitivity run (0: none)")
    ap.add_argument("--smooth-plant", type=float, default=0.0, help="> 0: tanh(qd / W) for the plant's Coulomb sign, no backlash")
    ap.add_argument("--grad-window", type=float, default=0.0, metavar="S", help="train.grad_window_s: gradient windows of S s (0: whole)")
    ap.add_argument("--keep-backlash", action="store_true", help="with --smooth-plant: keep the backlash play")
    ap.add_argument("--per-draw", action="store_true", help="also every rollout's own gradient: norms and errors per draw")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    dev = jax.devices()[0]
    scen = {"backend": args.backend, "integrator": args.integrator, "substeps": args.substeps, "gl_block": args.gl_block}
    print(f"device {dev.device_kind} ({dev.platform}), {args.seeds} rollouts, {scen}")
    print(f"{'T [s]':>6} {'loss f64':>10} {'loss rel':>9} {'cost max':>9} {'grad rel':>9} {'cos':>10} {'f64 pert':>9}  worst block")
    rows = []
    for T in args.horizons:
        r = compare(T, args.seeds, scen, perturb=args.perturb, smooth_plant=args.smooth_plant, per_draw=args.per_draw, grad_window=args.grad_window, keep_backlash=args.keep_backlash)
        worst = max(r["block_rel"], key=r["block_rel"].get)
        print(f"{T:6.2f} {r['loss_64']:10.5g} {r['loss_rel']:9.2e} {r['cost_rel_max']:9.2e} {r['grad_rel']:9.2e} {r['grad_cos']:10.7f} "
              f"{r.get('grad_rel_perturbed', float('nan')):9.2e}  "
              f"{worst} {r['block_rel'][worst]:.2e}", flush=True)
        if args.per_draw:
            fmt = lambda xs: " ".join(f"{x:9.3g}" for x in xs)
            print(f"  per draw |grad| f64  {fmt(r['draw_norm_64'])}\n  per draw |grad| f32  {fmt(r['draw_norm_32'])}\n"
                  f"  per draw f32 rel     {fmt(r['draw_rel'])}"
                  + (f"\n  per draw f64 pert    {fmt(r['draw_rel_perturbed'])}" if "draw_rel_perturbed" in r else ""), flush=True)
        rows.append({"horizon_s": T, "seeds": args.seeds, "smooth_plant": args.smooth_plant, "keep_backlash": args.keep_backlash, "grad_window_s": args.grad_window, **scen, **r})
    if args.json:
        atomic_write(args.json, json.dumps({"device": f"{dev.device_kind} ({dev.platform})", "jax": jax.__version__, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()

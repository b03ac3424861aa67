"""The tuning loss's terms under the plant integrators a scenario can choose (scenario.integrator,
substeps): what configs/gpu.toml's semi-implicit Euler at one step per period changes against the
default scenario's RK4 x 2, on the same held-out draws, with the initial gains and the exact sign.

    python benchmarks/integrators.py [--seeds 16] [--duration 3] [--json FILE]

Per form: the mean over the draws of each weighted term (tracking ISE, effort, chattering = total
variation of u, workspace), the cost, the divergences, and the tracking RMSE per joint; native (XLA)
rollouts, float64. Accuracy, not speed: no timings.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from marse_jax.config import atomic_write  # noqa: E402

FORMS = (("rk4", 2, 0), ("euler", 1, 64), ("euler", 1, 0), ("euler", 2, 64))  # (integrator, substeps, gl_block)


def main(argv=None):
    from marse_jax.sharding import cpu_codegen_flags

    cpu_codegen_flags()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)

    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import marse_jax as mj
    from marse_jax import config as C
    from tuning import loss as L

    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    _, table = C.load_gain_file(os.path.join(root, "configs", "tune_init.toml"))
    gains = mj.make_gains(**table)
    rows = []
    print(f"{'form':>16} {'ISE':>9} {'effort':>9} {'chatter':>9} {'cost':>9} {'div':>4}  RMSE per joint [rad]")
    for integ, sub, b in FORMS:
        cfg = C.validate_tuning({"scenario": {"duration": args.duration, "integrator": integ, "substeps": sub, "gl_block": b, "backend": "native"}})
        sc = L.make_scenario(cfg)
        plants, keys, _ = L.draw(jax.random.PRNGKey(12345), args.seeds, sc)  # the same draws for every form
        def terms(p, k):
            cost, div, tr = L.rollout_cost(gains, p, k, sc, exact_sign=True)
            return L.cost_terms(tr, p, sc.cost, sc.duration)[:3] + (cost, div, mj.compute_metrics(tr)["rmse"])

        ise, eff, tv, cost, div, rmse = jax.jit(jax.vmap(terms))(plants, keys)
        row = {"integrator": integ, "substeps": sub, "gl_block": b, "ise": float(ise.mean()), "effort": float(eff.mean()),
               "chattering": float(tv.mean()), "cost": float(cost.mean()), "diverged": int(div.sum()),
               "rmse": np.asarray(rmse.mean(0)).tolist()}
        rows.append(row)
        print(f"{integ + ' x' + str(sub) + ' b' + str(b):>16} {row['ise']:9.5f} {row['effort']:9.5f} {row['chattering']:9.5f} {row['cost']:9.5f} "
              f"{row['diverged']:4d}  {np.array2string(np.asarray(row['rmse']), precision=5)}", flush=True)
    if args.json:
        atomic_write(args.json, json.dumps({"seeds": args.seeds, "duration_s": args.duration, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
